//! `ereformer simulate`: labelled event data (events, depth, poses) from procedural scenes,
//! as MCAP files in MVSEC's layout.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use ereformer_core::sim::{self, RosProfile, SceneKind, SimConfig, SimProgress, SimSummary};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ProfileArg {
    /// ROS 1 messages, like MVSEC's bags converted to MCAP.
    Ros1,
    /// ROS 2 CDR messages.
    Ros2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SceneArg {
    /// Outdoors: buildings, boxes and spheres along a street, driven through at 3 m/s.
    Street,
    /// Indoors: furnished office rooms, walked through at 0.8 m/s.
    Room,
    /// A room for odd seeds, a street for even ones (a set alternates).
    Mixed,
}

/// Simulate an event camera moving through a procedural street or office: events,
/// ground-truth depth and poses, one MCAP file per sequence.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Output: an .mcap file, or with --sequences a folder of seq_NNNN.mcap files.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Make this many sequences into the folder OUTPUT (seeds SEED, SEED+1, ...).
    #[arg(long)]
    pub sequences: Option<usize>,
    /// The world: a street, an office room, or by the seed's parity (odd: room).
    #[arg(long, value_enum, default_value_t = SceneArg::Street)]
    pub scene: SceneArg,
    /// Seed of the world, the path, the pixels and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Length of each sequence, simulated seconds.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Sensor size WIDTHxHEIGHT (the field of view stays DAVIS346's).
    #[arg(long, default_value = "346x260", value_parser = parse_resolution)]
    pub resolution: (u32, u32),
    /// Horizontal field of view, degrees.
    #[arg(long, default_value_t = 74.8)]
    pub fov: f64,
    /// Ground-truth depth (and pose) rate, Hz.
    #[arg(long, default_value_t = 20.0)]
    pub depth_hz: f64,
    /// Mean contrast threshold C+ = C- (log intensity).
    #[arg(long, default_value_t = 0.2)]
    pub threshold: f64,
    /// Pixel-to-pixel standard deviation of the thresholds.
    #[arg(long, default_value_t = 0.03)]
    pub threshold_sigma: f64,
    /// Refractory period, µs.
    #[arg(long, default_value_t = 100)]
    pub refractory_us: u32,
    /// Background activity per pixel, Hz.
    #[arg(long, default_value_t = 0.0)]
    pub noise_hz: f64,
    /// Number of hot pixels.
    #[arg(long, default_value_t = 0)]
    pub hot_pixels: u32,
    /// Firing rate of the hot pixels, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub hot_pixel_hz: f64,
    /// Mean forward speed of the camera, m/s [default: 3 in a street, 0.8 in a room].
    #[arg(long)]
    pub speed: Option<f64>,
    /// Scale of the camera's yaw, pitch and roll (0: translation only).
    #[arg(long, default_value_t = 1.0)]
    pub rotation: f64,
    /// Render at this fixed rate (Hz) instead of adapting it to the motion.
    #[arg(long)]
    pub render_hz: Option<f64>,
    /// Adaptive rendering: the largest image motion between frames, pixels.
    #[arg(long, default_value_t = 1.0)]
    pub max_pixel_shift: f64,
    /// Events per message: one message per this many µs.
    #[arg(long, default_value_t = 1000)]
    pub packet_us: u32,
    /// Message serialisation.
    #[arg(long, value_enum, default_value_t = ProfileArg::Ros1)]
    pub profile: ProfileArg,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the summaries as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress bar and no summary.
    #[arg(short, long)]
    pub quiet: bool,
}

pub fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("resolution `{s}`: expected WIDTHxHEIGHT, e.g. 346x260"))?;
    let w: u32 = w
        .trim()
        .parse()
        .map_err(|_| format!("`{w}` is not a width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|_| format!("`{h}` is not a height"))?;
    if w == 0 || h == 0 {
        return Err(format!("resolution `{s}` is empty"));
    }
    Ok((w, h))
}

fn config(args: &SimulateArgs) -> SimConfig {
    let mut c = SimConfig {
        seed: args.seed,
        duration_s: args.duration,
        ..SimConfig::default()
    };
    (c.camera.width, c.camera.height) = args.resolution;
    c.camera.hfov_deg = args.fov;
    c.recording.depth_hz = args.depth_hz;
    c.recording.packet_us = args.packet_us;
    c.recording.profile = match args.profile {
        ProfileArg::Ros1 => RosProfile::Ros1,
        ProfileArg::Ros2 => RosProfile::Ros2,
    };
    c.sensor.threshold_on = args.threshold;
    c.sensor.threshold_off = args.threshold;
    c.sensor.threshold_sigma = args.threshold_sigma;
    c.sensor.refractory_us = args.refractory_us;
    c.sensor.noise_hz = args.noise_hz;
    c.sensor.hot_pixels = args.hot_pixels;
    c.sensor.hot_pixel_hz = args.hot_pixel_hz;
    c.scene_kind = match args.scene {
        SceneArg::Street => SceneKind::Street,
        SceneArg::Room => SceneKind::Room,
        SceneArg::Mixed => SceneKind::Mixed,
    };
    // Each world keeps its own pace unless one is asked for.
    if let Some(speed) = args.speed {
        c.trajectory.speed = speed;
        c.room.trajectory.speed = speed;
    }
    c.trajectory.rotation_scale = args.rotation;
    c.room.trajectory.rotation_scale = args.rotation;
    c.timing.render_hz = args.render_hz;
    c.timing.max_pixel_shift = args.max_pixel_shift;
    c
}

pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let config = config(&args);
    config.validate().context("ereformer simulate")?;
    if args.sequences == Some(0) {
        bail!("--sequences must be at least 1");
    }

    // Ctrl-C stops after the current frame; the output is then finished with what is done.
    let cancel = super::cancel_on_ctrl_c();
    let bar = super::progress_bar(args.quiet, 0, "{wide_bar} {msg}");
    let started = Instant::now();
    let mut events_before = 0u64;
    let mut last_sequence = 0usize;
    let mut last_events = 0u64;
    let mut on_progress = |p: &SimProgress| {
        if p.sequence != last_sequence {
            events_before += last_events;
            last_sequence = p.sequence;
        }
        last_events = p.events;
        if let Some(bar) = &bar {
            let per = p.duration_us.max(1) as u64;
            bar.set_length(per * p.sequences as u64);
            bar.set_position(per * p.sequence as u64 + p.sim_us.max(0) as u64);
            let wall = started.elapsed().as_secs_f64().max(1e-9);
            let sim_s = (p.sequence as f64 * p.duration_us as f64 + p.sim_us as f64) * 1e-6;
            bar.set_message(format!(
                "seq {}/{}, {:.0} kev, {:.0} kev/s, {:.2}x realtime",
                p.sequence + 1,
                p.sequences,
                (events_before + p.events) as f64 / 1e3,
                (events_before + p.events) as f64 / wall / 1e3,
                sim_s / wall
            ));
        }
    };
    let result = match args.sequences {
        None => sim::simulate(&config, &args.output, args.force, &mut on_progress, &cancel)
            .map(|s| vec![s]),
        Some(n) => sim::simulate_sequences(
            &config,
            &args.output,
            n,
            args.force,
            &mut on_progress,
            &cancel,
        ),
    };
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let summaries =
        result.with_context(|| format!("ereformer simulate -o {}", args.output.display()))?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&summaries)?)?;
    }
    let interrupted = summaries.iter().any(|s| s.interrupted);
    if !args.quiet {
        report(&summaries, &args.output, started.elapsed().as_secs_f64());
    }
    if interrupted {
        std::process::exit(130);
    }
    Ok(())
}

fn report(summaries: &[SimSummary], output: &std::path::Path, wall_s: f64) {
    let sum = |f: fn(&SimSummary) -> u64| summaries.iter().map(f).sum::<u64>();
    let events = sum(|s| s.events);
    let sim_s: f64 = summaries.iter().map(|s| s.duration_s).sum();
    let (w, h) = summaries.first().map_or((0, 0), |s| (s.width, s.height));
    let kinds = [SceneKind::Street, SceneKind::Room]
        .into_iter()
        .filter_map(
            |kind| match summaries.iter().filter(|s| s.scene == kind).count() {
                0 => None,
                n if n == summaries.len() => Some(kind.as_str().to_owned()),
                n => Some(format!("{n} {}", kind.as_str())),
            },
        )
        .collect::<Vec<_>>()
        .join(", ");
    note!(
        "{}{} sequence{} ({kinds}) → {} | {w}x{h}, {:.1} s simulated | {} events ({} on, {} off, {:.0} ev/s of sensor time), {} depth maps, {} frames rendered | {:.1} s: {:.2}x realtime, {:.0} kev/s",
        if summaries.iter().any(|s| s.interrupted) { "interrupted: " } else { "" },
        summaries.len(),
        if summaries.len() == 1 { "" } else { "s" },
        output.display(),
        sim_s,
        events,
        sum(|s| s.on),
        sum(|s| s.off),
        events as f64 / sim_s.max(1e-9),
        sum(|s| s.depth_frames),
        sum(|s| s.rendered_frames),
        wall_s,
        sim_s / wall_s.max(1e-9),
        events as f64 / wall_s.max(1e-9) / 1e3,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolutions_parse_width_first() {
        assert_eq!(parse_resolution("346x260").unwrap(), (346, 260));
        assert_eq!(parse_resolution("128X96").unwrap(), (128, 96));
        assert!(parse_resolution("0x10").is_err());
        assert!(parse_resolution("346").is_err());
        assert!(parse_resolution("ax3").is_err());
    }
}
