//! `ereformer infer`: the main job, a recording in and one depth map per time bin out.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use ereformer_core::binning::BinningMode;
use ereformer_core::depth::DepthNormalization;
use ereformer_core::output::{DepthUnits, OutputConfig, OutputFormat};
use ereformer_core::pipeline::{
    self, GroundTruthOptions, InferConfig, Offset, Progress, StreamSpec,
};
use ereformer_core::tensors::{Crop, Representation, TensorOptions};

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
///
/// Several recordings (or `--batch N` windows of one) run together as one batch of the
/// network, each with its own recurrent state and its own output, identical to what it would
/// get alone; `-o` is then a folder holding `<input stem>.mcap` (or `<input stem>/` folders),
/// `<stem>_w000...` for windows.
#[derive(Debug, Args)]
#[command(after_help = crate::FORMATS_HELP, after_long_help = format!("{}\n\n{BATCH_HELP}", crate::FORMATS_HELP))]
pub struct InferArgs {
    /// Event recordings, any supported format (see `ereformer info --help`); several run as
    /// one batch.
    #[arg(required = true, num_args = 1..)]
    pub inputs: Vec<PathBuf>,
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// Output: an .mcap file, or a folder for npy / png16 / preview; with several inputs or
    /// --batch N, a folder holding one output per recording or window.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Split each recording into N contiguous time windows of equal length (whole bins) run
    /// as independent streams in one batch; each window starts with a fresh state, so its
    /// first bins differ from a run through the whole recording (see below).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub batch: usize,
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
    #[arg(long, default_value_t = ereformer_core::depth::CLIP_DISTANCE_M)]
    pub clip_distance: f32,
    /// α of the depth normalisation (the reference's reg_factor).
    #[arg(long, default_value_t = ereformer_core::depth::REG_FACTOR)]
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
    /// Previews (preview folder, or MCAP with --preview): events | depth | ground truth panels
    /// side by side; ground truth from a depth image topic of the recording or --ground-truth.
    #[arg(long)]
    pub side_by_side: bool,
    /// File with the ground-truth depth topic for the side-by-side previews (a
    /// sensor_msgs/Image 32FC1 or 16UC1 topic, as MVSEC's /davis/left/depth_image_raw); once
    /// per input, in the same order [default: the recording itself, when it has one].
    #[arg(long, value_name = "FILE", requires = "side_by_side")]
    pub ground_truth: Vec<PathBuf>,
    /// The ground-truth topic [default: the only depth image topic, else MVSEC's].
    #[arg(long, value_name = "TOPIC", requires = "side_by_side")]
    pub ground_truth_topic: Option<String>,
    /// Largest gap between a bin's stamp and its ground-truth map's, ms; farther, the panel is
    /// black and marked NO GT.
    #[arg(long, value_name = "MS", default_value_t = 10.0)]
    pub ground_truth_tolerance_ms: f64,
    /// Skip damaged chunks (counted and reported) instead of stopping.
    #[arg(long)]
    pub lenient: bool,
    /// Sensor size for files that do not state one (old Prophesee RAW headers, DSEC and MVSEC
    /// HDF5); without it the size is taken from the largest event coordinates. A size the
    /// file states always wins.
    #[arg(long, value_name = "WxH", value_parser = super::simulate::parse_resolution)]
    pub sensor_size: Option<(u32, u32)>,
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

const BATCH_HELP: &str = "\
Batches:
  ereformer infer a.mcap b.mcap c.mcap -w W -o OUTDIR     one stream per recording
  ereformer infer long.mcap --batch 4 -w W -o OUTDIR      four windows of one recording

  The streams of a batch step together through the network, each batch element with its own
  recurrent state (a reset, after a gap in the events, resets only its own element). A
  recording that ends drops out and the others go on at a smaller batch. The tensors of all
  streams must have the same size (use --crop / --resize for different sensors). Window k of
  --batch N gives exactly what `--start S_k --end E_k` gives alone (the JSON summary lists
  each window's start_us / end_us): it starts from a fresh state, so its first bins, until
  the state has built up, differ from the same bins of a run through the whole recording.

  Throughput: on a 2-core CPU batching does not make the network faster: the CPU kernels
  already keep both cores busy for one input. Measured here (ms of network time per bin at
  B = 1 / 2 / 4, best of several runs): tiny preset at 64x96: 21.5 / 20.5 / 19.8; tiny at
  224x224: 125 / 123 / 130; swin-t at 224x224: 800 / 741 / 818, all within the run-to-run
  noise. Three recordings in one call took about 9% less wall time than three calls, the
  weights being loaded once. Batching is meant for GPUs (--device wgpu), where one small
  input leaves most of the device idle; it was not measured there.";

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

/// The outputs of the streams of a batch: `OUTDIR/<stem>[_wNNN][.mcap]`.
fn batch_specs(
    args: &InferArgs,
    config: &InferConfig,
    format: OutputFormat,
) -> anyhow::Result<Vec<StreamSpec>> {
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    if !args.ground_truth.is_empty() && args.ground_truth.len() != args.inputs.len() {
        bail!(
            "--ground-truth given {} times for {} inputs: give it once per input, in the same order",
            args.ground_truth.len(),
            args.inputs.len()
        );
    }
    let single = args.inputs.len() == 1 && args.batch == 1;
    let mut specs = Vec::new();
    for (i, input) in args.inputs.iter().enumerate() {
        let windows = if args.batch > 1 {
            pipeline::split_windows(input, config, args.batch)
                .with_context(|| format!("splitting {} into windows", input.display()))?
                .into_iter()
                .map(|(s, e)| (Some(s), Some(e)))
                .collect()
        } else {
            vec![(config.start, config.end)]
        };
        let stem = input
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| format!("input{i}"));
        for (k, (start, end)) in windows.into_iter().enumerate() {
            let output = if single {
                args.output.clone()
            } else {
                let mut name = stem.clone();
                if args.batch > 1 {
                    name.push_str(&format!("_w{k:03}"));
                }
                if format == OutputFormat::Mcap {
                    name.push_str(".mcap");
                }
                args.output.join(name)
            };
            specs.push(StreamSpec {
                input: input.clone(),
                output,
                start,
                end,
                ground_truth: args.ground_truth.get(i).cloned(),
            });
        }
    }
    Ok(specs)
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
    if !(args.ground_truth_tolerance_ms >= 0.0) {
        bail!("--ground-truth-tolerance-ms must be non-negative");
    }
    let mut output = OutputConfig::new(&args.output, format);
    output.units = units;
    output.force = args.force;
    output.preview = args.preview;
    output.side_by_side = args.side_by_side;
    let mut config = InferConfig::new(output);
    config.topic = args.topic.clone();
    config.lenient = args.lenient;
    config.sensor_size = args.sensor_size;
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
    config.ground_truth = GroundTruthOptions {
        file: None,
        topic: args.ground_truth_topic.clone(),
        tolerance_ns: (args.ground_truth_tolerance_ms * 1e6).round() as u64,
    };
    let specs = batch_specs(&args, &config, format)?;
    let batched = specs.len() > 1;

    let mut engine = args.weights.load_engine()?;
    if args.verbose {
        note!(
            "network: {:?} on {}",
            engine.config(),
            args.weights.device.name()
        );
        for s in &specs {
            note!(
                "stream: {} [{:?}, {:?}) µs → {}",
                s.input.display(),
                s.start.map(|o| o.us),
                s.end.map(|o| o.us),
                s.output.display()
            );
        }
    }

    // Several streams write into a folder; it is removed again if the job fails while empty.
    let created_dir = if batched && !args.output.exists() {
        std::fs::create_dir_all(&args.output)
            .with_context(|| format!("creating {}", args.output.display()))?;
        true
    } else {
        if batched && !args.output.is_dir() {
            bail!(
                "{} is not a folder: several streams write one output each into a folder",
                args.output.display()
            );
        }
        false
    };

    // Ctrl-C stops after the current bin; the output is then finished with the bins so far.
    let cancel = super::cancel_on_ctrl_c();
    let bar = super::progress_bar(args.quiet, 0, "{wide_bar} {msg}");
    let started = Instant::now();
    let mut on_progress = |p: &Progress| {
        if let Some(bar) = &bar {
            if let Some(span) = p.span_us {
                bar.set_length(span.max(1) as u64);
            }
            bar.set_position(p.elapsed_us.max(0) as u64);
            let secs = started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!(
                "{}{} bins, {:.1} bins/s, {:.0} kev/s, {:.0} ms/step",
                if batched {
                    format!("batch {}: ", p.batch)
                } else {
                    String::new()
                },
                p.bins,
                p.bins as f64 / secs,
                p.events as f64 / secs / 1e3,
                p.last_step_ms
            ));
        }
    };
    let result = pipeline::run_batch(&specs, &mut engine, &config, &mut on_progress, &cancel);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            if created_dir {
                let _ = std::fs::remove_dir(&args.output);
            }
            let what = specs
                .iter()
                .map(|s| s.input.display().to_string())
                .collect::<Vec<_>>();
            let what = if batched && args.inputs.len() == 1 {
                format!("{} --batch {}", what[0], args.batch)
            } else {
                args.inputs
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            return Err(anyhow::Error::new(e).context(format!("ereformer infer {what}")));
        }
    };
    if args.json {
        if batched {
            outln!("{}", serde_json::to_string_pretty(&summary)?)?;
        } else {
            outln!("{}", serde_json::to_string_pretty(&summary.streams[0])?)?;
        }
    }
    if !args.quiet {
        for s in &summary.streams {
            for w in &s.warnings {
                note!("warning: {}: {w}", s.input.display());
            }
            note!(
                "{}{} bins → {} | {} events, {} dropped outside the sensor, {} outside the window, {} resets | step {:.1} ms mean, {:.1} ms p95 | {:.1} s",
                if !s.complete {
                    "INCOMPLETE: "
                } else if s.interrupted {
                    "interrupted: "
                } else {
                    ""
                },
                s.bins,
                s.output.display(),
                s.events,
                s.dropped_out_of_sensor,
                s.dropped_other,
                s.resets,
                s.step_ms_mean,
                s.step_ms_p95,
                s.wall_s
            );
            if let Some(gt) = &s.ground_truth {
                note!(
                    "  ground truth: {} on {}: {} of {} bins paired ({} maps)",
                    gt.topic,
                    gt.file.display(),
                    gt.paired,
                    s.bins,
                    gt.maps
                );
            }
        }
        if batched {
            note!(
                "batch of {}: {} steps, {} bins | {:.1} ms per step, {:.1} bins/s network, {:.1} bins/s overall",
                summary.batch,
                summary.steps,
                summary.bins,
                summary.step_ms_mean,
                summary.network_bins_per_s,
                summary.bins_per_s
            );
        }
    }
    let failed: Vec<_> = summary.streams.iter().filter(|s| !s.complete).collect();
    if let Some(first) = failed.first() {
        for s in &failed[1..] {
            note!(
                "error: ereformer infer {}: {}",
                s.input.display(),
                pipeline::PipelineError::Incomplete(Box::new((*s).clone()))
            );
        }
        if failed.len() < summary.streams.len() {
            note!(
                "{} of {} streams completed",
                summary.streams.len() - failed.len(),
                summary.streams.len()
            );
        }
        return Err(
            anyhow::Error::new(pipeline::PipelineError::Incomplete(Box::new(
                (*first).clone(),
            )))
            .context(format!("ereformer infer {}", first.input.display())),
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
