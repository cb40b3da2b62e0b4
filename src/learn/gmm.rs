//! The GMM action head's loss: negative log-likelihood of the demonstrated action under a
//! mixture of K diagonal Gaussians, and the inference action (mean of the likeliest mode);
//! `GmmOut`, the policy head's parameters of every step of a window, with both.
//!
//! Raw head outputs: means (B, K, A) → tanh; scales (B, K, A) → std = softplus + min_std
//! (the policy's `min_std`, 1e-4 by default); logits (B, K) → mixture weights by softmax.
//!
//! The inference action is one of [`ActionChoice`]. With [`GripperHead::Logit`] the
//! mixture covers the arm's dimensions only and the gripper is a Bernoulli logit beside it.

use candle_core::{DType, Tensor, D};
use serde::{Deserialize, Serialize};

use super::{shape_err, Result};
use crate::ops::{log_sum_exp_keepdim, softplus};
use crate::rng::SplitMix64;

/// The release's floor added to softplus(scale): what a checkpoint that records no
/// `min_std` was trained with.
pub const RELEASE_MIN_STD: f64 = 1e-4;

/// The floor new policies get (`--min-std`). With the release's 1e-4 the loss is won by
/// near-delta modes on the gripper and rotation dimensions (log-density up to 9 nats per
/// dimension); the mixture weights then stay flat, the likeliest mode is a catch-all, and
/// its mean ignores the inputs: on LIBERO-Object task 0 (SeqFT-full, 60 epochs, lr 1e-3,
/// 10 demos) held-out open-loop R² of x/y/z is −0.21/−0.74/−0.37 with 1e-4 and
/// 0.83/0.91/0.80 with 0.05 (tools/sim/README.md, "Learning").
pub const DEFAULT_MIN_STD: f64 = 0.05;

/// How the policy's head gives the gripper, the last action dimension (LIBERO: −1 open,
/// +1 close).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum GripperHead {
    /// The mixture's last dimension, like the arm's (METHOD.md §2).
    #[default]
    Gmm,
    /// One logit per step beside a mixture over the arm's dimensions, trained with
    /// binary cross-entropy on the command's sign; the policy closes where it is > 0.
    Logit,
}

impl GripperHead {
    pub fn is_gmm(&self) -> bool {
        *self == GripperHead::Gmm
    }

    /// The mixture's dimensions for an action of `action_dim`.
    pub fn mixture_dims(self, action_dim: usize) -> usize {
        match self {
            GripperHead::Gmm => action_dim,
            GripperHead::Logit => action_dim - 1,
        }
    }

    /// The head's outputs beside the mixture's.
    pub fn extra_outputs(self) -> usize {
        match self {
            GripperHead::Gmm => 0,
            GripperHead::Logit => 1,
        }
    }
}

/// Per-sample binary cross-entropy (B) of gripper logits (B) against commands (B): the
/// target is the command's sign (> 0: close), −log σ(y·l) = softplus(−y·l), y = ±1.
pub fn gripper_bce(logits: &Tensor, commands: &Tensor) -> Result<Tensor> {
    if logits.dims() != commands.dims() {
        return Err(shape_err("gripper_bce", format!("logits {:?}, commands {:?}", logits.dims(), commands.dims())));
    }
    let y = plus_minus(commands, logits.dtype())?;
    Ok(softplus(&(logits * y)?.neg()?)?)
}

/// +1 where `x` > 0, else −1 (the gripper command of a sign), as `dtype`.
fn plus_minus(x: &Tensor, dtype: DType) -> Result<Tensor> {
    Ok(x.gt(0.0)?.to_dtype(dtype)?.affine(2.0, -1.0)?)
}

/// How the action is read from the mixture at inference. The gripper is the last
/// action dimension; LIBERO's gripper command is −1 (open) or +1 (close).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ActionChoice {
    /// tanh of the mean of the mode with the largest logit (the paper's inference).
    #[default]
    Mode,
    /// A mode drawn by the mixture weights (seeded), its mean: the release's sampling
    /// with its low-noise evaluation (std 1e-4, so the draw is the mode's mean).
    Sample,
    /// The gripper by the sign that holds most of the mixture's probability mass,
    /// Σ_k π_k P_k(sign), at exactly ±1; the arm from the mode that contributes most of
    /// that sign's mass (argmax_k π_k P_k(sign)).
    GripperSign,
}

impl ActionChoice {
    pub fn name(self) -> &'static str {
        match self {
            ActionChoice::Mode => "mode",
            ActionChoice::Sample => "sample",
            ActionChoice::GripperSign => "gripper-sign",
        }
    }
}

impl std::str::FromStr for ActionChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "mode" => Ok(ActionChoice::Mode),
            "sample" => Ok(ActionChoice::Sample),
            "gripper-sign" | "gripper_sign" => Ok(ActionChoice::GripperSign),
            other => Err(format!("action `{other}`: expected mode, sample or gripper-sign")),
        }
    }
}

/// Per-sample NLL (B): −log Σ_k π_k N(a | tanh(μ_k), diag(σ_k²)), σ = softplus + `min_std`.
/// means, scales (B, K, A); logits (B, K); actions (B, A).
pub fn gmm_nll(means: &Tensor, scales: &Tensor, logits: &Tensor, actions: &Tensor, min_std: f64) -> Result<Tensor> {
    let (b, k, a) = means.dims3()?;
    if scales.dims() != [b, k, a] || logits.dims() != [b, k] || actions.dims() != [b, a] {
        return Err(shape_err(
            "gmm_nll",
            format!(
                "means {:?}, scales {:?}, logits {:?}, actions {:?} do not fit (B, K, A), (B, K, A), (B, K), (B, A)",
                means.dims(),
                scales.dims(),
                logits.dims(),
                actions.dims()
            ),
        ));
    }
    let mu = means.tanh()?; // (B, K, A)
    let std = (softplus(scales)? + min_std)?; // (B, K, A)
    let z = actions.unsqueeze(1)?.broadcast_sub(&mu)?.div(&std)?; // (B, K, A)
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let log_comp = ((z.sqr()? * -0.5)? - std.log()?)?.affine(1.0, -half_log_2pi)?.sum(D::Minus1)?; // (B, K)
    let log_mix = logits.broadcast_sub(&log_sum_exp_keepdim(logits, 1)?)?; // (B, K)
    let total = log_sum_exp_keepdim(&(log_mix + log_comp)?, 1)?.squeeze(1)?; // (B)
    Ok(total.neg()?)
}

/// The inference action (B, A): tanh of the mean of the mode with the largest logit.
pub fn mode_mean(means: &Tensor, logits: &Tensor) -> Result<Tensor> {
    let (b, _k, a) = means.dims3()?;
    let best = logits.argmax_keepdim(D::Minus1)?.to_dtype(DType::U32)?; // (B, 1)
    let idx = best.unsqueeze(2)?.broadcast_as((b, 1, a))?.contiguous()?; // (B, 1, A)
    Ok(means.contiguous()?.gather(&idx, 1)?.squeeze(1)?.tanh()?)
}

/// Standard normal CDF Φ(x) (erfc by Numerical Recipes' Chebyshev fit, |error| < 1.2e-7).
fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }
}

/// The inference action (B, A) by `choice`; `rng` draws the modes of
/// [`ActionChoice::Sample`] (required for it). means, scales (B, K, A), logits (B, K).
pub fn choose_action(
    means: &Tensor,
    scales: &Tensor,
    logits: &Tensor,
    min_std: f64,
    choice: ActionChoice,
    rng: Option<&mut SplitMix64>,
) -> Result<Tensor> {
    if choice == ActionChoice::Mode {
        return mode_mean(means, logits);
    }
    let (b, k, a) = means.dims3()?;
    if scales.dims() != [b, k, a] || logits.dims() != [b, k] || a == 0 || k == 0 {
        return Err(shape_err(
            "choose_action",
            format!("means {:?}, scales {:?}, logits {:?}", means.dims(), scales.dims(), logits.dims()),
        ));
    }
    let to64 = |t: &Tensor| t.to_dtype(DType::F64);
    let mu: Vec<Vec<Vec<f64>>> = to64(&means.tanh()?)?.to_vec3()?;
    let sd: Vec<Vec<Vec<f64>>> = to64(&(softplus(scales)? + min_std)?)?.to_vec3()?;
    let lg: Vec<Vec<f64>> = to64(logits)?.to_vec2()?;
    let mut rng = rng;
    let mut out = Vec::with_capacity(b * a);
    for i in 0..b {
        let top = lg[i].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = lg[i].iter().map(|l| (l - top).exp()).collect();
        let total: f64 = w.iter().sum();
        let pi: Vec<f64> = w.iter().map(|x| x / total).collect();
        match choice {
            ActionChoice::Mode => unreachable!("handled above"),
            ActionChoice::Sample => {
                let r = rng.as_deref_mut().ok_or_else(|| shape_err("choose_action", "sampling needs a generator"))?;
                let u = r.uniform();
                let mut acc = 0.0;
                let j = pi.iter().position(|p| {
                    acc += p;
                    u < acc
                });
                out.extend(&mu[i][j.unwrap_or(k - 1)]);
            }
            ActionChoice::GripperSign => {
                let g = a - 1;
                // P_k(gripper > 0) of every mode, and the mixture's mass on the positive side
                let pos: Vec<f64> = (0..k).map(|j| normal_cdf(mu[i][j][g] / sd[i][j][g])).collect();
                let mass: f64 = pi.iter().zip(&pos).map(|(p, q)| p * q).sum();
                let positive = mass >= 0.5;
                let side = |j: usize| pi[j] * if positive { pos[j] } else { 1.0 - pos[j] };
                let best = (0..k).max_by(|&x, &y| side(x).total_cmp(&side(y))).unwrap_or(0);
                out.extend(&mu[i][best][..g]);
                out.push(if positive { 1.0 } else { -1.0 });
            }
        }
    }
    Ok(Tensor::from_vec(out, (b, a), means.device())?.to_dtype(means.dtype())?)
}

/// The head's parameters of every step: the mixture's means and scales (B, T, K, A),
/// its logits (B, T, K); with [`GripperHead::Logit`] the gripper logits (B, T) and a
/// mixture over the arm's A = action_dim − 1 dimensions.
pub struct GmmOut {
    pub means: Tensor,
    pub scales: Tensor,
    pub logits: Tensor,
    /// The policy's std floor.
    pub min_std: f64,
    /// The gripper logits (B, T) of [`GripperHead::Logit`]; None: the mixture's last dimension.
    pub gripper: Option<Tensor>,
}

impl GmmOut {
    /// NLL of every step's action (B, T, action_dim) → (B·T), and the mask (B, T)
    /// flattened alike: the mixture's, plus the gripper's cross-entropy with a logit.
    fn step_nll(&self, actions: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, t, k, a) = self.means.dims4()?;
        let arm = match self.gripper {
            Some(_) => actions.narrow(D::Minus1, 0, a)?,
            None => actions.clone(),
        };
        let mut per = gmm_nll(
            &self.means.reshape((b * t, k, a))?,
            &self.scales.reshape((b * t, k, a))?,
            &self.logits.reshape((b * t, k))?,
            &arm.reshape((b * t, a))?,
            self.min_std,
        )?;
        if let Some(g) = &self.gripper {
            let cmd = actions.narrow(D::Minus1, a, 1)?.reshape(b * t)?;
            per = (per + gripper_bce(&g.reshape(b * t)?, &cmd)?)?;
        }
        Ok((per, mask.reshape(b * t)?))
    }

    /// Masked mean NLL of the actions (B, T, A) over valid steps (mask (B, T)).
    pub fn nll(&self, actions: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (per, m) = self.step_nll(actions, mask)?;
        let n = m.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok(((per * &m)?.sum_all()? / n.max(1.0))?)
    }

    /// NLL summed over valid steps and the number of valid steps: for held-out evaluation.
    pub fn nll_sum(&self, actions: &Tensor, mask: &Tensor) -> Result<(f64, f64)> {
        let (per, m) = self.step_nll(actions, mask)?;
        Ok(((per * &m)?.sum_all()?.to_scalar::<f32>()? as f64, m.sum_all()?.to_scalar::<f32>()? as f64))
    }

    /// The action of step `t` of every sample, (B, A), read by `choice` (`rng` draws
    /// the modes of [`ActionChoice::Sample`]).
    ///
    /// With a gripper logit the arm is read from the mixture (`gripper-sign`: its
    /// likeliest mode) and the gripper closes where the logit is > 0.
    pub fn action(&self, t: usize, choice: ActionChoice, rng: Option<&mut SplitMix64>) -> Result<Tensor> {
        let step = |x: &Tensor| x.narrow(1, t, 1)?.squeeze(1);
        let (means, scales, logits) = (step(&self.means)?, step(&self.scales)?, step(&self.logits)?);
        let Some(g) = &self.gripper else {
            return choose_action(&means, &scales, &logits, self.min_std, choice, rng);
        };
        let choice = if choice == ActionChoice::GripperSign { ActionChoice::Mode } else { choice };
        let arm = choose_action(&means, &scales, &logits, self.min_std, choice, rng)?; // (B, A)
        let close = plus_minus(&g.narrow(1, t, 1)?, arm.dtype())?; // (B, 1)
        Ok(Tensor::cat(&[&arm, &close], 1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t3(v: Vec<f64>, s: (usize, usize, usize)) -> Tensor {
        Tensor::from_vec(v, s, &Device::Cpu).expect("tensor")
    }

    /// With a gripper logit the action is the arm mixture's likeliest mode and the
    /// logit's sign, for every read-out rule.
    #[test]
    fn a_gripper_logit_decides_the_gripper() {
        let dev = Device::Cpu;
        // B = 2 samples, T = 1 step, K = 2 modes over one arm dimension
        let out = GmmOut {
            means: Tensor::new(&[[[[0.4f64], [-0.6]]], [[[0.2], [0.9]]]], &dev).expect("means"),
            scales: Tensor::zeros((2, 1, 2, 1), DType::F64, &dev).expect("scales"),
            logits: Tensor::new(&[[[2.0f64, 0.0]], [[0.0, 3.0]]], &dev).expect("logits"),
            min_std: 0.05,
            gripper: Some(Tensor::new(&[[0.3f64], [-0.1]], &dev).expect("gripper")),
        };
        let want = vec![vec![0.4f64.tanh(), 1.0], vec![0.9f64.tanh(), -1.0]];
        for choice in [ActionChoice::Mode, ActionChoice::GripperSign] {
            let got: Vec<Vec<f64>> = out.action(0, choice, None).and_then(|a| Ok(a.to_vec2()?)).expect("action");
            assert_eq!(got, want, "{}", choice.name());
        }
        let mut rng = SplitMix64::new(1);
        let sampled: Vec<Vec<f64>> =
            out.action(0, ActionChoice::Sample, Some(&mut rng)).and_then(|a| Ok(a.to_vec2()?)).expect("sample");
        assert_eq!((sampled[0][1], sampled[1][1]), (1.0, -1.0));
    }

    #[test]
    fn normal_cdf_values() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.0) - 0.841_344_746).abs() < 1e-6);
        assert!((normal_cdf(-1.959_964) - 0.025).abs() < 1e-6);
    }

    /// Two modes, action (arm, gripper): mode 0 likeliest (weight 0.4 + ...) says close
    /// with a wide std, modes 1 and 2 say open: the mass is on open.
    #[test]
    fn gripper_sign_follows_the_probability_mass() {
        let atanh = |x: f64| 0.5 * ((1.0 + x) / (1.0 - x)).ln();
        let means = t3(vec![atanh(0.5), atanh(0.9), atanh(-0.2), atanh(-0.8), atanh(-0.3), atanh(-0.7)], (1, 3, 2));
        // std: softplus(s) + min; large s ≈ s
        let scales = t3(vec![-20.0, 5.0, -20.0, -20.0, -20.0, -20.0], (1, 3, 2));
        let logits = Tensor::from_vec(vec![0.4f64.ln(), 0.35f64.ln(), 0.25f64.ln()], (1, 3), &Device::Cpu).expect("l");
        let mode: Vec<f64> = mode_mean(&means, &logits).and_then(|t| Ok(t.to_vec2()?)).expect("mode")[0].clone();
        assert!((mode[0] - 0.5).abs() < 1e-9 && (mode[1] - 0.9).abs() < 1e-9);
        let gs: Vec<f64> = choose_action(&means, &scales, &logits, 1e-4, ActionChoice::GripperSign, None)
            .and_then(|t| Ok(t.to_vec2()?))
            .expect("gripper sign")[0]
            .clone();
        // P(open) = 0.4·(1 − Φ(0.9/5)) + 0.35 + 0.25 > 0.5; the arm from mode 1 (0.35 of it)
        assert_eq!(gs[1], -1.0);
        assert!((gs[0] + 0.2).abs() < 1e-9, "{gs:?}");
    }

    #[test]
    fn sampling_draws_modes_by_weight_and_is_seeded() {
        let means = t3(vec![0.0, 1.0, -1.0], (1, 3, 1));
        let scales = t3(vec![0.0; 3], (1, 3, 1));
        let logits = Tensor::from_vec(vec![0.7f64.ln(), 0.2f64.ln(), 0.1f64.ln()], (1, 3), &Device::Cpu).expect("l");
        let draw = |seed| {
            let mut rng = SplitMix64::new(seed);
            (0..2000)
                .map(|_| {
                    choose_action(&means, &scales, &logits, 1e-4, ActionChoice::Sample, Some(&mut rng))
                        .and_then(|t| Ok(t.flatten_all()?.to_vec1::<f64>()?[0]))
                        .expect("sample")
                })
                .collect::<Vec<f64>>()
        };
        let a = draw(5);
        assert_eq!(a, draw(5));
        let share = |v: f64| a.iter().filter(|&&x| (x - v.tanh()).abs() < 1e-9).count() as f64 / a.len() as f64;
        assert!((share(0.0) - 0.7).abs() < 0.04 && (share(1.0) - 0.2).abs() < 0.03 && (share(-1.0) - 0.1).abs() < 0.03);
        assert!(choose_action(&means, &scales, &logits, 1e-4, ActionChoice::Sample, None).is_err());
    }
}
