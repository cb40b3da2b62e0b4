//! CPU plumbing shared by the fused ops (and the learner's fused LoRA layer,
//! `crate::learn::mixture`): the float types they run on, their inputs as contiguous
//! slices, single-threaded `gemm` products, row sums, and the fixed partition of rows
//! into parallel tasks.
//!
//! Determinism: every output row is computed by one task from its own input row, so the
//! split between threads cannot change a bit. Sums over rows (layer norm's dγ, dβ) add
//! per-task partials in task order, and the task size is a function of the row length
//! only ([`rows_per_task`]), never of the thread count or of work stealing.

use candle_core::{CpuStorage, DType, Layout, Result, Tensor, WithDType};
use rayon::prelude::*;

/// About this many elements per parallel task (a few tens of µs of work).
const GRAIN: usize = 16 * 1024;

/// The float types with fused CPU kernels.
pub(crate) trait Real: WithDType {
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
}

impl Real for f32 {
    fn exp(self) -> Self {
        exp_f32(self)
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
}

impl Real for f64 {
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
}

/// e^x in f32 without a library call, so that the element loops of softmax and GELU
/// vectorise: e^x = 2^k · e^r with k = round(x·log₂e) and r = x − k·ln 2 (ln 2 in two
/// parts, the first exact in a product with k), e^r by Cephes' degree-7 polynomial on
/// |r| ≤ ln 2 / 2, and 2^k applied as two normal powers of two. Within 2 ulp of the
/// correctly rounded value wherever e^x is a normal float; exactly 0 below that (−∞
/// included), +∞ above ln(f32::MAX), NaN kept.
pub(crate) fn exp_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4; // 355/512
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding and subtracting it rounds |t| < 2²² to the nearest integer
    const ROUND: f32 = 12_582_912.0;
    const LO: f32 = -87.336_55; // ln of the smallest normal f32
    const HI: f32 = 88.722_84; // ln f32::MAX
    let xc = x.clamp(LO, HI);
    let kr = xc * std::f32::consts::LOG2_E + ROUND;
    let k = kr - ROUND;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let er = (p * r) * r + r + 1.0;
    // k ∈ [−126, 128] is the low mantissa bits of kr (read as bits, not by a float to
    // integer conversion, which would not vectorise); 2^k as 2^(k>>1) · 2^(k − k>>1),
    // both normal
    let ki = kr.to_bits() as i32 - ROUND.to_bits() as i32;
    let (k1, k2) = (ki >> 1, ki - (ki >> 1));
    let pow2 = |e: i32| f32::from_bits(((e + 127) as u32) << 23);
    let y = er * pow2(k1) * pow2(k2);
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        y
    }
}

/// Whether the fused kernels take these tensors: all on the CPU, all f32 or all f64.
/// Anything else (CUDA, Metal, half types) takes the composed form.
pub(crate) fn supported(ts: &[&Tensor]) -> bool {
    let Some(first) = ts.first() else { return false };
    let dtype = first.dtype();
    matches!(dtype, DType::F32 | DType::F64) && ts.iter().all(|t| t.device().is_cpu() && t.dtype() == dtype)
}

/// The elements of a contiguous input (the public functions make every input contiguous
/// before applying an op).
pub(crate) fn slice<'a, T: Real>(s: &'a CpuStorage, l: &Layout, op: &'static str) -> Result<&'a [T]> {
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{op}: input is not contiguous") };
    Ok(&T::cpu_storage_as_slice(s)?[start..end])
}

/// The last dimension of a layout (its row length); 1 for a scalar.
pub(super) fn row_len(l: &Layout) -> usize {
    l.dims().last().copied().unwrap_or(1)
}

/// Rows per parallel task for rows of `c` elements: about [`GRAIN`] elements, at least
/// one row. Depends on `c` alone, so chunked row sums add in the same order everywhere.
pub(super) fn rows_per_task(c: usize) -> usize {
    (GRAIN / c.max(1)).max(1)
}

/// Fills `out` (rows of `c`) in parallel: `f(first_row, chunk)` writes whole rows of one
/// task; the task's rows are `first_row..first_row + chunk.len() / c`.
pub(super) fn for_rows<T: Real>(out: &mut [T], c: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let rows = rows_per_task(c);
    out.par_chunks_mut((rows * c).max(1)).enumerate().for_each(|(i, chunk)| f(i * rows, chunk));
}

/// Σ a, in eight interleaved partial sums (vectorisable; the order is fixed by the
/// length alone).
pub(super) fn sum<T: Real>(a: &[T]) -> T {
    let mut acc = [T::zero(); 8];
    let mut chunks = a.chunks_exact(8);
    for ch in &mut chunks {
        for (s, &v) in acc.iter_mut().zip(ch) {
            *s += v;
        }
    }
    let mut tail = T::zero();
    for &v in chunks.remainder() {
        tail += v;
    }
    fold8(acc) + tail
}

/// Σ a·b, in the same order as [`sum`].
pub(super) fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let mut tail = T::zero();
    for (&u, &v) in ca.remainder().iter().zip(cb.remainder()) {
        tail += u * v;
    }
    fold8(acc) + tail
}

/// Σ (a − m)², in the same order as [`sum`].
pub(super) fn sum_sq_dev<T: Real>(a: &[T], m: T) -> T {
    let mut acc = [T::zero(); 8];
    let mut chunks = a.chunks_exact(8);
    for ch in &mut chunks {
        for (s, &v) in acc.iter_mut().zip(ch) {
            let d = v - m;
            *s += d * d;
        }
    }
    let mut tail = T::zero();
    for &v in chunks.remainder() {
        let d = v - m;
        tail += d * d;
    }
    fold8(acc) + tail
}

/// The eight partial sums added pairwise.
fn fold8<T: Real>(a: [T; 8]) -> T {
    ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]))
}

/// Whether a product overwrites its destination or adds to it. `Add` with k no larger
/// than `gemm`'s depth block (the rank-r products here) rounds each element once,
/// fl(dst + Σ), as a separate product and `+=` would.
#[derive(Clone, Copy, PartialEq)]
pub(crate) enum Dst {
    Write,
    Add,
}

/// dst (m × n, row stride `dst_rs`) = lhs (m × k) · rhs (k × n), or dst += it
/// (`into`), strides in elements, single-threaded: the product candle's matmul computes
/// for these sizes (candle calls `gemm` with the same flags; `gemm`'s threads split rows
/// and columns, never the sum).
#[allow(clippy::too_many_arguments)]
pub(crate) fn product<T: Real>(
    into: Dst,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    dst_rs: usize,
    lhs: &[T],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[T],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    // every element addressed lies inside its slice
    assert!(m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst.len());
    assert!(m == 0 || k == 0 || (m - 1) * lhs_rs + (k - 1) * lhs_cs < lhs.len());
    assert!(k == 0 || n == 0 || (k - 1) * rhs_rs + (n - 1) * rhs_cs < rhs.len());
    // SAFETY: the checks above keep every read and write inside the slices; `dst` is
    // borrowed mutably, so it aliases neither input.
    #[allow(unsafe_code)]
    unsafe {
        gemm_raw(
            into,
            (m, n, k),
            dst.as_mut_ptr(),
            dst_rs,
            (lhs, lhs_rs, lhs_cs),
            (rhs, rhs_rs, rhs_cs),
            gemm::Parallelism::None,
        )
    }
}

/// `gemm` with candle's flags; `Dst::Add` reads dst (alpha 1), `Write` never reads it.
///
/// # Safety
/// dst must be valid for writes of every element (m × n, row stride `dst_rs`), and for
/// reads too with `Dst::Add`; lhs and rhs must hold every element their strides address.
#[allow(unsafe_code)]
unsafe fn gemm_raw<T: Real>(
    into: Dst,
    (m, n, k): (usize, usize, usize),
    dst: *mut T,
    dst_rs: usize,
    (lhs, lhs_rs, lhs_cs): (&[T], usize, usize),
    (rhs, rhs_rs, rhs_cs): (&[T], usize, usize),
    parallelism: gemm::Parallelism,
) {
    let (read_dst, alpha) = match into {
        Dst::Write => (false, T::zero()),
        Dst::Add => (true, T::one()),
    };
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        read_dst,
        lhs.as_ptr(),
        lhs_cs as isize,
        lhs_rs as isize,
        rhs.as_ptr(),
        rhs_cs as isize,
        rhs_rs as isize,
        alpha,
        T::one(),
        false,
        false,
        false,
        parallelism,
    )
}

/// What a new product's destination holds before the product is added to it.
#[derive(Clone, Copy)]
pub(crate) enum Start<'a, T> {
    /// Nothing: the product is written and the memory never read.
    Empty,
    /// Every row a copy of this one (a bias): dst = rows + lhs·rhs.
    Rows(&'a [T]),
}

/// A new row-major (m × n) matrix: lhs (m × k) · rhs (k × n) added to `start`, on
/// candle's matmul threads (`gemm` splits rows and columns between them, never a sum,
/// so the thread count cannot change a bit). What candle's matmul computes, without the
/// zero fill of its destination, and with a bias in the product's own pass rather than
/// a broadcast add of its own. With `Start::Empty` the values are candle's bit for bit;
/// with a bias, `gemm` adds each depth block's sum to the bias in turn, so the last bit
/// can differ from adding the bias after the product.
/// Operands as (elements, row stride, column stride).
pub(crate) fn product_new<T: Real>(
    (m, n, k): (usize, usize, usize),
    (lhs, lhs_rs, lhs_cs): (&[T], usize, usize),
    (rhs, rhs_rs, rhs_cs): (&[T], usize, usize),
    start: Start<'_, T>,
) -> Vec<T> {
    let len = m * n;
    let mut dst: Vec<T> = Vec::with_capacity(len);
    let into = match start {
        Start::Rows(row) => {
            assert_eq!(row.len(), n, "product_new: a start row of {} values for {n} columns", row.len());
            for _ in 0..m {
                dst.extend_from_slice(row);
            }
            Dst::Add
        }
        Start::Empty if k == 0 => {
            dst.resize(len, T::zero());
            return dst;
        }
        Start::Empty => Dst::Write,
    };
    if len == 0 || k == 0 {
        return dst;
    }
    assert!((m - 1) * lhs_rs + (k - 1) * lhs_cs < lhs.len(), "product_new: lhs too short");
    assert!((k - 1) * rhs_rs + (n - 1) * rhs_cs < rhs.len(), "product_new: rhs too short");
    let threads = candle_core::utils::get_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: dst has capacity for m·n elements, row stride n; with `Dst::Write` gemm
    // writes every one of them and reads none, with `Dst::Add` all are initialised
    // above. The asserts keep the reads of lhs and rhs inside their slices.
    #[allow(unsafe_code)]
    unsafe {
        gemm_raw(into, (m, n, k), dst.as_mut_ptr(), n, (lhs, lhs_rs, lhs_cs), (rhs, rhs_rs, rhs_cs), parallelism);
        dst.set_len(len);
    }
    dst
}

#[cfg(test)]
mod exp_tests {
    use super::exp_f32;

    /// Against f64's exp rounded to f32, over the whole range in small steps: at most 2 ulp
    /// apart where the result is a normal float, exactly 0 below the range, NaN kept.
    #[test]
    fn exp_f32_is_within_two_ulp() {
        let mut worst = 0u32;
        let mut x = -87.33f32;
        while x <= 88.72 {
            let want = (x as f64).exp() as f32;
            let got = exp_f32(x);
            let ulp = (got.to_bits() as i64 - want.to_bits() as i64).unsigned_abs() as u32;
            worst = worst.max(ulp);
            assert!(ulp <= 2, "exp({x}) = {got}, want {want} ({ulp} ulp)");
            x += 0.000_731;
        }
        assert!(worst > 0, "no rounding difference at all: the test did not exercise the polynomial");
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(-100.0), 0.0);
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(exp_f32(89.0), f32::INFINITY);
        assert_eq!(exp_f32(f32::INFINITY), f32::INFINITY);
    }
}

#[cfg(test)]
mod product_tests {
    use candle_core::{DType, Tensor};

    use super::testing::{on_threads, randn, rel_diff};
    use super::{product_new, Start};

    fn vec32(t: &Tensor) -> Vec<f32> {
        t.flatten_all().and_then(|t| t.to_vec1()).expect("to_vec1")
    }

    /// `product_new` without a start is candle's matmul bit for bit, on 1 and 3 threads,
    /// with the right operand read transposed in place (a linear layer's Wᵀ) and plain; a
    /// bias start equals the product plus the bias to rounding; empty sizes give empty or
    /// zero (k = 0) or bias-only results.
    #[test]
    fn product_new_is_candles_product_without_the_zero_fill() {
        for &(m, n, k) in &[(1280, 768, 768), (37, 65, 129), (1, 7, 3), (5, 1, 300)] {
            let x = randn(1, &[m, k], DType::F32);
            let w = randn(2, &[n, k], DType::F32); // (d_out, d_in), read as Wᵀ
            let b = randn(3, &[n], DType::F32);
            let want = x.matmul(&w.t().unwrap()).unwrap();
            let (xv, wv, bv) = (vec32(&x), vec32(&w), vec32(&b));
            for threads in [1, 3] {
                let got = on_threads(threads, || product_new((m, n, k), (&xv, k, 1), (&wv, 1, k), Start::Empty));
                assert_eq!(got, vec32(&want), "({m}, {n}, {k}) on {threads} threads");
            }
            let with_bias = product_new((m, n, k), (&xv, k, 1), (&wv, 1, k), Start::Rows(&bv));
            let with_bias = Tensor::from_vec(with_bias, (m, n), &candle_core::Device::Cpu).unwrap();
            let d = rel_diff(&with_bias, &want.broadcast_add(&b).unwrap());
            assert!(d < 1e-6, "({m}, {n}, {k}) with a bias: relative difference {d}");
            // W itself (k × n rows), read plainly
            let wk = randn(4, &[k, n], DType::F32);
            let got = product_new((m, n, k), (&xv, k, 1), (&vec32(&wk), n, 1), Start::Empty);
            assert_eq!(got, vec32(&x.matmul(&wk).unwrap()), "({m}, {n}, {k}) plain rhs");
        }
        assert_eq!(product_new::<f32>((3, 2, 0), (&[], 0, 1), (&[], 2, 1), Start::Empty), vec![0.0; 6]);
        assert_eq!(
            product_new::<f32>((2, 2, 0), (&[], 0, 1), (&[], 2, 1), Start::Rows(&[1.0, 2.0])),
            vec![1.0, 2.0, 1.0, 2.0]
        );
        assert!(product_new::<f64>((0, 4, 3), (&[], 3, 1), (&[0.0; 12], 4, 1), Start::Empty).is_empty());
    }
}

/// Test helpers shared by the fused ops' tests.
#[cfg(test)]
pub(crate) mod testing {
    use candle_core::{DType, Device, Tensor, Var};

    use crate::rng::SplitMix64;

    /// A seeded standard-normal tensor.
    pub fn randn(seed: u64, shape: &[usize], dtype: DType) -> Tensor {
        let t = SplitMix64::new(seed).normal_tensor(shape, DType::F64, &Device::Cpu).expect("randn");
        t.to_dtype(dtype).expect("to_dtype")
    }

    pub fn var(seed: u64, shape: &[usize], dtype: DType) -> Var {
        Var::from_tensor(&randn(seed, shape, dtype)).expect("var")
    }

    /// max |a − b| / max |b|: the normwise relative difference (0 when both vanish).
    pub fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
        assert_eq!(a.dims(), b.dims(), "shapes differ");
        let f = |t: &Tensor| -> Vec<f64> {
            t.to_dtype(DType::F64).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1()).expect("to_vec1")
        };
        let (a, b) = (f(a), f(b));
        let num = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        let den = b.iter().map(|y| y.abs()).fold(0.0, f64::max);
        assert!(num.is_finite(), "non-finite difference");
        if den == 0.0 {
            num
        } else {
            num / den
        }
    }

    /// The bits of an f32 tensor, for bit-identity checks.
    pub fn bits(t: &Tensor) -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("to_vec1");
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Asserts that two runs' tensors (as [`bits`]) are bit-identical, naming how many
    /// elements differ rather than printing them.
    pub fn assert_same_bits(a: &[Vec<u32>], b: &[Vec<u32>], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: tensor counts differ");
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert_eq!(x.len(), y.len(), "{what}: tensor {k} lengths differ");
            let n = x.iter().zip(y).filter(|(p, q)| p != q).count();
            assert!(n == 0, "{what}: tensor {k} differs in {n} of {} elements", x.len());
        }
    }

    /// Runs `f` in a rayon pool of `threads` threads.
    pub fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool").install(f)
    }

    /// Prints the best of `reps` timings of `f` (after one warm-up call), for the
    /// ignored timing tests.
    pub fn time(label: &str, reps: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<()> {
        f()?;
        let mut best = f64::INFINITY;
        for _ in 0..reps {
            let t = std::time::Instant::now();
            f()?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!("{label:36} {:8.3} ms", best * 1e3);
        Ok(())
    }
}
