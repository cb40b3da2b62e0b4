//! Checkpoints: a folder per checkpoint, weights as safetensors, configuration as JSON,
//! written under a temporary name and renamed.
//!
//! - A pretrained policy (`dmpel-learn pretrain`): `config.json` (`format`
//!   `dmpel.policy`, the CLIP configuration under `clip`, the policy's under `policy`),
//!   `model.safetensors` (the encoders under `encoders.clip.`, then the policy) and
//!   `tokenizer.json`. This is the layout `cache-embeddings --weights` reads.
//! - A lifelong checkpoint (after a task, or an evaluated epoch): `policy.json`
//!   ([`PolicyMeta`]) and `policy.safetensors` (base weights, every expert, the router,
//!   L2M's keys).
//!   The frozen encoders stay in the pretrained checkpoint it names.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::l2m::{Keys, L2mConfig};
use super::lora::Expert;
use super::policy::{Policy, PolicyConfig};
use super::router::{Router, RouterConfig};
use crate::embed::preprocess::ImageSize;
use crate::embed::StoreDType;

pub const POLICY_JSON: &str = "policy.json";
pub const POLICY_WEIGHTS: &str = "policy.safetensors";
pub const LIFELONG_FORMAT: &str = "dmpel.lifelong-policy";

/// The `config.json` of a pretrained policy.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PretrainedConfig {
    pub format: String,
    pub clip: crate::embed::clip::ClipConfig,
    pub policy: PolicyConfig,
    /// How frames reach the image tower (what caches must be computed with).
    pub image_size: ImageSize,
    /// Row order of the frames it was trained on (`opengl` for LIBERO).
    #[serde(default = "opengl")]
    pub image_convention: String,
    pub tasks: Vec<String>,
}

fn opengl() -> String {
    "opengl".into()
}

fn f16_store() -> StoreDType {
    StoreDType::F16
}

/// What a lifelong checkpoint is.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub format: String,
    pub method: String,
    pub policy: PolicyConfig,
    /// Experts per adapted layer (the largest sub-module's count).
    pub experts: usize,
    /// Experts per layer of each sub-module when pruning made them differ; empty: all `experts`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub experts_per_group: Vec<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub router: Option<RouterConfig>,
    /// Coefficients are one-hot at the oracle slot (TAIL), not routed.
    #[serde(default)]
    pub oracle: bool,
    /// One-LoRA-set sequential fine-tuning: every coefficient is 1.
    #[serde(default)]
    pub fixed_coefficients: bool,
    /// PackNet: the mask files of tasks 0, 1, … (absolute paths, in the run folder); the
    /// runtime shows task i the weights of tasks ≤ i ([`super::packnet`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub packnet_masks: Vec<PathBuf>,
    /// IsCiL: the prototype files of skills 0, 1, … (absolute paths, in the run folder);
    /// the runtime retrieves the skill of the nearest prototype ([`super::iscil`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub iscil_prototypes: Vec<PathBuf>,
    /// TAIL as the paper defines it: the full copies of state encoder, fusion and head
    /// of tasks 0, 1, … (absolute paths, in the run folder); the runtime loads the slot's
    /// ([`super::tail`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tail_copies: Vec<PathBuf>,
    /// L2M: the sizes of the modulators' keys (`l2m.keys` in `policy.safetensors`); the
    /// runtime retrieves the modulator of the most similar key ([`super::l2m`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l2m: Option<L2mConfig>,
    /// The pretrained checkpoint holding the frozen encoders (absolute path) and the
    /// SHA-256 of its weights.
    pub encoder: PathBuf,
    pub encoder_sha256: String,
    pub image_size: ImageSize,
    #[serde(default = "opengl")]
    pub image_convention: String,
    /// Storage type of the caches it trained on: the runtime rounds its embeddings alike.
    #[serde(default = "f16_store")]
    pub cache_dtype: StoreDType,
    /// Lifelong slot of the last task trained, and the instructions of every slot so far.
    pub slot: usize,
    pub instructions: Vec<String>,
}

fn write_dir(dir: &Path, files: impl FnOnce(&Path) -> anyhow::Result<()>) -> anyhow::Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("{}: cannot create", parent.display()))?;
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("checkpoint");
    let tmp = crate::atomic::temp_dir(parent, &format!(".{name}."), ".tmp")?;
    files(tmp.path())?;
    tmp.ordinary_modes().with_context(|| format!("{}: cannot set modes", tmp.path().display()))?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("{}: cannot replace", dir.display()))?;
    }
    let (tmp, _lock) = tmp.keep();
    std::fs::rename(&tmp, dir).with_context(|| format!("{}: cannot rename into place", dir.display()))?;
    Ok(())
}

/// Every base tensor of the var map by name.
pub fn varmap_tensors(vm: &VarMap) -> anyhow::Result<HashMap<String, Tensor>> {
    let data = vm.data().lock().map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect())
}

/// Sets every var of `vm` from `tensors` (names must all be there, shapes equal).
pub fn load_varmap(vm: &VarMap, tensors: &HashMap<String, Tensor>, file: &Path) -> anyhow::Result<()> {
    let data = vm.data().lock().map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    for (name, var) in data.iter() {
        let t = tensors.get(name).with_context(|| format!("{}: no tensor `{name}`", file.display()))?;
        if t.dims() != var.dims() {
            bail!("{}: tensor `{name}` is {:?}, the policy expects {:?}", file.display(), t.dims(), var.dims());
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// A policy with its var map (base weights as `Var`s), router and L2M's keys.
pub struct Loaded {
    pub varmap: VarMap,
    pub policy: Policy,
    pub router: Option<Router>,
    pub keys: Option<Keys>,
}

/// A fresh policy of `cfg` on a new var map (weights as constructed; call
/// [`super::policy::init_vars`] or load them).
pub fn build(cfg: &PolicyConfig, device: &Device) -> anyhow::Result<(VarMap, Policy)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let policy = Policy::new(cfg.clone(), vb)?;
    Ok((vm, policy))
}

pub fn read_pretrained_config(dir: &Path) -> anyhow::Result<PretrainedConfig> {
    let p = dir.join(crate::embed::CONFIG_FILE);
    let text = std::fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?;
    let c: PretrainedConfig =
        serde_json::from_str(&text).with_context(|| format!("{}: not a policy config", p.display()))?;
    if c.format != crate::embed::POLICY_FORMAT {
        bail!("{}: format is `{}`, expected `{}`", p.display(), c.format, crate::embed::POLICY_FORMAT);
    }
    Ok(c)
}

/// Loads the policy part of a pretrained checkpoint (no experts, no router); with
/// `tap_block`, the image tower's blocks from it on join the policy (the tap path).
pub fn load_pretrained(
    dir: &Path,
    device: &Device,
    tap_block: Option<usize>,
) -> anyhow::Result<(PretrainedConfig, Loaded)> {
    let mut cfg = read_pretrained_config(dir)?;
    cfg.policy.tap_block = tap_block;
    let w = dir.join(crate::embed::WEIGHTS_FILE);
    let tensors =
        candle_core::safetensors::load(&w, device).with_context(|| format!("{}: cannot read", w.display()))?;
    let (varmap, policy) = build(&cfg.policy, device)?;
    load_varmap(&varmap, &tensors, &w)?;
    Ok((cfg, Loaded { varmap, policy, router: None, keys: None }))
}

pub fn read_meta(dir: &Path) -> anyhow::Result<PolicyMeta> {
    let p = dir.join(POLICY_JSON);
    let text = std::fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?;
    let m: PolicyMeta = serde_json::from_str(&text).with_context(|| format!("{}: not a policy file", p.display()))?;
    if m.format != LIFELONG_FORMAT {
        bail!("{}: format is `{}`, expected `{LIFELONG_FORMAT}`", p.display(), m.format);
    }
    Ok(m)
}

/// Loads a lifelong checkpoint: base weights, every expert (frozen), the router.
pub fn load_lifelong(dir: &Path, device: &Device) -> anyhow::Result<(PolicyMeta, Loaded)> {
    let meta = read_meta(dir)?;
    let w = dir.join(POLICY_WEIGHTS);
    let tensors =
        candle_core::safetensors::load(&w, device).with_context(|| format!("{}: cannot read", w.display()))?;
    let (varmap, mut policy) = build(&meta.policy, device)?;
    load_varmap(&varmap, &tensors, &w)?;
    let names: Vec<String> =
        policy.groups().into_iter().flat_map(|g| g.layers.into_iter().map(|(n, _)| n)).collect::<Vec<_>>();
    for (name, (group, layer)) in names.iter().zip(policy.lora_layers_mut()) {
        let n = meta.experts_per_group.get(group).copied().unwrap_or(meta.experts);
        for j in 0..n {
            let get = |part: &str| -> anyhow::Result<Tensor> {
                let key = format!("{name}.experts.{j}.{part}");
                tensors.get(&key).cloned().with_context(|| format!("{}: no tensor `{key}`", w.display()))
            };
            let bias = if layer.config().bias_experts { Some(get("bias")?) } else { None };
            layer.library.push_frozen(Expert { a: get("a")?, b: get("b")?, bias })?;
        }
    }
    let router = match &meta.router {
        Some(rc) => {
            let rt: HashMap<String, Tensor> = tensors
                .iter()
                .filter_map(|(k, v)| k.strip_prefix("router.").map(|s| (s.to_string(), v.clone())))
                .collect();
            Some(Router::load(VarBuilder::from_tensors(rt, DType::F32, device), rc.clone())?)
        }
        None => None,
    };
    let keys = match &meta.l2m {
        Some(c) => Some(Keys::load(&tensors, c).with_context(|| format!("{}: L2M's keys", w.display()))?),
        None => None,
    };
    Ok((meta, Loaded { varmap, policy, router, keys }))
}

/// Writes a lifelong checkpoint folder atomically.
pub fn save_lifelong(dir: &Path, meta: &PolicyMeta, loaded: &Loaded) -> anyhow::Result<()> {
    let mut tensors = varmap_tensors(&loaded.varmap)?;
    for (k, v) in loaded.policy.expert_tensors() {
        tensors.insert(k, v);
    }
    if let Some(r) = &loaded.router {
        for (k, v) in r.named_vars() {
            tensors.insert(format!("router.{k}"), v.as_tensor().clone());
        }
    }
    if let Some(keys) = &loaded.keys {
        for (k, v) in keys.named_vars() {
            tensors.insert(format!("{}{k}", super::l2m::PREFIX), v.as_tensor().clone());
        }
    }
    let json = serde_json::to_string_pretty(meta)?;
    write_dir(dir, |tmp| {
        candle_core::safetensors::save(&tensors, tmp.join(POLICY_WEIGHTS))?;
        std::fs::write(tmp.join(POLICY_JSON), json)?;
        Ok(())
    })
}

/// Writes a pretrained checkpoint folder atomically: encoders + policy, config, tokenizer.
pub fn save_pretrained(
    dir: &Path,
    cfg: &PretrainedConfig,
    tensors: &HashMap<String, Tensor>,
    tokenizer: &Path,
) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(cfg)?;
    write_dir(dir, |tmp| {
        candle_core::safetensors::save(tensors, tmp.join(crate::embed::WEIGHTS_FILE))?;
        std::fs::write(tmp.join(crate::embed::CONFIG_FILE), json)?;
        std::fs::copy(tokenizer, tmp.join(crate::embed::TOKENIZER_FILE))?;
        Ok(())
    })
}
