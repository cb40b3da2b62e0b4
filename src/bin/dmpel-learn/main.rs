//! `dmpel-learn`: pretraining, lifelong learning (DMPEL and baselines), run reports, and
//! the ridge probe of frozen embeddings.
//!
//! A thin main over `dmpel::learn`: parse, build the options, run, and map the outcome
//! to an exit code (0 ok, 1 error, 2 bad arguments). Progress goes to stderr; the last
//! line of stdout is the path of what was written.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use dmpel::learn::data::Manifest;
use dmpel::learn::gmm::ActionChoice;
use dmpel::learn::lifelong::{self, EvalConfig, LifelongConfig, Method, RouterGrowth, RunOptions, Selection};
use dmpel::learn::policy::RouterWindow;
use dmpel::learn::pretrain::{self, PretrainOptions};
use dmpel::learn::probe::{self, Heldout, ProbeFile, ProbeOptions, DEFAULT_TARGETS};
use dmpel::learn::render::RenderMeshes;
use dmpel::learn::schedule::Schedule;
use dmpel::learn::train::OptimConfig;

#[derive(Parser)]
#[command(name = "dmpel-learn", version, about = "Pretrain and lifelong-train DMPEL policies and baselines")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Multitask behaviour cloning with full fine-tuning, encoders included
    Pretrain(PretrainArgs),
    /// Learn tasks one at a time from a pretrained policy (DMPEL or a baseline)
    Lifelong(Box<LifelongArgs>),
    /// Write the report (Markdown + SVG plots) of finished runs
    Report(ReportArgs),
    /// Ridge probe: cached image embeddings → low-dim state keys, R² on held-out demos
    Probe(ProbeArgs),
}

/// Which tasks: a manifest, or the simulator's demo report plus the prepared folder.
#[derive(Args)]
struct DataArgs {
    /// Suite manifest (JSON, format `dmpel.suite`)
    #[arg(long, conflicts_with = "demos_report")]
    manifest: Option<PathBuf>,
    /// The demo report of `tools/dmpel-sim generate` (`<suite>_report.json`): tasks in its order
    #[arg(long, requires = "prepared")]
    demos_report: Option<PathBuf>,
    /// Folder of the prepared MCAP files (with --demos-report)
    #[arg(long)]
    prepared: Option<PathBuf>,
    /// Folder of the embedding caches (with --demos-report; default: the prepared folder)
    #[arg(long)]
    caches: Option<PathBuf>,
}

impl DataArgs {
    fn manifest(&self, with_caches: bool) -> anyhow::Result<Manifest> {
        match (&self.manifest, &self.demos_report, &self.prepared) {
            (Some(m), _, _) => Ok(Manifest::load(m)?),
            (None, Some(r), Some(p)) => {
                let caches = if with_caches { Some(self.caches.as_deref().unwrap_or(p)) } else { None };
                Ok(Manifest::from_demos_report(r, p, caches)?)
            }
            _ => Err(UsageError("give --manifest, or --demos-report with --prepared".into()).into()),
        }
    }
}

#[derive(Args)]
struct OptimArgs {
    /// Learning rate (the paper: 1e-4)
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0.1)]
    weight_decay: f64,
    /// Gradient-norm clip
    #[arg(long, default_value_t = 100.0)]
    grad_clip: f64,
    /// `cosine` (the paper) or `one-cycle` (the release)
    #[arg(long, default_value = "cosine")]
    schedule: String,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl OptimArgs {
    fn config(&self) -> anyhow::Result<OptimConfig> {
        let schedule = match self.schedule.as_str() {
            "cosine" => Schedule::cosine(),
            "one-cycle" => Schedule::one_cycle(),
            s => return Err(UsageError(format!("--schedule `{s}`: expected cosine or one-cycle")).into()),
        };
        Ok(OptimConfig {
            lr: self.lr,
            weight_decay: self.weight_decay,
            clip: self.grad_clip,
            schedule,
            ..Default::default()
        })
    }
}

#[derive(Args)]
struct PretrainArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Policy sizes: `cpu` (the embedded default) or `paper`
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Start the encoders from a CLIP folder (HF layout); default: from scratch
    #[arg(long)]
    clip_weights: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    /// Floor added to the GMM's softplus std (the release: 1e-4). The default 0.05 keeps
    /// near-delta modes on the gripper and rotations from winning the loss (with 1e-4 the
    /// likeliest mode ignores the inputs; measured in tools/sim/README.md, "Learning")
    #[arg(long, default_value_t = dmpel::learn::gmm::DEFAULT_MIN_STD)]
    min_std: f64,
    #[command(flatten)]
    optim: OptimArgs,
    /// Output checkpoint folder
    #[arg(short, long)]
    out: PathBuf,
    #[arg(long)]
    overwrite: bool,
}

#[derive(Args)]
struct LifelongArgs {
    #[command(flatten)]
    data: DataArgs,
    #[arg(long, value_enum, default_value = "dmpel")]
    method: Method,
    /// The pretrained checkpoint (`dmpel-learn pretrain -o`)
    #[arg(long)]
    pretrained: PathBuf,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    #[command(flatten)]
    optim: OptimArgs,
    /// How each task's checkpoint is chosen
    #[arg(long, value_enum, default_value = "heldout-nll")]
    selection: Selection,
    /// Demos per task held out for `--selection heldout-nll`
    #[arg(long, default_value_t = 1)]
    heldout: usize,
    #[arg(long, default_value_t = 2)]
    eval_every: usize,
    /// Experts kept per sub-module (k)
    #[arg(long, default_value_t = 3)]
    top_k: usize,
    #[arg(long, value_enum, default_value = "grow")]
    router_growth: RouterGrowth,
    #[arg(long, default_value_t = 0.15)]
    router_dropout: f64,
    /// Fraction of the task's training windows whose (r, c) pair, under the kept router, is stored for coefficient replay
    #[arg(long, default_value_t = 0.05)]
    replay_ratio: f64,
    #[arg(long, default_value_t = 10)]
    replay_epochs: usize,
    /// Pruning threshold ξ on the accumulated coefficient (the paper: 0.01); default: no pruning
    #[arg(long)]
    prune_threshold: Option<f64>,
    /// Prune every this many tasks (the paper: 10 in its 30-task run)
    #[arg(long, default_value_t = 1)]
    prune_every: usize,
    /// ER: fraction of each task's windows kept
    #[arg(long, default_value_t = 0.2)]
    er_fraction: f64,
    #[arg(long, default_value_t = 0.9)]
    ewc_gamma: f64,
    #[arg(long, default_value_t = 5e4)]
    ewc_lambda: f64,
    /// PackNet: share of a task's free weights it keeps after the task
    #[arg(long, default_value_t = 0.25)]
    packnet_keep: f64,
    /// PackNet: epochs of retraining the kept weights after pruning
    #[arg(long, default_value_t = 2)]
    packnet_retrain_epochs: usize,
    /// The tap path: the image tower's blocks from N on train with experts on q and v,
    /// from caches computed with `cache-embeddings --tap-block N`
    #[arg(long)]
    tap_block: Option<usize>,
    /// The closed-loop evaluator (`tools/dmpel-sim`); with it, every task is evaluated after training
    #[arg(long)]
    sim: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    sim_workers: usize,
    #[arg(long, default_value_t = 10)]
    selection_episodes: usize,
    #[arg(long, default_value_t = 20)]
    report_episodes: usize,
    #[arg(long)]
    max_steps: Option<usize>,
    /// How the evaluator's policy reads actions (passed as `eval --action`); default: the
    /// evaluator's own (the likeliest mode's mean)
    #[arg(long, value_enum)]
    eval_action: Option<ActionChoice>,
    /// Visual meshes the evaluator's cameras draw (passed as `eval --render-meshes`);
    /// default: what the training demos record. The other kind is allowed, with a warning
    #[arg(long, value_enum)]
    render_meshes: Option<RenderMeshes>,
    /// Override the pretrained policy's GMM std floor (stored in every checkpoint)
    #[arg(long)]
    min_std: Option<f64>,
    /// Override which window steps the router averages (stored in every checkpoint);
    /// default: the pretrained policy's (the paper's `mean`)
    #[arg(long, value_enum)]
    router_window: Option<RouterWindow>,
    /// DMPEL: the router's learning rate while a task trains; default: --lr (the
    /// schedule scales both alike)
    #[arg(long)]
    router_lr: Option<f64>,
    /// Run directory
    #[arg(short, long)]
    out: PathBuf,
    /// Continue a run that stopped (same settings)
    #[arg(long)]
    resume: bool,
    #[arg(long, conflicts_with = "resume")]
    overwrite: bool,
    /// Stop after this many tasks (the run can be resumed)
    #[arg(long)]
    stop_after: Option<usize>,
}

#[derive(Args)]
struct ReportArgs {
    /// Run directories (each with results.json)
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    /// Wall time per pipeline stage (JSON object: stage → seconds)
    #[arg(long)]
    stages: Option<PathBuf>,
    #[arg(short, long)]
    out: PathBuf,
}

#[derive(Args)]
struct ProbeArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Held-out demos: `alternate` (odd-numbered demos of every file) or a folder of
    /// prepared files whose caches are in --heldout-caches
    #[arg(long, default_value = "alternate")]
    heldout: String,
    /// Folder of the held-out files' caches (default: the --heldout folder)
    #[arg(long)]
    heldout_caches: Option<PathBuf>,
    /// A low-dim key to probe besides obs/ee_pos and obs/gripper_states (repeatable), e.g. obs/object_poses
    #[arg(long = "target")]
    targets: Vec<String>,
    /// Camera embeddings used as features (default: obs/agentview_rgb and obs/eye_in_hand_rgb)
    #[arg(long = "camera")]
    cameras: Vec<String>,
    /// Ridge penalty per training sample on standardised features (λ = ridge·n)
    #[arg(long, default_value_t = 1e-3)]
    ridge: f64,
    /// Output JSON
    #[arg(short, long)]
    out: PathBuf,
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn log(msg: String) {
    eprintln!("{msg}");
}

fn check_min_std(v: f64) -> anyhow::Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(UsageError(format!("--min-std {v}: must be a positive number")).into())
    }
}

fn pretrain_cmd(a: PretrainArgs) -> anyhow::Result<PathBuf> {
    check_min_std(a.min_std)?;
    let opts = PretrainOptions {
        manifest: a.data.manifest(false)?,
        preset: a.preset,
        clip: a.clip_weights,
        epochs: a.epochs,
        batch: a.optim.batch,
        optim: a.optim.config()?,
        seed: a.optim.seed,
        min_std: a.min_std,
        out: a.out,
        overwrite: a.overwrite,
        device: candle_core::Device::Cpu,
    };
    pretrain::pretrain(&opts, &log)
}

fn lifelong_cmd(a: LifelongArgs) -> anyhow::Result<PathBuf> {
    let mut c = LifelongConfig::new(a.method);
    c.epochs = a.epochs;
    c.batch = a.optim.batch;
    c.optim = a.optim.config()?;
    c.seed = a.optim.seed;
    c.selection = a.selection;
    c.heldout = a.heldout;
    c.eval_every = a.eval_every;
    c.top_k = a.top_k;
    c.router_growth = a.router_growth;
    c.router_dropout = a.router_dropout;
    c.replay_ratio = a.replay_ratio;
    c.replay_epochs = a.replay_epochs;
    c.er_fraction = a.er_fraction;
    c.ewc_gamma = a.ewc_gamma;
    c.ewc_lambda = a.ewc_lambda;
    if !(0.0..=1.0).contains(&a.packnet_keep) {
        return Err(UsageError(format!("--packnet-keep {}: must be a share in [0, 1]", a.packnet_keep)).into());
    }
    c.packnet_keep = a.packnet_keep;
    c.packnet_retrain_epochs = a.packnet_retrain_epochs;
    c.tap_block = a.tap_block;
    c.prune_threshold = a.prune_threshold;
    c.prune_every = a.prune_every;
    c.min_std = a.min_std.map(check_min_std).transpose()?;
    c.router_window = a.router_window;
    c.router_lr = a.router_lr;
    let manifest = a.data.manifest(true)?;
    if a.selection == Selection::ClosedLoop && a.sim.is_none() {
        return Err(UsageError("--selection closed-loop needs --sim (the evaluator, tools/dmpel-sim)".into()).into());
    }
    let trained_on = training_render(&manifest)?;
    let render_meshes = a.render_meshes.or(trained_on);
    if let (Some(t), Some(e)) = (trained_on, render_meshes) {
        if t != e && a.sim.is_some() {
            eprintln!(
                "warning: the demos were rendered with {} meshes and the evaluation draws {} meshes: the policy \
                 will see images unlike its training data\nhint: pass --render-meshes {} (or regenerate the demos \
                 with tools/dmpel-sim generate --render-meshes {})",
                t.name(),
                e.name(),
                t.name(),
                e.name()
            );
        }
    }
    c.eval = match a.sim {
        Some(p) => Some(EvalConfig {
            program: std::fs::canonicalize(&p).with_context(|| format!("--sim {}: not found", p.display()))?,
            suite: manifest.suite.clone(),
            workers: a.sim_workers,
            selection_episodes: a.selection_episodes,
            report_episodes: a.report_episodes,
            max_steps: a.max_steps,
            action: a.eval_action,
            render_meshes,
        }),
        None => None,
    };
    let opts = RunOptions {
        manifest,
        pretrained: a.pretrained,
        out: a.out,
        config: c,
        resume: a.resume,
        overwrite: a.overwrite,
        stop_after: a.stop_after,
    };
    lifelong::run(&opts, &log)
}

fn probe_files(m: &Manifest) -> anyhow::Result<Vec<ProbeFile>> {
    m.tasks
        .iter()
        .map(|t| {
            let cache = t.cache.clone().with_context(|| format!("task {}: no embedding cache", t.name))?;
            Ok(ProbeFile { prepared: t.prepared.clone(), cache })
        })
        .collect()
}

fn probe_cmd(a: ProbeArgs) -> anyhow::Result<PathBuf> {
    let train = probe_files(&a.data.manifest(true)?)?;
    let heldout = if a.heldout == "alternate" {
        if a.heldout_caches.is_some() {
            return Err(UsageError("--heldout-caches goes with --heldout DIR".into()).into());
        }
        Heldout::Alternate
    } else {
        let dir = PathBuf::from(&a.heldout);
        let caches = a.heldout_caches.clone().unwrap_or_else(|| dir.clone());
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .with_context(|| format!("--heldout {}: neither `alternate` nor a readable folder", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
                n.ends_with(".mcap") && !n.ends_with(".clip.mcap")
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(UsageError(format!("--heldout {}: no prepared .mcap files there", dir.display())).into());
        }
        let files = files
            .into_iter()
            .map(|p| ProbeFile { cache: caches.join(dmpel::embed::cache::cache_name(&p)), prepared: p })
            .collect();
        Heldout::Files(files)
    };
    let mut targets: Vec<String> = DEFAULT_TARGETS.iter().map(|s| s.to_string()).collect();
    for t in a.targets {
        if !targets.contains(&t) {
            targets.push(t);
        }
    }
    let cameras = if a.cameras.is_empty() {
        dmpel::learn::pretrain::CAMERAS.iter().map(|s| s.to_string()).collect()
    } else {
        a.cameras
    };
    let opts = ProbeOptions { train, heldout, cameras, targets, ridge: a.ridge, out: a.out };
    let report = probe::probe(&opts)?;
    print!("{}", report.table());
    Ok(opts.out)
}

fn report_cmd(a: ReportArgs) -> anyhow::Result<PathBuf> {
    Ok(dmpel::report::write_report(&a.runs, a.stages.as_deref(), &a.out)?)
}

fn main() -> ExitCode {
    // candle's CPU thread pool spins on barriers between small ops; with two cores (and
    // the simulator's workers beside it) one thread is several times faster for these
    // model sizes (benches/learn.rs). An explicit CANDLE_NUM_THREADS wins.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let cli = Cli::parse();
    let out = match cli.command {
        Command::Pretrain(a) => pretrain_cmd(a),
        Command::Lifelong(a) => lifelong_cmd(*a),
        Command::Report(a) => report_cmd(a),
        Command::Probe(a) => probe_cmd(a),
    };
    match out {
        Ok(p) => {
            println!("{}", Path::new(&p).display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// The render every task's demos record; an error when they disagree (one run trains on
/// one kind of images).
fn training_render(manifest: &Manifest) -> anyhow::Result<Option<RenderMeshes>> {
    let mut kind: Option<(RenderMeshes, std::path::PathBuf)> = None;
    for t in &manifest.tasks {
        let Some(k) = dmpel::learn::render::recorded(&t.prepared)? else { continue };
        match &kind {
            Some((first, p)) if *first != k => anyhow::bail!(
                "{} records render_meshes {} but {} records {}: one run trains on one kind of render",
                t.prepared.display(),
                k.name(),
                p.display(),
                first.name()
            ),
            Some(_) => {}
            None => kind = Some((k, t.prepared.clone())),
        }
    }
    Ok(kind.map(|k| k.0))
}

#[cfg(test)]
mod tests {
    #[test]
    fn cli_is_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
