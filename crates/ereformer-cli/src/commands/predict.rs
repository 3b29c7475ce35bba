//! `ereformer predict`: the network over a stack of pre-computed event tensors in a `.npy`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use ereformer_core::depth::DepthNormalization;
use ndarray::{ArrayD, Axis, IxDyn};

use super::WeightsArgs;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PredictUnits {
    /// The network's output: normalised log depth in (0, 1).
    Normalized,
    /// Metric depth, `D_max · exp(α · (y − 1))`.
    Metres,
}

/// Run the network over `[T, C, H, W]` or `[T, B, C, H, W]` float32 tensors, the recurrent
/// state carried over T, and write `[T, 1, H, W]` (or `[T, B, 1, H, W]`).
#[derive(Debug, Args)]
pub struct PredictArgs {
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// Input `.npy`, float32 `[T, C, H, W]` or `[T, B, C, H, W]`.
    #[arg(short, long)]
    pub input: PathBuf,
    /// Output `.npy`.
    #[arg(short, long)]
    pub output: PathBuf,
    #[arg(long, value_enum, default_value_t = PredictUnits::Normalized)]
    pub units: PredictUnits,
    /// D_max of the depth normalisation, metres.
    #[arg(long, default_value_t = ereformer_core::depth::CLIP_DISTANCE_M)]
    pub clip_distance: f32,
    /// α of the depth normalisation (the reference's `reg_factor`).
    #[arg(long, default_value_t = ereformer_core::depth::REG_FACTOR)]
    pub reg_factor: f32,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: PredictArgs) -> anyhow::Result<()> {
    let input: ArrayD<f32> = ndarray_npy::read_npy(&args.input).with_context(|| {
        format!(
            "reading {} (a float32 .npy of shape [T, C, H, W] or [T, B, C, H, W])",
            args.input.display()
        )
    })?;
    let shape = input.shape().to_vec();
    let batched = match shape.len() {
        4 => false,
        5 => true,
        n => bail!(
            "{}: shape {shape:?} has {n} dimensions; expected [T, C, H, W] or [T, B, C, H, W]",
            args.input.display()
        ),
    };
    let mut engine = args.weights.load_engine()?;
    let channels = if batched { shape[2] } else { shape[1] };
    if channels != engine.config().in_chans {
        bail!(
            "{}: {channels} channels per tensor but the network takes {} (in_chans of {})",
            args.input.display(),
            engine.config().in_chans,
            args.weights.weights.display()
        );
    }
    let norm = DepthNormalization {
        clip_distance: args.clip_distance,
        reg_factor: args.reg_factor,
        ..DepthNormalization::default()
    };
    let mut outputs = Vec::with_capacity(shape[0]);
    for (t, step) in input.axis_iter(Axis(0)).enumerate() {
        let step = if batched {
            step.to_owned()
        } else {
            step.insert_axis(Axis(0)).to_owned()
        };
        let step = step
            .into_dimensionality::<ndarray::Ix4>()
            .context("step tensor")?;
        let mut depth = engine
            .step_array(step.view())
            .with_context(|| format!("step {t}"))?;
        if args.units == PredictUnits::Metres {
            depth.mapv_inplace(|y| norm.to_metres(y));
        }
        outputs.push(if batched {
            depth.into_dyn()
        } else {
            depth.index_axis_move(Axis(0), 0).into_dyn()
        });
    }
    let views: Vec<_> = outputs.iter().map(|o| o.view()).collect();
    let stacked = ndarray::stack(Axis(0), &views).unwrap_or_else(|_| ArrayD::zeros(IxDyn(&[0])));
    let mut bytes = Vec::new();
    ndarray_npy::WriteNpyExt::write_npy(&stacked, &mut bytes).context("encoding the output")?;
    ereformer_core::atomic::write_file(&args.output, &bytes, args.force)?;
    note!("wrote {} {:?}", args.output.display(), stacked.shape());
    Ok(())
}
