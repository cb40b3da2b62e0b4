//! What a lifelong run is asked to do, stored in `run.json`: the method, its
//! hyperparameters and the closed-loop evaluator. The only source of defaults: the
//! command line (`dmpel-learn lifelong`) parses [`LifelongConfig`] itself, and its
//! defaults are the constants here.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::learn::gmm::ActionChoice;
pub use crate::learn::method::Method;
use crate::learn::packnet;
use crate::learn::policy::RouterWindow;
use crate::learn::render::RenderMeshes;
use crate::learn::train::OptimConfig;
use crate::results::SelectionSource;

/// How the checkpoint of each task is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Closed-loop success in the simulator on the selection initial states.
    ClosedLoop,
    /// Held-out demonstration NLL (the last `--heldout` demos of each task), lower is better.
    HeldoutNll,
    /// The last epoch.
    Last,
}

impl Selection {
    /// What `results.json` calls it.
    pub fn source(self) -> SelectionSource {
        match self {
            Selection::ClosedLoop => SelectionSource::ClosedLoop,
            Selection::HeldoutNll => SelectionSource::HeldoutNll,
            Selection::Last => SelectionSource::Last,
        }
    }
}

/// Router growth at a new task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RouterGrowth {
    /// The paper: one more output per sub-module in the last layer.
    Grow,
    /// The release: a new router per task, last bias so every coefficient starts at 1/k.
    Rebuild,
}

/// Where DMPEL's router input is centred. Both read the input standardised with the
/// pretraining set's statistics (the policy's `InputNorm`); the choice is what the router
/// subtracts from it before its first layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RouterCentre {
    /// Nothing: the pretraining set's mean is the centre (the runs before this option).
    #[default]
    Pretraining,
    /// The mean router input over the training windows of the task the router is built
    /// at (the first task; every task under `--router-growth rebuild`), recorded in the
    /// router's configuration so that replay and the runtime subtract the same.
    FirstTask,
}

/// The closed-loop evaluator: `tools/dmpel-sim eval` (pipelines/RUNS.md).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalConfig {
    pub program: PathBuf,
    pub suite: String,
    pub workers: usize,
    pub selection_episodes: usize,
    pub report_episodes: usize,
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// How the evaluated policy reads its actions (`tools/dmpel-sim eval --action`);
    /// None: the evaluator's default (the likeliest mode's mean).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<ActionChoice>,
    /// The visual meshes the evaluator's cameras draw (`eval --render-meshes`); None: the
    /// evaluator's default (simplified).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub render_meshes: Option<RenderMeshes>,
}

impl EvalConfig {
    pub const DEFAULT_WORKERS: usize = 2;
    pub const DEFAULT_SELECTION_EPISODES: usize = 10;
    pub const DEFAULT_REPORT_EPISODES: usize = 20;
}

/// Everything a lifelong run is asked to do (stored in `run.json`). Its command-line
/// form is `dmpel-learn lifelong`'s: the fields without a flag here (`batch`, `optim`,
/// `seed`, `eval`) come from the flags they share with `pretrain` and from `--sim`.
#[derive(Clone, Debug, Serialize, Deserialize, clap::Args)]
pub struct LifelongConfig {
    #[arg(long, value_enum, default_value_t = Method::Dmpel)]
    pub method: Method,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_EPOCHS)]
    pub epochs: usize,
    #[arg(skip = LifelongConfig::DEFAULT_BATCH)]
    pub batch: usize,
    #[arg(skip)]
    pub optim: OptimConfig,
    /// Evaluate every this many epochs (and always at the last)
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_EVAL_EVERY)]
    pub eval_every: usize,
    /// How each task's checkpoint is chosen
    #[arg(long, value_enum, default_value_t = LifelongConfig::DEFAULT_SELECTION)]
    pub selection: Selection,
    /// Demos per task held out for `--selection heldout-nll`
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_HELDOUT)]
    pub heldout: usize,
    /// Experts kept per sub-module (k)
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_TOP_K)]
    pub top_k: usize,
    #[arg(long, value_enum, default_value_t = LifelongConfig::DEFAULT_ROUTER_GROWTH)]
    pub router_growth: RouterGrowth,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_ROUTER_DROPOUT)]
    pub router_dropout: f64,
    /// Every training window that holds a gripper switch (open↔close) is seen this many
    /// times per epoch (1: once, like every other window)
    #[serde(default = "default_switch_copies")]
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_SWITCH_COPIES)]
    pub switch_copies: usize,
    /// DMPEL: what the router subtracts from its (standardised) input
    #[serde(default)]
    #[arg(long, value_enum, default_value_t = LifelongConfig::DEFAULT_ROUTER_CENTRE)]
    pub router_centre: RouterCentre,
    /// Fraction of the task's training windows whose (r, c) pair, under the kept router, is stored for coefficient replay
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_REPLAY_RATIO)]
    pub replay_ratio: f64,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_REPLAY_EPOCHS)]
    pub replay_epochs: usize,
    /// Pruning threshold ξ on the accumulated coefficient (the paper: 0.01); default: no pruning
    ///
    /// Pruning (METHOD.md §5.5): drop experts whose accumulated coefficient is at most
    /// this (ξ), every `prune_every` tasks. The accumulated coefficient is a SUM over the
    /// tasks since the last pruning of the expert's per-sample MEAN coefficient on that
    /// task's training windows (the kept router). None: no pruning (the release).
    #[serde(default)]
    #[arg(long)]
    pub prune_threshold: Option<f64>,
    /// Prune every this many tasks (the paper: 10 in its 30-task run)
    #[serde(default = "default_prune_every")]
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_PRUNE_EVERY)]
    pub prune_every: usize,
    /// ER: fraction of each task's windows kept
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_ER_FRACTION)]
    pub er_fraction: f64,
    /// ER: stored samples of earlier tasks joining every batch
    #[arg(skip = LifelongConfig::DEFAULT_ER_BATCH)]
    pub er_batch: usize,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_EWC_GAMMA)]
    pub ewc_gamma: f64,
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_EWC_LAMBDA)]
    pub ewc_lambda: f64,
    /// PackNet: share of a task's free weights it keeps after the task (the paper: 25%)
    #[serde(default = "default_packnet_keep")]
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_PACKNET_KEEP)]
    pub packnet_keep: f64,
    /// PackNet: epochs of retraining the kept weights after pruning
    #[serde(default = "default_packnet_retrain_epochs")]
    #[arg(long, default_value_t = LifelongConfig::DEFAULT_PACKNET_RETRAIN_EPOCHS)]
    pub packnet_retrain_epochs: usize,
    /// PackNet: who trains the biases and norms, which every task shares (no mask splits
    /// them)
    #[serde(default = "default_packnet_shared")]
    #[arg(long, value_enum, default_value_t = LifelongConfig::DEFAULT_PACKNET_SHARED)]
    pub packnet_shared: packnet::Shared,
    /// The tap path: the image tower's blocks from N on train with experts on q and v,
    /// from caches computed with `cache-embeddings --tap-block N`
    #[serde(default)]
    #[arg(long)]
    pub tap_block: Option<usize>,
    #[arg(skip)]
    pub seed: u64,
    #[serde(default)]
    #[arg(skip)]
    pub eval: Option<EvalConfig>,
    /// Override the pretrained policy's GMM std floor (stored in every checkpoint)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[arg(long)]
    pub min_std: Option<f64>,
    /// Override which window steps the router averages (stored in every checkpoint, so
    /// that the runtime averages the same ones); default: the pretrained policy's (the
    /// paper's `mean`)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[arg(long, value_enum)]
    pub router_window: Option<RouterWindow>,
    /// DMPEL: the router's learning rate, while a task trains and in coefficient replay;
    /// default: --lr (the schedule scales both alike)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[arg(long)]
    pub router_lr: Option<f64>,
}

impl LifelongConfig {
    pub const DEFAULT_EPOCHS: usize = 10;
    pub const DEFAULT_BATCH: usize = 32;
    pub const DEFAULT_EVAL_EVERY: usize = 2;
    pub const DEFAULT_SELECTION: Selection = Selection::HeldoutNll;
    pub const DEFAULT_HELDOUT: usize = 1;
    pub const DEFAULT_TOP_K: usize = 3;
    pub const DEFAULT_ROUTER_GROWTH: RouterGrowth = RouterGrowth::Grow;
    pub const DEFAULT_ROUTER_DROPOUT: f64 = 0.15;
    pub const DEFAULT_ROUTER_CENTRE: RouterCentre = RouterCentre::Pretraining;
    pub const DEFAULT_SWITCH_COPIES: usize = 1;
    pub const DEFAULT_REPLAY_RATIO: f64 = 0.05;
    pub const DEFAULT_REPLAY_EPOCHS: usize = 10;
    pub const DEFAULT_PRUNE_EVERY: usize = 1;
    pub const DEFAULT_ER_FRACTION: f64 = 0.2;
    pub const DEFAULT_ER_BATCH: usize = 32;
    pub const DEFAULT_EWC_GAMMA: f64 = 0.9;
    pub const DEFAULT_EWC_LAMBDA: f64 = 5e4;
    pub const DEFAULT_PACKNET_KEEP: f64 = packnet::KEEP;
    pub const DEFAULT_PACKNET_RETRAIN_EPOCHS: usize = 2;
    pub const DEFAULT_PACKNET_SHARED: packnet::Shared = packnet::Shared::FirstTask;
    pub const DEFAULT_SEED: u64 = 0;

    /// `method` with every default.
    pub fn new(method: Method) -> Self {
        LifelongConfig {
            method,
            epochs: Self::DEFAULT_EPOCHS,
            batch: Self::DEFAULT_BATCH,
            optim: OptimConfig::default(),
            eval_every: Self::DEFAULT_EVAL_EVERY,
            selection: Self::DEFAULT_SELECTION,
            heldout: Self::DEFAULT_HELDOUT,
            top_k: Self::DEFAULT_TOP_K,
            router_growth: Self::DEFAULT_ROUTER_GROWTH,
            router_dropout: Self::DEFAULT_ROUTER_DROPOUT,
            router_centre: Self::DEFAULT_ROUTER_CENTRE,
            switch_copies: Self::DEFAULT_SWITCH_COPIES,
            replay_ratio: Self::DEFAULT_REPLAY_RATIO,
            replay_epochs: Self::DEFAULT_REPLAY_EPOCHS,
            prune_threshold: None,
            prune_every: Self::DEFAULT_PRUNE_EVERY,
            er_fraction: Self::DEFAULT_ER_FRACTION,
            er_batch: Self::DEFAULT_ER_BATCH,
            ewc_gamma: Self::DEFAULT_EWC_GAMMA,
            ewc_lambda: Self::DEFAULT_EWC_LAMBDA,
            packnet_keep: Self::DEFAULT_PACKNET_KEEP,
            packnet_retrain_epochs: Self::DEFAULT_PACKNET_RETRAIN_EPOCHS,
            packnet_shared: Self::DEFAULT_PACKNET_SHARED,
            tap_block: None,
            seed: Self::DEFAULT_SEED,
            eval: None,
            min_std: None,
            router_window: None,
            router_lr: None,
        }
    }
}

// serde's defaults for fields that older `run.json` files lack: the same constants

fn default_switch_copies() -> usize {
    LifelongConfig::DEFAULT_SWITCH_COPIES
}

fn default_prune_every() -> usize {
    LifelongConfig::DEFAULT_PRUNE_EVERY
}

fn default_packnet_keep() -> f64 {
    LifelongConfig::DEFAULT_PACKNET_KEEP
}

fn default_packnet_retrain_epochs() -> usize {
    LifelongConfig::DEFAULT_PACKNET_RETRAIN_EPOCHS
}

/// Runs recorded before `packnet_shared` existed kept the shared parameters pretrained,
/// so an older `run.json` resumes as it ran (not the command line's default).
fn default_packnet_shared() -> packnet::Shared {
    packnet::Shared::Frozen
}
