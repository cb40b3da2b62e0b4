//! L2M, Learning to Modulate (Schmied et al. 2023; the paper's baseline, METHOD.md §8):
//! a pool of [`POOL`] LoRA modulators of rank [`RANK`] with learnable keys. Every sample
//! retrieves the one modulator whose key is most similar (cosine, top-1) to its query, and
//! a pull loss ([`PULL`]·mean(1 − cos(q, k_chosen))) moves the chosen key towards the
//! query. No task id at evaluation.
//!
//! In this policy:
//! - The pool: [`POOL`] experts in every adapted layer of [`ADAPTED`]: the vision group
//!   (the projection on the frozen image embedding; on the tap path also the CLIP blocks'
//!   q and v) and the temporal transformer's q and v. The whole pool is added before the
//!   first task, all of it and the keys train on every task (L2M freezes no modulator),
//!   every base weight is frozen (state encoder, fusion and head included, as the original
//!   freezes all but the modulators). The run's policy has rank [`RANK`] everywhere
//!   (its `rank` and `rank_clip` set to it, recorded in every checkpoint), capped by a
//!   layer's width.
//! - The query ([`query`]): the embedded history of state tokens, i.e. the mean over the
//!   window's steps (the steps the router would average, [`super::policy::RouterWindow`]:
//!   every valid one by default) of the joint and gripper tokens (the state encoder's
//!   projections, before FiLM and the transformer), side by side: (B, 2·embed). The state
//!   encoder is frozen and has no experts, so the query is a fixed function of the inputs
//!   and the same in training (caches) and the runtime (raw frames and states). It is
//!   detached: only the keys move towards it.
//! - Coefficients ([`coefficients`]): one-hot at the chosen modulator in every group that
//!   has a library (the same modulator index in vision and temporal); the other groups'
//!   columns are zero (they have no experts).
//!
//! The keys, (pool, query width) f32, live in `policy.safetensors` as `l2m.keys`; the
//! checkpoint's `policy.json` records their sizes ([`L2mConfig`]).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::policy::{Inputs, Policy, PolicyConfig, SUBMODULES, TEMPORAL, VISION};
use super::{shape_err, Result};
use crate::rng::SplitMix64;

/// Modulators in the pool (the paper: 30).
pub const POOL: usize = 30;
/// The modulators' rank (the paper: 8).
pub const RANK: usize = 8;
/// Weight of the pull loss (the paper: 0.5).
pub const PULL: f64 = 0.5;
/// Sub-modules with the pool: the vision path and the temporal transformer.
pub const ADAPTED: [usize; 2] = [VISION, TEMPORAL];
/// Name prefix of the keys in `policy.safetensors`.
pub const PREFIX: &str = "l2m.";
const KEYS: &str = "keys";

/// The keys' sizes (file-facing: in `policy.json`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct L2mConfig {
    pub pool: usize,
    /// The query's width: two state tokens.
    pub width: usize,
}

impl L2mConfig {
    pub fn new(cfg: &PolicyConfig) -> Self {
        L2mConfig { pool: POOL, width: query_width(cfg) }
    }
}

/// The query's width: the joint and the gripper token side by side.
pub fn query_width(cfg: &PolicyConfig) -> usize {
    2 * cfg.embed
}

/// The query of every sample: the mean over the steps of `steps` ((B, T), 1 = averaged)
/// of its state tokens [joint token, gripper token], (B, 2·embed), detached. The state
/// encoder has no experts under L2M, so its base projections alone make the tokens.
pub fn query(policy: &Policy, x: &Inputs, steps: &Tensor) -> Result<Tensor> {
    let (b, _, _) = x.joint.dims3()?;
    let none = Tensor::zeros((b, 1), DType::F32, policy.device())?;
    if !policy.joint.library.is_empty() || !policy.gripper.library.is_empty() {
        return Err(shape_err("l2m query", "the state encoder has experts: the query would depend on coefficients"));
    }
    let joint = policy.joint.forward(&policy.norm.joint(&x.joint)?, &none)?; // (B, T, E)
    let gripper = policy.gripper.forward(&policy.norm.gripper(&x.gripper)?, &none)?; // (B, T, E)
    let tokens = Tensor::cat(&[joint, gripper], 2)?; // (B, T, 2E)
    let m = steps.unsqueeze(2)?; // (B, T, 1)
    let n = steps.sum_keepdim(1)?; // (B, 1)
    Ok(tokens.broadcast_mul(&m)?.sum(1)?.broadcast_div(&n)?.detach())
}

/// Rows scaled to unit length (rows of length below 1e-12 stay near 0), differentiable.
fn unit_rows(x: &Tensor) -> Result<Tensor> {
    let norm = (x.sqr()?.sum_keepdim(1)? + 1e-24)?.sqrt()?; // (n, 1)
    Ok(x.broadcast_div(&norm)?)
}

/// The learnable keys, one per modulator.
#[derive(Clone, Debug)]
pub struct Keys {
    keys: Var, // (pool, width)
}

impl Keys {
    /// Seeded keys: every entry standard normal.
    pub fn new(cfg: &L2mConfig, seed: u64, device: &Device) -> Result<Self> {
        if cfg.pool == 0 || cfg.width == 0 {
            return Err(shape_err("l2m keys", format!("{} keys of width {}", cfg.pool, cfg.width)));
        }
        let mut rng = SplitMix64::new(seed);
        let t = rng.normal_tensor((cfg.pool, cfg.width), DType::F32, device)?;
        Ok(Keys { keys: Var::from_tensor(&t)? })
    }

    /// The keys from a checkpoint's tensors (`l2m.keys`, of `cfg`'s sizes).
    pub fn load(tensors: &HashMap<String, Tensor>, cfg: &L2mConfig) -> Result<Self> {
        let name = format!("{PREFIX}{KEYS}");
        let t = tensors.get(&name).ok_or_else(|| shape_err("l2m keys", format!("no tensor `{name}`")))?;
        if t.dims() != [cfg.pool, cfg.width] {
            return Err(shape_err(
                "l2m keys",
                format!("`{name}` is {:?}, expected [{}, {}]", t.dims(), cfg.pool, cfg.width),
            ));
        }
        Ok(Keys { keys: Var::from_tensor(&t.to_dtype(DType::F32)?)? })
    }

    pub fn config(&self) -> L2mConfig {
        let (pool, width) = self.keys.dims2().unwrap_or((0, 0));
        L2mConfig { pool, width }
    }

    /// The trainable tensor with its name under [`PREFIX`] (`keys`).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        vec![(KEYS.to_string(), self.keys.clone())]
    }

    /// Cosine similarity of every query (B, width) to every key: (B, pool).
    pub fn similarity(&self, q: &Tensor) -> Result<Tensor> {
        let (_, w) = q.dims2()?;
        let width = self.keys.dim(1)?;
        if w != width {
            return Err(shape_err("l2m similarity", format!("query of {w} values, keys of {width}")));
        }
        Ok(unit_rows(q)?.matmul(&unit_rows(self.keys.as_tensor())?.t()?)?)
    }

    /// The modulator each query retrieves: the most similar key (ties: the lower index).
    pub fn select(&self, q: &Tensor) -> Result<Vec<usize>> {
        let s: Vec<Vec<f32>> = self.similarity(q)?.detach().to_vec2()?;
        Ok(s.iter().map(|row| (0..row.len()).fold(0, |best, j| if row[j] > row[best] { j } else { best })).collect())
    }

    /// The pull loss mean_i(1 − cos(q_i, k_{chosen_i})): its gradient reaches the chosen
    /// keys only (the query is detached, the choice a constant).
    pub fn pull_loss(&self, q: &Tensor, chosen: &[usize]) -> Result<Tensor> {
        let (b, _) = q.dims2()?;
        if chosen.len() != b {
            return Err(shape_err("l2m pull", format!("{} choices for {b} queries", chosen.len())));
        }
        let idx: Vec<u32> = chosen.iter().map(|&j| j as u32).collect();
        let idx = Tensor::from_vec(idx, b, q.device())?;
        let k = unit_rows(&self.keys.as_tensor().index_select(&idx, 0)?)?; // (B, width)
        let cos = (unit_rows(&q.detach())? * k)?.sum(1)?; // (B)
        Ok((1.0 - cos)?.mean_all()?)
    }
}

/// Coefficients (B, M·D), D = the largest library: one-hot at each sample's modulator
/// `chosen[i]` in every group whose library is not empty (`sizes`, per group), 0 elsewhere.
pub fn coefficients(chosen: &[usize], sizes: &[usize], device: &Device) -> Result<Tensor> {
    let m = SUBMODULES.len();
    let d = sizes.iter().copied().max().unwrap_or(0);
    if sizes.len() != m || d == 0 {
        return Err(shape_err("l2m coefficients", format!("library sizes {sizes:?}")));
    }
    let mut v = vec![0f32; chosen.len() * m * d];
    for (i, &e) in chosen.iter().enumerate() {
        for (g, &n) in sizes.iter().enumerate().filter(|(_, &n)| n > 0) {
            if e >= n {
                return Err(shape_err("l2m coefficients", format!("modulator {e} of a pool of {n}")));
            }
            v[i * m * d + g * d + e] = 1.0;
        }
    }
    Ok(Tensor::from_vec(v, (chosen.len(), m * d), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::train::{OptimConfig, Trainer};

    #[test]
    fn selection_is_top1_cosine_and_the_pull_moves_only_the_chosen_key() {
        let dev = Device::Cpu;
        let cfg = L2mConfig { pool: 3, width: 2 };
        let keys = Keys::new(&cfg, 1, &dev).expect("keys");
        keys.keys.set(&Tensor::new(&[[1f32, 0.0], [0.0, 2.0], [-1.0, -1.0]], &dev).expect("t")).expect("set");
        // the scale of a query does not matter, its direction does
        let q = Tensor::new(&[[5f32, 0.5], [0.1, 3.0], [-0.2, -0.3], [1.0, 1.0]], &dev).expect("q");
        assert_eq!(keys.select(&q).expect("select"), [0, 1, 2, 0]);
        let c = coefficients(&[2, 0], &[3, 0, 0, 0, 3, 0], &dev).expect("c");
        let c: Vec<Vec<f32>> = c.to_vec2().expect("c");
        let want = |e: usize| (0..18).map(|i| if i == e || i == 12 + e { 1.0 } else { 0.0 }).collect::<Vec<f32>>();
        assert_eq!(c, [want(2), want(0)]);
        assert!(coefficients(&[3], &[3, 0, 0, 0, 3, 0], &dev).is_err());
        // the pull: key 0 turns towards its query; keys never chosen get a zero gradient
        let q = Tensor::new(&[[1f32, 1.0]], &dev).expect("q");
        let before: Vec<Vec<f32>> = keys.keys.as_tensor().to_vec2().expect("k");
        let cos0 = |k: &Keys| k.similarity(&q).expect("s").to_vec2::<f32>().expect("s")[0][0];
        let start = cos0(&keys);
        let opt = OptimConfig { lr: 0.05, weight_decay: 0.0, ..Default::default() };
        let mut tr = Trainer::new(vec![keys.keys.clone()], opt, 20).expect("trainer");
        for _ in 0..20 {
            tr.step(&keys.pull_loss(&q, &[0]).expect("pull")).expect("step");
        }
        let after: Vec<Vec<f32>> = keys.keys.as_tensor().to_vec2().expect("k");
        assert!(cos0(&keys) > start + 0.1, "cos {start} -> {}", cos0(&keys));
        assert_eq!(before[1..], after[1..], "a key that was not chosen moved");
        assert!(keys.pull_loss(&q, &[0, 1]).is_err());
    }

    /// `thaw_all`: every expert of a library (not only the newest) trains, through the
    /// Vars it returns, and the layer's output follows them.
    #[test]
    fn the_whole_pool_trains_after_thaw_all() {
        use crate::learn::lora::{LoraConfig, LoraLinear};
        let dev = Device::Cpu;
        let w = Tensor::zeros((4, 3), DType::F32, &dev).expect("w");
        let mut l = LoraLinear::from_base(w, None, 2, false).expect("layer");
        for seed in 0..3 {
            l.library.add_expert(seed).expect("add");
        }
        assert_eq!(l.config(), &LoraConfig::new(3, 4, 2));
        let vars = l.library.thaw_all().expect("thaw");
        assert_eq!(vars.len(), 6, "A and B of all three experts");
        assert!(l.library.newest().is_none() && l.library.trainable_vars().is_empty());
        let x = Tensor::ones((1, 3), DType::F32, &dev).expect("x");
        for j in 0..3 {
            let c = Tensor::from_vec((0..3).map(|i| f32::from(u8::from(i == j))).collect::<Vec<_>>(), (1, 3), &dev)
                .expect("c");
            let before: Vec<Vec<f32>> = l.forward(&x, &c).expect("y").to_vec2().expect("y");
            let mut tr = Trainer::new(vars.clone(), OptimConfig { lr: 0.1, ..Default::default() }, 1).expect("tr");
            tr.step(&l.forward(&x, &c).expect("y").sum_all().expect("loss")).expect("step");
            let after: Vec<Vec<f32>> = l.forward(&x, &c).expect("y").to_vec2().expect("y");
            assert_ne!(before, after, "expert {j} did not train");
        }
        l.library.freeze_newest().expect("freeze");
        assert_eq!(l.library.len(), 3);
    }

    #[test]
    fn keys_round_trip_by_name() {
        let dev = Device::Cpu;
        let cfg = L2mConfig { pool: 4, width: 6 };
        let keys = Keys::new(&cfg, 7, &dev).expect("keys");
        let tensors: HashMap<String, Tensor> =
            keys.named_vars().into_iter().map(|(n, v)| (format!("{PREFIX}{n}"), v.as_tensor().clone())).collect();
        let back = Keys::load(&tensors, &cfg).expect("load");
        assert_eq!(back.config(), cfg);
        let v = |k: &Keys| k.keys.as_tensor().to_vec2::<f32>().expect("v");
        assert_eq!(v(&back), v(&keys));
        assert_eq!(v(&Keys::new(&cfg, 7, &dev).expect("again")), v(&keys), "seeded");
        assert!(Keys::load(&tensors, &L2mConfig { pool: 5, width: 6 }).is_err());
    }
}
