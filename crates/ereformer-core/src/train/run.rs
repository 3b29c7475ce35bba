//! A whole run: steps until the budget is spent, validation and checkpoints at their
//! intervals, one JSON line per event in the log.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use super::dataset::Recording;
use super::trainer::{StepStats, Trainer};
use super::TrainError;
use crate::eval::Metrics;

/// Intervals and places of a run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Checkpoints go here as `step-NNNNNN.safetensors` (with their sidecars).
    pub out_dir: PathBuf,
    /// Validate after every this many steps (and at the end), when there are validation
    /// recordings.
    pub val_every: Option<u64>,
    /// Save after every this many steps; the last step is always saved.
    pub checkpoint_every: Option<u64>,
    /// Replace existing checkpoints of the same step.
    pub force: bool,
}

/// What the caller is told as the run goes.
#[derive(Debug, Clone)]
pub enum RunEvent {
    Step(StepStats),
    /// `metrics` carries the constant baseline (the training set's mean log depth) beside the
    /// network's own figures.
    Validation {
        step: u64,
        loss: f64,
        metrics: Metrics,
    },
    Checkpoint(PathBuf),
}

/// The checkpoint name of the state after `step` steps.
pub fn checkpoint_path(out_dir: &Path, step: u64) -> PathBuf {
    out_dir.join(format!("step-{step:06}.safetensors"))
}

/// Trains until done or until `cancel` is set (the current step finishes and is saved), and
/// appends every event to `out_dir/log.jsonl`. Returns the last checkpoint written.
pub fn run(
    trainer: &mut Trainer,
    val: &[Recording],
    options: &RunOptions,
    on_event: &mut dyn FnMut(&RunEvent),
    cancel: &AtomicBool,
) -> Result<Option<PathBuf>, TrainError> {
    let log_path = options.out_dir.join("log.jsonl");
    let io = |e: std::io::Error| TrainError::Checkpoint {
        path: log_path.clone(),
        reason: e.to_string(),
    };
    std::fs::create_dir_all(&options.out_dir).map_err(io)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io)?;
    let mut emit = |event: RunEvent, log: &mut std::fs::File| -> Result<(), TrainError> {
        let line = match &event {
            RunEvent::Step(s) => serde_json::json!({ "event": "step", "step": s.step + 1,
                "epoch": s.epoch, "lr": s.lr, "loss": s.loss, "scale_invariant": s.scale_invariant,
                "gradient": s.gradient, "grad_norm": s.grad_norm }),
            RunEvent::Validation {
                step,
                loss,
                metrics,
            } => {
                serde_json::json!({ "event": "validation", "step": step, "loss": loss, "metrics": metrics })
            }
            RunEvent::Checkpoint(p) => {
                serde_json::json!({ "event": "checkpoint", "step": trainer_step_of(p), "path": p })
            }
        };
        writeln!(log, "{line}").map_err(io)?;
        on_event(&event);
        Ok(())
    };
    let mut last = None;
    while !trainer.is_done() {
        let stats = trainer.step()?;
        emit(RunEvent::Step(stats), &mut log)?;
        let done = trainer.steps_done();
        let finished = trainer.is_done() || cancel.load(Ordering::Relaxed);
        let due = |every: Option<u64>| every.is_some_and(|n| n > 0 && done % n == 0);
        if !val.is_empty() && (due(options.val_every) || (finished && options.val_every.is_some()))
        {
            let v = trainer.validate(val)?;
            emit(
                RunEvent::Validation {
                    step: done,
                    loss: v.loss,
                    metrics: v.metrics,
                },
                &mut log,
            )?;
        }
        if due(options.checkpoint_every) || finished {
            let path = checkpoint_path(&options.out_dir, done);
            trainer.save(&path, options.force)?;
            emit(RunEvent::Checkpoint(path.clone()), &mut log)?;
            last = Some(path);
        }
        if finished {
            break;
        }
    }
    Ok(last)
}

fn trainer_step_of(path: &Path) -> Option<u64> {
    path.file_stem()?
        .to_str()?
        .strip_prefix("step-")?
        .parse()
        .ok()
}
