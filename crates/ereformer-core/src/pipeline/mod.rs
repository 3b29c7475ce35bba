//! The end-to-end job: a recording in, one depth map per time bin out. Events are read and
//! decoded ([`crate::events`]), cut into bins ([`crate::binning`]), turned into the network's
//! input ([`crate::tensors`]), run through the recurrent network with its state carried
//! ([`crate::engine`]) and written ([`crate::output`]).
//!
//! [`run_batch`] is the one implementation: it runs several independent streams (recordings,
//! or time windows of one, [`StreamSpec`]) in lock-step as one batch of the network, each batch
//! element with its own recurrent state, reader, binner and output, so that each output is
//! exactly what the stream alone would give. [`run`] is a batch of one; the CLI's `infer` and
//! the Python package's `infer` call it (the CLI calls [`run_batch`] for several inputs or
//! `--batch N`). A stream that ends (or reaches `max_bins`) drops out of the batch
//! ([`Engine::retain_elements`]) and the others go on at the smaller batch; a reset (a gap in
//! the events) resets only its own element ([`Engine::reset_element`]).
//!
//! Finished work is never lost: an error midway (a damaged chunk, a corrupt message, a failed
//! write) stops the stream it concerns, and its output is still committed with every bin
//! finished before the error, marked incomplete with the error
//! ([`crate::output::Completion`]); the other streams of a batch go on.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use ndarray::{Array2, Array3, Axis};

use crate::binning::{Binner, BinningConfig, BinningError, BinningMode};
use crate::depth::{DepthFrame, DepthNormalization};
use crate::engine::{Engine, EngineError};
use crate::eval::inputs::{scan_depth_topic, DepthTopicReader, StampIndex};
use crate::eval::EvalError;
use crate::events::{EventBatch, EventsError, ReaderOptions, Recording};
use crate::output::{self, AnyDepthWriter, Completion, DepthWriter, OutputConfig, OutputError};
use crate::tensors::{Crop, Representation, TensorBuilder, TensorOptions, TensorsError};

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
    // Not a `source`: the message already holds it, and error chains would print it twice.
    #[error("ground truth: {0}")]
    Eval(EvalError),
    #[error("{file}: topic {topic} has no event messages to take the sensor size from")]
    NoSensorSize { file: PathBuf, topic: String },
    #[error("representation `{representation}` has {channels} channels but the network takes {in_chans} (its in_chans); choose a representation with {in_chans} channels or other weights")]
    Channels {
        representation: String,
        channels: usize,
        in_chans: usize,
    },
    #[error("{first} gives tensors of {first_shape:?} (C, H, W; sensor width, height {first_sensor:?}) but {other} gives {other_shape:?} (sensor {other_sensor:?}); the streams of one batch need equal sizes: --crop and/or --resize can make them equal")]
    Shapes {
        first: PathBuf,
        first_shape: [usize; 3],
        first_sensor: (u32, u32),
        other: PathBuf,
        other_shape: [usize; 3],
        other_sensor: (u32, u32),
    },
    #[error("{file}: ground-truth topic {topic} has {found:?} (H, W) maps but the event sensor {input} is {sensor:?}; the same crop and resize cannot apply")]
    GroundTruthSize {
        file: PathBuf,
        topic: String,
        found: (usize, usize),
        input: PathBuf,
        sensor: (usize, usize),
    },
    #[error("{0}")]
    Batch(String),
    /// The job failed midway; the bins it finished were committed, marked incomplete.
    #[error("{}", incomplete_message(.0))]
    Incomplete(Box<InferSummary>),
}

impl From<EvalError> for PipelineError {
    fn from(e: EvalError) -> Self {
        PipelineError::Eval(e)
    }
}

fn incomplete_message(summary: &InferSummary) -> String {
    format!(
        "{} (the first {} bins are kept in {}, marked incomplete)",
        summary.error.as_deref().unwrap_or("the job did not finish"),
        summary.bins,
        summary.output.display()
    )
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
    /// Sensor `(width, height)` for files that do not state one (see
    /// [`ReaderOptions::sensor_size`]).
    pub sensor_size: Option<(u32, u32)>,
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
    /// Stop after this many bins (each stream of a batch).
    pub max_bins: Option<u64>,
    /// Ground-truth panels of side-by-side previews.
    pub ground_truth: GroundTruthOptions,
}

/// Where side-by-side previews take their third panel, ground-truth depth, from: a depth
/// `sensor_msgs/Image` topic (MVSEC's `/davis/left/depth_image_raw` layout: `32FC1` metres or
/// `16UC1` millimetres), read with the evaluation's reader ([`crate::eval::inputs`]), paired
/// with each bin by nearest stamp. Used only when the output shows side-by-side previews.
#[derive(Debug, Clone)]
pub struct GroundTruthOptions {
    /// The file with the depth topic, for [`run`]; `None`: the input recording, when it has
    /// one (a recording without a depth topic then gives two panels).
    pub file: Option<PathBuf>,
    /// The depth topic; `None`: the only image topic with a depth encoding (else MVSEC's).
    pub topic: Option<String>,
    /// Largest distance between a bin's stamp and its ground truth's (the evaluation's
    /// default, 10 ms); farther, the panel is black and marked "NO GT".
    pub tolerance_ns: u64,
}

impl Default for GroundTruthOptions {
    fn default() -> Self {
        Self {
            file: None,
            topic: None,
            tolerance_ns: crate::eval::inputs::McapPairing::default().tolerance_ns,
        }
    }
}

impl InferConfig {
    pub fn new(output: OutputConfig) -> Self {
        Self {
            topic: None,
            lenient: false,
            sensor_size: None,
            binning: BinningMode::default(),
            start: None,
            end: None,
            reset_gap_us: None,
            representation: Representation::Frame,
            tensor: TensorOptions::default(),
            normalization: DepthNormalization::default(),
            output,
            max_bins: None,
            ground_truth: GroundTruthOptions::default(),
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
    /// The recording's time span (µs) from its summary, when it has one, clipped to the
    /// window: `elapsed_us` against it gives an ETA. For a batch: sums over the streams.
    pub span_us: Option<i64>,
    /// Streams still running in the batch (1 for a single job).
    pub batch: usize,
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
    /// Whether the output holds the whole job: `false` after an error midway (reading,
    /// decoding, the network, writing), when the output keeps the bins finished before it and
    /// says it is incomplete (see [`crate::output::Completion`]).
    pub complete: bool,
    /// The error that stopped the job, when it did not complete.
    pub error: Option<String>,
    pub warnings: Vec<String>,
    /// The window asked for, µs from the first event (`None`: from the first / to the last).
    pub start_us: Option<i64>,
    pub end_us: Option<i64>,
    /// Where the preview's ground-truth panels came from, when they were drawn.
    pub ground_truth: Option<GroundTruthSummary>,
}

/// Ground truth of a job's side-by-side previews.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroundTruthSummary {
    pub file: PathBuf,
    pub topic: String,
    /// Maps on the topic.
    pub maps: usize,
    /// Bins that got a ground-truth panel (the others a black "NO GT" one).
    pub paired: u64,
}

/// What a batched job did: one summary per stream plus the batch's own figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BatchSummary {
    pub streams: Vec<InferSummary>,
    /// Streams at the start (the largest batch a step ran).
    pub batch: usize,
    /// Network steps (each over the streams still running).
    pub steps: u64,
    /// Bins over all streams.
    pub bins: u64,
    pub step_ms_mean: f64,
    /// Bins per second of network time (the steps alone).
    pub network_bins_per_s: f64,
    /// Bins per second of wall time (reading, binning and writing included).
    pub bins_per_s: f64,
    pub wall_s: f64,
    pub interrupted: bool,
    /// Whether every stream completed (see [`InferSummary::complete`]).
    pub complete: bool,
}

/// One stream of a batched job: a recording, or a time window of one, and its output.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamSpec {
    pub input: PathBuf,
    /// The output file or folder (in place of `config.output.path`).
    pub output: PathBuf,
    /// The window (in place of `config.start` / `config.end`).
    pub start: Option<Offset>,
    pub end: Option<Offset>,
    /// A file with the ground-truth depth topic; `None`: the input (see [`GroundTruthOptions`]).
    pub ground_truth: Option<PathBuf>,
}

impl StreamSpec {
    /// The stream [`run`] runs: `input` with `config`'s window, output and ground truth.
    pub fn from_config(input: &Path, config: &InferConfig) -> Self {
        Self {
            input: input.to_owned(),
            output: config.output.path.clone(),
            start: config.start,
            end: config.end,
            ground_truth: config.ground_truth.file.clone(),
        }
    }
}

/// Maps event time to ROS time (formats §9): EVT3 times are sensor time, shifted by the first
/// message's header stamp minus its first event time; the other encodings are already ROS time.
struct RosClock {
    sensor_time: bool,
    offset_us: Option<i64>,
}

impl RosClock {
    fn observe(&mut self, batch: &EventBatch) {
        if self.sensor_time && self.offset_us.is_none() {
            if let Some(e) = batch.events.first() {
                self.offset_us = Some(batch.header_stamp_ns.div_euclid(1000).saturating_sub(e.t));
            }
        }
    }

    fn stamp_ns(&self, t_us: i64) -> u64 {
        // Saturating: a hostile header stamp far from the event times must not wrap the stamps.
        let ros_us = t_us.saturating_add(self.offset_us.unwrap_or(0));
        (ros_us.max(0) as u64).saturating_mul(1000)
    }
}

/// A recording's event batches within the window `[start, end)` (µs from the first event):
/// events outside are dropped before binning, and reading stops at the end.
struct WindowedEvents {
    reader: Recording,
    clock: RosClock,
    start: Option<i64>,
    end: Option<i64>,
    first_t: Option<i64>,
    dropped: u64,
    finished: bool,
}

impl Iterator for WindowedEvents {
    type Item = Result<EventBatch, EventsError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        let mut batch = match self.reader.next()? {
            Ok(b) => b,
            Err(e) => return Some(Err(e)),
        };
        self.clock.observe(&batch);
        if self.start.is_some() || self.end.is_some() {
            if self.first_t.is_none() {
                self.first_t = batch.events.first().map(|e| e.t);
            }
            if let Some(t0) = self.first_t {
                let before = batch.events.len();
                let lo = self.start.map(|s| t0 + s);
                let hi = self.end.map(|e| t0 + e);
                // Events arrive in time order: once one reaches the end, nothing later is needed.
                self.finished = hi.is_some_and(|hi| batch.events.last().is_some_and(|e| e.t >= hi));
                batch
                    .events
                    .retain(|e| lo.is_none_or(|lo| e.t >= lo) && hi.is_none_or(|hi| e.t < hi));
                self.dropped += (before - batch.events.len()) as u64;
            }
        }
        Some(Ok(batch))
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

fn open_reader(input: &Path, config: &InferConfig) -> Result<Recording, PipelineError> {
    Ok(Recording::open(
        input,
        ReaderOptions {
            topic: config.topic.clone(),
            lenient: config.lenient,
            sensor_size: config.sensor_size,
        },
    )?)
}

/// Splits the window of `config` (`start`/`end`, default the whole recording) of `input` into
/// at most `n` contiguous windows of equal length, as `(start, end)` offsets from the first
/// event. With duration bins the length is rounded up to whole bins, so no bin straddles two
/// windows; the last window then ends at the end and may be shorter (and fewer than `n`
/// windows may be needed). Without `config.end` the recording is read once to find its last
/// event.
pub fn split_windows(
    input: &Path,
    config: &InferConfig,
    n: usize,
) -> Result<Vec<(Offset, Offset)>, PipelineError> {
    if n == 0 {
        return Err(PipelineError::Batch("a batch of 0 windows".into()));
    }
    let start = config.start.map_or(0, |o| o.us);
    let end = match config.end {
        Some(o) => o.us,
        None => {
            let mut first: Option<i64> = None;
            let mut last: Option<i64> = None;
            for batch in open_reader(input, config)? {
                let batch = batch?;
                if let (Some(a), Some(b)) = (batch.events.first(), batch.events.last()) {
                    first.get_or_insert(a.t);
                    last = Some(last.map_or(b.t, |l: i64| l.max(b.t)));
                }
            }
            match (first, last) {
                (Some(f), Some(l)) => l - f + 1,
                _ => {
                    return Err(PipelineError::Batch(format!(
                        "{}: no events to split into windows",
                        input.display()
                    )))
                }
            }
        }
    };
    if end <= start {
        return Err(PipelineError::Batch(format!(
            "{}: the window {start}..{end} µs is empty",
            input.display()
        )));
    }
    let total = end - start;
    let mut len = (total + n as i64 - 1) / n as i64;
    if let BinningMode::Duration { us } = config.binning {
        if us > 0 {
            len = (len + us - 1) / us * us;
        }
    }
    let len = len.max(1);
    Ok((0..n as i64)
        .map(|k| start + k * len)
        .take_while(|&s| s < end)
        .map(|s| {
            (
                Offset { us: s },
                Offset {
                    us: (s + len).min(end),
                },
            )
        })
        .collect())
}

/// A stream's ground truth: its topic's stamps for the look-up and its maps, read in order.
struct GroundTruth {
    index: StampIndex,
    maps: DepthTopicReader,
    tolerance_ns: u64,
    sensor: (usize, usize),
    input: PathBuf,
    crop: Option<Crop>,
    resize: Option<(usize, usize)>,
    paired: u64,
}

impl GroundTruth {
    /// Finds the stream's ground-truth topic, if it should have one (see
    /// [`GroundTruthOptions`]).
    fn open(
        spec: &StreamSpec,
        config: &InferConfig,
        sensor: (u32, u32),
    ) -> Result<Option<Self>, PipelineError> {
        let options = &config.ground_truth;
        let (file, explicit) = match &spec.ground_truth {
            Some(f) => (f.clone(), true),
            None => (spec.input.clone(), options.topic.is_some()),
        };
        let topic = match scan_depth_topic(&file, options.topic.as_deref()) {
            Ok(t) => t,
            // The recording itself has no depth topic: previews get two panels.
            Err(EvalError::NoDepthTopic { .. }) if !explicit => return Ok(None),
            Err(e) => return Err(e.into()),
        };
        Ok(Some(Self {
            index: StampIndex::new(&topic.stamps_ns),
            maps: DepthTopicReader::open(&file, &topic.topic)?,
            tolerance_ns: options.tolerance_ns,
            sensor: (sensor.1 as usize, sensor.0 as usize),
            input: spec.input.clone(),
            crop: config.tensor.crop,
            resize: config.tensor.resize,
            paired: 0,
        }))
    }

    /// The map nearest `stamp_ns` within the tolerance, cropped and resized as the network's
    /// input is.
    fn map_for(&mut self, stamp_ns: u64) -> Result<Option<Array2<f32>>, PipelineError> {
        let Some(j) = self.index.nearest(stamp_ns, self.tolerance_ns) else {
            return Ok(None);
        };
        let map = self.maps.get(j)?;
        if map.dim() != self.sensor {
            let found = map.dim();
            return Err(PipelineError::GroundTruthSize {
                file: self.maps.path().to_owned(),
                topic: self.maps.topic().to_owned(),
                found,
                input: self.input.clone(),
                sensor: self.sensor,
            });
        }
        let mut t: Array3<f32> = map.clone().insert_axis(Axis(0));
        if let Some(c) = &self.crop {
            t = crate::tensors::crop(&t, c);
        }
        if let Some((h, w)) = self.resize {
            t = crate::tensors::resize_nearest(&t, h, w);
        }
        self.paired += 1;
        Ok(Some(t.index_axis_move(Axis(0), 0)))
    }

    fn summary(&self) -> GroundTruthSummary {
        GroundTruthSummary {
            file: self.maps.path().to_owned(),
            topic: self.maps.topic().to_owned(),
            maps: self.index.len(),
            paired: self.paired,
        }
    }
}

/// Everything one stream of a batch carries.
struct Stream {
    spec: StreamSpec,
    topic: String,
    sensor: (u32, u32),
    output_config: OutputConfig,
    binner: Binner<WindowedEvents>,
    builder: TensorBuilder,
    /// Side-by-side previews show the bin's events beside the depth.
    event_panel: Option<TensorBuilder>,
    ground_truth: Option<GroundTruth>,
    writer: Option<AnyDepthWriter>,
    state: Progress,
    origin_us: Option<i64>,
    latencies: Vec<f64>,
    resets: u64,
    dropped_out: u64,
    dropped_other: u64,
    done: bool,
    /// The error that stopped this stream midway; the others of a batch go on.
    failure: Option<String>,
}

impl Stream {
    fn open(spec: &StreamSpec, config: &InferConfig) -> Result<Self, PipelineError> {
        let mut reader = open_reader(&spec.input, config)?;
        let topic = reader.topic_name().unwrap_or_default().to_owned();
        let sensor = reader
            .sensor_size()?
            .ok_or_else(|| PipelineError::NoSensorSize {
                file: spec.input.clone(),
                topic: topic.clone(),
            })?;
        let frame_id = reader.frame_id()?.unwrap_or_default();
        let clock = RosClock {
            sensor_time: reader.sensor_time(),
            offset_us: None,
        };
        let builder = TensorBuilder::new(config.representation, sensor, config.tensor.clone())?;
        let mut output_config = config.output.clone();
        output_config.path = spec.output.clone();
        if output_config.topic == OutputConfig::new("", output_config.format).topic {
            output_config.topic = depth_topic_for(&topic);
        }
        if !frame_id.is_empty() {
            output_config.frame_id = frame_id;
        }
        output_config.normalization = config.normalization;
        let side_by_side = output_config.side_by_side && output_config.shows_previews();
        let event_panel = if output_config.side_by_side {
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
        let ground_truth = if side_by_side {
            GroundTruth::open(spec, config, sensor)?
        } else {
            None
        };
        let (start, end) = (spec.start.map(|o| o.us), spec.end.map(|o| o.us));
        let mut binning = BinningConfig::new(config.binning.clone(), sensor);
        if let Some(gap) = config.reset_gap_us {
            binning.reset_gap_us = gap;
        }
        let span_us = recording_span_us(&spec.input).map(|full| {
            let hi = end.map_or(full, |e| e.min(full));
            (hi - start.unwrap_or(0)).max(0)
        });
        // A time index (DSEC's) lets `--start` skip what it would drop; times stay relative to
        // the first event of the whole recording either way.
        let first_t = match start {
            Some(s) if s > 0 => reader.seek_from_first(s)?,
            _ => None,
        };
        let events = WindowedEvents {
            reader,
            clock,
            start,
            end,
            first_t,
            dropped: 0,
            finished: false,
        };
        Ok(Self {
            spec: spec.clone(),
            topic,
            sensor,
            output_config,
            binner: Binner::new(events, binning)?,
            builder,
            event_panel,
            ground_truth,
            writer: None,
            state: Progress {
                span_us,
                batch: 1,
                ..Progress::default()
            },
            origin_us: None,
            latencies: Vec::new(),
            resets: 0,
            dropped_out: 0,
            dropped_other: 0,
            done: false,
            failure: None,
        })
    }

    /// Stops the stream after an error; what it wrote so far is kept, marked incomplete.
    fn fail(&mut self, error: &dyn std::fmt::Display) {
        self.done = true;
        self.failure.get_or_insert_with(|| error.to_string());
    }

    /// Writes one bin's depth (normalised log depth `[H, W]`) and counts it.
    fn write(
        &mut self,
        bin: &crate::binning::Bin,
        normalized: Array2<f32>,
        step_ms: f64,
        config: &InferConfig,
    ) -> Result<(), PipelineError> {
        let norm = config.normalization;
        let stamp_ns = self.binner.source().clock.stamp_ns(bin.end_us);
        let mut frame = DepthFrame::new(
            self.state.bins,
            stamp_ns,
            normalized.mapv(|y| norm.to_metres(y)),
        );
        frame.normalized = Some(normalized);
        if let Some(panel) = self.event_panel.as_mut() {
            frame.events = Some(panel.build(bin));
        }
        if let Some(gt) = self.ground_truth.as_mut() {
            frame.ground_truth_m = gt.map_for(stamp_ns)?;
            frame.ground_truth_absent = frame.ground_truth_m.is_none();
        }
        if let Some(writer) = self.writer.as_mut() {
            writer.write(&frame)?;
        }
        self.latencies.push(step_ms);
        let origin = *self.origin_us.get_or_insert(bin.start_us);
        self.state.bins += 1;
        self.state.events += bin.events.len() as u64;
        self.state.elapsed_us = bin.end_us - origin;
        self.state.last_step_ms = step_ms;
        if config.max_bins.is_some_and(|m| self.state.bins >= m) {
            self.done = true;
        }
        Ok(())
    }

    /// Commits the output (complete, or marked incomplete after a failure) and sums up. An
    /// output that cannot be committed makes the stream fail; the summary says so.
    fn finish(mut self, interrupted: bool, wall_s: f64) -> InferSummary {
        let completion = match &self.failure {
            None => Completion::Complete,
            Some(error) => Completion::Incomplete {
                error: error.clone(),
            },
        };
        let output = match self.writer.take().map(|w| w.close(&completion)) {
            Some(Ok(written)) => written.path,
            Some(Err(e)) => {
                self.failure = Some(match self.failure.take() {
                    Some(first) => format!("{first}; then the output could not be kept: {e}"),
                    None => e.to_string(),
                });
                self.spec.output.clone()
            }
            None => self.spec.output.clone(),
        };
        let mut sorted = self.latencies.clone();
        sorted.sort_by(f64::total_cmp);
        let p95 = sorted
            .get(((sorted.len().max(1) - 1) as f64 * 0.95).round() as usize)
            .copied()
            .unwrap_or(0.0);
        let events = self.binner.source_mut();
        let dropped_window = events.dropped;
        let warnings = events
            .reader
            .warnings()
            .iter()
            .map(|w| w.to_string())
            .collect();
        let reader_dropped = events.reader.stats().dropped;
        InferSummary {
            input: self.spec.input.clone(),
            topic: self.topic,
            output,
            bins: self.state.bins,
            events: self.state.events,
            dropped_out_of_sensor: self.dropped_out + reader_dropped,
            dropped_other: self.dropped_other + dropped_window,
            resets: self.resets,
            step_ms_mean: self.latencies.iter().sum::<f64>() / self.latencies.len().max(1) as f64,
            step_ms_p95: p95,
            wall_s,
            interrupted,
            complete: self.failure.is_none(),
            error: self.failure,
            warnings,
            start_us: self.spec.start.map(|o| o.us),
            end_us: self.spec.end.map(|o| o.us),
            ground_truth: self.ground_truth.as_ref().map(GroundTruth::summary),
        }
    }
}

/// Runs the job on one recording: [`run_batch`] with one stream, `config`'s window and
/// output. `progress` is called after every bin; setting `cancel` stops the job after the
/// current bin and still finishes the output, which then holds every bin done so far.
pub fn run(
    input: &Path,
    engine: &mut Engine,
    config: &InferConfig,
    progress: &mut dyn FnMut(&Progress),
    cancel: &AtomicBool,
) -> Result<InferSummary, PipelineError> {
    let spec = StreamSpec::from_config(input, config);
    let mut batch = run_batch(
        std::slice::from_ref(&spec),
        engine,
        config,
        progress,
        cancel,
    )?;
    let summary = batch.streams.remove(0);
    if summary.complete {
        Ok(summary)
    } else {
        Err(PipelineError::Incomplete(Box::new(summary)))
    }
}

/// Runs independent streams in lock-step as one batch (see the module notes): each gets the
/// outputs it would get alone with `config` and its own window, input and output
/// (`config.start`, `config.end`, `config.output.path` and `config.ground_truth.file` are
/// replaced by the stream's). Their tensors must have equal sizes ([`PipelineError::Shapes`]).
/// `progress` sees the batch's sums after every step; `cancel` stops every stream after the
/// current step and finishes every output. An error before the first step (an unreadable
/// input, an unusable option) leaves no output; an error midway stops the stream it concerns
/// (all of them for a failed network step), whose output keeps the bins finished before it,
/// marked incomplete ([`InferSummary::complete`]), while the other streams go on.
pub fn run_batch(
    specs: &[StreamSpec],
    engine: &mut Engine,
    config: &InferConfig,
    progress: &mut dyn FnMut(&Progress),
    cancel: &AtomicBool,
) -> Result<BatchSummary, PipelineError> {
    let started = Instant::now();
    if specs.is_empty() {
        return Err(PipelineError::Batch("no input to run".into()));
    }
    let in_chans = engine.config().in_chans;
    if config.representation.channels() != in_chans {
        return Err(PipelineError::Channels {
            representation: config.representation.to_string(),
            channels: config.representation.channels(),
            in_chans,
        });
    }
    for (i, a) in specs.iter().enumerate() {
        if let Some(b) = specs[..i].iter().find(|b| b.output == a.output) {
            return Err(PipelineError::Batch(format!(
                "{} and {} would both write {}",
                b.input.display(),
                a.input.display(),
                a.output.display()
            )));
        }
    }
    let mut streams = specs
        .iter()
        .map(|spec| Stream::open(spec, config))
        .collect::<Result<Vec<_>, _>>()?;
    let shape = streams[0].builder.output_shape();
    if let Some(other) = streams.iter().find(|s| s.builder.output_shape() != shape) {
        return Err(PipelineError::Shapes {
            first: streams[0].spec.input.clone(),
            first_shape: shape,
            first_sensor: streams[0].sensor,
            other: other.spec.input.clone(),
            other_shape: other.builder.output_shape(),
            other_sensor: other.sensor,
        });
    }
    for stream in &mut streams {
        stream.writer = Some(output::create(&stream.output_config)?);
    }

    engine.reset();
    // Indexes into `streams` of the batch's elements, in batch order.
    let mut active: Vec<usize> = (0..streams.len()).collect();
    let mut steps = 0u64;
    let mut step_ms_total = 0.0f64;
    let mut interrupted = false;
    let mut pulled = Vec::with_capacity(streams.len());
    let mut kept = Vec::with_capacity(streams.len());
    loop {
        if cancel.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        pulled.clear();
        kept.clear();
        for (pos, &s) in active.iter().enumerate() {
            let stream = &mut streams[s];
            if stream.done {
                continue;
            }
            match stream.binner.next() {
                None => stream.done = true,
                Some(Ok(bin)) => {
                    pulled.push((s, bin));
                    kept.push(pos);
                }
                Some(Err(e)) => stream.fail(&e),
            }
        }
        if kept.len() != active.len() {
            // Ended streams drop out; the others keep their states.
            engine.retain_elements(&kept)?;
            active = kept.iter().map(|&pos| active[pos]).collect();
        }
        if active.is_empty() {
            break;
        }
        let mut tensors = Vec::with_capacity(pulled.len());
        let mut engine_failure: Option<PipelineError> = None;
        for (pos, (s, bin)) in pulled.iter().enumerate() {
            let stream = &mut streams[*s];
            if bin.reset && bin.index > 0 {
                if let Err(e) = engine.reset_element(pos) {
                    engine_failure = Some(e.into());
                    break;
                }
                stream.builder.reset();
                stream.resets += 1;
            }
            stream.dropped_out += bin.dropped_out_of_bounds;
            stream.dropped_other += bin.dropped_backwards
                + bin.dropped_before_start
                + bin.dropped_after_end
                + bin.unbinned_after_last_stamp
                + bin.dropped_over_capacity;
            tensors.push(stream.builder.build(bin));
        }
        let step = match engine_failure {
            Some(e) => Err(e),
            None => step_batch(engine, &tensors),
        };
        drop(tensors);
        let (depth, step_ms) = match step {
            Ok(done) => done,
            Err(e) => {
                // The network's state is lost for every stream of the batch: all stop here.
                for &s in &active {
                    streams[s].fail(&e);
                }
                break;
            }
        };
        steps += 1;
        step_ms_total += step_ms;
        for (pos, (s, bin)) in pulled.iter().enumerate() {
            let normalized = depth
                .index_axis(Axis(0), pos)
                .index_axis_move(Axis(0), 0)
                .to_owned();
            debug_assert_eq!(normalized.dim(), (shape[1], shape[2]));
            let stream = &mut streams[*s];
            if let Err(e) = stream.write(bin, normalized, step_ms, config) {
                stream.fail(&e);
            }
        }
        let mut sum = Progress {
            span_us: Some(0),
            batch: active.len(),
            last_step_ms: step_ms,
            ..Progress::default()
        };
        for stream in &streams {
            sum.bins += stream.state.bins;
            sum.events += stream.state.events;
            sum.elapsed_us += stream.state.elapsed_us;
            sum.span_us = sum.span_us.zip(stream.state.span_us).map(|(a, b)| a + b);
        }
        progress(&sum);
    }
    let wall_s = started.elapsed().as_secs_f64();
    let batch = streams.len();
    let summaries: Vec<InferSummary> = streams
        .into_iter()
        .map(|s| s.finish(interrupted, wall_s))
        .collect();
    let complete = summaries.iter().all(|s| s.complete);
    let bins: u64 = summaries.iter().map(|s| s.bins).sum();
    let wall_s = started.elapsed().as_secs_f64();
    Ok(BatchSummary {
        streams: summaries,
        batch,
        steps,
        bins,
        step_ms_mean: step_ms_total / steps.max(1) as f64,
        network_bins_per_s: bins as f64 / (step_ms_total / 1e3).max(1e-12),
        bins_per_s: bins as f64 / wall_s.max(1e-12),
        wall_s,
        interrupted,
        complete,
    })
}

/// One network step over the batch's tensors: the depth and the step's time (ms).
fn step_batch(
    engine: &mut Engine,
    tensors: &[Array3<f32>],
) -> Result<(ndarray::Array4<f32>, f64), PipelineError> {
    let views: Vec<_> = tensors.iter().map(|t| t.view()).collect();
    let input = ndarray::stack(Axis(0), &views)
        .map_err(|e| PipelineError::Batch(format!("cannot stack the batch: {e}")))?;
    let begin = Instant::now();
    let depth = engine.step_array(input.view())?;
    Ok((depth, begin.elapsed().as_secs_f64() * 1e3))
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
