//! The tap path: the image tower's blocks N..L−1 run inside the learner, from the cached
//! tokens entering block N (`cache-embeddings --tap-block N`), with LoRA-expert
//! libraries on every block's q and v (the paper's "CLIP blocks 6..11, q and v, rank 8").
//! Everything else of those blocks is the pretrained encoder's, frozen.
//!
//! Tensor names are the encoder's own (`encoders.clip.vision_model.encoder.layers.{i}.…`,
//! `encoders.clip.vision_model.post_layernorm.…`), so the frozen base comes from the
//! pretrained checkpoint unchanged and the experts sit beside it
//! (`….self_attn.q_proj.experts.{j}.a`). With no experts (or B = 0) the blocks give the
//! cached pooled embedding back (a test checks it).

use candle_core::Tensor;
use candle_nn::VarBuilder;

use super::frozen::Lin;
use super::lora::{LoraConfig, LoraLinear};
use super::Result;
use crate::embed::clip::VisionConfig;
use crate::ops::{layer_norm, softmax_last_dim};

#[derive(Clone, Debug)]
pub struct TapBlock {
    ln1: (Tensor, Tensor),
    pub q: LoraLinear,
    k: Lin,
    pub v: LoraLinear,
    out: Lin,
    ln2: (Tensor, Tensor),
    fc1: Lin,
    fc2: Lin,
}

/// Blocks `from..L` of the image tower and its final norm.
#[derive(Clone, Debug)]
pub struct TapBlocks {
    pub from: usize,
    pub blocks: Vec<TapBlock>,
    post_ln: (Tensor, Tensor),
    heads: usize,
    eps: f64,
    act: String,
}

impl TapBlocks {
    /// `vb` is the encoder root (`encoders.clip`).
    pub fn new(vb: VarBuilder, v: &VisionConfig, from: usize, rank: usize) -> Result<Self> {
        let d = v.hidden_size;
        let vm = vb.pp("vision_model");
        let ln = |vb: VarBuilder| -> Result<(Tensor, Tensor)> { Ok((vb.get(d, "weight")?, vb.get(d, "bias")?)) };
        let mut blocks = Vec::new();
        for i in from..v.num_hidden_layers {
            let b = vm.pp("encoder").pp("layers").pp(i);
            let a = b.pp("self_attn");
            let r = rank.min(d);
            blocks.push(TapBlock {
                ln1: ln(b.pp("layer_norm1"))?,
                q: LoraLinear::new(a.pp("q_proj"), LoraConfig::new(d, d, r), true)?,
                k: Lin::new(a.pp("k_proj"), d, d, true)?,
                v: LoraLinear::new(a.pp("v_proj"), LoraConfig::new(d, d, r), true)?,
                out: Lin::new(a.pp("out_proj"), d, d, true)?,
                ln2: ln(b.pp("layer_norm2"))?,
                fc1: Lin::new(b.pp("mlp").pp("fc1"), d, v.intermediate_size, true)?,
                fc2: Lin::new(b.pp("mlp").pp("fc2"), v.intermediate_size, d, true)?,
            });
        }
        Ok(TapBlocks {
            from,
            blocks,
            post_ln: ln(vm.pp("post_layernorm"))?,
            heads: v.num_attention_heads,
            eps: v.layer_norm_eps,
            act: v.hidden_act.clone(),
        })
    }

    /// Checkpoint names of the adapted layers, in order (q, v of every block).
    pub fn layer_names(&self) -> Vec<String> {
        let mut out = Vec::new();
        for i in 0..self.blocks.len() {
            let p = format!("encoders.clip.vision_model.encoder.layers.{}.self_attn", self.from + i);
            out.push(format!("{p}.q_proj"));
            out.push(format!("{p}.v_proj"));
        }
        out
    }

    pub fn set_trainable(&mut self, on: bool) {
        for b in &mut self.blocks {
            b.q.train_base = on;
            b.v.train_base = on;
            for l in [&mut b.k, &mut b.out, &mut b.fc1, &mut b.fc2] {
                l.trainable = on;
            }
        }
    }

    /// tokens (B, S, D) entering block `from`, coefficients (B, E) → pooled (B, D): the
    /// class token after the final norm (the cache's image embedding).
    pub fn forward(&self, tokens: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (b, n, d) = tokens.dims3()?;
        let hd = d / self.heads;
        let mut x = tokens.clone();
        for blk in &self.blocks {
            let h = layer_norm(&x, &blk.ln1.0, &blk.ln1.1, self.eps)?;
            let split =
                |t: Tensor| -> Result<Tensor> { Ok(t.reshape((b, n, self.heads, hd))?.transpose(1, 2)?.contiguous()?) };
            let q = split((blk.q.forward(&h, c)? * (hd as f64).powf(-0.5))?)?;
            let k = split(blk.k.forward(&h)?)?;
            let v = split(blk.v.forward(&h, c)?)?;
            let p = softmax_last_dim(&q.matmul(&k.t()?.contiguous()?)?)?;
            let y = p.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((b, n, d))?;
            x = (x + blk.out.forward(&y)?)?;
            let h = layer_norm(&x, &blk.ln2.0, &blk.ln2.1, self.eps)?;
            let h = blk.fc1.forward(&h)?;
            let h = match self.act.as_str() {
                "gelu" => h.gelu_erf()?,
                _ => (&h * ((&h * -1.702)?.exp()? + 1.0)?.recip()?)?,
            };
            x = (x + blk.fc2.forward(&h)?)?;
        }
        let cls = x.narrow(1, 0, 1)?.squeeze(1)?; // (B, D)
        Ok(layer_norm(&cls, &self.post_ln.0, &self.post_ln.1, self.eps)?)
    }
}
