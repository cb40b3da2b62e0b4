//! The DMPEL base policy (METHOD.md §2) assembled from the building blocks, with every
//! adapted linear layer an expert library ([`LoraLinear`]).
//!
//! Per step the tokens are `[joint, gripper, camera 0, camera 1, …]` (the release's
//! order); FiLM from the text embedding modulates every token; a block-causal
//! transformer runs over the T·N tokens; the GMM head reads the joint token of each step.
//!
//! The M = 6 sub-modules, each with its own router coefficient group:
//!
//! | group | sub-module | adapted layers |
//! |---|---|---|
//! | 0 | vision | one projection per camera on the frozen image embedding (or the CLIP blocks ≥ tap, q and v) |
//! | 1 | text | a projection on the frozen text embedding |
//! | 2 | state | joint and gripper projections |
//! | 3 | fusion | the FiLM MLP |
//! | 4 | temporal | q and v of every transformer layer |
//! | 5 | head | every linear layer of the GMM head |
//!
//! The frozen encoders run outside the policy when it trains from caches; pretraining
//! runs them inside ([`Encoders`]) and trains them too.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};

use super::attention::BlockCausalAttention;
use super::film::Film;
use super::frozen::Lin;
pub use super::gmm::GmmOut;
use super::gmm::GripperHead;
use super::lora::{LoraConfig, LoraLinear};
use super::normalize::InputNorm;
use super::tap::TapBlocks;
use super::{shape_err, Result};
use crate::ops::{gelu, layer_norm};
use crate::rng::SplitMix64;

/// The sub-modules, in coefficient-group order.
pub const SUBMODULES: [&str; 6] = ["vision", "text", "state", "fusion", "temporal", "head"];
pub const VISION: usize = 0;
pub const TEXT: usize = 1;
pub const STATE: usize = 2;
pub const FUSION: usize = 3;
pub const TEMPORAL: usize = 4;
pub const HEAD: usize = 5;

mod config;
pub use config::{PolicyConfig, RouterWindow};

/// One temporal transformer layer (pre-norm).
#[derive(Clone, Debug)]
struct TemporalLayer {
    ln1: (Tensor, Tensor),
    attn: BlockCausalAttention,
    ln2: (Tensor, Tensor),
    fc1: Lin,
    fc2: Lin,
}

/// Inputs of one batch, encoders already applied: per camera (B, T, image_dim), text
/// (B, text_dim), joint (B, T, 7), gripper (B, T, 2). The router's input always comes
/// from the final embeddings (`images`), also on the tap path.
#[derive(Clone, Debug)]
pub struct Inputs {
    pub images: Vec<Tensor>,
    /// Tap path: per camera the tokens entering the tap block, (B, T, S, hidden).
    pub taps: Option<Vec<Tensor>>,
    pub text: Tensor,
    pub joint: Tensor,
    pub gripper: Tensor,
}

impl Inputs {
    /// The router's input r: per-sample means over the steps of `mask` ((B, T), 1 =
    /// averaged; [`RouterWindow::mask`] picks them) of every camera's embedding, the
    /// text, mean joint and gripper, standardised by `norm` (the policy's [`InputNorm`]).
    pub fn router_input(&self, mask: &Tensor, norm: &InputNorm) -> Result<Tensor> {
        let m = mask.unsqueeze(2)?; // (B, T, 1)
        let n = mask.sum_keepdim(1)?; // (B, 1)
        let mean = |x: &Tensor| -> Result<Tensor> { Ok(x.broadcast_mul(&m)?.sum(1)?.broadcast_div(&n)?) };
        let mut parts = Vec::new();
        for (c, im) in self.images.iter().enumerate() {
            parts.push(norm.view(c, &mean(im)?)?);
        }
        parts.push(self.text.clone());
        parts.push(mean(&self.joint)?);
        parts.push(mean(&self.gripper)?);
        Ok(norm.router(&Tensor::cat(&parts, 1)?)?.detach())
    }
}

/// The base policy with its expert libraries.
pub struct Policy {
    pub cfg: PolicyConfig,
    pub tap: Option<TapBlocks>,
    pub vision: Vec<LoraLinear>,
    pub text: LoraLinear,
    pub joint: LoraLinear,
    pub gripper: LoraLinear,
    pub film: Film,
    pos: Tensor,   // (T, E)
    kinds: Tensor, // (N, E) token-kind embedding
    layers: Vec<TemporalLayer>,
    ln_f: (Tensor, Tensor),
    pub head: Vec<LoraLinear>, // hidden, hidden, out
    /// The inputs' standardisation (from `cfg.input_stats`), applied inside `forward`.
    pub norm: InputNorm,
    /// Whether the temporal sub-module's own tensors (position and kind embeddings, layer
    /// norms) train; when they do not, `forward` reads them detached, so the backward pass
    /// computes no gradient for them (as `frozen_linear` for the frozen weights).
    temporal_trains: bool,
    device: Device,
}

/// The adapted layers of one sub-module.
pub struct GroupLayers<'a> {
    pub group: usize,
    pub layers: Vec<(String, &'a LoraLinear)>,
}

impl Policy {
    /// Builds the policy's tensors under `vb` (names as in the module docs). With a
    /// `VarMap`-backed builder every base tensor is a `Var`.
    pub fn new(cfg: PolicyConfig, vb: VarBuilder) -> Result<Self> {
        let e = cfg.embed;
        let rank = |d_in: usize, d_out: usize| cfg.rank.min(d_in).min(d_out).max(1);
        let lora = |vb: VarBuilder, d_in: usize, d_out: usize| -> Result<LoraLinear> {
            let mut c = LoraConfig::new(d_in, d_out, rank(d_in, d_out));
            c.bias_experts = cfg.bias_experts;
            LoraLinear::new(vb, c, true)
        };
        cfg.check_class_token_cameras().map_err(|m| shape_err("policy", m))?;
        let vv = vb.pp("vision");
        let vision = cfg
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| lora(vv.pp(camera_name(c)), cfg.image_width(i), e))
            .collect::<Result<Vec<_>>>()?;
        let text = lora(vb.pp("text").pp("proj"), cfg.text_dim, cfg.text_dim)?;
        let joint = lora(vb.pp("state").pp("joint"), cfg.joint_dim, e)?;
        let gripper = lora(vb.pp("state").pp("gripper"), cfg.gripper_dim, e)?;
        let mut film = Film::new(vb.pp("fusion"), cfg.text_dim, cfg.film_hidden, e, cfg.rank)?;
        for l in [&mut film.l1, &mut film.l2] {
            let c = l.config().clone();
            let r = rank(c.d_in, c.d_out);
            if r != c.rank || cfg.bias_experts {
                let (w, b) = l.base();
                *l = LoraLinear::from_base(w.clone(), b.cloned(), r, cfg.bias_experts)?;
            }
        }
        let tv = vb.pp("temporal");
        let n = cfg.tokens_per_step();
        let pos = tv.get((cfg.context, e), "pos")?;
        let kinds = tv.get((n, e), "kinds")?;
        let ln = |vb: VarBuilder| -> Result<(Tensor, Tensor)> { Ok((vb.get(e, "weight")?, vb.get(e, "bias")?)) };
        let mut layers = Vec::new();
        for i in 0..cfg.layers {
            let lv = tv.pp("layers").pp(i);
            let mut attn = BlockCausalAttention::new(lv.pp("attn"), e, cfg.heads, n, rank(e, e))?;
            if cfg.bias_experts {
                for l in [&mut attn.q, &mut attn.v] {
                    let (w, b) = l.base();
                    *l = LoraLinear::from_base(w.clone(), b.cloned(), rank(e, e), true)?;
                }
            }
            layers.push(TemporalLayer {
                ln1: ln(lv.pp("ln1"))?,
                attn,
                ln2: ln(lv.pp("ln2"))?,
                fc1: Lin::new(lv.pp("fc1"), e, cfg.mlp, true)?,
                fc2: Lin::new(lv.pp("fc2"), cfg.mlp, e, true)?,
            });
        }
        let ln_f = ln(tv.pp("ln_f"))?;
        let hv = vb.pp("head");
        let (h, k, a) = (cfg.head_hidden, cfg.modes, cfg.gripper_head.mixture_dims(cfg.action_dim));
        let out = 2 * k * a + k + cfg.gripper_head.extra_outputs();
        let head = vec![lora(hv.pp("l1"), e, h)?, lora(hv.pp("l2"), h, h)?, lora(hv.pp("out"), h, out)?];
        let device = pos.device().clone();
        let tap = match cfg.tap_block {
            Some(n) => {
                let layers = cfg.clip.vision_config.num_hidden_layers;
                if n >= layers {
                    return Err(shape_err(
                        "policy",
                        format!("tap block {n}: the image tower has blocks 0..{}", layers - 1),
                    ));
                }
                let readout = cfg.clip.vision_config.readout;
                if !readout.is_class() {
                    return Err(shape_err(
                        "policy",
                        format!(
                            "tap block {n}: the tap path reads the class token, this encoder's readout is {}",
                            readout.name()
                        ),
                    ));
                }
                Some(TapBlocks::new(vb.pp("encoders").pp("clip"), &cfg.clip.vision_config, n, cfg.rank_clip)?)
            }
            None => None,
        };
        let norm = InputNorm::new(&cfg, &device)?;
        Ok(Policy {
            cfg,
            tap,
            vision,
            text,
            joint,
            gripper,
            film,
            pos,
            kinds,
            layers,
            ln_f,
            head,
            norm,
            temporal_trains: false,
            device,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every adapted layer, by sub-module, with its checkpoint name.
    pub fn groups(&self) -> Vec<GroupLayers<'_>> {
        let mut g: Vec<GroupLayers> =
            (0..SUBMODULES.len()).map(|group| GroupLayers { group, layers: vec![] }).collect();
        if let Some(tap) = &self.tap {
            let layers = tap.blocks.iter().flat_map(|b| [&b.q, &b.v]);
            for (n, l) in tap.layer_names().into_iter().zip(layers) {
                g[VISION].layers.push((n, l));
            }
        }
        for (c, l) in self.cfg.cameras.iter().zip(&self.vision) {
            g[VISION].layers.push((format!("vision.{}", camera_name(c)), l));
        }
        g[TEXT].layers.push(("text.proj".into(), &self.text));
        g[STATE].layers.push(("state.joint".into(), &self.joint));
        g[STATE].layers.push(("state.gripper".into(), &self.gripper));
        g[FUSION].layers.push(("fusion.l1".into(), &self.film.l1));
        g[FUSION].layers.push(("fusion.l2".into(), &self.film.l2));
        for (i, l) in self.layers.iter().enumerate() {
            g[TEMPORAL].layers.push((format!("temporal.layers.{i}.attn.q"), &l.attn.q));
            g[TEMPORAL].layers.push((format!("temporal.layers.{i}.attn.v"), &l.attn.v));
        }
        for (n, l) in ["l1", "l2", "out"].iter().zip(&self.head) {
            g[HEAD].layers.push((format!("head.{n}"), l));
        }
        g
    }

    /// Every adapted layer, mutable, in the order of [`Policy::groups`].
    pub fn lora_layers_mut(&mut self) -> Vec<(usize, &mut LoraLinear)> {
        let mut out: Vec<(usize, &mut LoraLinear)> = Vec::new();
        if let Some(tap) = &mut self.tap {
            for b in &mut tap.blocks {
                out.push((VISION, &mut b.q));
                out.push((VISION, &mut b.v));
            }
        }
        for l in &mut self.vision {
            out.push((VISION, l));
        }
        out.push((TEXT, &mut self.text));
        out.push((STATE, &mut self.joint));
        out.push((STATE, &mut self.gripper));
        out.push((FUSION, &mut self.film.l1));
        out.push((FUSION, &mut self.film.l2));
        for l in &mut self.layers {
            out.push((TEMPORAL, &mut l.attn.q));
            out.push((TEMPORAL, &mut l.attn.v));
        }
        for l in &mut self.head {
            out.push((HEAD, l));
        }
        out
    }

    /// Marks which sub-modules' base weights train (full fine-tuning) and which are frozen.
    pub fn set_base_trainable(&mut self, groups: &[usize]) {
        let on = |g: usize| groups.contains(&g);
        for (g, l) in self.lora_layers_mut() {
            l.train_base = on(g);
        }
        if let Some(tap) = &mut self.tap {
            tap.set_trainable(on(VISION));
        }
        let t = on(TEMPORAL);
        self.temporal_trains = t;
        for l in &mut self.layers {
            l.attn.k.trainable = t;
            l.attn.out.trainable = t;
            l.fc1.trainable = t;
            l.fc2.trainable = t;
        }
    }

    /// Experts per layer (one per task; the largest group's count after pruning).
    pub fn experts(&self) -> usize {
        self.experts_per_group().into_iter().max().unwrap_or(0)
    }

    /// Experts per layer of every sub-module (equal unless pruning removed some).
    pub fn experts_per_group(&self) -> Vec<usize> {
        self.groups().iter().map(|g| g.layers.first().map(|(_, l)| l.library.len()).unwrap_or(0)).collect()
    }

    /// Pruning: removes experts `removed` (library indices) from every layer of `group`.
    pub fn remove_experts(&mut self, group: usize, removed: &[usize]) -> Result<()> {
        for (g, l) in self.lora_layers_mut() {
            if g == group {
                l.library.remove_frozen(removed)?;
            }
        }
        Ok(())
    }

    /// Adds one expert to every adapted layer (A orthogonal to the layer's others, B = 0).
    pub fn add_experts(&mut self, seed: u64) -> Result<()> {
        for (i, (_, l)) in self.lora_layers_mut().into_iter().enumerate() {
            l.library.add_expert(seed.wrapping_add(i as u64 * 0x9E37_79B9))?;
        }
        Ok(())
    }

    /// Adds one expert to every adapted layer of the sub-modules `groups` only (the
    /// others keep their libraries); seeds as [`Policy::add_experts`].
    pub fn add_experts_in(&mut self, groups: &[usize], seed: u64) -> Result<()> {
        for (i, (g, l)) in self.lora_layers_mut().into_iter().enumerate() {
            if groups.contains(&g) {
                l.library.add_expert(seed.wrapping_add(i as u64 * 0x9E37_79B9))?;
            }
        }
        Ok(())
    }

    /// Makes every expert of every layer trainable (L2M's pool); returns their Vars
    /// ([`super::lora::ExpertLibrary::thaw_all`]).
    pub fn thaw_experts(&mut self) -> Result<Vec<Var>> {
        let mut vars = Vec::new();
        for (_, l) in self.lora_layers_mut() {
            vars.extend(l.library.thaw_all()?);
        }
        Ok(vars)
    }

    /// The trainable expert tensors (the newest expert of every layer).
    pub fn expert_vars(&mut self) -> Vec<Var> {
        self.lora_layers_mut().into_iter().flat_map(|(_, l)| l.library.trainable_vars()).collect()
    }

    /// Runs the policy on RAW inputs (standardised here, by `self.norm`): `c` holds the
    /// coefficients (B, M·D) or `None` when there are no experts; `dropout` draws the
    /// transformer's dropout masks (training only).
    pub fn forward(&self, x: &Inputs, c: Option<&Tensor>, mut dropout: Option<&mut SplitMix64>) -> Result<GmmOut> {
        let cfg = &self.cfg;
        let (b, t, _) = x.joint.dims3()?;
        if t > cfg.context {
            return Err(shape_err("policy", format!("{t} steps exceed the context of {}", cfg.context)));
        }
        if x.images.len() != cfg.cameras.len() {
            return Err(shape_err("policy", format!("{} cameras, expected {}", x.images.len(), cfg.cameras.len())));
        }
        let d = self.experts();
        let groups: Vec<Tensor> = match c {
            Some(c) if d > 0 => {
                (0..SUBMODULES.len()).map(|g| c.narrow(1, g * d, d)).collect::<candle_core::Result<_>>()?
            }
            _ => vec![Tensor::zeros((b, 1), DType::F32, &self.device)?; SUBMODULES.len()],
        };
        let e = cfg.embed;
        let norm = &self.norm;
        let text = self.text.forward(&norm.text(&x.text)?, &groups[TEXT])?; // (B, text_dim)
        let mut tokens = vec![
            self.joint.forward(&norm.joint(&x.joint)?, &groups[STATE])?,
            self.gripper.forward(&norm.gripper(&x.gripper)?, &groups[STATE])?,
        ];
        match (&self.tap, &x.taps) {
            (Some(tap), Some(taps)) => {
                // the vision group's coefficients, one row per (sample, step)
                let cv = &groups[VISION];
                let de = cv.dim(1)?;
                let cv = cv.unsqueeze(1)?.broadcast_as((b, t, de))?.contiguous()?.reshape((b * t, de))?;
                for (c, (l, tk)) in self.vision.iter().zip(taps).enumerate() {
                    let (_, _, s, h) = tk.dims4()?;
                    let pooled = tap.forward(&tk.reshape((b * t, s, h))?, &cv)?.reshape((b, t, h))?;
                    tokens.push(l.forward(&norm.image(c, &pooled)?, &groups[VISION])?);
                }
            }
            (Some(_), None) => {
                return Err(shape_err("policy", "the tap path needs the tapped tokens (cache --tap-block)"))
            }
            _ => {
                for (c, (l, im)) in self.vision.iter().zip(&x.images).enumerate() {
                    tokens.push(l.forward(&norm.image(c, &norm.view(c, im)?)?, &groups[VISION])?);
                }
            }
        }
        let n = tokens.len();
        let x0 = Tensor::stack(&tokens, 2)?; // (B, T, N, E)
                                             // the temporal sub-module's own tensors, detached while its base is frozen
        let own = |t: &Tensor| if self.temporal_trains { t.clone() } else { t.detach() };
        let ln = |x: &Tensor, (g, b): &(Tensor, Tensor)| layer_norm(x, &own(g), &own(b), 1e-5);
        let x0 = x0.broadcast_add(&own(&self.kinds).reshape((1, 1, n, e))?)?;
        let x0 = x0.broadcast_add(&own(&self.pos).narrow(0, 0, t)?.reshape((1, t, 1, e))?)?;
        let x0 = x0.reshape((b, t * n, e))?;
        let mut h = self.film.forward(&text, &x0, &groups[FUSION])?; // (B, T·N, E)
        for layer in &self.layers {
            let a = layer.attn.forward(&ln(&h, &layer.ln1)?, &groups[TEMPORAL])?;
            h = (h + drop(&a, cfg.dropout, dropout.as_deref_mut())?)?;
            let m = layer.fc2.forward(&gelu(&layer.fc1.forward(&ln(&h, &layer.ln2)?)?)?)?;
            h = (h + drop(&m, cfg.dropout, dropout.as_deref_mut())?)?;
        }
        let h = ln(&h, &self.ln_f)?;
        let j = h.reshape((b, t, n, e))?.narrow(2, 0, 1)?.squeeze(2)?; // joint tokens (B, T, E)
        let z = gelu(&self.head[0].forward(&j, &groups[HEAD])?)?;
        let z = gelu(&self.head[1].forward(&z, &groups[HEAD])?)?;
        let o = self.head[2].forward(&z, &groups[HEAD])?; // (B, T, 2KA + K [+ 1])
        let (k, a) = (cfg.modes, cfg.gripper_head.mixture_dims(cfg.action_dim));
        let means = o.narrow(D::Minus1, 0, k * a)?.reshape((b, t, k, a))?;
        let scales = o.narrow(D::Minus1, k * a, k * a)?.reshape((b, t, k, a))?;
        let logits = o.narrow(D::Minus1, 2 * k * a, k)?;
        let gripper = match cfg.gripper_head {
            GripperHead::Gmm => None,
            GripperHead::Logit => Some(o.narrow(D::Minus1, 2 * k * a + k, 1)?.squeeze(D::Minus1)?),
        };
        Ok(GmmOut { means, scales, logits, min_std: cfg.min_std, gripper })
    }

    /// Every tensor of the policy by checkpoint name: base weights (from `base`), every
    /// layer's experts.
    pub fn expert_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for g in self.groups() {
            for (name, l) in g.layers {
                for (n, t) in l.library.named_tensors() {
                    out.insert(format!("{name}.{n}"), t);
                }
            }
        }
        out
    }
}

fn drop(x: &Tensor, p: f64, rng: Option<&mut SplitMix64>) -> Result<Tensor> {
    match rng {
        Some(rng) => Ok(rng.dropout(x, p)?),
        None => Ok(x.clone()),
    }
}

/// `obs/agentview_rgb` → `agentview_rgb`: a camera's name inside tensor names.
pub fn camera_name(key: &str) -> String {
    key.rsplit('/').next().unwrap_or(key).replace('.', "_")
}

/// FiLM's output layer bias, (2·embed): gamma then beta.
pub const FILM_OUT_BIAS: &str = "fusion.l2.bias";

/// Seeded initialisation of every `Var` in `vm` (sorted by name, so it does not depend
/// on construction order or candle's RNG): biases 0, norm scales 1, everything else
/// normal with std 0.02 (CLIP's and GPT's initialisation). One exception: the gamma half
/// of FiLM's output bias ([`FILM_OUT_BIAS`]) starts at 1, so x' = gamma·x + beta starts
/// near the identity; with gamma ≈ 0 every token would start multiplied by ~0 and the
/// gradient reaching the tokens (and the encoders behind them) would start at ~0.
pub fn init_vars(vm: &VarMap, seed: u64) -> Result<()> {
    let data = vm.data().lock().map_err(|_| shape_err("init", "var map lock poisoned"))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = SplitMix64::new(seed);
    for name in names {
        let v = &data[name];
        let shape = v.shape().clone();
        let is_norm = name.contains("ln") || name.contains("norm") || name.contains("layrnorm");
        let t = if name == FILM_OUT_BIAS {
            let n = shape.elem_count();
            let gamma_beta: Vec<f32> = (0..n).map(|i| if i < n / 2 { 1.0 } else { 0.0 }).collect();
            Tensor::from_vec(gamma_beta, shape, v.device())?.to_dtype(v.dtype())?
        } else if name.ends_with(".bias") {
            Tensor::zeros(shape, v.dtype(), v.device())?
        } else if is_norm && name.ends_with(".weight") {
            Tensor::ones(shape, v.dtype(), v.device())?
        } else {
            (rng.normal_tensor(shape, v.dtype(), v.device())? * 0.02)?
        };
        v.set(&t)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embed::readout::Readout;
    use crate::learn::gmm::ActionChoice;

    fn grid_cfg() -> PolicyConfig {
        let mut cfg = PolicyConfig::cpu(vec!["obs/agentview_rgb".into(), "obs/eye_in_hand_rgb".into()]);
        cfg.clip.vision_config.readout = Readout::Grid(2);
        cfg.image_dim = cfg.clip.vision_config.embedding_dim();
        cfg.class_token_cameras = vec!["obs/agentview_rgb".into()];
        cfg
    }

    /// A class-token camera's token and router input read its embedding's first
    /// `hidden_size` values only; the other camera reads its whole grid.
    #[test]
    fn a_class_token_camera_reads_only_the_class_token() {
        let dev = Device::Cpu;
        let cfg = grid_cfg();
        let hidden = cfg.clip.vision_config.hidden_size;
        assert_eq!(cfg.router_input(), hidden + 5 * hidden + cfg.text_dim + cfg.joint_dim + cfg.gripper_dim);
        let vm = candle_nn::VarMap::new();
        let policy = Policy::new(cfg.clone(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).expect("policy");
        init_vars(&vm, 3).expect("init");
        assert_eq!(policy.vision[0].config().d_in, hidden);
        assert_eq!(policy.vision[1].config().d_in, cfg.image_dim);
        let mut rng = crate::rng::SplitMix64::new(4);
        let (b, t) = (2, 3);
        let mut draw = |shape: &[usize]| rng.normal_tensor(shape, DType::F32, &dev).expect("x");
        let x = Inputs {
            images: vec![draw(&[b, t, cfg.image_dim]), draw(&[b, t, cfg.image_dim])],
            taps: None,
            text: draw(&[b, cfg.text_dim]),
            joint: draw(&[b, t, cfg.joint_dim]),
            gripper: draw(&[b, t, cfg.gripper_dim]),
        };
        // camera `c`'s embedding from value `from` on replaced by other values
        let changed = |x: &Inputs, c: usize, from: usize| -> Inputs {
            let mut y = x.clone();
            let keep = x.images[c].narrow(2, 0, from).expect("keep");
            let other = (x.images[c].narrow(2, from, cfg.image_dim - from).expect("rest") + 1.5).expect("other");
            y.images[c] = Tensor::cat(&[&keep, &other], 2).expect("cat");
            y
        };
        let means = |x: &Inputs| -> Vec<f32> {
            policy.forward(x, None, None).expect("forward").means.flatten_all().and_then(|m| m.to_vec1()).expect("m")
        };
        let mask = Tensor::ones((b, t), DType::F32, &dev).expect("mask");
        let router = |x: &Inputs| -> Vec<f32> {
            let r = x.router_input(&mask, &policy.norm).expect("router input");
            r.flatten_all().and_then(|r| r.to_vec1()).expect("r")
        };
        let base = means(&x);
        assert_eq!(router(&x).len(), b * cfg.router_input());
        // the agentview cells are not read, its class token and the eye-in-hand cells are
        assert_eq!(means(&changed(&x, 0, hidden)), base);
        assert_eq!(router(&changed(&x, 0, hidden)), router(&x));
        assert_ne!(means(&changed(&x, 0, hidden - 1)), base);
        assert_ne!(means(&changed(&x, 1, hidden)), base);
        assert_ne!(router(&changed(&x, 1, hidden)), router(&x));
    }

    /// A logit gripper head: one output beside a mixture over the arm's six dimensions,
    /// the action's last value ±1, the field kept through the configuration's JSON.
    #[test]
    fn a_logit_gripper_head_adds_one_output() {
        let dev = Device::Cpu;
        let mut cfg = PolicyConfig::cpu(vec!["obs/agentview_rgb".into()]);
        assert!(!serde_json::to_string(&cfg).expect("json").contains("gripper_head"));
        cfg.gripper_head = GripperHead::Logit;
        let text = serde_json::to_string(&cfg).expect("json");
        assert!(text.contains(r#""gripper_head":"logit""#), "{text}");
        assert_eq!(serde_json::from_str::<PolicyConfig>(&text).expect("back"), cfg);
        let vm = candle_nn::VarMap::new();
        let policy = Policy::new(cfg.clone(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).expect("policy");
        init_vars(&vm, 3).expect("init");
        let (k, a) = (cfg.modes, cfg.action_dim);
        assert_eq!(policy.head[2].config().d_out, 2 * k * (a - 1) + k + 1);
        let mut rng = crate::rng::SplitMix64::new(5);
        let (b, t) = (2, 3);
        let mut draw = |shape: &[usize]| rng.normal_tensor(shape, DType::F32, &dev).expect("x");
        let x = Inputs {
            images: vec![draw(&[b, t, cfg.image_dim])],
            taps: None,
            text: draw(&[b, cfg.text_dim]),
            joint: draw(&[b, t, cfg.joint_dim]),
            gripper: draw(&[b, t, cfg.gripper_dim]),
        };
        let out = policy.forward(&x, None, None).expect("forward");
        assert_eq!(out.means.dims(), [b, t, k, a - 1]);
        assert_eq!(out.gripper.as_ref().map(|g| g.dims().to_vec()), Some(vec![b, t]));
        let act: Vec<Vec<f32>> = out.action(t - 1, ActionChoice::Mode, None).and_then(|a| Ok(a.to_vec2()?)).expect("a");
        assert!(act.iter().all(|row| row.len() == a && row[a - 1].abs() == 1.0), "{act:?}");
        let actions = draw(&[b, t, a]);
        let nll = out.nll(&actions, &Tensor::ones((b, t), DType::F32, &dev).expect("mask")).expect("nll");
        assert!(nll.to_scalar::<f32>().expect("scalar").is_finite());
    }

    #[test]
    fn class_token_cameras_are_checked_and_kept_in_the_configuration() {
        let cfg = grid_cfg();
        let text = serde_json::to_string(&cfg).expect("json");
        assert_eq!(serde_json::from_str::<PolicyConfig>(&text).expect("back"), cfg);
        let plain = PolicyConfig::cpu(vec!["obs/agentview_rgb".into()]);
        assert!(!serde_json::to_string(&plain).expect("json").contains("class_token_cameras"));
        let mut unknown = cfg.clone();
        unknown.class_token_cameras = vec!["obs/wrist".into()];
        assert!(unknown.check_class_token_cameras().unwrap_err().contains("obs/wrist"));
        let mut class = cfg.clone();
        class.clip.vision_config.readout = Readout::Class;
        class.image_dim = class.clip.vision_config.embedding_dim();
        assert!(class.check_class_token_cameras().unwrap_err().contains("grid readout"));
        let dev = Device::Cpu;
        assert!(Policy::new(class, VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev)).is_err());
    }
}
