//! Input standardisation (issue 13): per-dimension mean and std of every policy input,
//! recorded in the checkpoint and applied the same way in training (from caches) and in
//! the simulator ([`super::runtime`]).
//!
//! Why: the raw inputs carry their signal on scales the policy's N(0, 0.02) projections
//! cannot see. Gripper positions are ≈ ±0.039; a frozen image embedding sits at ≈ 0.77
//! in magnitude but varies by ≈ 0.005 per dimension over a whole data set. Standardised,
//! every dimension reaches the tokens (and the router) at unit scale.
//!
//! The statistics (LeRobot's convention: `mean`, `std`, `min`, `max`, `count`) live in
//! the policy configuration under `input_stats`, keyed by what the input is:
//!
//! | key | input |
//! |---|---|
//! | `obs/joint_states`, `obs/gripper_states` | the low-dimensional states, as the prepared files name them |
//! | `/embed/<camera key>` | a camera's frozen image embedding, as the cache names it |
//! | `/embed/instruction` | the frozen text embedding |
//!
//! `dmpel-learn pretrain` computes the state statistics from its data before training
//! (pretraining sees standardised states) and the embedding statistics at the end with
//! the final encoders; it then FOLDS the embedding standardisation into the first layer
//! that reads each embedding (`vision.<camera>`, `text.proj`: W' = W·diag(std),
//! b' = b + W·mean), so the pretrained policy computes exactly what it computed on raw
//! embeddings while everything added later (experts, the router, fine-tuned weights)
//! sees standardised ones. Lifelong checkpoints copy the statistics from the pretrained
//! one.
//!
//! A checkpoint without `input_stats` (made before issue 13) loads with the identity:
//! it was trained on raw inputs, so it behaves exactly as trained. The same holds for a
//! key that is absent, and for a key with fewer than two samples (no spread to divide
//! by: one pretraining task's text embedding). A standard deviation is floored at
//! [`STD_FLOOR`]·max(1, |mean|), so a constant dimension maps to 0 instead of dividing
//! by zero.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, D};
use serde::{Deserialize, Serialize};

use super::policy::PolicyConfig;
use super::{shape_err, Result};

/// Relative floor of a standard deviation.
pub const STD_FLOOR: f64 = 1e-6;

/// The statistics key of a camera's image embedding: `/embed/obs/agentview_rgb`.
pub fn image_key(camera: &str) -> String {
    format!("/embed/{}", camera.trim_start_matches('/'))
}

/// The statistics key of the text embedding (the cache's instruction topic).
pub const TEXT_KEY: &str = crate::embed::cache::INSTRUCTION_TOPIC;
pub const JOINT_KEY: &str = super::data::JOINT;
pub const GRIPPER_KEY: &str = super::data::GRIPPER;

/// Per-dimension statistics of one input.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub mean: Vec<f32>,
    /// Population standard deviation (numpy's default).
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    /// Samples (rows) the statistics were computed from.
    pub count: u64,
    /// A lower bound on every dimension's scale in [`FeatureStats::affine`], beside the
    /// relative floor. Set for image embeddings read out as a patch grid: the key's
    /// median std ([`FeatureStats::with_median_floor`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_floor: Option<f32>,
}

/// Every input's statistics by key (sorted: the same data give the same file).
pub type InputStats = BTreeMap<String, FeatureStats>;

impl FeatureStats {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// (shift, scale) of x' = (x − shift) / scale: (mean, floored std), or the identity
    /// (0, 1) when fewer than two samples were seen.
    pub fn affine(&self) -> (Vec<f32>, Vec<f32>) {
        if self.count < 2 {
            return (vec![0.0; self.dim()], vec![1.0; self.dim()]);
        }
        let scale = self
            .mean
            .iter()
            .zip(&self.std)
            .map(|(&m, &s)| {
                let floor = STD_FLOOR * (m as f64).abs().max(1.0);
                (s as f64).max(floor).max(self.scale_floor.unwrap_or(0.0) as f64) as f32
            })
            .collect();
        (self.mean.clone(), scale)
    }

    /// These statistics with `scale_floor` at the median of the stds. A grid readout's
    /// cells that barely vary over the pretraining scenes (std 2e-4 where the median is
    /// 0.1) would otherwise reach the experts and the router amplified up to 10⁴× in a
    /// new scene: measured on LIBERO-Object with a kitchen-pretrained encoder,
    /// tools/sim/README.md ("The image readout").
    pub fn with_median_floor(mut self) -> FeatureStats {
        let mut s: Vec<f32> = self.std.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f32::total_cmp);
        self.scale_floor = s.get(s.len() / 2).copied();
        self
    }

    fn check(&self, key: &str, dim: usize) -> Result<()> {
        let n = self.dim();
        if n != dim || self.std.len() != n || self.min.len() != n || self.max.len() != n {
            return Err(shape_err(
                "input stats",
                format!(
                    "`{key}` has {n} means, {} stds, {} mins, {} maxes; the policy's input has {dim} values",
                    self.std.len(),
                    self.min.len(),
                    self.max.len()
                ),
            ));
        }
        Ok(())
    }
}

/// Streaming per-dimension statistics (f64 sums around the first row, so a large
/// common offset does not cancel the spread away).
#[derive(Clone, Debug)]
pub struct RunningStats {
    shift: Vec<f64>,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
    min: Vec<f32>,
    max: Vec<f32>,
    count: u64,
}

impl RunningStats {
    pub fn new(dim: usize) -> Self {
        RunningStats {
            shift: Vec::new(),
            sum: vec![0.0; dim],
            sumsq: vec![0.0; dim],
            min: vec![f32::INFINITY; dim],
            max: vec![f32::NEG_INFINITY; dim],
            count: 0,
        }
    }

    pub fn dim(&self) -> usize {
        self.sum.len()
    }

    /// Adds rows of `dim` values (`rows.len()` must be a multiple of it).
    pub fn push_rows(&mut self, rows: &[f32]) {
        let d = self.dim();
        if d == 0 {
            return;
        }
        for row in rows.chunks_exact(d) {
            if self.shift.is_empty() {
                self.shift = row.iter().map(|&x| x as f64).collect();
            }
            for (i, &x) in row.iter().enumerate() {
                let v = x as f64 - self.shift[i];
                self.sum[i] += v;
                self.sumsq[i] += v * v;
                self.min[i] = self.min[i].min(x);
                self.max[i] = self.max[i].max(x);
            }
            self.count += 1;
        }
    }

    pub fn finish(&self) -> FeatureStats {
        let n = self.count.max(1) as f64;
        let d = self.dim();
        let shift = |i: usize| self.shift.get(i).copied().unwrap_or(0.0);
        let mean: Vec<f32> = (0..d).map(|i| (shift(i) + self.sum[i] / n) as f32).collect();
        let std: Vec<f32> = (0..d)
            .map(|i| {
                let m = self.sum[i] / n;
                (self.sumsq[i] / n - m * m).max(0.0).sqrt() as f32
            })
            .collect();
        let finite = |v: &[f32]| v.iter().map(|x| if x.is_finite() { *x } else { 0.0 }).collect::<Vec<_>>();
        FeatureStats { mean, std, min: finite(&self.min), max: finite(&self.max), count: self.count, scale_floor: None }
    }
}

/// x' = (x − shift) · inv over the last dimension.
#[derive(Clone, Debug)]
struct Affine {
    shift: Tensor,
    inv: Tensor,
}

impl Affine {
    fn new(shift: &[f32], scale: &[f32], device: &Device) -> Result<Self> {
        let inv: Vec<f32> = scale.iter().map(|s| 1.0 / s).collect();
        Ok(Affine {
            shift: Tensor::from_slice(shift, shift.len(), device)?,
            inv: Tensor::from_vec(inv, scale.len(), device)?,
        })
    }

    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() != self.shift.dtype() {
            let (s, i) = (self.shift.to_dtype(x.dtype())?, self.inv.to_dtype(x.dtype())?);
            return Ok(x.broadcast_sub(&s)?.broadcast_mul(&i)?);
        }
        Ok(x.broadcast_sub(&self.shift)?.broadcast_mul(&self.inv)?)
    }
}

/// The standardisation of a policy's inputs, built from its configuration.
#[derive(Clone, Debug, Default)]
pub struct InputNorm {
    joint: Option<Affine>,
    gripper: Option<Affine>,
    images: Vec<Option<Affine>>,
    text: Option<Affine>,
    /// The router input [images…, text, joint, gripper], concatenated.
    router: Option<Affine>,
    /// Per camera: the leading values of its embedding the policy reads, when fewer than
    /// all ([`PolicyConfig::image_width`]).
    views: Vec<Option<usize>>,
}

impl InputNorm {
    /// From `cfg.input_stats` (the identity without them); every recorded key must fit
    /// its input's width.
    pub fn new(cfg: &PolicyConfig, device: &Device) -> Result<Self> {
        let views: Vec<Option<usize>> =
            (0..cfg.cameras.len()).map(|c| Some(cfg.image_width(c)).filter(|&w| w < cfg.image_dim)).collect();
        let Some(stats) = &cfg.input_stats else {
            return Ok(InputNorm { images: vec![None; cfg.cameras.len()], views, ..Default::default() });
        };
        let mut parts: Vec<(String, usize)> =
            cfg.cameras.iter().map(|c| (image_key(c), cfg.image_dim)).collect::<Vec<_>>();
        parts.push((TEXT_KEY.into(), cfg.text_dim));
        parts.push((JOINT_KEY.into(), cfg.joint_dim));
        parts.push((GRIPPER_KEY.into(), cfg.gripper_dim));
        let known: Vec<&str> = parts.iter().map(|(k, _)| k.as_str()).collect();
        if let Some(k) = stats.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(shape_err("input stats", format!("`{k}` is none of the policy's inputs {known:?}")));
        }
        let (mut shift, mut scale) = (Vec::new(), Vec::new());
        let mut affines = Vec::new();
        for (i, (key, dim)) in parts.iter().enumerate() {
            // a camera's statistics cover its whole embedding; its token reads the leading `width`
            let width = views.get(i).copied().flatten().unwrap_or(*dim);
            match stats.get(key) {
                Some(s) => {
                    s.check(key, *dim)?;
                    let (mut m, mut sd) = s.affine();
                    m.truncate(width);
                    sd.truncate(width);
                    affines.push(Some(Affine::new(&m, &sd, device)?));
                    shift.extend(m);
                    scale.extend(sd);
                }
                None => {
                    affines.push(None);
                    shift.extend(std::iter::repeat_n(0.0, width));
                    scale.extend(std::iter::repeat_n(1.0, width));
                }
            }
        }
        let router =
            if affines.iter().any(Option::is_some) { Some(Affine::new(&shift, &scale, device)?) } else { None };
        let n = cfg.cameras.len();
        let mut it = affines.into_iter();
        let images: Vec<Option<Affine>> = it.by_ref().take(n).collect();
        let text = it.next().flatten();
        let joint = it.next().flatten();
        let gripper = it.next().flatten();
        Ok(InputNorm { joint, gripper, images, text, router, views })
    }

    /// Camera `c`'s embedding (…, image_dim) as its token reads it: the leading
    /// [`PolicyConfig::image_width`] values.
    pub fn view(&self, c: usize, x: &Tensor) -> Result<Tensor> {
        match self.views.get(c).copied().flatten() {
            Some(w) => Ok(x.narrow(D::Minus1, 0, w)?),
            None => Ok(x.clone()),
        }
    }

    fn apply(a: &Option<Affine>, x: &Tensor) -> Result<Tensor> {
        match a {
            Some(a) => a.apply(x),
            None => Ok(x.clone()),
        }
    }

    /// Joint states (…, joint_dim).
    pub fn joint(&self, x: &Tensor) -> Result<Tensor> {
        Self::apply(&self.joint, x)
    }

    pub fn gripper(&self, x: &Tensor) -> Result<Tensor> {
        Self::apply(&self.gripper, x)
    }

    /// Camera `c`'s image embedding as its token reads it (…, [`Self::view`]'s width).
    pub fn image(&self, c: usize, x: &Tensor) -> Result<Tensor> {
        Self::apply(self.images.get(c).unwrap_or(&None), x)
    }

    pub fn text(&self, x: &Tensor) -> Result<Tensor> {
        Self::apply(&self.text, x)
    }

    /// The router input (B, router_input) of raw window means: standardising is affine,
    /// so the mean of standardised steps is the standardised mean.
    pub fn router(&self, r: &Tensor) -> Result<Tensor> {
        Self::apply(&self.router, r)
    }

    /// Whether anything is standardised.
    pub fn is_identity(&self) -> bool {
        self.router.is_none()
    }
}

/// Folds the standardisation of an input into the linear layer that reads it, so that
/// (W', b') on standardised x equals (W, b) on raw x: W' = W·diag(scale),
/// b' = b + W·shift. weight (d_out, d_in), bias (d_out).
pub fn fold_into_linear(weight: &Tensor, bias: &Tensor, shift: &[f32], scale: &[f32]) -> Result<(Tensor, Tensor)> {
    let (d_out, d_in) = weight.dims2()?;
    if shift.len() != d_in || scale.len() != d_in || bias.dims() != [d_out] {
        return Err(shape_err(
            "fold input stats",
            format!(
                "weight {:?}, bias {:?}, {} shifts, {} scales",
                weight.dims(),
                bias.dims(),
                shift.len(),
                scale.len()
            ),
        ));
    }
    let dev = weight.device();
    let w = weight.to_dtype(candle_core::DType::F64)?;
    let s = Tensor::from_vec(scale.iter().map(|&x| x as f64).collect::<Vec<_>>(), (1, d_in), dev)?;
    let m = Tensor::from_vec(shift.iter().map(|&x| x as f64).collect::<Vec<_>>(), (d_in, 1), dev)?;
    let w2 = w.broadcast_mul(&s)?.to_dtype(weight.dtype())?;
    let b2 = (bias.to_dtype(candle_core::DType::F64)? + w.matmul(&m)?.squeeze(1)?)?.to_dtype(bias.dtype())?;
    Ok((w2, b2))
}

/// Folds the embedding statistics in `stats` (image embeddings, text) into the base
/// weights of the layers that read them (`vision.<camera>`, `text.proj`) in `vm`.
pub fn fold_embedding_stats(vm: &candle_nn::VarMap, cfg: &PolicyConfig, stats: &InputStats) -> Result<()> {
    let mut layers: Vec<(String, String, Option<usize>)> = cfg
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| (image_key(c), format!("vision.{}", super::policy::camera_name(c)), Some(cfg.image_width(i))))
        .collect();
    layers.push((TEXT_KEY.into(), "text.proj".into(), None));
    let data = vm.data().lock().map_err(|_| shape_err("fold input stats", "var map lock poisoned"))?;
    for (key, layer, width) in layers {
        let Some(s) = stats.get(&key) else { continue };
        let get = |n: &str| {
            data.get(&format!("{layer}.{n}"))
                .ok_or_else(|| shape_err("fold input stats", format!("no tensor `{layer}.{n}`")))
        };
        let (w, b) = (get("weight")?, get("bias")?);
        let (mut shift, mut scale) = s.affine();
        if let Some(w) = width {
            shift.truncate(w);
            scale.truncate(w);
        }
        let (w2, b2) = fold_into_linear(w.as_tensor(), b.as_tensor(), &shift, &scale)?;
        w.set(&w2)?;
        b.set(&b2)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_stats_keep_a_small_spread_on_a_large_offset() {
        let mut rs = RunningStats::new(2);
        let rows: Vec<f32> = (0..1000).flat_map(|i| [0.77 + 0.005 * ((i % 2) as f32 * 2.0 - 1.0), i as f32]).collect();
        rs.push_rows(&rows);
        let s = rs.finish();
        assert_eq!(s.count, 1000);
        assert!((s.mean[0] - 0.77).abs() < 1e-6 && (s.std[0] - 0.005).abs() < 1e-6, "{s:?}");
        assert!((s.mean[1] - 499.5).abs() < 1e-3 && (s.std[1] - 288.675).abs() < 1e-2, "{s:?}");
        assert_eq!((s.min[1], s.max[1]), (0.0, 999.0));
    }

    #[test]
    fn affine_floors_and_identity() {
        let s = FeatureStats {
            mean: vec![2.0, 0.0],
            std: vec![0.0, 0.5],
            min: vec![2.0, -1.0],
            max: vec![2.0, 1.0],
            count: 10,
            scale_floor: None,
        };
        let (m, sd) = s.affine();
        assert_eq!(m, vec![2.0, 0.0]);
        assert_eq!(sd, vec![2e-6, 0.5]);
        // the median floor: stds 0, 0.5, 0.1 → median 0.1 bounds the scales from below
        let three = FeatureStats {
            mean: vec![2.0, 0.0, 0.0],
            std: vec![0.0, 0.5, 0.1],
            min: vec![0.0; 3],
            max: vec![1.0; 3],
            count: 10,
            scale_floor: None,
        }
        .with_median_floor();
        assert_eq!(three.scale_floor, Some(0.1));
        assert_eq!(three.affine().1, vec![0.1, 0.5, 0.1]);
        let text = serde_json::to_string(&s).unwrap();
        assert!(!text.contains("scale_floor"), "no floor, no field: {text}");
        let one = FeatureStats { count: 1, ..s };
        assert_eq!(one.affine(), (vec![0.0, 0.0], vec![1.0, 1.0]));
    }

    /// The whole policy: folding the embedding statistics into `vision.*` and `text.proj`
    /// and standardising the embeddings leaves its outputs on raw inputs unchanged.
    #[test]
    fn folded_policy_computes_what_it_computed_on_raw_embeddings() {
        use crate::learn::policy::PolicyConfig;
        folded_policy_keeps_its_outputs(PolicyConfig::cpu(vec![
            "obs/agentview_rgb".into(),
            "obs/eye_in_hand_rgb".into(),
        ]));
    }

    /// The same with a grid readout whose agentview token reads the class token alone:
    /// the fold takes that camera's leading statistics only.
    #[test]
    fn folding_a_class_token_camera_uses_its_leading_statistics() {
        use crate::learn::policy::PolicyConfig;
        let mut cfg = PolicyConfig::cpu(vec!["obs/agentview_rgb".into(), "obs/eye_in_hand_rgb".into()]);
        cfg.clip.vision_config.readout = crate::embed::readout::Readout::Grid(2);
        cfg.image_dim = cfg.clip.vision_config.embedding_dim();
        cfg.class_token_cameras = vec!["obs/agentview_rgb".into()];
        assert_eq!((cfg.image_width(0), cfg.image_width(1)), (64, 5 * 64));
        folded_policy_keeps_its_outputs(cfg);
    }

    fn folded_policy_keeps_its_outputs(cfg: crate::learn::policy::PolicyConfig) {
        use crate::learn::policy::{init_vars, Inputs, Policy};
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev);
        let raw_policy = Policy::new(cfg.clone(), vb.clone()).expect("policy");
        init_vars(&vm, 5).expect("init");
        let mut rng = crate::rng::SplitMix64::new(9);
        let (b, t) = (3, 4);
        let mut emb = |shape: &[usize], off: f64, sd: f64| {
            rng.normal_tensor(shape, candle_core::DType::F32, &dev).and_then(|x| x.affine(sd, off)).expect("x")
        };
        let x = Inputs {
            images: vec![emb(&[b, t, cfg.image_dim], 0.77, 0.005), emb(&[b, t, cfg.image_dim], -0.3, 0.01)],
            taps: None,
            text: emb(&[b, cfg.text_dim], 0.2, 0.05),
            joint: emb(&[b, t, cfg.joint_dim], 0.0, 1.0),
            gripper: emb(&[b, t, cfg.gripper_dim], 0.0, 0.04),
        };
        let flat = |o: &crate::learn::policy::GmmOut| -> Vec<f32> {
            [&o.means, &o.scales, &o.logits]
                .iter()
                .flat_map(|t| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("values"))
                .collect()
        };
        let before = flat(&raw_policy.forward(&x, None, None).expect("forward"));
        let mut stats = InputStats::new();
        for (c, cam) in cfg.cameras.iter().enumerate() {
            let mut rs = RunningStats::new(cfg.image_dim);
            rs.push_rows(&x.images[c].flatten_all().and_then(|v| v.to_vec1()).expect("v"));
            stats.insert(image_key(cam), rs.finish());
        }
        let mut rs = RunningStats::new(cfg.text_dim);
        rs.push_rows(&x.text.flatten_all().and_then(|v| v.to_vec1()).expect("v"));
        stats.insert(TEXT_KEY.into(), rs.finish());
        fold_embedding_stats(&vm, &cfg, &stats).expect("fold");
        let mut cfg2 = cfg.clone();
        cfg2.input_stats = Some(stats);
        let folded = Policy::new(cfg2, vb).expect("the same vars, standardising");
        assert!(!folded.norm.is_identity());
        let after = flat(&folded.forward(&x, None, None).expect("forward"));
        let scale = before.iter().map(|v| v.abs()).fold(0f32, f32::max);
        let worst = before.iter().zip(&after).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-4 * scale.max(1.0), "outputs moved by {worst}");
    }

    #[test]
    fn folding_keeps_the_layer_on_raw_inputs() {
        let dev = Device::Cpu;
        let mut rng = crate::rng::SplitMix64::new(3);
        let w = rng.normal_tensor((4, 3), candle_core::DType::F32, &dev).expect("w");
        let b = rng.normal_tensor(4, candle_core::DType::F32, &dev).expect("b");
        let x = rng.normal_tensor((5, 3), candle_core::DType::F32, &dev).and_then(|x| x.affine(0.01, 0.7)).expect("x");
        let (shift, scale) = (vec![0.7f32, 0.69, 0.71], vec![0.01f32, 0.02, 0.005]);
        let (w2, b2) = fold_into_linear(&w, &b, &shift, &scale).expect("fold");
        let raw = x.matmul(&w.t().expect("t")).and_then(|y| y.broadcast_add(&b)).expect("raw");
        let a = Affine::new(&shift, &scale, &dev).expect("affine");
        let z = a.apply(&x).expect("z");
        let folded = z.matmul(&w2.t().expect("t")).and_then(|y| y.broadcast_add(&b2)).expect("folded");
        let d: Vec<f32> = (raw - folded).and_then(|d| d.flatten_all()).and_then(|d| d.to_vec1()).expect("diff");
        assert!(d.iter().all(|x| x.abs() < 1e-5), "{d:?}");
    }
}
