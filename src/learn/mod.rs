//! The learner: the policy's numeric building blocks (differentiable ops, LoRA expert
//! libraries, the router, the GMM head, FiLM, attention, the replay buffer, EWC,
//! schedules), the policy built from them, and the stages that train and run it
//! (`pretrain`, `lifelong`, the runtime, the probe). ARCHITECTURE.md's "Learner" tables
//! say what each module does.
//!
//! Every piece is built from candle tensor ops that have a backward pass. candle 0.11's
//! fused `candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}` have none (built with
//! `apply_op*_no_bwd`: `backward()` succeeds and their inputs silently get no gradient),
//! so [`ops`] re-implements them; `tests/learn_grad.rs` checks each gradient against
//! central finite differences.

pub mod attention;
pub mod augment;
pub mod checkpoint;
pub mod coefficients;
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
pub mod method;
pub mod mixture;
pub mod normalize;
pub mod packnet;
pub mod policy;
pub mod pretrain;
pub mod privileged;
pub mod probe;
pub mod render;
pub mod replay;
pub mod router;
pub mod runtime;
pub mod scene;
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
