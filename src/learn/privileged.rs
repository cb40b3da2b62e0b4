//! Pretraining's auxiliary loss on privileged state (`pretrain --state-loss W`): a linear
//! head per task from a frame's image embeddings (every camera, concatenated, as they
//! leave the encoder) to the robot's and the scene's state in that
//! frame: the end-effector position (`obs/ee_pos`), the gripper opening
//! (`obs/gripper_states`) and every recorded object's position (`obs/object_poses`, the
//! xyz of each 7-value pose), each target standardised over the task's frames.
//!
//! It makes the frozen encoder carry what `dmpel-learn probe` measures. The heads exist
//! during pretraining only: they are not saved, and lifelong learning sees the images
//! alone (issue 13, gate 1).

use std::path::Path;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use candle_nn::{Module, VarBuilder};

use super::data::FrameSpan;
use super::scene::{self, OBJECT_POSES};
use crate::format::reader::PreparedFile;

pub const EE_POS: &str = "obs/ee_pos";
pub const GRIPPER: &str = "obs/gripper_states";
/// Standard-deviation floor of a target (metres): an object that only jitters by
/// fractions of a millimetre is not amplified into noise.
pub const STD_FLOOR: f32 = 0.005;

/// One task's targets: per non-empty episode, (len, dim) standardised rows.
#[derive(Clone, Debug)]
pub struct TaskTargets {
    pub dim: usize,
    pub names: Vec<String>,
    pub episodes: Vec<Vec<f32>>,
}

impl TaskTargets {
    /// Reads the targets of every non-empty episode of a prepared file (the episodes
    /// [`super::data::TaskData::load`] keeps, in its order).
    pub fn load(path: &Path) -> anyhow::Result<TaskTargets> {
        let file = PreparedFile::open(path).with_context(|| format!("{}", path.display()))?;
        let keys: Vec<&str> = [EE_POS, GRIPPER, OBJECT_POSES].into_iter().filter(|k| file.key(k).is_some()).collect();
        if keys.is_empty() {
            bail!("{}: the state loss needs at least one of `{EE_POS}`, `{GRIPPER}`, `{OBJECT_POSES}`", path.display());
        }
        let mut names = Vec::new();
        let mut columns: Vec<(usize, usize)> = Vec::new(); // (key index, value index within its row)
        for (ki, key) in keys.iter().enumerate() {
            let width: usize = file.key(key).map(|k| k.shape.iter().product()).unwrap_or(0);
            if *key == OBJECT_POSES {
                if !width.is_multiple_of(scene::POSE_VALUES) {
                    bail!(
                        "{}: `{OBJECT_POSES}` rows have {width} values, not a multiple of {}",
                        path.display(),
                        scene::POSE_VALUES
                    );
                }
                for o in 0..width / scene::POSE_VALUES {
                    for (a, axis) in ["x", "y", "z"].iter().enumerate() {
                        names.push(format!("{key}[{o}].{axis}"));
                        columns.push((ki, o * scene::POSE_VALUES + a));
                    }
                }
            } else {
                for v in 0..width {
                    names.push(format!("{key}[{v}]"));
                    columns.push((ki, v));
                }
            }
        }
        let dim = columns.len();
        let mut episodes = Vec::new();
        for (ep, info) in file.episodes().iter().enumerate() {
            if info.num_steps == 0 {
                continue;
            }
            let arrays = file.read_episode(ep, &keys).with_context(|| format!("{}", path.display()))?;
            let values: Vec<Vec<f32>> = arrays.iter().map(|a| a.to_f32()).collect();
            let widths: Vec<usize> = values.iter().map(|v| v.len() / info.num_steps).collect();
            let mut rows = Vec::with_capacity(info.num_steps * dim);
            for s in 0..info.num_steps {
                rows.extend(columns.iter().map(|&(k, v)| values[k][s * widths[k] + v]));
            }
            episodes.push(rows);
        }
        let mut t = TaskTargets { dim, names, episodes };
        t.standardise();
        Ok(t)
    }

    /// Each target column to zero mean and unit std over the task's frames (std floored).
    fn standardise(&mut self) {
        let d = self.dim;
        let (mut sum, mut sq, mut n) = (vec![0f64; d], vec![0f64; d], 0usize);
        for rows in &self.episodes {
            for r in rows.chunks(d) {
                for (j, &v) in r.iter().enumerate() {
                    sum[j] += v as f64;
                    sq[j] += (v as f64) * (v as f64);
                }
                n += 1;
            }
        }
        let n = n.max(1) as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std: Vec<f32> =
            (0..d).map(|j| ((sq[j] / n - (sum[j] / n).powi(2)).max(0.0).sqrt() as f32).max(STD_FLOOR)).collect();
        for rows in &mut self.episodes {
            for r in rows.chunks_mut(d) {
                for (j, v) in r.iter_mut().enumerate() {
                    *v = (*v - mean[j]) / std[j];
                }
            }
        }
    }
}

/// The heads and the targets of every pretraining task.
pub struct StateHeads {
    heads: Vec<candle_nn::Linear>,
    targets: Vec<TaskTargets>,
}

impl StateHeads {
    /// `in_dim`: the concatenated embedding width (cameras × image_dim).
    pub fn new(targets: Vec<TaskTargets>, in_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let heads = targets
            .iter()
            .enumerate()
            .map(|(i, t)| candle_nn::linear(in_dim, t.dim, vb.pp(format!("task{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(StateHeads { heads, targets })
    }

    /// Mean squared error over the batch's unique frames and every target, each task's
    /// frames through its own head. `emb`: (U, in_dim), the frames in `spans` order.
    /// The embeddings enter the heads as they are: standardising them by the batch's own
    /// statistics gives a frame different features in different batches (a batch holds a
    /// few runs of consecutive frames), and running statistics lag the encoder early on
    /// (measured: a state MSE of 435 in the first epoch); the encoder scales what the heads need.
    pub fn loss(&self, emb: &Tensor, spans: &[FrameSpan], device: &Device) -> anyhow::Result<Tensor> {
        let u = emb.dim(0)?;
        let mut total: Option<Tensor> = None;
        let mut offset = 0usize;
        let mut by_task: Vec<(Vec<u32>, Vec<f32>)> = vec![(Vec::new(), Vec::new()); self.targets.len()];
        for s in spans {
            let t = &self.targets[s.task];
            let rows = &t.episodes[s.episode];
            for (k, f) in (s.first..s.end).enumerate() {
                by_task[s.task].0.push((offset + k) as u32);
                by_task[s.task].1.extend_from_slice(&rows[f * t.dim..(f + 1) * t.dim]);
            }
            offset += s.end - s.first;
        }
        if offset != u {
            bail!("state loss: the spans cover {offset} frames, the batch has {u}");
        }
        for (task, (idx, tgt)) in by_task.into_iter().enumerate() {
            if idx.is_empty() {
                continue;
            }
            let n = idx.len();
            let d = self.targets[task].dim;
            let x = emb.index_select(&Tensor::from_vec(idx, n, device)?, 0)?;
            let pred = self.heads[task].forward(&x)?;
            let target = Tensor::from_vec(tgt, (n, d), device)?;
            // this task's share of the frames times its mean squared error
            let sse = (pred - target)?.sqr()?.sum_all()?.affine(1.0 / (d * u) as f64, 0.0)?;
            total = Some(match total {
                Some(t) => (t + sse)?,
                None => sse,
            });
        }
        total.context("state loss: empty batch")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardise_floors_constant_columns() {
        let mut t = TaskTargets {
            dim: 2,
            names: vec!["a".into(), "b".into()],
            episodes: vec![vec![1.0, 0.3, 3.0, 0.3], vec![5.0, 0.3]],
        };
        t.standardise();
        let a: Vec<f32> = t.episodes.iter().flat_map(|r| r.chunks(2).map(|c| c[0])).collect();
        let mean = a.iter().sum::<f32>() / 3.0;
        let var = a.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 3.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5, "{a:?}");
        // the constant column is centred, not blown up
        assert!(t.episodes.iter().all(|r| r.chunks(2).all(|c| c[1] == 0.0)));
    }
}
