//! Differentiable forms of the normalisation and activation functions, written with
//! tensor ops that have a backward pass in candle 0.11 (the fused
//! `candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}` have none). A foundation:
//! the learner and the CLIP towers (when trained) both use them; errors are candle's.

use candle_core::{Result, Tensor, D};

/// Layer norm over the last dimension: (x − mean) / sqrt(var + eps) · gamma + beta, with
/// the biased variance (PyTorch's). x (..., C), gamma (C), beta (C).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?; // (..., 1)
    let xc = x.broadcast_sub(&mean)?; // (..., C)
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?; // (..., 1)
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    xn.broadcast_mul(gamma)?.broadcast_add(beta)
}

/// Softmax over the last dimension. The row maximum is subtracted first; it is detached,
/// which leaves the gradient unchanged (softmax is invariant to a per-row shift).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach(); // (..., 1)
    let e = x.broadcast_sub(&max)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// log Σ exp(x) over `dim`, kept as a size-1 dimension; stable (detached max subtracted).
pub fn log_sum_exp_keepdim(x: &Tensor, dim: usize) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    let s = x.broadcast_sub(&max)?.exp()?.sum_keepdim(dim)?.log()?;
    s.broadcast_add(&max)
}

/// GELU, tanh approximation: 0.5·x·(1 + tanh(sqrt(2/π)·(x + 0.044715·x³))).
/// This is PyTorch's `gelu(approximate="tanh")`, not the exact erf form.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    let inner = ((x.sqr()?.mul(x)? * 0.044715)? + x)?;
    let t = (inner * c)?.tanh()?;
    ((t + 1.0)? * x)?.affine(0.5, 0.0)
}

/// softplus(x) = log(1 + exp(x)), as max(x, 0) + log(1 + exp(−|x|)) so large |x| neither
/// overflows nor loses the gradient.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    let tail = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    x.relu()? + tail
}

/// The logistic function 1 / (1 + exp(−x)); candle_nn's sigmoid has a backward pass.
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(x)
}
