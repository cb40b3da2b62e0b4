//! The learner's building blocks (`dmpel::learn`): candle's backward gradients against
//! central finite differences (f64, eps 1e-5, relative error < 1e-4) on tiny seeded
//! tensors, and the expert-library, router and top-k invariants.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use dmpel::learn::attention::BlockCausalAttention;
use dmpel::learn::film::Film;
use dmpel::learn::frozen::frozen_linear;
use dmpel::learn::gmm::{gmm_nll, gripper_bce, mode_mean, GmmOut, RELEASE_MIN_STD};
use dmpel::learn::lora::LoraLinear;
use dmpel::learn::router::{pad_coefficients, top_k_per_group, Router, RouterConfig};
use dmpel::learn::{LearnError, Result};
use dmpel::ops::{gelu, layer_norm, softmax_last_dim, softplus};
use dmpel::rng::SplitMix64;

const EPS: f64 = 1e-5;
const TOL: f64 = 1e-4;

fn randn(rng: &mut SplitMix64, shape: &[usize]) -> Tensor {
    rng.normal_tensor(shape, DType::F64, &Device::Cpu).unwrap()
}

fn var(rng: &mut SplitMix64, shape: &[usize]) -> Var {
    Var::from_tensor(&randn(rng, shape)).unwrap()
}

/// Σ y·w with fixed random weights w, so no gradient vanishes by symmetry.
fn weighted_sum(y: &Tensor, w: &Tensor) -> Result<Tensor> {
    Ok((y * w)?.sum_all()?)
}

/// Compares the backward gradient of the scalar `f()` with central differences for every
/// element of every named Var; the numeric gradient must not vanish.
fn check_grad(what: &str, vars: &[(&str, &Var)], f: &dyn Fn() -> Result<Tensor>) {
    let grads = f().unwrap().backward().unwrap();
    for (name, v) in vars {
        let orig: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
        let analytic: Vec<f64> = match grads.get(v.as_tensor()) {
            Some(g) => g.flatten_all().unwrap().to_vec1().unwrap(),
            None => vec![0.0; orig.len()],
        };
        let shape = v.shape().clone();
        let eval = |i: usize, delta: f64| -> f64 {
            let mut p = orig.clone();
            p[i] += delta;
            v.set(&Tensor::from_vec(p, shape.clone(), &Device::Cpu).unwrap()).unwrap();
            f().unwrap().to_scalar::<f64>().unwrap()
        };
        let numeric: Vec<f64> = (0..orig.len()).map(|i| (eval(i, EPS) - eval(i, -EPS)) / (2.0 * EPS)).collect();
        v.set(&Tensor::from_vec(orig.clone(), shape.clone(), &Device::Cpu).unwrap()).unwrap();
        let norm = |x: &[f64]| x.iter().map(|a| a * a).sum::<f64>().sqrt();
        let diff: Vec<f64> = analytic.iter().zip(&numeric).map(|(a, n)| a - n).collect();
        let n = norm(&numeric);
        assert!(n > 1e-8, "{what}/{name}: numeric gradient vanishes, the check would be vacuous");
        let rel = norm(&diff) / n;
        assert!(rel < TOL, "{what}/{name}: relative error {rel:e}\nanalytic {analytic:?}\nnumeric  {numeric:?}");
    }
}

/// A LoRA layer with three experts (two frozen with trained-looking B and b, the newest
/// with random A, B, b so every gradient is non-trivial).
fn lora_with_experts(rng: &mut SplitMix64, d_in: usize, d_out: usize, rank: usize, experts: usize) -> LoraLinear {
    let mut l = LoraLinear::from_base(randn(rng, &[d_out, d_in]), Some(randn(rng, &[d_out])), rank, true).unwrap();
    for j in 0..experts {
        l.library.add_expert(100 + j as u64).unwrap();
        let e = l.library.newest().unwrap();
        e.b.set(&randn(rng, &[rank, d_out])).unwrap();
        e.bias.as_ref().unwrap().set(&randn(rng, &[d_out])).unwrap();
    }
    l
}

#[test]
fn layer_norm_gradient() {
    let mut rng = SplitMix64::new(1);
    let (x, g, b, w) = (var(&mut rng, &[3, 5]), var(&mut rng, &[5]), var(&mut rng, &[5]), randn(&mut rng, &[3, 5]));
    check_grad("layer_norm", &[("x", &x), ("gamma", &g), ("beta", &b)], &|| {
        weighted_sum(&layer_norm(&x, &g, &b, 1e-5)?, &w)
    });
}

#[test]
fn layer_norm_matches_candle_forward() {
    let mut rng = SplitMix64::new(11);
    // candle's fused layer norm has no f64 kernel: compare in f32.
    let f32s = |t: Tensor| t.to_dtype(DType::F32).unwrap();
    let (x, g, b) = (f32s(randn(&mut rng, &[4, 6])), f32s(randn(&mut rng, &[6])), f32s(randn(&mut rng, &[6])));
    let ours = layer_norm(&x, &g, &b, 1e-5).unwrap();
    let fused = candle_nn::ops::layer_norm(&x, &g, &b, 1e-5).unwrap();
    let d = (ours - fused).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d < 1e-5, "layer_norm differs from candle's fused forward by {d}");
}

#[test]
fn softmax_gradient_and_forward() {
    let mut rng = SplitMix64::new(2);
    let x = Var::from_tensor(&(randn(&mut rng, &[3, 4]) * 3.0).unwrap()).unwrap();
    let w = randn(&mut rng, &[3, 4]);
    check_grad("softmax", &[("x", &x)], &|| weighted_sum(&softmax_last_dim(&x)?, &w));
    let fused = candle_nn::ops::softmax_last_dim(&x).unwrap();
    let d = (softmax_last_dim(&x).unwrap() - fused).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
    // Large logits: the max subtraction keeps it finite.
    let big = Tensor::new(&[[1000.0f64, 999.0, -1000.0]], &Device::Cpu).unwrap();
    let s: Vec<Vec<f64>> = softmax_last_dim(&big).unwrap().to_vec2().unwrap();
    assert!(s[0].iter().all(|v| v.is_finite()) && (s[0].iter().sum::<f64>() - 1.0).abs() < 1e-12);
}

/// The guard has teeth: candle 0.11's fused softmax, layer norm and rms norm are built
/// with `apply_op*_no_bwd`, so backward succeeds and the input silently gets no gradient.
#[test]
fn fused_ops_drop_the_gradient() {
    let mut rng = SplitMix64::new(3);
    let f32s = |t: Tensor| t.to_dtype(DType::F32).unwrap();
    let x = Var::from_tensor(&f32s(randn(&mut rng, &[2, 4]))).unwrap();
    let g = Var::from_tensor(&f32s(randn(&mut rng, &[4]))).unwrap();
    let b = Var::from_tensor(&f32s(randn(&mut rng, &[4]))).unwrap();
    let w = f32s(randn(&mut rng, &[2, 4]));
    let fused = [
        ("softmax_last_dim", candle_nn::ops::softmax_last_dim(&x).unwrap()),
        ("layer_norm", candle_nn::ops::layer_norm(&x, &g, &b, 1e-5).unwrap()),
        ("rms_norm", candle_nn::ops::rms_norm(&x, &g, 1e-5).unwrap()),
    ];
    for (name, y) in fused {
        let grads = weighted_sum(&y, &w).unwrap().backward().unwrap();
        assert!(grads.get(x.as_tensor()).is_none(), "candle_nn::ops::{name} now has a backward pass");
        assert!(grads.get(g.as_tensor()).is_none(), "candle_nn::ops::{name} now passes a gradient to its scale");
    }
    // Ours, on the same input, does reach x.
    let grads = weighted_sum(&softmax_last_dim(&x).unwrap(), &w).unwrap().backward().unwrap();
    assert!(grads.get(x.as_tensor()).is_some());
}

#[test]
fn gelu_and_softplus_gradients() {
    let mut rng = SplitMix64::new(4);
    let x = Var::from_tensor(&(randn(&mut rng, &[12]) * 2.0).unwrap()).unwrap();
    let w = randn(&mut rng, &[12]);
    check_grad("gelu", &[("x", &x)], &|| weighted_sum(&gelu(&x)?, &w));
    check_grad("softplus", &[("x", &x)], &|| weighted_sum(&softplus(&x)?, &w));
    // gelu is the tanh form (candle's Tensor::gelu); softplus stays finite for large |x|.
    let d = (gelu(&x).unwrap() - x.gelu().unwrap()).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
    let sp: Vec<f64> =
        softplus(&Tensor::new(&[-800.0f64, 0.0, 800.0], &Device::Cpu).unwrap()).unwrap().to_vec1().unwrap();
    assert!(sp[0] >= 0.0 && sp[0] < 1e-300 && (sp[1] - 2f64.ln()).abs() < 1e-15 && sp[2] == 800.0);
}

#[test]
fn lora_mixture_gradient() {
    let mut rng = SplitMix64::new(5);
    let l = lora_with_experts(&mut rng, 3, 4, 2, 3);
    let e = l.library.newest().unwrap().clone();
    e.a.set(&randn(&mut rng, &[3, 2])).unwrap();
    let c = var(&mut rng, &[2, 3]);
    let x3 = var(&mut rng, &[2, 3, 3]); // (B, T, d_in)
    let w3 = randn(&mut rng, &[2, 3, 4]);
    let bias = e.bias.as_ref().unwrap();
    let vars = [("x", &x3), ("A_new", &e.a), ("B_new", &e.b), ("b_new", bias), ("c", &c)];
    check_grad("lora (B, T, d_in)", &vars, &|| weighted_sum(&l.forward(&x3, &c)?, &w3));
    let x2 = var(&mut rng, &[2, 3]); // (B, d_in)
    let w2 = randn(&mut rng, &[2, 4]);
    let vars = [("x", &x2), ("A_new", &e.a), ("B_new", &e.b), ("c", &c)];
    check_grad("lora (B, d_in)", &vars, &|| weighted_sum(&l.forward(&x2, &c)?, &w2));
    // Rank 16 = alpha: the scale is 1 and the forward adds the delta unscaled.
    let l = lora_with_experts(&mut rng, 3, 4, 16, 2);
    let e = l.library.newest().unwrap().clone();
    let c = var(&mut rng, &[2, 2]);
    let vars = [("x", &x3), ("A_new", &e.a), ("B_new", &e.b), ("c", &c)];
    check_grad("lora rank 16 (scale 1)", &vars, &|| weighted_sum(&l.forward(&x3, &c)?, &w3));
}

/// x·Wᵀ + b with candle's own ops, (…, d_in) → (…, d_out).
fn plain_linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    let (d_out, d_in) = w.dims2().unwrap();
    let mut out = x.dims().to_vec();
    *out.last_mut().unwrap() = d_out;
    let y = x.reshape(((), d_in)).unwrap().matmul(&w.t().unwrap()).unwrap().reshape(out).unwrap();
    match b {
        Some(b) => y.broadcast_add(b).unwrap(),
        None => y,
    }
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// `frozen_linear` equals x·Wᵀ + b (f64 to 1e-12, f32 to 1e-5; with and without bias;
/// contiguous and strided x, W, b) and its x gradient matches central differences.
#[test]
fn frozen_linear_forward_and_x_gradient() {
    let mut rng = SplitMix64::new(11);
    let w = randn(&mut rng, &[4, 5]); // (d_out, d_in)
    let b = randn(&mut rng, &[4]);
    let x = randn(&mut rng, &[2, 3, 5]);
    for bias in [Some(&b), None] {
        let d = max_abs_diff(&frozen_linear(&x, &w, bias).unwrap(), &plain_linear(&x, &w, bias));
        assert!(d < 1e-12, "f64 forward differs by {d:e} (bias {})", bias.is_some());
        let x2 = x.get(1).unwrap(); // (T, d_in), contiguous from a non-zero offset
        let d = max_abs_diff(&frozen_linear(&x2, &w, bias).unwrap(), &plain_linear(&x2, &w, bias));
        assert!(d < 1e-12, "f64 2-D forward differs by {d:e}");
    }
    // Strided operands: x transposed, W a transposed view of a (d_in, d_out) tensor, b a
    // column of a matrix (stride 3, offset 1).
    let xs = randn(&mut rng, &[2, 5, 3]).transpose(1, 2).unwrap(); // (2, 3, 5), not contiguous
    let ws = randn(&mut rng, &[5, 4]).t().unwrap(); // (4, 5), stride (1, 4)
    let bs = randn(&mut rng, &[4, 3]).narrow(1, 1, 1).unwrap().squeeze(1).unwrap(); // (4), stride 3
    assert!(!xs.is_contiguous() && !ws.is_contiguous() && !bs.is_contiguous());
    let d = max_abs_diff(&frozen_linear(&xs, &ws, Some(&bs)).unwrap(), &plain_linear(&xs, &ws, Some(&bs)));
    assert!(d < 1e-12, "strided forward differs by {d:e}");
    // f32.
    let (x32, w32, b32) =
        (x.to_dtype(DType::F32).unwrap(), w.to_dtype(DType::F32).unwrap(), b.to_dtype(DType::F32).unwrap());
    let y32 = frozen_linear(&x32, &w32, Some(&b32)).unwrap();
    assert_eq!(y32.dtype(), DType::F32);
    let d = max_abs_diff(&y32, &plain_linear(&x32, &w32, Some(&b32)));
    assert!(d < 1e-5, "f32 forward differs by {d:e}");
    // bf16 takes the custom op too (same kernels as the plain path).
    let (x16, w16, b16) =
        (x.to_dtype(DType::BF16).unwrap(), w.to_dtype(DType::BF16).unwrap(), b.to_dtype(DType::BF16).unwrap());
    let d = max_abs_diff(&frozen_linear(&x16, &w16, Some(&b16)).unwrap(), &plain_linear(&x16, &w16, Some(&b16)));
    assert!(d < 5e-2, "bf16 forward differs by {d:e}");
    // Shape errors.
    assert!(matches!(frozen_linear(&randn(&mut rng, &[2, 4]), &w, None), Err(LearnError::Shape { .. })));
    assert!(matches!(frozen_linear(&x, &w, Some(&randn(&mut rng, &[5]))), Err(LearnError::Shape { .. })));
    // Gradient w.r.t. x, (B, T, d_in) and (B, d_in).
    let x3 = var(&mut rng, &[2, 3, 5]);
    let wy3 = randn(&mut rng, &[2, 3, 4]);
    check_grad("frozen_linear (B, T, d_in)", &[("x", &x3)], &|| weighted_sum(&frozen_linear(&x3, &w, Some(&b))?, &wy3));
    let x2 = var(&mut rng, &[3, 5]);
    let wy2 = randn(&mut rng, &[3, 4]);
    check_grad("frozen_linear (B, d_in)", &[("x", &x2)], &|| weighted_sum(&frozen_linear(&x2, &w, None)?, &wy2));
}

/// The backward of `frozen_linear` does no work for W and b: even when they are `Var`s the
/// grad store holds no entry for them, while x's gradient is grad_y · W. candle's plain
/// matmul, by contrast, stores a gradient for a frozen (non-Var) W.
#[test]
fn frozen_linear_backward_skips_weight() {
    let mut rng = SplitMix64::new(12);
    let x = var(&mut rng, &[2, 3, 5]);
    let w = var(&mut rng, &[4, 5]);
    let b = var(&mut rng, &[4]);
    let wy = randn(&mut rng, &[2, 3, 4]);
    let y = frozen_linear(&x, &w, Some(&b)).unwrap();
    let grads = weighted_sum(&y, &wy).unwrap().backward().unwrap();
    assert!(grads.get(w.as_tensor()).is_none(), "frozen_linear stored a gradient for W");
    assert!(grads.get(b.as_tensor()).is_none(), "frozen_linear stored a gradient for b");
    // d(Σ y·wy)/dx = wy · W.
    let expected = wy.reshape((6, 4)).unwrap().matmul(w.as_tensor()).unwrap().reshape((2, 3, 5)).unwrap();
    let d = max_abs_diff(grads.get(x.as_tensor()).unwrap(), &expected);
    assert!(d < 1e-12, "x gradient differs by {d:e}");
    // The composition candle's matmul backward uses: a gradient for the plain W is computed.
    let w0 = w.as_tensor().copy().unwrap().detach();
    let w0t = w0.t().unwrap(); // the matmul's rhs, the tensor the store keys W's gradient by
    let y0 = x.reshape((6, 5)).unwrap().matmul(&w0t).unwrap().reshape((2, 3, 4)).unwrap();
    let grads = weighted_sum(&y0, &wy).unwrap().backward().unwrap();
    assert!(grads.get(&w0t).is_some(), "candle no longer computes the frozen W's gradient");
    // LoraLinear's base path goes through frozen_linear: x's gradient is unchanged.
    let l = LoraLinear::from_base(w0.clone(), Some(b.as_tensor().clone()), 2, false).unwrap();
    let c = Tensor::zeros((2, 0), DType::F64, &Device::Cpu).unwrap();
    let grads = weighted_sum(&l.forward(&x, &c).unwrap(), &wy).unwrap().backward().unwrap();
    let d = max_abs_diff(grads.get(x.as_tensor()).unwrap(), &expected);
    assert!(d < 1e-12, "LoraLinear x gradient differs by {d:e}");
}

/// Forward + backward time of the base path, plain matmul vs `frozen_linear` (printed, not
/// asserted): `cargo test --test learn_grad frozen_linear_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing, run by hand"]
fn frozen_linear_timing() {
    let mut rng = SplitMix64::new(13);
    let (m, d_in, d_out) = (2048, 512, 512);
    let x = Var::from_tensor(&rng.normal_tensor(&[m, d_in], DType::F32, &Device::Cpu).unwrap()).unwrap();
    let w = rng.normal_tensor(&[d_out, d_in], DType::F32, &Device::Cpu).unwrap();
    let b = rng.normal_tensor(&[d_out], DType::F32, &Device::Cpu).unwrap();
    let wy = rng.normal_tensor(&[m, d_out], DType::F32, &Device::Cpu).unwrap();
    let reps = 20;
    let time = |f: &dyn Fn() -> Tensor, backward: bool| {
        let run = || {
            let y = f();
            if backward {
                weighted_sum(&y, &wy).unwrap().backward().unwrap();
            }
        };
        run(); // warm-up
        let t0 = std::time::Instant::now();
        (0..reps).for_each(|_| run());
        t0.elapsed().as_secs_f64() * 1e3 / reps as f64
    };
    let plain = || plain_linear(&x, &w, Some(&b));
    let frozen = || frozen_linear(&x, &w, Some(&b)).unwrap();
    let (pf, ff) = (time(&plain, false), time(&frozen, false));
    let (pb, fb) = (time(&plain, true), time(&frozen, true));
    println!("({m}x{d_in}) x ({d_out}x{d_in})^T + b, f32, ms/iter: forward plain {pf:.2} frozen_linear {ff:.2}; forward+backward plain {pb:.2} frozen_linear {fb:.2}");
}

/// The forward is the formula of METHOD.md §3, computed here sample by sample, at a
/// scale alpha/r of 8 and of 1 (which the forward adds without a multiply).
#[test]
fn lora_forward_matches_formula() {
    for rank in [2, 16] {
        lora_forward_matches_formula_at(rank);
    }
}

fn lora_forward_matches_formula_at(rank: usize) {
    let mut rng = SplitMix64::new(6);
    let l = lora_with_experts(&mut rng, 3, 4, rank, 2);
    let c = randn(&mut rng, &[2, 2]);
    let x = randn(&mut rng, &[2, 3]);
    let y = l.forward(&x, &c).unwrap();
    let lib = &l.library;
    let experts: Vec<(Tensor, Tensor, Tensor)> = vec![
        (lib.frozen()[0].a.clone(), lib.frozen()[0].b.clone(), lib.frozen()[0].bias.clone().unwrap()),
        (
            lib.newest().unwrap().a.as_tensor().clone(),
            lib.newest().unwrap().b.as_tensor().clone(),
            lib.newest().unwrap().bias.as_ref().unwrap().as_tensor().clone(),
        ),
    ];
    // Base part: y with all coefficients zero.
    let base = l.forward(&x, &Tensor::zeros((2, 2), DType::F64, &Device::Cpu).unwrap()).unwrap();
    for s in 0..2 {
        let cs: Vec<f64> = c.get(s).unwrap().to_vec1().unwrap();
        let mix = |k: usize| -> Tensor {
            let mut acc = (
                experts[0].0.zeros_like().unwrap(),
                experts[0].1.zeros_like().unwrap(),
                experts[0].2.zeros_like().unwrap(),
            );
            for (j, e) in experts.iter().enumerate() {
                acc.0 = (acc.0 + (&e.0 * cs[j]).unwrap()).unwrap();
                acc.1 = (acc.1 + (&e.1 * cs[j]).unwrap()).unwrap();
                acc.2 = (acc.2 + (&e.2 * cs[j]).unwrap()).unwrap();
            }
            [acc.0, acc.1, acc.2][k].clone()
        };
        let xs = x.get(s).unwrap().unsqueeze(0).unwrap(); // (1, d_in)
        let delta = (xs.matmul(&mix(0)).unwrap().matmul(&mix(1)).unwrap() * (16.0 / rank as f64)).unwrap();
        let want = (base.get(s).unwrap() + delta.squeeze(0).unwrap() + mix(2)).unwrap();
        let d = (want - y.get(s).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(d < 1e-12, "rank {rank}, sample {s}: differs from the formula by {d}");
    }
}

#[test]
fn new_expert_is_orthogonal_with_unit_norm() {
    let mut rng = SplitMix64::new(7);
    let mut l = LoraLinear::from_base(randn(&mut rng, &[3, 4]), None, 2, false).unwrap(); // A is 4×2: room for 8
    let flat = |t: &Tensor| -> Vec<f64> { t.flatten_all().unwrap().to_vec1().unwrap() };
    for k in 0..8 {
        l.library.add_expert(k).unwrap();
        let a_new = flat(l.library.newest().unwrap().a.as_tensor());
        let nrm: f64 = a_new.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((nrm - 1.0).abs() < 1e-12, "expert {k}: norm {nrm}");
        for (j, e) in l.library.frozen().iter().enumerate() {
            let ip: f64 = flat(&e.a).iter().zip(&a_new).map(|(p, q)| p * q).sum();
            assert!(ip.abs() < 1e-6, "expert {k}: <A_new, A_{j}> = {ip}");
        }
        // Training moves A off its initial direction; the next one must still be orthogonal.
        let moved = (l.library.newest().unwrap().a.as_tensor() + (randn(&mut rng, &[4, 2]) * 0.3).unwrap()).unwrap();
        l.library.newest().unwrap().a.set(&moved).unwrap();
    }
    assert!(matches!(l.library.add_expert(99), Err(LearnError::LibraryFull { existing: 8, dim: 8, .. })));
}

#[test]
fn older_experts_stay_frozen() {
    let mut rng = SplitMix64::new(8);
    let mut l = lora_with_experts(&mut rng, 3, 4, 2, 2);
    let bits = |t: &Tensor| -> Vec<u64> {
        t.flatten_all().unwrap().to_vec1::<f64>().unwrap().iter().map(|v| v.to_bits()).collect()
    };
    let snapshot = |l: &LoraLinear| -> Vec<Vec<u64>> {
        l.library.frozen().iter().flat_map(|e| [bits(&e.a), bits(&e.b), bits(e.bias.as_ref().unwrap())]).collect()
    };
    let before = snapshot(&l);
    let newest_before = l.library.newest().unwrap().clone();
    let newest_bits = [bits(&newest_before.a), bits(&newest_before.b), bits(newest_before.bias.as_ref().unwrap())];
    l.library.add_expert(7).unwrap();
    assert_eq!(l.library.len(), 3);
    let after = snapshot(&l);
    assert_eq!(&after[..before.len()], &before[..], "older experts changed");
    assert_eq!(&after[before.len()..], &newest_bits[..], "the frozen copy of the previous newest differs");
    let names: Vec<String> = l.library.named_tensors().into_iter().map(|(n, _)| n).collect();
    assert_eq!(names.len(), 9);
    assert_eq!(&names[6..], &["experts.2.a", "experts.2.b", "experts.2.bias"]);
    // Moving the old Var no longer moves its frozen copy.
    newest_before.b.set(&randn(&mut rng, &[2, 4])).unwrap();
    assert_eq!(snapshot(&l), after);
    // Trainable set: exactly the newest expert's A, B, b; no gradient reaches frozen ones.
    let trainable = l.library.trainable_vars();
    assert_eq!(trainable.len(), 3);
    let newest = l.library.newest().unwrap();
    let ids: Vec<_> = trainable.iter().map(|v| v.as_tensor().id()).collect();
    assert_eq!(
        ids,
        vec![newest.a.as_tensor().id(), newest.b.as_tensor().id(), newest.bias.as_ref().unwrap().as_tensor().id()]
    );
    newest.b.set(&randn(&mut rng, &[2, 4])).unwrap();
    let x = randn(&mut rng, &[2, 3]);
    let c = randn(&mut rng, &[2, 3]);
    let grads = l.forward(&x, &c).unwrap().sum_all().unwrap().backward().unwrap();
    for e in l.library.frozen() {
        assert!(!e.a.is_variable() && !e.b.is_variable());
        assert!(
            grads.get(&e.a).is_none() && grads.get(&e.b).is_none() && grads.get(e.bias.as_ref().unwrap()).is_none()
        );
    }
    assert!(trainable.iter().all(|v| grads.get(v.as_tensor()).is_some()));
}

fn tensors_vb(named: Vec<(String, Tensor)>) -> VarBuilder<'static> {
    VarBuilder::from_tensors(named.into_iter().collect::<HashMap<_, _>>(), DType::F64, &Device::Cpu)
}

fn linear_tensors(rng: &mut SplitMix64, prefix: &str, d_in: usize, d_out: usize) -> Vec<(String, Tensor)> {
    vec![(format!("{prefix}.weight"), randn(rng, &[d_out, d_in])), (format!("{prefix}.bias"), randn(rng, &[d_out]))]
}

fn add_trained_expert(rng: &mut SplitMix64, l: &mut LoraLinear, seed: u64) {
    l.library.add_expert(seed).unwrap();
    let cfg = l.config().clone();
    l.library.newest().unwrap().b.set(&(randn(rng, &[cfg.rank, cfg.d_out]) * 0.5).unwrap()).unwrap();
}

#[test]
fn attention_gradient() {
    let mut rng = SplitMix64::new(9);
    let (dim, heads, n, t, b) = (4, 2, 2, 2, 2);
    let mut named = Vec::new();
    for p in ["q", "k", "v", "out"] {
        named.extend(linear_tensors(&mut rng, p, dim, dim));
    }
    let mut att = BlockCausalAttention::new(tensors_vb(named), dim, heads, n, 2).unwrap();
    for s in 0..2 {
        add_trained_expert(&mut rng, &mut att.q, s);
        add_trained_expert(&mut rng, &mut att.v, 10 + s);
    }
    let x = Var::from_tensor(&(randn(&mut rng, &[b, t * n, dim]) * 0.7).unwrap()).unwrap();
    let c = var(&mut rng, &[b, 2]);
    let w = randn(&mut rng, &[b, t * n, dim]);
    let (qe, ve) = (att.q.library.newest().unwrap().clone(), att.v.library.newest().unwrap().clone());
    let vars = [("x", &x), ("c", &c), ("q.A_new", &qe.a), ("q.B_new", &qe.b), ("v.A_new", &ve.a), ("v.B_new", &ve.b)];
    check_grad("attention", &vars, &|| weighted_sum(&att.forward(&x, &c)?, &w));

    // Block causality: changing step 1's tokens leaves step 0's outputs alone, and changing
    // the second token of step 0 changes the first token's output.
    let y = att.forward(&x, &c).unwrap();
    let x2 = x.as_tensor().slice_assign(&[0..b, n..t * n, 0..dim], &randn(&mut rng, &[b, n, dim])).unwrap();
    let y2 = att.forward(&x2, &c).unwrap();
    let d0 = (y.narrow(1, 0, n).unwrap() - y2.narrow(1, 0, n).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
    assert_eq!(d0.to_scalar::<f64>().unwrap(), 0.0);
    let x3 = x.as_tensor().slice_assign(&[0..b, 1..2, 0..dim], &randn(&mut rng, &[b, 1, dim])).unwrap();
    let y3 = att.forward(&x3, &c).unwrap();
    let d1 = (y.narrow(1, 0, 1).unwrap() - y3.narrow(1, 0, 1).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d1.to_scalar::<f64>().unwrap() > 1e-6);
}

#[test]
fn film_gradient() {
    let mut rng = SplitMix64::new(10);
    let (text, hidden, dim) = (3, 5, 4);
    let mut named = linear_tensors(&mut rng, "l1", text, hidden);
    named.extend(linear_tensors(&mut rng, "l2", hidden, 2 * dim));
    let mut film = Film::new(tensors_vb(named), text, hidden, dim, 2).unwrap();
    add_trained_expert(&mut rng, &mut film.l1, 1);
    add_trained_expert(&mut rng, &mut film.l2, 2);
    let (tx, x, c) = (var(&mut rng, &[2, text]), var(&mut rng, &[2, 3, dim]), var(&mut rng, &[2, 1]));
    let w = randn(&mut rng, &[2, 3, dim]);
    let (e1, e2) = (film.l1.library.newest().unwrap().clone(), film.l2.library.newest().unwrap().clone());
    let vars = [("text", &tx), ("x", &x), ("c", &c), ("l1.A_new", &e1.a), ("l1.B_new", &e1.b), ("l2.B_new", &e2.b)];
    check_grad("film", &vars, &|| weighted_sum(&film.forward(&tx, &x, &c)?, &w));
}

#[test]
fn fresh_policy_film_starts_near_identity() {
    // gamma ≈ 0 at initialisation would multiply every token by ~0 (and their gradient)
    let cams = vec!["obs/agentview_rgb".to_string(), "obs/eye_in_hand_rgb".to_string()];
    let cfg = dmpel::learn::policy::PolicyConfig::cpu(cams);
    let (vm, policy) = dmpel::learn::checkpoint::build(&cfg, &Device::Cpu).unwrap();
    dmpel::learn::policy::init_vars(&vm, 0).unwrap();
    let text = Tensor::randn(0f32, 1.0, (2, cfg.text_dim), &Device::Cpu).unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 3, cfg.embed), &Device::Cpu).unwrap();
    let c = Tensor::zeros((2, 1), DType::F32, &Device::Cpu).unwrap();
    let y = policy.film.forward(&text, &x, &c).unwrap();
    let rel = ((&y - &x).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
        / x.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
    .sqrt();
    assert!(rel < 0.1, "FiLM at initialisation moves the tokens by {rel} of their norm");
}

#[test]
fn gmm_nll_gradient_and_value() {
    let mut rng = SplitMix64::new(12);
    let (b, k, a) = (3, 4, 2);
    let (mu, sc, lg) = (var(&mut rng, &[b, k, a]), var(&mut rng, &[b, k, a]), var(&mut rng, &[b, k]));
    let act = Var::from_tensor(&(randn(&mut rng, &[b, a]) * 0.5).unwrap().tanh().unwrap()).unwrap();
    let vars = [("means", &mu), ("scales", &sc), ("logits", &lg), ("actions", &act)];
    check_grad("gmm_nll", &vars, &|| Ok(gmm_nll(&mu, &sc, &lg, &act, RELEASE_MIN_STD)?.sum_all()?));

    // One mode, one dimension: the plain Gaussian NLL.
    let t = |v: f64, s: &[usize]| Tensor::full(v, s, &Device::Cpu).unwrap();
    for min_std in [RELEASE_MIN_STD, 0.05] {
        let nll =
            gmm_nll(&t(0.3, &[1, 1, 1]), &t(0.2, &[1, 1, 1]), &t(5.0, &[1, 1]), &t(0.1, &[1, 1]), min_std).unwrap();
        let (m, s) = (0.3f64.tanh(), (1.0 + 0.2f64.exp()).ln() + min_std);
        let want = 0.5 * ((0.1 - m) / s).powi(2) + s.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((nll.to_vec1::<f64>().unwrap()[0] - want).abs() < 1e-12);
    }
    // --min-std bounds the NLL from below: a constant dimension cannot win the loss
    let exact = gmm_nll(&t(0.3, &[1, 1, 1]), &t(-30.0, &[1, 1, 1]), &t(5.0, &[1, 1]), &t(0.3f64.tanh(), &[1, 1]), 0.05);
    let floor = 0.05f64.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln();
    assert!((exact.unwrap().to_vec1::<f64>().unwrap()[0] - floor).abs() < 1e-9);
    // Far-away actions with tiny std stay finite (log-sum-exp).
    let far = gmm_nll(&mu, &t(-30.0, &[b, k, a]), &lg, &t(0.99, &[b, a]), RELEASE_MIN_STD).unwrap();
    assert!(far.to_vec1::<f64>().unwrap().iter().all(|v| v.is_finite() && *v > 0.0));
}

/// The gripper logit's cross-entropy: its gradient, its value (−log σ(±l)), and the head's
/// NLL with a logit is the arm mixture's NLL plus it, every parameter getting gradient.
#[test]
fn gripper_logit_gradient_and_value() {
    let mut rng = SplitMix64::new(13);
    let (b, t, k, a) = (2, 3, 2, 2);
    let l = var(&mut rng, &[b * t]);
    let cmd = Tensor::new(&[1.0f64, -1.0, 1.0, -1.0, 0.7, -0.2], &Device::Cpu).unwrap();
    check_grad("gripper_bce", &[("logits", &l)], &|| Ok(gripper_bce(&l, &cmd)?.sum_all()?));
    let lv: Vec<f64> = l.flatten_all().unwrap().to_vec1().unwrap();
    let got: Vec<f64> = gripper_bce(&l, &cmd).unwrap().to_vec1().unwrap();
    for (i, (x, c)) in lv.iter().zip(cmd.to_vec1::<f64>().unwrap()).enumerate() {
        let y = if c > 0.0 { 1.0 } else { -1.0 };
        assert!((got[i] - (1.0 + (-y * x).exp()).ln()).abs() < 1e-12, "step {i}");
    }
    let (mu, sc, lg) = (var(&mut rng, &[b, t, k, a]), var(&mut rng, &[b, t, k, a]), var(&mut rng, &[b, t, k]));
    let g = var(&mut rng, &[b, t]);
    let arm = (randn(&mut rng, &[b, t, a]) * 0.5).unwrap().tanh().unwrap();
    let actions = Tensor::cat(&[&arm, &cmd.reshape((b, t, 1)).unwrap()], 2).unwrap();
    let mask = Tensor::ones((b, t), DType::F64, &Device::Cpu).unwrap();
    let out = || GmmOut {
        means: mu.as_tensor().clone(),
        scales: sc.as_tensor().clone(),
        logits: lg.as_tensor().clone(),
        min_std: 0.05,
        gripper: Some(g.as_tensor().clone()),
    };
    let vars = [("means", &mu), ("scales", &sc), ("logits", &lg), ("gripper", &g)];
    check_grad("head nll with a gripper logit", &vars, &|| out().nll(&actions, &mask));
    let flat = |x: &Var, d: usize| x.as_tensor().reshape(((b * t), d)).unwrap();
    let mixture = gmm_nll(
        &mu.as_tensor().reshape((b * t, k, a)).unwrap(),
        &sc.as_tensor().reshape((b * t, k, a)).unwrap(),
        &flat(&lg, k),
        &arm.reshape((b * t, a)).unwrap(),
        0.05,
    )
    .unwrap();
    let bce = gripper_bce(&g.as_tensor().reshape(b * t).unwrap(), &cmd).unwrap();
    let want = (mixture + bce).unwrap().mean_all().unwrap().to_scalar::<f64>().unwrap();
    let have = out().nll(&actions, &mask).unwrap().to_scalar::<f64>().unwrap();
    assert!((have - want).abs() < 1e-12, "{have} vs {want}");
}

#[test]
fn mode_mean_takes_likeliest_mode() {
    let means =
        Tensor::new(&[[[0.1f64, 0.2], [0.5, -0.5], [1.0, 2.0]], [[3.0, 0.0], [0.0, 0.0], [-1.0, 1.0]]], &Device::Cpu)
            .unwrap();
    let logits = Tensor::new(&[[0.0f64, 2.0, 1.0], [5.0, 0.0, 4.0]], &Device::Cpu).unwrap();
    let got: Vec<Vec<f64>> = mode_mean(&means, &logits).unwrap().to_vec2().unwrap();
    assert_eq!(got, vec![vec![0.5f64.tanh(), (-0.5f64).tanh()], vec![3.0f64.tanh(), 0.0]]);
}

fn tiny_router(dropout: f64) -> Router {
    let cfg =
        RouterConfig { input: 4, hidden: 5, groups: 2, experts: 4, top_k: 2, dropout, sizes: vec![], centre: vec![] };
    Router::new(cfg, 13, DType::F64, &Device::Cpu).unwrap()
}

#[test]
fn router_gradient() {
    let mut rng = SplitMix64::new(14);
    let router = tiny_router(0.5);
    let r = var(&mut rng, &[3, 4]);
    let w = randn(&mut rng, &[3, 8]);
    let named = router.named_vars();
    let mut vars: Vec<(&str, &Var)> = named.iter().map(|(n, v)| (n.as_str(), v)).collect();
    vars.push(("r", &r));
    // Same dropout mask at every evaluation: a fresh generator with the same seed.
    check_grad("router", &vars, &|| weighted_sum(&router.forward(&r, Some(&mut SplitMix64::new(15)))?, &w));
    let c: Vec<Vec<f64>> = router.forward(&r, Some(&mut SplitMix64::new(15))).unwrap().to_vec2().unwrap();
    let clean: Vec<Vec<f64>> = router.forward(&r, None).unwrap().to_vec2().unwrap();
    // training's coefficients are the clean ones or 0: inference sees what a kept sample trained with
    let (mut kept, mut dropped) = (0, 0);
    for (t, c) in c.iter().flatten().zip(clean.iter().flatten()) {
        if *t == 0.0 && *c != 0.0 {
            dropped += 1;
        } else {
            assert_eq!(t, c, "a kept coefficient is not rescaled");
            kept += (*c != 0.0) as usize;
        }
    }
    assert!(kept > 0 && dropped > 0, "p = 0.5 on 12 kept coefficients drops some and keeps some");
}

#[test]
fn top_k_keeps_k_largest_per_group() {
    let mut rng = SplitMix64::new(16);
    let (groups, d, k) = (3, 5, 3);
    let s = randn(&mut rng, &[4, groups * d]).abs().unwrap();
    let kept: Vec<Vec<f64>> = top_k_per_group(&s, groups, k).unwrap().to_vec2().unwrap();
    let orig: Vec<Vec<f64>> = s.to_vec2().unwrap();
    for (row, o) in kept.iter().zip(&orig) {
        for g in 0..groups {
            let (kg, og) = (&row[g * d..(g + 1) * d], &o[g * d..(g + 1) * d]);
            assert_eq!(kg.iter().filter(|v| **v != 0.0).count(), k);
            let min_kept = kg.iter().filter(|v| **v != 0.0).fold(f64::INFINITY, |a, b| a.min(*b));
            for (kv, ov) in kg.iter().zip(og) {
                assert!(*kv == 0.0 && *ov <= min_kept || kv == ov);
            }
        }
    }
    // Ties go to the lower index; k ≥ D keeps everything.
    let tie = Tensor::new(&[[1.0f64, 1.0, 1.0, 0.5, 1.0, 1.0]], &Device::Cpu).unwrap();
    let t: Vec<Vec<f64>> = top_k_per_group(&tie, 2, 2).unwrap().to_vec2().unwrap();
    assert_eq!(t, vec![vec![1.0, 1.0, 0.0, 0.0, 1.0, 1.0]]);
    let all: Vec<Vec<f64>> = top_k_per_group(&tie, 2, 3).unwrap().to_vec2().unwrap();
    assert_eq!(all, tie.to_vec2::<f64>().unwrap());
}

#[test]
fn router_growth_keeps_old_scores() {
    let mut rng = SplitMix64::new(17);
    let mut router = tiny_router(0.0);
    let r = randn(&mut rng, &[3, 4]);
    let before: Vec<Vec<f64>> = router.scores(&r).unwrap().to_vec2().unwrap();
    router.grow().unwrap();
    assert_eq!(router.config().experts, 5);
    let after: Vec<Vec<f64>> = router.scores(&r).unwrap().to_vec2().unwrap();
    for (b, a) in before.iter().zip(&after) {
        for g in 0..2 {
            assert_eq!(&a[g * 5..g * 5 + 4], &b[g * 4..(g + 1) * 4], "old scores changed");
            assert_eq!(a[g * 5 + 4], 1.0, "a new zero-initialised output scores 2·sigmoid(0)");
        }
    }
    assert_eq!(router.forward(&r, None).unwrap().dims(), &[3, 10]);
}

#[test]
fn pad_coefficients_per_group() {
    let old = Tensor::new(&[[1.0f64, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]], &Device::Cpu).unwrap();
    let p: Vec<Vec<f64>> = pad_coefficients(&old, 2, 4).unwrap().to_vec2().unwrap();
    assert_eq!(p, vec![vec![1.0, 2.0, 0.0, 0.0, 3.0, 4.0, 0.0, 0.0], vec![5.0, 6.0, 0.0, 0.0, 7.0, 8.0, 0.0, 0.0]]);
    assert!(pad_coefficients(&old, 2, 1).is_err());
    assert!(pad_coefficients(&old, 3, 4).is_err());
}

#[test]
fn router_pruning_removes_exactly_those_outputs_and_growth_follows() {
    let dev = Device::Cpu;
    let mut cfg = RouterConfig::new(4, 3, 3);
    cfg.top_k = 3;
    let mut r = Router::new(cfg, 5, DType::F32, &dev).unwrap();
    let x = Tensor::randn(0f32, 1.0, (2, 4), &dev).unwrap();
    let before: Vec<Vec<f32>> = r.scores(&x).unwrap().to_vec2().unwrap(); // groups of 3: [0..3) [3..6) [6..9)
    r.prune(1, &[0, 2]).unwrap();
    assert_eq!(r.config().group_sizes(), vec![3, 1, 3]);
    let after: Vec<Vec<f32>> = r.scores(&x).unwrap().to_vec2().unwrap();
    for (b, a) in before.iter().zip(&after) {
        let kept: Vec<f32> = [0, 1, 2, 4, 6, 7, 8].iter().map(|&i| b[i]).collect();
        assert_eq!(a, &kept, "the remaining outputs are the old ones, in order");
    }
    r.grow().unwrap();
    assert_eq!(r.config().group_sizes(), vec![4, 2, 4]);
    let grown: Vec<Vec<f32>> = r.scores(&x).unwrap().to_vec2().unwrap();
    for (a, g) in after.iter().zip(&grown) {
        // new outputs score 2·sigmoid(0) = 1; old ones unchanged
        let old: Vec<f32> = [0, 1, 2, 4, 6, 7, 8].iter().map(|&i| g[i]).collect();
        assert_eq!(&old[..], &a[..]);
        for i in [3, 5, 9] {
            assert!((g[i] - 1.0).abs() < 1e-6);
        }
    }
    // top-k inside groups of unequal size keeps min(k, size) per group
    let c: Vec<Vec<f32>> = r.forward(&x, None).unwrap().to_vec2().unwrap();
    for row in &c {
        let nz = |a: usize, b: usize| row[a..b].iter().filter(|v| **v != 0.0).count();
        assert_eq!((nz(0, 4), nz(4, 6), nz(6, 10)), (3, 2, 3));
    }
    assert!(r.prune(1, &[5]).is_err());
}

/// The input standardisation sits on differentiable paths (the tap path's pooled image
/// embedding): its gradient must reach the input.
#[test]
fn input_standardisation_gradient() {
    use dmpel::learn::normalize::{image_key, FeatureStats, InputNorm};
    use dmpel::learn::policy::PolicyConfig;
    let mut cfg = PolicyConfig::cpu(vec!["obs/agentview_rgb".into()]);
    let n = cfg.image_dim;
    let stats = FeatureStats {
        mean: (0..n).map(|i| 0.7 + 0.001 * i as f32).collect(),
        std: (0..n).map(|i| 0.005 + 0.0001 * i as f32).collect(),
        min: vec![0.0; n],
        max: vec![1.0; n],
        count: 100,
        scale_floor: None,
    };
    cfg.input_stats = Some([(image_key("obs/agentview_rgb"), stats)].into_iter().collect());
    let norm = InputNorm::new(&cfg, &Device::Cpu).unwrap();
    let mut rng = SplitMix64::new(31);
    let x = var(&mut rng, &[2, n]);
    let w = randn(&mut rng, &[2, n]);
    check_grad("input norm", &[("x", &x)], &|| weighted_sum(&norm.image(0, x.as_tensor())?, &w));
    // unknown keys and wrong widths are refused
    let mut bad = cfg.clone();
    if let Some(s) = bad.input_stats.as_mut() {
        let v = s.remove(&image_key("obs/agentview_rgb")).unwrap();
        s.insert("obs/ee_pos".into(), v);
    }
    assert!(InputNorm::new(&bad, &Device::Cpu).unwrap_err().to_string().contains("obs/ee_pos"));
    cfg.image_dim += 1;
    assert!(InputNorm::new(&cfg, &Device::Cpu).is_err());
}
