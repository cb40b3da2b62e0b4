//! Block-causal multi-head self-attention over (B, T·N, D) tokens, N tokens per step: a
//! token sees every token of its own step and of earlier steps. q and v are LoRA-mixture
//! layers (the temporal transformer's experts); k and out are plain linear layers. The
//! softmax is [`crate::ops::softmax_last_dim`] (differentiable).

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use super::frozen::Lin;

use super::lora::{LoraConfig, LoraLinear};
use super::{shape_err, Result};
use crate::ops::softmax_last_dim;

#[derive(Clone, Debug)]
pub struct BlockCausalAttention {
    pub q: LoraLinear,
    pub k: Lin,
    pub v: LoraLinear,
    pub out: Lin,
    heads: usize,
    tokens_per_step: usize,
}

impl BlockCausalAttention {
    /// Reads `q`, `k`, `v`, `out` (`weight` (dim, dim), `bias` (dim) each) from `vb`.
    pub fn new(vb: VarBuilder, dim: usize, heads: usize, tokens_per_step: usize, rank: usize) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) || tokens_per_step == 0 {
            return Err(shape_err(
                "attention",
                format!("dim {dim} must split into {heads} heads; N = {tokens_per_step}"),
            ));
        }
        let q = LoraLinear::new(vb.pp("q"), LoraConfig::new(dim, dim, rank), true)?;
        let v = LoraLinear::new(vb.pp("v"), LoraConfig::new(dim, dim, rank), true)?;
        let k = Lin::new(vb.pp("k"), dim, dim, true)?;
        let out = Lin::new(vb.pp("out"), dim, dim, true)?;
        Ok(BlockCausalAttention { q, k, v, out, heads, tokens_per_step })
    }

    /// x (B, L = T·N, dim), c (B, D) → (B, L, dim).
    pub fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (b, l, dim) = x.dims3()?;
        if !l.is_multiple_of(self.tokens_per_step) {
            return Err(shape_err("attention", format!("{l} tokens are not whole steps of {}", self.tokens_per_step)));
        }
        let (h, hd) = (self.heads, dim / self.heads);
        let split = |t: Tensor| -> Result<Tensor> { Ok(t.reshape((b, l, h, hd))?.transpose(1, 2)?.contiguous()?) }; // (B, H, L, hd)
        let q = split(self.q.forward(x, c)?)?;
        let k = split(self.k.forward(x)?)?;
        let v = split(self.v.forward(x, c)?)?;
        let scores = (q.matmul(&k.t()?.contiguous()?)? / (hd as f64).sqrt())?; // (B, H, L, L)
        let mask = block_causal_mask(l, self.tokens_per_step, x.dtype(), x.device())?; // (L, L)
        let att = softmax_last_dim(&scores.broadcast_add(&mask)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((b, l, dim))?; // (B, L, dim)
        self.out.forward(&y)
    }
}

/// (L, L) additive mask: 0 where token j's step ≤ token i's step, −inf elsewhere.
pub fn block_causal_mask(l: usize, tokens_per_step: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    let m: Vec<f64> = (0..l * l)
        .map(|ij| if (ij % l) / tokens_per_step <= (ij / l) / tokens_per_step { 0.0 } else { f64::NEG_INFINITY })
        .collect();
    Ok(Tensor::from_vec(m, (l, l), device)?.to_dtype(dtype)?)
}
