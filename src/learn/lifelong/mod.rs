//! `dmpel-learn lifelong`: tasks one at a time from a pretrained policy, with DMPEL
//! (METHOD.md §3–§5) or a baseline (§8), all on the same policy code. They differ only
//! where the method differs (the coefficients' rules: [`crate::learn::coefficients::Rule`]):
//!
//! | method | trained per task | coefficients |
//! |---|---|---|
//! | `dmpel` | a new expert in every adapted layer + the router; then coefficient replay on the router | router, top-k per sub-module |
//! | `seqft-full` | every base weight after the caches | – |
//! | `seqft-frozen` | base weights of state, fusion, temporal, head (vision and text projections frozen) | – |
//! | `seqft-lora` | one LoRA set shared by all tasks, trained on each in turn | all 1 |
//! | `er` | as `seqft-full`, each batch joined by 32 stored samples of earlier tasks (a random 20% of each) | – |
//! | `ewc` | as `seqft-full` plus the online EWC penalty (γ, λ) | – |
//! | `tail` | a new LoRA set per task on every layer, chosen by the oracle task id | one-hot at the task |
//! | `tail-paper` | TAIL as the paper defines it: a new LoRA set per task in vision, text, temporal, and a full copy of state, fusion, head per task ([`super::tail`]) | one-hot at the task |
//! | `iscil` | as `tail` (a LoRA set per task, one-hot at the task), then 20 K-means prototypes of the task's context embeddings ([`super::iscil`]) | one-hot at the skill of the nearest prototype (no task id) |
//! | `l2m` | a pool of 30 rank-8 LoRA modulators in vision and temporal and their keys, all of them on every task ([`super::l2m`]) | one-hot at the modulator whose key is most similar to the state-token query (no task id) |
//! | `packnet` | the still-free elements of every weight matrix (first task: also the biases and norms, fixed after it); then 25% of them kept, retrained, frozen ([`super::packnet`]); task i evaluated with the elements of tasks ≤ i | – |
//! | `multitask` | every base weight, all tasks at once (the upper bound) | – |
//!
//! Resumption is per task: a run's `last` names the newest finished task folder; every
//! random draw of task K comes from generators seeded by (seed, K), so a resumed run
//! ends where an uninterrupted one does.
//!
//! This file holds the task loop ([`run`]); ARCHITECTURE.md's learner table says what
//! each other file of the folder does.

mod activation;
mod baselines;
mod caches;
pub mod config;
mod dmpel;
mod evaluator;
mod experts;
mod multitask;
mod results;
pub mod rundir;
mod select;
mod task;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device};

pub use config::{EvalConfig, LifelongConfig, Method, RouterCentre, RouterGrowth, Selection};
pub use rundir::{PruneEvent, RunFile, TaskState, RUN_FORMAT};

use crate::learn::checkpoint::{load_lifelong, load_pretrained, PolicyMeta, LIFELONG_FORMAT};
use crate::learn::coefficients::Rule;
use crate::learn::data::{Manifest, Source, TaskData};
use crate::learn::ewc::Ewc;
use crate::learn::l2m;
use crate::learn::packnet::{self, PackNet};
use crate::learn::policy::Policy;
use rundir::task_dir;

/// Options of one `lifelong` invocation.
pub struct RunOptions {
    pub manifest: Manifest,
    pub pretrained: PathBuf,
    pub out: PathBuf,
    pub config: LifelongConfig,
    pub resume: bool,
    pub overwrite: bool,
    /// Stop after this many tasks (tests of `--resume`).
    pub stop_after: Option<usize>,
}

/// What every part of a run reads: its configuration, its directory, the log, the device.
struct Ctx<'a> {
    cfg: &'a LifelongConfig,
    run: &'a Path,
    log: &'a dyn Fn(String),
    dev: Device,
}

/// Runs (or resumes) a lifelong run; returns the path of `results.json`.
pub fn run(opts: &RunOptions, log: &dyn Fn(String)) -> anyhow::Result<PathBuf> {
    let cfg = &opts.config;
    let run = &opts.out;
    let pretrained = std::fs::canonicalize(&opts.pretrained)
        .with_context(|| format!("{}: no pretrained checkpoint there", opts.pretrained.display()))?;
    let runfile = RunFile {
        format: RUN_FORMAT.into(),
        method: cfg.method,
        suite: opts.manifest.suite.clone(),
        pretrained: pretrained.clone(),
        tasks: opts.manifest.tasks.clone(),
        config: cfg.clone(),
    };
    let start = rundir::open(run, &runfile, opts.resume, opts.overwrite, log)?;
    let encoders = caches::check_caches(&pretrained, &opts.manifest, cfg.tap_block)?;
    let ctx = Ctx { cfg, run, log, dev: Device::Cpu };
    let (_, mut base) = load_pretrained(&pretrained, &ctx.dev, cfg.tap_block)?;
    if let Some(m) = cfg.min_std {
        base.policy.cfg.min_std = m;
    }
    if let Some(w) = cfg.router_window {
        base.policy.cfg.router_window = w;
    }
    if cfg.method == Method::L2m {
        // L2M's modulators have rank 8 everywhere: the same base weights (the var map's),
        // expert libraries of that rank
        let mut pc = base.policy.cfg.clone();
        pc.rank = l2m::RANK;
        pc.rank_clip = l2m::RANK;
        base.policy = Policy::new(pc, candle_nn::VarBuilder::from_varmap(&base.varmap, DType::F32, &ctx.dev))?;
    }
    let pcfg = base.policy.cfg.clone();
    let t_load = Instant::now();
    let tasks = opts
        .manifest
        .tasks
        .iter()
        .map(|t| TaskData::load(t, &pcfg, Source::Cache).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<Vec<_>>>()?;
    log(format!("loaded {} tasks from caches in {:.1}s", tasks.len(), t_load.elapsed().as_secs_f64()));
    let rule = Rule::of_method(cfg.method);
    let mut meta = PolicyMeta {
        format: LIFELONG_FORMAT.into(),
        method: cfg.method.name().into(),
        policy: pcfg.clone(),
        experts: 0,
        experts_per_group: Vec::new(),
        router: None,
        oracle: rule == Rule::TaskOneHot,
        fixed_coefficients: rule == Rule::AllOnes,
        packnet_masks: Vec::new(),
        iscil_prototypes: Vec::new(),
        tail_copies: Vec::new(),
        l2m: None,
        encoder: pretrained.clone(),
        encoder_sha256: encoders.weights_sha256,
        image_size: encoders.image_size,
        image_convention: tasks[0].convention.clone(),
        cache_dtype: encoders.cache_dtype,
        slot: 0,
        instructions: Vec::new(),
    };
    if cfg.method == Method::Multitask {
        if start == 0 {
            multitask::multitask(&ctx, &tasks, base, &mut meta)?;
        }
        return results::write_results(&ctx, &tasks, &opts.manifest);
    }
    let mut state = if start == 0 {
        base
    } else {
        let (m, l) = load_lifelong(&task_dir(run, start - 1), &ctx.dev)?;
        meta = m;
        l
    };
    let mut ewc = Ewc::new(cfg.ewc_gamma, cfg.ewc_lambda);
    if start > 0 && cfg.method == Method::Ewc {
        ewc = Ewc::load(task_dir(run, start - 1).join("ewc.safetensors"), cfg.ewc_gamma, cfg.ewc_lambda, &ctx.dev)?;
    }
    let mut pack = None;
    if cfg.method == Method::Packnet {
        let named = packnet::masked_vars(&state.varmap)?;
        let masks: Vec<PathBuf> = (0..start).map(|k| packnet::mask_path(run, k)).collect();
        pack = Some(PackNet::read(&masks, &named)?);
    }
    let end = opts.stop_after.map(|s| s.min(tasks.len())).unwrap_or(tasks.len());
    for slot in start..end {
        state = task::learn_task(&ctx, &tasks, slot, state, &mut meta, &mut ewc, &mut pack)?;
        rundir::set_last(run, slot)?;
        results::write_results(&ctx, &tasks, &opts.manifest)?;
    }
    results::write_results(&ctx, &tasks, &opts.manifest)
}
