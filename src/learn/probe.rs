//! `dmpel-learn probe`: how much of the robot's state the frozen image embeddings carry.
//!
//! A ridge regression from the cached image embeddings of every camera (concatenated,
//! standardised per dimension with the TRAINING demos' statistics) to low-dimensional
//! keys of the prepared files (`obs/ee_pos`, `obs/gripper_states`, any `--target`),
//! fitted on training demos and scored on held-out ones: R² per target dimension.
//! `--features` reads a tapped block's tokens instead (a cache made with `--tap-block`),
//! pooled to keep their spatial layout ([`ProbeFeatures`]): whether the tower's tokens
//! carry what its pooled embedding lost.
//!
//! Memory stays bounded by one episode: the fit accumulates ZᵀZ and Zᵀy episode by
//! episode (three passes over the training demos' low-dimensional channels and caches:
//! statistics, normal equations, nothing else is held), solves (ZᵀZ + λI) W = Zᵀy by
//! Cholesky (faer), with λ = `ridge`·n, and scores the held-out demos in one more pass.
//! The training R² comes from the normal equations; R² is 1 − SSE/SST about the
//! held-out mean (`null` for a dimension that is constant there).

use std::path::PathBuf;

use anyhow::{bail, Context};
use faer::prelude::*;
use faer::{Accum, Mat, Par, Side};
use serde::Serialize;

use super::normalize::{image_key, RunningStats};
use super::scene::{self, OBJECT_POSES};
use crate::embed::cache::{embed_topic, tap_topic, CacheFile};
use crate::embed::readout::{GridPool, Readout};
use crate::format::reader::PreparedFile;

/// The targets probed unless asked for more.
pub const DEFAULT_TARGETS: [&str; 2] = ["obs/ee_pos", "obs/gripper_states"];
pub const PROBE_FORMAT: &str = "dmpel.probe";

/// One prepared file and its embedding cache.
#[derive(Clone, Debug)]
pub struct ProbeFile {
    pub prepared: PathBuf,
    pub cache: PathBuf,
}

/// Which demos are held out.
#[derive(Clone, Debug)]
pub enum Heldout {
    /// Odd-numbered demos of every file are held out, even-numbered ones train.
    Alternate,
    /// Every demo of the training files trains; these files' demos are held out.
    Files(Vec<ProbeFile>),
}

/// An object whose position (xyz from `obs/object_poses`) is probed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ObjectTarget {
    /// The task's target object, per file (the BDDL goal's first object).
    Goal,
    /// An object by its name in `env_args.object_poses.objects`.
    Named(String),
}

impl ObjectTarget {
    /// `goal`, or an object name.
    pub fn parse(s: &str) -> ObjectTarget {
        if s == "goal" {
            ObjectTarget::Goal
        } else {
            ObjectTarget::Named(s.to_string())
        }
    }

    /// The report's key: `object:goal`, `object:basket_1`.
    pub fn key(&self) -> String {
        match self {
            ObjectTarget::Goal => "object:goal".into(),
            ObjectTarget::Named(n) => format!("object:{n}"),
        }
    }

    /// Its first column in `obs/object_poses` rows of this file.
    fn column(&self, file: &PreparedFile) -> anyhow::Result<usize> {
        let objects = scene::pose_objects(file)?;
        let name = match self {
            ObjectTarget::Goal => scene::goal_object(file)?,
            ObjectTarget::Named(n) => n.clone(),
        };
        let i = objects
            .iter()
            .position(|o| *o == name)
            .with_context(|| format!("no object `{name}` in obs/object_poses (it holds {})", objects.join(", ")))?;
        Ok(i * scene::POSE_VALUES)
    }
}

/// What the probe reads of each camera's cache.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProbeFeatures {
    /// The cached image embedding (`/embed/<camera>`): what the policy reads.
    Embedding,
    /// The tapped block's input tokens (`/tap/<camera>`, a cache made with
    /// `--tap-block`): the class token and the mean of the patch tokens, 2·D per camera.
    TapMean,
    /// The tapped tokens with their spatial layout: the class token and the patch grid
    /// average-pooled to G×G cells, (G² + 1)·D per camera.
    TapGrid(usize),
}

impl ProbeFeatures {
    /// `embedding`, `tap-mean`, `tap-grid:G`.
    pub fn parse(s: &str) -> Result<ProbeFeatures, String> {
        match s {
            "embedding" => Ok(ProbeFeatures::Embedding),
            "tap-mean" => Ok(ProbeFeatures::TapMean),
            _ => match s.strip_prefix("tap-").map(Readout::parse) {
                Some(Ok(Readout::Grid(g))) => Ok(ProbeFeatures::TapGrid(g)),
                _ => Err(format!("`{s}` is none of embedding, tap-mean, tap-grid:G (G ≥ 1)")),
            },
        }
    }

    pub fn name(&self) -> String {
        match self {
            ProbeFeatures::Embedding => "embedding".into(),
            ProbeFeatures::TapMean => "tap-mean".into(),
            ProbeFeatures::TapGrid(g) => format!("tap-grid:{g}"),
        }
    }

    /// The pooling of `n` tapped tokens (the class token, then a square patch grid);
    /// `None` for the embedding, which is read as it is.
    fn pool(&self, n: usize) -> Result<Option<GridPool>, String> {
        match self {
            ProbeFeatures::Embedding => Ok(None),
            ProbeFeatures::TapMean => GridPool::new(n, 1).map(Some),
            ProbeFeatures::TapGrid(g) => GridPool::new(n, *g).map(Some),
        }
    }
}

pub struct ProbeOptions {
    pub train: Vec<ProbeFile>,
    pub heldout: Heldout,
    pub cameras: Vec<String>,
    pub features: ProbeFeatures,
    pub targets: Vec<String>,
    /// Objects whose positions are probed after `targets`.
    pub objects: Vec<ObjectTarget>,
    /// λ / n: the ridge penalty per training sample on standardised features.
    pub ridge: f64,
    pub out: PathBuf,
}

#[derive(Clone, Debug, Serialize)]
pub struct TargetScore {
    pub key: String,
    pub dims: usize,
    /// R² per dimension on the held-out demos (None: constant there).
    pub r2: Vec<Option<f64>>,
    pub train_r2: Vec<Option<f64>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct SplitSize {
    pub files: usize,
    pub episodes: usize,
    pub steps: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct ProbeReport {
    pub format: String,
    /// The cameras' keys.
    pub features: Vec<String>,
    /// What was read of each camera's cache ([`ProbeFeatures::name`]).
    pub readout: String,
    pub feature_dim: usize,
    /// "alternate" or "files".
    pub heldout: String,
    pub ridge: f64,
    pub lambda: f64,
    pub train: SplitSize,
    pub test: SplitSize,
    pub targets: Vec<TargetScore>,
}

impl ProbeReport {
    /// One line per target dimension: `obs/ee_pos[0]  R² 0.581 (train 0.700)`.
    pub fn table(&self) -> String {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "–".into());
        let mut s = format!(
            "ridge probe: {} features ({}, {}), {} training steps ({} demos), {} held-out steps ({} demos, {})\n",
            self.feature_dim,
            self.features.join(" + "),
            self.readout,
            self.train.steps,
            self.train.episodes,
            self.test.steps,
            self.test.episodes,
            self.heldout
        );
        for t in &self.targets {
            for d in 0..t.dims {
                s.push_str(&format!("  {}[{d}]  R² {}  (train {})\n", t.key, f(t.r2[d]), f(t.train_r2[d])));
            }
        }
        s
    }
}

/// One opened file pair and the episodes of it that a pass visits.
struct Source {
    file: ProbeFile,
    prepared: PreparedFile,
    cache: CacheFile,
    episodes: Vec<usize>,
    /// Per probed object: its first column in `obs/object_poses`.
    object_cols: Vec<usize>,
}

/// Features (len × D, row-major, raw) and every target (len × width) of one episode.
struct EpisodeData {
    len: usize,
    features: Vec<f32>,
    targets: Vec<Vec<f32>>,
}

fn open(files: &[ProbeFile], keep: impl Fn(usize) -> bool, objects: &[ObjectTarget]) -> anyhow::Result<Vec<Source>> {
    files
        .iter()
        .map(|f| {
            let prepared = PreparedFile::open(&f.prepared)?;
            let cache = CacheFile::open(&f.cache)?;
            let n = prepared.episodes().len();
            if cache.episodes().len() != n {
                bail!(
                    "{}: {} episodes, its prepared file {} has {n}",
                    f.cache.display(),
                    cache.episodes().len(),
                    f.prepared.display()
                );
            }
            let object_cols = objects
                .iter()
                .map(|o| o.column(&prepared).with_context(|| format!("{}: --object {}", f.prepared.display(), o.key())))
                .collect::<anyhow::Result<Vec<_>>>()?;
            Ok(Source {
                file: f.clone(),
                prepared,
                cache,
                episodes: (0..n).filter(|&e| keep(e)).collect(),
                object_cols,
            })
        })
        .collect()
}

struct Reader<'a> {
    cameras: &'a [String],
    readout: ProbeFeatures,
    targets: &'a [String],
    /// Feature and target widths, set by the first episode read.
    widths: Option<(usize, Vec<usize>)>,
}

impl Reader<'_> {
    fn read(&mut self, src: &Source, ep: usize) -> anyhow::Result<EpisodeData> {
        let p = &src.file.prepared;
        let len = src.prepared.episodes()[ep].num_steps;
        let mut per_cam = Vec::new();
        let mut fdim = 0;
        for camera in self.cameras {
            let key = src
                .prepared
                .key(camera)
                .with_context(|| format!("{}: no `{camera}` channel (--camera names the cameras)", p.display()))?;
            let cache = src.file.cache.display();
            let (w, vals) = match self.readout {
                ProbeFeatures::Embedding => {
                    let topic = embed_topic(key);
                    let (shape, vals) = src.cache.read(ep, &topic)?;
                    if shape.len() != 2 || shape[0] != len {
                        bail!("{cache}: {topic} of episode {ep} is {shape:?}, expected [{len}, D]");
                    }
                    (shape[1], vals)
                }
                readout => {
                    let topic = tap_topic(key);
                    if !src.cache.topics().contains(&topic.as_str()) {
                        bail!(
                            "{cache}: no {topic} channel for --features {}\nhint: cache-embeddings --tap-block N caches a block's input tokens",
                            readout.name()
                        );
                    }
                    let (shape, vals) = src.cache.read(ep, &topic)?;
                    if shape.len() != 3 || shape[0] != len {
                        bail!("{cache}: {topic} of episode {ep} is {shape:?}, expected [{len}, N, D]");
                    }
                    let (n, d) = (shape[1], shape[2]);
                    let pool = readout
                        .pool(n)
                        .map_err(|e| anyhow::anyhow!("{cache}: {topic}: --features {}: {e}", readout.name()))?
                        .context("tapped tokens are pooled")?;
                    let mut pooled = Vec::with_capacity(len * pool.width(d));
                    for step in vals.chunks_exact(n * d) {
                        pool.pool_into(step, d, &mut pooled);
                    }
                    (pool.width(d), pooled)
                }
            };
            fdim += w;
            per_cam.push((w, vals));
        }
        let mut features = Vec::with_capacity(len * fdim);
        for s in 0..len {
            for (w, v) in &per_cam {
                features.extend_from_slice(&v[s * w..(s + 1) * w]);
            }
        }
        let keys: Vec<&str> = self.targets.iter().map(String::as_str).collect();
        for k in &keys {
            if src.prepared.key(k).is_none() {
                bail!(
                    "{}: no `{k}` channel to probe\nhint: --target names low-dimensional keys of the prepared files",
                    p.display()
                );
            }
        }
        let arrays = src.prepared.read_episode(ep, &keys)?;
        let mut targets = Vec::new();
        let mut widths = Vec::new();
        for (k, a) in keys.iter().zip(&arrays) {
            let w: usize = a.shape.iter().skip(1).product();
            if a.shape.first() != Some(&len) {
                bail!("{}: `{k}` of episode {ep} is {:?}, expected {len} rows", p.display(), a.shape);
            }
            widths.push(w);
            targets.push(a.to_f32());
        }
        if !src.object_cols.is_empty() {
            let poses = src.prepared.read_episode(ep, &[OBJECT_POSES])?.remove(0);
            let w: usize = poses.shape.iter().skip(1).product();
            let values = poses.to_f32();
            for &c in &src.object_cols {
                if c + 3 > w {
                    bail!("{}: `{OBJECT_POSES}` of episode {ep} has {w} values per row", p.display());
                }
                widths.push(3);
                targets.push((0..len).flat_map(|s| values[s * w + c..s * w + c + 3].iter().copied()).collect());
            }
        }
        match &self.widths {
            None => self.widths = Some((fdim, widths)),
            Some((f, w)) if *f != fdim || *w != widths => bail!(
                "{}: episode {ep} has {fdim} feature values and target widths {widths:?}, earlier files {f} and {w:?}",
                p.display()
            ),
            Some(_) => {}
        }
        Ok(EpisodeData { len, features, targets })
    }
}

/// Row-major (len × w) f32 → faer matrix, each column mapped by `f(column, value)`.
fn matrix(rows: &[f32], len: usize, w: usize, f: impl Fn(usize, f32) -> f64) -> Mat<f64> {
    Mat::from_fn(len, w, |i, j| f(j, rows[i * w + j]))
}

fn r2(sse: f64, sst: f64) -> Option<f64> {
    (sst > 1e-12 * (1.0 + sse.abs())).then(|| 1.0 - sse / sst)
}

/// What a split's visitor calls once per episode.
type EpisodeFn<'a> = dyn FnMut(&EpisodeData) -> anyhow::Result<()> + 'a;

/// Visits episodes: calls the closure once per episode of a split.
type Visit<'a> = dyn FnMut(&mut EpisodeFn) -> anyhow::Result<()> + 'a;

/// R² of the fit per target column: (held-out, training), and λ.
struct Fit {
    test: Vec<Option<f64>>,
    train: Vec<Option<f64>>,
    lambda: f64,
}

/// The ridge fit over `train` (visited twice: statistics, normal equations) and its score
/// on `test` (visited once);
/// `widths` (feature width, target widths) as every episode has them.
fn fit(widths: &(usize, Vec<usize>), ridge: f64, train: &mut Visit, test: &mut Visit) -> anyhow::Result<Fit> {
    let (fd, tw) = (widths.0, widths.1.clone());
    let m: usize = tw.iter().sum();
    let flat_targets = |d: &EpisodeData| -> Vec<f32> {
        let mut y = Vec::with_capacity(d.len * m);
        for s in 0..d.len {
            for (t, w) in d.targets.iter().zip(&tw) {
                y.extend_from_slice(&t[s * w..(s + 1) * w]);
            }
        }
        y
    };
    // pass 1: feature and target statistics of the training demos
    let (mut fstats, mut tstats) = (RunningStats::new(fd), RunningStats::new(m));
    train(&mut |d| {
        fstats.push_rows(&d.features);
        tstats.push_rows(&flat_targets(d));
        Ok(())
    })?;
    let (fmean, fscale) = fstats.finish().affine();
    let ymean = tstats.finish().mean;
    let z_of = |d: &EpisodeData| matrix(&d.features, d.len, fd, |j, x| (x as f64 - fmean[j] as f64) / fscale[j] as f64);
    let y_of = |d: &EpisodeData| {
        let y = flat_targets(d);
        matrix(&y, d.len, m, |j, x| x as f64 - ymean[j] as f64)
    };
    // pass 2: normal equations on standardised features and centred targets
    let mut g = Mat::<f64>::zeros(fd, fd);
    let mut c = Mat::<f64>::zeros(fd, m);
    let mut yy = vec![0f64; m];
    let mut n = 0usize;
    train(&mut |d| {
        let (z, y) = (z_of(d), y_of(d));
        faer::linalg::matmul::matmul(g.as_mut(), Accum::Add, z.transpose(), z.as_ref(), 1.0, Par::Seq);
        faer::linalg::matmul::matmul(c.as_mut(), Accum::Add, z.transpose(), y.as_ref(), 1.0, Par::Seq);
        for (j, acc) in yy.iter_mut().enumerate() {
            *acc += (0..d.len).map(|i| y[(i, j)] * y[(i, j)]).sum::<f64>();
        }
        n += d.len;
        Ok(())
    })?;
    let lambda = ridge * n as f64;
    let mut a = g.clone();
    for i in 0..fd {
        a[(i, i)] += lambda.max(1e-9 * (1.0 + a[(i, i)]));
    }
    let w = a
        .llt(Side::Lower)
        .map_err(|e| anyhow::anyhow!("the normal equations are not positive definite ({e:?}); hint: raise --ridge"))?
        .solve(c.as_ref()); // (D, M)
                            // training SSE = yᵀy − 2 wᵀc + wᵀ G w, per target column
    let gw = &g * &w;
    let train_r2: Vec<Option<f64>> = (0..m)
        .map(|j| {
            let (mut wc, mut wgw) = (0.0, 0.0);
            for i in 0..fd {
                wc += w[(i, j)] * c[(i, j)];
                wgw += w[(i, j)] * gw[(i, j)];
            }
            r2(yy[j] - 2.0 * wc + wgw, yy[j])
        })
        .collect();
    // pass 3: held-out predictions; SST about the held-out mean (sums around the training mean)
    let (mut sse, mut sy, mut syy, mut nt) = (vec![0f64; m], vec![0f64; m], vec![0f64; m], 0usize);
    test(&mut |d| {
        let (z, y) = (z_of(d), y_of(d));
        let pred = &z * &w;
        for j in 0..m {
            for i in 0..d.len {
                let e = y[(i, j)] - pred[(i, j)];
                sse[j] += e * e;
                sy[j] += y[(i, j)];
                syy[j] += y[(i, j)] * y[(i, j)];
            }
        }
        nt += d.len;
        Ok(())
    })?;
    let test_r2 = (0..m).map(|j| r2(sse[j], syy[j] - sy[j] * sy[j] / nt.max(1) as f64)).collect();
    Ok(Fit { test: test_r2, train: train_r2, lambda })
}

/// Every episode of `split`, read through `reader`.
fn visit<'r, 'o: 'r>(
    reader: &'r std::cell::RefCell<Reader<'o>>,
    split: &'r [Source],
) -> impl FnMut(&mut EpisodeFn) -> anyhow::Result<()> + use<'r, 'o> {
    move |f| {
        for src in split {
            for &ep in &src.episodes {
                let d = reader.borrow_mut().read(src, ep)?;
                f(&d)?;
            }
        }
        Ok(())
    }
}

/// Fits, scores, writes the JSON report atomically; returns it.
pub fn probe(opts: &ProbeOptions) -> anyhow::Result<ProbeReport> {
    if opts.train.is_empty() {
        bail!("no training files");
    }
    if !(opts.ridge.is_finite() && opts.ridge >= 0.0) {
        bail!("--ridge {}: must be a non-negative number", opts.ridge);
    }
    let (train, test) = match &opts.heldout {
        Heldout::Alternate => {
            (open(&opts.train, |e| e % 2 == 0, &opts.objects)?, open(&opts.train, |e| e % 2 == 1, &opts.objects)?)
        }
        Heldout::Files(f) => (open(&opts.train, |_| true, &opts.objects)?, open(f, |_| true, &opts.objects)?),
    };
    let count = |s: &[Source]| SplitSize {
        files: s.iter().filter(|x| !x.episodes.is_empty()).count(),
        episodes: s.iter().map(|x| x.episodes.len()).sum(),
        steps: s.iter().flat_map(|x| x.episodes.iter().map(|&e| x.prepared.episodes()[e].num_steps)).sum(),
    };
    let (train_size, test_size) = (count(&train), count(&test));
    if train_size.steps == 0 || test_size.steps == 0 {
        bail!(
            "{} training and {} held-out steps: both splits need demos\nhint: --heldout alternate needs two demos per file",
            train_size.steps,
            test_size.steps
        );
    }
    let reader = std::cell::RefCell::new(Reader {
        cameras: &opts.cameras,
        readout: opts.features,
        targets: &opts.targets,
        widths: None,
    });
    let visitor = |split| visit(&reader, split);
    // the widths of the first training episode (every later one is checked against them)
    let first = train.iter().find(|s| !s.episodes.is_empty()).context("no training episode")?;
    reader.borrow_mut().read(first, first.episodes[0])?;
    let widths = reader.borrow().widths.clone().context("no training episode")?;
    let result = fit(&widths, opts.ridge, &mut visitor(&train), &mut visitor(&test))?;
    let mut targets = Vec::new();
    let mut off = 0;
    let keys: Vec<String> = opts.targets.iter().cloned().chain(opts.objects.iter().map(ObjectTarget::key)).collect();
    for (k, &wd) in keys.iter().zip(&widths.1) {
        targets.push(TargetScore {
            key: k.clone(),
            dims: wd,
            r2: result.test[off..off + wd].to_vec(),
            train_r2: result.train[off..off + wd].to_vec(),
        });
        off += wd;
    }
    let report = ProbeReport {
        format: PROBE_FORMAT.into(),
        features: opts.cameras.iter().map(|c| image_key(c)).collect(),
        readout: opts.features.name(),
        feature_dim: widths.0,
        heldout: match opts.heldout {
            Heldout::Alternate => "alternate".into(),
            Heldout::Files(_) => "files".into(),
        },
        ridge: opts.ridge,
        lambda: result.lambda,
        train: train_size,
        test: test_size,
        targets,
    };
    let dir = crate::atomic::parent_dir(&opts.out);
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let text = serde_json::to_string_pretty(&report)?;
    crate::atomic::write_atomic(&opts.out, text.as_bytes())
        .with_context(|| format!("{}: cannot write", opts.out.display()))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Features on a large offset with a small spread (like frozen embeddings); target 0
    /// linear in them, target 1 independent noise.
    fn episodes(seed: u64, n: usize) -> Vec<EpisodeData> {
        let mut rng = SplitMix64::new(seed);
        (0..n)
            .map(|_| {
                let len = 40;
                let mut features = Vec::new();
                let (mut t0, mut t1) = (Vec::new(), Vec::new());
                for _ in 0..len {
                    let x: Vec<f32> = (0..6).map(|_| 0.77 + 0.005 * rng.normal() as f32).collect();
                    let y = 3.0 * (x[0] - 0.77) / 0.005 - 2.0 * (x[4] - 0.77) / 0.005 + 0.01 * rng.normal() as f32;
                    features.extend(&x);
                    t0.push(y);
                    t1.push(rng.normal() as f32);
                    t1.push(1.0); // constant: no R²
                }
                EpisodeData { len, features, targets: vec![t0, t1] }
            })
            .collect()
    }

    #[test]
    fn features_parse_and_pool_the_patch_grid() {
        assert_eq!(ProbeFeatures::parse("embedding"), Ok(ProbeFeatures::Embedding));
        assert_eq!(ProbeFeatures::parse("tap-mean"), Ok(ProbeFeatures::TapMean));
        assert_eq!(ProbeFeatures::parse("tap-grid:2"), Ok(ProbeFeatures::TapGrid(2)));
        for bad in ["tap-grid:0", "tap-grid:x", "tap", ""] {
            assert!(ProbeFeatures::parse(bad).is_err(), "{bad}");
        }
        let pool = |f: ProbeFeatures, tokens: &[f32], n: usize, d: usize| -> Result<Vec<f32>, String> {
            let mut out = Vec::new();
            f.pool(n)?.expect("a tap pooling").pool_into(tokens, d, &mut out);
            Ok(out)
        };
        // class token 100, then a 4×4 grid whose token at (r, c) is r·4 + c (width 1)
        let tokens: Vec<f32> = std::iter::once(100.0).chain((0..16).map(|i| i as f32)).collect();
        assert_eq!(pool(ProbeFeatures::TapMean, &tokens, 17, 1).unwrap(), vec![100.0, 7.5]);
        // 2×2 cells: mean of {0,1,4,5}, {2,3,6,7}, {8,9,12,13}, {10,11,14,15}
        assert_eq!(pool(ProbeFeatures::TapGrid(2), &tokens, 17, 1).unwrap(), vec![100.0, 2.5, 4.5, 10.5, 12.5]);
        assert_eq!(pool(ProbeFeatures::TapGrid(4), &tokens, 17, 1).unwrap()[1..], tokens[1..]);
        assert!(pool(ProbeFeatures::TapGrid(5), &tokens, 17, 1).is_err());
        assert!(pool(ProbeFeatures::TapMean, &tokens[..16], 16, 1).is_err(), "15 patches are not a grid");
        // width 2: each dimension pooled on its own
        let wide: Vec<f32> = (0..10).map(|i| i as f32).collect(); // class (0, 1), patches (2,3) (4,5) (6,7) (8,9)
        assert_eq!(pool(ProbeFeatures::TapMean, &wide, 5, 2).unwrap(), vec![0.0, 1.0, 5.0, 6.0]);
    }

    #[test]
    fn ridge_recovers_a_linear_target_and_not_noise() {
        let (train, test) = (episodes(1, 20), episodes(2, 10));
        let visit = |eps: &'static [EpisodeData]| {
            move |f: &mut EpisodeFn| -> anyhow::Result<()> { eps.iter().try_for_each(&mut *f) }
        };
        let (train, test): (&'static [EpisodeData], &'static [EpisodeData]) =
            (Box::leak(train.into_boxed_slice()), Box::leak(test.into_boxed_slice()));
        let fit = fit(&(6, vec![1, 2]), 1e-6, &mut visit(train), &mut visit(test)).expect("fit");
        let r = |v: &Option<f64>| v.expect("defined");
        assert!(r(&fit.test[0]) > 0.999 && r(&fit.train[0]) > 0.999, "{:?} {:?}", fit.test, fit.train);
        assert!(r(&fit.test[1]) < 0.05 && r(&fit.train[1]) < 0.1, "{:?} {:?}", fit.test, fit.train);
        assert_eq!((fit.test[2], fit.train[2]), (None, None));
        assert!((fit.lambda - 1e-6 * 800.0).abs() < 1e-12);
    }
}
