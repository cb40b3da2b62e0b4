//! One task of a lifelong run, start to end: the method's new experts and router, the
//! task's windows (and ER's memory), the epochs with checkpoint selection, the kept
//! epoch's method-specific steps (DMPEL's replay and pruning, the baselines' files),
//! the task folder, and the report evaluation of every task so far.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use candle_core::Var;

use super::activation::Activation;
use super::baselines;
use super::config::{EvalConfig, LifelongConfig, Method, Selection};
use super::dmpel;
use super::evaluator::closed_loop;
use super::experts::{self, set_experts, total_params, Trainable};
use super::rundir::{write_atomic, TaskFolder, TaskState};
use super::select::{heldout_nll, Candidate, EpochSelector};
use super::Ctx;
use crate::learn::checkpoint::{save_lifelong, Loaded, PolicyMeta};
use crate::learn::coefficients::{coefficients, l2m_choice};
use crate::learn::data::{cache_batch, holds_gripper_switch, samples, shuffle, Sample, TaskData};
use crate::learn::ewc::Ewc;
use crate::learn::l2m;
use crate::learn::packnet::PackNet;
use crate::learn::train::Trainer;
use crate::results::Split;
use crate::rng::SplitMix64;

/// Samples of the training and held-out demos of a task.
pub fn split_samples(cfg: &LifelongConfig, slot: usize, t: &TaskData) -> (Vec<Sample>, Vec<Sample>) {
    let n = t.episodes.len();
    let hold = if cfg.selection == Selection::HeldoutNll { cfg.heldout.min(n.saturating_sub(1)) } else { 0 };
    let train: Vec<usize> = (0..n - hold).collect();
    let held: Vec<usize> = (n - hold..n).collect();
    (samples(slot, t, Some(&train)), samples(slot, t, Some(&held)))
}

/// Learns task `slot`; returns the state after it (chosen checkpoint, after replay).
pub fn learn_task(
    ctx: &Ctx,
    all: &[TaskData],
    slot: usize,
    mut st: Loaded,
    meta: &mut PolicyMeta,
    ewc: &mut Ewc,
    pack: &mut Option<PackNet>,
) -> anyhow::Result<Loaded> {
    let (cfg, log, dev) = (ctx.cfg, ctx.log, &ctx.dev);
    let t0 = Instant::now();
    let method = cfg.method;
    let seed = experts::task_seed(cfg.seed, slot);
    let task = &all[slot];
    log(format!("== task {slot} ({}): {}", task.spec.task_id, task.instruction));
    // 1. experts and router
    st.policy.set_base_trainable(method.base_groups());
    experts::add_experts(ctx, &mut st, meta, seed)?;
    let d = st.policy.experts();
    if method == Method::Dmpel {
        experts::set_router(cfg, &mut st, d, seed, dev)?;
    }
    // 2. data: this task (training/held-out), ER's memory of earlier tasks
    let refs: Vec<&TaskData> = all.iter().collect();
    let slots: Vec<usize> = (0..all.len()).collect();
    let (train, held) = split_samples(cfg, slot, task);
    // what an epoch passes over: `train`, windows holding a gripper switch `switch_copies` times
    let mut epoch_windows = with_switch_copies(cfg, &st, task, &train);
    if let Some(offset) = dmpel::centre_router(cfg, &mut st, &train, &refs, &slots, dev)? {
        log(format!("  router input centred on this task's {} windows (mean |centre| {offset:.2})", train.len()));
    }
    let memory = if method == Method::Er { baselines::er_memory(cfg, all, slot) } else { Vec::new() };
    // 2b. IsCiL: the new skill's prototypes (frozen embeddings: known before training)
    let storage = if method == Method::Iscil {
        baselines::iscil_prototypes(ctx, &st, meta, &train, &refs, slot, seed)?
    } else {
        0
    };
    // 3. trainable vars, the trainer and the task's random streams
    let tr = experts::trainable(method, &mut st, pack.as_ref(), cfg.packnet_shared, slot)?;
    let trainable = tr.count;
    let per_epoch = epoch_windows.len().div_ceil(cfg.batch);
    let router_scale = cfg.router_lr.map_or(1.0, |lr| lr / cfg.optim.lr);
    let Trainable { vars, router, masks, base: trained_base, .. } = tr;
    let groups = vec![(vars, 1.0), (router, router_scale)];
    let mut trainer = Trainer::with_groups(groups, cfg.optim.clone(), per_epoch * cfg.epochs)?.with_masks(masks)?;
    let mut streams = Streams {
        order: SplitMix64::new(seed ^ 0x0053_4855),
        dropout: SplitMix64::new(seed ^ 0x0044_524f),
        memory: SplitMix64::new(seed ^ 0x004d_454d),
    };
    let sizes = st.policy.experts_per_group();
    let mut activation = Activation::new(&sizes);
    let mut selector = EpochSelector::new(cfg, ctx.run.join(format!(".task-{slot:02}.epochs")))?;
    let mut ts =
        TaskState { slot, epochs: cfg.epochs, trainable, experts: d, storage_bytes: storage, ..Default::default() };
    let mut selection_log = Vec::new();
    let copies = if epoch_windows.len() > train.len() {
        format!(" (+{} copies of windows holding a gripper switch)", epoch_windows.len() - train.len())
    } else {
        String::new()
    };
    log(format!(
        "  trainable parameters: {trainable}; experts per layer: {d}; {} windows{copies}, {per_epoch} batches/epoch",
        train.len()
    ));
    let epoch_data = EpochData { refs: &refs, slots: &slots, memory: &memory, trained_base: &trained_base, d };
    for epoch in 1..=cfg.epochs {
        let te = Instant::now();
        shuffle(&mut epoch_windows, &mut streams.order);
        let last = epoch == cfg.epochs;
        let mean = train_epoch(ctx, &st, &epoch_data, &epoch_windows, &mut trainer, &mut streams, ewc, last)?
            / per_epoch.max(1) as f64;
        ts.losses.push(mean);
        let gs = trainer.take_grad_stats();
        log(format!(
            "  epoch {epoch}/{} loss {mean:.4} ({:.1}s); {}",
            cfg.epochs,
            te.elapsed().as_secs_f64(),
            gs.summary()
        ));
        ts.grad_norms.push(gs);
        let mut candidate = TaskCandidate {
            ctx,
            st: &st,
            meta,
            all,
            slot,
            epoch,
            refs: &refs,
            slots: &slots,
            held: &held,
            selection_log: &mut selection_log,
        };
        selector.after_epoch(epoch, &mut candidate)?;
    }
    // 4. keep the earliest best epoch
    (ts.evaluated_epochs, ts.scores) = selector.curves();
    ts.chosen_epoch = selector.chosen();
    set_experts(meta, &st.policy);
    meta.slot = slot;
    meta.instructions = all[..=slot].iter().map(|t| t.instruction.clone()).collect();
    if let Some(l) = selector.reload(dev, log)? {
        st = l;
        st.policy.set_base_trainable(method.base_groups());
    }
    // 4b. the kept epoch's method-specific steps
    let mut new_replay = None;
    match method {
        // DMPEL: the replay samples and the activations from the KEPT router
        Method::Dmpel => {
            new_replay = Some(dmpel::collect(cfg, &st, &train, &refs, &slots, slot, seed, &mut activation, dev)?)
        }
        Method::TailPaper => ts.storage_bytes = baselines::tail_copy(ctx, &st, meta, slot)?,
        Method::L2m => ts.storage_bytes = baselines::l2m_activation(ctx, &st, &train, &refs, &slots, &mut activation)?,
        Method::Packnet => {
            let p = pack.as_mut().context("PackNet's masks")?;
            baselines::packnet_task(ctx, &st, p, meta, &train, &refs, &slots, slot, seed, &mut ts)?;
        }
        _ => {}
    }
    // freeze this task's expert (SeqFT-LoRA's is thawed again at the next task)
    for (_, l) in st.policy.lora_layers_mut() {
        l.library.freeze_newest()?;
    }
    ts.activation = activation.means();
    // 5. DMPEL: coefficient replay, then pruning (every `prune_every` tasks)
    let mut replay_bytes = 0;
    if let Some(new) = new_replay.as_mut() {
        let buffer;
        (replay_bytes, buffer) = dmpel::replay(ctx, &mut st, new, &sizes, slot, seed, &mut ts)?;
        dmpel::prune(ctx, &mut st, meta, new, &sizes, slot, &mut ts)?;
        let routing = dmpel::routing(&st, buffer, &ts.pruned, slot + 1, cfg.batch, dev)?;
        // the router that acts from here on, against the coefficients replay keeps for
        // this task (they parted when replay ran at the experts' rate on a wide input)
        let drift = routing.drift(slot);
        log(format!("  saved router on this task's samples: mean coefficients within {drift:.4} of the stored ones"));
        if drift > dmpel::DRIFT_WARN {
            log(format!(
                "  warning: the saved router moved this task's mean coefficients by {drift:.3} (> {})",
                dmpel::DRIFT_WARN
            ));
        }
        ts.routing = routing.saved;
    }
    ts.experts_per_group = st.policy.experts_per_group();
    ts.total = total_params(&st)?;
    if method == Method::Ewc {
        // θ* from the chosen checkpoint's values (its vars, after a reload)
        ewc.consolidate(&experts::named_base(&st, method.base_groups())?, per_epoch)?;
    }
    ts.replay_bytes = replay_bytes;
    ts.er_bytes = baselines::er_bytes(cfg, &st, all, slot);
    // 6. the task folder
    meta.router = st.router.as_ref().map(|r| r.config().clone());
    let folder = TaskFolder::new(ctx.run, slot);
    save_lifelong(&folder.tmp, meta, &st)?;
    if let Some(new) = &new_replay {
        new.write(folder.tmp.join("replay.mcap"))?;
        if !ts.pruned.is_empty() {
            write_atomic(&folder.tmp.join("pruning.json"), &serde_json::to_string_pretty(&ts.pruned)?)?;
        }
    }
    if method == Method::Ewc {
        ewc.save(folder.tmp.join("ewc.safetensors"))?;
    }
    if !selection_log.is_empty() {
        write_atomic(&folder.tmp.join("eval-selection.json"), &serde_json::to_string_pretty(&selection_log)?)?;
    }
    ts.wall_s = t0.elapsed().as_secs_f64();
    // 7. after the task: every task so far on the report set
    if let Some(eval) = &cfg.eval {
        let seen: Vec<(usize, usize)> = all[..=slot].iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect();
        closed_loop(ctx, eval, &folder.tmp, &seen, Split::Report, method == Method::Dmpel)?;
    }
    folder.commit(&ts)?;
    selector.discard();
    log(format!(
        "  task {slot} done: trainable {trainable}, experts per sub-module {d}, replay {replay_bytes} bytes, {:.1}s",
        ts.wall_s
    ));
    Ok(st)
}

/// The task's random streams while it trains.
struct Streams {
    /// The order of the windows, every epoch.
    order: SplitMix64,
    /// Dropout: the router's coefficients and the policy's.
    dropout: SplitMix64,
    /// ER: which stored samples join a batch.
    memory: SplitMix64,
}

/// What every epoch of a task reads.
struct EpochData<'a> {
    refs: &'a [&'a TaskData],
    slots: &'a [usize],
    /// ER's stored samples of earlier tasks.
    memory: &'a [Sample],
    /// EWC: the trained base vars.
    trained_base: &'a [(String, Var)],
    /// Experts per adapted layer.
    d: usize,
}

/// The windows of an epoch: `train`, plus `switch_copies − 1` more copies of every window
/// that holds a gripper switch.
fn with_switch_copies(cfg: &LifelongConfig, st: &Loaded, task: &TaskData, train: &[Sample]) -> Vec<Sample> {
    let mut out = train.to_vec();
    if cfg.switch_copies > 1 {
        let (t, a) = (st.policy.cfg.context, st.policy.cfg.action_dim);
        for s in train.iter().filter(|s| holds_gripper_switch(task, s, t, a)) {
            out.extend(std::iter::repeat_n(*s, cfg.switch_copies - 1));
        }
    }
    out
}

/// One pass over `train` (already shuffled); the sum of the batches' losses.
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    ctx: &Ctx,
    st: &Loaded,
    data: &EpochData,
    train: &[Sample],
    trainer: &mut Trainer,
    streams: &mut Streams,
    ewc: &mut Ewc,
    last: bool,
) -> anyhow::Result<f64> {
    let (cfg, dev, method) = (ctx.cfg, &ctx.dev, ctx.cfg.method);
    let mut sum = 0.0;
    for chunk in train.chunks(cfg.batch) {
        let mut picks = chunk.to_vec();
        if !data.memory.is_empty() {
            for _ in 0..cfg.er_batch {
                picks.push(data.memory[(streams.memory.next_u64() % data.memory.len() as u64) as usize]);
            }
        }
        let b = cache_batch(data.refs, &picks, data.slots, &st.policy.cfg, dev)?;
        let (c, pull) = match (method, st.keys.as_ref()) {
            (Method::L2m, Some(keys)) => {
                let (q, chosen, c) = l2m_choice(&st.policy, keys, &b)?;
                (Some(c), Some(keys.pull_loss(&q, &chosen)?))
            }
            _ => (coefficients(method, st.router.as_ref(), None, &b, data.d, Some(&mut streams.dropout))?.0, None),
        };
        let out = st.policy.forward(&b.inputs, c.as_ref(), Some(&mut streams.dropout))?;
        let mut loss = out.nll(&b.actions, &b.mask)?;
        sum += loss.to_scalar::<f32>()? as f64;
        if let Some(pull) = pull {
            loss = (loss + (pull * l2m::PULL)?)?;
        }
        if method == Method::Ewc && ewc.is_active() {
            loss = (loss + ewc.penalty(data.trained_base)?)?;
        }
        if method == Method::Ewc && last {
            let grads = out.nll(&b.actions, &b.mask)?.backward()?;
            ewc.accumulate(&grads, data.trained_base)?;
        }
        trainer.step(&loss)?;
    }
    Ok(sum)
}

/// A lifelong task's state after an epoch: checkpoints as the task folder will hold
/// them, evaluated on this task only.
struct TaskCandidate<'a> {
    ctx: &'a Ctx<'a>,
    st: &'a Loaded,
    meta: &'a PolicyMeta,
    all: &'a [TaskData],
    slot: usize,
    epoch: usize,
    refs: &'a [&'a TaskData],
    slots: &'a [usize],
    held: &'a [Sample],
    /// Every closed-loop selection report, for `eval-selection.json`.
    selection_log: &'a mut Vec<serde_json::Value>,
}

impl Candidate for TaskCandidate<'_> {
    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let mut m = self.meta.clone();
        set_experts(&mut m, &self.st.policy);
        m.router = self.st.router.as_ref().map(|r| r.config().clone());
        m.slot = self.slot;
        m.instructions = self.all[..=self.slot].iter().map(|t| t.instruction.clone()).collect();
        save_lifelong(dir, &m, self.st)
    }

    fn success(&mut self, eval: &EvalConfig, dir: &Path) -> anyhow::Result<f64> {
        let task = (self.all[self.slot].spec.task_id, self.slot);
        let e = closed_loop(self.ctx, eval, dir, &[task], Split::Selection, false)?;
        let rate = e.rates().first().copied().context("the evaluator's report has no task")?;
        self.selection_log.push(serde_json::json!({"epoch": self.epoch, "result": e.raw}));
        Ok(rate)
    }

    fn heldout_nll(&self) -> anyhow::Result<f64> {
        let nll = heldout_nll(self.st, self.ctx.cfg.method, self.refs, self.slots, self.held, &self.ctx.dev)?;
        (self.ctx.log)(format!("  held-out NLL {nll:.4}"));
        Ok(nll)
    }
}
