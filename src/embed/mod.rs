//! Frozen encoders and their embedding caches (see `datasets/FORMAT.md`, "Embedding
//! caches"): CLIP's image and text towers (`clip`), CLIP's preprocessing
//! (`preprocess`) and tokenizer (`tokenizer`), and the sidecar MCAP files that hold
//! their outputs (`cache`).

pub mod cache;
pub mod clip;
pub mod preprocess;
pub mod readout;
pub mod tokenizer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use clip::{ClipConfig, ClipText, ClipVision};
use preprocess::ImageSize;
use tokenizer::{ClipTokenizer, TokenizerError, TEXT_TOKENS};

/// The Hugging Face repository whose layout (and, by default, weights) we read.
pub const HF_REPO: &str = "openai/clip-vit-base-patch16";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const CONFIG_FILE: &str = "config.json";
/// Tensor-name prefix of the CLIP encoders inside a dmpel policy checkpoint.
pub const POLICY_PREFIX: &str = "encoders.clip";
/// `format` of a dmpel policy checkpoint's `config.json`.
pub const POLICY_FORMAT: &str = "dmpel.policy";

#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    #[error("no CLIP weights found (no --weights, and no {HF_REPO} snapshot with {WEIGHTS_FILE} in {0})\nhint: pass --weights DIR, a folder holding {WEIGHTS_FILE}, {TOKENIZER_FILE} and {CONFIG_FILE} (Hugging Face's {HF_REPO}) or a dmpel policy checkpoint; random weights are never used")]
    NoWeights(String),
    #[error("{0}: no {WEIGHTS_FILE} in this folder\nhint: --weights names a folder holding {WEIGHTS_FILE}, {TOKENIZER_FILE} and {CONFIG_FILE} (Hugging Face's {HF_REPO} layout) or a dmpel policy checkpoint")]
    MissingFile(PathBuf),
    #[error("{0}: no {TOKENIZER_FILE} next to the weights\nhint: copy {TOKENIZER_FILE} from Hugging Face's {HF_REPO} into the folder")]
    MissingTokenizer(PathBuf),
    #[error("{0}: {1}")]
    Config(PathBuf, String),
    #[error("{0}: cannot read: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("{path}: weights do not fit the encoder configuration: {msg}\nhint: the tensors must follow Hugging Face's CLIPModel names and the sizes in {CONFIG_FILE}")]
    Weights { path: PathBuf, msg: String },
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error("this build has no CUDA support\nhint: rebuild with `cargo build --release --features cuda`")]
    NoCuda,
    #[error("encoder: {0}")]
    Compute(#[from] candle_core::Error),
}

/// Where an encoder's weights come from. A closed enum: a new source is a compile
/// error wherever it must be handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderSource {
    /// A Hugging Face CLIP folder (`openai/clip-vit-base-patch16` layout).
    HfClip,
    /// A dmpel policy checkpoint: the pretrained policy's CLIP encoders, tensors under
    /// `encoders.clip.` and the CLIP configuration under `clip` in its `config.json`.
    DmpelPolicy,
}

impl EncoderSource {
    pub fn name(self) -> &'static str {
        match self {
            EncoderSource::HfClip => "hf_clip",
            EncoderSource::DmpelPolicy => "dmpel_policy",
        }
    }

    fn prefix(self) -> &'static str {
        match self {
            EncoderSource::HfClip => "",
            EncoderSource::DmpelPolicy => POLICY_PREFIX,
        }
    }
}

/// The files of one encoder, found but not yet read.
#[derive(Clone, Debug)]
pub struct EncoderFiles {
    pub dir: PathBuf,
    pub source: EncoderSource,
    pub config: ClipConfig,
    pub weights: PathBuf,
    pub tokenizer: PathBuf,
}

/// The Hugging Face hub cache folder: `$HF_HUB_CACHE`, `$HF_HOME/hub`, or
/// `~/.cache/huggingface/hub`.
pub fn hf_hub_cache() -> PathBuf {
    if let Some(p) = std::env::var_os("HF_HUB_CACHE") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("HF_HOME") {
        return PathBuf::from(p).join("hub");
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default();
    home.join(".cache").join("huggingface").join("hub")
}

/// The snapshot of `HF_REPO` in the hub cache that holds safetensors weights
/// (`refs/main` first, else the first in name order).
fn hf_snapshot(hub: &Path) -> Option<PathBuf> {
    let repo = hub.join(format!("models--{}", HF_REPO.replace('/', "--")));
    let snaps = repo.join("snapshots");
    let main = std::fs::read_to_string(repo.join("refs").join("main")).ok().map(|s| snaps.join(s.trim()));
    let mut all: Vec<PathBuf> = std::fs::read_dir(&snaps).ok()?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    all.sort();
    main.into_iter().chain(all).find(|d| d.join(WEIGHTS_FILE).is_file())
}

/// Finds the encoder: `--weights DIR` when given, else the HF cache. Never falls back
/// to random weights.
pub fn locate(weights: Option<&Path>) -> Result<EncoderFiles, EmbedError> {
    let dir = match weights {
        Some(d) => d.to_path_buf(),
        None => {
            let hub = hf_hub_cache();
            hf_snapshot(&hub).ok_or_else(|| EmbedError::NoWeights(hub.display().to_string()))?
        }
    };
    let weights = dir.join(WEIGHTS_FILE);
    if !weights.is_file() {
        return Err(EmbedError::MissingFile(dir));
    }
    let tokenizer = dir.join(TOKENIZER_FILE);
    if !tokenizer.is_file() {
        return Err(EmbedError::MissingTokenizer(dir));
    }
    let cfg_path = dir.join(CONFIG_FILE);
    let (source, config) = if cfg_path.is_file() {
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| EmbedError::Read(cfg_path.clone(), e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| EmbedError::Config(cfg_path.clone(), e.to_string()))?;
        let (source, clip) = if v.get("format").and_then(|f| f.as_str()) == Some(POLICY_FORMAT) {
            let clip = v.get("clip").cloned().ok_or_else(|| {
                EmbedError::Config(cfg_path.clone(), "policy checkpoint config has no `clip` section".into())
            })?;
            (EncoderSource::DmpelPolicy, clip)
        } else {
            (EncoderSource::HfClip, v)
        };
        let config: ClipConfig =
            serde_json::from_value(clip).map_err(|e| EmbedError::Config(cfg_path.clone(), e.to_string()))?;
        (source, config)
    } else {
        (EncoderSource::HfClip, ClipConfig::vit_b16())
    };
    config.check().map_err(|m| EmbedError::Config(cfg_path, m))?;
    Ok(EncoderFiles { dir, source, config, weights, tokenizer })
}

/// Compute device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceKind {
    Cpu,
    Cuda,
}

pub fn device(kind: DeviceKind) -> Result<Device, EmbedError> {
    match kind {
        DeviceKind::Cpu => Ok(Device::Cpu),
        DeviceKind::Cuda if cfg!(feature = "cuda") => Ok(Device::new_cuda(0)?),
        DeviceKind::Cuda => Err(EmbedError::NoCuda),
    }
}

/// Storage type of the cached vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum StoreDType {
    /// IEEE binary16 (`dmpel_msgs/msg/Float16Array`), the default.
    F16,
    /// float32 (`dmpel_msgs/msg/Float32Array`): exact outputs, for checks.
    F32,
}

impl StoreDType {
    pub fn name(self) -> &'static str {
        match self {
            StoreDType::F16 => "f16",
            StoreDType::F32 => "f32",
        }
    }
}

/// What a cache was computed with: recorded in the cache and compared by `check_cache`.
/// Any difference makes a cache stale.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderIdentity {
    pub source: EncoderSource,
    pub config: ClipConfig,
    pub weights_sha256: String,
    pub tokenizer_sha256: String,
    pub image_size: ImageSize,
    pub tap_block: Option<usize>,
    pub dtype: StoreDType,
}

impl EncoderIdentity {
    /// The recorded fields, as the cache's `dmpel.embeddings` metadata holds them.
    pub fn record(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("encoder".into(), "clip".into()),
            ("encoder_source".into(), self.source.name().into()),
            ("encoder_config".into(), serde_json::to_string(&self.config).unwrap_or_default()),
            ("weights_sha256".into(), self.weights_sha256.clone()),
            ("tokenizer_sha256".into(), self.tokenizer_sha256.clone()),
            ("image_size".into(), self.image_size.name().into()),
            ("tap_block".into(), self.tap_block.map(|b| b.to_string()).unwrap_or_else(|| "none".into())),
            ("dtype".into(), self.dtype.name().into()),
            ("text_tokens".into(), TEXT_TOKENS.to_string()),
        ])
    }
}

/// A loaded encoder: both towers, the tokenizer, and what identifies them.
pub struct Encoder {
    pub vision: ClipVision,
    pub text: ClipText,
    pub tokenizer: ClipTokenizer,
    pub config: ClipConfig,
    pub source: EncoderSource,
    pub weights_sha256: String,
    pub tokenizer_sha256: String,
    pub device: Device,
}

impl Encoder {
    pub fn load(files: &EncoderFiles, device: &Device) -> Result<Encoder, EmbedError> {
        let werr = |msg: String| EmbedError::Weights { path: files.weights.clone(), msg };
        let weights_sha256 =
            crate::hash::sha256_file(&files.weights).map_err(|e| EmbedError::Read(files.weights.clone(), e))?;
        let tokenizer_sha256 =
            crate::hash::sha256_file(&files.tokenizer).map_err(|e| EmbedError::Read(files.tokenizer.clone(), e))?;
        let tensors = candle_core::safetensors::load(&files.weights, device).map_err(|e| werr(e.to_string()))?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        let vb = match files.source.prefix() {
            "" => vb,
            p => p.split('.').fold(vb, |vb, part| vb.pp(part)),
        };
        let vision = ClipVision::new(&files.config, vb.clone()).map_err(|e| werr(e.to_string()))?;
        let text = ClipText::new(&files.config, vb).map_err(|e| werr(e.to_string()))?;
        let tokenizer = ClipTokenizer::from_file(&files.tokenizer, TEXT_TOKENS)?;
        Ok(Encoder {
            vision,
            text,
            tokenizer,
            config: files.config.clone(),
            source: files.source,
            weights_sha256,
            tokenizer_sha256,
            device: device.clone(),
        })
    }

    pub fn identity(&self, image_size: ImageSize, tap_block: Option<usize>, dtype: StoreDType) -> EncoderIdentity {
        EncoderIdentity {
            source: self.source,
            config: self.config.clone(),
            weights_sha256: self.weights_sha256.clone(),
            tokenizer_sha256: self.tokenizer_sha256.clone(),
            image_size,
            tap_block,
            dtype,
        }
    }

    /// The projected text embedding of one instruction: (P) values.
    pub fn embed_text(&self, text: &str) -> Result<(Vec<u32>, Vec<f32>), EmbedError> {
        let ids = self.tokenizer.encode(text)?;
        let e = self.text.forward(std::slice::from_ref(&ids))?; // (1, P)
        Ok((ids, e.flatten_all()?.to_vec1::<f32>()?))
    }
}
