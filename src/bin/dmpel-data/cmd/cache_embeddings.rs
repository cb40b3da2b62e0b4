use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use dmpel::embed::cache::{cache_file, cache_name, CacheOptions, Outcome as Done};
use dmpel::embed::preprocess::ImageSize;
use dmpel::embed::{self, DeviceKind, Encoder, StoreDType};
use dmpel::format::writer::WriterOptions;
use indicatif::{ProgressBar, ProgressStyle};

use super::collect_inputs;
use crate::{Outcome, UsageError};

#[derive(clap::Args)]
pub struct Args {
    /// Prepared .mcap files, or folders searched for them
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Encoder folder: Hugging Face's openai/clip-vit-base-patch16 layout (model.safetensors,
    /// tokenizer.json, config.json) or a dmpel policy checkpoint [default: the HF cache]
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Output folder [default: next to each prepared file]; one <task>.clip.mcap per input
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    /// Frames at their own size with resampled position embeddings, or resized to 224
    #[arg(long, value_enum, default_value_t = ImageSize::Native)]
    image_size: ImageSize,
    /// Also store the image tokens entering this block (0-based) of the image tower
    #[arg(long)]
    tap_block: Option<usize>,
    /// Frames per forward pass
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Storage type of the vectors (f32 for exact comparisons)
    #[arg(long, value_enum, default_value_t = StoreDType::F16)]
    dtype: StoreDType,
    #[arg(long, value_enum, default_value_t = DeviceKind::Cpu)]
    device: DeviceKind,
    /// Replace caches computed from another source or by another encoder
    #[arg(long)]
    overwrite: bool,
    /// Print the caches this run would write, one JSON object a line (input, output),
    /// and compute nothing (the encoder is not loaded): the work a sharded run
    /// (pipelines/ray_job.py) hands out
    #[arg(long)]
    list: bool,
    /// Cache only this prepared file (as --list prints it); repeatable
    #[arg(long, value_name = "INPUT")]
    only: Vec<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let inputs = collect_inputs(&a.inputs, &["mcap"])?;
    let cache_of = |p: &PathBuf| {
        a.cache_dir.clone().unwrap_or_else(|| p.parent().map(PathBuf::from).unwrap_or_default()).join(cache_name(p))
    };
    let mut names: BTreeMap<PathBuf, &PathBuf> = BTreeMap::new();
    for p in &inputs {
        let out = cache_of(p);
        if let Some(prev) = names.insert(out.clone(), p) {
            return Err(UsageError(format!(
                "{} and {} would both be cached as {}",
                prev.display(),
                p.display(),
                out.display()
            ))
            .into());
        }
    }
    for p in &a.only {
        if !inputs.contains(p) {
            return Err(UsageError(format!("--only {}: not among the inputs", p.display())).into());
        }
    }
    if a.list {
        for p in inputs.iter().filter(|p| a.only.is_empty() || a.only.contains(p)) {
            let l = serde_json::json!({"input": p.display().to_string(), "output": cache_of(p).display().to_string()});
            println!("{l}");
        }
        return Ok(Outcome::Ok);
    }
    let inputs: Vec<PathBuf> = inputs.into_iter().filter(|p| a.only.is_empty() || a.only.contains(p)).collect();
    if let Some(d) = &a.cache_dir {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create cache folder {}", d.display()))?;
    }
    let device = embed::device(a.device)?;
    let files = embed::locate(a.weights.as_deref())?;
    let encoder = Encoder::load(&files, &device)?;
    let opts = CacheOptions {
        image_size: a.image_size,
        tap_block: a.tap_block,
        dtype: a.dtype,
        batch: a.batch as usize,
        overwrite: a.overwrite,
        writer: WriterOptions::default(),
    };
    let mut frames_total = 0u64;
    for p in &inputs {
        if let Ok(f) = dmpel::format::reader::PreparedFile::open(p) {
            let cams = f.keys().iter().filter(|k| !k.is_low_dim()).count();
            frames_total += (f.episodes().iter().map(|e| e.num_steps).sum::<usize>() * cams) as u64;
        }
    }
    let pb = ProgressBar::new(frames_total);
    pb.set_style(
        ProgressStyle::with_template("{spinner} embedding [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut failed = Vec::new();
    let mut frames_done = 0usize;
    for p in &inputs {
        let dir = a.cache_dir.clone().unwrap_or_else(|| p.parent().map(PathBuf::from).unwrap_or_default());
        let t = Instant::now();
        let r = cache_file(p, &dir, &encoder, &opts, &|n| pb.inc(n));
        let secs = t.elapsed().as_secs_f64();
        match r {
            Ok(Done::Written { output, frames, episodes }) => {
                frames_done += frames;
                pb.suspend(|| {
                    println!(
                        "wrote {} ({episodes} episodes, {frames} frames, {:.1} frames/s)",
                        output.display(),
                        frames as f64 / secs.max(1e-9)
                    )
                });
            }
            Ok(Done::UpToDate { output }) => pb.suspend(|| println!("up to date {}", output.display())),
            Err(e) => {
                pb.suspend(|| eprintln!("error: {e}"));
                failed.push(p.clone());
            }
        }
    }
    pb.finish_and_clear();
    if inputs.len() > 1 {
        println!(
            "cached {} of {} files, {frames_done} frames in {:.1} s",
            inputs.len() - failed.len(),
            inputs.len(),
            started.elapsed().as_secs_f64()
        );
    }
    if failed.is_empty() {
        Ok(Outcome::Ok)
    } else if failed.len() < inputs.len() {
        let list: Vec<String> = failed.iter().map(|p| p.display().to_string()).collect();
        eprintln!("skipped {} file(s): {}", failed.len(), list.join(", "));
        Ok(Outcome::Skipped)
    } else {
        anyhow::bail!("no file cached")
    }
}
