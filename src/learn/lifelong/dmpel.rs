//! DMPEL after a task's epochs (METHOD.md §5): the task's replay samples and expert
//! activations under the KEPT router, coefficient replay of every task's samples so far
//! on the router, how the replayed router routes each of those tasks, and pruning of
//! experts whose accumulated coefficient is at most ξ.

use anyhow::Context;
use candle_core::{Device, Var};

use super::activation::Activation;
use super::config::{LifelongConfig, RouterCentre};
use super::experts::set_experts;
use super::rundir::{prune_events, read_replay, read_state, PruneEvent, TaskState};
use super::Ctx;
use crate::learn::checkpoint::{Loaded, PolicyMeta};
use crate::learn::data::{cache_batch, shuffle, Sample, TaskData};
use crate::learn::policy::SUBMODULES;
use crate::learn::replay::ReplayBuffer;
use crate::learn::router::Router;
use crate::learn::train::{OptimConfig, Trainer};
use crate::rng::SplitMix64;

/// `--router-centre first-task`: a router without a centre (just built) subtracts the
/// mean of its input over the task's training windows from then on. Returns the mean
/// absolute value of that centre (in the pretraining set's standard deviations), or None
/// when nothing was set.
pub fn centre_router(
    cfg: &LifelongConfig,
    st: &mut Loaded,
    train: &[Sample],
    refs: &[&TaskData],
    slots: &[usize],
    dev: &Device,
) -> anyhow::Result<Option<f64>> {
    let built = st.router.as_ref().is_some_and(|r| r.config().centre.is_empty());
    if cfg.router_centre != RouterCentre::FirstTask || !built || train.is_empty() {
        return Ok(None);
    }
    let mut sum = vec![0f64; st.policy.cfg.router_input()];
    for chunk in train.chunks(cfg.batch) {
        let b = cache_batch(refs, chunk, slots, &st.policy.cfg, dev)?;
        for row in b.router_input.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()? {
            for (s, v) in sum.iter_mut().zip(row) {
                *s += v as f64;
            }
        }
    }
    let n = train.len() as f64;
    let centre: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let offset = centre.iter().map(|c| c.abs() as f64).sum::<f64>() / centre.len().max(1) as f64;
    st.router.as_mut().context("router")?.set_centre(centre)?;
    Ok(Some(offset))
}

/// The kept router's clean coefficients (no dropout) over the task's training windows:
/// each window's into `activation`, a `replay_ratio` share of (input, coefficients)
/// pairs into the task's replay buffer.
#[allow(clippy::too_many_arguments)]
pub fn collect(
    cfg: &LifelongConfig,
    st: &Loaded,
    train: &[Sample],
    refs: &[&TaskData],
    slots: &[usize],
    slot: usize,
    seed: u64,
    activation: &mut Activation,
    dev: &Device,
) -> anyhow::Result<ReplayBuffer> {
    let sizes = st.policy.experts_per_group();
    let mut replay_rng = SplitMix64::new(seed ^ 0x0052_4550);
    let mut new_replay = ReplayBuffer::new(SUBMODULES.len(), st.policy.cfg.router_input());
    let router = st.router.as_ref().context("router")?;
    for chunk in train.chunks(cfg.batch) {
        let b = cache_batch(refs, chunk, slots, &st.policy.cfg, dev)?;
        let clean = router.forward(&b.router_input, None)?; // (B, M·D), top-k
        let r: Vec<Vec<f32>> = b.router_input.to_vec2()?;
        let cv: Vec<Vec<f32>> = clean.to_vec2()?;
        for (ri, ci) in r.iter().zip(&cv) {
            activation.add_coefficients(ci);
            if replay_rng.uniform() < cfg.replay_ratio {
                new_replay.push_sized(slot as u32, ri, ci, &sizes)?;
            }
        }
    }
    Ok(new_replay)
}

/// Coefficient replay on the router over every finished task's samples (today's expert
/// numbering) and this task's `new` ones. Returns the buffer's payload bytes and the
/// buffer (for [`routing`]).
pub fn replay(
    ctx: &Ctx,
    st: &mut Loaded,
    new: &ReplayBuffer,
    sizes: &[usize],
    slot: usize,
    seed: u64,
    ts: &mut TaskState,
) -> anyhow::Result<(usize, ReplayBuffer)> {
    let events = prune_events(ctx.run, slot)?;
    let mut buffer = ReplayBuffer::new(SUBMODULES.len(), st.policy.cfg.router_input());
    for k in 0..slot {
        buffer.extend(read_replay(ctx.run, k, &events)?)?;
    }
    ts.replay_samples = new.len();
    buffer.extend(new.clone())?;
    let replay_bytes = buffer.payload_bytes();
    let router = st.router.as_mut().context("router")?;
    ts.replay_loss = coefficient_replay(router, &buffer, sizes, ctx.cfg, seed, &ctx.dev)?;
    (ctx.log)(format!(
        "  coefficient replay: {} samples ({} bytes), loss {:.5} -> {:.5}",
        buffer.len(),
        replay_bytes,
        ts.replay_loss.first().copied().unwrap_or(0.0),
        ts.replay_loss.last().copied().unwrap_or(0.0)
    ));
    Ok((replay_bytes, buffer))
}

/// Coefficient replay: `epochs` passes over the buffer, ½‖R(r) − c_old‖² (summed over
/// coefficients, mean over the batch), router only. Returns the mean loss per epoch.
fn coefficient_replay(
    router: &mut Router,
    buffer: &ReplayBuffer,
    sizes: &[usize],
    cfg: &LifelongConfig,
    seed: u64,
    dev: &Device,
) -> anyhow::Result<Vec<f64>> {
    if buffer.is_empty() || cfg.replay_epochs == 0 {
        return Ok(Vec::new());
    }
    let vars: Vec<Var> = router.named_vars().into_iter().map(|(_, v)| v).collect();
    let per_epoch = buffer.len().div_ceil(cfg.batch);
    // the router's own rate: replay starts at (or near) the optimum for the samples the
    // router just produced, where Adam's first steps are full-size whatever the gradient
    let optim = OptimConfig { lr: cfg.router_lr.unwrap_or(cfg.optim.lr), ..cfg.optim.clone() };
    let mut trainer = Trainer::new(vars, optim, per_epoch * cfg.replay_epochs)?;
    let mut order: Vec<usize> = (0..buffer.len()).collect();
    let mut rng = SplitMix64::new(seed ^ 0x0043_5250);
    let mut losses = Vec::new();
    for _ in 0..cfg.replay_epochs {
        shuffle(&mut order, &mut rng);
        let mut sum = 0.0;
        for chunk in order.chunks(cfg.batch) {
            let (r, c) = buffer.batch_sized(chunk, sizes, dev)?;
            let pred = router.forward(&r, None)?;
            let loss = ((pred - c)?.sqr()?.sum(1)?.mean_all()? * 0.5)?;
            sum += loss.to_scalar::<f32>()? as f64;
            trainer.step(&loss)?;
        }
        losses.push(sum / per_epoch as f64);
    }
    Ok(losses)
}

/// Above this, [`Routing::drift`] of the task just learned is logged as a warning.
pub const DRIFT_WARN: f64 = 0.05;

/// The saved router's routing of every task so far, and the stored coefficients it
/// replays, both as mean coefficients `[task][sub-module][expert]` over each task's
/// replay samples (zeros for a task without samples).
pub struct Routing {
    pub saved: Vec<Vec<Vec<f64>>>,
    pub stored: Vec<Vec<Vec<f64>>>,
}

impl Routing {
    /// max over sub-modules and experts of |saved − stored| for task `task`: how far
    /// the router that acts from here on is from the coefficients replay keeps for it.
    pub fn drift(&self, task: usize) -> f64 {
        let (a, b) = (&self.saved[task], &self.stored[task]);
        a.iter().flatten().zip(b.iter().flatten()).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max)
    }
}

/// How the saved router routes each task: its mean clean coefficient per sub-module and
/// expert on task l's samples of the replay `buffer` for l in `0..tasks`, beside those
/// samples' stored coefficients. Called after coefficient replay and this task's pruning
/// (`pruned`, which the buffer's numbering is brought to).
pub fn routing(
    st: &Loaded,
    mut buffer: ReplayBuffer,
    pruned: &[PruneEvent],
    tasks: usize,
    batch: usize,
    dev: &Device,
) -> anyhow::Result<Routing> {
    for e in pruned {
        buffer.remove_experts(e.group, &e.removed)?;
    }
    let router = st.router.as_ref().context("router")?;
    let sizes = &st.policy.experts_per_group();
    let mut per_task: Vec<Vec<usize>> = vec![Vec::new(); tasks];
    for (i, s) in buffer.samples().iter().enumerate() {
        if let Some(v) = per_task.get_mut(s.task as usize) {
            v.push(i);
        }
    }
    let mut out = Routing { saved: Vec::new(), stored: Vec::new() };
    for indices in &per_task {
        let (mut saved, mut stored) = (Activation::new(sizes), Activation::new(sizes));
        for chunk in indices.chunks(batch.max(1)) {
            let (r, c) = buffer.batch_sized(chunk, sizes, dev)?;
            for row in router.forward(&r, None)?.to_vec2::<f32>()? {
                saved.add_coefficients(&row);
            }
            for row in c.to_vec2::<f32>()? {
                stored.add_coefficients(&row);
            }
        }
        out.saved.push(saved.means());
        out.stored.push(stored.means());
    }
    Ok(out)
}

/// Pruning (METHOD.md §5.5), every `prune_every` tasks when a threshold ξ is set: the
/// experts of a sub-module whose activations summed over the tasks since the last
/// pruning are at most ξ leave every layer, the router and this task's replay samples
/// (the most used one of a sub-module stays). Recorded in `ts.pruned`.
pub fn prune(
    ctx: &Ctx,
    st: &mut Loaded,
    meta: &mut PolicyMeta,
    new: &mut ReplayBuffer,
    sizes: &[usize],
    slot: usize,
    ts: &mut TaskState,
) -> anyhow::Result<()> {
    let cfg = ctx.cfg;
    let Some(xi) = cfg.prune_threshold else { return Ok(()) };
    if !(slot + 1).is_multiple_of(cfg.prune_every.max(1)) {
        return Ok(());
    }
    let since = prune_events(ctx.run, slot)?.last().map(|e| e.after_task + 1).unwrap_or(0);
    let mut rows: Vec<Vec<Vec<f64>>> = Vec::new();
    for k in since..slot {
        rows.push(read_state(ctx.run, k)?.activation);
    }
    rows.push(ts.activation.clone());
    for g in 0..SUBMODULES.len() {
        let acc: Vec<f64> = (0..sizes[g])
            .map(|j| rows.iter().map(|r| r.get(g).and_then(|v| v.get(j)).copied().unwrap_or(0.0)).sum())
            .collect();
        let mut removed: Vec<usize> = (0..sizes[g]).filter(|&j| acc[j] <= xi).collect();
        if removed.len() == sizes[g] {
            // keep the most used expert of a sub-module
            let best = (0..sizes[g]).max_by(|&a, &b| acc[a].total_cmp(&acc[b])).unwrap_or(0);
            removed.retain(|&j| j != best);
        }
        if removed.is_empty() {
            continue;
        }
        st.policy.remove_experts(g, &removed)?;
        st.router.as_mut().context("router")?.prune(g, &removed)?;
        new.remove_experts(g, &removed)?;
        (ctx.log)(format!(
            "  pruned {} experts {removed:?} (accumulated coefficients {acc:.3?} ≤ ξ = {xi})",
            SUBMODULES[g]
        ));
        ts.pruned.push(PruneEvent { after_task: slot, group: g, removed });
    }
    set_experts(meta, &st.policy);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::lifelong::config::Method;
    use crate::learn::router::RouterConfig;
    use candle_core::DType;

    /// Coefficient replay trains the router at the router's rate. On its own samples the
    /// replay starts at its optimum, and the inputs here are what a grid readout gives on
    /// a scene the pretraining never saw: 2,249 standardised inputs, 6 σ off centre. At
    /// the experts' rate (here 1e-2) Adam's first, full-size steps saturated the router;
    /// at the router's rate (1e-5) its coefficients stay where they were.
    #[test]
    fn replay_runs_at_the_router_rate_and_keeps_its_own_coefficients() {
        let dev = Device::Cpu;
        let (input, n) = (2249, 256);
        let router = |seed| Router::new(RouterConfig::new(input, SUBMODULES.len(), 1), seed, DType::F32, &dev).unwrap();
        let mut rng = SplitMix64::new(7);
        let r = rng.normal_tensor((n, input), DType::F32, &dev).unwrap().affine(0.6, 6.0).unwrap();
        let run = |router_lr: Option<f64>| -> f32 {
            let mut rt = router(3);
            let before = rt.forward(&r, None).unwrap();
            let mut buffer = ReplayBuffer::new(SUBMODULES.len(), input);
            buffer.push_batch(0, &r, &before, 1).unwrap();
            let mut cfg = LifelongConfig::new(Method::Dmpel);
            cfg.optim.lr = 1e-2;
            cfg.router_lr = router_lr;
            cfg.replay_epochs = 2;
            coefficient_replay(&mut rt, &buffer, &[1; 6], &cfg, 0, &dev).unwrap();
            let after = rt.forward(&r, None).unwrap();
            (after - before).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
        };
        let at_router_rate = run(Some(1e-5));
        let at_expert_rate = run(None);
        assert!(at_router_rate < 0.05, "replay at the router's rate moved a coefficient by {at_router_rate}");
        assert!(at_expert_rate > 0.5, "the experts' rate should move it (the case this guards): {at_expert_rate}");
    }

    /// The drift of a task is the largest difference of its saved and stored means,
    /// sub-module by sub-module and expert by expert.
    #[test]
    fn drift_is_the_largest_difference_of_means() {
        let table = |shift: f64| -> Vec<Vec<f64>> {
            (0..6)
                .map(|g| {
                    (0..2)
                        .map(|j| 1.0 + 0.125 * (2 * g + j) as f64 + if (g, j) == (4, 1) { shift } else { 0.0 })
                        .collect()
                })
                .collect()
        };
        let routing = Routing { saved: vec![table(0.0), table(0.25)], stored: vec![table(0.0), table(0.0)] };
        assert!(routing.drift(0) < 1e-12);
        assert!((routing.drift(1) - 0.25).abs() < 1e-12);
    }
}
