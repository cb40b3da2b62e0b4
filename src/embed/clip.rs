//! CLIP's image and text towers (ViT and causal text transformer), read top to bottom.
//!
//! Tensor names are Hugging Face's `CLIPModel` layout (`vision_model.encoder.layers.3.
//! self_attn.q_proj.weight`, `text_projection.weight`, …), so an `openai/clip-vit-base-
//! patch16` checkpoint loads as it is. The sizes come from `ClipConfig` (HF's
//! `config.json`), so a small CLIP-shaped encoder runs through the same code.
//!
//! Two additions to HF's forward: the position embeddings are resampled (bicubic, as
//! PyTorch's `interpolate(mode="bicubic", align_corners=False)`) when the image is not
//! the configured size, so LIBERO's 128×128 frames run natively on an 8×8 grid; and the
//! token activations entering one block can be returned (the "tap").

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::{linear, linear_no_bias, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

pub use super::readout::Readout;
use crate::rng::SplitMix64;

/// Sizes of the image tower (HF `vision_config`). Defaults: ViT-B/16.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    /// Training resolution: the position embeddings hold (image_size / patch_size)² + 1 rows.
    pub image_size: usize,
    pub layer_norm_eps: f64,
    pub hidden_act: String,
    /// What the tower returns as its embedding (dmpel's own field; absent: the class token).
    #[serde(skip_serializing_if = "Readout::is_class")]
    pub readout: Readout,
}

impl VisionConfig {
    /// Values per image embedding: `hidden_size` × the readout's tokens.
    pub fn embedding_dim(&self) -> usize {
        self.hidden_size * self.readout.tokens()
    }
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            patch_size: 16,
            image_size: 224,
            layer_norm_eps: 1e-5,
            hidden_act: "quick_gelu".into(),
            readout: Readout::Class,
        }
    }
}

/// Sizes of the text tower (HF `text_config`). Defaults: CLIP's text transformer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TextConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub vocab_size: usize,
    pub max_position_embeddings: usize,
    pub layer_norm_eps: f64,
    pub hidden_act: String,
}

impl Default for TextConfig {
    fn default() -> Self {
        TextConfig {
            hidden_size: 512,
            intermediate_size: 2048,
            num_hidden_layers: 12,
            num_attention_heads: 8,
            vocab_size: 49408,
            max_position_embeddings: 77,
            layer_norm_eps: 1e-5,
            hidden_act: "quick_gelu".into(),
        }
    }
}

/// The file-facing configuration: what HF's `CLIPConfig` `config.json` holds (other
/// fields are ignored). Runtime choices (image size mode, tap, device) are not here.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ClipConfig {
    pub vision_config: VisionConfig,
    pub text_config: TextConfig,
    pub projection_dim: usize,
}

impl Default for ClipConfig {
    fn default() -> Self {
        ClipConfig::vit_b16()
    }
}

impl ClipConfig {
    /// `openai/clip-vit-base-patch16`.
    pub fn vit_b16() -> ClipConfig {
        ClipConfig { vision_config: VisionConfig::default(), text_config: TextConfig::default(), projection_dim: 512 }
    }

    /// Why this configuration cannot be built, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        let v = &self.vision_config;
        let t = &self.text_config;
        let positive = [
            ("vision_config.hidden_size", v.hidden_size),
            ("vision_config.num_hidden_layers", v.num_hidden_layers),
            ("vision_config.num_attention_heads", v.num_attention_heads),
            ("vision_config.patch_size", v.patch_size),
            ("vision_config.image_size", v.image_size),
            ("text_config.hidden_size", t.hidden_size),
            ("text_config.num_attention_heads", t.num_attention_heads),
            ("text_config.vocab_size", t.vocab_size),
            ("text_config.max_position_embeddings", t.max_position_embeddings),
            ("projection_dim", self.projection_dim),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{name} is 0"));
        }
        if !v.hidden_size.is_multiple_of(v.num_attention_heads) || !t.hidden_size.is_multiple_of(t.num_attention_heads)
        {
            return Err("hidden_size is not a multiple of num_attention_heads".into());
        }
        if !v.image_size.is_multiple_of(v.patch_size) {
            return Err(format!("image_size {} is not a multiple of patch_size {}", v.image_size, v.patch_size));
        }
        if let Readout::Grid(g) = v.readout {
            let side = v.image_size / v.patch_size;
            if g == 0 || g > side {
                return Err(format!("vision_config.readout grid:{g}: the patch grid is {side}×{side}"));
            }
        }
        for act in [&v.hidden_act, &t.hidden_act] {
            if act != "quick_gelu" && act != "gelu" {
                return Err(format!("hidden_act `{act}` is not supported (quick_gelu, gelu)"));
            }
        }
        Ok(())
    }

    /// Multiply-adds ×2 of the image tower's forward for one `side`×`side` image
    /// (matrix products only: patch embedding, attention, MLP; not the projection).
    pub fn vision_flops(&self, side: usize) -> f64 {
        let v = &self.vision_config;
        let g = side / v.patch_size;
        let n = (g * g + 1) as f64;
        let d = v.hidden_size as f64;
        let i = v.intermediate_size as f64;
        let patch = 2.0 * (g * g) as f64 * (3 * v.patch_size * v.patch_size) as f64 * d;
        let per_layer = 2.0 * n * (4.0 * d * d + 2.0 * d * i) + 2.0 * 2.0 * n * n * d;
        patch + v.num_hidden_layers as f64 * per_layer
    }
}

fn activation(name: &str, x: &Tensor) -> candle_core::Result<Tensor> {
    match name {
        "gelu" => x.gelu_erf(),
        // quick_gelu: x · sigmoid(1.702 x), sigmoid written as 1 / (1 + e^-z) (differentiable)
        _ => x * ((x * -1.702)?.exp()? + 1.0)?.recip()?,
    }
}

/// Layer norm with HF's `weight`/`bias`. Inference uses candle's fused kernel; with
/// `differentiable` (pretraining the towers) the op-by-op form, since the fused one has
/// no backward pass.
#[derive(Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Norm {
    fn new(d: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Norm {
            weight: vb.get_with_hints(d, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", candle_nn::Init::Const(0.0))?,
            eps,
        })
    }

    fn forward(&self, x: &Tensor, differentiable: bool) -> candle_core::Result<Tensor> {
        if differentiable {
            crate::ops::layer_norm(x, &self.weight, &self.bias, self.eps)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// Multi-head self-attention with HF's q/k/v/out projections.
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    fn new(d: usize, heads: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Attention {
            q: linear(d, d, vb.pp("q_proj"))?,
            k: linear(d, d, vb.pp("k_proj"))?,
            v: linear(d, d, vb.pp("v_proj"))?,
            out: linear(d, d, vb.pp("out_proj"))?,
            heads,
        })
    }

    /// x: (B, N, D); mask: (N, N) added to the scores, or none.
    fn forward(&self, x: &Tensor, mask: Option<&Tensor>, differentiable: bool) -> candle_core::Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let hd = d / self.heads;
        let split = |t: Tensor| t.reshape((b, n, self.heads, hd))?.transpose(1, 2)?.contiguous(); // (B, H, N, hd)
        let q = split((self.q.forward(x)? * (hd as f64).powf(-0.5))?)?;
        let k = split(self.k.forward(x)?)?;
        let v = split(self.v.forward(x)?)?;
        let mut scores = q.matmul(&k.t()?)?; // (B, H, N, N)
        if let Some(m) = mask {
            scores = scores.broadcast_add(m)?;
        }
        let p = if differentiable {
            crate::ops::softmax_last_dim(&scores)?
        } else {
            candle_nn::ops::softmax_last_dim(&scores)?
        };
        let y = p.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))?; // (B, N, D)
        self.out.forward(&y)
    }
}

/// Pre-norm transformer block: x + attn(ln1 x), then x + mlp(ln2 x).
struct Block {
    ln1: Norm,
    attn: Attention,
    ln2: Norm,
    fc1: Linear,
    fc2: Linear,
    act: String,
    differentiable: bool,
}

impl Block {
    fn new(d: usize, inter: usize, heads: usize, eps: f64, act: &str, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Block {
            ln1: Norm::new(d, eps, vb.pp("layer_norm1"))?,
            attn: Attention::new(d, heads, vb.pp("self_attn"))?,
            ln2: Norm::new(d, eps, vb.pp("layer_norm2"))?,
            fc1: linear(d, inter, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(inter, d, vb.pp("mlp").pp("fc2"))?,
            act: act.to_string(),
            differentiable: false,
        })
    }

    /// x: (B, N, D) → (B, N, D)
    fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let diff = self.differentiable;
        let x = (x + self.attn.forward(&self.ln1.forward(x, diff)?, mask, diff)?)?;
        let h = activation(&self.act, &self.fc1.forward(&self.ln2.forward(&x, diff)?)?)?;
        x + self.fc2.forward(&h)?
    }
}

fn blocks(
    n: usize,
    d: usize,
    inter: usize,
    heads: usize,
    eps: f64,
    act: &str,
    vb: VarBuilder,
) -> candle_core::Result<Vec<Block>> {
    (0..n).map(|i| Block::new(d, inter, heads, eps, act, vb.pp(i))).collect()
}

/// What the image tower returns for a batch.
pub struct VisionOutput {
    /// (B, D·tokens): the readout ([`Readout`]); by default the class token after
    /// `post_layernorm` (HF's `pooler_output`).
    pub pooled: Tensor,
    /// (B, N, D): the activations entering the tapped block, when one was asked for.
    pub tap: Option<Tensor>,
}

/// The image tower (`vision_model.*`) and its projection (`visual_projection`).
pub struct ClipVision {
    cfg: VisionConfig,
    patch: Tensor, // (D, 3·p·p)
    class: Tensor, // (D)
    pos: Tensor,   // (g0² + 1, D)
    pre_ln: Norm,
    layers: Vec<Block>,
    post_ln: Norm,
    projection: Linear,
    differentiable: bool,
}

impl ClipVision {
    /// `vb` is the root of a CLIP checkpoint (holding `vision_model` and `visual_projection`).
    pub fn new(cfg: &ClipConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let v = &cfg.vision_config;
        let d = v.hidden_size;
        let g0 = v.image_size / v.patch_size;
        let vm = vb.pp("vision_model");
        let emb = vm.pp("embeddings");
        let eps = v.layer_norm_eps;
        let patch = emb.get((d, 3, v.patch_size, v.patch_size), "patch_embedding.weight")?;
        Ok(ClipVision {
            cfg: v.clone(),
            patch: patch.reshape((d, 3 * v.patch_size * v.patch_size))?,
            class: emb.get(d, "class_embedding")?,
            pos: emb.get((g0 * g0 + 1, d), "position_embedding.weight")?,
            pre_ln: Norm::new(d, eps, vm.pp("pre_layrnorm"))?,
            layers: blocks(
                v.num_hidden_layers,
                d,
                v.intermediate_size,
                v.num_attention_heads,
                v.layer_norm_eps,
                &v.hidden_act,
                vm.pp("encoder").pp("layers"),
            )?,
            post_ln: Norm::new(d, eps, vm.pp("post_layernorm"))?,
            projection: linear_no_bias(d, cfg.projection_dim, vb.pp("visual_projection"))?,
            differentiable: false,
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// Use op-by-op layer norm and softmax (with a backward pass) instead of candle's
    /// fused kernels: needed when the tower is trained (pretraining).
    pub fn set_differentiable(&mut self, on: bool) {
        self.differentiable = on;
        self.layers.iter_mut().for_each(|l| l.differentiable = on);
    }

    /// Position embeddings for a `g`×`g` patch grid: (g² + 1, D).
    fn positions(&self, g: usize) -> candle_core::Result<Tensor> {
        let g0 = self.cfg.image_size / self.cfg.patch_size;
        if g == g0 {
            return Ok(self.pos.clone());
        }
        let d = self.cfg.hidden_size;
        let m = bicubic_matrix(g0, g); // (g, g0)
        let mut kron = vec![0f32; g * g * g0 * g0];
        for (i, row) in m.iter().enumerate() {
            for (j, col) in m.iter().enumerate() {
                for (a, &wa) in row.iter().enumerate() {
                    for (b, &wb) in col.iter().enumerate() {
                        kron[(i * g + j) * g0 * g0 + a * g0 + b] = wa * wb;
                    }
                }
            }
        }
        let k = Tensor::from_vec(kron, (g * g, g0 * g0), self.pos.device())?.to_dtype(self.pos.dtype())?;
        let grid = self.pos.i(1..)?; // (g0², D)
        let resampled = k.matmul(&grid)?; // (g², D)
        Tensor::cat(&[&self.pos.i(0..1)?, &resampled], 0)?.reshape((g * g + 1, d))
    }

    /// pixels: (B, 3, S, S), CLIP-normalised; `tap`: return the input of block `tap`.
    pub fn forward(&self, pixels: &Tensor, tap: Option<usize>) -> candle_core::Result<VisionOutput> {
        let (b, c, h, w) = pixels.dims4()?;
        let p = self.cfg.patch_size;
        if c != 3 || h != w || h % p != 0 {
            candle_core::bail!("image batch {:?}: expected (B, 3, S, S) with S a multiple of {p}", pixels.dims());
        }
        let g = h / p;
        let d = self.cfg.hidden_size;
        // Patches as rows: (B, 3, g, p, g, p) → (B, g, g, 3, p, p) → (B, g², 3p²)
        let patches =
            pixels.reshape((b, 3, g, p, g, p))?.permute((0, 2, 4, 1, 3, 5))?.reshape((b, g * g, 3 * p * p))?;
        let x = patches.broadcast_matmul(&self.patch.t()?)?; // (B, g², D)
        let cls = self.class.reshape((1, 1, d))?.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.positions(g)?)?; // (B, g²+1, D)
        let mut x = self.pre_ln.forward(&x, self.differentiable)?;
        let mut tapped = None;
        for (i, layer) in self.layers.iter().enumerate() {
            if tap == Some(i) {
                tapped = Some(x.clone());
            }
            x = layer.forward(&x, None)?;
        }
        let pooled = match self.cfg.readout {
            Readout::Class => self.post_ln.forward(&x.i((.., 0))?, self.differentiable)?, // (B, D)
            readout => {
                let k = readout.tokens();
                let m = readout.pool_matrix(g).map_err(candle_core::Error::msg)?;
                let m = Tensor::from_vec(m, (k, g * g + 1), x.device())?.to_dtype(x.dtype())?;
                let cells = m.broadcast_left(b)?.matmul(&x.contiguous()?)?; // (B, K, D)
                self.post_ln.forward(&cells, self.differentiable)?.reshape((b, k * d))?
            }
        };
        Ok(VisionOutput { pooled, tap: tapped })
    }

    /// The CLIP image embedding: `visual_projection(pooled)`, (B, P).
    pub fn project(&self, pooled: &Tensor) -> candle_core::Result<Tensor> {
        self.projection.forward(pooled)
    }
}

/// Weights of PyTorch's bicubic resampling (A = −0.75, `align_corners=False`, edge
/// indices clamped) from `n_in` to `n_out` samples: `out × in`.
pub fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<Vec<f32>> {
    cubic_matrix(n_in, n_out, -0.75)
}

/// The same with Keys' kernel parameter `a` (PIL's bicubic uses −0.5). Upsampling or
/// downsampling without antialiasing.
pub fn cubic_matrix(n_in: usize, n_out: usize, a: f64) -> Vec<Vec<f32>> {
    let k = |x: f64| super::preprocess::keys_cubic(x, a);
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|i| {
            let src = (i as f64 + 0.5) * scale - 0.5;
            let x0 = src.floor();
            let t = src - x0;
            let mut row = vec![0f32; n_in];
            for off in -1i64..=2 {
                let idx = (x0 as i64 + off).clamp(0, n_in as i64 - 1) as usize;
                row[idx] += k(t - off as f64) as f32;
            }
            row
        })
        .collect()
}

/// The text tower (`text_model.*`) and its projection (`text_projection`).
pub struct ClipText {
    cfg: TextConfig,
    tokens: Tensor,    // (V, D)
    positions: Tensor, // (max_pos, D)
    layers: Vec<Block>,
    final_ln: Norm,
    projection: Linear,
    differentiable: bool,
}

impl ClipText {
    pub fn new(cfg: &ClipConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let t = &cfg.text_config;
        let d = t.hidden_size;
        let tm = vb.pp("text_model");
        let emb = tm.pp("embeddings");
        Ok(ClipText {
            cfg: t.clone(),
            tokens: emb.get((t.vocab_size, d), "token_embedding.weight")?,
            positions: emb.get((t.max_position_embeddings, d), "position_embedding.weight")?,
            layers: blocks(
                t.num_hidden_layers,
                d,
                t.intermediate_size,
                t.num_attention_heads,
                t.layer_norm_eps,
                &t.hidden_act,
                tm.pp("encoder").pp("layers"),
            )?,
            final_ln: Norm::new(d, t.layer_norm_eps, tm.pp("final_layer_norm"))?,
            projection: linear_no_bias(d, cfg.projection_dim, vb.pp("text_projection"))?,
            differentiable: false,
        })
    }

    /// See [`ClipVision::set_differentiable`].
    pub fn set_differentiable(&mut self, on: bool) {
        self.differentiable = on;
        self.layers.iter_mut().for_each(|l| l.differentiable = on);
    }

    /// ids: one row of token ids per text, all of the same length. Returns the projected
    /// embedding pooled at each row's end-of-text token (its largest id, first
    /// occurrence, as HF's original CLIP): (B, P).
    pub fn forward(&self, ids: &[Vec<u32>]) -> candle_core::Result<Tensor> {
        let b = ids.len();
        let n = ids.first().map(Vec::len).unwrap_or(0);
        if n == 0 || n > self.cfg.max_position_embeddings || ids.iter().any(|r| r.len() != n) {
            candle_core::bail!(
                "token rows must be non-empty, of one length, at most {}",
                self.cfg.max_position_embeddings
            );
        }
        if let Some(bad) = ids.iter().flatten().find(|&&t| t as usize >= self.cfg.vocab_size) {
            candle_core::bail!("token id {bad} is outside the vocabulary ({})", self.cfg.vocab_size);
        }
        let dev = self.tokens.device();
        let flat: Vec<u32> = ids.iter().flatten().copied().collect();
        let flat = Tensor::from_vec(flat, b * n, dev)?;
        let d = self.cfg.hidden_size;
        let x = self.tokens.index_select(&flat, 0)?.reshape((b, n, d))?;
        let mut x = x.broadcast_add(&self.positions.i(0..n)?)?; // (B, N, D)
        let mask = causal_mask(n, dev, x.dtype())?;
        for layer in &self.layers {
            x = layer.forward(&x, Some(&mask))?;
        }
        let x = self.final_ln.forward(&x, self.differentiable)?;
        let eos: Vec<u32> = ids
            .iter()
            .enumerate()
            .map(|(row, r)| {
                let max = r.iter().copied().max().unwrap_or(0);
                (row * n + r.iter().position(|&t| t == max).unwrap_or(0)) as u32
            })
            .collect();
        let eos = Tensor::from_vec(eos, b, dev)?;
        let pooled = x.reshape((b * n, d))?.index_select(&eos, 0)?; // (B, D)
        self.projection.forward(&pooled)
    }
}

/// (N, N): 0 on and below the diagonal, −inf above.
fn causal_mask(n: usize, dev: &Device, dtype: DType) -> candle_core::Result<Tensor> {
    let m: Vec<f32> = (0..n).flat_map(|i| (0..n).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
    Tensor::from_vec(m, (n, n), dev)?.to_dtype(dtype)
}

/// Builds both towers on random weights of `cfg`'s shapes (normal, std 0.02; layer-norm
/// scales 1 + that): for timing and tests, never for caches.
pub fn random_weights(
    cfg: &ClipConfig,
    seed: u64,
    dev: &Device,
) -> candle_core::Result<std::collections::HashMap<String, Tensor>> {
    let vm = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    ClipVision::new(cfg, vb.clone())?;
    ClipText::new(cfg, vb)?;
    let data = vm.data().lock().map_err(|_| candle_core::Error::Msg("weights lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = SplitMix64::new(seed);
    let mut out = std::collections::HashMap::new();
    for name in names {
        let shape = data[name].shape().clone();
        let n = shape.elem_count();
        let is_scale = name.ends_with(".weight")
            && (name.contains("layer_norm") || name.contains("layrnorm") || name.contains("layernorm"));
        let vals: Vec<f32> = (0..n).map(|_| if is_scale { 1.0 } else { 0.0 } + 0.02 * rng.normal_f32()).collect();
        out.insert(name.clone(), Tensor::from_vec(vals, shape, dev)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_rows_sum_to_one_and_identity_when_same_size() {
        for (i, o) in [(14, 8), (8, 14), (4, 4)] {
            for row in bicubic_matrix(i, o) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
        let m = bicubic_matrix(4, 4);
        for (i, row) in m.iter().enumerate() {
            for (j, &w) in row.iter().enumerate() {
                assert!((w - if i == j { 1.0 } else { 0.0 }).abs() < 1e-6);
            }
        }
    }

    fn tiny(readout: Readout) -> ClipConfig {
        let mut c = ClipConfig::vit_b16();
        let v = &mut c.vision_config;
        (v.hidden_size, v.intermediate_size, v.num_hidden_layers, v.num_attention_heads) = (8, 16, 1, 2);
        (v.image_size, v.patch_size, v.readout) = (16, 4, readout);
        c
    }

    #[test]
    fn readout_parses_serialises_and_pools_cells() {
        assert_eq!(Readout::parse("class"), Ok(Readout::Class));
        assert_eq!(Readout::parse("grid:4"), Ok(Readout::Grid(4)));
        for bad in ["grid:0", "grid", "grid:x", "mean"] {
            assert!(Readout::parse(bad).is_err(), "{bad}");
        }
        // the class readout leaves the configuration's JSON as it was before the field
        let class = serde_json::to_value(&tiny(Readout::Class).vision_config).unwrap();
        assert!(class.get("readout").is_none(), "{class}");
        let grid = tiny(Readout::Grid(2));
        let text = serde_json::to_string(&grid).unwrap();
        assert!(text.contains(r#""readout":"grid:2""#), "{text}");
        assert_eq!(serde_json::from_str::<ClipConfig>(&text).unwrap(), grid);
        assert!(serde_json::from_str::<VisionConfig>(r#"{"readout":"grid:0"}"#).is_err());
        assert_eq!(grid.vision_config.embedding_dim(), 8 * 5);
        assert!(tiny(Readout::Grid(5)).check().is_err(), "a 4×4 patch grid has no 5×5 cells");
        // a 4×4 patch grid in 2×2 cells: cell 0 averages patches 0, 1, 4, 5 (tokens 1, 2, 5, 6)
        let m = Readout::Grid(2).pool_matrix(4).unwrap();
        let n = 17;
        assert_eq!(m.len(), 5 * n);
        assert_eq!(m[0], 1.0);
        let row = |k: usize| -> Vec<usize> { (0..n).filter(|&j| m[k * n + j] != 0.0).collect() };
        assert_eq!(row(1), vec![1, 2, 5, 6]);
        assert_eq!(row(4), vec![11, 12, 15, 16]);
        assert!((0..5).all(|k| ((0..n).map(|j| m[k * n + j]).sum::<f32>() - 1.0).abs() < 1e-6));
    }

    #[test]
    fn grid_readout_starts_with_the_class_token_and_keeps_patches_apart() {
        let dev = Device::Cpu;
        let w = random_weights(&tiny(Readout::Class), 3, &dev).unwrap();
        let tower =
            |r: Readout| ClipVision::new(&tiny(r), VarBuilder::from_tensors(w.clone(), DType::F32, &dev)).unwrap();
        let mut rng = SplitMix64::new(5);
        let px: Vec<f32> = (0..2 * 3 * 16 * 16).map(|_| rng.normal_f32()).collect();
        let px = Tensor::from_vec(px, (2, 3, 16, 16), &dev).unwrap();
        let class: Vec<Vec<f32>> = tower(Readout::Class).forward(&px, None).unwrap().pooled.to_vec2().unwrap();
        let grid: Vec<Vec<f32>> = tower(Readout::Grid(2)).forward(&px, None).unwrap().pooled.to_vec2().unwrap();
        let full: Vec<Vec<f32>> = tower(Readout::Grid(4)).forward(&px, None).unwrap().pooled.to_vec2().unwrap();
        assert_eq!((grid[0].len(), full[0].len()), (5 * 8, 17 * 8));
        for b in 0..2 {
            for j in 0..8 {
                assert!((grid[b][j] - class[b][j]).abs() < 1e-5 && (full[b][j] - class[b][j]).abs() < 1e-5);
            }
            // distinct cells differ (the patches are random)
            assert!((0..8).any(|j| (grid[b][8 + j] - grid[b][16 + j]).abs() > 1e-3));
        }
        // a frame larger than the training size (resampled positions) pools its own grid
        let big = Tensor::zeros((1, 3, 32, 32), DType::F32, &dev).unwrap();
        assert_eq!(tower(Readout::Grid(4)).forward(&big, None).unwrap().pooled.dims(), &[1, 17 * 8]);
        let small = Tensor::zeros((1, 3, 4, 4), DType::F32, &dev).unwrap();
        assert!(tower(Readout::Grid(2)).forward(&small, None).is_err(), "1×1 patches have no 2×2 cells");
    }

    #[test]
    fn vit_b16_flops_at_128() {
        // 65 tokens of 768, 12 layers: about 11.2 GFLOP per image
        let f = ClipConfig::vit_b16().vision_flops(128);
        assert!((f / 1e9 - 11.2).abs() < 0.2, "{f}");
    }
}
