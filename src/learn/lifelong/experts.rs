//! What a method trains at a new task: its new experts (and L2M's pool and keys), DMPEL's
//! grown or rebuilt router, and the vars the trainer moves; parameter counts.

use anyhow::Context;
use candle_core::{DType, Device, Var};

use super::config::{LifelongConfig, Method, RouterGrowth};
use super::Ctx;
use crate::learn::checkpoint::{varmap_tensors, Loaded, PolicyMeta};
use crate::learn::l2m::{self, Keys, L2mConfig};
use crate::learn::packnet::{self, PackNet, Trains};
use crate::learn::policy::{Policy, SUBMODULES};
use crate::learn::router::{Router, RouterConfig};
use crate::learn::tail;
use crate::learn::train::ElementMask;

/// The seed of every random draw of the task at position `slot` (resumption: a task's
/// draws depend on (seed, slot) only).
pub fn task_seed(seed: u64, slot: usize) -> u64 {
    seed ^ (slot as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// This task's experts: DMPEL, TAIL and IsCiL a new one in every adapted layer,
/// tail-paper in its adapted sub-modules plus a fresh copy of state, fusion and head,
/// L2M its whole pool (once) and keys, SeqFT-LoRA its one set (thawed again after the
/// first task).
pub fn add_experts(ctx: &Ctx, st: &mut Loaded, meta: &mut PolicyMeta, seed: u64) -> anyhow::Result<()> {
    let dev = &ctx.dev;
    match ctx.cfg.method {
        Method::Dmpel | Method::Tail | Method::Iscil => st.policy.add_experts(seed)?,
        Method::TailPaper => {
            st.policy.add_experts_in(&tail::ADAPTED, seed)?;
            // this task's copy of state, fusion and head starts from the pretrained weights
            let w = meta.encoder.join(crate::embed::WEIGHTS_FILE);
            let pre =
                candle_core::safetensors::load(&w, dev).with_context(|| format!("{}: cannot read", w.display()))?;
            tail::set_vars(&tail::copied_vars(&st.varmap)?, &pre, &w)?;
        }
        Method::L2m => {
            // the whole pool before the first task; later tasks train the same pool
            if st.policy.experts() == 0 {
                for j in 0..l2m::POOL {
                    st.policy
                        .add_experts_in(&l2m::ADAPTED, seed ^ (j as u64 + 1).wrapping_mul(0x2545_F491_4F6C_DD1D))?;
                }
            }
            if st.keys.is_none() {
                st.keys = Some(Keys::new(&L2mConfig::new(&st.policy.cfg), seed ^ 0x4c32_4d4b, dev)?);
            }
            meta.l2m = st.keys.as_ref().map(Keys::config);
        }
        Method::SeqftLora => {
            if st.policy.experts() == 0 {
                st.policy.add_experts(seed)?;
            } else {
                for (_, l) in st.policy.lora_layers_mut() {
                    l.library.thaw_last()?;
                }
            }
        }
        Method::SeqftFull | Method::SeqftFrozen | Method::Er | Method::Ewc | Method::Packnet | Method::Multitask => {}
    }
    Ok(())
}

/// DMPEL's router for a task whose libraries hold `d` experts: the previous one grown
/// by an output per sub-module (`grow`), or a new one (the first task, `rebuild`).
pub fn set_router(cfg: &LifelongConfig, st: &mut Loaded, d: usize, seed: u64, dev: &Device) -> anyhow::Result<()> {
    let input = st.policy.cfg.router_input();
    let router = match (st.router.take(), cfg.router_growth) {
        (Some(mut r), RouterGrowth::Grow) => {
            r.grow()?;
            r
        }
        _ => {
            let mut rc = RouterConfig::new(input, SUBMODULES.len(), d);
            rc.set_sizes(st.policy.experts_per_group());
            rc.top_k = cfg.top_k;
            rc.dropout = cfg.router_dropout;
            let r = Router::new(rc, seed ^ 0x524f_5554, DType::F32, dev)?;
            if cfg.router_growth == RouterGrowth::Rebuild {
                r.set_last_bias_for_uniform(cfg.top_k)?;
            }
            r
        }
    };
    st.router = Some(router);
    Ok(())
}

/// What the trainer moves during a task.
pub struct Trainable {
    /// Base weights, experts (L2M: the whole pool and the keys).
    pub vars: Vec<Var>,
    /// DMPEL's router (its own learning-rate scale).
    pub router: Vec<Var>,
    /// PackNet: only these elements of its vars.
    pub masks: Vec<ElementMask>,
    /// The trained base vars by name (EWC's penalty and consolidation).
    pub base: Vec<(String, Var)>,
    /// Trainable parameters (PackNet: elements).
    pub count: usize,
}

/// The trainable vars of the task at position `slot` (PackNet: only the free elements
/// of its masked tensors, and the shared parameters when `shared` gives them to this task).
pub fn trainable(
    method: Method,
    st: &mut Loaded,
    pack: Option<&PackNet>,
    shared: packnet::Shared,
    slot: usize,
) -> anyhow::Result<Trainable> {
    let mut vars: Vec<Var> = Vec::new();
    let base = named_base(st, method.base_groups())?;
    let mut masks: Vec<ElementMask> = Vec::new();
    if let Some(p) = pack.filter(|_| method == Method::Packnet) {
        if p.tasks() != slot {
            anyhow::bail!("PackNet: {} task masks before task {slot}", p.tasks());
        }
        let named = packnet::masked_vars(&st.varmap)?;
        masks = p.element_masks(&named, Trains::Free)?;
        vars.extend(named.into_iter().map(|(_, v)| v));
        if shared.trains(slot) {
            vars.extend(packnet::shared_vars(&st.varmap)?.into_iter().map(|(_, v)| v));
        }
    } else {
        vars.extend(base.iter().map(|(_, v)| v.clone()));
    }
    if method == Method::L2m {
        // the whole pool (the newest experts too: none is left newest) and the keys
        vars.extend(st.policy.thaw_experts()?);
        vars.extend(st.keys.as_ref().context("L2M's keys")?.named_vars().into_iter().map(|(_, v)| v));
    }
    vars.extend(st.policy.expert_vars());
    let router: Vec<Var> =
        st.router.as_ref().map(|r| r.named_vars().into_iter().map(|(_, v)| v).collect()).unwrap_or_default();
    let count: usize = if masks.is_empty() {
        vars.iter().chain(&router).map(|v| v.elem_count()).sum()
    } else {
        let masked: Vec<_> = masks.iter().map(|m| m.var().as_tensor().id()).collect();
        let whole: usize = vars.iter().filter(|v| !masked.contains(&v.as_tensor().id())).map(|v| v.elem_count()).sum();
        masks.iter().map(ElementMask::count).sum::<candle_core::Result<usize>>()?
            + whole
            + router.iter().map(|v| v.elem_count()).sum::<usize>()
    };
    Ok(Trainable { vars, router, masks, base, count })
}

/// Every parameter: base weights, experts, router, L2M's keys.
pub fn total_params(st: &Loaded) -> anyhow::Result<usize> {
    let base: usize = varmap_tensors(&st.varmap)?.values().map(|t| t.elem_count()).sum();
    let experts: usize = st.policy.expert_tensors().values().map(|t| t.elem_count()).sum();
    let router: usize =
        st.router.as_ref().map(|r| r.named_vars().iter().map(|(_, v)| v.elem_count()).sum()).unwrap_or(0);
    let keys: usize = st.keys.as_ref().map(|k| k.named_vars().iter().map(|(_, v)| v.elem_count()).sum()).unwrap_or(0);
    Ok(base + experts + router + keys)
}

/// Records the policy's library sizes in its checkpoint description.
pub fn set_experts(meta: &mut PolicyMeta, policy: &Policy) {
    let sizes = policy.experts_per_group();
    meta.experts = policy.experts();
    meta.experts_per_group = if sizes.iter().all(|&n| n == meta.experts) { Vec::new() } else { sizes };
}

/// The base vars of the sub-modules in `groups`, sorted by name.
pub fn named_base(st: &Loaded, groups: &[usize]) -> anyhow::Result<Vec<(String, Var)>> {
    let data = st.varmap.data().lock().map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| {
            let g = n.split('.').next().unwrap_or("");
            // the image tower's tensors (tap path) belong to the vision sub-module
            let g = if g == "encoders" { "vision" } else { g };
            SUBMODULES.iter().position(|s| *s == g).is_some_and(|gi| groups.contains(&gi))
        })
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}
