//! `ereformer init`: weights for a preset, drawn the way the reference initialises a model.
//! They are untrained: the output is depth-shaped noise until a trained checkpoint is loaded.

use std::path::PathBuf;

use burn::tensor::Device;
use clap::Args;
use ereformer_core::model::{Ereformer, Preset};
use ereformer_core::weights::{save_safetensors, StorageDtype};

use super::convert::DtypeArg;
use super::ShapeArgs;

/// Write untrained (randomly initialised, seeded) weights for a preset as safetensors.
#[derive(Debug, Args)]
pub struct InitArgs {
    /// Configuration preset: swin-t (the paper's), swin-s (the reference config) or tiny.
    #[arg(long, default_value = "swin-t")]
    pub preset: Preset,
    #[command(flatten)]
    pub shape: ShapeArgs,
    /// Input channels (3 for the reference `frame` input, 5 for `voxel:5`, ...).
    #[arg(long, default_value_t = 3)]
    pub in_chans: usize,
    /// Random seed; the same seed gives the same weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub dtype: DtypeArg,
    /// safetensors file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: InitArgs) -> anyhow::Result<()> {
    let config = args
        .shape
        .apply(args.preset.config().with_in_chans(args.in_chans))?;
    let (_, checkpoint) = Ereformer::initialize(&config, args.seed, &Device::flex())?;
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    save_safetensors(&checkpoint, None, &args.output, dtype, args.force)?;
    note!(
        "wrote {} ({}: embed {}, depths {:?}, heads {:?}, window {}; seed {}, {:.2} M parameters; untrained)",
        args.output.display(),
        args.preset.name(),
        config.embed_dim,
        config.depths,
        config.num_heads,
        config.window_size,
        args.seed,
        checkpoint.parameter_count() as f64 / 1e6
    );
    Ok(())
}
