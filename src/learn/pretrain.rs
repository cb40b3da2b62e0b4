//! `dmpel-learn pretrain`: multitask behaviour cloning with full fine-tuning of the
//! whole policy, encoders included (METHOD.md §2, "Pretraining"). Its checkpoint is what
//! lifelong learning freezes and what `cache-embeddings` computes caches from.
//!
//! Encoders start from CLIP weights when given (`--clip DIR`, HF layout) or from scratch
//! (seeded init and a WordPiece tokenizer: the task instructions' words plus letter pieces for unseen words).
//!
//! Input statistics ([`super::normalize`]): the joint and gripper states are standardised
//! from the start; at the end the final encoders embed the frames and instructions once
//! more, their statistics are recorded in `config.json` (`policy.input_stats`) and folded
//! into the layers that read the embeddings, so the checkpoint computes what it learned.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use super::augment::random_shift;
use super::checkpoint::{save_pretrained, varmap_tensors, PretrainedConfig};
use super::data::{frame_batch, run_anchors, shuffle, Manifest, Source, TaskData};
use super::encoders::{write_wordpiece_tokenizer, Encoders};
use super::normalize::{fold_embedding_stats, image_key, InputStats, RunningStats, GRIPPER_KEY, JOINT_KEY, TEXT_KEY};
use super::policy::{init_vars, Inputs, Policy, PolicyConfig};
use super::privileged::{StateHeads, TaskTargets as StateTargets};
use super::train::{vars_by_name, OptimConfig, Trainer};
use crate::embed::clip::{ClipText, ClipVision, Readout};
use crate::embed::preprocess::ImageSize;
use crate::embed::tokenizer::{ClipTokenizer, TEXT_TOKENS};
use crate::rng::SplitMix64;

pub struct PretrainOptions {
    pub manifest: Manifest,
    pub preset: Preset,
    pub clip: Option<PathBuf>,
    pub epochs: usize,
    pub batch: usize,
    pub optim: OptimConfig,
    pub seed: u64,
    /// The GMM's std floor (the release: 1e-4), stored in the policy configuration.
    pub min_std: f64,
    /// Weight of the auxiliary loss on privileged state ([`super::privileged`]); 0: none.
    pub state_loss: f64,
    /// Random-shift augmentation of every frame by up to this many pixels ([`super::augment`]); 0: none.
    pub shift: usize,
    /// The image tower's readout, what the policy (and every cache made from it) reads.
    pub readout: Readout,
    /// Cameras whose token reads only the readout's class token ([`PolicyConfig::class_token_cameras`]).
    pub class_token_cameras: Vec<String>,
    /// How the head gives the gripper ([`PolicyConfig::gripper_head`]).
    pub gripper_head: crate::learn::gmm::GripperHead,
    pub out: PathBuf,
    pub overwrite: bool,
    pub device: Device,
}

pub const CAMERAS: [&str; 2] = ["obs/agentview_rgb", "obs/eye_in_hand_rgb"];

/// The policy's sizes (`--preset`; the configuration records the name).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// Small enough to train on a CPU (the embedded default)
    Cpu,
    /// `cpu` with 8-pixel patches (16×16 tokens per 128² frame instead of 8×8): finer
    /// spatial detail for 4× the tokens
    CpuFine,
    /// The paper's sizes
    Paper,
}

impl Preset {
    pub fn config(self) -> PolicyConfig {
        let cams = CAMERAS.iter().map(|s| s.to_string()).collect();
        match self {
            Preset::Cpu => PolicyConfig::cpu(cams),
            Preset::CpuFine => PolicyConfig::cpu_fine(cams),
            Preset::Paper => PolicyConfig::paper(cams),
        }
    }
}

/// Runs pretraining; returns the checkpoint folder.
pub fn pretrain(opts: &PretrainOptions, log: &dyn Fn(String)) -> anyhow::Result<PathBuf> {
    if opts.out.exists() && !opts.overwrite {
        bail!("{}: already exists (pass --overwrite to replace it)", opts.out.display());
    }
    let dev = &opts.device;
    let mut cfg = opts.preset.config();
    cfg.min_std = opts.min_std;
    cfg.clip.vision_config.readout = opts.readout;
    cfg.image_dim = cfg.clip.vision_config.embedding_dim();
    cfg.clip.check().map_err(|e| anyhow::anyhow!("--readout {}: {e}", opts.readout.name()))?;
    cfg.class_token_cameras = opts.class_token_cameras.clone();
    cfg.gripper_head = opts.gripper_head;
    cfg.check_class_token_cameras().map_err(|e| anyhow::anyhow!("--class-token-camera: {e}"))?;
    let work = tempfile::tempdir()?;
    let tokenizer_path: PathBuf;
    let varmap = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, dev);
    let enc_vb = vb.pp("encoders").pp("clip");
    // Data first: the instructions make the tokenizer of a from-scratch text tower.
    let t0 = Instant::now();
    let tasks = opts
        .manifest
        .tasks
        .iter()
        .map(|t| TaskData::load(t, &cfg, Source::Frames).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let frame = tasks[0].frame;
    let convention = tasks[0].convention.clone();
    if let Some(t) = tasks.iter().find(|t| t.frame != frame || t.convention != convention) {
        bail!(
            "{}: frames are {:?} {}, the first task's are {frame:?} {convention}",
            t.spec.prepared.display(),
            t.frame,
            t.convention
        );
    }
    let steps: usize = tasks.iter().map(|t| t.steps()).sum();
    log(format!("pretrain: {} tasks, {} steps loaded in {:.1}s", tasks.len(), steps, t0.elapsed().as_secs_f64()));
    let instructions: Vec<String> = tasks.iter().map(|t| t.instruction.clone()).collect();
    // the states are standardised from the start (their statistics do not depend on the encoders)
    cfg.input_stats = Some(state_stats(&tasks, &cfg));
    let image_size;
    match &opts.clip {
        Some(dir) => {
            let files = crate::embed::locate(Some(dir))?;
            cfg.clip = files.config.clone();
            cfg.clip.vision_config.readout = opts.readout;
            cfg.clip
                .check()
                .map_err(|e| anyhow::anyhow!("{}: --readout {}: {e}", dir.display(), opts.readout.name()))?;
            cfg.image_dim = cfg.clip.vision_config.embedding_dim();
            cfg.text_dim = cfg.clip.projection_dim;
            tokenizer_path = files.tokenizer.clone();
            image_size = ImageSize::Native;
            // build, then set from the CLIP weights
            ClipVision::new(&cfg.clip, enc_vb.clone())?;
            ClipText::new(&cfg.clip, enc_vb.clone())?;
            Policy::new(cfg.clone(), vb.clone())?;
            init_vars(&varmap, opts.seed)?;
            let clip = candle_core::safetensors::load(&files.weights, dev)?;
            let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("lock"))?;
            for (name, var) in data.iter() {
                if let Some(rest) = name.strip_prefix("encoders.clip.") {
                    let t =
                        clip.get(rest).with_context(|| format!("{}: no tensor `{rest}`", files.weights.display()))?;
                    var.set(&t.to_dtype(DType::F32)?.reshape(var.shape())?)?;
                }
            }
        }
        None => {
            tokenizer_path = work.path().join("tokenizer.json");
            let vocab = write_wordpiece_tokenizer(&instructions, &tokenizer_path)?;
            cfg.clip.text_config.vocab_size = vocab;
            image_size = ImageSize::Native;
            ClipVision::new(&cfg.clip, enc_vb.clone())?;
            ClipText::new(&cfg.clip, enc_vb.clone())?;
            Policy::new(cfg.clone(), vb.clone())?;
            init_vars(&varmap, opts.seed)?;
        }
    }
    let mut enc = Encoders::new(
        ClipVision::new(&cfg.clip, enc_vb.clone())?,
        ClipText::new(&cfg.clip, enc_vb.clone())?,
        ClipTokenizer::from_file(&tokenizer_path, TEXT_TOKENS)?,
        frame,
        &convention,
        image_size,
    )?;
    enc.set_differentiable(true);
    let mut policy = Policy::new(cfg.clone(), vb.clone())?;
    policy.set_base_trainable(&[0, 1, 2, 3, 4, 5]);
    // the state heads train beside the policy and are not saved
    let heads_map = candle_nn::VarMap::new();
    let heads = if opts.state_loss > 0.0 {
        let targets = tasks.iter().map(|t| StateTargets::load(&t.spec.prepared)).collect::<anyhow::Result<Vec<_>>>()?;
        for (t, tg) in tasks.iter().zip(&targets) {
            if tg.episodes.len() != t.episodes.len() {
                bail!(
                    "{}: {} episodes with state, {} with frames",
                    t.spec.prepared.display(),
                    tg.episodes.len(),
                    t.episodes.len()
                );
            }
        }
        let dims: Vec<String> = targets.iter().map(|t| t.dim.to_string()).collect();
        log(format!("pretrain: state loss weight {}, targets per task {}", opts.state_loss, dims.join(", ")));
        let hvb = VarBuilder::from_varmap(&heads_map, DType::F32, dev);
        Some(StateHeads::new(targets, cfg.cameras.len() * cfg.image_dim, hvb.pp("state_heads"))?)
    } else {
        None
    };

    // Batches of RUN consecutive windows: a run of 8 windows needs 8 + T − 1 frames, not 8·T.
    const RUN: usize = 8;
    let mut all: Vec<_> = tasks.iter().enumerate().flat_map(|(i, t)| run_anchors(i, t, RUN)).collect();
    let per_batch = (opts.batch / RUN).max(1);
    let per_epoch = all.len().div_ceil(per_batch);
    let mut vars = vars_by_name(&varmap);
    vars.extend(vars_by_name(&heads_map));
    let mut trainer = Trainer::new(vars, opts.optim.clone(), per_epoch * opts.epochs)?;
    log(format!(
        "pretrain: preset {}, {} trainable parameters, {} windows, {} batches of {} runs of {RUN} windows per epoch",
        cfg.preset,
        trainer.parameters(),
        tasks.iter().map(|t| t.steps()).sum::<usize>(),
        per_epoch,
        per_batch
    ));
    let mut rng = SplitMix64::new(opts.seed ^ 0x5052_4554);
    let mut drop_rng = SplitMix64::new(opts.seed ^ 0x4452_4f50);
    let mut shift_rng = SplitMix64::new(opts.seed ^ 0x5348_4946);
    let mut losses = Vec::new();
    let mut state_losses = Vec::new();
    let mut grad_norms = Vec::new();
    for epoch in 1..=opts.epochs {
        let te = Instant::now();
        shuffle(&mut all, &mut rng);
        let (mut sum, mut state_sum) = (0.0, 0.0);
        for chunk in all.chunks(per_batch) {
            let mut fb = frame_batch(&tasks, chunk, RUN, &cfg, dev)?;
            for f in fb.frames.iter_mut() {
                random_shift(f, frame.0, frame.1, opts.shift, &mut shift_rng);
            }
            let (b, t) = (fb.windows, cfg.context);
            let gather = Tensor::from_vec(fb.gather.clone(), b * t, dev)?;
            let unique = fb.frames.iter().map(|f| enc.embed_frames(f, dev)).collect::<anyhow::Result<Vec<_>>>()?;
            let images = unique
                .iter()
                .map(|u| Ok(u.index_select(&gather, 0)?.reshape((b, t, cfg.image_dim))?))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let texts = enc.embed_texts(&instructions.iter().map(String::as_str).collect::<Vec<_>>())?; // (tasks, P)
            let idx = Tensor::from_vec(fb.tasks.iter().map(|&i| i as u32).collect::<Vec<_>>(), b, dev)?;
            let text = texts.index_select(&idx, 0)?;
            let inputs = Inputs { images, taps: None, text, joint: fb.joint, gripper: fb.gripper };
            let out = policy.forward(&inputs, None, Some(&mut drop_rng))?;
            let mut loss = out.nll(&fb.actions, &fb.mask)?;
            sum += loss.to_scalar::<f32>()? as f64;
            if let Some(h) = &heads {
                let state = h.loss(&Tensor::cat(&unique, 1)?, &fb.spans, dev)?;
                state_sum += state.to_scalar::<f32>()? as f64;
                loss = (loss + state.affine(opts.state_loss, 0.0)?)?;
            }
            trainer.step(&loss)?;
        }
        let mean = sum / per_epoch as f64;
        losses.push(mean);
        let gs = trainer.take_grad_stats();
        let mut state_note = String::new();
        if heads.is_some() {
            let mse = state_sum / per_epoch as f64;
            state_losses.push(mse);
            state_note = format!(", state mse {mse:.4}");
        }
        log(format!(
            "pretrain: epoch {epoch}/{} loss {mean:.4}{state_note} ({:.1}s); {}",
            opts.epochs,
            te.elapsed().as_secs_f64(),
            gs.summary()
        ));
        grad_norms.push(gs);
    }
    // the embeddings' statistics with the final encoders, folded into the layers reading them
    let t_stats = Instant::now();
    enc.set_differentiable(false);
    let emb = embedding_stats(&enc, &tasks, &instructions, &cfg, dev)?;
    fold_embedding_stats(&varmap, &cfg, &emb)?;
    for (k, st) in &emb {
        let mean_abs = st.mean.iter().map(|x| x.abs() as f64).sum::<f64>() / st.dim().max(1) as f64;
        let mean_std = st.std.iter().map(|&x| x as f64).sum::<f64>() / st.dim().max(1) as f64;
        log(format!("pretrain: {k}: {} samples, mean |mean| {mean_abs:.4}, mean std {mean_std:.5}", st.count));
    }
    cfg.input_stats.get_or_insert_with(Default::default).extend(emb);
    log(format!("pretrain: input statistics in {:.1}s", t_stats.elapsed().as_secs_f64()));
    let pcfg = PretrainedConfig {
        format: crate::embed::POLICY_FORMAT.into(),
        clip: cfg.clip.clone(),
        policy: cfg.clone(),
        image_size,
        image_convention: convention.clone(),
        tasks: instructions,
    };
    let tensors = varmap_tensors(&varmap)?;
    save_pretrained(&opts.out, &pcfg, &tensors, &tokenizer_path)?;
    let state = serde_json::json!({"epochs": opts.epochs, "losses": losses, "grad_norm": grad_norms, "seed": opts.seed,
        "state_loss": opts.state_loss, "shift": opts.shift, "state_mse": state_losses,
        "optim": opts.optim, "batch": opts.batch, "wall_s": t0.elapsed().as_secs_f64()});
    std::fs::write(opts.out.join("state.json"), serde_json::to_string_pretty(&state)?)?;
    Ok(opts.out.clone())
}

/// Statistics of the joint and gripper states over every step of every task.
fn state_stats(tasks: &[TaskData], cfg: &PolicyConfig) -> InputStats {
    let (mut joint, mut gripper) = (RunningStats::new(cfg.joint_dim), RunningStats::new(cfg.gripper_dim));
    for ep in tasks.iter().flat_map(|t| &t.episodes) {
        joint.push_rows(&ep.joint);
        gripper.push_rows(&ep.gripper);
    }
    InputStats::from([(JOINT_KEY.to_string(), joint.finish()), (GRIPPER_KEY.to_string(), gripper.finish())])
}

/// At most this many frames per camera go into the image-embedding statistics (evenly
/// strided over the data set), so the pass stays short on large pretraining sets.
const STATS_FRAMES: usize = 20_000;

/// Statistics of every camera's image embedding (the final encoders on the pretraining
/// frames) and of the text embedding (one sample per task instruction).
fn embedding_stats(
    enc: &Encoders,
    tasks: &[TaskData],
    instructions: &[String],
    cfg: &PolicyConfig,
    dev: &Device,
) -> anyhow::Result<InputStats> {
    let total: usize = tasks.iter().map(|t| t.steps()).sum();
    let stride = total.div_ceil(STATS_FRAMES).max(1);
    let mut out = InputStats::new();
    for (c, camera) in cfg.cameras.iter().enumerate() {
        let mut rs = RunningStats::new(cfg.image_dim);
        let mut i = 0usize;
        for t in tasks {
            let px = t.frame.0 * t.frame.1 * 3;
            for ep in &t.episodes {
                let picked: Vec<usize> = (0..ep.len).filter(|s| (i + s).is_multiple_of(stride)).collect();
                i += ep.len;
                for chunk in picked.chunks(64) {
                    let frames: Vec<u8> =
                        chunk.iter().flat_map(|&s| ep.frames[c][s * px..(s + 1) * px].iter().copied()).collect();
                    let e = enc.embed_frames(&frames, dev)?; // (n, image_dim)
                    rs.push_rows(&e.flatten_all()?.to_vec1::<f32>()?);
                }
            }
        }
        let stats = rs.finish();
        // a grid's cells get a scale floor; a camera that reads the class token alone keeps its spread
        let class = cfg.clip.vision_config.readout.is_class() || cfg.image_width(c) < cfg.image_dim;
        let stats = if class { stats } else { stats.with_median_floor() };
        out.insert(image_key(camera), stats);
    }
    let texts = enc.embed_texts(&instructions.iter().map(String::as_str).collect::<Vec<_>>())?;
    let mut rs = RunningStats::new(cfg.text_dim);
    rs.push_rows(&texts.flatten_all()?.to_vec1::<f32>()?);
    out.insert(TEXT_KEY.to_string(), rs.finish());
    Ok(out)
}

/// Reads a pretrained checkpoint's encoders for inference (frozen, fused kernels).
pub fn load_encoders(dir: &Path, frame: (usize, usize), convention: &str, device: &Device) -> anyhow::Result<Encoders> {
    let files = crate::embed::locate(Some(dir))?;
    let enc = crate::embed::Encoder::load(&files, device)?;
    let cfg = super::checkpoint::read_pretrained_config(dir)?;
    Encoders::new(enc.vision, enc.text, enc.tokenizer, frame, convention, cfg.image_size)
}

#[cfg(test)]
mod tests {
    use super::Preset;

    #[test]
    fn cpu_fine_is_cpu_with_eight_pixel_patches() {
        let (cpu, fine) = (Preset::Cpu.config(), Preset::CpuFine.config());
        assert_eq!((cpu.clip.vision_config.patch_size, fine.clip.vision_config.patch_size), (16, 8));
        assert_eq!(fine.preset, "cpu-fine");
        let mut same = fine.clone();
        same.preset = cpu.preset.clone();
        same.clip.vision_config.patch_size = 16;
        assert_eq!(same, cpu);
    }
}
