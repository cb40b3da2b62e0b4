//! `dmpel-learn lifelong`: tasks one at a time from a pretrained policy, with DMPEL
//! (METHOD.md §3–§5) or a baseline (§8), all on the same policy code. They differ only
//! where the method differs:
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
//! | `packnet` | the still-free elements of every weight matrix; then 25% of them kept, retrained, frozen ([`super::packnet`]); task i evaluated with the elements of tasks ≤ i | – |
//! | `multitask` | every base weight, all tasks at once (the upper bound) | – |
//!
//! Resumption is per task: a run's `last` names the newest finished task folder; every
//! random draw of task K comes from generators seeded by (seed, K), so a resumed run
//! ends where an uninterrupted one does.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::checkpoint::{
    load_lifelong, load_pretrained, read_pretrained_config, save_lifelong, Loaded, PolicyMeta, LIFELONG_FORMAT,
};
use super::data::{cache_batch, samples, shuffle, Batch, Manifest, Sample, Source, TaskData};
use super::ewc::Ewc;
use super::gmm::ActionChoice;
use super::iscil::{self, Skills};
use super::l2m::{self, Keys, L2mConfig};
use super::packnet::{self, PackNet, Trains};
use super::policy::{Policy, RouterWindow, SUBMODULES};
use super::render::RenderMeshes;
use super::replay::ReplayBuffer;
use super::rng::SplitMix64;
use super::router::{top_k_sizes, Router, RouterConfig};
use super::tail;
use super::train::{ElementMask, GradStats, OptimConfig, Trainer};
use crate::embed::cache::check_cache;
use crate::embed::{locate, Encoder, StoreDType};
use crate::results::{self, EvalReport, Params, Results, Seconds, SelectionSource};

/// The lifelong methods. A closed enum: a new method is a compile error wherever it must be handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Dmpel,
    SeqftFull,
    SeqftFrozen,
    SeqftLora,
    Er,
    Ewc,
    Tail,
    TailPaper,
    Iscil,
    L2m,
    Packnet,
    Multitask,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Dmpel => "dmpel",
            Method::SeqftFull => "seqft-full",
            Method::SeqftFrozen => "seqft-frozen",
            Method::SeqftLora => "seqft-lora",
            Method::Er => "er",
            Method::Ewc => "ewc",
            Method::Tail => "tail",
            Method::TailPaper => "tail-paper",
            Method::Iscil => "iscil",
            Method::L2m => "l2m",
            Method::Packnet => "packnet",
            Method::Multitask => "multitask",
        }
    }

    /// Sub-modules whose base weights train.
    fn base_groups(self) -> &'static [usize] {
        match self {
            Method::SeqftFull | Method::Er | Method::Ewc | Method::Packnet | Method::Multitask => &[0, 1, 2, 3, 4, 5],
            Method::SeqftFrozen => &[2, 3, 4, 5],
            Method::TailPaper => &tail::COPIED,
            Method::Dmpel | Method::SeqftLora | Method::Tail | Method::Iscil | Method::L2m => &[],
        }
    }

    fn uses_experts(self) -> bool {
        matches!(
            self,
            Method::Dmpel | Method::SeqftLora | Method::Tail | Method::TailPaper | Method::Iscil | Method::L2m
        )
    }
}

/// How the checkpoint of each task is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Closed-loop success in the simulator on the selection initial states.
    ClosedLoop,
    /// Held-out demonstration NLL (the last `--heldout` demos of each task), lower is better.
    HeldoutNll,
    /// The last epoch.
    Last,
}

impl Selection {
    /// What `results.json` calls it.
    fn source(self) -> SelectionSource {
        match self {
            Selection::ClosedLoop => SelectionSource::ClosedLoop,
            Selection::HeldoutNll => SelectionSource::HeldoutNll,
            Selection::Last => SelectionSource::Last,
        }
    }
}

/// Router growth at a new task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RouterGrowth {
    /// The paper: one more output per sub-module in the last layer.
    Grow,
    /// The release: a new router per task, last bias so every coefficient starts at 1/k.
    Rebuild,
}

/// The closed-loop evaluator: `tools/dmpel-sim eval` (pipelines/RUNS.md).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalConfig {
    pub program: PathBuf,
    pub suite: String,
    pub workers: usize,
    pub selection_episodes: usize,
    pub report_episodes: usize,
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// How the evaluated policy reads its actions (`tools/dmpel-sim eval --action`);
    /// None: the evaluator's default (the likeliest mode's mean).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<ActionChoice>,
    /// The visual meshes the evaluator's cameras draw (`eval --render-meshes`); None: the
    /// evaluator's default (simplified).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub render_meshes: Option<RenderMeshes>,
}

/// Everything a lifelong run is asked to do (stored in `run.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LifelongConfig {
    pub method: Method,
    pub epochs: usize,
    pub batch: usize,
    pub optim: OptimConfig,
    /// Evaluate every this many epochs (and always at the last).
    pub eval_every: usize,
    pub selection: Selection,
    pub heldout: usize,
    pub top_k: usize,
    pub router_growth: RouterGrowth,
    pub router_dropout: f64,
    pub replay_ratio: f64,
    pub replay_epochs: usize,
    /// Pruning (METHOD.md §5.5): drop experts whose accumulated coefficient is at most
    /// this (ξ), every `prune_every` tasks. The accumulated coefficient is a SUM over the
    /// tasks since the last pruning of the expert's per-sample MEAN coefficient on that
    /// task's training windows (the kept router). None: no pruning (the release).
    #[serde(default)]
    pub prune_threshold: Option<f64>,
    #[serde(default = "one")]
    pub prune_every: usize,
    pub er_fraction: f64,
    pub er_batch: usize,
    pub ewc_gamma: f64,
    pub ewc_lambda: f64,
    /// PackNet: the share of a task's free elements it keeps (the paper: 25%).
    #[serde(default = "packnet_keep")]
    pub packnet_keep: f64,
    /// PackNet: epochs of retraining the kept elements after pruning.
    #[serde(default = "packnet_retrain_epochs")]
    pub packnet_retrain_epochs: usize,
    /// The tap path: image-tower blocks from this one on train with experts (caches
    /// computed with `--tap-block` the same).
    #[serde(default)]
    pub tap_block: Option<usize>,
    pub seed: u64,
    #[serde(default)]
    pub eval: Option<EvalConfig>,
    /// Overrides the pretrained policy's GMM std floor (`--min-std`), stored in every checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_std: Option<f64>,
    /// Overrides which window steps the router averages (`--router-window`), stored in
    /// every checkpoint so that the runtime averages the same ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub router_window: Option<RouterWindow>,
    /// DMPEL: the router's learning rate while a task trains (`--router-lr`; None: the
    /// experts' `optim.lr`). The schedule scales both alike.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub router_lr: Option<f64>,
}

impl LifelongConfig {
    pub fn new(method: Method) -> Self {
        LifelongConfig {
            method,
            epochs: 10,
            batch: 32,
            optim: OptimConfig::default(),
            eval_every: 2,
            selection: Selection::HeldoutNll,
            heldout: 1,
            top_k: 3,
            router_growth: RouterGrowth::Grow,
            router_dropout: 0.15,
            replay_ratio: 0.05,
            replay_epochs: 10,
            prune_threshold: None,
            prune_every: 1,
            er_fraction: 0.2,
            er_batch: 32,
            ewc_gamma: 0.9,
            ewc_lambda: 5e4,
            packnet_keep: packnet::KEEP,
            packnet_retrain_epochs: packnet_retrain_epochs(),
            tap_block: None,
            seed: 0,
            eval: None,
            min_std: None,
            router_window: None,
            router_lr: None,
        }
    }
}

fn one() -> usize {
    1
}

fn packnet_keep() -> f64 {
    packnet::KEEP
}

fn packnet_retrain_epochs() -> usize {
    2
}

/// One pruning: after task `after_task`, experts `removed` of sub-module `group`
/// (indices at that time) left every layer and the router (`task-KK/pruning.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PruneEvent {
    pub after_task: usize,
    pub group: usize,
    pub removed: Vec<usize>,
}

/// Every pruning of finished tasks before `slot`, in order.
fn prune_events(run: &Path, slot: usize) -> anyhow::Result<Vec<PruneEvent>> {
    let mut out = Vec::new();
    for k in 0..slot {
        let p = task_dir(run, k).join("pruning.json");
        if let Ok(text) = std::fs::read_to_string(&p) {
            let ev: Vec<PruneEvent> =
                serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
            out.extend(ev);
        }
    }
    Ok(out)
}

/// Task `k`'s replay samples in today's expert numbering (later prunings applied).
fn read_replay(run: &Path, k: usize, events: &[PruneEvent]) -> anyhow::Result<ReplayBuffer> {
    let mut b = ReplayBuffer::read(task_dir(run, k).join("replay.mcap"))?;
    for e in events.iter().filter(|e| e.after_task >= k) {
        b.remove_experts(e.group, &e.removed)?;
    }
    Ok(b)
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunFile {
    pub format: String,
    pub method: Method,
    pub suite: String,
    pub pretrained: PathBuf,
    pub tasks: Vec<super::data::TaskSpec>,
    pub config: LifelongConfig,
}

pub const RUN_FORMAT: &str = "dmpel.run";

/// Per-task training record (`state.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TaskState {
    pub slot: usize,
    pub epochs: usize,
    pub losses: Vec<f64>,
    /// Gradient norms before clipping, per epoch, and how often clipping fired.
    #[serde(default)]
    pub grad_norms: Vec<GradStats>,
    pub evaluated_epochs: Vec<usize>,
    /// Selection score per evaluated epoch: success (closed loop) or held-out NLL.
    pub scores: Vec<f64>,
    pub chosen_epoch: usize,
    pub trainable: usize,
    /// Every parameter of the policy after the task (base, experts, router).
    #[serde(default)]
    pub total: usize,
    pub experts: usize,
    pub replay_samples: usize,
    pub replay_bytes: usize,
    pub er_bytes: usize,
    pub replay_loss: Vec<f64>,
    /// Mean coefficient per sub-module and expert on this task's training windows under the KEPT
    /// checkpoint's router (the chosen epoch, before coefficient replay); L2M: the share of
    /// the windows that retrieve each modulator under the kept keys.
    pub activation: Vec<Vec<f64>>,
    /// Experts per sub-module after this task (after pruning).
    #[serde(default)]
    pub experts_per_group: Vec<usize>,
    #[serde(default)]
    pub pruned: Vec<PruneEvent>,
    /// PackNet: mean loss per epoch of retraining the kept elements.
    #[serde(default)]
    pub retrain_loss: Vec<f64>,
    /// What the method stores beyond the policy's weights after this task (PackNet: the
    /// mask files of every task so far; IsCiL: the prototype files; tail-paper: every
    /// task's copy of state, fusion and head; L2M: its pool of modulators and their keys,
    /// f32, which live in `policy.safetensors`), bytes.
    #[serde(default)]
    pub storage_bytes: usize,
    pub wall_s: f64,
}

fn task_dir(run: &Path, slot: usize) -> PathBuf {
    run.join(format!("task-{slot:02}"))
}

/// L2M on a batch: the query of every window, the modulator it retrieves, and the
/// coefficients (one-hot at it in the pool's groups).
fn l2m_choice(policy: &Policy, keys: &Keys, batch: &Batch) -> anyhow::Result<(Tensor, Vec<usize>, Tensor)> {
    let steps = policy.cfg.router_window.mask(&batch.mask)?;
    let q = l2m::query(policy, &batch.inputs, &steps)?;
    let chosen = keys.select(&q)?;
    let c = l2m::coefficients(&chosen, &policy.experts_per_group(), batch.mask.device())?;
    Ok((q, chosen, c))
}

/// Router input of a batch and the coefficients for `method` (L2M: from `l2m`, the
/// policy and its keys).
fn coefficients(
    method: Method,
    router: Option<&Router>,
    l2m: Option<(&Policy, &Keys)>,
    batch: &Batch,
    d: usize,
    dropout: Option<&mut SplitMix64>,
) -> anyhow::Result<(Option<Tensor>, Option<Tensor>)> {
    let b = batch.slots.len();
    let dev = batch.mask.device();
    match method {
        Method::L2m => {
            let (policy, keys) = l2m.context("L2M needs the policy and its keys")?;
            Ok((Some(l2m_choice(policy, keys, batch)?.2), None))
        }
        Method::Dmpel => {
            let router = router.context("DMPEL needs a router")?;
            // the clean coefficients are what replay stores; training sees them after dropout
            let clean = router.forward(&batch.router_input, None)?; // (B, M·D), top-k
            let train = match dropout {
                Some(rng) => rng.drop_entries(&clean, router.config().dropout)?,
                None => clean.clone(),
            };
            Ok((Some(train), Some(clean)))
        }
        Method::SeqftLora => Ok((Some(Tensor::ones((b, SUBMODULES.len() * d), DType::F32, dev)?), None)),
        Method::Tail | Method::TailPaper | Method::Iscil => Ok((Some(one_hot(&batch.slots, d, dev)?), None)),
        _ => Ok((None, None)),
    }
}

/// Coefficients (B, M·D) one-hot at each sample's expert `experts[i]` in every sub-module.
fn one_hot(experts: &[usize], d: usize, dev: &Device) -> anyhow::Result<Tensor> {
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

/// Coefficients for inference (the runtime): the same rules without dropout; IsCiL's
/// from the skill retrieved by `skills` (the checkpoint's prototypes); L2M's from the
/// modulator whose key is most similar to the query (`l2m`: the keys and the query of
/// [`l2m::query`]).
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
    if d == 0 {
        return Ok(None);
    }
    let m = SUBMODULES.len();
    if let Some((keys, q)) = l2m {
        let sizes = if meta.experts_per_group.is_empty() { vec![d; m] } else { meta.experts_per_group.clone() };
        return Ok(Some(l2m::coefficients(&keys.select(q)?, &sizes, r.device())?));
    }
    if meta.l2m.is_some() {
        bail!("an L2M checkpoint's coefficients need its keys and the query");
    }
    if let Some(s) = skills {
        return Ok(Some(one_hot(&s.retrieve(&iscil::context(r, &meta.policy)?)?, d, r.device())?));
    }
    if meta.oracle {
        return Ok(Some(one_hot(&[slot], d, r.device())?));
    }
    if meta.fixed_coefficients {
        return Ok(Some(Tensor::ones((1, m * d), DType::F32, r.device())?));
    }
    let router = router.context("checkpoint has routed experts but no router")?;
    let k = top_k.unwrap_or(router.config().top_k);
    let s = router.scores(r)?;
    Ok(Some(top_k_sizes(&s, &router.config().group_sizes(), k)?))
}

/// Closed-loop success of a checkpoint on tasks (ids, slots) of a split; also the
/// coefficient trajectory when asked.
fn closed_loop(
    ctx: &Ctx,
    eval: &EvalConfig,
    ckpt: &Path,
    tasks: &[(usize, usize)],
    split: &str,
    episodes: usize,
    record: bool,
) -> anyhow::Result<(Vec<f64>, serde_json::Value)> {
    let (seed, log) = (ctx.cfg.seed, ctx.log);
    let out = ckpt.join(format!("eval-{split}.json"));
    let ids: Vec<String> = tasks.iter().map(|t| t.0.to_string()).collect();
    let slots: Vec<String> = tasks.iter().map(|t| t.1.to_string()).collect();
    let mut cmd = Command::new(&eval.program);
    cmd.arg("eval")
        .arg("--policy")
        .arg(ckpt)
        .args(["--suite", &eval.suite, "--tasks", &ids.join(","), "--slots", &slots.join(",")])
        .args(["--split", split, "--episodes", &episodes.to_string(), "--workers", &eval.workers.to_string()])
        .args(["--seed", &seed.to_string()])
        .arg("--out")
        .arg(&out);
    if let Some(m) = eval.max_steps {
        cmd.args(["--max-steps", &m.to_string()]);
    }
    if let Some(a) = eval.action {
        cmd.args(["--action", a.name()]);
    }
    if let Some(r) = eval.render_meshes {
        cmd.args(["--render-meshes", r.name()]);
    }
    if record {
        cmd.arg("--record-coefficients");
    }
    let t0 = Instant::now();
    let status = cmd.status().with_context(|| format!("cannot run the evaluator {}", eval.program.display()))?;
    if !status.success() {
        bail!("the evaluator {} failed ({status}) on {}", eval.program.display(), ckpt.display());
    }
    let text = std::fs::read_to_string(&out).with_context(|| format!("{}: cannot read", out.display()))?;
    let report = results::parse_eval(&out, &text, &eval_tasks(tasks)?, split)?;
    // the whole report (fields the learner does not use too) for `eval-selection.json`
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", out.display()))?;
    let rates = report.rates();
    log(format!("  eval {split} on tasks {:?}: {:?} ({:.0}s)", ids, rates, t0.elapsed().as_secs_f64()));
    Ok((rates, v))
}

/// (suite task id, slot) pairs as the evaluator's report records them.
fn eval_tasks(tasks: &[(usize, usize)]) -> anyhow::Result<Vec<(u32, usize)>> {
    tasks.iter().map(|&(id, slot)| Ok((u32::try_from(id).context("task id")?, slot))).collect()
}

/// The run's encoders and the checked caches of every task.
fn check_caches(
    pretrained: &Path,
    manifest: &Manifest,
    tap_block: Option<usize>,
) -> anyhow::Result<(String, crate::embed::preprocess::ImageSize, String)> {
    let files = locate(Some(pretrained))?;
    let enc = Encoder::load(&files, &Device::Cpu)?;
    let pc = read_pretrained_config(pretrained)?;
    let mut store = "f16".to_string();
    for t in &manifest.tasks {
        let cache = t.cache.as_ref().with_context(|| format!("task {}: no embedding cache", t.name))?;
        let f = crate::embed::cache::CacheFile::open(cache)?;
        let dtype = match f.record().get("dtype").map(String::as_str) {
            Some("f32") => StoreDType::F32,
            _ => StoreDType::F16,
        };
        store = dtype.name().to_string();
        let tap = f.record().get("tap_block").and_then(|b| b.parse().ok());
        if tap_block.is_some() && tap != tap_block {
            bail!(
                "{}: computed with tap_block {:?}; the run taps block {:?} (cache-embeddings --tap-block)",
                cache.display(),
                tap,
                tap_block
            );
        }
        let id = enc.identity(pc.image_size, tap, dtype);
        check_cache(&t.prepared, cache, &id)
            .with_context(|| format!("the cache of task `{}` was not computed from this pretrained policy", t.name))?;
    }
    Ok((enc.weights_sha256, pc.image_size, store))
}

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
    let mut start = 0;
    if run.exists() {
        if opts.resume {
            let text = std::fs::read_to_string(run.join("run.json"))
                .with_context(|| format!("{}: not a run directory (no run.json)", run.display()))?;
            let old: RunFile = serde_json::from_str(&text)?;
            if serde_json::to_value(&old)? != serde_json::to_value(&runfile)? {
                bail!("{}: was started with other settings (run.json differs); use another --out", run.display());
            }
            if let Ok(last) = std::fs::read_to_string(run.join("last")) {
                let last = last.trim();
                start = last.strip_prefix("task-").and_then(|n| n.parse::<usize>().ok()).map(|n| n + 1).unwrap_or(0);
                log(format!("resuming {} after {last}", run.display()));
            }
        } else if opts.overwrite {
            std::fs::remove_dir_all(run).with_context(|| format!("{}: cannot remove", run.display()))?;
        } else {
            bail!("{}: already exists (pass --resume to continue it or --overwrite to start over)", run.display());
        }
    }
    std::fs::create_dir_all(run)?;
    write_atomic(&run.join("run.json"), &serde_json::to_string_pretty(&runfile)?)?;
    let (encoder_sha, image_size, cache_dtype) = check_caches(&pretrained, &opts.manifest, cfg.tap_block)?;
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
    let mut meta = PolicyMeta {
        format: LIFELONG_FORMAT.into(),
        method: cfg.method.name().into(),
        policy: pcfg.clone(),
        experts: 0,
        experts_per_group: Vec::new(),
        router: None,
        oracle: matches!(cfg.method, Method::Tail | Method::TailPaper),
        fixed_coefficients: cfg.method == Method::SeqftLora,
        packnet_masks: Vec::new(),
        iscil_prototypes: Vec::new(),
        tail_copies: Vec::new(),
        l2m: None,
        encoder: pretrained.clone(),
        encoder_sha256: encoder_sha,
        image_size,
        image_convention: tasks[0].convention.clone(),
        cache_dtype,
        slot: 0,
        instructions: Vec::new(),
    };
    if cfg.method == Method::Multitask {
        if start == 0 {
            multitask(&ctx, &tasks, base, &mut meta)?;
        }
        return write_results(&ctx, &tasks, &opts.manifest);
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
        state = learn_task(&ctx, &tasks, slot, state, &mut meta, &mut ewc, &mut pack)?;
        write_atomic(&run.join("last"), &format!("task-{slot:02}\n"))?;
        write_results(&ctx, &tasks, &opts.manifest)?;
    }
    write_results(&ctx, &tasks, &opts.manifest)
}

fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("{}: cannot write", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot rename", path.display()))?;
    Ok(())
}

/// Samples of the training and held-out demos of a task.
fn split_samples(cfg: &LifelongConfig, slot: usize, t: &TaskData) -> (Vec<Sample>, Vec<Sample>) {
    let n = t.episodes.len();
    let hold = if cfg.selection == Selection::HeldoutNll { cfg.heldout.min(n.saturating_sub(1)) } else { 0 };
    let train: Vec<usize> = (0..n - hold).collect();
    let held: Vec<usize> = (n - hold..n).collect();
    (samples(slot, t, Some(&train)), samples(slot, t, Some(&held)))
}

/// Held-out NLL of `st` (its policy, router and keys) under `method`'s coefficients.
fn heldout_nll(
    st: &Loaded,
    method: Method,
    tasks: &[&TaskData],
    slots: &[usize],
    held: &[Sample],
    dev: &Device,
) -> anyhow::Result<f64> {
    let policy = &st.policy;
    let (mut sum, mut n) = (0.0, 0.0);
    for chunk in held.chunks(64) {
        let b = cache_batch(tasks, chunk, slots, &policy.cfg, dev)?;
        let (c, _) = coefficients(
            method,
            st.router.as_ref(),
            st.keys.as_ref().map(|k| (policy, k)),
            &b,
            policy.experts(),
            None,
        )?;
        let out = policy.forward(&b.inputs, c.as_ref(), None)?;
        let (s, k) = out.nll_sum(&b.actions, &b.mask)?;
        sum += s;
        n += k;
    }
    Ok(sum / n.max(1.0))
}

/// Learns task `slot`; returns the state after it (chosen checkpoint, after replay).
fn learn_task(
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
    let seed = cfg.seed ^ (slot as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let task = &all[slot];
    log(format!("== task {slot} ({}): {}", task.spec.task_id, task.instruction));
    // 1. experts and router
    st.policy.set_base_trainable(method.base_groups());
    match method {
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
        _ => {}
    }
    let d = st.policy.experts();
    if method == Method::Dmpel {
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
    }
    // 2. data: this task (training/held-out), ER's memory of earlier tasks
    let refs: Vec<&TaskData> = all.iter().collect();
    let slots: Vec<usize> = (0..all.len()).collect();
    let (mut train, held) = split_samples(cfg, slot, task);
    let mut memory: Vec<Sample> = Vec::new();
    if method == Method::Er {
        for (k, t) in all.iter().enumerate().take(slot) {
            let (mut s, _) = split_samples(cfg, k, t);
            let mut rng = SplitMix64::new(cfg.seed ^ ((k as u64 + 1) * 0xE5E5_0001));
            shuffle(&mut s, &mut rng);
            s.truncate(((s.len() as f64) * cfg.er_fraction).round() as usize);
            memory.extend(s);
        }
    }
    // 2b. IsCiL: the new skill's prototypes, from the contexts of the task's training
    // windows (frozen embeddings: known before training, so every epoch's checkpoint retrieves)
    let storage = if method == Method::Iscil {
        let mut contexts = Vec::new();
        for chunk in train.chunks(cfg.batch) {
            let b = cache_batch(&refs, chunk, &slots, &st.policy.cfg, dev)?;
            contexts.push(iscil::context(&b.router_input, &st.policy.cfg)?);
        }
        let protos = iscil::prototypes(&Tensor::cat(&contexts, 0)?, seed ^ 0x4953_4349)?;
        iscil::write_prototypes(&protos, &iscil::prototypes_path(ctx.run, slot))?;
        let run = std::fs::canonicalize(ctx.run)?;
        meta.iscil_prototypes = (0..=slot).map(|k| iscil::prototypes_path(&run, k)).collect();
        let bytes = meta
            .iscil_prototypes
            .iter()
            .map(|p| std::fs::metadata(p).map(|m| m.len() as usize))
            .sum::<std::io::Result<usize>>()?;
        log(format!("  IsCiL: {} prototypes of the skill, {bytes} bytes of prototypes", protos.dim(0)?));
        bytes
    } else {
        0
    };
    // 3. trainable vars (PackNet: only the free elements of its masked tensors)
    let mut vars: Vec<Var> = Vec::new();
    let trained_base = named_base(&st, method.base_groups())?;
    let mut masks: Vec<ElementMask> = Vec::new();
    if let Some(p) = pack.as_ref().filter(|_| method == Method::Packnet) {
        if p.tasks() != slot {
            bail!("PackNet: {} task masks before task {slot}", p.tasks());
        }
        let named = packnet::masked_vars(&st.varmap)?;
        masks = p.element_masks(&named, Trains::Free)?;
        vars.extend(named.into_iter().map(|(_, v)| v));
    } else {
        vars.extend(trained_base.iter().map(|(_, v)| v.clone()));
    }
    if method == Method::L2m {
        // the whole pool (the newest experts too: none is left newest) and the keys
        vars.extend(st.policy.thaw_experts()?);
        vars.extend(st.keys.as_ref().context("L2M's keys")?.named_vars().into_iter().map(|(_, v)| v));
    }
    vars.extend(st.policy.expert_vars());
    let router_vars: Vec<Var> =
        st.router.as_ref().map(|r| r.named_vars().into_iter().map(|(_, v)| v).collect()).unwrap_or_default();
    let trainable: usize = if masks.is_empty() {
        vars.iter().chain(&router_vars).map(|v| v.elem_count()).sum()
    } else {
        masks.iter().map(ElementMask::count).sum::<candle_core::Result<usize>>()?
            + router_vars.iter().map(|v| v.elem_count()).sum::<usize>()
    };
    let per_epoch = train.len().div_ceil(cfg.batch);
    let router_scale = cfg.router_lr.map_or(1.0, |lr| lr / cfg.optim.lr);
    let groups = vec![(vars, 1.0), (router_vars, router_scale)];
    let mut trainer = Trainer::with_groups(groups, cfg.optim.clone(), per_epoch * cfg.epochs)?.with_masks(masks)?;
    let mut rng = SplitMix64::new(seed ^ 0x0053_4855);
    let mut drop_rng = SplitMix64::new(seed ^ 0x0044_524f);
    let mut mem_rng = SplitMix64::new(seed ^ 0x004d_454d);
    let mut replay_rng = SplitMix64::new(seed ^ 0x0052_4550);
    let mut new_replay = ReplayBuffer::new(SUBMODULES.len(), st.policy.cfg.router_input());
    let sizes = st.policy.experts_per_group();
    let width: usize = sizes.iter().sum();
    let mut c_total = vec![0f64; width.max(1)];
    let mut c_count = 0usize;
    let tmp = ctx.run.join(format!(".task-{slot:02}.epochs"));
    let _ = std::fs::remove_dir_all(&tmp);
    let mut ts =
        TaskState { slot, epochs: cfg.epochs, trainable, experts: d, storage_bytes: storage, ..Default::default() };
    let mut best: Option<(f64, usize)> = None; // (score, epoch); higher is better
    let sel_eval = cfg.eval.clone().filter(|_| cfg.selection == Selection::ClosedLoop);
    let mut selection_log = Vec::new();
    log(format!(
        "  trainable parameters: {trainable}; experts per layer: {d}; {} windows, {per_epoch} batches/epoch",
        train.len()
    ));
    for epoch in 1..=cfg.epochs {
        let te = Instant::now();
        shuffle(&mut train, &mut rng);
        let last = epoch == cfg.epochs;
        let mut sum = 0.0;
        for chunk in train.chunks(cfg.batch) {
            let mut picks = chunk.to_vec();
            if !memory.is_empty() {
                for _ in 0..cfg.er_batch {
                    picks.push(memory[(mem_rng.next_u64() % memory.len() as u64) as usize]);
                }
            }
            let b = cache_batch(&refs, &picks, &slots, &st.policy.cfg, dev)?;
            let (c, pull) = match (method, st.keys.as_ref()) {
                (Method::L2m, Some(keys)) => {
                    let (q, chosen, c) = l2m_choice(&st.policy, keys, &b)?;
                    (Some(c), Some(keys.pull_loss(&q, &chosen)?))
                }
                _ => (coefficients(method, st.router.as_ref(), None, &b, d, Some(&mut drop_rng))?.0, None),
            };
            let out = st.policy.forward(&b.inputs, c.as_ref(), Some(&mut drop_rng))?;
            let mut loss = out.nll(&b.actions, &b.mask)?;
            sum += loss.to_scalar::<f32>()? as f64;
            if let Some(pull) = pull {
                loss = (loss + (pull * l2m::PULL)?)?;
            }
            if method == Method::Ewc && ewc.is_active() {
                loss = (loss + ewc.penalty(&trained_base)?)?;
            }
            if method == Method::Ewc && last {
                let grads = out.nll(&b.actions, &b.mask)?.backward()?;
                ewc.accumulate(&grads, &trained_base)?;
            }
            trainer.step(&loss)?;
        }
        let mean = sum / per_epoch.max(1) as f64;
        ts.losses.push(mean);
        let gs = trainer.take_grad_stats();
        log(format!(
            "  epoch {epoch}/{} loss {mean:.4} ({:.1}s); {}",
            cfg.epochs,
            te.elapsed().as_secs_f64(),
            gs.summary()
        ));
        ts.grad_norms.push(gs);
        if epoch % cfg.eval_every.max(1) == 0 || last {
            let score = match cfg.selection {
                Selection::ClosedLoop => {
                    let eval = sel_eval.as_ref().context("--selection closed-loop needs the evaluator (--sim)")?;
                    let dir = tmp.join(format!("epoch-{epoch:02}"));
                    let mut m = meta.clone();
                    set_experts(&mut m, &st.policy);
                    m.router = st.router.as_ref().map(|r| r.config().clone());
                    m.slot = slot;
                    m.instructions = all[..=slot].iter().map(|t| t.instruction.clone()).collect();
                    save_lifelong(&dir, &m, &st)?;
                    let (rates, v) = closed_loop(
                        ctx,
                        eval,
                        &dir,
                        &[(task.spec.task_id, slot)],
                        "selection",
                        eval.selection_episodes,
                        false,
                    )?;
                    selection_log.push(serde_json::json!({"epoch": epoch, "result": v}));
                    rates[0]
                }
                Selection::HeldoutNll => {
                    let nll = heldout_nll(&st, method, &refs, &slots, &held, dev)?;
                    log(format!("  held-out NLL {nll:.4}"));
                    let dir = tmp.join(format!("epoch-{epoch:02}"));
                    let mut m = meta.clone();
                    set_experts(&mut m, &st.policy);
                    m.router = st.router.as_ref().map(|r| r.config().clone());
                    save_lifelong(&dir, &m, &st)?;
                    nll
                }
                Selection::Last => 0.0,
            };
            ts.evaluated_epochs.push(epoch);
            ts.scores.push(score);
            let better = match cfg.selection {
                Selection::ClosedLoop => best.is_none_or(|(s, _)| score > s),
                Selection::HeldoutNll => best.is_none_or(|(s, _)| -score > s),
                Selection::Last => true,
            };
            if better {
                best = Some((if cfg.selection == Selection::HeldoutNll { -score } else { score }, epoch));
            }
        }
    }
    // 4. keep the earliest best epoch
    let chosen = best.map(|b| b.1).unwrap_or(cfg.epochs);
    ts.chosen_epoch = chosen;
    set_experts(meta, &st.policy);
    meta.slot = slot;
    meta.instructions = all[..=slot].iter().map(|t| t.instruction.clone()).collect();
    if chosen != cfg.epochs && cfg.selection != Selection::Last {
        let (_, l) = load_lifelong(&tmp.join(format!("epoch-{chosen:02}")), dev)?;
        st = l;
        st.policy.set_base_trainable(method.base_groups());
        log(format!("  chose epoch {chosen}"));
    }
    // 4b. DMPEL: the replay samples and the activations come from the KEPT router (the
    // chosen epoch's, before replay), clean (no dropout), over this task's training windows
    if method == Method::Dmpel {
        let router = st.router.as_ref().context("router")?;
        for chunk in train.chunks(cfg.batch) {
            let b = cache_batch(&refs, chunk, &slots, &st.policy.cfg, dev)?;
            let clean = router.forward(&b.router_input, None)?; // (B, M·D), top-k
            let r: Vec<Vec<f32>> = b.router_input.to_vec2()?;
            let cv: Vec<Vec<f32>> = clean.to_vec2()?;
            for (ri, ci) in r.iter().zip(&cv) {
                for (acc, x) in c_total.iter_mut().zip(ci) {
                    *acc += *x as f64;
                }
                c_count += 1;
                if replay_rng.uniform() < cfg.replay_ratio {
                    new_replay.push_sized(slot as u32, ri, ci, &sizes)?;
                }
            }
        }
    }
    // 4b'. TAIL (the paper's): the task's copy of state, fusion and head, from the kept epoch
    if method == Method::TailPaper {
        tail::write_copy(&tail::copied_vars(&st.varmap)?, &tail::copy_path(ctx.run, slot))?;
        let run = std::fs::canonicalize(ctx.run)?;
        meta.tail_copies = (0..=slot).map(|k| tail::copy_path(&run, k)).collect();
        ts.storage_bytes = meta
            .tail_copies
            .iter()
            .map(|p| std::fs::metadata(p).map(|m| m.len() as usize))
            .sum::<std::io::Result<usize>>()?;
    }
    // 4b''. L2M: which modulator the kept keys retrieve on the task's training windows
    // (the activation figure), and the pool and keys as the method's storage (f32)
    if method == Method::L2m {
        let keys = st.keys.as_ref().context("L2M's keys")?;
        let offsets: Vec<usize> = sizes.iter().scan(0, |a, &n| Some(std::mem::replace(a, *a + n))).collect();
        for chunk in train.chunks(cfg.batch) {
            let b = cache_batch(&refs, chunk, &slots, &st.policy.cfg, dev)?;
            for j in l2m_choice(&st.policy, keys, &b)?.1 {
                for g in (0..SUBMODULES.len()).filter(|&g| sizes[g] > j) {
                    c_total[offsets[g] + j] += 1.0;
                }
                c_count += 1;
            }
        }
        let pool: usize = st.policy.expert_tensors().values().map(|t| t.elem_count()).sum();
        let key_count: usize = keys.named_vars().iter().map(|(_, v)| v.elem_count()).sum();
        ts.storage_bytes = 4 * (pool + key_count);
        let used: Vec<usize> = (0..sizes[l2m::ADAPTED[0]]).filter(|&j| c_total[j] > 0.0).collect();
        log(format!(
            "  L2M: modulators retrieved on the task's windows {used:?}; pool and keys {} bytes",
            ts.storage_bytes
        ));
    }
    // 4c. PackNet: the task's share of the free elements, retrained, then its mask file
    if let Some(p) = pack.as_mut().filter(|_| method == Method::Packnet) {
        let named = packnet::masked_vars(&st.varmap)?;
        let kept = p.prune(&named, cfg.packnet_keep)?;
        let masks = p.element_masks(&named, Trains::Owned(slot))?;
        ts.retrain_loss = packnet_retrain(ctx, &st, masks, &train, &refs, &slots, seed)?;
        p.write_task(slot, &packnet::mask_path(ctx.run, slot))?;
        let run = std::fs::canonicalize(ctx.run)?;
        meta.packnet_masks = (0..=slot).map(|k| packnet::mask_path(&run, k)).collect();
        ts.storage_bytes = (slot + 1) * p.file_bytes()?;
        log(format!(
            "  PackNet: kept {kept} of {} elements ({} free), retrain loss {:?}; masks {} bytes",
            p.elements(),
            p.free(),
            ts.retrain_loss,
            ts.storage_bytes
        ));
    }
    // freeze this task's expert (SeqFT-LoRA's is thawed again at the next task)
    for (_, l) in st.policy.lora_layers_mut() {
        l.library.freeze_newest()?;
    }
    // 5. coefficient replay (DMPEL)
    let offsets: Vec<usize> = sizes.iter().scan(0, |a, &n| Some(std::mem::replace(a, *a + n))).collect();
    ts.activation = (0..SUBMODULES.len())
        .map(|g| {
            (0..sizes[g]).map(|j| c_total.get(offsets[g] + j).copied().unwrap_or(0.0) / c_count.max(1) as f64).collect()
        })
        .collect();
    let dir = task_dir(ctx.run, slot);
    let mut replay_bytes = 0;
    if method == Method::Dmpel {
        let events = prune_events(ctx.run, slot)?;
        let mut buffer = ReplayBuffer::new(SUBMODULES.len(), st.policy.cfg.router_input());
        for k in 0..slot {
            buffer.extend(read_replay(ctx.run, k, &events)?)?;
        }
        ts.replay_samples = new_replay.len();
        buffer.extend(new_replay.clone())?;
        replay_bytes = buffer.payload_bytes();
        let router = st.router.as_mut().context("router")?;
        ts.replay_loss = coefficient_replay(router, &buffer, &sizes, cfg, seed, dev)?;
        log(format!(
            "  coefficient replay: {} samples ({} bytes), loss {:.5} -> {:.5}",
            buffer.len(),
            replay_bytes,
            ts.replay_loss.first().copied().unwrap_or(0.0),
            ts.replay_loss.last().copied().unwrap_or(0.0)
        ));
    }
    // 5b. pruning (DMPEL, every `prune_every` tasks)
    if let (Method::Dmpel, Some(xi)) = (method, cfg.prune_threshold) {
        if (slot + 1).is_multiple_of(cfg.prune_every.max(1)) {
            let since = prune_events(ctx.run, slot)?.last().map(|e| e.after_task + 1).unwrap_or(0);
            let mut rows: Vec<Vec<Vec<f64>>> = Vec::new();
            for k in since..slot {
                let text = std::fs::read_to_string(task_dir(ctx.run, k).join("state.json"))?;
                rows.push(serde_json::from_str::<TaskState>(&text)?.activation);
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
                new_replay.remove_experts(g, &removed)?;
                log(format!(
                    "  pruned {} experts {removed:?} (accumulated coefficients {acc:.3?} ≤ ξ = {xi})",
                    SUBMODULES[g]
                ));
                ts.pruned.push(PruneEvent { after_task: slot, group: g, removed });
            }
            set_experts(meta, &st.policy);
        }
    }
    ts.experts_per_group = st.policy.experts_per_group();
    ts.total = total_params(&st)?;
    if method == Method::Ewc {
        // θ* from the chosen checkpoint's values (its vars, after a reload)
        ewc.consolidate(&named_base(&st, method.base_groups())?, per_epoch)?;
    }
    ts.replay_bytes = replay_bytes;
    // what ER keeps: a fifth of every task's windows' raw steps (two 128² frames + low-dim)
    let (h, w) = task.frame;
    let step_bytes = st.policy.cfg.cameras.len() * h * w * 3 + 4 * (7 + 2 + 7);
    ts.er_bytes = all[..=slot].iter().map(|t| (t.steps() as f64 * cfg.er_fraction) as usize * step_bytes).sum();
    // 6. save the task folder
    meta.router = st.router.as_ref().map(|r| r.config().clone());
    let tmpdir = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmpdir);
    save_lifelong(&tmpdir, meta, &st)?;
    if method == Method::Dmpel {
        new_replay.write(tmpdir.join("replay.mcap"))?;
        if !ts.pruned.is_empty() {
            write_atomic(&tmpdir.join("pruning.json"), &serde_json::to_string_pretty(&ts.pruned)?)?;
        }
    }
    if method == Method::Ewc {
        ewc.save(tmpdir.join("ewc.safetensors"))?;
    }
    if !selection_log.is_empty() {
        write_atomic(&tmpdir.join("eval-selection.json"), &serde_json::to_string_pretty(&selection_log)?)?;
    }
    ts.wall_s = t0.elapsed().as_secs_f64();
    // 7. after the task: every task so far on the report set
    if let Some(eval) = &cfg.eval {
        let seen: Vec<(usize, usize)> = all[..=slot].iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect();
        let (_, v) = closed_loop(ctx, eval, &tmpdir, &seen, "report", eval.report_episodes, method == Method::Dmpel)?;
        let _ = v;
    }
    write_atomic(&tmpdir.join("state.json"), &serde_json::to_string_pretty(&ts)?)?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::rename(&tmpdir, &dir)?;
    let _ = std::fs::remove_dir_all(&tmp);
    log(format!(
        "  task {slot} done: trainable {trainable}, experts per sub-module {d}, replay {replay_bytes} bytes, {:.1}s",
        ts.wall_s
    ));
    Ok(st)
}

/// PackNet's retraining after pruning: `packnet_retrain_epochs` passes over the task's
/// training windows, only the kept elements (`masks`) moving. Mean loss per epoch.
fn packnet_retrain(
    ctx: &Ctx,
    st: &Loaded,
    masks: Vec<ElementMask>,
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
    let vars: Vec<Var> = masks.iter().map(|m| m.var().clone()).collect();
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

/// Every parameter: base weights, experts, router, L2M's keys.
fn total_params(st: &Loaded) -> anyhow::Result<usize> {
    let base: usize = super::checkpoint::varmap_tensors(&st.varmap)?.values().map(|t| t.elem_count()).sum();
    let experts: usize = st.policy.expert_tensors().values().map(|t| t.elem_count()).sum();
    let router: usize =
        st.router.as_ref().map(|r| r.named_vars().iter().map(|(_, v)| v.elem_count()).sum()).unwrap_or(0);
    let keys: usize = st.keys.as_ref().map(|k| k.named_vars().iter().map(|(_, v)| v.elem_count()).sum()).unwrap_or(0);
    Ok(base + experts + router + keys)
}

/// Records the policy's library sizes in its checkpoint description.
fn set_experts(meta: &mut PolicyMeta, policy: &Policy) {
    let sizes = policy.experts_per_group();
    meta.experts = policy.experts();
    meta.experts_per_group = if sizes.iter().all(|&n| n == meta.experts) { Vec::new() } else { sizes };
}

/// The base vars of the sub-modules in `groups`, sorted by name.
fn named_base(st: &Loaded, groups: &[usize]) -> anyhow::Result<Vec<(String, Var)>> {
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
    let mut trainer = Trainer::new(vars, cfg.optim.clone(), per_epoch * cfg.replay_epochs)?;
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

/// Multitask: all tasks at once, full fine-tuning, the last epoch kept (evaluating every
/// task at every 2nd epoch would cost κ times the simulator time of a lifelong method).
fn multitask(ctx: &Ctx, all: &[TaskData], mut st: Loaded, meta: &mut PolicyMeta) -> anyhow::Result<()> {
    let (cfg, log, dev) = (ctx.cfg, ctx.log, &ctx.dev);
    let t0 = Instant::now();
    st.policy.set_base_trainable(Method::Multitask.base_groups());
    let refs: Vec<&TaskData> = all.iter().collect();
    let slots: Vec<usize> = (0..all.len()).collect();
    let mut train: Vec<Sample> = all.iter().enumerate().flat_map(|(k, t)| split_samples(cfg, k, t).0).collect();
    let vars = st.varmap.all_vars();
    let trainable: usize = vars.iter().map(|v| v.elem_count()).sum();
    let per_epoch = train.len().div_ceil(cfg.batch);
    let mut trainer = Trainer::new(vars, cfg.optim.clone(), per_epoch * cfg.epochs)?;
    let mut rng = SplitMix64::new(cfg.seed ^ 0x4d54);
    let mut drop_rng = SplitMix64::new(cfg.seed ^ 0x4d55);
    let mut ts = TaskState { slot: all.len() - 1, epochs: cfg.epochs, trainable, ..Default::default() };
    log(format!("== multitask: {} tasks, {} windows, trainable {trainable}", all.len(), train.len()));
    meta.slot = all.len() - 1;
    meta.instructions = all.iter().map(|t| t.instruction.clone()).collect();
    let seen: Vec<(usize, usize)> = all.iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect();
    let held: Vec<Sample> = all.iter().enumerate().flat_map(|(k, t)| split_samples(cfg, k, t).1).collect();
    let tmp = ctx.run.join(".multitask.epochs");
    let _ = std::fs::remove_dir_all(&tmp);
    let mut best: Option<(f64, usize)> = None;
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
        // selection, as for the lifelong methods: every `eval_every` epochs, the mean over
        // all tasks (selection set, or held-out NLL), the earliest best kept
        if epoch % cfg.eval_every.max(1) == 0 || epoch == cfg.epochs {
            let dir = tmp.join(format!("epoch-{epoch:02}"));
            let score = match cfg.selection {
                Selection::ClosedLoop => {
                    let eval = cfg.eval.as_ref().context("--selection closed-loop needs the evaluator (--sim)")?;
                    save_lifelong(&dir, meta, &st)?;
                    let (rates, _) = closed_loop(ctx, eval, &dir, &seen, "selection", eval.selection_episodes, false)?;
                    rates.iter().sum::<f64>() / rates.len() as f64
                }
                Selection::HeldoutNll => {
                    save_lifelong(&dir, meta, &st)?;
                    -heldout_nll(&st, Method::Multitask, &refs, &slots, &held, dev)?
                }
                Selection::Last => 0.0,
            };
            ts.evaluated_epochs.push(epoch);
            ts.scores.push(if cfg.selection == Selection::HeldoutNll { -score } else { score });
            if best.is_none_or(|(s, _)| score > s) || cfg.selection == Selection::Last {
                best = Some((score, epoch));
            }
        }
    }
    let chosen = best.map(|b| b.1).unwrap_or(cfg.epochs);
    if chosen != cfg.epochs && cfg.selection != Selection::Last {
        let (_, l) = load_lifelong(&tmp.join(format!("epoch-{chosen:02}")), dev)?;
        st = l;
        log(format!("  chose epoch {chosen}"));
    }
    let _ = std::fs::remove_dir_all(&tmp);
    ts.chosen_epoch = chosen;
    ts.total = total_params(&st)?;
    let dir = task_dir(ctx.run, all.len() - 1);
    let tmpdir = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmpdir);
    save_lifelong(&tmpdir, meta, &st)?;
    ts.wall_s = t0.elapsed().as_secs_f64();
    if let Some(eval) = &cfg.eval {
        closed_loop(ctx, eval, &tmpdir, &seen, "report", eval.report_episodes, false)?;
    }
    write_atomic(&tmpdir.join("state.json"), &serde_json::to_string_pretty(&ts)?)?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::rename(&tmpdir, &dir)?;
    write_atomic(&ctx.run.join("last"), &format!("task-{:02}\n", all.len() - 1))?;
    Ok(())
}

/// Gathers every finished task's records into `results.json` (pipelines/RUNS.md).
fn write_results(ctx: &Ctx, all: &[TaskData], manifest: &Manifest) -> anyhow::Result<PathBuf> {
    let cfg = ctx.cfg;
    let ids: Vec<(u32, usize)> =
        eval_tasks(&all.iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect::<Vec<_>>())?;
    let mut states: Vec<TaskState> = Vec::new();
    let mut reports: Vec<EvalReport> = Vec::new();
    for k in 0..all.len() {
        let dir = task_dir(ctx.run, k);
        let state = dir.join("state.json");
        if !state.exists() {
            continue;
        }
        states.push(results::read_json(&state)?);
        if cfg.eval.is_some() {
            // the report evaluation after the task at position k: tasks 0..=k (multitask: all)
            let seen = if cfg.method == Method::Multitask { &ids[..] } else { &ids[..=k] };
            reports.push(results::read_eval(&dir.join("eval-report.json"), seen, "report")?);
        }
    }
    let res = build_results(cfg, manifest, &states, &reports)?;
    let path = ctx.run.join("results.json");
    write_atomic(&path, &serde_json::to_string_pretty(&res)?)?;
    Ok(path)
}

/// `results.json` from the finished tasks' states (in learning order) and, with a
/// closed-loop evaluator, their report evaluations (one per state).
fn build_results(
    cfg: &LifelongConfig,
    manifest: &Manifest,
    states: &[TaskState],
    reports: &[EvalReport],
) -> anyhow::Result<Results> {
    let u32s = |v: &[usize]| v.iter().map(|&n| u32::try_from(n)).collect::<Result<Vec<u32>, _>>();
    let u64s = |f: fn(&TaskState) -> usize| states.iter().map(|s| f(s) as u64).collect::<Vec<_>>();
    let per_task = |f: fn(&TaskState) -> Vec<f64>| states.iter().map(f).collect::<Vec<_>>();
    let source = cfg.selection.source();
    let chosen: Vec<usize> = match source {
        SelectionSource::Last => vec![0; states.len()],
        _ => states
            .iter()
            .map(|s| {
                s.evaluated_epochs
                    .iter()
                    .position(|&e| e == s.chosen_epoch)
                    .with_context(|| format!("task {}: chosen epoch {} was not evaluated", s.slot, s.chosen_epoch))
            })
            .collect::<anyhow::Result<_>>()?,
    };
    let epochs = match (source, states.first()) {
        (_, None) => Vec::new(),
        (SelectionSource::Last, Some(s)) => vec![u32::try_from(s.chosen_epoch)?],
        (_, Some(s)) => u32s(&s.evaluated_epochs)?,
    };
    let closed = source == SelectionSource::ClosedLoop;
    let selection = results::Selection {
        source,
        epochs,
        success: closed.then(|| per_task(|s| s.scores.clone())),
        nll: (source == SelectionSource::HeldoutNll).then(|| per_task(|s| s.scores.clone())),
        chosen,
        episodes: if closed {
            let eval = cfg.eval.as_ref().context("--selection closed-loop needs the evaluator")?;
            Some(u32::try_from(eval.selection_episodes)?)
        } else {
            None
        },
    };
    let matrix: Vec<Vec<f64>> = reports.iter().map(EvalReport::rates).collect();
    let report_episodes = match (&cfg.eval, matrix.is_empty()) {
        (Some(eval), false) => Some(u32::try_from(eval.report_episodes)?),
        _ => None,
    };
    let experts = cfg.method.uses_experts().then(|| {
        states
            .iter()
            .map(|s| {
                let sizes = if s.experts_per_group.is_empty() {
                    vec![s.experts; SUBMODULES.len()]
                } else {
                    s.experts_per_group.clone()
                };
                sizes.iter().map(|&n| n as u32).collect()
            })
            .collect()
    });
    let dmpel = cfg.method == Method::Dmpel;
    Ok(Results {
        format: results::FORMAT.into(),
        method: cfg.method.name().into(),
        suite: manifest.suite.clone(),
        tasks: manifest.tasks.iter().map(|t| t.name.clone()).collect(),
        task_ids: u32s(&manifest.tasks.iter().map(|t| t.task_id).collect::<Vec<_>>())?,
        selection,
        matrix,
        report_episodes,
        params: Params { trainable: u64s(|s| s.trainable), total: states.last().map_or(0, |s| s.total as u64) },
        submodules: cfg.method.uses_experts().then(|| SUBMODULES.iter().map(|s| s.to_string()).collect()),
        experts,
        replay_bytes: dmpel.then(|| u64s(|s| s.replay_bytes)),
        er_bytes: dmpel.then(|| u64s(|s| s.er_bytes)),
        storage_bytes: matches!(cfg.method, Method::Packnet | Method::Iscil | Method::TailPaper | Method::L2m)
            .then(|| u64s(|s| s.storage_bytes)),
        activation: matches!(cfg.method, Method::Dmpel | Method::L2m)
            .then(|| states.iter().map(|s| s.activation.clone()).collect()),
        // the report evaluation after the last finished task records the episode
        trajectory: if dmpel { reports.last().and_then(EvalReport::trajectory) } else { None },
        losses: Some(per_task(|s| s.losses.clone())),
        grad_norm: Some(states.iter().map(|s| s.grad_norms.clone()).collect()),
        replay_loss: dmpel.then(|| per_task(|s| s.replay_loss.clone())),
        wall_s: Seconds(states.iter().map(|s| (format!("task-{:02}", s.slot), s.wall_s)).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::data::{TaskSpec, MANIFEST_FORMAT};
    use crate::results::{EvalCoefficients, EvalTask, EVAL_FORMAT};

    /// Suite tasks 2 then 0: positions and suite ids differ.
    fn manifest() -> Manifest {
        let task = |task_id: usize, name: &str| TaskSpec {
            task_id,
            name: name.into(),
            prepared: PathBuf::from(format!("{name}.mcap")),
            cache: None,
        };
        Manifest {
            format: MANIFEST_FORMAT.into(),
            suite: "libero_object".into(),
            tasks: vec![task(2, "task two"), task(0, "task zero")],
        }
    }

    fn state(slot: usize, scores: [f64; 2], chosen_epoch: usize) -> TaskState {
        let d = slot + 1;
        TaskState {
            slot,
            epochs: 2,
            losses: vec![1.0, 0.5],
            evaluated_epochs: vec![1, 2],
            scores: scores.to_vec(),
            chosen_epoch,
            trainable: 100 + slot,
            total: 1000,
            experts: d,
            experts_per_group: vec![d; SUBMODULES.len()],
            replay_bytes: 64 * d,
            er_bytes: 1000 * d,
            replay_loss: vec![0.1],
            activation: vec![vec![0.5; d]; SUBMODULES.len()],
            wall_s: 10.0 + slot as f64,
            ..Default::default()
        }
    }

    /// The evaluator's report after the task at position `k`: tasks 0..=k of the order
    /// with their slots; the episode recorded is the first task's (as `tools/dmpel-sim` does).
    fn report(k: usize, rates: &[f64]) -> EvalReport {
        let ids = [2, 0];
        EvalReport {
            format: EVAL_FORMAT.into(),
            suite: "libero_object".into(),
            split: "report".into(),
            episodes_per_task: 4,
            tasks: (0..=k)
                .map(|j| EvalTask { task_id: ids[j], slot: j, success_rate: rates[j], episodes: Vec::new() })
                .collect(),
            coefficients: Some(EvalCoefficients {
                task_id: ids[0],
                init_state: 25,
                steps: vec![vec![0.5; SUBMODULES.len() * (k + 1)]; 3],
            }),
        }
    }

    fn closed_loop_config() -> LifelongConfig {
        let mut cfg = LifelongConfig::new(Method::Dmpel);
        cfg.selection = Selection::ClosedLoop;
        cfg.eval = Some(EvalConfig {
            program: PathBuf::from("tools/dmpel-sim"),
            suite: "libero_object".into(),
            workers: 1,
            selection_episodes: 3,
            report_episodes: 4,
            max_steps: None,
            action: None,
            render_meshes: None,
        });
        cfg
    }

    #[test]
    fn closed_loop_results_round_trip_through_the_report_loader() {
        let cfg = closed_loop_config();
        let states = [state(0, [0.2, 0.6], 2), state(1, [0.4, 0.4], 1)];
        let reports = [report(0, &[0.5]), report(1, &[0.25, 0.75])];
        let res = build_results(&cfg, &manifest(), &states, &reports).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let text = serde_json::to_string_pretty(&res).unwrap();
        std::fs::write(dir.path().join("results.json"), &text).unwrap();
        let run = crate::report::load_run(dir.path()).unwrap();
        assert_eq!(run.results, res, "what is read is what was written");
        assert_eq!((run.finished, run.is_partial()), (2, false));

        // the fields a closed-loop DMPEL run has always written, and their values
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = vec![
            "activation",
            "er_bytes",
            "experts",
            "format",
            "grad_norm",
            "losses",
            "matrix",
            "method",
            "params",
            "replay_bytes",
            "replay_loss",
            "report_episodes",
            "selection",
            "submodules",
            "suite",
            "task_ids",
            "tasks",
            "trajectory",
            "wall_s",
        ];
        want.sort_unstable();
        let mut keys = keys;
        keys.sort_unstable();
        assert_eq!(keys, want);
        assert_eq!(
            v["selection"],
            serde_json::json!({"source": "closed-loop", "epochs": [1, 2], "success": [[0.2, 0.6], [0.4, 0.4]],
                               "chosen": [1, 0], "episodes": 3})
        );
        assert_eq!(v["matrix"], serde_json::json!([[0.5], [0.25, 0.75]]));
        assert_eq!(v["task_ids"], serde_json::json!([2, 0]));
        assert_eq!(v["tasks"], serde_json::json!(["task two", "task zero"]));
        assert_eq!(v["report_episodes"], 4);
        assert_eq!(v["wall_s"], serde_json::json!({"task-00": 10.0, "task-01": 11.0}));
        assert_eq!(v["experts"], serde_json::json!([vec![1; 6], vec![2; 6]]));

        // the recorded episode is of suite task 2, the task at position 0
        let t = run.results.trajectory.as_ref().unwrap();
        assert_eq!((t.task, t.task_id, t.init_state), (0, Some(2), 25));
        assert_eq!(t.coefficients.len(), 3);

        // metrics over positions: e* = 1, 0; S(0,0) = 0.5, S(1,1) = 0.75, S(1,0) = 0.25
        // FWT = ((0.2 + 0.5)/2 + (0.75 + 0.75)/2)/2 = 0.55, NBT = (0.5 − 0.25)/2 = 0.125,
        // Final SR = (0.25 + 0.75)/2 = 0.5
        let m = run.metrics.unwrap();
        assert!((m.fwt.unwrap() - 0.55).abs() < 1e-12, "{m:?}");
        assert!((m.nbt.unwrap() - 0.125).abs() < 1e-12, "{m:?}");
        assert!((m.final_sr - 0.5).abs() < 1e-12, "{m:?}");
    }

    #[test]
    fn a_partial_run_lists_every_task_and_loads_as_partial() {
        let cfg = closed_loop_config();
        let res = build_results(&cfg, &manifest(), &[state(0, [0.2, 0.6], 2)], &[report(0, &[0.5])]).unwrap();
        assert_eq!(res.tasks.len(), 2);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("results.json"), serde_json::to_string(&res).unwrap()).unwrap();
        let run = crate::report::load_run(dir.path()).unwrap();
        assert_eq!((run.finished, run.is_partial()), (1, true));
    }

    #[test]
    fn heldout_and_last_selection_record_their_own_curves() {
        let mut cfg = LifelongConfig::new(Method::Er);
        cfg.selection = Selection::HeldoutNll;
        // NLL: lower is better; task 1's ties keep the earliest
        let states = [state(0, [-1.5, -2.0], 2), state(1, [0.3, 0.3], 1)];
        let res = build_results(&cfg, &manifest(), &states, &[]).unwrap();
        let sel = &res.selection;
        assert_eq!(sel.source, SelectionSource::HeldoutNll);
        assert_eq!(sel.nll, Some(vec![vec![-1.5, -2.0], vec![0.3, 0.3]]));
        assert_eq!((sel.success.as_ref(), sel.episodes, &sel.chosen), (None, None, &vec![1, 0]));
        assert!(res.matrix.is_empty() && res.report_episodes.is_none());

        cfg.selection = Selection::Last;
        let states = [state(0, [0.0, 0.0], 2), state(1, [0.0, 0.0], 2)];
        let res = build_results(&cfg, &manifest(), &states, &[]).unwrap();
        let sel = &res.selection;
        assert_eq!((sel.source, &sel.epochs, &sel.chosen), (SelectionSource::Last, &vec![2], &vec![0, 0]));
        assert!(sel.success.is_none() && sel.nll.is_none() && sel.episodes.is_none());
    }
}
