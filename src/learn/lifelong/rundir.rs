//! The run directory (pipelines/RUNS.md): `run.json` (what was asked, [`RunFile`]),
//! one folder per finished task (`task-KK/`: the checkpoint, `state.json`
//! ([`TaskState`]), DMPEL's `replay.mcap` and `pruning.json`), `last` (the newest
//! finished task), and resuming after it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};

use super::config::{LifelongConfig, Method};
use crate::learn::data::TaskSpec;
use crate::learn::replay::ReplayBuffer;
use crate::results::GradStats;

pub const RUN_FORMAT: &str = "dmpel.run";

/// What a run was asked to do (`run.json`); a resumed run must ask the same.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunFile {
    pub format: String,
    pub method: Method,
    pub suite: String,
    pub pretrained: PathBuf,
    pub tasks: Vec<TaskSpec>,
    pub config: LifelongConfig,
}

/// Per-task training record (`state.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TaskState {
    pub slot: usize,
    pub epochs: usize,
    pub losses: Vec<f64>,
    /// Gradient norms before clipping, per epoch, and how often clipping fired.
    #[serde(default)]
    pub grad_norms: Vec<GradStats>,
    pub evaluated_epochs: Vec<usize>,
    /// Selection score per evaluated epoch: success (closed loop) or held-out NLL.
    pub scores: Vec<f64>,
    pub chosen_epoch: usize,
    pub trainable: usize,
    /// Every parameter of the policy after the task (base, experts, router).
    #[serde(default)]
    pub total: usize,
    pub experts: usize,
    pub replay_samples: usize,
    pub replay_bytes: usize,
    pub er_bytes: usize,
    pub replay_loss: Vec<f64>,
    /// Mean coefficient per sub-module and expert on this task's training windows under the KEPT
    /// checkpoint's router (the chosen epoch, before coefficient replay); L2M: the share of
    /// the windows that retrieve each modulator under the kept keys.
    pub activation: Vec<Vec<f64>>,
    /// DMPEL: after this task's coefficient replay and pruning, the router's mean
    /// coefficient per sub-module and expert on every task's replay samples so far,
    /// `[task][sub-module][expert]`: how the saved router routes each task.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub routing: Vec<Vec<Vec<f64>>>,
    /// Experts per sub-module after this task (after pruning).
    #[serde(default)]
    pub experts_per_group: Vec<usize>,
    #[serde(default)]
    pub pruned: Vec<PruneEvent>,
    /// PackNet: mean loss per epoch of retraining the kept elements.
    #[serde(default)]
    pub retrain_loss: Vec<f64>,
    /// What the method stores beyond the policy's weights after this task (PackNet: the
    /// mask files of every task so far; IsCiL: the prototype files; tail-paper: every
    /// task's copy of state, fusion and head; L2M: its pool of modulators and their keys,
    /// f32, which live in `policy.safetensors`), bytes.
    #[serde(default)]
    pub storage_bytes: usize,
    pub wall_s: f64,
}

/// One pruning: after task `after_task`, experts `removed` of sub-module `group`
/// (indices at that time) left every layer and the router (`task-KK/pruning.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PruneEvent {
    pub after_task: usize,
    pub group: usize,
    pub removed: Vec<usize>,
}

/// The folder of the task at position `slot`.
pub fn task_dir(run: &Path, slot: usize) -> PathBuf {
    run.join(format!("task-{slot:02}"))
}

/// Creates the run directory, or checks a resumed one against `runfile`; writes
/// `run.json`. Returns the first task still to learn.
pub fn open(
    run: &Path,
    runfile: &RunFile,
    resume: bool,
    overwrite: bool,
    log: &dyn Fn(String),
) -> anyhow::Result<usize> {
    let mut start = 0;
    if run.exists() {
        if resume {
            let text = std::fs::read_to_string(run.join("run.json"))
                .with_context(|| format!("{}: not a run directory (no run.json)", run.display()))?;
            let old: RunFile = serde_json::from_str(&text)?;
            if serde_json::to_value(&old)? != serde_json::to_value(runfile)? {
                bail!("{}: was started with other settings (run.json differs); use another --out", run.display());
            }
            if let Ok(last) = std::fs::read_to_string(run.join("last")) {
                let last = last.trim();
                start = last.strip_prefix("task-").and_then(|n| n.parse::<usize>().ok()).map(|n| n + 1).unwrap_or(0);
                log(format!("resuming {} after {last}", run.display()));
            }
        } else if overwrite {
            std::fs::remove_dir_all(run).with_context(|| format!("{}: cannot remove", run.display()))?;
        } else {
            bail!("{}: already exists (pass --resume to continue it or --overwrite to start over)", run.display());
        }
    }
    std::fs::create_dir_all(run)?;
    write_atomic(&run.join("run.json"), &serde_json::to_string_pretty(runfile)?)?;
    Ok(start)
}

/// Records the task at position `slot` as the newest finished one (`last`).
pub fn set_last(run: &Path, slot: usize) -> anyhow::Result<()> {
    write_atomic(&run.join("last"), &format!("task-{slot:02}\n"))
}

/// A task folder being written: `task-KK.tmp`, emptied first; [`TaskFolder::commit`]
/// replaces `task-KK` with it.
pub struct TaskFolder {
    pub dir: PathBuf,
    pub tmp: PathBuf,
}

impl TaskFolder {
    pub fn new(run: &Path, slot: usize) -> Self {
        let dir = task_dir(run, slot);
        let tmp = dir.with_extension("tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        TaskFolder { dir, tmp }
    }

    /// Writes `state.json` and puts the folder in place.
    pub fn commit(self, state: &TaskState) -> anyhow::Result<()> {
        write_atomic(&self.tmp.join("state.json"), &serde_json::to_string_pretty(state)?)?;
        if self.dir.exists() {
            std::fs::remove_dir_all(&self.dir)?;
        }
        std::fs::rename(&self.tmp, &self.dir)?;
        Ok(())
    }
}

/// Every pruning of finished tasks before `slot`, in order.
pub fn prune_events(run: &Path, slot: usize) -> anyhow::Result<Vec<PruneEvent>> {
    let mut out = Vec::new();
    for k in 0..slot {
        let p = task_dir(run, k).join("pruning.json");
        if let Ok(text) = std::fs::read_to_string(&p) {
            let ev: Vec<PruneEvent> =
                serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
            out.extend(ev);
        }
    }
    Ok(out)
}

/// Task `k`'s replay samples in today's expert numbering (later prunings applied).
pub fn read_replay(run: &Path, k: usize, events: &[PruneEvent]) -> anyhow::Result<ReplayBuffer> {
    let mut b = ReplayBuffer::read(task_dir(run, k).join("replay.mcap"))?;
    for e in events.iter().filter(|e| e.after_task >= k) {
        b.remove_experts(e.group, &e.removed)?;
    }
    Ok(b)
}

/// The state of the finished task at position `k`.
pub fn read_state(run: &Path, k: usize) -> anyhow::Result<TaskState> {
    let text = std::fs::read_to_string(task_dir(run, k).join("state.json"))?;
    Ok(serde_json::from_str::<TaskState>(&text)?)
}

/// Writes `text` to `path` through the project's one atomic write ([`crate::atomic`]).
pub fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    crate::atomic::write_atomic(path, text.as_bytes()).with_context(|| format!("{}: cannot write", path.display()))
}
