//! Block-causal multi-head self-attention over (B, T·N, D) tokens, N tokens per step: a
//! token sees every token of its own step and of earlier steps. q and v are LoRA-mixture
//! layers (the temporal transformer's experts); k and out are plain linear layers. The
//! attention itself is [`crate::ops::block_causal_attention`] (differentiable, fused on
//! the CPU).

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::frozen::Lin;

use super::lora::{LoraConfig, LoraLinear};
use super::{shape_err, Result};
use crate::ops::block_causal_attention;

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
        let (_, l, _) = x.dims3()?;
        if !l.is_multiple_of(self.tokens_per_step) {
            return Err(shape_err("attention", format!("{l} tokens are not whole steps of {}", self.tokens_per_step)));
        }
        let q = self.q.forward(x, c)?;
        let k = self.k.forward(x)?;
        let v = self.v.forward(x, c)?;
        let y = block_causal_attention(&q, &k, &v, self.heads, self.tokens_per_step)?; // (B, L, dim)
        self.out.forward(&y)
    }
}
