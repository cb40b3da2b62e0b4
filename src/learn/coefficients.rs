//! The experts' coefficients (B, M·D) of every method, one rule per method for training
//! and for the runtime alike ([`Rule`]): DMPEL's router (top-k per sub-module),
//! SeqFT-LoRA's all-ones, TAIL's one-hot at the oracle task slot, IsCiL's one-hot at the
//! skill (its task in training, the nearest prototype's at inference), L2M's one-hot at
//! the modulator whose key is most similar to the state-token query.
//!
//! The runtime ([`super::runtime`]) and the lifelong trainer both build their
//! coefficients here; this module knows neither of them.

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};

use super::checkpoint::PolicyMeta;
use super::data::Batch;
use super::iscil::{self, Skills};
use super::l2m::{self, Keys};
use super::method::Method;
use super::policy::{Policy, SUBMODULES};
use super::router::{top_k_sizes, Router};
use crate::rng::SplitMix64;

/// Where a method's coefficients come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// No experts: no coefficients.
    NoExperts,
    /// DMPEL: the router, top-k per sub-module.
    Routed,
    /// SeqFT-LoRA: one LoRA set shared by all tasks, every coefficient 1.
    AllOnes,
    /// TAIL (both forms): one-hot at the oracle task slot.
    TaskOneHot,
    /// IsCiL: one-hot at the skill; in training the task's own, at inference the skill
    /// of the nearest prototype (no task id).
    SkillOneHot,
    /// L2M: one-hot at the retrieved modulator (no task id).
    Modulator,
}

impl Rule {
    /// The rule of a method while it trains.
    pub fn of_method(method: Method) -> Rule {
        match method {
            Method::Dmpel => Rule::Routed,
            Method::SeqftLora => Rule::AllOnes,
            Method::Tail | Method::TailPaper => Rule::TaskOneHot,
            Method::Iscil => Rule::SkillOneHot,
            Method::L2m => Rule::Modulator,
            Method::SeqftFull
            | Method::SeqftFrozen
            | Method::Er
            | Method::Ewc
            | Method::Packnet
            | Method::Multitask => Rule::NoExperts,
        }
    }

    /// The rule a checkpoint's description records (`policy.json`: its experts, L2M's
    /// keys, IsCiL's prototypes, the `oracle` and `fixed_coefficients` flags).
    pub fn of_checkpoint(meta: &PolicyMeta) -> Rule {
        if meta.experts == 0 {
            Rule::NoExperts
        } else if meta.l2m.is_some() {
            Rule::Modulator
        } else if !meta.iscil_prototypes.is_empty() {
            Rule::SkillOneHot
        } else if meta.oracle {
            Rule::TaskOneHot
        } else if meta.fixed_coefficients {
            Rule::AllOnes
        } else {
            Rule::Routed
        }
    }
}

/// L2M on a batch: the query of every window, the modulator it retrieves, and the
/// coefficients (one-hot at it in the pool's groups).
pub fn l2m_choice(policy: &Policy, keys: &Keys, batch: &Batch) -> anyhow::Result<(Tensor, Vec<usize>, Tensor)> {
    let steps = policy.cfg.router_window.mask(&batch.mask)?;
    let q = l2m::query(policy, &batch.inputs, &steps)?;
    let chosen = keys.select(&q)?;
    let c = l2m::coefficients(&chosen, &policy.experts_per_group(), batch.mask.device())?;
    Ok((q, chosen, c))
}

/// Training coefficients of a batch under `method`'s rule: (what the policy sees, the
/// clean coefficients). DMPEL's router sees dropout when `dropout` is given, and the
/// clean coefficients (what replay stores) come second; L2M needs the policy and its keys.
pub fn coefficients(
    method: Method,
    router: Option<&Router>,
    l2m: Option<(&Policy, &Keys)>,
    batch: &Batch,
    d: usize,
    dropout: Option<&mut SplitMix64>,
) -> anyhow::Result<(Option<Tensor>, Option<Tensor>)> {
    let dev = batch.mask.device();
    match Rule::of_method(method) {
        Rule::Modulator => {
            let (policy, keys) = l2m.context("L2M needs the policy and its keys")?;
            Ok((Some(l2m_choice(policy, keys, batch)?.2), None))
        }
        Rule::Routed => {
            let router = router.context("DMPEL needs a router")?;
            // the clean coefficients are what replay stores; training sees them after dropout
            let clean = router.forward(&batch.router_input, None)?; // (B, M·D), top-k
            let train = match dropout {
                Some(rng) => rng.drop_entries(&clean, router.config().dropout)?,
                None => clean.clone(),
            };
            Ok((Some(train), Some(clean)))
        }
        Rule::AllOnes => Ok((Some(all_ones(batch.slots.len(), d, dev)?), None)),
        // in training IsCiL's skill is its task's: the slot, as TAIL's
        Rule::TaskOneHot | Rule::SkillOneHot => Ok((Some(one_hot(&batch.slots, d, dev)?), None)),
        Rule::NoExperts => Ok((None, None)),
    }
}

/// Coefficients for inference (the runtime): the checkpoint's rule without dropout;
/// IsCiL's from the skill retrieved by `skills` (the checkpoint's prototypes); L2M's from
/// the modulator whose key is most similar to the query (`l2m`: the keys and the query
/// of [`l2m::query`]); TAIL's at `slot`; DMPEL's router with `top_k` (None: its own k).
pub fn inference_coefficients(
    meta: &PolicyMeta,
    router: Option<&Router>,
    skills: Option<&Skills>,
    l2m: Option<(&Keys, &Tensor)>,
    r: &Tensor,
    slot: usize,
    top_k: Option<usize>,
) -> anyhow::Result<Option<Tensor>> {
    let d = meta.experts;
    let m = SUBMODULES.len();
    match Rule::of_checkpoint(meta) {
        Rule::NoExperts => Ok(None),
        Rule::Modulator => {
            let (keys, q) = l2m.context("an L2M checkpoint's coefficients need its keys and the query")?;
            let sizes = if meta.experts_per_group.is_empty() { vec![d; m] } else { meta.experts_per_group.clone() };
            Ok(Some(l2m::coefficients(&keys.select(q)?, &sizes, r.device())?))
        }
        Rule::SkillOneHot => {
            let s = skills.context("an IsCiL checkpoint's coefficients need its prototypes")?;
            Ok(Some(one_hot(&s.retrieve(&iscil::context(r, &meta.policy)?)?, d, r.device())?))
        }
        Rule::TaskOneHot => Ok(Some(one_hot(&[slot], d, r.device())?)),
        Rule::AllOnes => Ok(Some(all_ones(1, d, r.device())?)),
        Rule::Routed => {
            let router = router.context("checkpoint has routed experts but no router")?;
            let k = top_k.unwrap_or(router.config().top_k);
            let s = router.scores(r)?;
            Ok(Some(top_k_sizes(&s, &router.config().group_sizes(), k)?))
        }
    }
}

/// Coefficients (B, M·D), every one 1.
fn all_ones(b: usize, d: usize, dev: &Device) -> anyhow::Result<Tensor> {
    Ok(Tensor::ones((b, SUBMODULES.len() * d), DType::F32, dev)?)
}

/// Coefficients (B, M·D) one-hot at each sample's expert `experts[i]` in every sub-module.
pub fn one_hot(experts: &[usize], d: usize, dev: &Device) -> anyhow::Result<Tensor> {
    let m = SUBMODULES.len();
    let mut v = vec![0f32; experts.len() * m * d];
    for (i, &e) in experts.iter().enumerate() {
        if e >= d {
            bail!("task slot {e} has no expert (the library has {d})");
        }
        for g in 0..m {
            v[i * m * d + g * d + e] = 1.0;
        }
    }
    Ok(Tensor::from_vec(v, (experts.len(), m * d), dev)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_hot_marks_the_expert_in_every_submodule() {
        let c = one_hot(&[1, 0], 2, &Device::Cpu).unwrap();
        let v: Vec<Vec<f32>> = c.to_vec2().unwrap();
        let m = SUBMODULES.len();
        assert_eq!(v[0], [0.0, 1.0].repeat(m));
        assert_eq!(v[1], [1.0, 0.0].repeat(m));
        assert!(one_hot(&[2], 2, &Device::Cpu).is_err(), "a slot past the library");
    }

    #[test]
    fn a_method_has_coefficients_exactly_when_it_trains_experts() {
        use clap::ValueEnum;
        for &m in Method::value_variants() {
            assert_eq!(Rule::of_method(m) != Rule::NoExperts, m.uses_experts(), "{}", m.name());
        }
        assert_eq!(Rule::of_method(Method::Tail), Rule::TaskOneHot);
        assert_eq!(Rule::of_method(Method::TailPaper), Rule::TaskOneHot);
    }
}
