//! The baselines' own steps around a task's epochs: ER's memory and what it would
//! store, IsCiL's prototypes, tail-paper's copy of state, fusion and head, L2M's
//! retrieval counts and storage, PackNet's pruning, retraining and mask file.

use anyhow::Context;
use candle_core::{Tensor, Var};

use super::activation::Activation;
use super::config::LifelongConfig;
use super::rundir::TaskState;
use super::task::split_samples;
use super::Ctx;
use crate::learn::checkpoint::{Loaded, PolicyMeta};
use crate::learn::coefficients::l2m_choice;
use crate::learn::data::{cache_batch, shuffle, Sample, TaskData};
use crate::learn::iscil;
use crate::learn::l2m;
use crate::learn::packnet::{self, PackNet, Trains};
use crate::learn::tail;
use crate::learn::train::{ElementMask, Trainer};
use crate::rng::SplitMix64;

/// ER: a random `er_fraction` of the training windows of every task before `slot`.
pub fn er_memory(cfg: &LifelongConfig, all: &[TaskData], slot: usize) -> Vec<Sample> {
    let mut memory = Vec::new();
    for (k, t) in all.iter().enumerate().take(slot) {
        let (mut s, _) = split_samples(cfg, k, t);
        let mut rng = SplitMix64::new(cfg.seed ^ ((k as u64 + 1) * 0xE5E5_0001));
        shuffle(&mut s, &mut rng);
        s.truncate(((s.len() as f64) * cfg.er_fraction).round() as usize);
        memory.extend(s);
    }
    memory
}

/// What ER keeps after the task at position `slot`: a fifth of every task's windows'
/// raw steps (two 128² frames + low-dim), bytes.
pub fn er_bytes(cfg: &LifelongConfig, st: &Loaded, all: &[TaskData], slot: usize) -> usize {
    let (h, w) = all[slot].frame;
    let step_bytes = st.policy.cfg.cameras.len() * h * w * 3 + 4 * (7 + 2 + 7);
    all[..=slot].iter().map(|t| (t.steps() as f64 * cfg.er_fraction) as usize * step_bytes).sum()
}

/// Sum of the sizes of `files`.
fn file_bytes(files: &[std::path::PathBuf]) -> anyhow::Result<usize> {
    Ok(files.iter().map(|p| std::fs::metadata(p).map(|m| m.len() as usize)).sum::<std::io::Result<usize>>()?)
}

/// IsCiL: the new skill's prototypes, from the contexts of the task's training windows
/// (frozen embeddings: known before training, so every epoch's checkpoint retrieves).
/// Returns the bytes of every skill's prototype files so far.
pub fn iscil_prototypes(
    ctx: &Ctx,
    st: &Loaded,
    meta: &mut PolicyMeta,
    train: &[Sample],
    refs: &[&TaskData],
    slot: usize,
    seed: u64,
) -> anyhow::Result<usize> {
    let slots: Vec<usize> = (0..refs.len()).collect();
    let mut contexts = Vec::new();
    for chunk in train.chunks(ctx.cfg.batch) {
        let b = cache_batch(refs, chunk, &slots, &st.policy.cfg, &ctx.dev)?;
        contexts.push(iscil::context(&b.router_input, &st.policy.cfg)?);
    }
    let protos = iscil::prototypes(&Tensor::cat(&contexts, 0)?, seed ^ 0x4953_4349)?;
    iscil::write_prototypes(&protos, &iscil::prototypes_path(ctx.run, slot))?;
    let run = std::fs::canonicalize(ctx.run)?;
    meta.iscil_prototypes = (0..=slot).map(|k| iscil::prototypes_path(&run, k)).collect();
    let bytes = file_bytes(&meta.iscil_prototypes)?;
    (ctx.log)(format!("  IsCiL: {} prototypes of the skill, {bytes} bytes of prototypes", protos.dim(0)?));
    Ok(bytes)
}

/// TAIL (the paper's): the task's copy of state, fusion and head, from the kept epoch.
/// Returns the bytes of every task's copy so far.
pub fn tail_copy(ctx: &Ctx, st: &Loaded, meta: &mut PolicyMeta, slot: usize) -> anyhow::Result<usize> {
    tail::write_copy(&tail::copied_vars(&st.varmap)?, &tail::copy_path(ctx.run, slot))?;
    let run = std::fs::canonicalize(ctx.run)?;
    meta.tail_copies = (0..=slot).map(|k| tail::copy_path(&run, k)).collect();
    file_bytes(&meta.tail_copies)
}

/// L2M: which modulator the kept keys retrieve on the task's training windows (into
/// `activation`). Returns the pool and keys as the method's storage (f32 bytes).
pub fn l2m_activation(
    ctx: &Ctx,
    st: &Loaded,
    train: &[Sample],
    refs: &[&TaskData],
    slots: &[usize],
    activation: &mut Activation,
) -> anyhow::Result<usize> {
    let keys = st.keys.as_ref().context("L2M's keys")?;
    for chunk in train.chunks(ctx.cfg.batch) {
        let b = cache_batch(refs, chunk, slots, &st.policy.cfg, &ctx.dev)?;
        for j in l2m_choice(&st.policy, keys, &b)?.1 {
            activation.add_choice(j);
        }
    }
    let pool: usize = st.policy.expert_tensors().values().map(|t| t.elem_count()).sum();
    let key_count: usize = keys.named_vars().iter().map(|(_, v)| v.elem_count()).sum();
    let bytes = 4 * (pool + key_count);
    (ctx.log)(format!(
        "  L2M: modulators retrieved on the task's windows {:?}; pool and keys {bytes} bytes",
        activation.used(l2m::ADAPTED[0])
    ));
    Ok(bytes)
}

/// PackNet: the task's share of the free elements, retrained, then its mask file;
/// records the retraining loss and the masks' storage in `ts`.
#[allow(clippy::too_many_arguments)]
pub fn packnet_task(
    ctx: &Ctx,
    st: &Loaded,
    p: &mut PackNet,
    meta: &mut PolicyMeta,
    train: &[Sample],
    refs: &[&TaskData],
    slots: &[usize],
    slot: usize,
    seed: u64,
    ts: &mut TaskState,
) -> anyhow::Result<()> {
    let named = packnet::masked_vars(&st.varmap)?;
    let kept = p.prune(&named, ctx.cfg.packnet_keep)?;
    let masks = p.element_masks(&named, Trains::Owned(slot))?;
    let shared: Vec<Var> = if ctx.cfg.packnet_shared.trains(slot) {
        packnet::shared_vars(&st.varmap)?.into_iter().map(|(_, v)| v).collect()
    } else {
        Vec::new()
    };
    ts.retrain_loss = packnet_retrain(ctx, st, masks, shared, train, refs, slots, seed)?;
    p.write_task(slot, &packnet::mask_path(ctx.run, slot))?;
    let run = std::fs::canonicalize(ctx.run)?;
    meta.packnet_masks = (0..=slot).map(|k| packnet::mask_path(&run, k)).collect();
    ts.storage_bytes = (slot + 1) * p.file_bytes()?;
    (ctx.log)(format!(
        "  PackNet: kept {kept} of {} elements ({} free), retrain loss {:?}; masks {} bytes",
        p.elements(),
        p.free(),
        ts.retrain_loss,
        ts.storage_bytes
    ));
    Ok(())
}

/// PackNet's retraining after pruning: `packnet_retrain_epochs` passes over the task's
/// training windows, only the kept elements (`masks`) and the `shared` vars (the first
/// task's) moving. Mean loss per epoch.
#[allow(clippy::too_many_arguments)]
fn packnet_retrain(
    ctx: &Ctx,
    st: &Loaded,
    masks: Vec<ElementMask>,
    shared: Vec<Var>,
    train: &[Sample],
    refs: &[&TaskData],
    slots: &[usize],
    seed: u64,
) -> anyhow::Result<Vec<f64>> {
    let cfg = ctx.cfg;
    let epochs = cfg.packnet_retrain_epochs;
    if epochs == 0 || train.is_empty() {
        return Ok(Vec::new());
    }
    let vars: Vec<Var> = masks.iter().map(|m| m.var().clone()).chain(shared).collect();
    let per_epoch = train.len().div_ceil(cfg.batch);
    let mut trainer = Trainer::new(vars, cfg.optim.clone(), per_epoch * epochs)?.with_masks(masks)?;
    let mut order = train.to_vec();
    let mut rng = SplitMix64::new(seed ^ 0x0050_4b52);
    let mut drop_rng = SplitMix64::new(seed ^ 0x0050_4b44);
    let mut losses = Vec::new();
    for epoch in 1..=epochs {
        shuffle(&mut order, &mut rng);
        let mut sum = 0.0;
        for chunk in order.chunks(cfg.batch) {
            let b = cache_batch(refs, chunk, slots, &st.policy.cfg, &ctx.dev)?;
            let out = st.policy.forward(&b.inputs, None, Some(&mut drop_rng))?;
            let loss = out.nll(&b.actions, &b.mask)?;
            sum += loss.to_scalar::<f32>()? as f64;
            trainer.step(&loss)?;
        }
        losses.push(sum / per_epoch as f64);
        (ctx.log)(format!(
            "  PackNet retrain {epoch}/{epochs} loss {:.4}; {}",
            sum / per_epoch as f64,
            trainer.take_grad_stats().summary()
        ));
    }
    Ok(losses)
}
