//! One module per subcommand, and the arguments several of them share: which tasks
//! (`DataArgs`) and the optimiser (`OptimArgs`).

pub mod lifelong;
pub mod pretrain;
pub mod probe;
pub mod report;

use std::path::PathBuf;

use dmpel::learn::data::Manifest;
use dmpel::learn::lifelong::LifelongConfig;
use dmpel::learn::schedule::Schedule;
use dmpel::learn::train::OptimConfig;

use crate::UsageError;

/// Which tasks: a manifest, or the simulator's demo report plus the prepared folder.
#[derive(clap::Args)]
pub struct DataArgs {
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
    pub fn manifest(&self, with_caches: bool) -> anyhow::Result<Manifest> {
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

/// The learning-rate schedule by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ScheduleName {
    /// Cosine annealing to 0 (the paper)
    Cosine,
    /// PyTorch's OneCycleLR with its defaults (the release)
    OneCycle,
}

impl ScheduleName {
    fn of(s: &Schedule) -> Self {
        match s {
            Schedule::Cosine { .. } => ScheduleName::Cosine,
            Schedule::OneCycle { .. } => ScheduleName::OneCycle,
        }
    }

    fn schedule(self) -> Schedule {
        match self {
            ScheduleName::Cosine => Schedule::cosine(),
            ScheduleName::OneCycle => Schedule::one_cycle(),
        }
    }
}

/// The optimiser, the batch and the seed (pretraining and lifelong learning alike);
/// defaults from `OptimConfig::default()` and `LifelongConfig`.
#[derive(clap::Args)]
pub struct OptimArgs {
    /// Learning rate (the paper: 1e-4)
    #[arg(long, default_value_t = OptimConfig::default().lr)]
    lr: f64,
    #[arg(long, default_value_t = OptimConfig::default().weight_decay)]
    weight_decay: f64,
    /// Gradient-norm clip
    #[arg(long, default_value_t = OptimConfig::default().clip)]
    grad_clip: f64,
    #[arg(long, value_enum, default_value_t = ScheduleName::of(&OptimConfig::default().schedule))]
    schedule: ScheduleName,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_BATCH)]
    pub batch: usize,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_SEED)]
    pub seed: u64,
}

impl OptimArgs {
    pub fn config(&self) -> OptimConfig {
        OptimConfig {
            lr: self.lr,
            weight_decay: self.weight_decay,
            clip: self.grad_clip,
            schedule: self.schedule.schedule(),
            ..Default::default()
        }
    }
}

/// A GMM std floor must be a positive number.
pub fn check_min_std(v: f64) -> anyhow::Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(UsageError(format!("--min-std {v}: must be a positive number")).into())
    }
}
