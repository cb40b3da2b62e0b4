//! Differentiable forms of the normalisation and activation functions (candle 0.11's
//! fused `candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}` have no backward
//! pass). A foundation: the learner and the CLIP towers (when trained) both use them;
//! errors are candle's.
//!
//! Layer norm, softmax and GELU are fused on the CPU for f32 and f64 (one op forward, one
//! forward-only op backward, plain loops over contiguous rows, in parallel and
//! bit-identical on any thread count): `layer_norm.rs`, `softmax.rs`, `gelu.rs`, their
//! shared plumbing in `kernel.rs`. Other devices and dtypes take the composed forms here,
//! built from tensor ops that have a backward pass; the fused ops' tests check them
//! against these.

mod gelu;
mod kernel;
mod layer_norm;
mod softmax;

use candle_core::{Result, Tensor, D};

/// Layer norm over the last dimension: (x − mean) / sqrt(var + eps) · gamma + beta, with
/// the biased variance (PyTorch's). x (..., C), gamma (C), beta (C).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    if kernel::supported(&[x, gamma, beta]) && layer_norm::fits(x, gamma, beta) {
        layer_norm::layer_norm(x, gamma, beta, eps)
    } else {
        layer_norm_composed(x, gamma, beta, eps)
    }
}

/// [`layer_norm`] from tensor ops; gamma and beta broadcast against x.
fn layer_norm_composed(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?; // (..., 1)
    let xc = x.broadcast_sub(&mean)?; // (..., C)
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?; // (..., 1)
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    xn.broadcast_mul(gamma)?.broadcast_add(beta)
}

/// Softmax over the last dimension, the row maximum subtracted first.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if kernel::supported(&[x]) {
        softmax::softmax_last_dim(x)
    } else {
        softmax_composed(x)
    }
}

/// [`softmax_last_dim`] from tensor ops. The row maximum is detached, which leaves the
/// gradient unchanged (softmax is invariant to a per-row shift).
fn softmax_composed(x: &Tensor) -> Result<Tensor> {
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
    if kernel::supported(&[x]) {
        gelu::gelu(x)
    } else {
        gelu_composed(x)
    }
}

/// [`gelu`] from tensor ops.
fn gelu_composed(x: &Tensor) -> Result<Tensor> {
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
