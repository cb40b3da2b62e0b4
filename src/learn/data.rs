//! What the learner trains on: a suite manifest (ordered tasks, their prepared MCAP files
//! and embedding caches), each task's episodes loaded through the library's readers, and
//! batches of T-step windows.
//!
//! Training from caches reads only low-dimensional channels of the prepared file
//! (actions, joint and gripper states: no image chunk is decompressed) and the cached
//! embeddings. Pretraining reads the camera frames instead (the encoders train too).
//! One task's episodes are held in memory at a time (plus what a replay method keeps).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::normalize::InputNorm;
use super::policy::{Inputs, PolicyConfig};
use crate::embed::cache::{embed_topic, tap_topic, CacheFile, INSTRUCTION_TOPIC};
use crate::format::reader::PreparedFile;
use crate::rng::SplitMix64;

pub const ACTIONS: &str = "actions";
pub const JOINT: &str = "obs/joint_states";
pub const GRIPPER: &str = "obs/gripper_states";

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{0}: {1}")]
    File(PathBuf, String),
    #[error("{0}: {1}")]
    Manifest(PathBuf, String),
}

type Result<T> = std::result::Result<T, DataError>;

/// One task of a suite: where its data is.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TaskSpec {
    /// The suite's task id (what the simulator calls it).
    pub task_id: usize,
    pub name: String,
    pub prepared: PathBuf,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cache: Option<PathBuf>,
}

/// An ordered task list: the lifelong sequence or a pretraining set.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub suite: String,
    pub tasks: Vec<TaskSpec>,
}

pub const MANIFEST_FORMAT: &str = "dmpel.suite";

#[derive(Deserialize)]
struct DemosReport {
    suite: String,
    tasks: Vec<DemosReportTask>,
}

#[derive(Deserialize)]
struct DemosReportTask {
    task_index: usize,
    task_name: String,
    file: String,
    demos_written: usize,
}

impl Manifest {
    /// Reads a manifest; relative paths are relative to its folder.
    pub fn load(path: &Path) -> Result<Manifest> {
        let err = |m: String| DataError::Manifest(path.into(), m);
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let mut m: Manifest = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if m.format != MANIFEST_FORMAT {
            return Err(err(format!("format is `{}`, expected `{MANIFEST_FORMAT}`", m.format)));
        }
        if m.tasks.is_empty() {
            return Err(err("`tasks` is empty".into()));
        }
        let base = path.parent().unwrap_or(Path::new("."));
        for t in &mut m.tasks {
            t.prepared = base.join(&t.prepared);
            t.cache = t.cache.as_ref().map(|c| base.join(c));
        }
        Ok(m)
    }

    /// From the simulator's demo report (`<suite>_report.json` of `dmpel-sim generate`):
    /// tasks in report order, prepared files `<stem>.mcap` in `prepared`, caches
    /// `<stem>.clip.mcap` in `caches` when given.
    pub fn from_demos_report(report: &Path, prepared: &Path, caches: Option<&Path>) -> Result<Manifest> {
        let err = |m: String| DataError::Manifest(report.into(), m);
        let text = std::fs::read_to_string(report).map_err(|e| err(e.to_string()))?;
        let r: DemosReport = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        let mut tasks = Vec::new();
        for t in r.tasks.into_iter().filter(|t| t.demos_written > 0) {
            let stem = Path::new(&t.file).file_stem().and_then(|s| s.to_str()).unwrap_or(&t.task_name).to_string();
            let p = prepared.join(format!("{stem}.mcap"));
            let cache = caches.map(|c| c.join(format!("{stem}.clip.mcap")));
            tasks.push(TaskSpec { task_id: t.task_index, name: t.task_name, prepared: p, cache });
        }
        if tasks.is_empty() {
            return Err(err("no task with demonstrations".into()));
        }
        Ok(Manifest { format: MANIFEST_FORMAT.into(), suite: r.suite, tasks })
    }
}

/// One demonstration, as the learner needs it.
#[derive(Clone, Debug)]
pub struct Episode {
    pub len: usize,
    /// Per camera: (len, image_dim) frozen embeddings (from the cache), row-major.
    pub embeddings: Vec<Vec<f32>>,
    /// Per camera: (len, S, image_dim) tokens entering the tap block (tap path only).
    pub taps: Vec<Vec<f32>>,
    /// Tokens per tapped frame (S).
    pub tap_tokens: usize,
    /// Per camera: (len, H, W, 3) raw frames (pretraining only).
    pub frames: Vec<Vec<u8>>,
    pub joint: Vec<f32>,
    pub gripper: Vec<f32>,
    pub actions: Vec<f32>,
}

/// One task's demonstrations.
#[derive(Clone, Debug)]
pub struct TaskData {
    pub spec: TaskSpec,
    pub instruction: String,
    /// The frozen text embedding (from the cache), empty when training from frames.
    pub text: Vec<f32>,
    pub episodes: Vec<Episode>,
    /// Frame size (H, W) and the stored image convention (`opengl` / `opencv`).
    pub frame: (usize, usize),
    pub convention: String,
}

/// What to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// Cached embeddings + low-dim channels (lifelong learning).
    Cache,
    /// Camera frames + low-dim channels (pretraining).
    Frames,
}

fn f32_rows(path: &Path, arr: &crate::format::dtype::Array, key: &str, width: usize) -> Result<Vec<f32>> {
    let row: usize = arr.shape.iter().skip(1).product();
    if row != width {
        return Err(DataError::File(
            path.into(),
            format!("`{key}` rows have {row} values, the policy expects {width}"),
        ));
    }
    Ok(arr.to_f32())
}

impl TaskData {
    /// Loads every episode of one task. With [`Source::Cache`] the task must have a cache.
    pub fn load(spec: &TaskSpec, cfg: &PolicyConfig, source: Source) -> Result<TaskData> {
        let p = &spec.prepared;
        let perr = |m: String| DataError::File(p.clone(), m);
        let file = PreparedFile::open(p).map_err(|e| perr(e.to_string()))?;
        for key in [ACTIONS, JOINT, GRIPPER].iter().copied().chain(cfg.cameras.iter().map(String::as_str)) {
            if file.key(key).is_none() {
                return Err(perr(format!("no `{key}` channel (the policy needs it)")));
            }
        }
        let cam = file.key(&cfg.cameras[0]).ok_or_else(|| perr("no camera".into()))?;
        let frame = (cam.shape.first().copied().unwrap_or(0), cam.shape.get(1).copied().unwrap_or(0));
        let convention = file.info().get("image_convention").cloned().unwrap_or_default();
        let cache = match (source, &spec.cache) {
            (Source::Cache, Some(c)) => {
                Some(CacheFile::open(c).map_err(|e| DataError::File(c.clone(), e.to_string()))?)
            }
            (Source::Cache, None) => return Err(perr("no embedding cache given for this task".into())),
            (Source::Frames, _) => None,
        };
        let mut text = Vec::new();
        let mut episodes = Vec::new();
        for (ep, info) in file.episodes().iter().enumerate() {
            let mut keys = vec![ACTIONS, JOINT, GRIPPER];
            if source == Source::Frames {
                keys.extend(cfg.cameras.iter().map(String::as_str));
            }
            let arrays = file.read_episode(ep, &keys).map_err(|e| perr(e.to_string()))?;
            let len = info.num_steps;
            let actions = f32_rows(p, &arrays[0], ACTIONS, cfg.action_dim)?;
            let joint = f32_rows(p, &arrays[1], JOINT, cfg.joint_dim)?;
            let gripper = f32_rows(p, &arrays[2], GRIPPER, cfg.gripper_dim)?;
            let frames: Vec<Vec<u8>> = arrays[3..].iter().map(|a| a.data.clone()).collect();
            let mut embeddings = Vec::new();
            let (mut taps, mut tap_tokens) = (Vec::new(), 0);
            if let Some(c) = &cache {
                let cerr = |m: String| DataError::File(c.path().into(), m);
                for camera in &cfg.cameras {
                    let topic = embed_topic(file.key(camera).ok_or_else(|| perr(format!("no `{camera}`")))?);
                    let (shape, vals) = c.read(ep, &topic).map_err(|e| cerr(e.to_string()))?;
                    if shape != [len, cfg.image_dim] {
                        return Err(cerr(format!(
                            "{topic} of episode {ep}: shape {shape:?}, expected [{len}, {}] (steps, the policy's image_dim)",
                            cfg.image_dim
                        )));
                    }
                    embeddings.push(vals);
                    if let Some(block) = cfg.tap_block {
                        let key = file.key(camera).ok_or_else(|| perr(format!("no `{camera}`")))?;
                        let topic = tap_topic(key);
                        let recorded = c.storage().map_err(|e| cerr(e.to_string()))?.tap_block;
                        if recorded != Some(block) {
                            let recorded = recorded.map_or_else(|| "none".to_string(), |b| b.to_string());
                            return Err(cerr(format!(
                                "computed with tap_block `{recorded}`, the policy taps block {block} (cache-embeddings --tap-block {block})"
                            )));
                        }
                        let (shape, vals) = c.read(ep, &topic).map_err(|e| cerr(e.to_string()))?;
                        if shape.len() != 3 || shape[0] != len || shape[2] != cfg.image_dim {
                            return Err(cerr(format!(
                                "{topic} of episode {ep}: shape {shape:?}, expected [{len}, S, {}]",
                                cfg.image_dim
                            )));
                        }
                        tap_tokens = shape[1];
                        taps.push(vals);
                    }
                }
                if text.is_empty() {
                    let (shape, vals) = c.read(ep, INSTRUCTION_TOPIC).map_err(|e| cerr(e.to_string()))?;
                    if shape.last() != Some(&cfg.text_dim) {
                        return Err(cerr(format!(
                            "{INSTRUCTION_TOPIC}: shape {shape:?}, expected rows of {} (the policy's text_dim)",
                            cfg.text_dim
                        )));
                    }
                    text = vals[..cfg.text_dim].to_vec();
                }
            }
            if len == 0 {
                continue;
            }
            episodes.push(Episode { len, embeddings, taps, tap_tokens, frames, joint, gripper, actions });
        }
        if episodes.is_empty() {
            return Err(perr("no non-empty episode".into()));
        }
        Ok(TaskData {
            spec: spec.clone(),
            instruction: file.instruction().to_string(),
            text,
            episodes,
            frame,
            convention,
        })
    }

    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.len).sum()
    }
}

/// One training sample: a T-step window of one episode of one task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sample {
    pub task: usize,
    pub episode: usize,
    pub start: usize,
}

/// Every window start of `tasks[task]` (stride 1, padded at the end as LIBERO's
/// sequence dataset does), optionally only of some episodes.
pub fn samples(task: usize, data: &TaskData, episodes: Option<&[usize]>) -> Vec<Sample> {
    let mut out = Vec::new();
    for (e, ep) in data.episodes.iter().enumerate() {
        if episodes.is_some_and(|keep| !keep.contains(&e)) {
            continue;
        }
        out.extend((0..ep.len).map(|start| Sample { task, episode: e, start }));
    }
    out
}

/// Whether the window of `context` steps at `s` (a start inside its episode, as
/// [`samples`] gives) holds a gripper switch: two of its steps' gripper commands (the
/// last action dimension) of different sign. Windows past the episode's end repeat its
/// last step, as batches do, so no switch is there.
pub fn holds_gripper_switch(data: &TaskData, s: &Sample, context: usize, action_dim: usize) -> bool {
    let ep = &data.episodes[s.episode];
    let closed = |t: usize| ep.actions[t * action_dim + action_dim - 1] > 0.0;
    let end = (s.start + context).min(ep.len);
    (s.start..end).any(|t| closed(t) != closed(s.start))
}

/// Fisher–Yates with the learner's generator.
pub fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

/// A batch from cached embeddings: RAW inputs (the policy standardises them), actions
/// (B, T, A), mask (B, T), and the standardised router input (B, router_input).
pub struct Batch {
    pub inputs: Inputs,
    pub actions: Tensor,
    pub mask: Tensor,
    pub router_input: Tensor,
    /// The lifelong slot of each sample's task (the oracle task id for TAIL).
    pub slots: Vec<usize>,
}

/// Gathers rows [start, start+T) of a (len, width) array, repeating the last row.
fn window_rows<T: Copy>(src: &[T], len: usize, width: usize, start: usize, t: usize, out: &mut Vec<T>) {
    for i in 0..t {
        let s = (start + i).min(len - 1);
        out.extend_from_slice(&src[s * width..(s + 1) * width]);
    }
}

fn valid_mask(len: usize, start: usize, t: usize, out: &mut Vec<f32>) {
    out.extend((0..t).map(|i| if start + i < len { 1.0 } else { 0.0 }));
}

/// Builds a batch from cached embeddings. `slot_of(task)` gives each task's lifelong slot.
pub fn cache_batch(
    tasks: &[&TaskData],
    picks: &[Sample],
    slots: &[usize],
    cfg: &PolicyConfig,
    device: &Device,
) -> candle_core::Result<Batch> {
    let (b, t) = (picks.len(), cfg.context);
    let mut images = vec![Vec::with_capacity(b * t * cfg.image_dim); cfg.cameras.len()];
    let mut taps = vec![Vec::new(); if cfg.tap_block.is_some() { cfg.cameras.len() } else { 0 }];
    let mut tap_tokens = 0;
    let (mut text, mut joint, mut gripper, mut actions, mut mask) = (vec![], vec![], vec![], vec![], vec![]);
    for s in picks {
        let task = tasks[s.task];
        let ep = &task.episodes[s.episode];
        for (c, im) in images.iter_mut().enumerate() {
            window_rows(&ep.embeddings[c], ep.len, cfg.image_dim, s.start, t, im);
        }
        for (c, tp) in taps.iter_mut().enumerate() {
            tap_tokens = ep.tap_tokens;
            window_rows(&ep.taps[c], ep.len, ep.tap_tokens * cfg.image_dim, s.start, t, tp);
        }
        text.extend_from_slice(&task.text);
        window_rows(&ep.joint, ep.len, cfg.joint_dim, s.start, t, &mut joint);
        window_rows(&ep.gripper, ep.len, cfg.gripper_dim, s.start, t, &mut gripper);
        window_rows(&ep.actions, ep.len, cfg.action_dim, s.start, t, &mut actions);
        valid_mask(ep.len, s.start, t, &mut mask);
    }
    let images = images
        .into_iter()
        .map(|v| Tensor::from_vec(v, (b, t, cfg.image_dim), device))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let taps = if taps.is_empty() {
        None
    } else {
        Some(
            taps.into_iter()
                .map(|v| Tensor::from_vec(v, (b, t, tap_tokens, cfg.image_dim), device))
                .collect::<candle_core::Result<Vec<_>>>()?,
        )
    };
    let inputs = Inputs {
        images,
        taps,
        text: Tensor::from_vec(text, (b, cfg.text_dim), device)?,
        joint: Tensor::from_vec(joint, (b, t, cfg.joint_dim), device)?,
        gripper: Tensor::from_vec(gripper, (b, t, cfg.gripper_dim), device)?,
    };
    let mask = Tensor::from_vec(mask, (b, t), device)?;
    // the policy standardises its inputs itself; the router input is standardised here
    let learn_err = |e: super::LearnError| candle_core::Error::Msg(e.to_string());
    let norm = InputNorm::new(cfg, device).map_err(learn_err)?;
    let router_steps = cfg.router_window.mask(&mask).map_err(learn_err)?;
    let router_input = inputs.router_input(&router_steps, &norm).map_err(learn_err)?;
    Ok(Batch {
        inputs,
        actions: Tensor::from_vec(actions, (b, t, cfg.action_dim), device)?,
        mask,
        router_input,
        slots: picks.iter().map(|s| slots[s.task]).collect(),
    })
}

/// A batch of raw frames for pretraining, built from RUNS of consecutive windows so
/// that overlapping windows share their frames: `frames` holds, per camera, each frame
/// the batch needs once ((U, H, W, 3)), and `gather` (B·T) picks every window step's
/// frame from them. Low-dim tensors and mask as in [`cache_batch`]; `tasks` per window.
pub struct FrameBatch {
    pub frames: Vec<Vec<u8>>,
    pub unique: usize,
    pub gather: Vec<u32>,
    pub joint: Tensor,
    pub gripper: Tensor,
    pub actions: Tensor,
    pub mask: Tensor,
    pub tasks: Vec<usize>,
    pub windows: usize,
    /// Where `frames`' rows come from, in their order.
    pub spans: Vec<FrameSpan>,
}

/// Consecutive frames `first..end` of one episode of one task, as a [`FrameBatch`] holds them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameSpan {
    pub task: usize,
    pub episode: usize,
    pub first: usize,
    pub end: usize,
}

/// Run anchors: window starts 0, run, 2·run, … of every episode.
pub fn run_anchors(task: usize, data: &TaskData, run: usize) -> Vec<Sample> {
    let mut out = Vec::new();
    for (e, ep) in data.episodes.iter().enumerate() {
        out.extend((0..ep.len).step_by(run.max(1)).map(|start| Sample { task, episode: e, start }));
    }
    out
}

pub fn frame_batch(
    tasks: &[TaskData],
    anchors: &[Sample],
    run: usize,
    cfg: &PolicyConfig,
    device: &Device,
) -> candle_core::Result<FrameBatch> {
    let t = cfg.context;
    let mut frames = vec![Vec::new(); cfg.cameras.len()];
    let (mut joint, mut gripper, mut actions, mut mask, mut gather, mut which) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut unique = 0usize;
    let mut spans = Vec::with_capacity(anchors.len());
    for a in anchors {
        let task = &tasks[a.task];
        let ep = &task.episodes[a.episode];
        let px = task.frame.0 * task.frame.1 * 3;
        let last_start = (a.start + run).min(ep.len); // windows a.start..last_start
        let first = a.start;
        let end = (last_start - 1 + t).min(ep.len); // frames first..end
        for (c, f) in frames.iter_mut().enumerate() {
            f.extend_from_slice(&ep.frames[c][first * px..end * px]);
        }
        for s in first..last_start {
            for i in 0..t {
                gather.push((unique + (s + i).min(ep.len - 1) - first) as u32);
            }
            window_rows(&ep.joint, ep.len, cfg.joint_dim, s, t, &mut joint);
            window_rows(&ep.gripper, ep.len, cfg.gripper_dim, s, t, &mut gripper);
            window_rows(&ep.actions, ep.len, cfg.action_dim, s, t, &mut actions);
            valid_mask(ep.len, s, t, &mut mask);
            which.push(a.task);
        }
        unique += end - first;
        spans.push(FrameSpan { task: a.task, episode: a.episode, first, end });
    }
    let b = which.len();
    Ok(FrameBatch {
        frames,
        unique,
        gather,
        joint: Tensor::from_vec(joint, (b, t, cfg.joint_dim), device)?,
        gripper: Tensor::from_vec(gripper, (b, t, cfg.gripper_dim), device)?,
        actions: Tensor::from_vec(actions, (b, t, cfg.action_dim), device)?,
        mask: Tensor::from_vec(mask, (b, t), device)?,
        tasks: which,
        windows: b,
        spans,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A window holds a switch when two of its steps' gripper commands differ in sign; a
    /// window running past the end sees the last step repeated (no switch there).
    #[test]
    fn a_window_holds_a_gripper_switch_when_its_commands_change_sign() {
        let grip = [-1.0f32, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, -1.0];
        let actions: Vec<f32> = grip.iter().flat_map(|&g| [0.1, 0.2, g]).collect();
        let ep = Episode {
            len: grip.len(),
            embeddings: Vec::new(),
            taps: Vec::new(),
            tap_tokens: 0,
            frames: Vec::new(),
            joint: Vec::new(),
            gripper: Vec::new(),
            actions,
        };
        let spec = TaskSpec { task_id: 0, name: "t".into(), prepared: PathBuf::from("t.mcap"), cache: None };
        let data = TaskData {
            spec,
            instruction: String::new(),
            text: Vec::new(),
            episodes: vec![ep],
            frame: (0, 0),
            convention: String::new(),
        };
        let holds = |start| holds_gripper_switch(&data, &Sample { task: 0, episode: 0, start }, 3, 3);
        // windows [0,3) and [4,7) are constant; [1,4), [2,5), [5,8), [6,8) switch
        let got: Vec<bool> = (0..8).map(holds).collect();
        assert_eq!(got, [false, true, true, false, false, true, true, false]);
    }
}
