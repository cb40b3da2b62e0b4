//! `dmpel-learn pretrain`: multitask behaviour cloning, encoders included.

use std::path::PathBuf;

use dmpel::embed::clip::Readout;
use dmpel::learn::gmm::GripperHead;
use dmpel::learn::pretrain::{self, Preset, PretrainOptions};

use super::{check_min_std, DataArgs, OptimArgs};
use crate::log;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    data: DataArgs,
    /// Policy sizes
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    preset: Preset,
    /// Start the encoders from a CLIP folder (HF layout); default: from scratch
    #[arg(long)]
    clip_weights: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    /// Floor added to the GMM's softplus std (the release: 1e-4). The default 0.05 keeps
    /// near-delta modes on the gripper and rotations from winning the loss (with 1e-4 the
    /// likeliest mode ignores the inputs; measured in tools/sim/README.md, "Learning")
    #[arg(long, default_value_t = dmpel::learn::gmm::DEFAULT_MIN_STD)]
    min_std: f64,
    /// Weight of an auxiliary loss during pretraining only: linear heads from the frames'
    /// image embeddings to the end-effector position, gripper opening and recorded object
    /// positions (MSE on standardised targets). The heads are not saved; 0: no such loss
    #[arg(long, default_value_t = 0.0)]
    state_loss: f64,
    /// Random-shift augmentation: every training frame translated by up to this many
    /// pixels in each direction, edges replicated (the release's random shift); 0: none
    #[arg(long, default_value_t = 0)]
    shift: usize,
    /// What the image tower returns to the policy: `class` (the class token, CLIP's
    /// pooled output) or `grid:G` (the class token and the patch tokens pooled to G×G
    /// cells, each normalised, concatenated: (G²+1)·width values that keep where things
    /// are; grid:8 keeps every patch of the cpu preset). Recorded in the checkpoint's
    /// encoder configuration, so caches and the runtime read the same
    #[arg(long, default_value = "class", value_parser = Readout::parse)]
    readout: Readout,
    /// A camera whose token (and router input) reads only the class token of the
    /// `grid:G` readout, while the other cameras read the whole grid (e.g.
    /// `obs/agentview_rgb`, keeping the eye-in-hand camera's grid); repeatable. Recorded
    /// in the policy configuration; caches still hold the whole readout
    #[arg(long = "class-token-camera", value_name = "CAMERA")]
    class_token_cameras: Vec<String>,
    /// How the head gives the gripper: `gmm` (the mixture's last dimension, like the
    /// arm's) or `logit` (a Bernoulli logit trained with cross-entropy on the command's
    /// sign beside a mixture over the arm's dimensions; closes where it is > 0).
    /// Recorded in the policy configuration
    #[arg(long, value_enum, default_value_t = GripperHead::Gmm)]
    gripper_head: GripperHead,
    #[command(flatten)]
    optim: OptimArgs,
    /// Output checkpoint folder
    #[arg(short, long)]
    out: PathBuf,
    #[arg(long)]
    overwrite: bool,
}

pub fn run(a: Args) -> anyhow::Result<PathBuf> {
    check_min_std(a.min_std)?;
    if !(a.state_loss.is_finite() && a.state_loss >= 0.0) {
        return Err(crate::UsageError(format!("--state-loss {}: must be a finite number ≥ 0", a.state_loss)).into());
    }
    let opts = PretrainOptions {
        manifest: a.data.manifest(false)?,
        preset: a.preset,
        clip: a.clip_weights,
        epochs: a.epochs,
        batch: a.optim.batch,
        optim: a.optim.config(),
        seed: a.optim.seed,
        min_std: a.min_std,
        state_loss: a.state_loss,
        shift: a.shift,
        readout: a.readout,
        class_token_cameras: a.class_token_cameras,
        gripper_head: a.gripper_head,
        out: a.out,
        overwrite: a.overwrite,
        device: candle_core::Device::Cpu,
    };
    pretrain::pretrain(&opts, &log)
}
