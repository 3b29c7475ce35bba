//! The reference's depth metrics, exactly (`docs/evaluation.md`, cited as "evaluation §N";
//! reference `liuxu0303/EReFormer` `evaluation.py` at 22a6e1b).
//!
//! Depth is converted to metres per pixel in f32, as the reference does (evaluation §2), and
//! everything after that is reduced in f64: on the golden data this meets 1e-6 relative against
//! the reference's all-f32 numbers (evaluation §4) while being independent of summation order.
//! Frames are averaged with equal weight (evaluation §4), and an empty mask makes its group NaN
//! unless [`EmptyMask::Skip`] is chosen.
//!
//! ```
//! use ereformer_core::eval::{EvalConfig, Evaluator};
//! use ndarray::Array2;
//! let mut ev = Evaluator::new(EvalConfig::default());
//! let target = Array2::from_elem((4, 4), 0.6f32);
//! let pred = Array2::from_elem((4, 4), 0.6f32);
//! ev.add_frame(pred.view(), target.view()).unwrap();
//! let m = ev.finish();
//! assert_eq!(m.frames, 1);
//! assert_eq!(m.get("abs_rel_diff"), Some(0.0));
//! ```

mod evaluator;
pub mod inputs;
mod metrics;

pub use evaluator::Evaluator;
pub use metrics::{Baseline, GroupMetrics, Metric, Metrics, CUTOFFS_M};

use std::path::PathBuf;

use crate::depth::image_msg::DepthError;
use crate::depth::DepthNormalization;

/// What the maps handed to [`Evaluator::add_frame`] hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Units {
    /// Normalised log depth in [0, 1] (what `test.py` saves and the network outputs).
    #[default]
    Normalized,
    /// Metres. The target is first normalised as the reference loader would (`prepare_depth`),
    /// so its validity mask is the reference's; the prediction is used as given. Missing depth
    /// must be NaN: like the reference, a target of 0 m (or anything under 1.97 m) counts as
    /// the nearest depth, 1.97 m.
    Metres,
}

/// What a frame with no pixels in a group's mask contributes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EmptyMask {
    /// The reference: NaN, which makes the group's average NaN (evaluation §4).
    #[default]
    Nan,
    /// Leave the frame out of that group's average (not reference-compatible).
    Skip,
}

/// Evaluation settings; the defaults are the reference's.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    /// `D`, metres (reference `clip_distance`, [`crate::depth::CLIP_DISTANCE_M`]).
    pub clip_distance: f32,
    /// `α` (reference `reg_factor`, [`crate::depth::REG_FACTOR`]).
    pub reg_factor: f32,
    /// Units of the maps handed to the evaluator.
    pub units: Units,
    /// Keep only rows `[..crop_ymax]` (the reference's `--crop_ymax`, 260 there, which does
    /// nothing to 224- or 260-row maps). `None` keeps every row.
    pub crop_ymax: Option<usize>,
    pub empty_mask: EmptyMask,
    /// Also score a constant prediction of this normalised log depth at every pixel, on the
    /// same frames and masks: the reference point a trained network has to beat (usually the
    /// training set's mean log depth, [`inputs::mean_normalized_depth`]).
    pub constant_baseline: Option<f32>,
    /// Crop every target to this window first (a prediction made with `infer --crop` against
    /// full-size ground truth).
    pub target_crop: Option<crate::tensors::Crop>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            clip_distance: crate::depth::CLIP_DISTANCE_M,
            reg_factor: crate::depth::REG_FACTOR,
            units: Units::Normalized,
            crop_ymax: None,
            empty_mask: EmptyMask::Nan,
            constant_baseline: None,
            target_crop: None,
        }
    }
}

impl EvalConfig {
    /// The depth conversion these settings imply (eps is the loader's 1e-6).
    pub fn normalization(&self) -> DepthNormalization {
        DepthNormalization {
            clip_distance: self.clip_distance,
            reg_factor: self.reg_factor,
            ..DepthNormalization::default()
        }
    }
}

/// Errors of the evaluation layer.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("frame {frame}: the target crop rows {}..{}, columns {}..{} does not fit the {}x{} target", crop.0, crop.1, crop.2, crop.3, target.0, target.1)]
    CropOutside {
        frame: usize,
        crop: (usize, usize, usize, usize),
        target: (usize, usize),
    },
    #[error("frame {frame}: prediction is {pred:?} but target is {target:?}")]
    ShapeMismatch {
        frame: usize,
        pred: (usize, usize),
        target: (usize, usize),
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a float32/float64 .npy: {reason}")]
    Npy { path: PathBuf, reason: String },
    #[error("{pred}: shape {pred_shape:?} differs from {target} {target_shape:?}")]
    PairShape {
        pred: PathBuf,
        pred_shape: (usize, usize),
        target: PathBuf,
        target_shape: (usize, usize),
    },
    #[error("{path}: shape {shape:?} is not [H, W] or [1, H, W]")]
    NpyShape { path: PathBuf, shape: Vec<usize> },
    #[error("{path}: no .npy files")]
    EmptyFolder { path: PathBuf },
    #[error("{pred} holds {pred_count} maps but {target} holds {target_count}, and their names differ: cannot pair them")]
    CountMismatch {
        pred: PathBuf,
        pred_count: usize,
        target: PathBuf,
        target_count: usize,
    },
    #[error("{path}: {reason}")]
    Mcap { path: PathBuf, reason: String },
    /// The recording's container or format could not be read (the error says where).
    #[error(transparent)]
    Events(#[from] crate::events::EventsError),
    #[error("{path}: topic {topic}: {source}")]
    Image {
        path: PathBuf,
        topic: String,
        source: DepthError,
    },
    #[error("{path}: {reason}")]
    Topic { path: PathBuf, reason: String },
    #[error("{path}: no depth: no sensor_msgs/Image topic with a 32FC1/16UC1 depth encoding, and no MVSEC depth_image_raw dataset")]
    NoDepthTopic { path: PathBuf },
    #[error("no prediction lies within {tolerance_ms} ms of a target stamp ({pred_count} predictions, {target_count} targets)")]
    NoPairs {
        tolerance_ms: f64,
        pred_count: usize,
        target_count: usize,
    },
}
