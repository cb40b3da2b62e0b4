//! Fused layer norm over the last dimension on the CPU, with its backward pass. Forward:
//! per row mean, biased variance, x̂ = (x − mean)/σ with σ = sqrt(var + eps),
//! y = x̂·γ + β. Backward, one forward-only op over x, γ and the output gradient g:
//! dx = (1/σ)·(gγ − mean(gγ) − x̂·mean(gγ·x̂)) per row, dγ = Σ_rows g·x̂, dβ = Σ_rows g;
//! x̂ is recomputed from x rather than stored.
//!
//! Rows run in parallel. dγ and dβ are sums over rows: each task sums its own rows in
//! order, and the tasks' partial sums are added in task order, with tasks of a size fixed
//! by the row length ([`rows_per_task`]), so the gradients are bit-identical on any
//! thread count.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::kernel::{dot, rows_per_task, slice, sum, sum_sq_dev, Real};

/// Layer norm of a CPU f32/f64 x (..., C) with gamma (C) and beta (C) (the caller checks
/// [`super::kernel::supported`] and the shapes).
pub(super) fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3_arc(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        std::sync::Arc::new(Box::new(LayerNorm { eps })),
    )
}

/// Whether gamma and beta are plain (C) vectors for x (..., C): what the fused op takes.
pub(super) fn fits(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> bool {
    let c = x.dims().last().copied();
    x.rank() >= 1 && c.is_some_and(|c| c > 0 && gamma.dims() == [c] && beta.dims() == [c])
}

/// Mean and 1/σ of one row.
fn stats<T: Real>(x: &[T], eps: T) -> (T, T) {
    let n = T::from_f64(x.len() as f64);
    let mean = sum(x) / n;
    let var = sum_sq_dev(x, mean) / n;
    (mean, T::one() / (var + eps).sqrt())
}

/// y = layer_norm(x)·γ + β; args x (..., C), γ (C), β (C).
struct LayerNorm {
    eps: f64,
}

impl LayerNorm {
    fn fwd<T: Real>(
        &self,
        (sx, lx): (&CpuStorage, &Layout),
        (sg, lg): (&CpuStorage, &Layout),
        (sb, lb): (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(sx, lx, "layer_norm")?;
        let gamma = slice::<T>(sg, lg, "layer_norm")?;
        let beta = slice::<T>(sb, lb, "layer_norm")?;
        let c = gamma.len();
        if c == 0 || beta.len() != c || lx.dims().last() != Some(&c) {
            candle_core::bail!("layer_norm: x {:?}, gamma {:?}, beta {:?}", lx.dims(), lg.dims(), lb.dims());
        }
        let eps = T::from_f64(self.eps);
        let mut y = vec![T::zero(); x.len()];
        super::kernel::for_rows(&mut y, c, |r0, out| {
            for (yr, xr) in out.chunks_exact_mut(c).zip(x[r0 * c..].chunks_exact(c)) {
                let (mean, rstd) = stats(xr, eps);
                for (((o, &v), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
                    *o = (v - mean) * rstd * g + b;
                }
            }
        });
        Ok((T::to_cpu_storage_owned(y), lx.shape().clone()))
    }
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "dmpel-layer-norm"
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
        match (s1, s2, s3) {
            (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => {
                self.fwd::<f32>((s1, l1), (s2, l2), (s3, l3))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => {
                self.fwd::<f64>((s1, l1), (s2, l2), (s3, l3))
            }
            _ => candle_core::bail!("layer_norm: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }

    /// dγ and dβ are computed only when gamma or beta can carry a gradient (a Var, or
    /// computed from one); frozen weights cost nothing.
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let params = gamma.track_op() || beta.track_op();
        let op = LayerNormBwd { eps: self.eps, params };
        let out = x.apply_op3_no_bwd(gamma, &g.contiguous()?, &op)?; // (rows [+ 2], C)
        let (rows, c) = out.dims2()?;
        let n = if params { rows - 2 } else { rows };
        let dx = out.narrow(0, 0, n)?.reshape(x.shape())?;
        let (dg, db) = if params {
            let dg = out.narrow(0, n, 1)?.reshape(c)?;
            let db = out.narrow(0, n + 1, 1)?.reshape(c)?;
            (gamma.track_op().then_some(dg), beta.track_op().then_some(db))
        } else {
            (None, None)
        };
        Ok((x.track_op().then_some(dx), dg, db))
    }
}

/// The backward pass; args x (..., C), γ (C), g (..., C). Result (rows, C) of dx, with
/// two more rows dγ and dβ when `params`.
struct LayerNormBwd {
    eps: f64,
    params: bool,
}

impl LayerNormBwd {
    fn fwd<T: Real>(
        &self,
        (sx, lx): (&CpuStorage, &Layout),
        (sg, lg): (&CpuStorage, &Layout),
        (sd, ld): (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(sx, lx, "layer_norm backward")?;
        let gamma = slice::<T>(sg, lg, "layer_norm backward")?;
        let g = slice::<T>(sd, ld, "layer_norm backward")?;
        let c = gamma.len();
        if c == 0 || lx.dims() != ld.dims() || lx.dims().last() != Some(&c) {
            candle_core::bail!("layer_norm backward: x {:?}, gamma {:?}, grad {:?}", lx.dims(), lg.dims(), ld.dims());
        }
        let rows = x.len() / c;
        let eps = T::from_f64(self.eps);
        let inv_c = T::one() / T::from_f64(c as f64);
        let extra = if self.params { 2 } else { 0 };
        let mut out = vec![T::zero(); (rows + extra) * c];
        let (dx, params) = out.split_at_mut(rows * c);
        let per = rows_per_task(c);
        // One task per `per` rows: its dx rows, and (when asked) its partial Σ g·x̂, Σ g.
        let partials: Vec<Vec<T>> = dx
            .par_chunks_mut(per * c)
            .enumerate()
            .map(|(i, chunk)| {
                let r0 = i * per;
                let mut part = if self.params { vec![T::zero(); 2 * c] } else { Vec::new() };
                let mut gg = vec![T::zero(); c]; // g·γ of one row
                let rows = chunk.chunks_exact_mut(c).zip(x[r0 * c..].chunks_exact(c)).zip(g[r0 * c..].chunks_exact(c));
                for ((dr, xr), gr) in rows {
                    let (mean, rstd) = stats(xr, eps);
                    for ((p, &gv), &w) in gg.iter_mut().zip(gr).zip(gamma) {
                        *p = gv * w;
                    }
                    // dr holds x̂ for the moment.
                    for (d, &v) in dr.iter_mut().zip(xr) {
                        *d = (v - mean) * rstd;
                    }
                    let a = sum(&gg) * inv_c;
                    let b = dot(&gg, dr) * inv_c;
                    if self.params {
                        let (pg, pb) = part.split_at_mut(c);
                        for (((sg, sb), &xh), &gv) in pg.iter_mut().zip(pb.iter_mut()).zip(dr.iter()).zip(gr) {
                            *sg += gv * xh;
                            *sb += gv;
                        }
                    }
                    for (d, &p) in dr.iter_mut().zip(&gg) {
                        *d = rstd * (p - a - *d * b);
                    }
                }
                part
            })
            .collect();
        // Partial sums in task order (collect keeps it).
        for part in &partials {
            for (s, &v) in params.iter_mut().zip(part) {
                *s += v;
            }
        }
        Ok((T::to_cpu_storage_owned(out), Shape::from((rows + extra, c))))
    }
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "dmpel-layer-norm-bwd"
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
        match (s1, s2, s3) {
            (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => {
                self.fwd::<f32>((s1, l1), (s2, l2), (s3, l3))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => {
                self.fwd::<f64>((s1, l1), (s2, l2), (s3, l3))
            }
            _ => candle_core::bail!("layer_norm backward: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var, D};

    use super::super::kernel::testing::{assert_same_bits, bits, on_threads, randn, rel_diff, time};
    use super::super::layer_norm_composed as reference;
    use super::layer_norm as fused;

    const EPS: f64 = 1e-5;

    /// Shapes with leading batch dims, C not a multiple of 8 or 16, and enough rows for
    /// several parallel tasks (and for a partial last task).
    const SHAPES: [&[usize]; 6] = [&[7], &[3, 5], &[2, 3, 17], &[4, 50, 64], &[2, 1000, 33], &[3, 700, 768]];

    type LnFn = fn(&Tensor, &Tensor, &Tensor, f64) -> candle_core::Result<Tensor>;

    /// x, gamma (around 1), beta of a shape.
    fn inputs(seed: u64, shape: &[usize], dtype: DType) -> (Var, Var, Var) {
        let c = shape[shape.len() - 1];
        let x = (randn(seed, shape, dtype) * 2.0).and_then(|t| t + 0.5).expect("x");
        let g = (randn(seed + 1, &[c], dtype) * 0.5).and_then(|t| t + 1.0).expect("gamma");
        let b = randn(seed + 2, &[c], dtype);
        let v = |t: Tensor| Var::from_tensor(&t).expect("var");
        (v(x), v(g), v(b))
    }

    /// Gradients of Σ y·w for x, gamma, beta.
    fn grads(f: LnFn, (x, g, b): &(Var, Var, Var), w: &Tensor) -> [Tensor; 3] {
        let y = f(x.as_tensor(), g.as_tensor(), b.as_tensor(), EPS).expect("forward");
        let store = (y * w).and_then(|t| t.sum_all()).and_then(|t| t.backward()).expect("backward");
        let get =
            |v: &Var, name: &str| store.get(v.as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient")).clone();
        [get(x, "x"), get(g, "gamma"), get(b, "beta")]
    }

    #[test]
    fn forward_matches_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let (x, g, b) = inputs(10 * i as u64, shape, dtype);
                let ours = fused(&x, &g, &b, EPS).expect("fused");
                let d = rel_diff(&ours, &reference(&x, &g, &b, EPS).expect("reference"));
                let tol = if dtype == DType::F32 { 1e-5 } else { 1e-13 };
                assert!(d < tol, "{shape:?} {dtype:?}: forward differs by {d:e}");
            }
        }
    }

    #[test]
    fn forward_takes_non_contiguous_input() {
        let (x, g, b) = inputs(1, &[9, 6], DType::F32);
        let xt = x.t().and_then(|t| t.contiguous()).and_then(|t| t.t()).expect("strided"); // (9, 6), column-major
        assert!(!xt.is_contiguous());
        let d = rel_diff(&fused(&xt, &g, &b, EPS).expect("fused"), &reference(&x, &g, &b, EPS).expect("reference"));
        assert!(d < 1e-6, "differs by {d:e}");
    }

    #[test]
    fn gradients_match_composed() {
        for (i, shape) in SHAPES.iter().enumerate() {
            for dtype in [DType::F32, DType::F64] {
                let v = inputs(10 * i as u64, shape, dtype);
                let w = randn(100 + i as u64, shape, dtype);
                let ours = grads(fused, &v, &w);
                let theirs = grads(reference, &v, &w);
                for (name, (a, b)) in ["x", "gamma", "beta"].iter().zip(ours.iter().zip(&theirs)) {
                    let d = rel_diff(a, b);
                    let tol = if dtype == DType::F32 { 2e-5 } else { 1e-12 };
                    assert!(d < tol, "{shape:?} {dtype:?}: d{name} differs by {d:e}");
                }
            }
        }
    }

    /// A frozen (plain tensor) gamma and beta get no gradient work; x's is unchanged.
    #[test]
    fn frozen_parameters_get_no_gradient() {
        let (x, g, b) = inputs(3, &[4, 10], DType::F64);
        let w = randn(4, &[4, 10], DType::F64);
        let (gt, bt) = (g.as_tensor().detach(), b.as_tensor().detach());
        let y = fused(x.as_tensor(), &gt, &bt, EPS).expect("fused");
        let store = (y * &w).and_then(|t| t.sum_all()).and_then(|t| t.backward()).expect("backward");
        assert!(store.get(&gt).is_none() && store.get(&bt).is_none());
        let dx = store.get(x.as_tensor()).expect("dx");
        assert!(rel_diff(dx, &grads(reference, &(x, g, b), &w)[0]) < 1e-12);
    }

    /// Central differences in f64 on a tiny case, against the fused backward, for every
    /// element of x, gamma and beta.
    #[test]
    fn gradients_match_finite_differences() {
        let vars = inputs(20, &[3, 5], DType::F64);
        let w = randn(21, &[3, 5], DType::F64);
        let analytic = grads(fused, &vars, &w);
        let (x, g, b) = &vars;
        for (k, v) in [x, g, b].into_iter().enumerate() {
            let a: Vec<f64> = analytic[k].flatten_all().and_then(|t| t.to_vec1()).expect("vec");
            let orig = v.as_tensor().copy().expect("copy");
            let p0: Vec<f64> = orig.flatten_all().and_then(|t| t.to_vec1()).expect("vec");
            let f = |p: &[f64]| -> f64 {
                v.set(&Tensor::from_vec(p.to_vec(), orig.shape(), &Device::Cpu).expect("t")).expect("set");
                let y = fused(x.as_tensor(), g.as_tensor(), b.as_tensor(), EPS).expect("fused");
                (y * &w).and_then(|t| t.sum_all()).and_then(|t| t.to_scalar::<f64>()).expect("loss")
            };
            let eps = 1e-6;
            for i in 0..p0.len() {
                let (mut hi, mut lo) = (p0.clone(), p0.clone());
                hi[i] += eps;
                lo[i] -= eps;
                let numeric = (f(&hi) - f(&lo)) / (2.0 * eps);
                assert!(numeric.abs() > 1e-6, "arg {k} element {i}: numeric gradient vanishes");
                assert!((a[i] - numeric).abs() < 1e-7, "arg {k} element {i}: analytic {} numeric {numeric}", a[i]);
            }
            v.set(&orig).expect("restore");
        }
    }

    /// The same input gives the same bits in the output and all three gradients, on 1, 3
    /// and 4 threads and on a rerun (dγ, dβ sum over 6000 rows: several tasks).
    #[test]
    fn deterministic_across_runs_and_threads() {
        let shape = [6, 1000, 40];
        let v = inputs(30, &shape, DType::F32);
        let w = randn(31, &shape, DType::F32);
        let run = || {
            let y = fused(v.0.as_tensor(), v.1.as_tensor(), v.2.as_tensor(), EPS).expect("fused");
            let mut b = vec![bits(&y)];
            b.extend(grads(fused, &v, &w).iter().map(bits));
            b
        };
        let first = on_threads(1, run);
        assert_same_bits(&first, &on_threads(4, run), "1 vs 4 threads");
        assert_same_bits(&first, &on_threads(3, run), "1 vs 3 threads");
        assert_same_bits(&first, &run(), "rerun");
    }

    /// As softmax's timing; the `paper` (C 768) and `cpu` (C 64) presets' rows, with
    /// frozen and trained gamma and beta.
    #[test]
    #[ignore = "timing, run by hand"]
    fn timing() -> candle_core::Result<()> {
        for (shape, frozen) in [([32, 40, 768], true), ([32, 40, 768], false), ([32, 40, 64], false)] {
            let (x, g, b) = inputs(1, &shape, DType::F32);
            let w = randn(2, &shape, DType::F32);
            println!("{shape:?}, frozen gamma and beta: {frozen}");
            let (g, b) = if frozen {
                (g.as_detached_tensor(), b.as_detached_tensor())
            } else {
                (g.as_tensor().clone(), b.as_tensor().clone())
            };
            let x = x.as_tensor();
            let run = |f: LnFn| (f(x, &g, &b, EPS)? * &w)?.sum_all()?.backward().map(drop);
            time("layer_norm composed fwd+bwd", 10, || run(reference))?;
            time("layer_norm fused fwd+bwd", 10, || run(fused))?;
            time("layer_norm bwd, composed ops", 10, || {
                let xc = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
                let rstd = (xc.sqr()?.mean_keepdim(D::Minus1)? + EPS)?.sqrt()?.recip()?;
                let xh = xc.broadcast_mul(&rstd)?;
                let gg = w.broadcast_mul(&g)?;
                let m = (&gg * &xh)?.mean_keepdim(D::Minus1)?;
                let _dx = gg
                    .broadcast_sub(&gg.mean_keepdim(D::Minus1)?)?
                    .sub(&xh.broadcast_mul(&m)?)?
                    .broadcast_mul(&rstd)?;
                if !frozen {
                    let c = shape[2];
                    let _dg = (&w * &xh)?.reshape(((), c))?.sum(0)?;
                    let _db = w.reshape(((), c))?.sum(0)?;
                }
                Ok(())
            })?;
            let op = super::LayerNormBwd { eps: EPS, params: !frozen };
            time("layer_norm bwd, fused op", 10, || x.apply_op3_no_bwd(&g, &w, &op).map(drop))?;
        }
        Ok(())
    }
}
