//! The GMM action head's loss: negative log-likelihood of the demonstrated action under a
//! mixture of K diagonal Gaussians, and the inference action (mean of the likeliest mode).
//!
//! Raw head outputs: means (B, K, A) → tanh; scales (B, K, A) → std = softplus + 1e-4;
//! logits (B, K) → mixture weights by softmax.

use candle_core::{DType, Tensor, D};

use super::ops::{log_sum_exp_keepdim, softplus};
use super::{shape_err, Result};

/// The floor added to softplus(scale) (the release's `min_std`).
pub const MIN_STD: f64 = 1e-4;

/// Per-sample NLL (B): −log Σ_k π_k N(a | tanh(μ_k), diag(σ_k²)).
/// means, scales (B, K, A); logits (B, K); actions (B, A).
pub fn gmm_nll(means: &Tensor, scales: &Tensor, logits: &Tensor, actions: &Tensor) -> Result<Tensor> {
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
    let std = (softplus(scales)? + MIN_STD)?; // (B, K, A)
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
