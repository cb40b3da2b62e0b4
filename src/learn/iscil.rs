//! IsCiL's skill retrieval (Lee et al. 2024; the paper's baseline, METHOD.md §8). Every
//! task's skill is its LoRA set, trained as TAIL's (the task's one-hot coefficient).
//! After the task, K-means gives the skill [`BASES`] prototypes of the context
//! embeddings of its training windows; at evaluation every coefficient recomputation
//! retrieves the skill that owns the prototype nearest to the current context. No task
//! id at evaluation. Training and held-out selection run the task's own skill (as TAIL);
//! the runtime (closed-loop selection and report) retrieves. The contexts are frozen, so a
//! task's prototypes are made before its training and every epoch's checkpoint has them.
//!
//! The context ([`context`]): the CLIP part of the standardised router input, i.e. the
//! window's mean frozen image embedding of every camera and the frozen text embedding,
//! the same in training (from caches) and at runtime (from raw frames).
//!
//! K-means ([`kmeans`]): seeded k-means++ initialisation, then Lloyd iterations until no
//! assignment changes (at most [`MAX_ITERATIONS`]); squared distances
//! ‖x‖² + ‖c‖² − 2·x·cᵀ through faer's matrix product, in f64.
//!
//! Prototypes: one file per task, `<run>/iscil/prototypes-KK.safetensors`, tensor
//! `prototypes` (k, context width) f32.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use faer::{Accum, Mat, Par};

use super::policy::PolicyConfig;
use super::{shape_err, LearnError, Result};
use crate::rng::SplitMix64;

/// Prototypes per skill (the paper: 20 bases).
pub const BASES: usize = 20;
pub const MAX_ITERATIONS: usize = 100;
const TENSOR: &str = "prototypes";

/// Task `k`'s prototype file in run folder `run`.
pub fn prototypes_path(run: &Path, k: usize) -> PathBuf {
    run.join("iscil").join(format!("prototypes-{k:02}.safetensors"))
}

/// The context's width: every camera's image embedding and the text embedding.
pub fn context_width(cfg: &PolicyConfig) -> usize {
    cfg.cameras.len() * cfg.image_dim + cfg.text_dim
}

/// The context embeddings of standardised router inputs r (B, router input) → (B, context).
pub fn context(r: &Tensor, cfg: &PolicyConfig) -> Result<Tensor> {
    Ok(r.narrow(1, 0, context_width(cfg))?)
}

/// Squared distances (n × k) between the rows of `x` (n × d) and of `c` (k × d).
pub fn distances(x: &Mat<f64>, c: &Mat<f64>) -> Mat<f64> {
    let (n, k) = (x.nrows(), c.nrows());
    let mut g = Mat::<f64>::zeros(n, k);
    faer::linalg::matmul::matmul(g.as_mut(), Accum::Replace, x.as_ref(), c.transpose(), -2.0, Par::Seq);
    let row_sq = |m: &Mat<f64>, i: usize| (0..m.ncols()).map(|j| m[(i, j)] * m[(i, j)]).sum::<f64>();
    let xn: Vec<f64> = (0..n).map(|i| row_sq(x, i)).collect();
    let cn: Vec<f64> = (0..k).map(|a| row_sq(c, a)).collect();
    Mat::from_fn(n, k, |i, a| (g[(i, a)] + xn[i] + cn[a]).max(0.0))
}

/// Index of the smallest entry of every row (ties: the lower index).
fn argmin_rows(d: &Mat<f64>) -> Vec<usize> {
    (0..d.nrows()).map(|i| (0..d.ncols()).fold(0, |best, a| if d[(i, a)] < d[(i, best)] { a } else { best })).collect()
}

/// Seeded K-means of the rows of `x` (n × d, n ≥ 1): min(k, n) centres, (k × d).
pub fn kmeans(x: &Mat<f64>, k: usize, seed: u64) -> Result<Mat<f64>> {
    let (n, d) = (x.nrows(), x.ncols());
    if n == 0 || k == 0 {
        return Err(shape_err("kmeans", format!("{n} points, {k} centres")));
    }
    let k = k.min(n);
    let mut rng = SplitMix64::new(seed);
    // k-means++: the first centre uniform, each next one with probability ∝ D² to the chosen
    let mut chosen = vec![(rng.next_u64() % n as u64) as usize];
    let row = |i: usize| Mat::from_fn(1, d, |_, j| x[(i, j)]);
    let mut near: Vec<f64> = (0..n).map(|i| distances(&row(i), &row(chosen[0]))[(0, 0)]).collect();
    while chosen.len() < k {
        let total: f64 = near.iter().sum();
        let pick = if total > 0.0 {
            let u = rng.uniform() * total;
            let mut acc = 0.0;
            (0..n).find(|&i| {
                acc += near[i];
                acc > u && near[i] > 0.0
            })
        } else {
            None
        };
        let pick = pick.or_else(|| (0..n).find(|i| !chosen.contains(i))).unwrap_or(0);
        chosen.push(pick);
        let dp = distances(x, &row(pick));
        near.iter_mut().enumerate().for_each(|(i, v)| *v = v.min(dp[(i, 0)]));
    }
    let mut c = Mat::from_fn(k, d, |a, j| x[(chosen[a], j)]);
    let mut assign: Vec<usize> = Vec::new();
    for _ in 0..MAX_ITERATIONS {
        let next = argmin_rows(&distances(x, &c));
        if next == assign {
            break;
        }
        assign = next;
        let mut sum = Mat::<f64>::zeros(k, d);
        let mut count = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            count[a] += 1;
            for j in 0..d {
                sum[(a, j)] += x[(i, j)];
            }
        }
        // an empty cluster keeps its centre
        for (a, &m) in count.iter().enumerate().filter(|(_, &m)| m > 0) {
            for j in 0..d {
                c[(a, j)] = sum[(a, j)] / m as f64;
            }
        }
    }
    Ok(c)
}

/// Row-major (n × d) f32 → faer matrix in f64.
fn to_mat(t: &Tensor) -> Result<Mat<f64>> {
    let (n, d) = t.dims2()?;
    let v: Vec<f64> = t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    Ok(Mat::from_fn(n, d, |i, j| v[i * d + j]))
}

/// K-means prototypes of one skill from its context embeddings (n, context).
pub fn prototypes(contexts: &Tensor, seed: u64) -> Result<Tensor> {
    let c = kmeans(&to_mat(contexts)?, BASES, seed)?;
    let v: Vec<f32> =
        (0..c.nrows()).flat_map(|a| (0..c.ncols()).map(move |j| (a, j))).map(|(a, j)| c[(a, j)] as f32).collect();
    Ok(Tensor::from_vec(v, (c.nrows(), c.ncols()), contexts.device())?)
}

/// Writes one skill's prototypes (k, context) (temporary file, then rename).
pub fn write_prototypes(p: &Tensor, path: &Path) -> Result<()> {
    let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| ferr(format!("cannot create {}: {e}", dir.display())))?;
    let tmp = path.with_extension("tmp");
    candle_core::safetensors::save(&HashMap::from([(TENSOR.to_string(), p.clone())]), &tmp)
        .map_err(|e| ferr(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| ferr(format!("cannot rename into place: {e}")))?;
    Ok(())
}

/// Every skill's prototypes, for retrieval.
pub struct Skills {
    /// All prototypes (rows), and the skill of every row.
    prototypes: Mat<f64>,
    skill: Vec<usize>,
    width: usize,
}

impl Skills {
    /// Reads the prototype files of skills 0, 1, … (in order); each (k, `width`).
    pub fn read(paths: &[PathBuf], width: usize) -> Result<Self> {
        let mut rows: Vec<Vec<f64>> = Vec::new();
        let mut skill = Vec::new();
        for (s, path) in paths.iter().enumerate() {
            let ferr = |msg: String| LearnError::File { path: path.clone(), msg };
            let t = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ferr(e.to_string()))?;
            let p = t.get(TENSOR).ok_or_else(|| ferr(format!("no tensor `{TENSOR}`")))?;
            let dims = p.dims().to_vec();
            if dims.len() != 2 || dims[1] != width || dims[0] == 0 {
                return Err(ferr(format!("`{TENSOR}` is {dims:?}, expected (k ≥ 1, {width})")));
            }
            let m = to_mat(p)?;
            for a in 0..m.nrows() {
                rows.push((0..width).map(|j| m[(a, j)]).collect());
                skill.push(s);
            }
        }
        let prototypes = Mat::from_fn(rows.len(), width, |i, j| rows[i][j]);
        Ok(Skills { prototypes, skill, width })
    }

    pub fn len(&self) -> usize {
        self.skill.last().map_or(0, |s| s + 1)
    }

    pub fn is_empty(&self) -> bool {
        self.skill.is_empty()
    }

    /// The skill of the prototype nearest to each context (B, context).
    pub fn retrieve(&self, contexts: &Tensor) -> Result<Vec<usize>> {
        if self.is_empty() {
            return Err(shape_err("iscil", "no skill has prototypes"));
        }
        let x = to_mat(contexts)?;
        if x.ncols() != self.width {
            return Err(shape_err("iscil", format!("context of {} values, prototypes of {}", x.ncols(), self.width)));
        }
        Ok(argmin_rows(&distances(&x, &self.prototypes)).into_iter().map(|i| self.skill[i]).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_match_the_direct_sum() {
        let x = Mat::from_fn(3, 4, |i, j| (i * 4 + j) as f64 * 0.3 - 1.0);
        let c = Mat::from_fn(2, 4, |a, j| (a + j) as f64 * 0.7);
        let d = distances(&x, &c);
        for i in 0..3 {
            for a in 0..2 {
                let want: f64 = (0..4).map(|j| (x[(i, j)] - c[(a, j)]).powi(2)).sum();
                assert!((d[(i, a)] - want).abs() < 1e-12, "{i},{a}: {} vs {want}", d[(i, a)]);
            }
        }
    }

    /// Three tight blobs: three centres, one in each, the same for the same seed.
    #[test]
    fn kmeans_finds_separated_clusters_and_is_seeded() {
        let centres = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let mut rng = SplitMix64::new(3);
        let x = Mat::from_fn(60, 2, |i, j| centres[i % 3][j] + 0.1 * rng.normal());
        let c = kmeans(&x, 3, 7).expect("kmeans");
        let mut found: Vec<usize> = (0..3)
            .map(|a| {
                (0..3)
                    .find(|&b| (c[(a, 0)] - centres[b][0]).abs() < 0.5 && (c[(a, 1)] - centres[b][1]).abs() < 0.5)
                    .expect("a centre near a blob")
            })
            .collect();
        found.sort_unstable();
        assert_eq!(found, [0, 1, 2]);
        assert_eq!(kmeans(&x, 3, 7).expect("again"), c);
        // more centres than points: one per point
        assert_eq!(kmeans(&Mat::from_fn(2, 2, |i, j| (i + j) as f64), BASES, 1).expect("small").nrows(), 2);
        assert!(kmeans(&Mat::<f64>::zeros(0, 2), 3, 1).is_err());
    }

    #[test]
    fn retrieval_picks_the_skill_of_the_nearest_prototype() {
        let dir = tempfile::tempdir().expect("tmp");
        let dev = Device::Cpu;
        let paths = [prototypes_path(dir.path(), 0), prototypes_path(dir.path(), 1)];
        let a = Tensor::new(&[[0f32, 0.0], [1.0, 0.0]], &dev).expect("t");
        let b = Tensor::new(&[[5f32, 5.0]], &dev).expect("t");
        write_prototypes(&a, &paths[0]).expect("write");
        write_prototypes(&b, &paths[1]).expect("write");
        let s = Skills::read(&paths, 2).expect("read");
        assert_eq!(s.len(), 2);
        let q = Tensor::new(&[[0.9f32, 0.1], [4.0, 4.0], [-1.0, 0.0]], &dev).expect("q");
        assert_eq!(s.retrieve(&q).expect("retrieve"), [0, 1, 0]);
        assert!(s.retrieve(&Tensor::new(&[[0f32, 0.0, 0.0]], &dev).expect("q")).is_err());
        let msg = Skills::read(&paths, 3).err().expect("width").to_string();
        assert!(msg.contains("prototypes-00.safetensors"), "{msg}");
    }
}
