//! One module per subcommand; shared argument types live here.

pub mod bench;
pub mod convert;
pub mod eval;
pub mod infer;
pub mod info;
pub mod init;
pub mod predict;
pub mod simulate;
pub mod train;

use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::tensor::Device;
use clap::{Args, ValueEnum};
use ereformer_core::engine::{Engine, LoadOptions};
use ereformer_core::model::EreformerConfig;

/// The compute backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DeviceArg {
    /// burn's CPU backend (`flex`).
    Cpu,
    /// burn's wgpu backend (Vulkan/Metal/DX12; needs a build with `--features wgpu`).
    Wgpu,
}

impl DeviceArg {
    pub fn device(self) -> anyhow::Result<Device> {
        match self {
            DeviceArg::Cpu => Ok(Device::flex()),
            #[cfg(feature = "wgpu")]
            DeviceArg::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            DeviceArg::Wgpu => anyhow::bail!(
                "this ereformer was built without wgpu support (rebuild with `--features wgpu`)"
            ),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DeviceArg::Cpu => "cpu",
            DeviceArg::Wgpu => "wgpu",
        }
    }
}

/// Where the network comes from: a checkpoint and, optionally, its configuration.
#[derive(Debug, Args)]
pub struct WeightsArgs {
    /// Checkpoint: the reference trainer's `.pth.tar`, or safetensors with the same keys.
    #[arg(short, long, value_name = "FILE")]
    pub weights: PathBuf,
    /// JSON configuration used when the checkpoint carries none (the whole trainer config or
    /// its `model` section).
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Backend to run on.
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
}

impl WeightsArgs {
    pub fn load_engine(&self) -> anyhow::Result<Engine> {
        let device = self.device.device()?;
        let options = LoadOptions {
            config_file: self.config.as_deref().map(read_json).transpose()?,
            overrides: None,
        };
        Engine::load(&self.weights, &options, &device)
            .with_context(|| format!("loading weights {}", self.weights.display()))
    }
}

/// Changes to a preset's shape, for networks other than the three named ones (e.g. a small
/// model to train on a laptop).
#[derive(Debug, Args)]
pub struct ShapeArgs {
    /// Width of the first stage (the stage widths are C, 2C, 4C, 8C).
    #[arg(long, value_name = "C")]
    pub embed_dim: Option<usize>,
    /// Swin blocks per encoder stage, four values.
    #[arg(long, value_delimiter = ',', value_name = "D1,D2,D3,D4")]
    pub depths: Option<Vec<usize>>,
    /// Attention heads per scale, four values; each must divide that scale's width.
    #[arg(long, value_delimiter = ',', value_name = "H1,H2,H3,H4")]
    pub num_heads: Option<Vec<usize>>,
    /// Attention window side, patches.
    #[arg(long, value_name = "N")]
    pub window_size: Option<usize>,
}

impl ShapeArgs {
    pub fn is_empty(&self) -> bool {
        self.embed_dim.is_none()
            && self.depths.is_none()
            && self.num_heads.is_none()
            && self.window_size.is_none()
    }

    /// `config` with these changes, checked.
    pub fn apply(&self, mut config: EreformerConfig) -> anyhow::Result<EreformerConfig> {
        let four = |name: &str, v: &[usize]| -> anyhow::Result<[usize; 4]> {
            v.try_into().map_err(|_| {
                anyhow::anyhow!(
                    "--{name} takes four comma-separated values, got {}",
                    v.len()
                )
            })
        };
        if let Some(c) = self.embed_dim {
            config.embed_dim = c;
        }
        if let Some(d) = &self.depths {
            config.depths = four("depths", d)?;
        }
        if let Some(h) = &self.num_heads {
            config.num_heads = four("num-heads", h)?;
        }
        if let Some(w) = self.window_size {
            config.window_size = w;
        }
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid network shape: {e}"))?;
        Ok(config)
    }
}

pub fn read_json(path: &Path) -> anyhow::Result<serde_json::Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

/// A flag that Ctrl-C sets: the long-running commands stop after the current unit of work and
/// still finish their output.
pub fn cancel_on_ctrl_c() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    use std::sync::atomic::{AtomicBool, Ordering};
    let cancel = std::sync::Arc::new(AtomicBool::new(false));
    let flag = cancel.clone();
    let _ = ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed));
    cancel
}

/// A progress bar on a terminal (none when quiet or when stderr is not a terminal), `len` units
/// long, with `template` between the elapsed time and the ETA.
pub fn progress_bar(quiet: bool, len: u64, template: &str) -> Option<indicatif::ProgressBar> {
    use std::io::IsTerminal;
    (!quiet && std::io::stderr().is_terminal()).then(|| {
        let bar = indicatif::ProgressBar::new(len);
        bar.set_style(
            indicatif::ProgressStyle::with_template(&format!(
                "{{spinner}} [{{elapsed_precise}}] {template} ETA {{eta}}"
            ))
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        bar
    })
}
