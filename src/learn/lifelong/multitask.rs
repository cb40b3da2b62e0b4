//! Multitask, the upper bound: every task at once, full fine-tuning, one task folder
//! (at the last position) evaluated on every task.

use std::path::Path;
use std::time::Instant;

use super::config::{EvalConfig, Method};
use super::evaluator::closed_loop;
use super::experts::total_params;
use super::rundir::{set_last, TaskFolder, TaskState};
use super::select::{heldout_nll, Candidate, EpochSelector};
use super::task::split_samples;
use super::Ctx;
use crate::learn::checkpoint::{save_lifelong, Loaded, PolicyMeta};
use crate::learn::data::{cache_batch, shuffle, Sample, TaskData};
use crate::learn::train::{vars_by_name, Trainer};
use crate::results::Split;
use crate::rng::SplitMix64;

/// Multitask: all tasks at once, full fine-tuning, the epoch chosen as for the lifelong
/// methods on the mean over all tasks (selection set, or held-out NLL).
pub fn multitask(ctx: &Ctx, all: &[TaskData], mut st: Loaded, meta: &mut PolicyMeta) -> anyhow::Result<()> {
    let (cfg, log, dev) = (ctx.cfg, ctx.log, &ctx.dev);
    let t0 = Instant::now();
    st.policy.set_base_trainable(Method::Multitask.base_groups());
    let refs: Vec<&TaskData> = all.iter().collect();
    let slots: Vec<usize> = (0..all.len()).collect();
    let mut train: Vec<Sample> = all.iter().enumerate().flat_map(|(k, t)| split_samples(cfg, k, t).0).collect();
    let vars = vars_by_name(&st.varmap);
    let trainable: usize = vars.iter().map(|v| v.elem_count()).sum();
    let per_epoch = train.len().div_ceil(cfg.batch);
    let mut trainer = Trainer::new(vars, cfg.optim.clone(), per_epoch * cfg.epochs)?;
    let mut rng = SplitMix64::new(cfg.seed ^ 0x4d54);
    let mut drop_rng = SplitMix64::new(cfg.seed ^ 0x4d55);
    let last = all.len() - 1;
    let mut ts = TaskState { slot: last, epochs: cfg.epochs, trainable, ..Default::default() };
    log(format!("== multitask: {} tasks, {} windows, trainable {trainable}", all.len(), train.len()));
    meta.slot = last;
    meta.instructions = all.iter().map(|t| t.instruction.clone()).collect();
    let seen: Vec<(usize, usize)> = all.iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect();
    let held: Vec<Sample> = all.iter().enumerate().flat_map(|(k, t)| split_samples(cfg, k, t).1).collect();
    let mut selector = EpochSelector::new(cfg, ctx.run.join(".multitask.epochs"))?;
    for epoch in 1..=cfg.epochs {
        shuffle(&mut train, &mut rng);
        let mut sum = 0.0;
        for chunk in train.chunks(cfg.batch) {
            let b = cache_batch(&refs, chunk, &slots, &st.policy.cfg, dev)?;
            let out = st.policy.forward(&b.inputs, None, Some(&mut drop_rng))?;
            let loss = out.nll(&b.actions, &b.mask)?;
            sum += loss.to_scalar::<f32>()? as f64;
            trainer.step(&loss)?;
        }
        ts.losses.push(sum / per_epoch as f64);
        let gs = trainer.take_grad_stats();
        log(format!("  epoch {epoch}/{} loss {:.4}; {}", cfg.epochs, sum / per_epoch as f64, gs.summary()));
        ts.grad_norms.push(gs);
        let mut candidate =
            MultitaskCandidate { ctx, st: &st, meta, seen: &seen, refs: &refs, slots: &slots, held: &held };
        selector.after_epoch(epoch, &mut candidate)?;
    }
    if let Some(l) = selector.reload(dev, log)? {
        st = l;
    }
    (ts.evaluated_epochs, ts.scores) = selector.curves();
    ts.chosen_epoch = selector.chosen();
    selector.discard();
    ts.total = total_params(&st)?;
    let folder = TaskFolder::new(ctx.run, last);
    save_lifelong(&folder.tmp, meta, &st)?;
    ts.wall_s = t0.elapsed().as_secs_f64();
    if let Some(eval) = &cfg.eval {
        closed_loop(ctx, eval, &folder.tmp, &seen, Split::Report, false)?;
    }
    folder.commit(&ts)?;
    set_last(ctx.run, last)
}

/// Multitask's state after an epoch, evaluated on every task.
struct MultitaskCandidate<'a> {
    ctx: &'a Ctx<'a>,
    st: &'a Loaded,
    meta: &'a PolicyMeta,
    seen: &'a [(usize, usize)],
    refs: &'a [&'a TaskData],
    slots: &'a [usize],
    held: &'a [Sample],
}

impl Candidate for MultitaskCandidate<'_> {
    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        save_lifelong(dir, self.meta, self.st)
    }

    /// The mean success over all tasks.
    fn success(&mut self, eval: &EvalConfig, dir: &Path) -> anyhow::Result<f64> {
        let rates = closed_loop(self.ctx, eval, dir, self.seen, Split::Selection, false)?.rates();
        Ok(rates.iter().sum::<f64>() / rates.len() as f64)
    }

    fn heldout_nll(&self) -> anyhow::Result<f64> {
        heldout_nll(self.st, Method::Multitask, self.refs, self.slots, self.held, &self.ctx.dev)
    }
}
