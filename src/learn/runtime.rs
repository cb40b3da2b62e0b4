//! The policy acting in the simulator, one control step at a time: what the Python
//! module (`python/`, pyo3) wraps.
//!
//! It keeps the last T steps, runs the frozen encoders on the raw frames with exactly the
//! embedding cache's preprocessing (same flip, size and normalisation, and the cache's
//! f16 rounding when the caches were f16), recomputes the router's coefficients every
//! `t_syn` steps (reusing them in between; IsCiL's skill and L2M's modulator are
//! retrieved then too), and returns the newest step's action read from
//! the GMM as [`RuntimeOptions::action`] says (default: the mean of the likeliest mode).
//! Its inputs are raw; the policy standardises them with the checkpoint's statistics,
//! exactly as in training ([`super::normalize`]).
//!
//! It loads a lifelong checkpoint (`policy.json`, see [`super::checkpoint`]) or a
//! pretrained one (`config.json`: the policy without experts).

use std::collections::VecDeque;
use std::path::Path;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};

use super::checkpoint::{load_lifelong, load_pretrained, Loaded, PolicyMeta, LIFELONG_FORMAT, POLICY_JSON};
use super::coefficients::inference_coefficients;
use super::gmm::ActionChoice;
use super::iscil::{context_width, Skills};
use super::packnet::{masked_vars, PackNet, SlotWeights};
use super::policy::{Inputs, SUBMODULES};
use super::tail::{copied_vars, TaskCopies};
use crate::embed::preprocess::{Flip, Preprocess};
use crate::embed::{Encoder, StoreDType};
use crate::rng::SplitMix64;

/// Inference settings.
#[derive(Clone, Debug)]
pub struct RuntimeOptions {
    /// Recompute coefficients every this many steps (the paper's T_syn; 1 = every step).
    pub t_syn: usize,
    /// Evaluate with a different top-k than training.
    pub top_k: Option<usize>,
    /// How the action is read from the GMM.
    pub action: ActionChoice,
    /// Seed of the draws of [`ActionChoice::Sample`] (one stream from `load`, across episodes).
    pub seed: u64,
    pub device: Device,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions { t_syn: 1, top_k: None, action: ActionChoice::Mode, seed: 0, device: Device::Cpu }
    }
}

struct Step {
    images: Vec<Vec<f32>>,
    /// Tap path: per camera the (S, hidden) tokens entering the tap block.
    taps: Vec<Vec<f32>>,
    joint: Vec<f32>,
    gripper: Vec<f32>,
}

pub struct PolicyRuntime {
    meta: PolicyMeta,
    loaded: Loaded,
    encoder: Encoder,
    pre: Option<Preprocess>,
    opts: RuntimeOptions,
    text: Option<Vec<f32>>,
    slot: usize,
    history: VecDeque<Step>,
    steps: usize,
    coefficients: Option<Tensor>,
    /// The standardised router input of the last recomputation of the coefficients.
    router_input: Option<Tensor>,
    rng: SplitMix64,
    /// PackNet: every task's view of the weights, selected by the slot at `reset`.
    packnet: Option<SlotWeights>,
    /// IsCiL: every skill's prototypes, to retrieve the skill from the context.
    skills: Option<Skills>,
    /// TAIL as the paper defines it: every task's copy of state encoder, fusion and head.
    copies: Option<TaskCopies>,
}

fn round_f16(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = half::f16::from_f32(*x).to_f32());
}

impl PolicyRuntime {
    pub fn load(checkpoint_dir: &Path, opts: RuntimeOptions) -> anyhow::Result<Self> {
        let dev = &opts.device;
        let (meta, loaded) = if checkpoint_dir.join(POLICY_JSON).is_file() {
            load_lifelong(checkpoint_dir, dev)?
        } else if checkpoint_dir.join(crate::embed::CONFIG_FILE).is_file() {
            let (pc, loaded) = load_pretrained(checkpoint_dir, dev, None)?;
            let meta = PolicyMeta {
                format: LIFELONG_FORMAT.into(),
                method: "pretrained".into(),
                policy: pc.policy.clone(),
                experts: 0,
                experts_per_group: Vec::new(),
                router: None,
                oracle: false,
                fixed_coefficients: false,
                packnet_masks: Vec::new(),
                iscil_prototypes: Vec::new(),
                tail_copies: Vec::new(),
                l2m: None,
                encoder: checkpoint_dir.to_path_buf(),
                encoder_sha256: String::new(),
                image_size: pc.image_size,
                image_convention: pc.image_convention.clone(),
                cache_dtype: StoreDType::F32,
                slot: 0,
                instructions: pc.tasks.clone(),
            };
            (meta, loaded)
        } else {
            bail!(
                "{}: neither a lifelong checkpoint ({POLICY_JSON}) nor a pretrained one (config.json)",
                checkpoint_dir.display()
            );
        };
        let files = crate::embed::locate(Some(&meta.encoder))
            .with_context(|| format!("the encoders of {}", checkpoint_dir.display()))?;
        let encoder = Encoder::load(&files, dev)?;
        if !meta.encoder_sha256.is_empty() && encoder.weights_sha256 != meta.encoder_sha256 {
            bail!(
                "{}: the encoder checkpoint {} changed since training (weights SHA-256 differs)",
                checkpoint_dir.display(),
                meta.encoder.display()
            );
        }
        if opts.t_syn == 0 {
            bail!("t_syn must be at least 1");
        }
        let rng = SplitMix64::new(opts.seed);
        let packnet = if meta.packnet_masks.is_empty() {
            None
        } else {
            let named = masked_vars(&loaded.varmap)?;
            let pack = PackNet::read(&meta.packnet_masks, &named)
                .with_context(|| format!("the PackNet masks of {}", checkpoint_dir.display()))?;
            Some(SlotWeights::new(pack, &named, meta.slot)?)
        };
        let skills = if meta.iscil_prototypes.is_empty() {
            None
        } else {
            Some(Skills::read(&meta.iscil_prototypes, context_width(&meta.policy))?)
        };
        let copies = if meta.tail_copies.is_empty() {
            None
        } else {
            Some(TaskCopies::read(&meta.tail_copies, &copied_vars(&loaded.varmap)?, meta.slot)?)
        };
        Ok(PolicyRuntime {
            rng,
            packnet,
            skills,
            copies,
            meta,
            loaded,
            encoder,
            pre: None,
            opts,
            text: None,
            slot: 0,
            history: VecDeque::new(),
            steps: 0,
            coefficients: None,
            router_input: None,
        })
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    /// Start an episode: the task instruction (the text the dataset recorded) and the
    /// lifelong slot (the oracle task id: TAIL's expert and copies, PackNet's weights; methods that
    /// ignore it accept any).
    pub fn reset(&mut self, instruction: &str, slot: usize) -> anyhow::Result<()> {
        if let Some(w) = &self.packnet {
            w.select(slot)?;
        }
        if let Some(c) = &self.copies {
            c.select(slot)?;
        }
        let (_, mut text) = self.encoder.embed_text(instruction)?;
        if self.meta.cache_dtype == StoreDType::F16 {
            round_f16(&mut text);
        }
        self.text = Some(text);
        self.slot = slot;
        self.history.clear();
        self.steps = 0;
        self.coefficients = None;
        self.router_input = None;
        Ok(())
    }

    /// One frame → (pooled embedding, tapped tokens when the policy taps a block).
    fn embed(&mut self, rgb: &[u8], height: usize, width: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
        if rgb.len() != height * width * 3 {
            bail!("image has {} bytes, expected {height}x{width}x3", rgb.len());
        }
        let vc = self.encoder.config.vision_config.clone();
        let rebuild = self.pre.as_ref().is_none_or(|p| p.frame != (height, width));
        if rebuild {
            let flip = Flip::for_convention(&self.meta.image_convention)
                .with_context(|| format!("image convention `{}`", self.meta.image_convention))?;
            self.pre = Some(
                Preprocess::new(self.meta.image_size, flip, (height, width), vc.image_size, vc.patch_size)
                    .map_err(anyhow::Error::msg)?,
            );
        }
        let pre = self.pre.as_ref().context("preprocess")?;
        let mut px = Vec::with_capacity(3 * pre.side * pre.side);
        pre.frame_into(rgb, &mut px);
        let s = pre.side;
        let pixels = Tensor::from_vec(px, (1, 3, s, s), &self.opts.device)?;
        let out = self.encoder.vision.forward(&pixels, self.meta.policy.tap_block)?;
        let mut v: Vec<f32> = out.pooled.flatten_all()?.to_vec1()?;
        let mut tap: Vec<f32> = match out.tap {
            Some(t) => t.flatten_all()?.to_vec1()?,
            None => Vec::new(),
        };
        if self.meta.cache_dtype == StoreDType::F16 {
            round_f16(&mut v);
            round_f16(&mut tap);
        }
        Ok((v, tap))
    }

    /// One control step: images H×W×3 rgb8 as LIBERO's env returns them, joint (7),
    /// gripper (2) → the 7-d action.
    pub fn act(
        &mut self,
        agentview: &[u8],
        eye_in_hand: &[u8],
        height: usize,
        width: usize,
        joint: &[f32],
        gripper: &[f32],
    ) -> anyhow::Result<[f32; 7]> {
        let cfg = self.meta.policy.clone();
        let text = self.text.clone().context("reset() must be called before act()")?;
        if cfg.cameras.len() != 2 {
            bail!("this policy has {} cameras; the runtime feeds two", cfg.cameras.len());
        }
        if joint.len() != cfg.joint_dim || gripper.len() != cfg.gripper_dim {
            bail!(
                "joint has {} values, gripper {}; expected {} and {}",
                joint.len(),
                gripper.len(),
                cfg.joint_dim,
                cfg.gripper_dim
            );
        }
        let (a, ta) = self.embed(agentview, height, width)?;
        let (e, te) = self.embed(eye_in_hand, height, width)?;
        self.history.push_back(Step {
            images: vec![a, e],
            taps: vec![ta, te],
            joint: joint.to_vec(),
            gripper: gripper.to_vec(),
        });
        while self.history.len() > cfg.context {
            self.history.pop_front();
        }
        let t = self.history.len();
        let dev = &self.opts.device;
        let cat =
            |f: &dyn Fn(&Step) -> &[f32]| -> Vec<f32> { self.history.iter().flat_map(|s| f(s).to_vec()).collect() };
        let images = (0..cfg.cameras.len())
            .map(|c| Tensor::from_vec(cat(&|s: &Step| &s.images[c]), (1, t, cfg.image_dim), dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let taps = match cfg.tap_block {
            Some(_) => {
                let s = self.history.back().map(|st| st.taps[0].len() / cfg.image_dim).unwrap_or(0);
                Some(
                    (0..cfg.cameras.len())
                        .map(|c| Tensor::from_vec(cat(&|st: &Step| &st.taps[c]), (1, t, s, cfg.image_dim), dev))
                        .collect::<candle_core::Result<Vec<_>>>()?,
                )
            }
            None => None,
        };
        let inputs = Inputs {
            images,
            taps,
            text: Tensor::from_vec(text, (1, cfg.text_dim), dev)?,
            joint: Tensor::from_vec(cat(&|s: &Step| &s.joint), (1, t, cfg.joint_dim), dev)?,
            gripper: Tensor::from_vec(cat(&|s: &Step| &s.gripper), (1, t, cfg.gripper_dim), dev)?,
        };
        if self.steps.is_multiple_of(self.opts.t_syn) || self.coefficients.is_none() {
            let valid = Tensor::ones((1, t), candle_core::DType::F32, dev)?;
            let steps = cfg.router_window.mask(&valid)?;
            let r = inputs.router_input(&steps, &self.loaded.policy.norm)?;
            // L2M: the query from the same steps, as in training
            let query = match &self.loaded.keys {
                Some(_) => Some(super::l2m::query(&self.loaded.policy, &inputs, &steps)?),
                None => None,
            };
            self.coefficients = inference_coefficients(
                &self.meta,
                self.loaded.router.as_ref(),
                self.skills.as_ref(),
                self.loaded.keys.as_ref().zip(query.as_ref()),
                &r,
                self.slot,
                self.opts.top_k,
            )?;
            self.router_input = Some(r);
        }
        let out = self.loaded.policy.forward(&inputs, self.coefficients.as_ref(), None)?;
        let a: Vec<f32> = out.action(t - 1, self.opts.action, Some(&mut self.rng))?.flatten_all()?.to_vec1()?;
        self.steps += 1;
        let mut action = [0f32; 7];
        if a.len() != 7 {
            bail!("the policy's action has {} values, not 7", a.len());
        }
        action.copy_from_slice(&a);
        Ok(action)
    }

    /// Router coefficients used at the last step, flattened (M, D) row-major; None for
    /// methods without experts.
    pub fn last_coefficients(&self) -> Option<Vec<f32>> {
        self.coefficients.as_ref().and_then(|c| c.flatten_all().ok()).and_then(|c| c.to_vec1().ok())
    }

    /// The standardised router input behind the last coefficients (what training sees
    /// as `Batch::router_input`).
    pub fn last_router_input(&self) -> Option<Vec<f32>> {
        self.router_input.as_ref().and_then(|c| c.flatten_all().ok()).and_then(|c| c.to_vec1().ok())
    }

    pub fn submodules(&self) -> Vec<String> {
        SUBMODULES.iter().map(|s| s.to_string()).collect()
    }

    pub fn experts_per_submodule(&self) -> usize {
        self.meta.experts
    }
}
