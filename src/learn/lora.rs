//! `LoraLinear`: a frozen linear layer (W0, b0) plus a library of low-rank experts
//! {A_j (d_in×r), B_j (r×d_out), optional b_j}, mixed per sample by coefficients c (B, D):
//!
//! ```text
//! y = x W0 + b0 + (alpha/r) · (x · Σ_j c_j A_j) · (Σ_j c_j B_j) + Σ_j c_j b_j
//! ```
//!
//! A's and B's are mixed separately, then multiplied (not Σ c_j A_j B_j). The newest
//! expert is held as candle `Var`s (trainable); every older expert is a plain `Tensor`
//! (frozen). Base weights use PyTorch's layout: `weight` (d_out, d_in), `bias` (d_out).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;

use super::frozen::frozen_linear;
use super::{shape_err, LearnError, Result};
use crate::rng::SplitMix64;

/// LoRA scaling numerator (the paper's and release's alpha).
pub const LORA_ALPHA: f64 = 16.0;

/// Sizes of one adapted layer.
#[derive(Clone, Debug, PartialEq)]
pub struct LoraConfig {
    pub d_in: usize,
    pub d_out: usize,
    pub rank: usize,
    pub alpha: f64,
    /// Give each expert a bias b_j (the paper: LIBERO-Long only).
    pub bias_experts: bool,
}

impl LoraConfig {
    pub fn new(d_in: usize, d_out: usize, rank: usize) -> Self {
        LoraConfig { d_in, d_out, rank, alpha: LORA_ALPHA, bias_experts: false }
    }
}

/// A frozen expert.
#[derive(Clone, Debug)]
pub struct Expert {
    pub a: Tensor,            // (d_in, r)
    pub b: Tensor,            // (r, d_out)
    pub bias: Option<Tensor>, // (d_out)
}

/// The expert being trained on the current task.
#[derive(Clone, Debug)]
pub struct TrainableExpert {
    pub a: Var,            // (d_in, r)
    pub b: Var,            // (r, d_out)
    pub bias: Option<Var>, // (d_out)
}

/// The experts of one layer: frozen ones in order, then (optionally) the trainable newest.
#[derive(Clone, Debug)]
pub struct ExpertLibrary {
    cfg: LoraConfig,
    dtype: DType,
    device: Device,
    frozen: Vec<Expert>,
    newest: Option<TrainableExpert>,
}

impl ExpertLibrary {
    pub fn new(cfg: LoraConfig, dtype: DType, device: &Device) -> Self {
        ExpertLibrary { cfg, dtype, device: device.clone(), frozen: Vec::new(), newest: None }
    }

    /// D, the number of experts (frozen and newest).
    pub fn len(&self) -> usize {
        self.frozen.len() + usize::from(self.newest.is_some())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn frozen(&self) -> &[Expert] {
        &self.frozen
    }

    pub fn newest(&self) -> Option<&TrainableExpert> {
        self.newest.as_ref()
    }

    /// Appends a frozen expert (loading a checkpoint).
    pub fn push_frozen(&mut self, e: Expert) -> Result<()> {
        if self.newest.is_some() {
            return Err(shape_err("push_frozen", "a trainable expert is already last"));
        }
        self.frozen.push(e);
        Ok(())
    }

    /// Pruning: removes the frozen experts at `indices` (library order); later ones move up.
    pub fn remove_frozen(&mut self, indices: &[usize]) -> Result<()> {
        if let Some(&j) = indices.iter().find(|&&j| j >= self.frozen.len()) {
            return Err(shape_err("remove_frozen", format!("expert {j} of {} frozen ones", self.frozen.len())));
        }
        let mut j = 0;
        self.frozen.retain(|_| {
            j += 1;
            !indices.contains(&(j - 1))
        });
        Ok(())
    }

    /// Makes the last frozen expert trainable again (sequential fine-tuning of one LoRA set).
    pub fn thaw_last(&mut self) -> Result<()> {
        if self.newest.is_some() {
            return Ok(());
        }
        let e = self.frozen.pop().ok_or_else(|| shape_err("thaw_last", "the library is empty"))?;
        let bias = match &e.bias {
            Some(b) => Some(Var::from_tensor(&b.copy()?)?),
            None => None,
        };
        self.newest =
            Some(TrainableExpert { a: Var::from_tensor(&e.a.copy()?)?, b: Var::from_tensor(&e.b.copy()?)?, bias });
        Ok(())
    }

    /// Makes every expert trainable (L2M's pool, which trains on every task): the newest
    /// is frozen first, then each expert's tensors become `Var`s (copies of its values)
    /// that the library keeps as that expert's tensors, so a trainer stepping the returned
    /// Vars (A, B and b of every expert, in library order) moves the experts. They stay in
    /// [`ExpertLibrary::frozen`]'s list; [`ExpertLibrary::freeze_newest`] leaves them be.
    pub fn thaw_all(&mut self) -> Result<Vec<Var>> {
        self.freeze_newest()?;
        let mut vars = Vec::new();
        for e in &mut self.frozen {
            let a = Var::from_tensor(&e.a.copy()?)?;
            let b = Var::from_tensor(&e.b.copy()?)?;
            e.a = a.as_tensor().clone();
            e.b = b.as_tensor().clone();
            vars.push(a);
            vars.push(b);
            if let Some(bias) = &e.bias {
                let v = Var::from_tensor(&bias.copy()?)?;
                e.bias = Some(v.as_tensor().clone());
                vars.push(v);
            }
        }
        Ok(vars)
    }

    /// Freezes the newest expert in place (end of a task).
    pub fn freeze_newest(&mut self) -> Result<()> {
        if let Some(e) = self.newest.take() {
            let freeze = |v: &Var| -> Result<Tensor> { Ok(v.as_tensor().copy()?.detach()) };
            let bias = match &e.bias {
                Some(b) => Some(freeze(b)?),
                None => None,
            };
            self.frozen.push(Expert { a: freeze(&e.a)?, b: freeze(&e.b)?, bias });
        }
        Ok(())
    }

    /// The trainable tensors: the newest expert's A, B (and b), nothing else.
    pub fn trainable_vars(&self) -> Vec<Var> {
        match &self.newest {
            None => Vec::new(),
            Some(e) => {
                let mut v = vec![e.a.clone(), e.b.clone()];
                v.extend(e.bias.clone());
                v
            }
        }
    }

    /// Every expert's tensors with hierarchical names, for a checkpoint under the layer's
    /// prefix: `experts.{j}.a` (d_in, r), `experts.{j}.b` (r, d_out), `experts.{j}.bias` (d_out).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (j, (a, b, bias)) in self.expert_tensors().into_iter().enumerate() {
            out.push((format!("experts.{j}.a"), a));
            out.push((format!("experts.{j}.b"), b));
            if let Some(bias) = bias {
                out.push((format!("experts.{j}.bias"), bias));
            }
        }
        out
    }

    /// Every expert as (A, B, b) tensors, in library order; the newest's are its Vars.
    fn expert_tensors(&self) -> Vec<(Tensor, Tensor, Option<Tensor>)> {
        let mut out: Vec<_> = self.frozen.iter().map(|e| (e.a.clone(), e.b.clone(), e.bias.clone())).collect();
        if let Some(e) = &self.newest {
            out.push((
                e.a.as_tensor().clone(),
                e.b.as_tensor().clone(),
                e.bias.as_ref().map(|b| b.as_tensor().clone()),
            ));
        }
        out
    }

    /// Freeze the current newest expert (a copy detached from its Vars) and append a new
    /// trainable one: A orthogonal to every existing A (flattened, Frobenius inner
    /// product), unit Frobenius norm, drawn from `seed`; B = 0, b = 0.
    pub fn add_expert(&mut self, seed: u64) -> Result<()> {
        let (d_in, r, d_out) = (self.cfg.d_in, self.cfg.rank, self.cfg.d_out);
        self.freeze_newest()?;
        let n = d_in * r;
        // Orthonormal basis of the existing A's (modified Gram–Schmidt, f64).
        let mut basis: Vec<Vec<f64>> = Vec::new();
        for e in &self.frozen {
            let mut v: Vec<f64> = e.a.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
            for _ in 0..2 {
                for q in &basis {
                    let p = dot(&v, q);
                    v.iter_mut().zip(q).for_each(|(x, qi)| *x -= p * qi);
                }
            }
            let norm = dot(&v, &v).sqrt();
            if norm > 1e-10 {
                basis.push(v.iter().map(|x| x / norm).collect());
            }
        }
        let index = self.frozen.len();
        if basis.len() >= n {
            return Err(LearnError::LibraryFull { op: "add_expert", index, existing: basis.len(), dim: n });
        }
        let mut rng = SplitMix64::new(seed);
        let mut v: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        for _ in 0..2 {
            for q in &basis {
                let p = dot(&v, q);
                v.iter_mut().zip(q).for_each(|(x, qi)| *x -= p * qi);
            }
        }
        let norm = dot(&v, &v).sqrt();
        if norm < 1e-10 {
            return Err(LearnError::LibraryFull { op: "add_expert", index, existing: basis.len(), dim: n });
        }
        v.iter_mut().for_each(|x| *x /= norm);
        let a = Tensor::from_vec(v, (d_in, r), &self.device)?.to_dtype(self.dtype)?;
        let b = Tensor::zeros((r, d_out), self.dtype, &self.device)?;
        let bias = if self.cfg.bias_experts {
            Some(Var::from_tensor(&Tensor::zeros(d_out, self.dtype, &self.device)?)?)
        } else {
            None
        };
        self.newest = Some(TrainableExpert { a: Var::from_tensor(&a)?, b: Var::from_tensor(&b)?, bias });
        Ok(())
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A frozen linear layer with an expert library.
#[derive(Clone, Debug)]
pub struct LoraLinear {
    weight: Tensor,       // (d_out, d_in)
    bias: Option<Tensor>, // (d_out)
    pub library: ExpertLibrary,
    /// Train the base weight too (pretraining, full fine-tuning): a plain differentiable
    /// matmul instead of [`frozen_linear`]. The base tensors must then be `Var`s.
    pub train_base: bool,
}

impl LoraLinear {
    /// Reads `weight` (d_out, d_in) and `bias` (d_out) from `vb`; the library starts empty.
    pub fn new(vb: VarBuilder, cfg: LoraConfig, with_bias: bool) -> Result<Self> {
        let weight = vb.get((cfg.d_out, cfg.d_in), "weight")?;
        let bias = if with_bias { Some(vb.get(cfg.d_out, "bias")?) } else { None };
        let library = ExpertLibrary::new(cfg, weight.dtype(), weight.device());
        Ok(LoraLinear { weight, bias, library, train_base: false })
    }

    /// From explicit base tensors: weight (d_out, d_in), bias (d_out).
    pub fn from_base(weight: Tensor, bias: Option<Tensor>, rank: usize, bias_experts: bool) -> Result<Self> {
        let (d_out, d_in) = weight.dims2()?;
        let cfg = LoraConfig { bias_experts, ..LoraConfig::new(d_in, d_out, rank) };
        let library = ExpertLibrary::new(cfg, weight.dtype(), weight.device());
        Ok(LoraLinear { weight, bias, library, train_base: false })
    }

    /// The base weight (d_out, d_in) and bias.
    pub fn base(&self) -> (&Tensor, Option<&Tensor>) {
        (&self.weight, self.bias.as_ref())
    }

    pub fn config(&self) -> &LoraConfig {
        &self.library.cfg
    }

    /// x (B, T, d_in) or (B, d_in); c (B, D) → (B, T, d_out) or (B, d_out).
    ///
    /// With a frozen base on the CPU (f32, f64) the base product and the low-rank
    /// products are one fused op ([`super::mixture`]); otherwise (a trained base, other
    /// devices and dtypes) [`LoraLinear::forward_composed`]. Both give the same values.
    pub fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        self.forward_as(x, c, !self.train_base)
    }

    /// [`LoraLinear::forward`] from candle's tensor ops (the frozen base through
    /// [`frozen_linear`]): the reference the fused op is tested against.
    pub fn forward_composed(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        self.forward_as(x, c, false)
    }

    /// x·W0ᵀ + b0: trained (pretraining, full fine-tuning) or frozen (backward computes no
    /// gradient for W0 or b0, see `super::frozen`).
    fn base_linear(&self, x: &Tensor) -> Result<Tensor> {
        if self.train_base {
            super::frozen::trainable_linear(x, &self.weight, self.bias.as_ref())
        } else {
            frozen_linear(x, &self.weight, self.bias.as_ref())
        }
    }

    fn forward_as(&self, x: &Tensor, c: &Tensor, fuse: bool) -> Result<Tensor> {
        let cfg = &self.library.cfg;
        let (x3, squeeze) = match x.rank() {
            2 => (x.unsqueeze(1)?, true),
            3 => (x.clone(), false),
            n => return Err(shape_err("lora forward", format!("x must be (B, T, d_in) or (B, d_in), got rank {n}"))),
        };
        let (b, _, d_in) = x3.dims3()?;
        if d_in != cfg.d_in {
            return Err(shape_err("lora forward", format!("x has {d_in} features, layer expects {}", cfg.d_in)));
        }
        let experts = self.library.expert_tensors();
        let d = experts.len();
        if d == 0 {
            let y = self.base_linear(&x3)?;
            return Ok(if squeeze { y.squeeze(1)? } else { y });
        }
        let (cb, cd) = c.dims2()?;
        if cb != b || cd != d {
            return Err(shape_err("lora forward", format!("coefficients are ({cb}, {cd}), expected ({b}, {d})")));
        }
        let r = cfg.rank;
        let stack = |part: fn(&(Tensor, Tensor, Option<Tensor>)) -> &Tensor| -> Result<Tensor> {
            Ok(Tensor::stack(
                &experts.iter().map(|e| part(e).flatten_all()).collect::<candle_core::Result<Vec<_>>>()?,
                0,
            )?)
        };
        let a_mix = c.matmul(&stack(|e| &e.0)?)?; // (B, d_in·r)
        let b_mix = c.matmul(&stack(|e| &e.1)?)?; // (B, r·d_out)
        let scale = cfg.alpha / r as f64;
        let fused = fuse && {
            let mut ts = vec![&x3, c, &self.weight];
            ts.extend(self.bias.as_ref());
            super::mixture::fits(&ts)
        };
        let mut y = if fused {
            super::mixture::mixture_linear(&x3, &self.weight, self.bias.as_ref(), &a_mix, &b_mix, r, scale)?
        } else {
            let y = self.base_linear(&x3)?; // (B, T, d_out)
            let delta = x3.matmul(&a_mix.reshape((b, d_in, r))?)?.matmul(&b_mix.reshape((b, r, cfg.d_out))?)?;
            // At alpha = r (the paper's rank 16) the scale is 1: multiplying by it changes
            // no value, so the (B, T, d_out) pass and its node in the backward are skipped.
            if scale == 1.0 {
                (y + delta)?
            } else {
                (y + (delta * scale)?)?
            }
        };
        if cfg.bias_experts {
            let biases = experts
                .iter()
                .map(|e| e.2.clone().ok_or_else(|| shape_err("lora forward", "an expert lacks its bias")))
                .collect::<Result<Vec<_>>>()?;
            let bias_all = Tensor::stack(&biases, 0)?; // (D, d_out)
            y = y.broadcast_add(&c.matmul(&bias_all)?.unsqueeze(1)?)?; // + (B, 1, d_out)
        }
        Ok(if squeeze { y.squeeze(1)? } else { y })
    }
}
