//! Fused softmax over the last dimension on the CPU, with its backward pass: one op
//! forward (row max, exp, sum, scale), one forward-only op backward,
//! dx = y·(g − Σ g·y) per row. Rows run in parallel; each row is one task's, so the
//! result is bit-identical on any thread count.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::kernel::{dot, for_rows, row_len, slice, Real};

/// Softmax over the last dimension of a CPU f32/f64 tensor (the caller checks
/// [`super::kernel::supported`]).
pub(super) fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

/// y = softmax(x) over the last dimension.
struct Softmax;

impl Softmax {
    fn fwd<T: Real>(s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(s, l, "softmax")?;
        let c = row_len(l);
        let mut y = vec![T::zero(); x.len()];
        for_rows(&mut y, c, |r0, out| {
            for (yr, xr) in out.chunks_exact_mut(c).zip(x[r0 * c..].chunks_exact(c)) {
                row(xr, yr);
            }
        });
        Ok((T::to_cpu_storage_owned(y), l.shape().clone()))
    }
}

/// One row: y = exp(x − max x) / Σ exp(x − max x).
pub(super) fn row<T: Real>(x: &[T], y: &mut [T]) {
    let max = x.iter().fold(T::from_f64(f64::NEG_INFINITY), |m, &v| if v > m { v } else { m });
    for (o, &v) in y.iter_mut().zip(x) {
        *o = (v - max).exp();
    }
    let inv = T::one() / super::kernel::sum(y);
    for o in y.iter_mut() {
        *o *= inv;
    }
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "dmpel-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        match s {
            CpuStorage::F32(_) => Self::fwd::<f32>(s, l),
            CpuStorage::F64(_) => Self::fwd::<f64>(s, l),
            _ => candle_core::bail!("softmax: fused kernel takes f32 or f64, got {:?}", s.dtype()),
        }
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(y.apply_op2_no_bwd(&g.contiguous()?, &SoftmaxBwd)?))
    }
}

/// dx = y·(g − Σ g·y) per row; arg 1 y (the forward's result), arg 2 g (its gradient).
struct SoftmaxBwd;

impl SoftmaxBwd {
    fn fwd<T: Real>(sy: &CpuStorage, ly: &Layout, sg: &CpuStorage, lg: &Layout) -> Result<(CpuStorage, Shape)> {
        if ly.dims() != lg.dims() {
            candle_core::bail!("softmax backward: result is {:?}, its gradient {:?}", ly.dims(), lg.dims());
        }
        let y = slice::<T>(sy, ly, "softmax backward")?;
        let g = slice::<T>(sg, lg, "softmax backward")?;
        let c = row_len(ly);
        let mut dx = vec![T::zero(); y.len()];
        for_rows(&mut dx, c, |r0, out| {
            let rows = out.chunks_exact_mut(c).zip(y[r0 * c..].chunks_exact(c)).zip(g[r0 * c..].chunks_exact(c));
            for ((dr, yr), gr) in rows {
                let s = dot(gr, yr);
                for ((d, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
                    *d = yv * (gv - s);
                }
            }
        });
        Ok((T::to_cpu_storage_owned(dx), ly.shape().clone()))
    }
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "dmpel-softmax-last-dim-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => Self::fwd::<f32>(s1, l1, s2, l2),
            (CpuStorage::F64(_), CpuStorage::F64(_)) => Self::fwd::<f64>(s1, l1, s2, l2),
            _ => candle_core::bail!("softmax backward: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var, D};

    use super::super::kernel::testing::{assert_same_bits, bits, on_threads, randn, rel_diff, time, var};
    use super::super::softmax_composed as reference;
    use super::softmax_last_dim as fused;

    /// Shapes with leading batch dims and rows that are not a multiple of 8 or 16, and
    /// enough rows for several parallel tasks.
    const SHAPES: [&[usize]; 6] = [&[7], &[3, 5], &[2, 3, 17], &[4, 3, 50, 50], &[2, 1000, 33], &[1, 1, 1]];

    /// Σ y·w with fixed weights, so every gradient element is non-trivial.
    fn loss(y: &Tensor, w: &Tensor) -> Tensor {
        (y * w).and_then(|t| t.sum_all()).expect("loss")
    }

    fn grad(f: impl Fn(&Tensor) -> candle_core::Result<Tensor>, x: &Var, w: &Tensor) -> Tensor {
        let grads = loss(&f(x.as_tensor()).expect("forward"), w).backward().expect("backward");
        grads.get(x.as_tensor()).expect("x has no gradient").clone()
    }

    #[test]
    fn forward_matches_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let x = (randn(i as u64, shape, dtype) * 4.0).expect("scale");
                let d = rel_diff(&fused(&x).expect("fused"), &reference(&x).expect("reference"));
                let tol = if dtype == DType::F32 { 1e-6 } else { 1e-14 };
                assert!(d < tol, "{shape:?} {dtype:?}: forward differs by {d:e}");
            }
        }
    }

    #[test]
    fn forward_takes_non_contiguous_and_masked_input() {
        let x = randn(1, &[6, 9], DType::F32).t().expect("t"); // (9, 6), strided
        assert!(!x.is_contiguous());
        assert!(rel_diff(&fused(&x).expect("fused"), &reference(&x).expect("reference")) < 1e-6);
        // −inf entries (the attention mask) become exact zeros.
        let m = Tensor::new(&[[0f32, f32::NEG_INFINITY, 1.0], [f32::NEG_INFINITY, 2.0, 2.0]], &Device::Cpu).expect("m");
        let y: Vec<Vec<f32>> = fused(&m).expect("fused").to_vec2().expect("vec");
        assert_eq!((y[0][1], y[1][0]), (0.0, 0.0));
        assert!((y[1][1] - 0.5).abs() < 1e-7 && (y[0][0] + y[0][2] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn gradient_matches_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let x = Var::from_tensor(&(randn(i as u64, shape, dtype) * 3.0).expect("scale")).expect("var");
                let w = randn(100 + i as u64, shape, dtype);
                let d = rel_diff(&grad(fused, &x, &w), &grad(reference, &x, &w));
                let tol = if dtype == DType::F32 { 1e-5 } else { 1e-13 };
                assert!(d < tol, "{shape:?} {dtype:?}: gradient differs by {d:e}");
            }
        }
    }

    /// Central differences in f64 on a tiny case, against the fused backward.
    #[test]
    fn gradient_matches_finite_differences() {
        let x = var(7, &[2, 5], DType::F64);
        let w = randn(8, &[2, 5], DType::F64);
        let analytic: Vec<f64> = grad(fused, &x, &w).flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        let x0: Vec<f64> = x.flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        let f = |p: &[f64]| -> f64 {
            let t = Tensor::from_vec(p.to_vec(), (2, 5), &Device::Cpu).expect("t");
            loss(&fused(&t).expect("fused"), &w).to_scalar::<f64>().expect("scalar")
        };
        let eps = 1e-6;
        for i in 0..x0.len() {
            let (mut hi, mut lo) = (x0.clone(), x0.clone());
            hi[i] += eps;
            lo[i] -= eps;
            let numeric = (f(&hi) - f(&lo)) / (2.0 * eps);
            assert!(numeric.abs() > 1e-6, "element {i}: numeric gradient vanishes");
            assert!((analytic[i] - numeric).abs() < 1e-7, "element {i}: analytic {} numeric {numeric}", analytic[i]);
        }
    }

    /// The same input gives the same bits in the output and the gradient, on 1 and 4
    /// threads and on a rerun.
    #[test]
    fn deterministic_across_runs_and_threads() {
        let x = var(9, &[8, 300, 37], DType::F32);
        let w = randn(10, &[8, 300, 37], DType::F32);
        let run = || vec![bits(&fused(x.as_tensor()).expect("fused")), bits(&grad(fused, &x, &w))];
        let first = on_threads(1, run);
        assert_same_bits(&first, &on_threads(4, run), "1 vs 4 threads");
        assert_same_bits(&first, &on_threads(3, run), "1 vs 3 threads");
        assert_same_bits(&first, &run(), "rerun");
    }

    /// Composed vs fused forward+backward through candle's autograd (the loss and the
    /// gradient bookkeeping included), and the backward alone: composed tensor ops vs
    /// the fused op. The attention's shape in the `paper` preset, (B, H, L, L).
    #[test]
    #[ignore = "timing, run by hand"]
    fn timing() -> candle_core::Result<()> {
        let shape = [32, 8, 40, 40];
        let (x, w) = (var(1, &shape, DType::F32), randn(2, &shape, DType::F32));
        time("softmax composed fwd+bwd", 10, || {
            grad(reference, &x, &w);
            Ok(())
        })?;
        time("softmax fused fwd+bwd", 10, || {
            grad(fused, &x, &w);
            Ok(())
        })?;
        let y = fused(&x)?;
        time("softmax bwd, composed ops", 10, || {
            let s = (&w * &y)?.sum_keepdim(D::Minus1)?;
            (&y * w.broadcast_sub(&s)?).map(drop)
        })?;
        time("softmax bwd, fused op", 10, || y.apply_op2_no_bwd(&w, &super::SoftmaxBwd).map(drop))
    }
}
