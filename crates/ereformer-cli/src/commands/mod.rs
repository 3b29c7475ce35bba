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
