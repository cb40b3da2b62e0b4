//! Image-tower benchmark: CLIP ViT-B/16 on LIBERO's native 128×128 frames (8×8 patches
//! and the class token), random weights (timing needs no real ones), against this
//! machine's own single-precision matrix-product rate measured in the same run.
//!
//!     cargo bench --bench clip            # DMPEL_BENCH_BATCH=32 DMPEL_BENCH_REPS=5
//!
//! GFLOP/s counts the matrix products of the forward (`ClipConfig::vision_flops`).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use dmpel::embed::clip::{random_weights, ClipConfig, ClipVision};

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Best of `reps` timings of `f`, after one warm-up call.
fn best(reps: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    f()?;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

fn main() -> candle_core::Result<()> {
    // what dmpel-data cache-embeddings runs with (an explicit RAYON_NUM_THREADS wins)
    dmpel::threads::pin_matmul_threads();
    let dev = Device::Cpu;
    let batch = env("DMPEL_BENCH_BATCH", 32);
    let reps = env("DMPEL_BENCH_REPS", 5);
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);

    // The machine's sgemm rate through the same library (candle's CPU matmul), best of
    // many short runs before and after the tower (the rate varies between runs here).
    let n = 1024;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let sgemm_reps = reps.max(20);
    let mut t_mm = best(sgemm_reps, || a.matmul(&b).map(|_| ()))?;

    let cfg = ClipConfig::vit_b16();
    let vision = ClipVision::new(&cfg, VarBuilder::from_tensors(random_weights(&cfg, 0, &dev)?, DType::F32, &dev))?;
    let side = 128;
    let x = Tensor::randn(0f32, 1.0, (batch, 3, side, side), &dev)?;
    let t = best(reps, || vision.forward(&x, None).map(|_| ()))?;
    t_mm = t_mm.min(best(sgemm_reps, || a.matmul(&b).map(|_| ()))?);
    let sgemm = 2.0 * (n * n * n) as f64 / t_mm / 1e9;
    let images_s = batch as f64 / t;
    let gflops = cfg.vision_flops(side) * images_s / 1e9;

    println!("clip ViT-B/16 at {side}x{side}, batch {batch}, f32, cpu ({threads} threads), best of {reps}");
    println!("  sgemm {n}x{n}x{n} (best of {})  {sgemm:8.1} GFLOP/s", 2 * sgemm_reps);
    println!(
        "  image tower              {images_s:8.1} images/s  {gflops:8.1} GFLOP/s  ({:.1} GFLOP/image)",
        cfg.vision_flops(side) / 1e9
    );
    println!("  tower / sgemm            {:8.2}", gflops / sgemm);
    Ok(())
}
