//! The coefficient-replay buffer end to end: router coefficients for a few samples of
//! two tasks (the library grows from 4 to 5 experts between them), stored compactly,
//! written as MCAP, read back, and padded for the grown library.
//!
//! ```text
//! cargo run --example replay_buffer -- OUT.replay.mcap > values.json
//! ```
//!
//! Prints, as JSON on stdout, the exact float32 values pushed (`r`, dense `c`), so an
//! independent reader can check the file: `tests/interop/test_replay.py` runs this
//! example (built by `cargo test`/`cargo build --examples`) and opens the file with
//! rosbags and mcap-ros2-support. Sizes go to stderr.

use anyhow::Context;
use candle_core::{DType, Device};
use dmpel::learn::replay::ReplayBuffer;
use dmpel::learn::router::top_k_per_group;
use dmpel::rng::SplitMix64;

const GROUPS: usize = 6;
const INPUT: usize = 37;
const TOP_K: usize = 3;

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).context("usage: replay_buffer OUT.replay.mcap")?;
    let mut rng = SplitMix64::new(7);
    let mut buf = ReplayBuffer::new(GROUPS, INPUT);
    let mut samples = Vec::new();
    for (task, experts, n) in [(0u32, 4usize, 5usize), (1, 5, 4)] {
        // r as a router input would be (embeddings, joints); scores as the router's 2·sigmoid
        let r = rng.normal_tensor((n, INPUT), DType::F32, &Device::Cpu)?;
        let s = (rng.uniform_tensor((n, GROUPS * experts), 1.0, DType::F32, &Device::Cpu)? + 1.0)?;
        let c = top_k_per_group(&s, GROUPS, TOP_K)?;
        buf.push_batch(task, &r, &c, experts)?;
        for (r, c) in r.to_vec2::<f32>()?.into_iter().zip(c.to_vec2::<f32>()?) {
            samples.push(serde_json::json!({ "task": task, "experts": experts, "r": r, "c": c }));
        }
    }
    buf.write(&out)?;
    let back = ReplayBuffer::read(&out)?;
    anyhow::ensure!(back == buf, "{out}: read back differs from what was written");
    let (r, c) = back.tensors(5, &Device::Cpu)?;
    eprintln!(
        "{} samples: r {:?}, c {:?}; payload {} bytes (dense fp32 {}), file {} bytes",
        back.len(),
        r.dims(),
        c.dims(),
        back.payload_bytes(),
        back.dense_fp32_bytes(5),
        std::fs::metadata(&out)?.len()
    );
    let json = serde_json::json!({ "groups": GROUPS, "input_dim": INPUT, "top_k": TOP_K, "samples": samples });
    println!("{json}");
    Ok(())
}
