//! Learner benchmark: training samples/s and GFLOP/s of one optimisation step for the
//! `cpu` and `paper` presets, from cached embeddings (what lifelong learning runs) with
//! DMPEL's experts and router, and the FLOPs per step of a policy that re-runs the frozen
//! encoders on every step's frames instead (the official code's cost), same run.
//!
//!     cargo bench --bench learn            # DMPEL_BENCH_PRESETS=cpu,paper DMPEL_BENCH_REPS=3
//!
//! FLOPs count the matrix products (2·m·n·k) of forward + backward (backward ≈ 2×
//! forward for trained layers, 1× for frozen ones whose weight gradient is skipped).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use dmpel::learn::checkpoint::build;
use dmpel::learn::policy::{init_vars, Inputs, PolicyConfig, SUBMODULES};
use dmpel::learn::router::{Router, RouterConfig};
use dmpel::learn::train::{OptimConfig, Trainer};

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

fn env(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

/// Matrix-product FLOPs of one policy forward per sample (T steps, N tokens).
fn policy_flops(c: &PolicyConfig, experts: usize) -> f64 {
    let (t, n, e) = (c.context as f64, c.tokens_per_step() as f64, c.embed as f64);
    let l = t * n;
    let lin = |rows: f64, i: usize, o: usize| 2.0 * rows * i as f64 * o as f64;
    let mut f = 0.0;
    f += c.cameras.len() as f64 * lin(t, c.image_dim, c.embed)
        + lin(t, c.joint_dim, c.embed)
        + lin(t, c.gripper_dim, c.embed);
    f += lin(1.0, c.text_dim, c.text_dim) + lin(1.0, c.text_dim, c.film_hidden) + lin(1.0, c.film_hidden, 2 * c.embed);
    for _ in 0..c.layers {
        f += 4.0 * lin(l, c.embed, c.embed) + 2.0 * 2.0 * l * l * e + lin(l, c.embed, c.mlp) + lin(l, c.mlp, c.embed);
    }
    f += lin(t, c.embed, c.head_hidden) + lin(t, c.head_hidden, c.head_hidden);
    f += lin(t, c.head_hidden, 2 * c.modes * c.action_dim + c.modes);
    // LoRA deltas: x·A (d_in·r) then ·B (r·d_out) per adapted layer row, ~ 2·rows·r·(d_in+d_out)
    let lora = 2.0 * (c.rank as f64) * (l * 4.0 * e * c.layers as f64 + t * 4.0 * e);
    f + if experts > 0 { lora } else { 0.0 }
}

fn main() -> anyhow::Result<()> {
    // the thread pools dmpel-learn runs with (an explicit CANDLE_NUM_THREADS wins)
    let pool = dmpel::threads::apply_learner_default();
    let matmul = dmpel::threads::pin_matmul_threads();
    let purge = dmpel::alloc::apply_learner_default();
    println!("CANDLE_NUM_THREADS={pool} RAYON_NUM_THREADS={matmul} MIMALLOC_PURGE_DELAY={purge}");
    let dev = Device::Cpu;
    let reps: usize = env("DMPEL_BENCH_REPS", "3").parse()?;
    let batch = 32;
    let cams = vec!["obs/agentview_rgb".to_string(), "obs/eye_in_hand_rgb".to_string()];
    println!("preset  experts  step_ms  samples/s  GFLOP/s  flops/step(cached)  flops/step(re-run encoders)  ratio  trainable");
    for preset in env("DMPEL_BENCH_PRESETS", "cpu,paper").split(',') {
        let cfg = match preset {
            "cpu" => PolicyConfig::cpu(cams.clone()),
            "paper" => PolicyConfig::paper(cams.clone()),
            p => anyhow::bail!("unknown preset {p}"),
        };
        let (vm, mut policy) = build(&cfg, &dev)?;
        init_vars(&vm, 0)?;
        let d = 3;
        for k in 0..d {
            policy.add_experts(k as u64)?;
        }
        let mut rc = RouterConfig::new(cfg.router_input(), SUBMODULES.len(), d);
        rc.top_k = 3;
        let router = Router::new(rc, 1, DType::F32, &dev)?;
        let mut vars = policy.expert_vars();
        vars.extend(router.named_vars().into_iter().map(|(_, v)| v));
        let trainable: usize = vars.iter().map(|v| v.elem_count()).sum();
        let mut trainer = Trainer::new(vars, OptimConfig::default(), 1000)?;
        let t = cfg.context;
        let x = Inputs {
            images: (0..2)
                .map(|_| Tensor::randn(0f32, 1.0, (batch, t, cfg.image_dim), &dev))
                .collect::<Result<_, _>>()?,
            taps: None,
            text: Tensor::randn(0f32, 1.0, (batch, cfg.text_dim), &dev)?,
            joint: Tensor::randn(0f32, 1.0, (batch, t, 7), &dev)?,
            gripper: Tensor::randn(0f32, 1.0, (batch, t, 2), &dev)?,
        };
        let actions = (Tensor::randn(0f32, 0.3, (batch, t, 7), &dev)?.tanh()? * 0.9)?;
        let mask = Tensor::ones((batch, t), DType::F32, &dev)?;
        let r = x.router_input(&mask, &policy.norm)?;
        let mut step = || -> anyhow::Result<()> {
            let c = router.forward(&r, None)?;
            let out = policy.forward(&x, Some(&c), None)?;
            let loss = out.nll(&actions, &mask)?;
            trainer.step(&loss)?;
            Ok(())
        };
        step()?;
        let mut best = f64::INFINITY;
        for _ in 0..reps {
            let t0 = Instant::now();
            step()?;
            best = best.min(t0.elapsed().as_secs_f64());
        }
        // frozen base: forward + input-gradient backward ≈ 2× forward
        let f_cached = 2.0 * policy_flops(&cfg, d) * batch as f64;
        let enc = cfg.clip.vision_flops(128) * (cfg.cameras.len() * t) as f64 * batch as f64;
        let f_rerun = f_cached + enc;
        println!(
            "{preset:6}  {d:7}  {:7.1}  {:9.1}  {:7.2}  {:18.3e}  {:27.3e}  {:5.1}x  {trainable}",
            best * 1e3,
            batch as f64 / best,
            f_cached / best / 1e9,
            f_cached,
            f_rerun,
            f_rerun / f_cached
        );
    }
    Ok(())
}
