//! The policy's configuration: its sizes (presets `paper`, `cpu`, `cpu-fine`), the
//! choices recorded with a checkpoint (std floor, input statistics, router window,
//! class-token cameras, gripper head), and the widths they imply.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::embed::clip::ClipConfig;
use crate::learn::gmm::{GripperHead, DEFAULT_MIN_STD, RELEASE_MIN_STD};
use crate::learn::normalize::InputStats;
use crate::learn::Result;

/// Sizes of the policy. Two presets: [`PolicyConfig::paper`] and [`PolicyConfig::cpu`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    pub preset: String,
    /// Token width of the temporal transformer.
    pub embed: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp: usize,
    /// GMM modes.
    pub modes: usize,
    pub film_hidden: usize,
    pub head_hidden: usize,
    /// Expert rank in the CLIP blocks (tap path) and elsewhere.
    pub rank_clip: usize,
    pub rank: usize,
    /// Context length T (steps).
    pub context: usize,
    pub dropout: f64,
    pub action_dim: usize,
    pub joint_dim: usize,
    pub gripper_dim: usize,
    /// The camera keys, in token order (`obs/agentview_rgb`, `obs/eye_in_hand_rgb`).
    pub cameras: Vec<String>,
    /// Width of a frozen image embedding (the tower's hidden size) and of the text one.
    pub image_dim: usize,
    pub text_dim: usize,
    /// Bias experts b_j (the paper: LIBERO-Long only).
    pub bias_experts: bool,
    /// The encoders' configuration (CLIP layout).
    pub clip: ClipConfig,
    /// The tap path: image-tower blocks from this one on run in the policy, with
    /// experts on q and v, from cached tokens ([`super::tap`]). None: cached embeddings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tap_block: Option<usize>,
    /// The floor added to the GMM's softplus std (`--min-std`; new policies
    /// [`DEFAULT_MIN_STD`], the release's 1e-4 where a checkpoint records none).
    #[serde(default = "default_min_std")]
    pub min_std: f64,
    /// Per-dimension statistics of the inputs, which the policy standardises with
    /// ([`super::normalize`]); None (checkpoints before issue 13): raw inputs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_stats: Option<InputStats>,
    /// Which steps of a window the router's input averages ([`RouterWindow`]).
    #[serde(default, skip_serializing_if = "RouterWindow::is_mean")]
    pub router_window: RouterWindow,
    /// Cameras whose token (and router input) reads only the class token of a grid
    /// readout, the first `hidden_size` values of its embedding (`pretrain
    /// --class-token-camera`); the other cameras read the whole readout. Empty: every
    /// camera reads the whole readout.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub class_token_cameras: Vec<String>,
    /// How the head gives the gripper ([`GripperHead`]; `pretrain --gripper-head`).
    #[serde(default, skip_serializing_if = "GripperHead::is_gmm")]
    pub gripper_head: GripperHead,
}

/// Which steps of a window the router's input r averages. Training windows run from a
/// start step forward and every step of a window is scored; the runtime's context runs
/// from the current step back, and only its newest step acts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RouterWindow {
    /// The paper: every valid step of the window. In training the coefficients that
    /// steer a window's early steps are then computed from its later ones (their
    /// future), which the runtime never has.
    #[default]
    Mean,
    /// The window's first (oldest) step only: in training and in the runtime, the
    /// coefficients that steer a step come from that step or one before it.
    First,
}

impl RouterWindow {
    fn is_mean(&self) -> bool {
        *self == RouterWindow::Mean
    }

    pub fn name(self) -> &'static str {
        match self {
            RouterWindow::Mean => "mean",
            RouterWindow::First => "first",
        }
    }

    /// The steps (B, T) that the router averages, from the window's valid steps (B, T).
    pub fn mask(self, valid: &Tensor) -> Result<Tensor> {
        match self {
            RouterWindow::Mean => Ok(valid.clone()),
            RouterWindow::First => {
                let (b, t) = valid.dims2()?;
                let first = Tensor::ones((b, 1), valid.dtype(), valid.device())?;
                if t == 1 {
                    return Ok(first);
                }
                Ok(Tensor::cat(&[first, Tensor::zeros((b, t - 1), valid.dtype(), valid.device())?], 1)?)
            }
        }
    }
}

/// Checkpoints written before the field existed were trained with the release's floor.
fn default_min_std() -> f64 {
    RELEASE_MIN_STD
}

impl PolicyConfig {
    /// The paper's sizes on ViT-B/16.
    pub fn paper(cameras: Vec<String>) -> Self {
        let clip = ClipConfig::vit_b16();
        PolicyConfig {
            preset: "paper".into(),
            embed: 768,
            layers: 6,
            heads: 8,
            mlp: 1024,
            modes: 5,
            film_hidden: 256,
            head_hidden: 256,
            rank_clip: 8,
            rank: 16,
            context: 10,
            dropout: 0.15,
            action_dim: 7,
            joint_dim: 7,
            gripper_dim: 2,
            cameras,
            image_dim: clip.vision_config.embedding_dim(),
            text_dim: clip.projection_dim,
            bias_experts: false,
            clip,
            tap_block: None,
            min_std: DEFAULT_MIN_STD,
            input_stats: None,
            router_window: RouterWindow::Mean,
            class_token_cameras: Vec::new(),
            gripper_head: GripperHead::Gmm,
        }
    }

    /// [`PolicyConfig::cpu`] with 8-pixel patches in the image tower.
    pub fn cpu_fine(cameras: Vec<String>) -> Self {
        let mut c = Self::cpu(cameras);
        c.preset = "cpu-fine".into();
        c.clip.vision_config.patch_size = 8;
        c
    }

    /// The embedded default's sizes: a small CLIP-layout encoder trained from scratch at
    /// 128×128 (patch 16, width 64, 2 blocks) and a 2-layer, 64-wide transformer, so
    /// that pretraining, three lifelong methods and closed-loop evaluation fit about an
    /// hour on two CPU cores. Ranks stay at the paper's (8 in CLIP blocks, 16 elsewhere,
    /// capped by the layer's width).
    pub fn cpu(cameras: Vec<String>) -> Self {
        let mut clip = ClipConfig::vit_b16();
        let v = &mut clip.vision_config;
        v.hidden_size = 64;
        v.intermediate_size = 128;
        v.num_hidden_layers = 2;
        v.num_attention_heads = 2;
        v.image_size = 128;
        v.patch_size = 16;
        let t = &mut clip.text_config;
        t.hidden_size = 64;
        t.intermediate_size = 128;
        t.num_hidden_layers = 1;
        t.num_attention_heads = 2;
        t.max_position_embeddings = crate::embed::tokenizer::TEXT_TOKENS;
        clip.projection_dim = 64;
        PolicyConfig {
            preset: "cpu".into(),
            embed: 64,
            layers: 2,
            heads: 4,
            mlp: 128,
            film_hidden: 64,
            head_hidden: 64,
            dropout: 0.1,
            image_dim: clip.vision_config.embedding_dim(),
            text_dim: clip.projection_dim,
            clip,
            ..Self::paper(cameras)
        }
    }

    pub fn tokens_per_step(&self) -> usize {
        2 + self.cameras.len()
    }

    /// The router's input width: image embeddings of every camera (as wide as its token
    /// reads them), text, joint, gripper.
    pub fn router_input(&self) -> usize {
        (0..self.cameras.len()).map(|c| self.image_width(c)).sum::<usize>()
            + self.text_dim
            + self.joint_dim
            + self.gripper_dim
    }

    /// How many leading values of camera `c`'s embedding its token reads: the class
    /// token's `hidden_size` for the cameras of `class_token_cameras`, else `image_dim`.
    pub fn image_width(&self, c: usize) -> usize {
        match self.cameras.get(c) {
            Some(key) if self.class_token_cameras.contains(key) => self.clip.vision_config.hidden_size,
            _ => self.image_dim,
        }
    }

    /// `class_token_cameras` names cameras of the policy, under a grid readout.
    pub fn check_class_token_cameras(&self) -> std::result::Result<(), String> {
        if let Some(k) = self.class_token_cameras.iter().find(|k| !self.cameras.contains(k)) {
            return Err(format!("class-token camera `{k}` is none of the policy's cameras {:?}", self.cameras));
        }
        let readout = self.clip.vision_config.readout;
        if !self.class_token_cameras.is_empty() && readout.is_class() {
            return Err(format!(
                "class-token cameras {:?}: a class-token camera needs a grid readout (--readout grid:G); this one is the class token",
                self.class_token_cameras
            ));
        }
        Ok(())
    }
}
