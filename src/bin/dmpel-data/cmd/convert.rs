use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::Context;
use dmpel::convert::lerobot::{convert_task, task_jobs, TaskJob};
use dmpel::convert::{convert_file, output_name, ConvertOptions, Outcome as Done};
use dmpel::format::writer::{Compression, WriterOptions};
use dmpel::lerobot::{self, MapRule, Preset};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use super::{collect_inputs, mib, parse_size};
use crate::{Outcome, UsageError};

#[derive(clap::Args)]
pub struct Args {
    /// LIBERO HDF5 files, folders searched for *.hdf5 / *.h5, or LeRobot dataset folders
    /// (v2.0, v2.1, v3.0: the folder holding meta/info.json, or a hub cache folder)
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output folder (created if missing); one <input stem>.mcap per LIBERO file, one
    /// <task text>.mcap per task of a LeRobot dataset
    #[arg(short, long)]
    output: PathBuf,
    /// LeRobot: map a feature (or part of a vector) to an output key, repeatable:
    /// TARGET=SOURCE[START:END][:f64], e.g. obs/gripper_states=observation.state[6:8]:f64
    /// (SOURCE may list alternatives: a|b). See datasets/FORMAT.md
    #[arg(long = "map", value_name = "RULE", value_parser = MapRule::parse)]
    map: Vec<MapRule>,
    /// LeRobot: a named mapping, applied before --map rules
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// LeRobot: keep `image` features (PNG/JPEG bytes in the parquet) as they are stored,
    /// as sensor_msgs/CompressedImage, instead of decoding them to rgb8 Image (the
    /// default); video frames are always decoded
    #[arg(long)]
    keep_compressed: bool,
    /// LeRobot: a video frame serves a timestamp when within this many seconds of it
    #[arg(long, default_value_t = 1e-4)]
    video_tolerance: f64,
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
    /// Print the outputs this run would write, one JSON object a line (output, input,
    /// task_index for a LeRobot task, what), and convert nothing: the work a sharded run
    /// (pipelines/ray_job.py) hands out
    #[arg(long)]
    list: bool,
    /// Convert only this input (a file or LeRobot dataset folder, as --list prints it);
    /// repeatable. Other inputs are left out unread
    #[arg(long, value_name = "INPUT")]
    only: Vec<PathBuf>,
    /// LeRobot: convert only the task with this index; repeatable
    #[arg(long, value_name = "N")]
    task_index: Vec<i64>,
}

/// One output to write.
enum Job {
    Libero(PathBuf),
    LeRobot(TaskJob),
}

impl Job {
    fn output_name(&self) -> String {
        match self {
            Job::Libero(p) => output_name(p),
            Job::LeRobot(t) => t.output_name.clone(),
        }
    }

    fn describe(&self) -> String {
        match self {
            Job::Libero(p) => p.display().to_string(),
            Job::LeRobot(t) => format!("{} (task {}: {})", t.plan.root.display(), t.task_index, t.task),
        }
    }

    /// Progress units: bytes for LIBERO files, frames for LeRobot tasks.
    fn size(&self) -> u64 {
        match self {
            Job::Libero(p) => std::fs::metadata(p).map(|m| m.len()).unwrap_or(0),
            Job::LeRobot(t) => t.frames,
        }
    }
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let mut rules = a.preset.map(|p| p.rules()).unwrap_or_default();
    rules.extend(a.map.iter().cloned());
    let chosen = |p: &PathBuf| a.only.is_empty() || a.only.contains(p);
    let mut hdf5_inputs = Vec::new();
    let mut jobs = Vec::new();
    // Each job's input as named (a LeRobot dataset's folder, a LIBERO file): what --only takes.
    let mut job_inputs: Vec<PathBuf> = Vec::new();
    // LeRobot inputs whose plan failed: with --list, listed for their own run to report.
    let mut unplanned: Vec<PathBuf> = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    let mut seen: Vec<PathBuf> = Vec::new();
    for p in &a.inputs {
        if p.is_dir() {
            if let Some(root) = lerobot::dataset_root(p) {
                if !chosen(p) {
                    continue;
                }
                seen.push(p.clone());
                match lerobot::plan(&root, &rules, a.keep_compressed) {
                    Ok(plan) => {
                        for t in task_jobs(plan) {
                            if a.task_index.is_empty() || a.task_index.contains(&t.task_index) {
                                jobs.push(Job::LeRobot(t));
                                job_inputs.push(p.clone());
                            }
                        }
                    }
                    Err(e @ lerobot::LeRobotError::Usage(_)) => return Err(UsageError(e.to_string()).into()),
                    Err(_) if a.list => unplanned.push(p.clone()),
                    Err(e) => {
                        eprintln!("error: {e}");
                        failed.push(p.display().to_string());
                    }
                }
                continue;
            }
        }
        hdf5_inputs.push(p.clone());
    }
    if !hdf5_inputs.is_empty() {
        for f in collect_inputs(&hdf5_inputs, &["hdf5", "h5"])?.into_iter().filter(chosen) {
            seen.push(f.clone());
            jobs.push(Job::Libero(f.clone()));
            job_inputs.push(f);
        }
    }
    let unplanned_any = !unplanned.is_empty() || !failed.is_empty();
    for p in &a.only {
        if !seen.contains(p) {
            return Err(UsageError(format!("--only {}: not among the inputs", p.display())).into());
        }
    }
    for n in &a.task_index {
        if !jobs.iter().any(|j| matches!(j, Job::LeRobot(t) if t.task_index == *n)) && !unplanned_any {
            return Err(UsageError(format!("--task-index {n}: no LeRobot input has a task with this index")).into());
        }
    }
    let mut names: BTreeMap<String, String> = BTreeMap::new();
    for j in &jobs {
        if let Some(prev) = names.insert(j.output_name(), j.describe()) {
            return Err(UsageError(format!(
                "{} and {} would both be written as {}",
                prev,
                j.describe(),
                j.output_name()
            ))
            .into());
        }
    }
    if a.list {
        for p in &unplanned {
            let p = p.display().to_string();
            println!("{}", serde_json::json!({"input": p, "what": p}));
        }
        for (j, p) in jobs.iter().zip(&job_inputs) {
            let mut l = serde_json::json!({
                "input": p.display().to_string(),
                "output": a.output.join(j.output_name()).display().to_string(),
                "what": j.describe(),
            });
            if let Job::LeRobot(t) = j {
                l["task_index"] = t.task_index.into();
            }
            println!("{l}");
        }
        return Ok(Outcome::Ok);
    }
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("cannot create output folder {}", a.output.display()))?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let njobs = a.jobs.unwrap_or(cores).clamp(1, jobs.len().max(1));
    // Cores left over by file-level parallelism compress chunks in zstd's worker threads.
    let zstd_threads = (cores / njobs).max(1) as u32;
    let opts = ConvertOptions {
        writer: WriterOptions {
            compression: a.compression,
            chunk_size: a.chunk_size,
            compression_threads: zstd_threads,
        },
        overwrite: a.overwrite,
        map_rules: rules,
        video_tolerance_s: a.video_tolerance,
        decode_threads: (cores / njobs).max(1),
    };
    let sizes: Vec<u64> = jobs.iter().map(Job::size).collect();
    let pb = ProgressBar::new(sizes.iter().sum());
    pb.set_style(
        ProgressStyle::with_template(if jobs.iter().all(|j| matches!(j, Job::Libero(_))) {
            "{spinner} converting [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} eta {eta}"
        } else {
            "{spinner} converting [{bar:30}] {pos}/{len} eta {eta}"
        })
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let pool = rayon::ThreadPoolBuilder::new().num_threads(njobs).build().context("cannot start worker threads")?;
    let started = Instant::now();
    let results: Vec<_> = pool.install(|| {
        jobs.par_iter()
            .zip(&sizes)
            .map(|(job, &size)| {
                let done = AtomicU64::new(0);
                let progress = |b: u64| {
                    let before = done.fetch_add(b, Ordering::Relaxed);
                    pb.inc(b.min(size.saturating_sub(before)));
                };
                let t = Instant::now();
                let r = match job {
                    Job::Libero(p) => convert_file(p, &a.output, &opts, &progress),
                    Job::LeRobot(tj) => convert_task(tj, &a.output, &opts, &progress),
                };
                pb.inc(size.saturating_sub(done.load(Ordering::Relaxed)));
                (r, t.elapsed().as_secs_f64())
            })
            .collect()
    });
    pb.finish_and_clear();
    let mut total_in = 0u64;
    let mut skipped_episodes = 0usize;
    let mut ok_outputs = 0usize;
    for (job, (r, secs)) in jobs.iter().zip(results) {
        match r {
            Ok(Done::Written { output, episodes, steps, input_bytes, output_bytes, skipped }) => {
                ok_outputs += 1;
                total_in += input_bytes;
                let rate = match job {
                    Job::Libero(_) => format!("{:.0} MiB/s", mib(input_bytes) / secs.max(1e-9)),
                    Job::LeRobot(_) => format!("{:.0} steps/s", steps as f64 / secs.max(1e-9)),
                };
                println!(
                    "wrote {} ({episodes} episodes, {steps} steps, {:.1} MiB -> {:.1} MiB, {rate})",
                    output.display(),
                    mib(input_bytes),
                    mib(output_bytes),
                );
                for s in &skipped {
                    eprintln!("error: skipped {s}");
                }
                skipped_episodes += skipped.len();
            }
            Ok(Done::UpToDate { output }) => {
                ok_outputs += 1;
                println!("up to date {}", output.display())
            }
            Err(e) => {
                eprintln!("error: {e}");
                failed.push(job.describe());
            }
        }
    }
    let secs = started.elapsed().as_secs_f64();
    if jobs.len() > 1 {
        println!("converted {} of {} files, {:.1} MiB in {secs:.1} s", ok_outputs, jobs.len(), mib(total_in));
    }
    if failed.is_empty() && skipped_episodes == 0 {
        Ok(Outcome::Ok)
    } else if ok_outputs > 0 {
        if !failed.is_empty() {
            eprintln!("skipped {} bad file(s): {}", failed.len(), failed.join(", "));
        }
        if skipped_episodes > 0 {
            eprintln!("skipped {skipped_episodes} bad episode(s)");
        }
        Ok(Outcome::Skipped)
    } else {
        anyhow::bail!("no file converted")
    }
}
