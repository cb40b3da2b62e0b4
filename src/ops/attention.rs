//! Fused block-causal attention on the CPU, with its backward pass: for (B, L, dim)
//! queries, keys and values split into `heads` heads, each head's
//! softmax(q·kᵀ/√hd + mask)·v, the heads merged back into (B, L, dim). One op forward,
//! one forward-only op backward (which recomputes the probabilities from q and k rather
//! than keeping them).
//!
//! The composed form (head split, transposed copies, a (B, H, L, L) score tensor, mask,
//! softmax, merge) makes about twenty graph nodes per layer, and candle's backward pass
//! materialises a zero tensor and a sum for every node's gradient and runs its batched
//! products one small `gemm` call after another on the matrix-product threads. Here each
//! batch element is one task (the tasks in parallel), a head's operands are copied out
//! as the composed form copies them (small, per task), nothing of size (B, H, L, L) is
//! kept, and the backward pass has three gradients to accumulate.
//!
//! The arithmetic is the composed form's, step for step: the same matrix products (same
//! sizes, operand layouts and `gemm` calls as candle's matmul and its backward), the scale
//! applied after the product as candle's `affine` does, the mask added, the fused
//! softmax's own row function and its backward's row rule, the same zero-plus-gradient
//! sums. So output and gradients are bit-identical to the composed form (the tests check
//! it), on any thread count (each batch element is one task, each product
//! single-threaded). The operand layouts matter: `gemm` reading the same values through
//! other strides rounded differently at some head widths.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::kernel::{dot, product, slice, Dst, Real};

/// Sizes of one application: heads and tokens per step (the mask's block size).
#[derive(Clone, Copy, Debug)]
struct Sizes {
    heads: usize,
    tokens_per_step: usize,
}

/// The attention of (B, L, dim) q, k, v on the CPU (f32 or f64; the caller checks
/// [`super::kernel::supported`] and the shapes).
pub(super) fn block_causal_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    tokens_per_step: usize,
) -> Result<Tensor> {
    let op = Attention(Sizes { heads, tokens_per_step });
    q.contiguous()?.apply_op3_arc(&k.contiguous()?, &v.contiguous()?, std::sync::Arc::new(Box::new(op)))
}

/// Whether the shapes fit: q, k, v all (B, L, dim), dim a multiple of `heads`, L a
/// multiple of `tokens_per_step`.
pub(super) fn fits(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, tokens_per_step: usize) -> bool {
    let d = q.dims();
    d.len() == 3
        && k.dims() == d
        && v.dims() == d
        && heads > 0
        && tokens_per_step > 0
        && d[2].is_multiple_of(heads)
        && d[1].is_multiple_of(tokens_per_step)
}

/// The three inputs as slices with their sizes.
struct Inputs<'a, T> {
    q: &'a [T],
    k: &'a [T],
    v: &'a [T],
    b: usize,
    l: usize,
    dim: usize,
}

impl<'a, T: Real> Inputs<'a, T> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        s1: &'a CpuStorage,
        l1: &Layout,
        s2: &'a CpuStorage,
        l2: &Layout,
        s3: &'a CpuStorage,
        l3: &Layout,
        op: &'static str,
    ) -> Result<Self> {
        let d = l1.dims();
        if d.len() != 3 || l2.dims() != d || l3.dims() != d {
            candle_core::bail!("{op}: q, k, v must all be (B, L, dim), got {:?}, {:?}, {:?}", d, l2.dims(), l3.dims());
        }
        let (q, k, v) = (slice::<T>(s1, l1, op)?, slice::<T>(s2, l2, op)?, slice::<T>(s3, l3, op)?);
        Ok(Inputs { q, k, v, b: d[0], l: d[1], dim: d[2] })
    }
}

/// One head of one batch element, copied out contiguously as the composed form's head
/// split copies it: q_h, v_h (L × hd) and k_hᵀ (hd × L).
struct Head<T> {
    q: Vec<T>,
    v: Vec<T>,
    kt: Vec<T>,
}

impl<T: Real> Head<T> {
    fn new(x: &Inputs<T>, batch: usize, head: usize, hd: usize) -> Self {
        let (l, dim) = (x.l, x.dim);
        let base = batch * l * dim + head * hd;
        let (q, v) = (head_rows(x.q, base, l, dim, hd), head_rows(x.v, base, l, dim, hd));
        // k_hᵀ (hd × L): row c holds column c of the head's keys
        let mut kt = vec![T::zero(); hd * l];
        for i in 0..l {
            let row = &x.k[base + i * dim..base + i * dim + hd];
            for (c, &v) in row.iter().enumerate() {
                kt[c * l + i] = v;
            }
        }
        Head { q, v, kt }
    }

    /// The probabilities (L × L) into `p`: q_h·k_hᵀ, scaled as candle's `affine` (v·s + 0),
    /// the mask added (0 where key j's step ≤ query i's step, −∞ elsewhere), the fused
    /// softmax's row function.
    /// `s` is the task's (L × L) scratch for the scores.
    fn probabilities(&self, l: usize, hd: usize, n: usize, s: &mut [T], p: &mut [T]) {
        product(Dst::Write, l, l, hd, s, l, &self.q, hd, 1, &self.kt, l, 1);
        let scale = T::from_f64(1.0 / (hd as f64).sqrt());
        let neg_inf = T::from_f64(f64::NEG_INFINITY);
        for (i, (srow, prow)) in s.chunks_exact_mut(l).zip(p.chunks_exact_mut(l)).enumerate() {
            let visible = (i / n + 1) * n; // keys of steps ≤ i's step
            for (j, v) in srow.iter_mut().enumerate() {
                let mask = if j < visible { T::zero() } else { neg_inf };
                *v = (*v * scale + T::zero()) + mask;
            }
            super::softmax::row(srow, prow);
        }
    }
}

/// One head's (L × hd) rows of a batch element's (L × dim) block starting at `base`,
/// copied out contiguously.
fn head_rows<T: Real>(a: &[T], base: usize, l: usize, dim: usize, hd: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(l * hd);
    for i in 0..l {
        out.extend_from_slice(&a[base + i * dim..base + i * dim + hd]);
    }
    out
}

/// Writes a head's (L × hd) rows into its columns of a batch element's (L × dim) block.
fn scatter<T: Real>(src: &[T], dst: &mut [T], head: usize, hd: usize, dim: usize) {
    for (row, out) in src.chunks_exact(hd).zip(dst.chunks_exact_mut(dim)) {
        out[head * hd..(head + 1) * hd].copy_from_slice(row);
    }
}

/// Forward: (B, L, dim) out, each batch element one task.
struct Attention(Sizes);

impl Attention {
    #[allow(clippy::too_many_arguments)]
    fn fwd<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = Inputs::<T>::new(s1, l1, s2, l2, s3, l3, "attention")?;
        let Sizes { heads, tokens_per_step: n } = self.0;
        let (l, dim) = (x.l, x.dim);
        let hd = dim / heads;
        let mut out = vec![T::zero(); x.b * l * dim];
        out.par_chunks_mut((l * dim).max(1)).enumerate().for_each(|(b, ob)| {
            let (mut s, mut p) = (vec![T::zero(); l * l], vec![T::zero(); l * l]);
            let mut o = vec![T::zero(); l * hd];
            for h in 0..heads {
                let head = Head::new(&x, b, h, hd);
                head.probabilities(l, hd, n, &mut s, &mut p);
                product(Dst::Write, l, hd, l, &mut o, hd, &p, l, 1, &head.v, hd, 1);
                scatter(&o, ob, h, hd, dim);
            }
        });
        Ok((T::to_cpu_storage_owned(out), l1.shape().clone()))
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "dmpel-block-causal-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd::<f32>(s1, l1, s2, l2, s3, l3),
            CpuStorage::F64(_) => self.fwd::<f64>(s1, l1, s2, l2, s3, l3),
            _ => candle_core::bail!("attention: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = AttentionBwd { sizes: self.0, grad: grad.contiguous()? };
        let g = q.apply_op3_no_bwd(k, v, &op)?; // (B, 3, L, dim)
        let part = |i: usize| g.narrow(1, i, 1).and_then(|t| t.squeeze(1));
        Ok((Some(part(0)?), Some(part(1)?), Some(part(2)?)))
    }
}

/// Backward: (B, 3, L, dim) holding dq, dk, dv; args q, k, v; the output's gradient
/// travels in the op.
struct AttentionBwd {
    sizes: Sizes,
    grad: Tensor,
}

impl AttentionBwd {
    #[allow(clippy::too_many_arguments)]
    fn fwd<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = Inputs::<T>::new(s1, l1, s2, l2, s3, l3, "attention backward")?;
        let (gs, gl) = self.grad.storage_and_layout();
        let candle_core::Storage::Cpu(gs) = &*gs else {
            candle_core::bail!("attention backward: the gradient is not on the CPU")
        };
        if gl.dims() != l1.dims() {
            candle_core::bail!("attention backward: output gradient {:?}, inputs {:?}", gl.dims(), l1.dims());
        }
        let go = slice::<T>(gs, gl, "attention backward")?;
        let Sizes { heads, tokens_per_step: n } = self.sizes;
        let (l, dim) = (x.l, x.dim);
        let hd = dim / heads;
        let mut out = vec![T::zero(); x.b * 3 * l * dim];
        let scale = T::from_f64(1.0 / (hd as f64).sqrt());
        out.par_chunks_mut((3 * l * dim).max(1)).enumerate().for_each(|(b, ob)| {
            let (dq, rest) = ob.split_at_mut(l * dim);
            let (dk, dv) = rest.split_at_mut(l * dim);
            let (mut s, mut p) = (vec![T::zero(); l * l], vec![T::zero(); l * l]);
            let mut dp = vec![T::zero(); l * l];
            let mut o = vec![T::zero(); l * hd];
            let mut dkt = vec![T::zero(); hd * l];
            for h in 0..heads {
                let head = Head::new(&x, b, h, hd);
                head.probabilities(l, hd, n, &mut s, &mut p);
                // the output's gradient in the head's layout
                let base = b * l * dim + h * hd;
                let g = head_rows(go, base, l, dim, hd);
                // dP = dO·v_hᵀ, dv = Pᵀ·dO (candle's matmul backward: grad·rhsᵀ, lhsᵀ·grad)
                product(Dst::Write, l, l, hd, &mut dp, l, &g, hd, 1, &head.v, 1, hd);
                product(Dst::Write, l, hd, l, &mut o, hd, &p, 1, l, &g, hd, 1);
                scatter(&o, dv, h, hd, dim);
                // dS = P ⊙ (dP − Σ dP·P) (the fused softmax's backward), through the mask's
                // add (0 + g) and the scale's affine (g·s + 0)
                for (prow, grow) in p.chunks_exact(l).zip(dp.chunks_exact_mut(l)) {
                    let r = dot(grow, prow);
                    for (g, &y) in grow.iter_mut().zip(prow) {
                        *g = (T::zero() + y * (*g - r)) * scale + T::zero();
                    }
                }
                // dq = dS·(k_hᵀ)ᵀ, d(k_hᵀ) = q_hᵀ·dS, transposed back into dk
                product(Dst::Write, l, hd, l, &mut o, hd, &dp, l, 1, &head.kt, 1, l);
                scatter(&o, dq, h, hd, dim);
                product(Dst::Write, hd, l, l, &mut dkt, l, &head.q, 1, hd, &dp, l, 1);
                for (i, row) in dk.chunks_exact_mut(dim).enumerate() {
                    for c in 0..hd {
                        row[h * hd + c] = dkt[c * l + i];
                    }
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((x.b, 3, l, dim))))
    }
}

impl CustomOp3 for AttentionBwd {
    fn name(&self) -> &'static str {
        "dmpel-block-causal-attention-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd::<f32>(s1, l1, s2, l2, s3, l3),
            CpuStorage::F64(_) => self.fwd::<f64>(s1, l1, s2, l2, s3, l3),
            _ => candle_core::bail!("attention backward: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var};

    use super::super::kernel::testing::{assert_same_bits, bits, on_threads, randn, rel_diff, time, var};
    use super::super::{attention_composed as reference, block_causal_attention};

    /// (B, L, dim, heads, tokens per step): the `cpu` and `paper` presets' layers (fewer
    /// samples), odd head widths, one token per step (plain causal), one step.
    const CASES: [(usize, usize, usize, usize, usize); 6] =
        [(3, 40, 64, 4, 4), (2, 40, 768, 8, 4), (2, 9, 10, 5, 3), (3, 5, 6, 3, 1), (1, 4, 8, 2, 4), (4, 12, 24, 1, 4)];

    fn fused(q: &Tensor, k: &Tensor, v: &Tensor, h: usize, n: usize) -> candle_core::Result<Tensor> {
        block_causal_attention(q, k, v, h, n)
    }

    type Attn = fn(&Tensor, &Tensor, &Tensor, usize, usize) -> candle_core::Result<Tensor>;

    /// Output and the gradients of q, k, v of Σ out·w.
    fn run(f: Attn, qkv: &[Var; 3], w: &Tensor, h: usize, n: usize) -> Vec<Tensor> {
        let [q, k, v] = qkv;
        let out = f(q.as_tensor(), k.as_tensor(), v.as_tensor(), h, n).expect("forward");
        let grads = (&out * w).and_then(|t| t.sum_all()).and_then(|l| l.backward()).expect("backward");
        let mut ts = vec![out];
        ts.extend(qkv.iter().map(|x| grads.get(x.as_tensor()).expect("no gradient").clone()));
        ts
    }

    fn inputs(seed: u64, shape: &[usize], dtype: DType) -> ([Var; 3], Tensor) {
        let s = seed * 10;
        ([var(s, shape, dtype), var(s + 1, shape, dtype), var(s + 2, shape, dtype)], randn(s + 3, shape, dtype))
    }

    /// f32: the output and every gradient are the composed form's, bit for bit.
    #[test]
    fn bit_identical_to_composed() {
        for (i, &(b, l, dim, h, n)) in CASES.iter().enumerate() {
            let (qkv, w) = inputs(i as u64, &[b, l, dim], DType::F32);
            let f: Vec<Vec<u32>> = run(fused, &qkv, &w, h, n).iter().map(bits).collect();
            let r: Vec<Vec<u32>> = run(reference, &qkv, &w, h, n).iter().map(bits).collect();
            assert_same_bits(&f, &r, &format!("case {i} (out, dq, dk, dv)"));
        }
    }

    #[test]
    fn f64_matches_composed() {
        for (i, &(b, l, dim, h, n)) in CASES.iter().enumerate() {
            let (qkv, w) = inputs(20 + i as u64, &[b, l, dim], DType::F64);
            for (k, (f, r)) in run(fused, &qkv, &w, h, n).iter().zip(run(reference, &qkv, &w, h, n)).enumerate() {
                let d = rel_diff(f, &r);
                assert!(d < 1e-14, "case {i} tensor {k}: differs by {d:e}");
            }
        }
    }

    /// The mask: a query's output ignores keys and values of later steps.
    #[test]
    fn later_steps_are_invisible() {
        let (qkv, _) = inputs(40, &[1, 8, 6], DType::F32);
        let [q, k, v] = &qkv;
        let out = fused(q.as_tensor(), k.as_tensor(), v.as_tensor(), 2, 4).expect("fused");
        // change keys and values of the second step (tokens 4..8)
        let bump = |t: &Tensor| {
            let head = t.narrow(1, 0, 4).expect("first step");
            Tensor::cat(&[head, (t.narrow(1, 4, 4).expect("second") + 3.0).expect("bump")], 1).expect("cat")
        };
        let out2 = fused(q.as_tensor(), &bump(k.as_tensor()), &bump(v.as_tensor()), 2, 4).expect("fused");
        let first = |t: &Tensor| bits(&t.narrow(1, 0, 4).expect("first step"));
        assert_eq!(first(&out), first(&out2), "the first step saw the second");
        assert_ne!(bits(&out), bits(&out2), "the second step ignored its own keys");
    }

    /// Central differences in f64 on a tiny case, against the fused backward.
    #[test]
    fn gradient_matches_finite_differences() {
        let shape = [1, 4, 4];
        let (qkv, w) = inputs(50, &shape, DType::F64);
        let analytic: Vec<Vec<f64>> = run(fused, &qkv, &w, 2, 2)[1..]
            .iter()
            .map(|g| g.flatten_all().and_then(|t| t.to_vec1()).expect("vec"))
            .collect();
        let x0: Vec<Vec<f64>> = qkv.iter().map(|x| x.flatten_all().and_then(|t| t.to_vec1()).expect("vec")).collect();
        let loss = |xs: &[Vec<f64>]| -> f64 {
            let t = |i: usize| Tensor::from_vec(xs[i].clone(), &shape, &Device::Cpu).expect("t");
            let out = fused(&t(0), &t(1), &t(2), 2, 2).expect("fused");
            (out * &w).and_then(|o| o.sum_all()).and_then(|s| s.to_scalar::<f64>()).expect("loss")
        };
        let eps = 1e-6;
        for which in 0..3 {
            for i in 0..x0[which].len() {
                let (mut hi, mut lo) = (x0.clone(), x0.clone());
                hi[which][i] += eps;
                lo[which][i] -= eps;
                let numeric = (loss(&hi) - loss(&lo)) / (2.0 * eps);
                let a = analytic[which][i];
                assert!((a - numeric).abs() < 1e-7, "input {which} element {i}: analytic {a} numeric {numeric}");
            }
        }
    }

    #[test]
    fn deterministic_across_runs_and_threads() {
        let (qkv, w) = inputs(60, &[5, 40, 64], DType::F32);
        let go = || run(fused, &qkv, &w, 4, 4).iter().map(bits).collect::<Vec<_>>();
        let first = on_threads(1, go);
        assert_same_bits(&first, &on_threads(3, go), "1 vs 3 threads");
        assert_same_bits(&first, &go(), "rerun");
    }

    #[test]
    fn bad_shapes_are_refused() {
        let t = |s: &[usize]| Tensor::zeros(s, DType::F32, &Device::Cpu).expect("t");
        let (a, b) = (t(&[2, 8, 6]), t(&[2, 8, 4]));
        for (q, k, h, n) in [(&a, &b, 2, 4), (&a, &a, 4, 4), (&a, &a, 2, 3), (&a, &a, 0, 4)] {
            let e = fused(q, k, &a, h, n).expect_err("accepted");
            assert!(e.to_string().contains("attention"), "{e}");
        }
    }

    /// Composed vs fused forward+backward through candle's autograd, the `paper` preset's
    /// layer (B 32, L 40, dim 768, 8 heads).
    #[test]
    #[ignore = "timing, run by hand"]
    fn timing() -> candle_core::Result<()> {
        let (qkv, w) = inputs(70, &[32, 40, 768], DType::F32);
        time("attention composed fwd+bwd", 10, || {
            run(reference, &qkv, &w, 8, 4);
            Ok(())
        })?;
        time("attention fused fwd+bwd", 10, || {
            run(fused, &qkv, &w, 8, 4);
            Ok(())
        })
    }
}
