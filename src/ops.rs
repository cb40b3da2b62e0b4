//! Differentiable forms of the normalisation and activation functions (candle 0.11's
//! fused `candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}` have no backward
//! pass). A foundation: the learner and the CLIP towers (when trained) both use them;
//! errors are candle's.
//!
//! Layer norm, softmax and GELU are fused on the CPU for f32 and f64 (one op forward, one
//! forward-only op backward, plain loops over contiguous rows, in parallel and
//! bit-identical on any thread count): `layer_norm.rs`, `softmax.rs`, `gelu.rs`, their
//! shared plumbing in `kernel.rs`. Block-causal attention is fused the same way
//! (`attention.rs`, its products through `gemm`), bit-identical to its composed form. Other devices and dtypes take the composed forms here,
//! built from tensor ops that have a backward pass; the fused ops' tests check them
//! against these.

mod attention;
mod gelu;
pub(crate) mod kernel;
mod layer_norm;
mod softmax;

use candle_core::{DType, Device, Result, Tensor, D};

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

/// Block-causal multi-head attention over (B, L, dim) queries, keys and values whose L
/// tokens are steps of `tokens_per_step`: each of `heads` heads gives
/// softmax(q·kᵀ/√hd + mask)·v, where a token sees every token of its own step and of
/// earlier steps; the heads are merged back into (B, L, dim). Fused on the CPU
/// (`attention.rs`, bit-identical to the composed form); q, k, v must have the same
/// shape, dim a multiple of `heads`, L of `tokens_per_step`.
pub fn block_causal_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    tokens_per_step: usize,
) -> Result<Tensor> {
    if !attention::fits(q, k, v, heads, tokens_per_step) {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} must be one (B, L, dim) shape with dim divisible by {heads} heads and L by {tokens_per_step} tokens per step",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if kernel::supported(&[q, k, v]) {
        attention::block_causal_attention(q, k, v, heads, tokens_per_step)
    } else {
        attention_composed(q, k, v, heads, tokens_per_step)
    }
}

/// [`block_causal_attention`] from tensor ops: heads split into (B, H, L, hd) copies, a
/// (B, H, L, L) score tensor, the additive mask, [`softmax_last_dim`], heads merged.
fn attention_composed(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize, tokens_per_step: usize) -> Result<Tensor> {
    let (b, l, dim) = q.dims3()?;
    let hd = dim / heads;
    let split = |t: &Tensor| t.reshape((b, l, heads, hd))?.transpose(1, 2)?.contiguous(); // (B, H, L, hd)
    let (q, k, v) = (split(q)?, split(k)?, split(v)?);
    let scores = (q.matmul(&k.t()?.contiguous()?)? / (hd as f64).sqrt())?; // (B, H, L, L)
    let mask = block_causal_mask(l, tokens_per_step, q.dtype(), q.device())?; // (L, L)
    let att = softmax_last_dim(&scores.broadcast_add(&mask)?)?;
    att.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((b, l, dim)) // (B, L, dim)
}

/// (L, L) additive mask: 0 where token j's step ≤ token i's step, −inf elsewhere.
pub fn block_causal_mask(l: usize, tokens_per_step: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    let m: Vec<f64> = (0..l * l)
        .map(|ij| if (ij % l) / tokens_per_step <= (ij / l) / tokens_per_step { 0.0 } else { f64::NEG_INFINITY })
        .collect();
    Tensor::from_vec(m, (l, l), device)?.to_dtype(dtype)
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
