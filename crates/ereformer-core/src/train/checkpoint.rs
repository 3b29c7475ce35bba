//! Training checkpoints: the weights as safetensors with the configuration in the metadata
//! (what `ereformer infer --weights` loads), and beside them a sidecar pair that `--resume`
//! needs: `<name>.optim.bpk` (burn's AdamW state, burnpack) and `<name>.train.json` (step,
//! epoch, seed and the settings the schedule depends on).
//!
//! The random state is not stored as generator words: every draw of step s (sequence order,
//! augmentation) is seeded from `(seed, epoch)` and `(seed, s)`, so the seed and the step are
//! the whole of it. Parameter ids are derived from the state-dict keys
//! ([`crate::weights::param_id_for`]), so the optimiser state written by one process applies
//! to the network loaded from the safetensors by another.

use std::path::{Path, PathBuf};

use burn::tensor::Bytes;
use serde::{Deserialize, Serialize};

use super::trainer::Trainer;
use super::TrainError;
use crate::weights::{save_safetensors, Checkpoint, StorageDtype};

/// What `<name>.train.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps taken; the next step has this index.
    pub step: u64,
    pub epoch: u64,
    pub total_steps: u64,
    pub seed: u64,
    pub batch_size: usize,
    pub sequence_length: usize,
    /// The training crop, `None` for whole frames.
    pub crop: Option<(usize, usize)>,
    pub lr: f64,
    /// Key prefixes of the parameters the run leaves as they are.
    #[serde(default)]
    pub frozen: Vec<String>,
    /// λ of the scale-invariant loss (sidecars written before it was a setting hold the
    /// reference's 0.85, the only value then).
    #[serde(default = "reference_lambda")]
    pub si_lambda: f64,
    /// The size of the window the loss is on, `None` for whole frames (also what sidecars
    /// written before it was a setting mean).
    #[serde(default)]
    pub loss_window: Option<(usize, usize)>,
}

fn reference_lambda() -> f64 {
    super::LossConfig::default().lambda
}

/// The sidecar paths of a weights file: `x.safetensors` → `x.optim.bpk`, `x.train.json`.
pub fn sidecars(weights: &Path) -> (PathBuf, PathBuf) {
    (
        weights.with_extension("optim.bpk"),
        weights.with_extension("train.json"),
    )
}

fn describe_crop(crop: Option<(usize, usize)>) -> String {
    match crop {
        Some((h, w)) => format!("the crop {h}x{w}"),
        None => "whole frames".into(),
    }
}

fn err(path: &Path, reason: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_owned(),
        reason: reason.to_string(),
    }
}

impl Trainer {
    /// Where the run stands, as `--resume` will check it.
    pub fn state(&self) -> TrainState {
        TrainState {
            step: self.step,
            epoch: self.step / self.steps_per_epoch(),
            total_steps: self.total_steps(),
            seed: self.config.seed,
            batch_size: self.config.batch_size,
            sequence_length: self.config.data.sequence_length,
            crop: self.config.data.crop,
            lr: self.config.lr,
            frozen: self.config.frozen.clone(),
            si_lambda: self.config.loss.lambda,
            loss_window: self.config.loss_window,
        }
    }

    /// Writes the weights to `weights` and the sidecars beside it, each atomically; the
    /// weights come last, so a weights file with sidecars is always a complete checkpoint.
    pub fn save(&self, weights: &Path, force: bool) -> Result<(), TrainError> {
        let (optim_path, state_path) = sidecars(weights);
        let optim = self
            .optim
            .into_bytes()
            .map_err(|e| err(&optim_path, format!("{e:?}")))?;
        crate::atomic::write_file(&optim_path, &optim[..], force)
            .map_err(|e| err(&optim_path, e))?;
        let state = self.state();
        let json = serde_json::to_vec_pretty(&state).map_err(|e| err(&state_path, e))?;
        crate::atomic::write_file(&state_path, &json, force).map_err(|e| err(&state_path, e))?;
        let checkpoint = Checkpoint::in_memory(
            weights,
            self.model.export()?,
            Some(serde_json::json!({
                "arch": "E2DepthTransformerRecurrent",
                "model": self.model_config.to_reference_json(),
                "trainer": { "step": state.step, "epoch": state.epoch, "seed": state.seed },
            })),
        );
        save_safetensors(&checkpoint, None, weights, StorageDtype::F32, force)?;
        Ok(())
    }

    /// Continues from a checkpoint written by [`Trainer::save`]: the trainer must have been
    /// built from that checkpoint's weights and the same settings; the optimiser state and
    /// the step are restored from the sidecars.
    pub fn restore(&mut self, weights: &Path) -> Result<(), TrainError> {
        let (optim_path, state_path) = sidecars(weights);
        let text = std::fs::read(&state_path).map_err(|e| err(&state_path, e))?;
        let state: TrainState = serde_json::from_slice(&text).map_err(|e| err(&state_path, e))?;
        let mine = self.state();
        let mismatch = |what: &str, theirs: String, ours: String| {
            err(
                &state_path,
                format!("the checkpoint was trained with {what} {theirs}, this run has {ours}; resume with the same settings"),
            )
        };
        if state.total_steps != mine.total_steps {
            return Err(mismatch(
                "total steps",
                state.total_steps.to_string(),
                mine.total_steps.to_string(),
            ));
        }
        if state.seed != mine.seed {
            return Err(mismatch(
                "seed",
                state.seed.to_string(),
                mine.seed.to_string(),
            ));
        }
        if state.batch_size != mine.batch_size {
            return Err(mismatch(
                "batch size",
                state.batch_size.to_string(),
                mine.batch_size.to_string(),
            ));
        }
        if state.sequence_length != mine.sequence_length {
            return Err(mismatch(
                "sequence length",
                state.sequence_length.to_string(),
                mine.sequence_length.to_string(),
            ));
        }
        if state.crop != mine.crop {
            return Err(mismatch(
                "training size",
                describe_crop(state.crop),
                describe_crop(mine.crop),
            ));
        }
        if state.lr != mine.lr {
            return Err(mismatch("lr", state.lr.to_string(), mine.lr.to_string()));
        }
        if state.frozen != mine.frozen {
            return Err(mismatch(
                "frozen parameters",
                format!("{:?}", state.frozen),
                format!("{:?}", mine.frozen),
            ));
        }
        if state.si_lambda != mine.si_lambda {
            return Err(mismatch(
                "the scale-invariant loss's λ",
                state.si_lambda.to_string(),
                mine.si_lambda.to_string(),
            ));
        }
        if state.loss_window != mine.loss_window {
            let describe = |w: Option<(usize, usize)>| match w {
                Some((h, w)) => format!("a {h}x{w} window"),
                None => "whole frames".into(),
            };
            return Err(mismatch(
                "the loss on",
                describe(state.loss_window),
                describe(mine.loss_window),
            ));
        }
        let bytes = std::fs::read(&optim_path).map_err(|e| err(&optim_path, e))?;
        let optim = std::mem::replace(&mut self.optim, burn::optim::AdamWConfig::new().init());
        self.optim = optim
            .from_bytes(Bytes::from_bytes_vec(bytes))
            .map_err(|e| err(&optim_path, format!("{e:?}")))?;
        self.step = state.step;
        Ok(())
    }
}
