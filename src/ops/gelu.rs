//! Fused GELU (tanh form, PyTorch's `approximate="tanh"`) on the CPU, with its backward
//! pass: y = 0.5·x·(1 + tanh u), u = k·(x + 0.044715·x³), k = sqrt(2/π), computed as
//! y = x·s with s = 0.5·(1 + tanh u) = 1 / (1 + e^(−2u)) (one `exp`, about 4× cheaper
//! than `tanh` here, and no cancellation where tanh u ≈ −1);
//! dy/dx = s + x·2s(1 − s)·k·(1 + 3·0.044715·x²). Element-wise, in parallel blocks:
//! bit-identical on any thread count.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::kernel::{for_rows, slice, Real};

const A: f64 = 0.044715;

/// GELU of a CPU f32/f64 tensor (the caller checks [`super::kernel::supported`]).
pub(super) fn gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

fn k() -> f64 {
    (2.0 / std::f64::consts::PI).sqrt()
}

struct Gelu;

impl Gelu {
    fn fwd<T: Real>(s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(s, l, "gelu")?;
        let (a, m2k, one) = (T::from_f64(A), T::from_f64(-2.0 * k()), T::one());
        let mut y = vec![T::zero(); x.len()];
        for_rows(&mut y, 1, |i0, out| {
            for (o, &v) in out.iter_mut().zip(&x[i0..]) {
                let s = one / (one + ((v * v * v * a + v) * m2k).exp());
                *o = v * s;
            }
        });
        Ok((T::to_cpu_storage_owned(y), l.shape().clone()))
    }
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "dmpel-gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        match s {
            CpuStorage::F32(_) => Self::fwd::<f32>(s, l),
            CpuStorage::F64(_) => Self::fwd::<f64>(s, l),
            _ => candle_core::bail!("gelu: fused kernel takes f32 or f64, got {:?}", s.dtype()),
        }
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &GeluBwd)?))
    }
}

/// dx = g·gelu′(x); arg 1 x, arg 2 g.
struct GeluBwd;

impl GeluBwd {
    fn fwd<T: Real>(sx: &CpuStorage, lx: &Layout, sg: &CpuStorage, lg: &Layout) -> Result<(CpuStorage, Shape)> {
        if lx.dims() != lg.dims() {
            candle_core::bail!("gelu backward: input is {:?}, the gradient {:?}", lx.dims(), lg.dims());
        }
        let x = slice::<T>(sx, lx, "gelu backward")?;
        let g = slice::<T>(sg, lg, "gelu backward")?;
        let (a, a3, k, m2k, two, one) = (
            T::from_f64(A),
            T::from_f64(3.0 * A),
            T::from_f64(k()),
            T::from_f64(-2.0 * k()),
            T::from_f64(2.0),
            T::one(),
        );
        let mut dx = vec![T::zero(); x.len()];
        for_rows(&mut dx, 1, |i0, out| {
            for ((d, &v), &gv) in out.iter_mut().zip(&x[i0..]).zip(&g[i0..]) {
                // ds/du = 2s(1 − s)
                let v2 = v * v;
                let s = one / (one + ((v2 * v * a + v) * m2k).exp());
                let du = k * (one + a3 * v2);
                *d = gv * (s + v * two * s * (one - s) * du);
            }
        });
        Ok((T::to_cpu_storage_owned(dx), lx.shape().clone()))
    }
}

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "dmpel-gelu-tanh-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => Self::fwd::<f32>(s1, l1, s2, l2),
            (CpuStorage::F64(_), CpuStorage::F64(_)) => Self::fwd::<f64>(s1, l1, s2, l2),
            _ => candle_core::bail!("gelu backward: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var};

    use super::super::gelu_composed as reference;
    use super::super::kernel::testing::{assert_same_bits, bits, on_threads, randn, rel_diff, time, var};
    use super::gelu as fused;

    const SHAPES: [&[usize]; 5] = [&[7], &[3, 5], &[2, 3, 17], &[32, 10, 1024], &[1]];

    fn grad(f: impl Fn(&Tensor) -> candle_core::Result<Tensor>, x: &Var, w: &Tensor) -> Tensor {
        let y = f(x.as_tensor()).expect("forward");
        let store = (y * w).and_then(|t| t.sum_all()).and_then(|t| t.backward()).expect("backward");
        store.get(x.as_tensor()).expect("x has no gradient").clone()
    }

    #[test]
    fn forward_matches_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let x = (randn(i as u64, shape, dtype) * 3.0).expect("scale");
                let d = rel_diff(&fused(&x).expect("fused"), &reference(&x).expect("reference"));
                let tol = if dtype == DType::F32 { 1e-6 } else { 1e-14 };
                assert!(d < tol, "{shape:?} {dtype:?}: forward differs by {d:e}");
            }
        }
    }

    /// Large |x|: e^(−2u) overflows to inf or underflows to 0, and y, dy/dx stay finite
    /// (−0 and 0 below, x and 1 above).
    #[test]
    fn extreme_inputs_stay_finite() {
        let vals = [-1e4f32, -100.0, -20.0, -5.0, 0.0, 5.0, 20.0, 100.0, 1e4];
        let x = Var::from_tensor(&Tensor::new(&vals, &Device::Cpu).expect("x")).expect("var");
        let w = Tensor::ones(vals.len(), DType::F32, &Device::Cpu).expect("w");
        let y: Vec<f32> = fused(&x).and_then(|t| t.to_vec1()).expect("fused");
        let r: Vec<f32> = reference(&x).and_then(|t| t.to_vec1()).expect("reference");
        let d: Vec<f32> = grad(fused, &x, &w).to_vec1().expect("grad");
        for i in 0..vals.len() {
            assert!(y[i].is_finite() && d[i].is_finite(), "x = {}: y {} dy/dx {}", vals[i], y[i], d[i]);
            assert!((y[i] - r[i]).abs() <= 1e-6 * r[i].abs().max(1.0), "x = {}: {} vs {}", vals[i], y[i], r[i]);
        }
        assert_eq!((y[0], d[0], y[8], d[8]), (0.0, 0.0, 1e4, 1.0));
    }

    #[test]
    fn gradient_matches_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let x = Var::from_tensor(&(randn(i as u64, shape, dtype) * 3.0).expect("scale")).expect("var");
                let w = randn(50 + i as u64, shape, dtype);
                let d = rel_diff(&grad(fused, &x, &w), &grad(reference, &x, &w));
                let tol = if dtype == DType::F32 { 1e-5 } else { 1e-13 };
                assert!(d < tol, "{shape:?} {dtype:?}: gradient differs by {d:e}");
            }
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let x = var(5, &[11], DType::F64);
        let w = randn(6, &[11], DType::F64);
        let analytic: Vec<f64> = grad(fused, &x, &w).to_vec1().expect("vec");
        let x0: Vec<f64> = x.to_vec1().expect("vec");
        let f = |p: &[f64]| -> f64 {
            let t = Tensor::from_vec(p.to_vec(), p.len(), &Device::Cpu).expect("t");
            (fused(&t).expect("fused") * &w).and_then(|t| t.sum_all()).and_then(|t| t.to_scalar()).expect("loss")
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

    #[test]
    fn deterministic_across_runs_and_threads() {
        let x = var(7, &[4, 100, 333], DType::F32);
        let w = randn(8, &[4, 100, 333], DType::F32);
        let run = || vec![bits(&fused(x.as_tensor()).expect("fused")), bits(&grad(fused, &x, &w))];
        let first = on_threads(1, run);
        assert_same_bits(&first, &on_threads(4, run), "1 vs 4 threads");
        assert_same_bits(&first, &run(), "rerun");
    }

    /// As softmax's timing; the shapes of the `paper` preset's MLP and head.
    #[test]
    #[ignore = "timing, run by hand"]
    fn timing() -> candle_core::Result<()> {
        for shape in [[32, 40, 1024], [32, 10, 256]] {
            let (x, w) = (var(1, &shape, DType::F32), randn(2, &shape, DType::F32));
            println!("{shape:?}");
            time("gelu composed fwd+bwd", 10, || {
                grad(reference, &x, &w);
                Ok(())
            })?;
            time("gelu fused fwd+bwd", 10, || {
                grad(fused, &x, &w);
                Ok(())
            })?;
            time("gelu bwd, composed ops", 10, || {
                let (k, x) = ((2.0 / std::f64::consts::PI).sqrt(), x.as_tensor());
                let x2 = x.sqr()?;
                let t = (((&x2 * x)? * 0.044715)? + x)?.affine(k, 0.0)?.tanh()?;
                let dt = ((t.sqr()?.neg()? + 1.0)? * x2.affine(3.0 * 0.044715 * k, k)?)?;
                ((((t + 1.0)? + (x * dt)?)? * 0.5)? * &w).map(drop)
            })?;
            time("gelu bwd, fused op", 10, || x.apply_op2_no_bwd(&w, &super::GeluBwd).map(drop))?;
        }
        Ok(())
    }
}
