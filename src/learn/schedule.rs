//! Learning-rate schedules and gradient-norm clipping (METHOD.md §5 step 2).
//!
//! `lr_at(step, total, base_lr)` is the rate for optimiser step `step` (0-based) of a run
//! of `total` steps, the value PyTorch's scheduler holds after `step` calls of
//! `scheduler.step()`:
//! - [`Schedule::Cosine`] (the paper): `CosineAnnealingLR(T_max = total, eta_min)`,
//!   lr = min + (base − min)·(1 + cos(π·step/total))/2.
//! - [`Schedule::OneCycle`] (the release): `OneCycleLR(max_lr = base_lr, total_steps =
//!   total)` with PyTorch's defaults (pct_start 0.3, cosine annealing in both phases,
//!   div_factor 25, final_div_factor 1e4, two phases): from base/25 up to base over the
//!   first 30% of the steps, then down to base/25/1e4. PyTorch's warm-up is a cosine
//!   ramp, not a linear one. With `cycle_momentum` (PyTorch's default) it also moves
//!   Adam's β1 inversely, 0.95 → 0.85 → 0.95: [`Schedule::beta1_at`].
//!
//! Steps past `total` keep the last value (PyTorch raises for one-cycle, and restarts the
//! cosine).

use candle_core::backprop::GradStore;
use candle_core::{DType, Var};
use serde::{Deserialize, Serialize};

use super::Result;

/// A learning-rate schedule (file-facing: part of a run's configuration).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Schedule {
    Cosine {
        min_lr: f64,
    },
    OneCycle {
        pct_start: f64,
        div_factor: f64,
        final_div_factor: f64,
        /// (base, max) of β1 when momentum is cycled, `None` to leave β1 alone.
        cycle_momentum: Option<(f64, f64)>,
    },
}

/// PyTorch's `_annealing_cos`: from `start` (pct 0) to `end` (pct 1).
fn anneal_cos(start: f64, end: f64, pct: f64) -> f64 {
    end + (start - end) / 2.0 * ((std::f64::consts::PI * pct).cos() + 1.0)
}

impl Schedule {
    /// The paper's: cosine annealing to 0.
    pub fn cosine() -> Self {
        Schedule::Cosine { min_lr: 0.0 }
    }

    /// The release's: PyTorch `OneCycleLR` with its defaults.
    pub fn one_cycle() -> Self {
        Schedule::OneCycle {
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 1e4,
            cycle_momentum: Some((0.85, 0.95)),
        }
    }

    /// One-cycle phases: (fraction of the way through the phase, phase index 0 or 1).
    fn one_cycle_phase(pct_start: f64, step: usize, total: usize) -> (f64, usize) {
        let step = step.min(total) as f64;
        let end1 = pct_start * total as f64 - 1.0;
        let end2 = total as f64 - 1.0;
        let frac = |s: f64, e: f64| if e == s { 1.0 } else { (step - s) / (e - s) };
        if step <= end1 {
            (frac(0.0, end1), 0)
        } else {
            (frac(end1, end2), 1)
        }
    }

    pub fn lr_at(&self, step: usize, total: usize, base_lr: f64) -> f64 {
        match *self {
            Schedule::Cosine { min_lr } => {
                if total == 0 {
                    return base_lr;
                }
                let t = step.min(total) as f64 / total as f64;
                min_lr + (base_lr - min_lr) * (1.0 + (std::f64::consts::PI * t).cos()) / 2.0
            }
            Schedule::OneCycle { pct_start, div_factor, final_div_factor, .. } => {
                let initial = base_lr / div_factor;
                let min = initial / final_div_factor;
                match Self::one_cycle_phase(pct_start, step, total) {
                    (pct, 0) => anneal_cos(initial, base_lr, pct),
                    (pct, _) => anneal_cos(base_lr, min, pct),
                }
            }
        }
    }

    /// Adam's β1 for `step`, where the schedule cycles it; `None` keeps the optimiser's.
    pub fn beta1_at(&self, step: usize, total: usize) -> Option<f64> {
        match *self {
            Schedule::Cosine { .. } => None,
            Schedule::OneCycle { pct_start, cycle_momentum, .. } => {
                let (base, max) = cycle_momentum?;
                Some(match Self::one_cycle_phase(pct_start, step, total) {
                    (pct, 0) => anneal_cos(max, base, pct),
                    (pct, _) => anneal_cos(base, max, pct),
                })
            }
        }
    }
}

/// Scales the gradients of `vars` in place so their global L2 norm is at most `max_norm`
/// (`torch.nn.utils.clip_grad_norm_`: factor max_norm / (norm + 1e-6) when below 1).
/// Returns the norm before clipping. A non-finite norm leaves the gradients unchanged
/// (the caller should skip the step).
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if norm.is_finite() && coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * coef)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + b.abs())
    }

    #[test]
    fn cosine_hand_values() {
        let s = Schedule::cosine();
        assert!(close(s.lr_at(0, 100, 1e-4), 1e-4));
        assert!(close(s.lr_at(50, 100, 1e-4), 0.5e-4));
        assert!(close(s.lr_at(25, 100, 1.0), (1.0 + std::f64::consts::FRAC_1_SQRT_2) / 2.0));
        assert!(close(s.lr_at(100, 100, 1e-4), 0.0));
        assert!(close(s.lr_at(150, 100, 1e-4), 0.0));
        let s = Schedule::Cosine { min_lr: 1e-5 };
        assert!(close(s.lr_at(50, 100, 1e-4), 5.5e-5));
    }

    #[test]
    fn one_cycle_matches_pytorch_defaults() {
        // Values of torch.optim.lr_scheduler.OneCycleLR(max_lr=1.0, total_steps=10),
        // computed from its definition: phase 1 ends at step 0.3·10 − 1 = 2, phase 2 at 9.
        let s = Schedule::one_cycle();
        let lr = |i| s.lr_at(i, 10, 1.0);
        assert!(close(lr(0), 0.04));
        // step 1: halfway up, cos(π/2) = 0 → 1 + (0.04 − 1)/2
        assert!(close(lr(1), 0.52));
        assert!(close(lr(2), 1.0));
        // step 9: the end, 0.04 / 1e4
        assert!(close(lr(9), 4e-6));
        // step 5: (5 − 2)/7 of the way down
        let pct = 3.0 / 7.0;
        let want = 4e-6 + (1.0 - 4e-6) / 2.0 * ((std::f64::consts::PI * pct).cos() + 1.0);
        assert!(close(lr(5), want));
        // β1 goes the other way: 0.95 at the start, 0.85 at the peak, back to 0.95
        assert!(close(s.beta1_at(0, 10).expect("b"), 0.95));
        assert!(close(s.beta1_at(2, 10).expect("b"), 0.85));
        assert!(close(s.beta1_at(9, 10).expect("b"), 0.95));
        assert_eq!(Schedule::cosine().beta1_at(3, 10), None);
        // warm-up fraction: the peak is at step 0.3·total − 1
        let s1000: Vec<f64> = (0..1000).map(|i| s.lr_at(i, 1000, 1e-4)).collect();
        let peak = s1000.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i);
        assert_eq!(peak, Some(299));
    }

    #[test]
    fn schedules_are_configuration() {
        let json = serde_json::to_string(&Schedule::one_cycle()).expect("json");
        assert_eq!(serde_json::from_str::<Schedule>(&json).expect("parse"), Schedule::one_cycle());
        let c: Schedule = serde_json::from_str(r#"{"kind":"cosine","min_lr":0.0}"#).expect("parse");
        assert_eq!(c, Schedule::cosine());
    }

    #[test]
    fn clip_scales_to_the_max_norm() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).expect("t")).expect("v");
        let b = Var::from_tensor(&Tensor::new(&[3f32], &dev).expect("t")).expect("v");
        // loss = 3·a0 + 0·a1 + 4·b → grads (3, 0), (4): norm 5
        let wa = Tensor::new(&[3f32, 0.0], &dev).expect("t");
        let loss = ((a.as_tensor() * wa).expect("m").sum_all().expect("s")
            + (b.as_tensor() * 4.0).expect("m").sum_all().expect("s"))
        .expect("a");
        let vars = [a.clone(), b.clone()];
        let mut g = loss.backward().expect("backward");
        let n = clip_grad_norm(&mut g, &vars, 100.0).expect("clip");
        assert!((n - 5.0).abs() < 1e-6);
        assert_eq!(g.get(b.as_tensor()).expect("b").to_vec1::<f32>().expect("v"), [4.0]);
        let n = clip_grad_norm(&mut g, &vars, 1.0).expect("clip");
        assert!((n - 5.0).abs() < 1e-6);
        let ga = g.get(a.as_tensor()).expect("a").to_vec1::<f32>().expect("v");
        let gb = g.get(b.as_tensor()).expect("b").to_vec1::<f32>().expect("v");
        assert!((ga[0] - 0.6).abs() < 1e-6 && ga[1] == 0.0 && (gb[0] - 0.8).abs() < 1e-6, "{ga:?} {gb:?}");
        let n = clip_grad_norm(&mut g, &vars, 1.0).expect("clip");
        assert!((n - 1.0).abs() < 1e-5);
    }
}
