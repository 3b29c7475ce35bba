//! The end-to-end job: a recording in, one depth map per time bin out. Events are read and
//! decoded ([`crate::events`]), cut into bins ([`crate::binning`]), turned into the network's
//! input ([`crate::tensors`]), run through the recurrent network with its state carried
//! ([`crate::engine`]) and written ([`crate::output`]). The CLI's `infer` and the Python
//! package's `infer` both call [`run`].

use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use ndarray::Axis;

use crate::binning::{Binner, BinningConfig, BinningError, BinningMode};
use crate::depth::{DepthFrame, DepthNormalization};
use crate::engine::{Engine, EngineError};
use crate::events::{EventBatch, EventReader, EventsError, PayloadEncoding, ReaderOptions};
use crate::output::{self, DepthWriter, OutputConfig, OutputError, Summary};
use crate::tensors::{Representation, TensorBuilder, TensorOptions, TensorsError};

/// Everything that can stop a job.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Events(#[from] EventsError),
    #[error(transparent)]
    Binning(#[from] BinningError),
    #[error(transparent)]
    Tensors(#[from] TensorsError),
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("{file}: topic {topic} has no event messages to take the sensor size from")]
    NoSensorSize { file: PathBuf, topic: String },
    #[error("representation `{representation}` has {channels} channels but the network takes {in_chans} (its in_chans); choose a representation with {in_chans} channels or other weights")]
    Channels {
        representation: String,
        channels: usize,
        in_chans: usize,
    },
}

/// A point in the recording, relative to its first event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Offset {
    pub us: i64,
}

/// Settings of one job.
#[derive(Debug, Clone)]
pub struct InferConfig {
    /// Event topic; `None` picks the only one.
    pub topic: Option<String>,
    /// Skip damaged chunks instead of failing.
    pub lenient: bool,
    pub binning: BinningMode,
    /// Start and end, relative to the first event of the topic.
    pub start: Option<Offset>,
    pub end: Option<Offset>,
    /// A gap longer than this resets the recurrent state (µs).
    pub reset_gap_us: Option<i64>,
    pub representation: Representation,
    pub tensor: TensorOptions,
    pub normalization: DepthNormalization,
    pub output: OutputConfig,
    /// Stop after this many bins.
    pub max_bins: Option<u64>,
}

impl InferConfig {
    pub fn new(output: OutputConfig) -> Self {
        Self {
            topic: None,
            lenient: false,
            binning: BinningMode::default(),
            start: None,
            end: None,
            reset_gap_us: None,
            representation: Representation::Frame,
            tensor: TensorOptions::default(),
            normalization: DepthNormalization::default(),
            output,
            max_bins: None,
        }
    }
}

/// What the job knows after each bin, for progress displays.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub bins: u64,
    pub events: u64,
    /// Event time covered so far, µs since the first event.
    pub elapsed_us: i64,
    pub last_step_ms: f64,
    /// The recording's time span (µs) from its summary, when it has one: bins × bin length
    /// against it gives an ETA.
    pub span_us: Option<i64>,
}

/// What a finished (or interrupted) job did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InferSummary {
    pub input: PathBuf,
    pub topic: String,
    pub output: PathBuf,
    pub bins: u64,
    pub events: u64,
    pub dropped_out_of_sensor: u64,
    pub dropped_other: u64,
    pub resets: u64,
    pub step_ms_mean: f64,
    pub step_ms_p95: f64,
    /// Wall time of the whole job, including reading and writing (s).
    pub wall_s: f64,
    pub interrupted: bool,
    pub warnings: Vec<String>,
}

/// Maps event time to ROS time (spec `event-formats.md` §4): EVT3 times are sensor time,
/// shifted by the first message's header stamp minus its first event time; the other
/// encodings are already ROS time.
struct RosClock {
    sensor_time: bool,
    offset_us: Cell<Option<i64>>,
}

impl RosClock {
    fn observe(&self, batch: &EventBatch) {
        if self.sensor_time && self.offset_us.get().is_none() {
            if let Some(e) = batch.events.first() {
                self.offset_us
                    .set(Some(batch.header_stamp_ns.div_euclid(1000) - e.t));
            }
        }
    }

    fn stamp_ns(&self, t_us: i64) -> u64 {
        let ros_us = t_us + self.offset_us.get().unwrap_or(0);
        (ros_us.max(0) as u64).saturating_mul(1000)
    }
}

/// The output topic for an input topic: its namespace + `/depth` (`/dvs/events` → `/dvs/depth`).
pub fn depth_topic_for(input_topic: &str) -> String {
    match input_topic.trim_end_matches('/').rsplit_once('/') {
        Some((ns, _)) if !ns.is_empty() => format!("{ns}/depth"),
        _ => "/depth".to_owned(),
    }
}

/// The time between the first and last message of the file, from its summary statistics.
fn recording_span_us(input: &Path) -> Option<i64> {
    let mut file = std::io::BufReader::new(std::fs::File::open(input).ok()?);
    let end = crate::events::mcap_reader::FileEnd::probe(&mut file).ok()?;
    let stats = crate::events::mcap_reader::read_summary(&mut file, &end)?.stats?;
    let span_ns = stats
        .message_end_time
        .checked_sub(stats.message_start_time)?;
    Some((span_ns / 1000) as i64)
}

/// Runs the job. `progress` is called after every bin; setting `cancel` stops the job after the
/// current bin and still finishes the output, which then holds every bin done so far.
pub fn run(
    input: &Path,
    engine: &mut Engine,
    config: &InferConfig,
    progress: &mut dyn FnMut(&Progress),
    cancel: &AtomicBool,
) -> Result<InferSummary, PipelineError> {
    let started = Instant::now();
    let in_chans = engine.config().in_chans;
    if config.representation.channels() != in_chans {
        return Err(PipelineError::Channels {
            representation: config.representation.to_string(),
            channels: config.representation.channels(),
            in_chans,
        });
    }
    let mut reader = EventReader::open(
        input,
        ReaderOptions {
            topic: config.topic.clone(),
            lenient: config.lenient,
        },
    )?;
    let topic = reader.topic().topic.clone();
    let sensor = reader
        .sensor_size()?
        .ok_or_else(|| PipelineError::NoSensorSize {
            file: input.to_owned(),
            topic: topic.clone(),
        })?;
    let frame_id = reader.frame_id()?.unwrap_or_default();
    let clock = RosClock {
        sensor_time: reader.encoding() == Some(PayloadEncoding::Evt3),
        offset_us: Cell::new(None),
    };

    let mut builder = TensorBuilder::new(config.representation, sensor, config.tensor.clone())?;
    let [_, out_h, out_w] = builder.output_shape();
    let mut output_config = config.output.clone();
    if output_config.topic == OutputConfig::new("", output_config.format).topic {
        output_config.topic = depth_topic_for(&topic);
    }
    if !frame_id.is_empty() {
        output_config.frame_id = frame_id;
    }
    output_config.normalization = config.normalization;
    // Side-by-side previews show the bin's events beside the depth.
    let mut event_panel = if output_config.side_by_side {
        Some(TensorBuilder::new(
            Representation::Histogram,
            sensor,
            TensorOptions {
                crop: config.tensor.crop,
                resize: config.tensor.resize,
                ..TensorOptions::default()
            },
        )?)
    } else {
        None
    };
    let mut writer = output::create(&output_config)?;

    // Start/end are relative to the first event; events outside are dropped before binning,
    // and reading stops at the end.
    let (start, end) = (config.start.map(|o| o.us), config.end.map(|o| o.us));
    let mut first_t: Option<i64> = None;
    let mut dropped_window = 0u64;
    let mut finished_window = false;
    let batches = reader.by_ref().map_while(|batch| {
        if finished_window {
            return None;
        }
        let mut batch = match batch {
            Ok(b) => b,
            Err(e) => return Some(Err(e)),
        };
        clock.observe(&batch);
        if start.is_some() || end.is_some() {
            if first_t.is_none() {
                first_t = batch.events.first().map(|e| e.t);
            }
            if let Some(t0) = first_t {
                let before = batch.events.len();
                let lo = start.map(|s| t0 + s);
                let hi = end.map(|e| t0 + e);
                // Events arrive in time order: once one reaches the end, nothing later is needed.
                finished_window =
                    hi.is_some_and(|hi| batch.events.last().is_some_and(|e| e.t >= hi));
                batch
                    .events
                    .retain(|e| lo.is_none_or(|lo| e.t >= lo) && hi.is_none_or(|hi| e.t < hi));
                dropped_window += (before - batch.events.len()) as u64;
            }
        }
        Some(Ok(batch))
    });
    let mut binning = BinningConfig::new(config.binning.clone(), sensor);
    if let Some(gap) = config.reset_gap_us {
        binning.reset_gap_us = gap;
    }
    let binner = Binner::new(batches, binning)?;

    engine.reset();
    let mut latencies = Vec::new();
    let mut state = Progress {
        span_us: recording_span_us(input),
        ..Progress::default()
    };
    let mut resets = 0u64;
    let mut dropped_out = 0u64;
    let mut dropped_other = 0u64;
    let mut origin_us: Option<i64> = None;
    let mut interrupted = false;
    for bin in binner {
        if cancel.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let bin = bin?;
        if bin.reset && bin.index > 0 {
            engine.reset();
            builder.reset();
            resets += 1;
        }
        dropped_out += bin.dropped_out_of_bounds;
        dropped_other += bin.dropped_backwards
            + bin.dropped_before_start
            + bin.dropped_after_end
            + bin.unbinned_after_last_stamp;
        let tensor = builder.build(&bin);
        let begin = Instant::now();
        let depth = engine.step_array(tensor.view().insert_axis(Axis(0)))?;
        let step_ms = begin.elapsed().as_secs_f64() * 1e3;
        latencies.push(step_ms);
        let normalized = depth
            .index_axis_move(Axis(0), 0)
            .index_axis_move(Axis(0), 0);
        debug_assert_eq!(normalized.dim(), (out_h, out_w));
        let norm = config.normalization;
        let mut frame = DepthFrame::new(
            state.bins,
            clock.stamp_ns(bin.end_us),
            normalized.mapv(|y| norm.to_metres(y)),
        );
        frame.normalized = Some(normalized);
        if let Some(panel) = event_panel.as_mut() {
            frame.events = Some(panel.build(&bin));
        }
        writer.write(&frame)?;
        let origin = *origin_us.get_or_insert(bin.start_us);
        state.bins += 1;
        state.events += bin.events.len() as u64;
        state.elapsed_us = bin.end_us - origin;
        state.last_step_ms = step_ms;
        progress(&state);
        if config.max_bins.is_some_and(|m| state.bins >= m) {
            break;
        }
    }
    let written: Summary = writer.finish()?;
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let p95 = sorted
        .get(((sorted.len().max(1) - 1) as f64 * 0.95).round() as usize)
        .copied()
        .unwrap_or(0.0);
    let warnings = reader.warnings().iter().map(|w| w.to_string()).collect();
    Ok(InferSummary {
        input: input.to_owned(),
        topic,
        output: written.path,
        bins: state.bins,
        events: state.events,
        dropped_out_of_sensor: dropped_out + reader.stats().dropped,
        dropped_other: dropped_other + dropped_window,
        resets,
        step_ms_mean: latencies.iter().sum::<f64>() / latencies.len().max(1) as f64,
        step_ms_p95: p95,
        wall_s: started.elapsed().as_secs_f64(),
        interrupted,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_topic_sits_beside_the_event_topic() {
        assert_eq!(depth_topic_for("/dvs/events"), "/dvs/depth");
        assert_eq!(depth_topic_for("/davis/left/events"), "/davis/left/depth");
        assert_eq!(depth_topic_for("/events"), "/depth");
        assert_eq!(depth_topic_for("events"), "/depth");
    }
}
