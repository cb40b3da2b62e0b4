//! The fused CPU form of a LoRA layer with per-sample expert mixtures
//! ([`super::lora::LoraLinear`] with a frozen base), forward and backward:
//!
//! ```text
//! y_b = x_b·W0ᵀ + b0 + s · (x_b·A_b)·B_b        for every sample b
//! ```
//!
//! where A_b (d_in × r) and B_b (r × d_out) are sample b's mixtures Σ_j c_bj A_j and
//! Σ_j c_bj B_j, computed by the caller with ordinary candle products (so their gradients
//! flow on to the coefficients and the experts), and s = alpha / r.
//!
//! Composed, the layer is a frozen product, two batched products, a scale and a sum, and
//! candle's backward materialises a zero tensor and a sum for every node's gradient and
//! runs each batched rank-r product as one small multi-threaded `gemm` call per sample.
//! Here it is one graph node: the base product as [`super::frozen::frozen_linear`]
//! computes it, then each sample's two rank-r products as one task (single-threaded
//! `gemm`, the samples in parallel), the second added by `gemm` into the sample's rows
//! (through a scratch only when the scale is not 1). The backward gives three gradients
//! (x, A_b, B_b): x's is G·W0 (as `frozen_linear`'s) with each sample's low-rank part
//! added into it by `gemm`.
//!
//! Values: the composed form's products (same sizes, operand layouts and `gemm` flags;
//! `gemm` never splits an inner sum between threads), the scale applied as candle's
//! `affine` (v·s + 0), the same sums; a rank-r product that `gemm` adds into its
//! destination rounds each element once, fl(y + Σ), as a separate product and `+=` do
//! (r is below `gemm`'s depth block). So the layer's output and the gradients of A_b and
//! B_b are the composed form's bit for bit, and so is x's when this layer is x's only
//! consumer (the tests check it). When x feeds other layers too, candle adds x's
//! gradients from its consumers in graph order: the composed form adds G·W0 and the
//! low-rank part as two terms of that sum, this op as one, so the sum can round
//! differently in the last bit.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::frozen::{cpu_forward, grad_x_cpu};
use crate::ops::kernel::{product, slice, supported, Dst, Real};

/// Whether the fused op takes these tensors: all on the CPU, all f32 or all f64.
pub fn fits(ts: &[&Tensor]) -> bool {
    supported(ts)
}

/// y (B, T, d_out) = x·W0ᵀ + b0 + s·(x·A_b)·B_b for x (B, T, d_in), W0 (d_out, d_in),
/// b0 (d_out), A_b as a_mix (B, d_in·r), B_b as b_mix (B, r·d_out). Gradients for x,
/// a_mix and b_mix; none for W0 and b0 (frozen). The caller checks [`fits`].
pub fn mixture_linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    a_mix: &Tensor,
    b_mix: &Tensor,
    rank: usize,
    scale: f64,
) -> candle_core::Result<Tensor> {
    let (b, _, d_in) = x.dims3()?;
    let (d_out, w_in) = weight.dims2()?;
    if w_in != d_in || a_mix.dims() != [b, d_in * rank] || b_mix.dims() != [b, rank * d_out] {
        candle_core::bail!(
            "mixture_linear: x {:?}, weight {:?}, rank {rank}: a_mix must be [{b}, {}] and b_mix [{b}, {}], got {:?} and {:?}",
            x.dims(),
            weight.dims(),
            d_in * rank,
            rank * d_out,
            a_mix.dims(),
            b_mix.dims()
        );
    }
    if let Some(bias) = bias {
        if bias.dims() != [d_out] {
            candle_core::bail!("mixture_linear: bias is {:?}, expected [{d_out}]", bias.dims());
        }
    }
    let op = Mixture { weight: weight.clone(), bias: bias.cloned(), rank, scale, xa: Mutex::new(None) };
    x.contiguous()?.apply_op3_arc(&a_mix.contiguous()?, &b_mix.contiguous()?, Arc::new(Box::new(op)))
}

/// The op: args x (B, T, d_in), a_mix (B, d_in·r), b_mix (B, r·d_out); the frozen base,
/// the rank and the scale travel in it, and the forward leaves x·A_b (B, T, r) here for
/// the backward.
struct Mixture {
    weight: Tensor,
    bias: Option<Tensor>,
    rank: usize,
    scale: f64,
    xa: Mutex<Option<Tensor>>,
}

/// A tensor's CPU storage, read-locked, with its layout.
fn cpu<'a>(t: &'a Tensor, what: &str) -> candle_core::Result<(candle_core::StorageRef<'a>, &'a Layout)> {
    let (s, l) = t.storage_and_layout();
    if !matches!(&*s, Storage::Cpu(_)) {
        candle_core::bail!("mixture_linear: {what} is not on the CPU");
    }
    Ok((s, l))
}

fn cpu_storage(s: &Storage) -> &CpuStorage {
    match s {
        Storage::Cpu(c) => c,
        _ => unreachable!("checked by `cpu`"),
    }
}

impl Mixture {
    #[allow(clippy::too_many_arguments)]
    fn fwd<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, t, d_in) = l1.shape().dims3()?;
        let r = self.rank;
        let (ws, wl) = cpu(&self.weight, "the weight")?;
        let d_out = wl.dims()[0];
        let bias = match &self.bias {
            Some(bias) => Some(cpu(bias, "the bias")?),
            None => None,
        };
        // the base: frozen_linear's forward on x as (B·T, d_in)
        let lx = Layout::contiguous_with_offset((b * t, d_in), l1.start_offset());
        let (y, _) = cpu_forward(s1, &lx, cpu_storage(&ws), wl, bias.as_ref().map(|(s, l)| (cpu_storage(s), *l)))?;
        let mut y = T::cpu_storage_data(y)?;
        let x = slice::<T>(s1, l1, "mixture_linear")?;
        let (am, bm) = (slice::<T>(s2, l2, "mixture_linear")?, slice::<T>(s3, l3, "mixture_linear")?);
        let mut xa = vec![T::zero(); b * t * r];
        let scale = (self.scale != 1.0).then(|| T::from_f64(self.scale));
        if t > 0 && r > 0 && d_out > 0 {
            // a (T × d_out) scratch per rayon job, not per sample, only when a scale ≠ 1
            // must multiply the product before it is added
            let scratch = || if scale.is_some() { vec![T::zero(); t * d_out] } else { Vec::new() };
            let rows = y.par_chunks_mut(t * d_out).zip(xa.par_chunks_mut(t * r)).enumerate();
            rows.for_each_init(scratch, |delta, (s, (ys, xas))| {
                let xs = &x[s * t * d_in..(s + 1) * t * d_in];
                let a = &am[s * d_in * r..(s + 1) * d_in * r];
                let bb = &bm[s * r * d_out..(s + 1) * r * d_out];
                // x_b·A_b (T × r), then its product with B_b (T × d_out) added to the rows
                product(Dst::Write, t, r, d_in, xas, r, xs, d_in, 1, a, r, 1);
                match scale {
                    None => product(Dst::Add, t, d_out, r, ys, d_out, xas, r, 1, bb, d_out, 1),
                    Some(s) => {
                        product(Dst::Write, t, d_out, r, delta, d_out, xas, r, 1, bb, d_out, 1);
                        ys.iter_mut().zip(delta.iter()).for_each(|(y, &d)| *y += d * s + T::zero());
                    }
                }
            });
        }
        let kept = Tensor::from_vec(xa, (b, t, r), &Device::Cpu)?;
        *self.xa.lock().map_err(|_| candle_core::Error::Msg("mixture_linear: poisoned".into()))? = Some(kept);
        Ok((T::to_cpu_storage_owned(y), Shape::from((b, t, d_out))))
    }

    /// (dx, da, db) shaped as x, a_mix, b_mix: dx = G·W0 (G = `grad`) plus each sample's
    /// (Gs·B_bᵀ)·A_bᵀ, da_b = x_bᵀ·(Gs·B_bᵀ), db_b = (x_b·A_b)ᵀ·Gs, where Gs = s·G.
    #[allow(clippy::too_many_arguments)]
    fn bwd_cpu<T: Real>(
        &self,
        x: &Tensor,
        a_mix: &Tensor,
        b_mix: &Tensor,
        xa: &Tensor,
        grad: &Tensor,
        gs: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let (b, t, d_in) = x.dims3()?;
        let x_shape = x.shape().clone();
        let r = self.rank;
        let d_out = gs.dim(2)?;
        let (xs, xl) = cpu(x, "x")?;
        let (a_s, al) = cpu(a_mix, "a_mix")?;
        let (b_s, bl) = cpu(b_mix, "b_mix")?;
        let (xas, xal) = cpu(xa, "x·A")?;
        let (grs, grl) = cpu(grad, "the gradient")?;
        let (ws, wl) = cpu(&self.weight, "the weight")?;
        let (gss, gsl) = cpu(gs, "the gradient")?;
        let op = "mixture_linear backward";
        let x = slice::<T>(cpu_storage(&xs), xl, op)?;
        let am = slice::<T>(cpu_storage(&a_s), al, op)?;
        let bm = slice::<T>(cpu_storage(&b_s), bl, op)?;
        let xa = slice::<T>(cpu_storage(&xas), xal, op)?;
        let g = slice::<T>(cpu_storage(&gss), gsl, op)?;
        // frozen_linear's gradient of x, G·W0, as the buffer the low-rank parts add to
        let lg = Layout::contiguous_with_offset((b * t, d_out), grl.start_offset());
        let mut dx = grad_x_cpu::<T>(cpu_storage(&grs), &lg, cpu_storage(&ws), wl)?;
        let mut da = vec![T::zero(); b * d_in * r];
        let mut db = vec![T::zero(); b * r * d_out];
        if t > 0 && r > 0 && d_in > 0 && d_out > 0 {
            dx.par_chunks_mut(t * d_in)
                .zip(da.par_chunks_mut(d_in * r))
                .zip(db.par_chunks_mut(r * d_out))
                .enumerate()
                // a (T × r) scratch per rayon job, not per sample
                .for_each_init(
                    || vec![T::zero(); t * r],
                    |dxa, (s, ((dxs, das), dbs))| {
                        let xs = &x[s * t * d_in..(s + 1) * t * d_in];
                        let a = &am[s * d_in * r..(s + 1) * d_in * r];
                        let bb = &bm[s * r * d_out..(s + 1) * r * d_out];
                        let xas = &xa[s * t * r..(s + 1) * t * r];
                        let gs = &g[s * t * d_out..(s + 1) * t * d_out];
                        // candle's matmul backward of (x·A)·B: grad·Bᵀ and (x·A)ᵀ·grad
                        product(Dst::Write, t, r, d_out, dxa, r, gs, d_out, 1, bb, 1, d_out);
                        product(Dst::Write, r, d_out, t, dbs, d_out, xas, 1, r, gs, d_out, 1);
                        // of x·A: d(x·A)·Aᵀ and xᵀ·d(x·A)
                        product(Dst::Add, t, d_in, r, dxs, d_in, dxa, r, 1, a, 1, r);
                        product(Dst::Write, d_in, r, t, das, r, xs, 1, d_in, dxa, r, 1);
                    },
                );
        }
        let dev = &Device::Cpu;
        Ok((
            Tensor::from_vec(dx, x_shape, dev)?,
            Tensor::from_vec(da, a_mix.shape(), dev)?,
            Tensor::from_vec(db, b_mix.shape(), dev)?,
        ))
    }
}

impl CustomOp3 for Mixture {
    fn name(&self) -> &'static str {
        "dmpel-lora-mixture-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd::<f32>(s1, l1, s2, l2, s3, l3),
            CpuStorage::F64(_) => self.fwd::<f64>(s1, l1, s2, l2, s3, l3),
            _ => candle_core::bail!("mixture_linear: fused kernel takes f32 or f64, got {:?}", s1.dtype()),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        a_mix: &Tensor,
        b_mix: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let xa = self
            .xa
            .lock()
            .map_err(|_| candle_core::Error::Msg("mixture_linear: poisoned".into()))?
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("mixture_linear: backward before forward".into()))?;
        let grad = grad.contiguous()?;
        // the low-rank branch's scaled gradient as the composed form's `affine` backward
        // gives it
        let gs = if self.scale == 1.0 { grad.clone() } else { grad.affine(self.scale, 0.0)? };
        let (dx, da, db) = match x.dtype() {
            candle_core::DType::F32 => self.bwd_cpu::<f32>(x, a_mix, b_mix, &xa, &grad, &gs)?,
            candle_core::DType::F64 => self.bwd_cpu::<f64>(x, a_mix, b_mix, &xa, &grad, &gs)?,
            d => candle_core::bail!("mixture_linear backward: fused kernel takes f32 or f64, got {d:?}"),
        };
        Ok((Some(dx), Some(da), Some(db)))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Tensor, Var};

    use crate::learn::lora::LoraLinear;
    use crate::ops::kernel::testing::{assert_same_bits, bits, on_threads, randn, rel_diff, time, var};

    /// (B, T, d_in, d_out, rank, experts, base bias): the `paper` preset's attention
    /// layer (fewer samples, scale 1), the `cpu` preset's, a scale of 8 (rank 2), odd
    /// sizes, one expert, one step.
    const CASES: [(usize, usize, usize, usize, usize, usize, bool); 6] = [
        (3, 40, 768, 768, 16, 3, true),
        (4, 40, 64, 64, 16, 3, true),
        (3, 5, 7, 9, 2, 2, true),
        (2, 3, 5, 4, 3, 1, false),
        (5, 1, 6, 6, 4, 3, true),
        (2, 7, 16, 24, 16, 2, false),
    ];

    /// A layer with `experts` experts whose B's are non-zero (a fresh expert's B is 0).
    fn layer(seed: u64, c: (usize, usize, usize, usize, usize, usize, bool), dtype: DType) -> LoraLinear {
        let (_, _, d_in, d_out, rank, experts, with_bias) = c;
        let w = randn(seed, &[d_out, d_in], dtype);
        let b = with_bias.then(|| randn(seed + 1, &[d_out], dtype));
        let mut l = LoraLinear::from_base(w, b, rank, false).expect("layer");
        for k in 0..experts {
            l.library.add_expert(seed + 10 + k as u64).expect("expert");
            let e = l.library.newest().expect("newest");
            e.b.set(&randn(seed + 20 + k as u64, &[rank, d_out], dtype)).expect("set B");
        }
        l
    }

    /// Output, then the gradients of x, c, the newest A and B, of Σ y·w.
    fn run(l: &LoraLinear, fused: bool, x: &Var, c: &Var, w: &Tensor) -> Vec<Tensor> {
        let y = if fused { l.forward(x, c) } else { l.forward_composed(x, c) }.expect("forward");
        let grads = (&y * w).and_then(|t| t.sum_all()).and_then(|s| s.backward()).expect("backward");
        let e = l.library.newest().expect("newest");
        let mut out = vec![y];
        for v in [x.as_tensor(), c.as_tensor(), e.a.as_tensor(), e.b.as_tensor()] {
            out.push(grads.get(v).expect("no gradient").clone());
        }
        out
    }

    fn inputs(seed: u64, case: (usize, usize, usize, usize, usize, usize, bool), dtype: DType) -> (Var, Var, Tensor) {
        let (b, t, d_in, d_out, _, d, _) = case;
        (var(seed + 30, &[b, t, d_in], dtype), var(seed + 31, &[b, d], dtype), randn(seed + 32, &[b, t, d_out], dtype))
    }

    /// f32: output and gradients are the composed form's bit for bit (x feeds only this
    /// layer, so its gradient too).
    #[test]
    fn bit_identical_to_composed() {
        for (i, &case) in CASES.iter().enumerate() {
            let s = 100 * i as u64;
            let l = layer(s, case, DType::F32);
            let (x, c, w) = inputs(s, case, DType::F32);
            let f: Vec<Vec<u32>> = run(&l, true, &x, &c, &w).iter().map(bits).collect();
            let r: Vec<Vec<u32>> = run(&l, false, &x, &c, &w).iter().map(bits).collect();
            assert_same_bits(&f, &r, &format!("case {i} (y, dx, dc, dA, dB)"));
        }
    }

    #[test]
    fn f64_matches_composed() {
        for (i, &case) in CASES.iter().enumerate() {
            let s = 1000 + 100 * i as u64;
            let l = layer(s, case, DType::F64);
            let (x, c, w) = inputs(s, case, DType::F64);
            for (k, (f, r)) in run(&l, true, &x, &c, &w).iter().zip(run(&l, false, &x, &c, &w)).enumerate() {
                let d = rel_diff(f, &r);
                assert!(d < 1e-14, "case {i} tensor {k}: differs by {d:e}");
            }
        }
    }

    /// (B, d_in) inputs and expert biases go through the same path.
    #[test]
    fn two_d_inputs_and_expert_biases_match_composed() {
        let (d_in, d_out, rank) = (6, 5, 2);
        let mut l = LoraLinear::from_base(
            randn(1, &[d_out, d_in], DType::F32),
            Some(randn(2, &[d_out], DType::F32)),
            rank,
            true,
        )
        .expect("layer");
        for k in 0..2 {
            l.library.add_expert(3 + k).expect("expert");
            l.library.newest().expect("newest").b.set(&randn(5 + k, &[rank, d_out], DType::F32)).expect("set");
        }
        let (x, c) = (var(7, &[4, d_in], DType::F32), var(8, &[4, 2], DType::F32));
        let w = randn(9, &[4, d_out], DType::F32);
        let f: Vec<Vec<u32>> = run(&l, true, &x, &c, &w).iter().map(bits).collect();
        let r: Vec<Vec<u32>> = run(&l, false, &x, &c, &w).iter().map(bits).collect();
        assert_same_bits(&f, &r, "(B, d_in) with expert biases");
    }

    #[test]
    fn deterministic_across_runs_and_threads() {
        let case = CASES[1];
        let l = layer(5000, case, DType::F32);
        let (x, c, w) = inputs(5000, case, DType::F32);
        let go = || run(&l, true, &x, &c, &w).iter().map(bits).collect::<Vec<_>>();
        let first = on_threads(1, go);
        assert_same_bits(&first, &on_threads(3, go), "1 vs 3 threads");
        assert_same_bits(&first, &go(), "rerun");
    }

    #[test]
    fn bad_shapes_are_refused() {
        let t = |s: &[usize]| Tensor::zeros(s, DType::F32, &candle_core::Device::Cpu).expect("t");
        let (x, w) = (t(&[2, 3, 4]), t(&[5, 4]));
        for (a, b, bias) in
            [(t(&[2, 8]), t(&[2, 9]), None), (t(&[2, 7]), t(&[2, 10]), None), (t(&[2, 8]), t(&[2, 10]), Some(t(&[4])))]
        {
            let e = super::mixture_linear(&x, &w, bias.as_ref(), &a, &b, 2, 1.0).expect_err("accepted");
            assert!(e.to_string().contains("mixture_linear"), "{e}");
        }
    }

    /// Composed vs fused forward+backward, the `paper` preset's attention layer (B 32,
    /// T 40, 768 wide, rank 16, three experts).
    #[test]
    #[ignore = "timing, run by hand"]
    fn timing() -> candle_core::Result<()> {
        let case = (32, 40, 768, 768, 16, 3, true);
        let l = layer(7000, case, DType::F32);
        let (x, c, w) = inputs(7000, case, DType::F32);
        time("lora layer composed fwd+bwd", 10, || {
            run(&l, false, &x, &c, &w);
            Ok(())
        })?;
        time("lora layer fused fwd+bwd", 10, || {
            run(&l, true, &x, &c, &w);
            Ok(())
        })
    }
}
