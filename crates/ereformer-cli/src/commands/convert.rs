//! `ereformer convert`: any loadable checkpoint to safetensors, config in the metadata.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use ereformer_core::model::EreformerConfig;
use ereformer_core::weights::{save_safetensors, Checkpoint, StorageDtype};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
}

/// Save a checkpoint (`.pth.tar` or safetensors) as safetensors, with its configuration.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Checkpoint to read.
    pub input: PathBuf,
    /// safetensors file to write.
    pub output: PathBuf,
    /// JSON configuration to store when the checkpoint has none.
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Storage type of the floating-point tensors.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub dtype: DtypeArg,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: ConvertArgs) -> anyhow::Result<()> {
    let checkpoint = Checkpoint::open(&args.input)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let config_file = args.config.as_deref().map(super::read_json).transpose()?;
    // Resolving checks the configuration against the weights before anything is written.
    let config = EreformerConfig::resolve(&checkpoint, config_file.as_ref(), None)?;
    let metadata = match (&checkpoint.full_config, checkpoint.model_config.is_some()) {
        (Some(full), true) => full.clone(),
        _ => serde_json::json!({ "model": config.to_reference_json() }),
    };
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    save_safetensors(
        &checkpoint,
        Some(&metadata),
        &args.output,
        dtype,
        args.force,
    )?;
    note!(
        "wrote {} ({} tensors, {:.2} M parameters, {config:?})",
        args.output.display(),
        checkpoint.len(),
        checkpoint.parameter_count() as f64 / 1e6
    );
    Ok(())
}
