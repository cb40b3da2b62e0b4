//! The optimisation step shared by every training stage: AdamW (decoupled weight
//! decay), a learning-rate schedule and gradient clipping by global norm
//! ([`super::schedule`]). A step whose gradient norm is not finite is skipped.

use candle_core::{Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use serde::{Deserialize, Serialize};

use super::schedule::{clip_grad_norm, Schedule};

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

/// AdamW over a fixed set of vars with a schedule and clipping.
pub struct Trainer {
    opt: AdamW,
    vars: Vec<Var>,
    cfg: OptimConfig,
    step: usize,
    total: usize,
}

impl Trainer {
    pub fn new(vars: Vec<Var>, cfg: OptimConfig, total_steps: usize) -> candle_core::Result<Self> {
        let params = ParamsAdamW {
            lr: cfg.schedule.lr_at(0, total_steps, cfg.lr),
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: 1e-8,
            weight_decay: cfg.weight_decay,
        };
        let opt = AdamW::new(vars.clone(), params)?;
        Ok(Trainer { opt, vars, cfg, step: 0, total: total_steps })
    }

    pub fn parameters(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    /// Backward, clip, step. Returns the gradient norm before clipping.
    pub fn step(&mut self, loss: &Tensor) -> candle_core::Result<f64> {
        let mut grads = loss.backward()?;
        let norm = clip_grad_norm(&mut grads, &self.vars, self.cfg.clip)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        self.opt.set_learning_rate(self.cfg.schedule.lr_at(self.step, self.total, self.cfg.lr));
        if norm.is_finite() {
            self.opt.step(&grads)?;
        }
        self.step += 1;
        Ok(norm)
    }
}
