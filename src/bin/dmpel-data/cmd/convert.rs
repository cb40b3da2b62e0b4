use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::Context;
use dmpel::convert::{convert_file, output_name, ConvertOptions, Outcome as Done};
use dmpel::format::writer::{Compression, WriterOptions};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use super::{collect_inputs, mib, parse_size};
use crate::{Outcome, UsageError};

#[derive(clap::Args)]
pub struct Args {
    /// LIBERO HDF5 files, or folders searched for *.hdf5 / *.h5
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output folder (created if missing); one <input stem>.mcap per input
    #[arg(short, long)]
    output: PathBuf,
    /// Target uncompressed chunk size (e.g. 4M, 512K)
    #[arg(long, default_value = "4M", value_parser = parse_size)]
    chunk_size: u64,
    /// Chunk compression
    #[arg(long, value_enum, default_value_t = Compression::Zstd)]
    compression: Compression,
    /// Files converted at once (default: one per core)
    #[arg(short, long)]
    jobs: Option<usize>,
    /// Replace outputs that were converted from a different source
    #[arg(long)]
    overwrite: bool,
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let inputs = collect_inputs(&a.inputs, &["hdf5", "h5"])?;
    let mut names: BTreeMap<String, &PathBuf> = BTreeMap::new();
    for p in &inputs {
        if let Some(prev) = names.insert(output_name(p), p) {
            return Err(UsageError(format!(
                "{} and {} would both be written as {}",
                prev.display(),
                p.display(),
                output_name(p)
            ))
            .into());
        }
    }
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("cannot create output folder {}", a.output.display()))?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let jobs = a.jobs.unwrap_or(cores).clamp(1, inputs.len().max(1));
    // Cores left over by file-level parallelism compress chunks in zstd's worker threads.
    let zstd_threads = (cores / jobs).max(1) as u32;
    let opts = ConvertOptions {
        writer: WriterOptions {
            compression: a.compression,
            chunk_size: a.chunk_size,
            compression_threads: zstd_threads,
        },
        overwrite: a.overwrite,
    };
    let sizes: Vec<u64> = inputs.iter().map(|p| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)).collect();
    let pb = ProgressBar::new(sizes.iter().sum());
    pb.set_style(
        ProgressStyle::with_template("{spinner} converting [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let pool = rayon::ThreadPoolBuilder::new().num_threads(jobs).build().context("cannot start worker threads")?;
    let started = Instant::now();
    let results: Vec<_> = pool.install(|| {
        inputs
            .par_iter()
            .zip(&sizes)
            .map(|(p, &size)| {
                let done = AtomicU64::new(0);
                let progress = |b: u64| {
                    let before = done.fetch_add(b, Ordering::Relaxed);
                    pb.inc(b.min(size.saturating_sub(before)));
                };
                let t = Instant::now();
                let r = convert_file(p, &a.output, &opts, &progress);
                pb.inc(size.saturating_sub(done.load(Ordering::Relaxed)));
                (r, t.elapsed().as_secs_f64())
            })
            .collect()
    });
    pb.finish_and_clear();
    let mut failed = Vec::new();
    let mut total_in = 0u64;
    for (p, (r, secs)) in inputs.iter().zip(results) {
        match r {
            Ok(Done::Written { output, episodes, steps, input_bytes, output_bytes }) => {
                total_in += input_bytes;
                println!(
                    "wrote {} ({episodes} episodes, {steps} steps, {:.1} MiB -> {:.1} MiB, {:.0} MiB/s)",
                    output.display(),
                    mib(input_bytes),
                    mib(output_bytes),
                    mib(input_bytes) / secs.max(1e-9)
                );
            }
            Ok(Done::UpToDate { output }) => println!("up to date {}", output.display()),
            Err(e) => {
                eprintln!("error: {e}");
                failed.push(p.clone());
            }
        }
    }
    let secs = started.elapsed().as_secs_f64();
    if inputs.len() > 1 {
        println!(
            "converted {} of {} files, {:.1} MiB in {secs:.1} s",
            inputs.len() - failed.len(),
            inputs.len(),
            mib(total_in)
        );
    }
    if failed.is_empty() {
        Ok(Outcome::Ok)
    } else if failed.len() < inputs.len() {
        let list: Vec<String> = failed.iter().map(|p| p.display().to_string()).collect();
        eprintln!("skipped {} bad file(s): {}", failed.len(), list.join(", "));
        Ok(Outcome::Skipped)
    } else {
        anyhow::bail!("no file converted")
    }
}
