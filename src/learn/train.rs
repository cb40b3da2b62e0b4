//! The optimisation step shared by every training stage: AdamW (decoupled weight
//! decay), a learning-rate schedule and gradient clipping by global norm
//! ([`super::schedule`]). A step whose gradient norm is not finite is skipped.
//!
//! The trainer also counts, between two [`Trainer::take_grad_stats`] calls (an epoch),
//! the gradient norms before clipping and how often clipping fired.
//!
//! A var may train only some of its elements ([`ElementMask`], PackNet): the other
//! elements' gradients are zeroed before clipping and their values put back after every
//! step (AdamW's decoupled weight decay would move them otherwise), bit for bit.

use candle_core::{Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use serde::{Deserialize, Serialize};

use super::schedule::{clip_grad_norm, Schedule};
use crate::results::GradStats;

/// Optimiser settings (METHOD.md §5 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub clip: f64,
    pub schedule: Schedule,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { lr: 1e-4, weight_decay: 0.1, beta1: 0.9, beta2: 0.999, clip: 100.0, schedule: Schedule::cosine() }
    }
}

/// Which elements of one var train: `trainable` (u8, the var's shape) 1 where the
/// element trains; the others keep the values the var had when the mask was made.
pub struct ElementMask {
    var: Var,
    trainable: Tensor,
    fixed: Tensor,
}

impl ElementMask {
    /// `trainable`: u8 of the var's shape, 1 = trains.
    pub fn new(var: Var, trainable: Tensor) -> candle_core::Result<Self> {
        if trainable.dims() != var.dims() {
            candle_core::bail!("element mask is {:?}, the var is {:?}", trainable.dims(), var.dims());
        }
        let fixed = var.as_tensor().detach().copy()?;
        Ok(ElementMask { trainable: trainable.to_dtype(candle_core::DType::U8)?, var, fixed })
    }

    pub fn var(&self) -> &Var {
        &self.var
    }

    /// Elements that train.
    pub fn count(&self) -> candle_core::Result<usize> {
        Ok(self.trainable.to_dtype(candle_core::DType::U32)?.sum_all()?.to_scalar::<u32>()? as usize)
    }
}

/// Every var of `vm`, sorted by name: `VarMap::all_vars` follows its hash map's random
/// order, which changes the summation order of the gradient norm (and so its last bits,
/// and the clipped steps' weights) from one process to the next.
pub fn vars_by_name(vm: &VarMap) -> Vec<Var> {
    let data = vm.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut named: Vec<(&String, &Var)> = data.iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    named.into_iter().map(|(_, v)| v.clone()).collect()
}

/// AdamW over a fixed set of vars with a schedule and clipping. The vars may come in
/// groups whose learning rate is the schedule's times the group's scale (one AdamW per
/// group; the clip's norm is over every group's gradients together).
pub struct Trainer {
    opts: Vec<(AdamW, f64)>,
    vars: Vec<Var>,
    masks: Vec<ElementMask>,
    cfg: OptimConfig,
    step: usize,
    total: usize,
    epoch: GradStats,
}

impl Trainer {
    pub fn new(vars: Vec<Var>, cfg: OptimConfig, total_steps: usize) -> candle_core::Result<Self> {
        Self::with_groups(vec![(vars, 1.0)], cfg, total_steps)
    }

    /// Groups of vars, each with its learning-rate scale (`(vars, 1.0)`: the schedule's rate).
    pub fn with_groups(
        groups: Vec<(Vec<Var>, f64)>,
        cfg: OptimConfig,
        total_steps: usize,
    ) -> candle_core::Result<Self> {
        let mut opts = Vec::new();
        let mut vars = Vec::new();
        for (group, scale) in groups {
            if !(scale.is_finite() && scale > 0.0) {
                candle_core::bail!("a learning-rate scale must be positive (got {scale})");
            }
            let params = ParamsAdamW {
                lr: cfg.schedule.lr_at(0, total_steps, cfg.lr) * scale,
                beta1: cfg.beta1,
                beta2: cfg.beta2,
                eps: 1e-8,
                weight_decay: cfg.weight_decay,
            };
            opts.push((AdamW::new(group.clone(), params)?, scale));
            vars.extend(group);
        }
        Ok(Trainer { opts, vars, masks: Vec::new(), cfg, step: 0, total: total_steps, epoch: GradStats::default() })
    }

    pub fn parameters(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    /// Trains only the masked elements of the masks' vars (each must be one of the trainer's).
    pub fn with_masks(mut self, masks: Vec<ElementMask>) -> candle_core::Result<Self> {
        if let Some(m) = masks.iter().find(|m| !self.vars.iter().any(|v| v.as_tensor().id() == m.var.as_tensor().id()))
        {
            candle_core::bail!("an element mask's var ({:?}) is not one the trainer steps", m.var.dims());
        }
        self.masks = masks;
        Ok(self)
    }

    /// Backward, clip, step. Returns the gradient norm before clipping.
    pub fn step(&mut self, loss: &Tensor) -> candle_core::Result<f64> {
        let mut grads = loss.backward()?;
        for m in &self.masks {
            if let Some(g) = grads.remove(m.var.as_tensor()) {
                grads.insert(m.var.as_tensor(), m.trainable.where_cond(&g, &g.zeros_like()?)?);
            }
        }
        let norm = clip_grad_norm(&mut grads, &self.vars, self.cfg.clip)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let lr = self.cfg.schedule.lr_at(self.step, self.total, self.cfg.lr);
        let e = &mut self.epoch;
        e.steps += 1;
        if norm.is_finite() {
            for (opt, scale) in &mut self.opts {
                opt.set_learning_rate(lr * *scale);
                opt.step(&grads)?;
            }
            for m in &self.masks {
                m.var.set(&m.trainable.where_cond(m.var.as_tensor(), &m.fixed)?)?;
            }
            let n = (e.steps - e.skipped) as f64;
            e.mean += (norm - e.mean) / n;
            e.max = e.max.max(norm);
            e.clipped += usize::from(norm > self.cfg.clip);
        } else {
            e.skipped += 1;
        }
        self.step += 1;
        Ok(norm)
    }

    /// The gradient statistics since the last call (an epoch), and a fresh count.
    pub fn take_grad_stats(&mut self) -> GradStats {
        std::mem::take(&mut self.epoch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The trainer's vars (and so the gradient norm's summation order) follow the names,
    /// whatever order the var map was filled in.
    #[test]
    fn vars_by_name_ignore_insertion_order() {
        let names =
            ["temporal.pos", "head.l1.weight", "vision.agentview_rgb.weight", "fusion.l2.bias", "text.proj.weight"];
        let mut sorted = names.to_vec();
        sorted.sort();
        // each var holds its name's rank in the sorted list
        let rank = |n: &str| sorted.iter().position(|m| *m == n).expect("name") as f32;
        let order = |names: &[&str]| -> Vec<f32> {
            let vm = VarMap::new();
            let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
            for n in names {
                vb.get_with_hints(1, n, candle_nn::Init::Const(rank(n).into())).expect("var");
            }
            vars_by_name(&vm).iter().map(|v| v.as_tensor().to_vec1::<f32>().expect("values")[0]).collect()
        };
        let want: Vec<f32> = (0..names.len()).map(|i| i as f32).collect();
        let mut reversed = names.to_vec();
        reversed.reverse();
        assert_eq!(order(&names), want);
        assert_eq!(order(&reversed), want);
    }

    #[test]
    fn grad_stats_count_norms_and_clipping() {
        let v = Var::from_tensor(&Tensor::new(&[0f32], &Device::Cpu).expect("t")).expect("v");
        let cfg = OptimConfig { clip: 5.0, weight_decay: 0.0, ..Default::default() };
        let mut tr = Trainer::new(vec![v.clone()], cfg, 10).expect("trainer");
        // loss = g·v: gradient norm |g|
        for g in [3.0f64, 10.0, -8.0] {
            let n = tr.step(&(v.as_tensor() * g).expect("loss").sum_all().expect("sum")).expect("step");
            assert!((n - g.abs()).abs() < 1e-6);
        }
        let s = tr.take_grad_stats();
        assert_eq!((s.steps, s.clipped, s.skipped), (3, 2, 0));
        assert!((s.mean - 7.0).abs() < 1e-6 && (s.max - 10.0).abs() < 1e-6, "{s:?}");
        assert_eq!(s.summary(), "grad norm mean 7.000 max 10.000, clipped 2/3 steps");
        assert_eq!(tr.take_grad_stats(), GradStats::default());
        tr.step(&(v.as_tensor() * f64::NAN).expect("loss").sum_all().expect("sum")).expect("step");
        assert_eq!(tr.take_grad_stats().skipped, 1);
    }

    #[test]
    fn element_masks_keep_the_other_elements_bit_for_bit() {
        let w = Var::from_tensor(&Tensor::new(&[[1f32, -2.0], [3.0, -0.0]], &Device::Cpu).expect("t")).expect("v");
        let before: Vec<u32> =
            w.as_tensor().flatten_all().expect("f").to_vec1::<f32>().expect("v").iter().map(|x| x.to_bits()).collect();
        let m = Tensor::new(&[[1u8, 0], [0, 0]], &Device::Cpu).expect("m");
        let mask = ElementMask::new(w.clone(), m).expect("mask");
        assert_eq!(mask.count().expect("count"), 1);
        // weight decay 0.1 and a loss on every element: only element 0 may move
        let cfg = OptimConfig { lr: 0.1, ..Default::default() };
        let mut tr = Trainer::new(vec![w.clone()], cfg, 5).expect("trainer").with_masks(vec![mask]).expect("masks");
        for _ in 0..5 {
            // the clipped norm counts the trained element only: |d/dw0| = 1
            let n = tr.step(&w.as_tensor().sum_all().expect("sum")).expect("step");
            assert!((n - 1.0).abs() < 1e-6, "{n}");
        }
        let after: Vec<u32> =
            w.as_tensor().flatten_all().expect("f").to_vec1::<f32>().expect("v").iter().map(|x| x.to_bits()).collect();
        assert_ne!(after[0], before[0]);
        assert_eq!(after[1..], before[1..]);
        let other = Var::from_tensor(&Tensor::new(&[0f32], &Device::Cpu).expect("t")).expect("v");
        let stray = ElementMask::new(other, Tensor::new(&[1u8], &Device::Cpu).expect("m")).expect("mask");
        let tr = Trainer::new(vec![w], OptimConfig::default(), 1).expect("trainer");
        assert!(tr.with_masks(vec![stray]).is_err(), "a mask on a var the trainer does not step");
    }

    #[test]
    fn groups_step_at_their_scaled_rates() {
        let var = |x: f32| Var::from_tensor(&Tensor::new(&[x], &Device::Cpu).expect("t")).expect("v");
        let (a, b) = (var(1.0), var(1.0));
        let cfg = OptimConfig { lr: 0.1, weight_decay: 0.0, ..Default::default() };
        let mut tr = Trainer::with_groups(vec![(vec![a.clone()], 1.0), (vec![b.clone()], 0.1)], cfg.clone(), 10)
            .expect("trainer");
        assert_eq!(tr.parameters(), 2);
        tr.step(&(a.as_tensor() + b.as_tensor()).expect("loss").sum_all().expect("sum")).expect("step");
        // Adam's first step (cosine, at its start) moves every element by lr
        let moved = |v: &Var| 1.0 - v.as_tensor().to_vec1::<f32>().expect("v")[0];
        assert!((moved(&a) - 0.1).abs() < 1e-5, "{}", moved(&a));
        assert!((moved(&b) - 0.01).abs() < 1e-5, "{}", moved(&b));
        assert!(Trainer::with_groups(vec![(vec![a], 0.0)], cfg, 1).is_err(), "a zero scale is refused");
    }
}
