//! `ereformer eval`: the reference's depth metrics (`docs/evaluation.md`) for a prediction against
//! ground truth, given as two `.npy` folders (paired by name, else by sorted order) or as two MCAP
//! files with depth `sensor_msgs/Image` topics (paired by the nearest header stamp).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use ereformer_core::eval::inputs::{
    evaluate_mcaps, evaluate_npy_folders, mean_normalized_depth, McapPairing,
};
use ereformer_core::eval::{EmptyMask, EvalConfig, Units};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum UnitsArg {
    /// Normalised log depth in [0, 1], as the reference's test.py saves it.
    Normalized,
    /// Metres.
    Metres,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Predictions: a folder of .npy maps, or a recording with a depth topic (what `infer`
    /// writes as MCAP).
    #[arg(long)]
    pred: PathBuf,
    /// Ground truth: a folder of .npy maps, or a recording with depth: an MCAP, ROS 1 bag or
    /// rosbag2 recording with a depth image topic (e.g. MVSEC's
    /// /davis/left/depth_image_raw), or MVSEC's NAME_gt.hdf5 (NAME_data.hdf5 finds it).
    #[arg(long)]
    target: PathBuf,
    /// Units of .npy maps (MCAP depth is always metres).
    #[arg(long, value_enum, default_value = "normalized")]
    units: UnitsArg,
    /// Print the metrics as one JSON object.
    #[arg(long)]
    json: bool,
    /// Clip distance D in metres.
    #[arg(long, default_value_t = ereformer_core::depth::CLIP_DISTANCE_M)]
    clip_distance: f32,
    /// Normalisation factor alpha of the log depth.
    #[arg(long, default_value_t = ereformer_core::depth::REG_FACTOR)]
    reg_factor: f32,
    /// Crop each target first, ROW0..ROW1,COL0..COL1 (half-open) or `mvsec`: for predictions
    /// made with `infer --crop`.
    #[arg(long, value_parser = super::infer::parse_crop)]
    target_crop: Option<ereformer_core::tensors::Crop>,
    /// Keep only the first rows of each map (the reference's --crop_ymax).
    #[arg(long)]
    crop_ymax: Option<usize>,
    /// Leave a frame out of a group's average when the group's mask is empty (the reference
    /// makes that group NaN instead).
    #[arg(long)]
    skip_empty: bool,
    /// MCAP: largest stamp difference, in ms, for a prediction to pair with a target.
    #[arg(long, default_value_t = 10.0)]
    tolerance_ms: f64,
    /// Also score the best constant: the mean normalised log depth of these recordings' depth
    /// topics (e.g. the training set), predicted at every pixel of the same frames.
    #[arg(long, value_name = "MCAP", num_args = 1.., conflicts_with = "baseline")]
    baseline_from: Vec<PathBuf>,
    /// Also score this constant normalised log depth at every pixel of the same frames.
    #[arg(long, value_name = "NORMALISED")]
    baseline: Option<f32>,
    /// MCAP: prediction depth topic (default: the only depth image topic).
    #[arg(long)]
    pred_topic: Option<String>,
    /// MCAP: ground-truth depth topic (default: the only depth image topic, else
    /// /davis/left/depth_image_raw).
    #[arg(long)]
    target_topic: Option<String>,
}

/// A recording with depth (MCAP, ROS 1 bag, rosbag2 folder, MVSEC HDF5) rather than a folder
/// of `.npy` maps: told by content, as every command tells formats.
fn is_recording(path: &Path) -> bool {
    ereformer_core::events::detect_format(path).is_ok()
        || (path.is_file()
            && path
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("mcap")))
}

pub fn run(args: EvalArgs) -> Result<()> {
    let mut config = EvalConfig {
        clip_distance: args.clip_distance,
        reg_factor: args.reg_factor,
        units: match args.units {
            UnitsArg::Normalized => Units::Normalized,
            UnitsArg::Metres => Units::Metres,
        },
        crop_ymax: args.crop_ymax,
        empty_mask: if args.skip_empty {
            EmptyMask::Skip
        } else {
            EmptyMask::Nan
        },
        constant_baseline: None,
        target_crop: args.target_crop,
    };
    if let Some(c) = args.baseline {
        if !(0.0..=1.0).contains(&c) {
            bail!("--baseline is normalised log depth in [0, 1], got {c}");
        }
        config.constant_baseline = Some(c);
    }
    if !args.baseline_from.is_empty() {
        let mean = mean_normalized_depth(
            &args.baseline_from,
            args.target_topic.as_deref(),
            &config.normalization(),
        )
        .context("averaging the --baseline-from depth")?;
        if !args.json {
            outln!(
                "baseline: mean normalised log depth {:.6} ({:.3} m) over {} pixels of {} maps",
                mean.normalized,
                config.normalization().to_metres(mean.normalized),
                mean.pixels,
                mean.maps
            )?;
        }
        config.constant_baseline = Some(mean.normalized);
    }
    for (flag, path) in [("--pred", &args.pred), ("--target", &args.target)] {
        if !path.exists() {
            bail!("{flag} {}: no such file or folder", path.display());
        }
    }
    let metrics = match (is_recording(&args.pred), is_recording(&args.target)) {
        (true, true) => {
            if !(args.tolerance_ms >= 0.0 && args.tolerance_ms.is_finite()) {
                bail!(
                    "--tolerance-ms must be a non-negative number, got {}",
                    args.tolerance_ms
                );
            }
            let pairing = McapPairing {
                pred_topic: args.pred_topic.clone(),
                target_topic: args.target_topic.clone(),
                tolerance_ns: (args.tolerance_ms * 1e6).round() as u64,
            };
            let out =
                evaluate_mcaps(&args.pred, &args.target, &pairing, config).with_context(|| {
                    format!(
                        "evaluating {} against {}",
                        args.pred.display(),
                        args.target.display()
                    )
                })?;
            for (truncated, path) in [
                (out.pred_truncated, &args.pred),
                (out.target_truncated, &args.target),
            ] {
                if truncated {
                    note!(
                        "warning: {} is cut off; evaluated the messages before the cut",
                        path.display()
                    );
                }
            }
            if !args.json {
                outln!(
                    "paired {} of {} predictions ({}) with {} targets ({}) within {} ms",
                    out.paired,
                    out.pred_count,
                    out.pred_topic,
                    out.target_count,
                    out.target_topic,
                    args.tolerance_ms
                )?;
            }
            out.metrics
        }
        (false, false) if args.pred.is_dir() && args.target.is_dir() => {
            evaluate_npy_folders(&args.pred, &args.target, config).with_context(|| {
                format!(
                    "evaluating {} against {}",
                    args.pred.display(),
                    args.target.display()
                )
            })?
        }
        _ => bail!(
            "--pred {} and --target {} must both be folders of .npy maps or both be recordings with \
             depth (MCAP, ROS 1 bag, rosbag2 folder, MVSEC _gt.hdf5)",
            args.pred.display(),
            args.target.display()
        ),
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&metrics)?)?;
    } else {
        out!("{metrics}")?;
    }
    Ok(())
}
