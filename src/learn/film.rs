//! FiLM fusion: gamma, beta = MLP(text) with one hidden layer of 256 and GELU; every
//! token becomes x' = gamma·x + beta. Both linear layers are LoRA-mixture layers (the
//! fusion sub-module's experts), so one coefficient vector c drives both.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::lora::{LoraConfig, LoraLinear};
use super::{shape_err, Result};
use crate::ops::gelu;

#[derive(Clone, Debug)]
pub struct Film {
    pub l1: LoraLinear, // text → hidden
    pub l2: LoraLinear, // hidden → 2·dim (gamma, beta)
    dim: usize,
}

impl Film {
    /// Reads `l1.{weight,bias}` (hidden, text) and `l2.{weight,bias}` (2·dim, hidden).
    pub fn new(vb: VarBuilder, text: usize, hidden: usize, dim: usize, rank: usize) -> Result<Self> {
        let l1 = LoraLinear::new(vb.pp("l1"), LoraConfig::new(text, hidden, rank), true)?;
        let l2 = LoraLinear::new(vb.pp("l2"), LoraConfig::new(hidden, 2 * dim, rank), true)?;
        Ok(Film { l1, l2, dim })
    }

    /// text (B, E), x (B, N, dim), c (B, D) → (B, N, dim).
    pub fn forward(&self, text: &Tensor, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (_b, _n, dim) = x.dims3()?;
        if dim != self.dim {
            return Err(shape_err("film forward", format!("tokens have {dim} features, FiLM expects {}", self.dim)));
        }
        let h = gelu(&self.l1.forward(text, c)?)?; // (B, hidden)
        let gb = self.l2.forward(&h, c)?; // (B, 2·dim)
        let gamma = gb.narrow(1, 0, dim)?.unsqueeze(1)?; // (B, 1, dim)
        let beta = gb.narrow(1, dim, dim)?.unsqueeze(1)?; // (B, 1, dim)
        Ok(x.broadcast_mul(&gamma)?.broadcast_add(&beta)?)
    }
}
