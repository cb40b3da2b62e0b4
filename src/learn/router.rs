//! The router: per-sample coefficients for every sub-module's expert library.
//!
//! `Linear(in→256) GELU Linear(256→256) GELU Linear(256→M·D)`, then 2·sigmoid (values in
//! [0, 2]), then top-k inside each sub-module's group of D (the k largest kept at their
//! values, ties to the lower index, the rest zero), then — while training — dropout on
//! the coefficients, applied after top-k: each zeroed with probability p, the kept ones
//! at their values. Not `torch.nn.Dropout`'s 1/(1−p) rescale: a coefficient mixes both A
//! and B of its expert, so the expert's delta grows with c², and the rescale trains every
//! kept sample at 1/(1−p)² of the gain inference gives it. Measured on LIBERO-Object
//! task 0 (DMPEL, 60 epochs): with the rescale, the saved checkpoint's training-window
//! NLL is −11.0 with training's dropout and +1.0 without it (tools/sim/README.md, "Learning"). The output (B, M·D) is laid out group-major: sub-module m's
//! coefficients are columns m·D .. (m+1)·D.
//!
//! Growth (the paper's): the last layer gains one output per group; the new rows and
//! biases are zero, the old ones copied, so the old scores are unchanged.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Module, VarBuilder};

use super::{shape_err, Result};
use crate::ops::{gelu, sigmoid};
use crate::rng::SplitMix64;

/// Sizes of the router (file-facing: saved next to its weights).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RouterConfig {
    pub input: usize,
    pub hidden: usize,
    /// M, the number of sub-modules (groups).
    pub groups: usize,
    /// D, the library size of every group (the largest one after pruning).
    pub experts: usize,
    pub top_k: usize,
    pub dropout: f64,
    /// Per-group library sizes once pruning made them differ; empty: every group has
    /// `experts`. The output is the groups' blocks one after another.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sizes: Vec<usize>,
    /// Subtracted from every input before the first layer (`input` values); empty:
    /// nothing (the input's own standardisation is the centre).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub centre: Vec<f32>,
}

impl RouterConfig {
    /// The paper's router: hidden 256, top-3, dropout 0.15.
    pub fn new(input: usize, groups: usize, experts: usize) -> Self {
        RouterConfig {
            input,
            hidden: 256,
            groups,
            experts,
            top_k: 3,
            dropout: 0.15,
            sizes: Vec::new(),
            centre: Vec::new(),
        }
    }

    /// The library size of every group.
    pub fn group_sizes(&self) -> Vec<usize> {
        if self.sizes.is_empty() {
            vec![self.experts; self.groups]
        } else {
            self.sizes.clone()
        }
    }

    fn outputs(&self) -> usize {
        self.group_sizes().iter().sum()
    }

    /// Sets the per-group sizes (uniform ones are stored as `experts` alone).
    pub fn set_sizes(&mut self, sizes: Vec<usize>) {
        self.experts = sizes.iter().copied().max().unwrap_or(0);
        self.sizes = if sizes.iter().all(|&s| s == self.experts) { Vec::new() } else { sizes };
    }
}

/// One trainable dense layer: weight (out, in), bias (out).
#[derive(Clone, Debug)]
pub struct Dense {
    pub weight: Var,
    pub bias: Var,
}

impl Dense {
    /// PyTorch's default init: U(−1/sqrt(in), 1/sqrt(in)) for weight and bias.
    fn init(rng: &mut SplitMix64, d_in: usize, d_out: usize, dtype: DType, device: &Device) -> Result<Self> {
        let bound = 1.0 / (d_in as f64).sqrt();
        let weight = Var::from_tensor(&rng.uniform_tensor((d_out, d_in), bound, dtype, device)?)?;
        let bias = Var::from_tensor(&rng.uniform_tensor(d_out, bound, dtype, device)?)?;
        Ok(Dense { weight, bias })
    }

    fn load(vb: VarBuilder, d_in: usize, d_out: usize) -> Result<Self> {
        let weight = Var::from_tensor(&vb.get((d_out, d_in), "weight")?)?;
        let bias = Var::from_tensor(&vb.get(d_out, "bias")?)?;
        Ok(Dense { weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let lin = candle_nn::Linear::new(self.weight.as_tensor().clone(), Some(self.bias.as_tensor().clone()));
        Ok(lin.forward(x)?)
    }
}

#[derive(Clone, Debug)]
pub struct Router {
    cfg: RouterConfig,
    /// `cfg.centre` as (1, input), None when empty.
    centre: Option<Tensor>,
    l1: Dense, // (hidden, input)
    l2: Dense, // (hidden, hidden)
    l3: Dense, // (M·D, hidden)
}

impl Router {
    /// Random initialisation from `seed`.
    pub fn new(cfg: RouterConfig, seed: u64, dtype: DType, device: &Device) -> Result<Self> {
        let mut rng = SplitMix64::new(seed);
        let l1 = Dense::init(&mut rng, cfg.input, cfg.hidden, dtype, device)?;
        let l2 = Dense::init(&mut rng, cfg.hidden, cfg.hidden, dtype, device)?;
        let l3 = Dense::init(&mut rng, cfg.hidden, cfg.outputs(), dtype, device)?;
        let centre = centre_tensor(&cfg, dtype, device)?;
        Ok(Router { cfg, centre, l1, l2, l3 })
    }

    /// Loads `l1`, `l2`, `l3` (`weight`, `bias` each) from `vb`.
    pub fn load(vb: VarBuilder, cfg: RouterConfig) -> Result<Self> {
        let l1 = Dense::load(vb.pp("l1"), cfg.input, cfg.hidden)?;
        let l2 = Dense::load(vb.pp("l2"), cfg.hidden, cfg.hidden)?;
        let l3 = Dense::load(vb.pp("l3"), cfg.hidden, cfg.outputs())?;
        let centre = centre_tensor(&cfg, l1.weight.dtype(), l1.weight.device())?;
        Ok(Router { cfg, centre, l1, l2, l3 })
    }

    /// Sets the value subtracted from every input (`input` values; empty: none).
    pub fn set_centre(&mut self, centre: Vec<f32>) -> Result<()> {
        let cfg = RouterConfig { centre, ..self.cfg.clone() };
        self.centre = centre_tensor(&cfg, self.l1.weight.dtype(), self.l1.weight.device())?;
        self.cfg = cfg;
        Ok(())
    }

    pub fn config(&self) -> &RouterConfig {
        &self.cfg
    }

    /// Every trainable tensor with its hierarchical name (`l3.weight`, …).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        [("l1", &self.l1), ("l2", &self.l2), ("l3", &self.l3)]
            .into_iter()
            .flat_map(|(n, l)| [(format!("{n}.weight"), l.weight.clone()), (format!("{n}.bias"), l.bias.clone())])
            .collect()
    }

    /// r (B, input) → 2·sigmoid scores (B, M·D), before top-k and dropout.
    pub fn scores(&self, r: &Tensor) -> Result<Tensor> {
        let r = match &self.centre {
            Some(c) => r.broadcast_sub(c)?,
            None => r.clone(),
        };
        let h = gelu(&self.l1.forward(&r)?)?; // (B, hidden)
        let h = gelu(&self.l2.forward(&h)?)?; // (B, hidden)
        let logits = self.l3.forward(&h)?; // (B, M·D)
        Ok((sigmoid(&logits)? * 2.0)?)
    }

    /// r (B, input) → coefficients (B, M·D): scores, per-group top-k, and dropout when
    /// `dropout` holds a generator (training).
    pub fn forward(&self, r: &Tensor, dropout: Option<&mut SplitMix64>) -> Result<Tensor> {
        let s = self.scores(r)?;
        let c = top_k_sizes(&s, &self.cfg.group_sizes(), self.cfg.top_k)?;
        match dropout {
            Some(rng) => Ok(rng.drop_entries(&c, self.cfg.dropout)?),
            None => Ok(c),
        }
    }

    /// The release's rebuilt router: last-layer weights 0 and bias logit(1/(2k)), so that
    /// every coefficient starts at 2·sigmoid(bias) = 1/k.
    pub fn set_last_bias_for_uniform(&self, k: usize) -> Result<()> {
        let p = 1.0 / (2.0 * k.max(1) as f64);
        let b = (p / (1.0 - p)).ln();
        let w = self.l3.weight.as_tensor();
        self.l3.weight.set(&w.zeros_like()?)?;
        let bias = self.l3.bias.as_tensor();
        self.l3.bias.set(&(bias.ones_like()? * b)?)?;
        Ok(())
    }

    /// Grow every group by one expert: the last layer gains one zero row (and zero bias)
    /// at the end of each group; old rows are copied, so old scores are unchanged.
    pub fn grow(&mut self) -> Result<()> {
        let sizes = self.cfg.group_sizes();
        let w = self.l3.weight.as_tensor().detach();
        let b = self.l3.bias.as_tensor().detach().unsqueeze(1)?;
        let (mut ws, mut bs, mut at) = (Vec::new(), Vec::new(), 0);
        for &n in &sizes {
            ws.push(w.narrow(0, at, n)?);
            ws.push(w.narrow(0, 0, 1)?.zeros_like()?);
            bs.push(b.narrow(0, at, n)?);
            bs.push(b.narrow(0, 0, 1)?.zeros_like()?);
            at += n;
        }
        let w = Tensor::cat(&ws, 0)?;
        let b = Tensor::cat(&bs, 0)?.squeeze(1)?;
        self.l3 = Dense { weight: Var::from_tensor(&w)?, bias: Var::from_tensor(&b)? };
        self.cfg.set_sizes(sizes.iter().map(|n| n + 1).collect());
        Ok(())
    }

    /// Pruning: removes the outputs of experts `removed` (indices within `group`).
    pub fn prune(&mut self, group: usize, removed: &[usize]) -> Result<()> {
        let mut sizes = self.cfg.group_sizes();
        if group >= sizes.len() {
            return Err(shape_err("router prune", format!("group {group} of {}", sizes.len())));
        }
        if let Some(&j) = removed.iter().find(|&&j| j >= sizes[group]) {
            return Err(shape_err("router prune", format!("expert {j} of a group of {}", sizes[group])));
        }
        let offset: usize = sizes[..group].iter().sum();
        let keep: Vec<u32> = (0..self.cfg.outputs())
            .filter(|&o| !(o >= offset && o < offset + sizes[group] && removed.contains(&(o - offset))))
            .map(|o| o as u32)
            .collect();
        let n = keep.len();
        let idx = Tensor::from_vec(keep, n, self.l3.weight.device())?;
        let w = self.l3.weight.as_tensor().detach().index_select(&idx, 0)?;
        let b = self.l3.bias.as_tensor().detach().index_select(&idx, 0)?;
        self.l3 = Dense { weight: Var::from_tensor(&w)?, bias: Var::from_tensor(&b)? };
        let mut uniq = removed.to_vec();
        uniq.sort_unstable();
        uniq.dedup();
        sizes[group] -= uniq.len();
        self.cfg.set_sizes(sizes);
        Ok(())
    }
}

fn centre_tensor(cfg: &RouterConfig, dtype: DType, device: &Device) -> Result<Option<Tensor>> {
    if cfg.centre.is_empty() {
        return Ok(None);
    }
    if cfg.centre.len() != cfg.input {
        return Err(shape_err("router centre", format!("{} values for {} inputs", cfg.centre.len(), cfg.input)));
    }
    Ok(Some(Tensor::from_vec(cfg.centre.clone(), (1, cfg.input), device)?.to_dtype(dtype)?))
}

/// Keep the k largest values of each group of D = cols/M columns (ties to the lower
/// index), zero the rest. s (B, M·D) → (B, M·D). The mask is a constant, so the kept
/// values carry their gradient.
pub fn top_k_per_group(s: &Tensor, groups: usize, k: usize) -> Result<Tensor> {
    let (_, cols) = s.dims2()?;
    if groups == 0 || !cols.is_multiple_of(groups) {
        return Err(shape_err("top_k", format!("{cols} coefficients do not split into {groups} groups")));
    }
    top_k_sizes(s, &vec![cols / groups; groups], k)
}

/// [`top_k_per_group`] for groups of the given sizes (blocks one after another).
pub fn top_k_sizes(s: &Tensor, sizes: &[usize], k: usize) -> Result<Tensor> {
    let (b, cols) = s.dims2()?;
    if sizes.iter().sum::<usize>() != cols {
        return Err(shape_err("top_k", format!("{cols} coefficients are not groups of {sizes:?}")));
    }
    if sizes.iter().all(|&d| k >= d) {
        return Ok(s.clone());
    }
    let vals: Vec<Vec<f64>> = s.detach().to_dtype(DType::F64)?.to_vec2()?;
    let mut mask = vec![0f64; b * cols];
    let mut idx: Vec<usize> = Vec::new();
    for (row, v) in vals.iter().enumerate() {
        let mut at = 0;
        for &d in sizes {
            let group = &v[at..at + d];
            idx.clear();
            idx.extend(0..d);
            // Descending value; equal values keep ascending index (stable sort).
            idx.sort_by(|&i, &j| group[j].total_cmp(&group[i]));
            for &i in &idx[..k.min(d)] {
                mask[row * cols + at + i] = 1.0;
            }
            at += d;
        }
    }
    let mask = Tensor::from_vec(mask, (b, cols), s.device())?.to_dtype(s.dtype())?;
    Ok((s * mask)?)
}

/// Pad stored coefficient vectors with zeros for experts added later:
/// old (B, M·D_old) → (B, M·D_new), per group.
pub fn pad_coefficients(old: &Tensor, groups: usize, d_new: usize) -> Result<Tensor> {
    let (b, cols) = old.dims2()?;
    if groups == 0 || !cols.is_multiple_of(groups) {
        return Err(shape_err("pad_coefficients", format!("{cols} coefficients do not split into {groups} groups")));
    }
    let d_old = cols / groups;
    if d_new < d_old {
        return Err(shape_err("pad_coefficients", format!("cannot pad {d_old} experts per group down to {d_new}")));
    }
    if d_new == d_old {
        return Ok(old.clone());
    }
    let o = old.reshape((b, groups, d_old))?;
    let z = Tensor::zeros((b, groups, d_new - d_old), old.dtype(), old.device())?;
    Ok(Tensor::cat(&[&o, &z], 2)?.reshape((b, groups * d_new))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A centred router scores r as the same weights score r − centre, keeps its centre
    /// through growth and pruning, and carries it in its configuration (what a checkpoint
    /// saves and the runtime loads).
    #[test]
    fn centre_is_subtracted_before_the_first_layer() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = RouterConfig::new(3, 2, 2);
        let mut r = Router::new(cfg, 7, DType::F32, &dev)?;
        let x = Tensor::from_vec(vec![5.0f32, -2.0, 9.0, 6.5, -1.0, 8.0], (2, 3), &dev)?;
        let centre = vec![6.0f32, -1.5, 8.5];
        let shifted = x.broadcast_sub(&Tensor::from_vec(centre.clone(), (1, 3), &dev)?)?;
        let plain = r.scores(&shifted)?.to_vec2::<f32>()?;
        r.set_centre(centre.clone())?;
        assert_eq!(r.scores(&x)?.to_vec2::<f32>()?, plain);
        assert_ne!(r.scores(&shifted)?.to_vec2::<f32>()?, plain, "the centre changes the scores");
        r.grow()?;
        r.prune(0, &[1])?;
        assert_eq!(r.config().centre, centre);
        let json = serde_json::to_string(r.config()).map_err(|e| shape_err("json", e.to_string()))?;
        let back: RouterConfig = serde_json::from_str(&json).map_err(|e| shape_err("json", e.to_string()))?;
        assert_eq!(back.centre, centre);
        let vars: std::collections::HashMap<String, Tensor> =
            r.named_vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
        let loaded = Router::load(VarBuilder::from_tensors(vars, DType::F32, &dev), back)?;
        assert_eq!(loaded.scores(&x)?.to_vec2::<f32>()?, r.scores(&x)?.to_vec2::<f32>()?);
        // a centre of the wrong width is refused
        assert!(r.set_centre(vec![0.0; 2]).is_err());
        Ok(())
    }
}
