//! `ereformer train`: train the network on recordings with events and ground-truth depth (any
//! format with depth: MCAP, ROS 1 bags, rosbag2 folders, MVSEC's HDF5 pairs), with the
//! reference's recipe (`ereformer_core::train`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use burn::tensor::Device;
use clap::Args;
use ereformer_core::eval::Metrics;
use ereformer_core::model::{Ereformer, EreformerConfig, Preset};
use ereformer_core::tensors::Representation;
use ereformer_core::train::{
    run, Budget, DatasetConfig, LossConfig, Recording, RunEvent, RunOptions, TrainConfig, Trainer,
    TrainingSet,
};
use ereformer_core::weights::{init_encoder, Checkpoint};

use super::{DeviceArg, ShapeArgs};

/// Train EReFormer on recordings with events and ground-truth depth (e.g. from `simulate`).
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Training recordings with events and depth: MCAP, ROS 1 bag or rosbag2 recordings with an
    /// event topic and a sensor_msgs/Image depth topic (MVSEC's bags), or MVSEC's
    /// NAME_data.hdf5 with NAME_gt.hdf5 beside it.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Validation recordings, run whole with the state carried, on the centre crop (whole frames
    /// with `--crop-size whole`).
    #[arg(long, num_args = 1..)]
    pub val: Vec<PathBuf>,
    /// Folder for checkpoints (`step-NNNNNN.safetensors` with sidecars) and `log.jsonl`.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Start from these weights (else fresh weights of --preset).
    #[arg(long, conflicts_with = "resume")]
    pub weights: Option<PathBuf>,
    /// Preset for fresh weights: swin-t, swin-s or tiny.
    #[arg(long, default_value = "tiny")]
    pub preset: Preset,
    #[command(flatten)]
    pub shape: ShapeArgs,
    /// Seed of the fresh weights.
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    /// Initialise the encoder from a Microsoft Swin checkpoint (`swin_*.pth`, `model.layers.*`).
    #[arg(long, value_name = "FILE", conflicts_with = "resume")]
    pub init_encoder: Option<PathBuf>,
    /// Continue a run from one of its checkpoints, with the same settings.
    #[arg(long, value_name = "CHECKPOINT")]
    pub resume: Option<PathBuf>,
    /// Optimiser steps (one per batch); default: --epochs.
    #[arg(long, conflicts_with = "epochs")]
    pub steps: Option<u64>,
    /// Passes over the training sequences.
    #[arg(long, default_value_t = 1)]
    pub epochs: u64,
    #[arg(long, default_value_t = 2)]
    pub batch_size: usize,
    /// Bins per sequence (L), back-propagated through together.
    #[arg(long, default_value_t = 16)]
    pub sequence_length: usize,
    /// Training crop, HxW; `whole`: every sequence at its recording's own size, whole frames
    /// (rescaled by --scales ≥ 1 and cropped back), so that recordings of several sensor sizes
    /// train together, each batch of one size.
    #[arg(long, default_value = "224x224", value_parser = parse_crop)]
    pub crop_size: TrainCrop,
    /// Rescale ratios drawn per sequence [default: 0.9,1,1.1; with `--crop-size whole`,
    /// 1,1.1,1.2].
    #[arg(long, value_delimiter = ',')]
    pub scales: Option<Vec<f64>>,
    /// No horizontal flips.
    #[arg(long)]
    pub no_flip: bool,
    /// Peak learning rate of the one-cycle schedule.
    #[arg(long, default_value_t = 3.2e-5)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.1)]
    pub weight_decay: f64,
    /// Leave these parameters as they are: checkpoint-key prefixes, comma-separated (e.g.
    /// `head.` for the prediction head's two full-resolution convolutions, when fine-tuning at a
    /// larger size: their weight gradient is a quarter of a 346x260 step).
    #[arg(long, value_delimiter = ',', value_name = "PREFIX")]
    pub freeze: Vec<String>,
    /// The loss on a window of HxW pixels of each frame (a fresh place for every sequence and
    /// step; each side at most the frame's) instead of the whole frame. The network still sees
    /// whole frames; the head's full-resolution part, most of a step's work at 346x260, runs
    /// on the window only, so a step costs less at the price of fewer pixels supervised.
    #[arg(long, value_name = "HxW", value_parser = super::infer::parse_size)]
    pub loss_window: Option<(usize, usize)>,
    /// Global gradient-norm limit; 0 for none.
    #[arg(long, default_value_t = 0.1)]
    pub grad_clip: f64,
    /// λ of the scale-invariant loss, mean(δ²) − λ·mean(δ)² in log depth, in [0, 1]: the share
    /// of an error in the overall scale that goes unpunished (the reference's 0.85); lower
    /// values weigh the absolute scale, which Abs.Rel and δ < 1.25 measure, more.
    #[arg(long, value_name = "λ", default_value_t = 0.85)]
    pub si_lambda: f64,
    /// Seeds the sequence order and the augmentations.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads a batch is split over, each running forward and backward on its sequences
    /// (the gradient is the whole batch's either way); default: one per core, at most one per
    /// sequence of the batch.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Validate every N steps (and at the end).
    #[arg(long, value_name = "N")]
    pub val_every: Option<u64>,
    /// Save a checkpoint every N steps (the last step is always saved).
    #[arg(long, value_name = "N")]
    pub checkpoint_every: Option<u64>,
    #[arg(long)]
    pub event_topic: Option<String>,
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// Network input: frame (the reference's), voxel:N, histogram, time_surface.
    #[arg(long, default_value = "frame")]
    pub representation: Representation,
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
    /// Replace existing checkpoints in --out.
    #[arg(long)]
    pub force: bool,
    /// No progress bar.
    #[arg(short, long)]
    pub quiet: bool,
}

/// Keeps freed memory in glibc's heap for reuse. A training step allocates and frees
/// activations and gradients of tens of MB many times over; by default glibc gives them to the
/// kernel and back each time (mmap above a moving threshold, trimming the heap top), and the page
/// faults, zeroing and TLB shootdowns between the two training threads cost about a fifth of a
/// 346x260 step (docs/decisions/0015-training-at-the-sensors-size.md).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before the training threads
    // start, and an unsupported value is reported by a 0 return, which leaves the defaults.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// `--crop-size`: `HxW`, or `None` for `whole` (each recording at its own size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainCrop(pub Option<(usize, usize)>);

fn parse_crop(s: &str) -> Result<TrainCrop, String> {
    if s.trim().eq_ignore_ascii_case("whole") {
        return Ok(TrainCrop(None));
    }
    super::infer::parse_size(s).map(|size| TrainCrop(Some(size)))
}

/// The starting weights as a checkpoint, and the configuration they are built with.
fn starting_point(args: &TrainArgs) -> anyhow::Result<(Checkpoint, EreformerConfig)> {
    let from_file = args.resume.as_ref().or(args.weights.as_ref());
    if from_file.is_some() && !args.shape.is_empty() {
        bail!("--embed-dim, --depths, --num-heads and --window-size shape fresh weights; the weights given with --weights or --resume already have a shape");
    }
    let mut checkpoint = match from_file {
        Some(path) => {
            Checkpoint::open(path).with_context(|| format!("loading weights {}", path.display()))?
        }
        None => {
            let config = args.shape.apply(
                args.preset
                    .config()
                    .with_in_chans(args.representation.channels()),
            )?;
            Ereformer::initialize(&config, args.init_seed, &Device::flex())?.1
        }
    };
    if let Some(swin) = &args.init_encoder {
        let ms = Checkpoint::open(swin)
            .with_context(|| format!("loading Swin checkpoint {}", swin.display()))?;
        let report = init_encoder(&mut checkpoint, &ms)
            .with_context(|| format!("initialising the encoder from {}", swin.display()))?;
        note!(
            "encoder: {} tensors from {} ({} unused)",
            report.loaded.len(),
            swin.display(),
            report.unused.len()
        );
    }
    let config = EreformerConfig::resolve(&checkpoint, None, None)?;
    Ok((checkpoint, config))
}

pub fn run_command(args: TrainArgs) -> anyhow::Result<()> {
    if args.resume.is_none() && !args.force && args.out.join("log.jsonl").exists() {
        bail!(
            "{} already holds a training run (pass --resume CHECKPOINT to continue it, or --force)",
            args.out.display()
        );
    }
    // Before the data is loaded, which can take minutes.
    let loss = LossConfig {
        lambda: args.si_lambda,
        ..LossConfig::default()
    };
    loss.check()?;
    keep_freed_memory();
    let device = args.device.device()?.autodiff();
    let (checkpoint, model_config) = starting_point(&args)?;
    let model = Ereformer::load(&checkpoint, &model_config, &device)?;
    let data_config = DatasetConfig {
        event_topic: args.event_topic.clone(),
        depth_topic: args.depth_topic.clone(),
        representation: args.representation,
        sequence_length: args.sequence_length,
        crop: args.crop_size.0,
        scales: args
            .scales
            .clone()
            .unwrap_or_else(|| match args.crop_size.0 {
                Some(_) => vec![0.9, 1.0, 1.1],
                None => vec![1.0, 1.1, 1.2],
            }),
        flip: !args.no_flip,
        ..DatasetConfig::default()
    };
    let data = TrainingSet::load(&args.inputs, &data_config).context("loading the training set")?;
    let val = args
        .val
        .iter()
        .map(|p| Recording::load(p, &data_config))
        .collect::<Result<Vec<_>, _>>()
        .context("loading the validation set")?;
    let config = TrainConfig {
        data: data_config,
        batch_size: args.batch_size,
        budget: match args.steps {
            Some(n) => Budget::Steps(n),
            None => Budget::Epochs(args.epochs),
        },
        lr: args.lr,
        weight_decay: args.weight_decay,
        grad_clip: (args.grad_clip > 0.0).then_some(args.grad_clip),
        seed: args.seed,
        threads: args.threads.unwrap_or(0),
        frozen: args.freeze.clone(),
        loss_window: args.loss_window,
        loss,
        ..TrainConfig::default()
    };
    let items: usize = data.recordings.iter().map(|r| r.items.len()).sum();
    let sequences = data.sequences.len();
    let mut sizes: Vec<(usize, usize)> =
        data.sequences.iter().map(|&q| data.train_size(q)).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let sizes = sizes
        .iter()
        .map(|(h, w)| format!("{h}x{w}"))
        .collect::<Vec<_>>()
        .join(", ");
    let mut trainer = Trainer::new(model, model_config, config, data)?;
    if let Some(resume) = &args.resume {
        trainer
            .restore(resume)
            .with_context(|| format!("resuming from {}", resume.display()))?;
    }
    if !args.quiet {
        note!(
            "training on {} recording(s): {items} items, {sequences} sequences of {} at {sizes}, {} steps ({} per epoch) on {}; from step {}",
            args.inputs.len(),
            args.sequence_length,
            trainer.total_steps(),
            trainer.steps_per_epoch(),
            args.device.name(),
            trainer.steps_done(),
        );
    }
    let cancel = super::cancel_on_ctrl_c();
    let bar = super::progress_bar(
        args.quiet,
        trainer.total_steps(),
        "{wide_bar} {pos}/{len} {msg}",
    );
    if let Some(bar) = &bar {
        bar.set_position(trainer.steps_done());
    }
    let started = Instant::now();
    let first = trainer.steps_done();
    let mut on_event = |event: &RunEvent| match event {
        RunEvent::Step(s) => {
            let per_step = started.elapsed().as_secs_f64() / (s.step + 1 - first).max(1) as f64;
            let msg = format!("loss {:.4} lr {:.2e} {:.2} s/step", s.loss, s.lr, per_step);
            match &bar {
                Some(bar) => {
                    bar.set_position(s.step + 1);
                    bar.set_message(msg);
                }
                None if !args.quiet => note!("step {}: {msg}", s.step + 1),
                None => {}
            }
        }
        RunEvent::Validation {
            step,
            loss,
            metrics,
        } => {
            let get = |m: &Metrics, k: &str| m.get(k).unwrap_or(f64::NAN);
            let mut line = format!(
                "validation at step {step}: loss {loss:.4}, abs_rel {:.4}, δ<1.25 {:.4}",
                get(metrics, "abs_rel_diff"),
                get(metrics, "threshold_delta_1.25")
            );
            if let Some(b) = &metrics.baseline {
                line += &format!(
                    " (constant {:.2} m: abs_rel {:.4}, δ<1.25 {:.4})",
                    b.metres,
                    get(&b.metrics, "abs_rel_diff"),
                    get(&b.metrics, "threshold_delta_1.25")
                );
            }
            match &bar {
                Some(bar) => bar.println(line),
                None if !args.quiet => note!("{line}"),
                None => {}
            }
        }
        RunEvent::Checkpoint(_) => {}
    };
    let options = RunOptions {
        out_dir: args.out.clone(),
        val_every: args.val_every,
        checkpoint_every: args.checkpoint_every,
        force: args.force,
    };
    let last = run(&mut trainer, &val, &options, &mut on_event, &cancel);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let last = last?;
    if let Some(path) = last {
        note!(
            "wrote {} after {} steps ({:.1} s)",
            path.display(),
            trainer.steps_done(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
