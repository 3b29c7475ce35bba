//! Training the network with burn's autodiff, following the reference's recipe (architecture §15):
//! sequences of L bins with the recurrent state reset at the start of each and carried (not
//! detached) through it, one backward per batch of sequences; the scale-invariant + multi-scale
//! gradient loss ([`loss`]); AdamW with a one-cycle schedule ([`schedule`]) and global
//! gradient-norm clipping; random rescale, flip and crop ([`dataset`]); periodic validation with
//! [`crate::eval`]'s metrics; checkpoints that `infer` loads and `--resume` continues exactly
//! ([`checkpoint`]).
//!
//! Left out of the reference's recipe: dropout and drop-path (the network has none; it is the
//! inference network) and the β1 cycling of `OneCycleLR` (burn's AdamW has a fixed β1).

pub mod checkpoint;
pub mod dataset;
pub mod loss;
pub mod run;
pub mod schedule;
mod trainer;

use std::path::PathBuf;

pub use checkpoint::TrainState;
pub use dataset::{DatasetConfig, Recording, TrainingSet};
pub use loss::{LossConfig, LossValues};
pub use run::{checkpoint_path, run, RunEvent, RunOptions};
pub use schedule::OneCycle;
pub use trainer::{StepStats, Trainer, Validation};

use crate::binning::BinningError;
use crate::eval::EvalError;
use crate::events::EventsError;
use crate::tensors::TensorsError;
use crate::weights::WeightsError;

/// What can stop training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Events(#[from] EventsError),
    #[error(transparent)]
    Binning(#[from] BinningError),
    #[error(transparent)]
    Tensors(#[from] TensorsError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("{path}: {reason}")]
    Data { path: PathBuf, reason: String },
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error("{path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("the loss became {value} at step {step}; lower the learning rate")]
    NonFinite { step: u64, value: f64 },
}

/// How long to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Budget {
    Steps(u64),
    /// Whole passes over the training sequences.
    Epochs(u64),
}

/// Everything that shapes a run, besides the data and the starting weights. The defaults are
/// the reference's (architecture §15.6); a short run from scratch wants a larger `lr`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    pub data: DatasetConfig,
    pub batch_size: usize,
    pub budget: Budget,
    /// Peak learning rate of the one-cycle schedule.
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    pub amsgrad: bool,
    /// Global gradient-norm limit (PyTorch's `clip_grad_norm_`), `None` for none.
    pub grad_clip: Option<f64>,
    pub loss: LossConfig,
    /// Seeds the sequence order and the augmentations.
    pub seed: u64,
    /// Threads a batch is split over, each running forward and backward on its share of the
    /// sequences (the gradients are the whole batch's either way; only the rounding differs).
    /// 0: one per core, at most one per sequence.
    pub threads: usize,
    /// Parameters left as they are: those whose checkpoint key starts with one of these (e.g.
    /// `head.` for the prediction head). They get no gradient, so their backward work is
    /// skipped (the weight gradient of the head's full-resolution convolution is a quarter of
    /// a 346×260 step).
    pub frozen: Vec<String>,
    /// The loss on a window of this size (rows, columns; each side at most the frame's) of every
    /// frame, placed at random per sequence and step, instead of on the whole frame. The
    /// network still runs on whole frames (its position embeddings and attention see what they
    /// see at test time); only the head's full-resolution part, most of a step's work at a
    /// sensor's size, is computed on the window alone. `None`: the whole frame.
    pub loss_window: Option<(usize, usize)>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            data: DatasetConfig::default(),
            batch_size: 2,
            budget: Budget::Epochs(200),
            lr: 3.2e-5,
            weight_decay: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            amsgrad: true,
            grad_clip: Some(0.1),
            loss: LossConfig::default(),
            seed: 0,
            threads: 0,
            frozen: Vec::new(),
            loss_window: None,
        }
    }
}
