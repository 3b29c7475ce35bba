//! `ereformer infer`: the main job, a recording in and one depth map per time bin out.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use ereformer_core::binning::BinningMode;
use ereformer_core::depth::DepthNormalization;
use ereformer_core::output::{DepthUnits, OutputConfig, OutputFormat};
use ereformer_core::pipeline::{self, InferConfig, Offset, Progress};
use ereformer_core::tensors::{Crop, Representation, TensorOptions};
use indicatif::{ProgressBar, ProgressStyle};

use super::WeightsArgs;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// One MCAP file (ROS 2): sensor_msgs/msg/Image depth, zstd chunks, indexed.
    Mcap,
    /// A folder of NNNNNNNNNN.npy float32 maps and timestamps.txt.
    Npy,
    /// A folder of 16-bit PNG in millimetres and timestamps.txt.
    Png16,
    /// A folder of colour-mapped PNG previews and timestamps.txt.
    Preview,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum UnitsArg {
    /// float32 metres (MCAP 32FC1, npy).
    Metres,
    /// uint16 millimetres, 0 = no depth (MCAP 16UC1, png16).
    Mm,
    /// The network's normalised log depth (npy only).
    Normalized,
}

/// Estimate depth from an event recording, one map per time bin, the recurrent state carried.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Event recording (MCAP; ROS 1 or ROS 2 event messages).
    pub input: PathBuf,
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// Output: an .mcap file, or a folder for npy / png16 / preview.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Output format [default: mcap for a path ending in .mcap, else npy].
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Units of the stored depth [default: metres; mm for png16].
    #[arg(long, value_enum)]
    pub units: Option<UnitsArg>,
    /// Event topic (needed when the file has several).
    #[arg(long)]
    pub topic: Option<String>,
    /// Bin length in milliseconds (the paper's Δt is 50 ms).
    #[arg(long, default_value_t = 50.0, conflicts_with = "bin_events")]
    pub bin_ms: f64,
    /// Bins of a fixed number of events instead of a fixed duration.
    #[arg(long)]
    pub bin_events: Option<usize>,
    /// Network input: frame (the reference's), histogram, voxel[:B], time_surface. Its channel
    /// count must match the weights' in_chans.
    #[arg(long, default_value = "frame")]
    pub representation: Representation,
    /// Frame input: positive events red instead of blue.
    #[arg(long)]
    pub swap_colors: bool,
    /// Crop after building: ROW0..ROW1,COL0..COL1 (half-open), or `mvsec` (33..257,121..345).
    #[arg(long, value_parser = parse_crop)]
    pub crop: Option<Crop>,
    /// Resize after the crop: HEIGHTxWIDTH (nearest neighbour).
    #[arg(long, value_parser = parse_size)]
    pub resize: Option<(usize, usize)>,
    /// D_max of the depth normalisation, metres.
    #[arg(long, default_value_t = 80.0)]
    pub clip_distance: f32,
    /// α of the depth normalisation (the reference's reg_factor).
    #[arg(long, default_value_t = 3.70378)]
    pub reg_factor: f32,
    /// Start, from the first event: seconds, or with a unit (`1.5s`, `200ms`, `1500000us`).
    #[arg(long, value_parser = parse_offset)]
    pub start: Option<Offset>,
    /// End, from the first event (same forms as --start).
    #[arg(long, value_parser = parse_offset)]
    pub end: Option<Offset>,
    /// A gap without events longer than this resets the recurrent state (ms).
    #[arg(long, default_value_t = 1000.0)]
    pub reset_gap_ms: f64,
    /// Stop after this many bins.
    #[arg(long)]
    pub max_bins: Option<u64>,
    /// MCAP: also write a colour-mapped rgb8 preview topic.
    #[arg(long)]
    pub preview: bool,
    /// Preview folder: events | depth panels side by side.
    #[arg(long)]
    pub side_by_side: bool,
    /// Skip damaged chunks (counted and reported) instead of stopping.
    #[arg(long)]
    pub lenient: bool,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress bar and no summary.
    #[arg(short, long)]
    pub quiet: bool,
    /// More detail (warnings, settings).
    #[arg(short, long)]
    pub verbose: bool,
}

fn parse_range(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("`{s}` is not START..END"))?;
    let a: usize = a
        .trim()
        .parse()
        .map_err(|_| format!("`{a}` is not a number"))?;
    let b: usize = b
        .trim()
        .parse()
        .map_err(|_| format!("`{b}` is not a number"))?;
    if b <= a {
        return Err(format!("`{s}` is empty"));
    }
    Ok((a, b))
}

pub fn parse_crop(s: &str) -> Result<Crop, String> {
    if s.eq_ignore_ascii_case("mvsec") {
        return Ok(Crop::MVSEC);
    }
    let (rows, cols) = s
        .split_once(',')
        .ok_or_else(|| format!("crop `{s}`: expected ROW0..ROW1,COL0..COL1 or mvsec"))?;
    let (r0, r1) = parse_range(rows)?;
    let (c0, c1) = parse_range(cols)?;
    Ok(Crop {
        row0: r0,
        col0: c0,
        height: r1 - r0,
        width: c1 - c0,
    })
}

pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("size `{s}`: expected HEIGHTxWIDTH"))?;
    let h: usize = h.parse().map_err(|_| format!("`{h}` is not a number"))?;
    let w: usize = w.parse().map_err(|_| format!("`{w}` is not a number"))?;
    if h == 0 || w == 0 {
        return Err(format!("size `{s}` is empty"));
    }
    Ok((h, w))
}

pub fn parse_offset(s: &str) -> Result<Offset, String> {
    let s = s.trim();
    let (number, scale) = if let Some(v) = s.strip_suffix("us") {
        (v, 1.0)
    } else if let Some(v) = s.strip_suffix("µs") {
        (v, 1.0)
    } else if let Some(v) = s.strip_suffix("ms") {
        (v, 1e3)
    } else if let Some(v) = s.strip_suffix('s') {
        (v, 1e6)
    } else {
        (s, 1e6)
    };
    let value: f64 = number
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a time (e.g. 1.5, 1.5s, 200ms, 1500000us)"))?;
    if !value.is_finite() || value < 0.0 {
        return Err(format!("`{s}` must be a non-negative time"));
    }
    Ok(Offset {
        us: (value * scale).round() as i64,
    })
}

pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let format = match args.format {
        Some(FormatArg::Mcap) => OutputFormat::Mcap,
        Some(FormatArg::Npy) => OutputFormat::Npy,
        Some(FormatArg::Png16) => OutputFormat::Png16,
        Some(FormatArg::Preview) => OutputFormat::Preview,
        None if args
            .output
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("mcap")) =>
        {
            OutputFormat::Mcap
        }
        None => OutputFormat::Npy,
    };
    let units = args.units.map(|u| match u {
        UnitsArg::Metres => DepthUnits::Metres,
        UnitsArg::Mm => DepthUnits::Millimetres,
        UnitsArg::Normalized => DepthUnits::Normalized,
    });
    if units == Some(DepthUnits::Normalized) && format != OutputFormat::Npy {
        bail!("--units normalized is only for --format npy");
    }
    if !(args.bin_ms > 0.0) {
        bail!("--bin-ms must be positive");
    }
    let mut output = OutputConfig::new(&args.output, format);
    output.units = units;
    output.force = args.force;
    output.preview = args.preview;
    output.side_by_side = args.side_by_side;
    let mut config = InferConfig::new(output);
    config.topic = args.topic.clone();
    config.lenient = args.lenient;
    config.binning = match args.bin_events {
        Some(0) => bail!("--bin-events must be at least 1"),
        Some(n) => BinningMode::Count { n },
        None => BinningMode::Duration {
            us: (args.bin_ms * 1e3).round() as i64,
        },
    };
    config.start = args.start;
    config.end = args.end;
    config.reset_gap_us = Some((args.reset_gap_ms * 1e3).round() as i64);
    config.representation = args.representation;
    config.tensor = TensorOptions {
        crop: args.crop,
        resize: args.resize,
        swap_colors: args.swap_colors,
        ..TensorOptions::default()
    };
    config.normalization = DepthNormalization {
        clip_distance: args.clip_distance,
        reg_factor: args.reg_factor,
        ..DepthNormalization::default()
    };
    config.max_bins = args.max_bins;

    let mut engine = args.weights.load_engine()?;
    if args.verbose {
        eprintln!(
            "network: {:?} on {}",
            engine.config(),
            args.weights.device.name()
        );
    }

    // Ctrl-C stops after the current bin; the output is then finished with the bins so far.
    let cancel = Arc::new(AtomicBool::new(false));
    {
        let cancel = cancel.clone();
        let _ = ctrlc::set_handler(move || cancel.store(true, Ordering::Relaxed));
    }
    let bin_us = match config.binning {
        BinningMode::Duration { us } => Some(us),
        _ => None,
    };
    let bar = (!args.quiet && std::io::stderr().is_terminal()).then(|| {
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {msg} ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.enable_steady_tick(Duration::from_millis(200));
        bar
    });
    let started = Instant::now();
    let mut on_progress = |p: &Progress| {
        if let Some(bar) = &bar {
            if let Some(span) = p.span_us {
                bar.set_length(span.max(1) as u64);
            }
            bar.set_position(p.elapsed_us.max(0) as u64);
            let secs = started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!(
                "{} bins, {:.1} bins/s, {:.0} kev/s, {:.0} ms/step",
                p.bins,
                p.bins as f64 / secs,
                p.events as f64 / secs / 1e3,
                p.last_step_ms
            ));
        }
        let _ = bin_us;
    };
    let result = pipeline::run(&args.input, &mut engine, &config, &mut on_progress, &cancel);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let summary = result.with_context(|| format!("ereformer infer {}", args.input.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    if !args.quiet {
        for w in &summary.warnings {
            eprintln!("warning: {w}");
        }
        eprintln!(
            "{}{} bins → {} | {} events, {} dropped outside the sensor, {} outside the window, {} resets | step {:.1} ms mean, {:.1} ms p95 | {:.1} s",
            if summary.interrupted { "interrupted: " } else { "" },
            summary.bins,
            summary.output.display(),
            summary.events,
            summary.dropped_out_of_sensor,
            summary.dropped_other,
            summary.resets,
            summary.step_ms_mean,
            summary.step_ms_p95,
            summary.wall_s
        );
    }
    if summary.interrupted {
        std::process::exit(130);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_take_seconds_or_units() {
        assert_eq!(parse_offset("1.5").unwrap().us, 1_500_000);
        assert_eq!(parse_offset("1.5s").unwrap().us, 1_500_000);
        assert_eq!(parse_offset("200ms").unwrap().us, 200_000);
        assert_eq!(parse_offset("1500000us").unwrap().us, 1_500_000);
        assert!(parse_offset("-1").is_err());
        assert!(parse_offset("soon").is_err());
    }

    #[test]
    fn crops_and_sizes_parse() {
        assert_eq!(parse_crop("mvsec").unwrap(), Crop::MVSEC);
        let c = parse_crop("33..257,121..345").unwrap();
        assert_eq!((c.row0, c.col0, c.height, c.width), (33, 121, 224, 224));
        assert!(parse_crop("10..5,0..3").is_err());
        assert!(parse_crop("0..3").is_err());
        assert_eq!(parse_size("224x320").unwrap(), (224, 320));
        assert!(parse_size("0x3").is_err());
    }
}
