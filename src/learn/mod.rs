//! The learner's numeric building blocks (issue 5): differentiable ops, the LoRA expert
//! library layer, the router, the GMM loss, FiLM and block-causal attention, the
//! coefficient-replay buffer, EWC, learning-rate schedules.
//!
//! Every piece here is built from candle tensor ops that have a backward pass. candle
//! 0.11's fused `candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}` have none
//! (built with `apply_op*_no_bwd`: `backward()` succeeds and their inputs silently get no
//! gradient), so [`ops`] re-implements them; the
//! tests in `tests/learn_grad.rs` check each gradient against central finite differences.
//!
//! | module | what it is |
//! |---|---|
//! | [`ops`] | layer norm, max-subtracted softmax, log-sum-exp, tanh GELU, softplus |
//! | [`rng`] | a seeded SplitMix64 generator (experts' initial A, router init, dropout) |
//! | [`lora`] | `LoraLinear`: frozen base linear plus an [`lora::ExpertLibrary`] of low-rank experts |
//! | [`router`] | the coefficient router: MLP, 2·sigmoid, per-group top-k, dropout, growth |
//! | [`gmm`] | the Gaussian-mixture action loss and the inference mode mean |
//! | [`film`] | FiLM fusion: gamma, beta from the text embedding |
//! | [`attention`] | block-causal multi-head self-attention with LoRA-mixture q and v |
//! | [`frozen`] | `frozen_linear`: x·Wᵀ + b whose backward computes no gradient for W, b |
//! | [`replay`] | the coefficient-replay buffer: f16 inputs, top-k (index, f16) coefficients, saved as MCAP |
//! | [`ewc`] | online EWC: Fisher accumulation, consolidation, the quadratic penalty, safetensors state |
//! | [`iscil`] | IsCiL's retrieval: seeded K-means prototypes (faer) of each skill's context embeddings, nearest-prototype skill per step |
//! | [`l2m`] | L2M: a pool of LoRA modulators with learnable keys, top-1 by cosine similarity to the state-token query, the pull loss |
//! | [`tail`] | TAIL as the paper defines it: per-task full copies of state encoder, fusion and head, one file per task, selected by slot |
//! | [`packnet`] | PackNet: per-element task ownership, pruning by magnitude, bit-packed mask files, each task's view of the weights |
//! | [`schedule`] | learning-rate schedules (cosine, one-cycle) and gradient-norm clipping |
//!
//!
//! The learner built from them:
//!
//! | module | what it is |
//! |---|---|
//! | [`policy`] | the base policy (METHOD.md §2): sub-modules, tokens, FiLM, temporal transformer, GMM head; presets `paper` and `cpu` |
//! | [`encoders`] | the CLIP towers on raw frames and text (pretraining, the simulator); a WordPiece tokenizer (pretraining words + letter pairs and letters) for towers trained from scratch, so unseen instructions stay distinct |
//! | [`data`] | suite manifests, a task's episodes from prepared files and caches, T-step window batches |
//! | [`normalize`] | input standardisation: per-dimension stats in the checkpoint, the same in training and the runtime |
//! | [`train`] | AdamW + schedule + clipping over a set of vars |
//! | [`checkpoint`] | pretrained and lifelong checkpoint folders (safetensors + JSON) |
//! | [`pretrain`] | `dmpel-learn pretrain`: multitask full fine-tuning, encoders included |
//! | [`lifelong`] | `dmpel-learn lifelong`: DMPEL and the baselines, selection, replay, run directories, `--resume` |
//! | [`tap`] | the tap path: image-tower blocks N..L−1 with experts on q and v, from cached block inputs |
//! | [`runtime`] | the policy acting step by step in the simulator (behind the Python module) |
//! | [`probe`] | `dmpel-learn probe`: ridge regression from cached image embeddings to low-dim state keys, R² on held-out demos |

pub mod attention;
pub mod checkpoint;
pub mod data;
pub mod encoders;
pub mod ewc;
pub mod film;
pub mod frozen;
pub mod gmm;
pub mod iscil;
pub mod l2m;
pub mod lifelong;
pub mod lora;
pub mod normalize;
pub use crate::ops; // moved to src/ops.rs (issue 14)
pub mod packnet;
pub mod policy;
pub mod pretrain;
pub mod probe;
pub mod render;
pub mod replay;
pub use crate::rng; // moved to src/rng.rs (issue 14)
pub mod router;
pub mod runtime;
pub mod schedule;
pub mod tail;
pub mod tap;
pub mod train;

/// Errors of the learner's building blocks.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An input whose shape does not fit the layer (`lora q: coefficients have 3 experts, library has 2`).
    #[error("{op}: {msg}")]
    Shape { op: &'static str, msg: String },
    /// A new expert's A cannot be orthogonal to the existing ones: their span is full.
    #[error(
        "{op}: no room for expert {index}: {existing} existing experts already span the {dim}-dimensional space of A"
    )]
    LibraryFull { op: &'static str, index: usize, existing: usize, dim: usize },
    /// A file the learner reads or writes (replay buffer, EWC state): what is wrong, and where.
    #[error("{}: {msg}", path.display())]
    File { path: std::path::PathBuf, msg: String },
}

pub type Result<T> = std::result::Result<T, LearnError>;

pub(crate) fn shape_err(op: &'static str, msg: impl Into<String>) -> LearnError {
    LearnError::Shape { op, msg: msg.into() }
}
