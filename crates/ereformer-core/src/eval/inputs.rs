//! Where evaluation data comes from: folders of `.npy` maps as the reference's `test.py` writes
//! them (`evaluation.md` §1), or MCAP files with a depth `sensor_msgs/Image` topic (MVSEC's
//! `/davis/left/depth_image_raw` layout, or what [`crate::output`] writes), paired by stamp.
//!
//! MCAP files are streamed twice, never held whole: once for the stamps, once in lock-step
//! for the pixels, so a long recording costs one frame of memory per side.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};
use ndarray::{Array2, ArrayD, Ix2};
use ndarray_npy::ReadNpyExt;

use super::{EvalConfig, EvalError, Evaluator, Metrics, Units};
use crate::depth::image_msg::{decode_cdr, decode_ros1, ImageMsg};
use crate::depth::DepthNormalization;

/// Reads one depth map: float32 or float64, `[H, W]` or `[1, H, W]` (how `test.py` saves it).
pub fn read_npy_map(path: &Path) -> Result<Array2<f32>, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.to_owned(),
        source,
    })?;
    let any: ArrayD<f32> = match ArrayD::<f32>::read_npy(&bytes[..]) {
        Ok(a) => a,
        Err(e32) => match ArrayD::<f64>::read_npy(&bytes[..]) {
            Ok(a) => a.mapv(|v| v as f32),
            Err(_) => {
                return Err(EvalError::Npy {
                    path: path.to_owned(),
                    reason: e32.to_string(),
                })
            }
        },
    };
    let shape = any.shape().to_vec();
    let squeezed = match shape.as_slice() {
        [_, _] => any,
        [1, h, w] => any
            .into_shape_with_order((*h, *w))
            .map_err(|e| EvalError::Npy {
                path: path.to_owned(),
                reason: e.to_string(),
            })?
            .into_dyn(),
        _ => {
            return Err(EvalError::NpyShape {
                path: path.to_owned(),
                shape,
            })
        }
    };
    squeezed
        .into_dimensionality::<Ix2>()
        .map_err(|_| EvalError::NpyShape {
            path: path.to_owned(),
            shape,
        })
}

/// The `.npy` files of a folder, sorted by name (the reference's frame order).
pub fn npy_files(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let io = |source| EvalError::Io {
        path: dir.to_owned(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if path.extension().is_some_and(|e| e == "npy") && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(EvalError::EmptyFolder {
            path: dir.to_owned(),
        });
    }
    Ok(files)
}

/// Pairs prediction and target files: by file name when every target has a prediction of
/// the same name, else by sorted order when the counts agree (the reference's pairing).
pub fn pair_npy_folders(
    pred_dir: &Path,
    target_dir: &Path,
) -> Result<Vec<(PathBuf, PathBuf)>, EvalError> {
    let preds = npy_files(pred_dir)?;
    let targets = npy_files(target_dir)?;
    let by_name: HashMap<_, _> = preds
        .iter()
        .filter_map(|p| Some((p.file_name()?.to_owned(), p.clone())))
        .collect();
    let named: Option<Vec<_>> = targets
        .iter()
        .map(|t| {
            let p = by_name.get(t.file_name()?)?;
            Some((p.clone(), t.clone()))
        })
        .collect();
    if let Some(pairs) = named {
        return Ok(pairs);
    }
    if preds.len() != targets.len() {
        return Err(EvalError::CountMismatch {
            pred: pred_dir.to_owned(),
            pred_count: preds.len(),
            target: target_dir.to_owned(),
            target_count: targets.len(),
        });
    }
    Ok(preds.into_iter().zip(targets).collect())
}

/// Scores two `.npy` folders.
pub fn evaluate_npy_folders(
    pred_dir: &Path,
    target_dir: &Path,
    config: EvalConfig,
) -> Result<Metrics, EvalError> {
    let mut ev = Evaluator::new(config);
    for (p, t) in pair_npy_folders(pred_dir, target_dir)? {
        let pred = read_npy_map(&p)?;
        let target = read_npy_map(&t)?;
        if pred.dim() != target.dim() {
            return Err(EvalError::PairShape {
                pred: p,
                pred_shape: pred.dim(),
                target: t,
                target_shape: target.dim(),
            });
        }
        ev.add_frame(pred.view(), target.view())?;
    }
    Ok(ev.finish())
}

/// A channel as the stream declares it.
#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    schema: String,
    encoding: String,
}

/// A front-to-back MCAP message stream over a file, built on the crate's sans-io reader.
struct McapStream {
    path: PathBuf,
    file: File,
    reader: LinearReader,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, ChannelInfo>,
    /// The file ended inside a record (a recording cut off): every complete message before
    /// the cut was yielded, as the event reader does (`event-formats.md` §1.4).
    truncated: bool,
}

/// One message of a stream.
struct StreamMessage {
    channel: ChannelInfo,
    data: Vec<u8>,
}

impl McapStream {
    fn open(path: &Path) -> Result<Self, EvalError> {
        let file = File::open(path).map_err(|source| EvalError::Io {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            file,
            reader: LinearReader::new(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            truncated: false,
        })
    }

    fn err(&self, reason: impl std::fmt::Display) -> EvalError {
        EvalError::Mcap {
            path: self.path.clone(),
            reason: reason.to_string(),
        }
    }

    /// The next message whose topic passes `want`; `None` at the end of the file.
    fn next(
        &mut self,
        want: &dyn Fn(&ChannelInfo) -> bool,
    ) -> Result<Option<StreamMessage>, EvalError> {
        loop {
            let event = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    self.truncated = true;
                    return Ok(None);
                }
                Some(Err(e)) => return Err(self.err(e)),
                Some(Ok(ev)) => ev,
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let n = self.file.read(self.reader.insert(need)).map_err(|source| {
                        EvalError::Io {
                            path: self.path.clone(),
                            source,
                        }
                    })?;
                    self.reader.notify_read(n);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => {
                    return Err(EvalError::Mcap {
                        path: self.path.clone(),
                        reason: e.to_string(),
                    })
                }
            };
            match record {
                Record::Schema { header, .. } => {
                    self.schemas.insert(header.id, header.name);
                }
                Record::Channel(c) => {
                    let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    self.channels.insert(
                        c.id,
                        ChannelInfo {
                            topic: c.topic,
                            schema,
                            encoding: c.message_encoding,
                        },
                    );
                }
                Record::Message { header, data } => {
                    if let Some(ch) = self.channels.get(&header.channel_id) {
                        if want(ch) {
                            return Ok(Some(StreamMessage {
                                channel: ch.clone(),
                                data: data.into_owned(),
                            }));
                        }
                    }
                }
                _ => {}
            }
        }
    }
}

fn is_image_schema(schema: &str) -> bool {
    matches!(schema, "sensor_msgs/Image" | "sensor_msgs/msg/Image")
}

fn decode_image<'a>(
    path: &Path,
    channel: &ChannelInfo,
    data: &'a [u8],
) -> Result<ImageMsg<'a>, EvalError> {
    let decoded = match channel.encoding.as_str() {
        "cdr" => decode_cdr(data),
        "ros1" => decode_ros1(data),
        other => {
            return Err(EvalError::Topic {
                path: path.to_owned(),
                reason: format!(
                    "topic {}: message encoding {other:?} is not cdr or ros1",
                    channel.topic
                ),
            })
        }
    };
    decoded.map_err(|source| EvalError::Image {
        path: path.to_owned(),
        topic: channel.topic.clone(),
        source,
    })
}

/// The depth image topics of a file with their header stamps (stream order).
#[derive(Debug, Clone)]
pub struct DepthTopic {
    pub topic: String,
    pub stamps_ns: Vec<u64>,
    /// The file is cut off; `stamps_ns` holds the messages before the cut.
    pub truncated: bool,
}

/// MVSEC's ground-truth depth topic, preferred when a file has several depth topics.
pub const MVSEC_DEPTH_TOPIC: &str = "/davis/left/depth_image_raw";

/// Finds the depth topic of `path` (`topic` if given, else the only image topic with a depth
/// encoding, else [`MVSEC_DEPTH_TOPIC`]) and collects its stamps.
pub fn scan_depth_topic(path: &Path, topic: Option<&str>) -> Result<DepthTopic, EvalError> {
    let mut stream = McapStream::open(path)?;
    let mut found: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    let want = |c: &ChannelInfo| is_image_schema(&c.schema) && topic.is_none_or(|t| t == c.topic);
    while let Some(msg) = stream.next(&want)? {
        let img = decode_image(path, &msg.channel, &msg.data)?;
        let depth_encoding = matches!(img.encoding.as_str(), "32FC1" | "16UC1" | "mono16");
        if depth_encoding || topic.is_some() {
            found
                .entry(msg.channel.topic.clone())
                .or_default()
                .push(img.stamp_ns);
        }
    }
    let chosen = match topic {
        Some(t) => t.to_owned(),
        None if found.len() == 1 => found.keys().next().cloned().unwrap_or_default(),
        None if found.contains_key(MVSEC_DEPTH_TOPIC) => MVSEC_DEPTH_TOPIC.to_owned(),
        None if found.is_empty() => {
            return Err(EvalError::NoDepthTopic {
                path: path.to_owned(),
            })
        }
        None => {
            return Err(EvalError::Topic {
                path: path.to_owned(),
                reason: format!(
                    "several depth topics, choose one: {}",
                    found.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            })
        }
    };
    let stamps_ns = found.remove(&chosen).ok_or_else(|| EvalError::Topic {
        path: path.to_owned(),
        reason: format!("no sensor_msgs/Image messages on topic {chosen}"),
    })?;
    Ok(DepthTopic {
        topic: chosen,
        stamps_ns,
        truncated: stream.truncated,
    })
}

/// Every depth map of `topic`, in metres, with its header stamp (stream order). For training
/// sets, which are read once and kept ([`crate::train`]); evaluation streams instead.
pub fn read_depth_maps(path: &Path, topic: &str) -> Result<Vec<(u64, Array2<f32>)>, EvalError> {
    let mut stream = McapStream::open(path)?;
    let want = |c: &ChannelInfo| is_image_schema(&c.schema) && c.topic == topic;
    let mut maps = Vec::new();
    while let Some(msg) = stream.next(&want)? {
        let stamp = decode_image(path, &msg.channel, &msg.data)?.stamp_ns;
        maps.push((stamp, depth_of(path, &msg)?));
    }
    Ok(maps)
}

/// The mean normalised log depth of some depth maps, over the pixels the metrics count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanDepth {
    /// Mean normalised log depth (what [`EvalConfig::constant_baseline`] takes).
    pub normalized: f32,
    /// Pixels averaged.
    pub pixels: u64,
    /// Maps read.
    pub maps: usize,
}

/// The mean normalised log depth over every valid pixel (the metrics' mask: not NaN, below the
/// clip distance) of every depth map of `paths` (each file's depth topic, chosen as
/// [`scan_depth_topic`] does), streamed. The best constant prediction of a training set in
/// log depth, and the baseline a network trained on it must beat.
pub fn mean_normalized_depth(
    paths: &[PathBuf],
    topic: Option<&str>,
    norm: &DepthNormalization,
) -> Result<MeanDepth, EvalError> {
    let mut accumulator = MeanDepthAccumulator::default();
    for path in paths {
        let found = scan_depth_topic(path, topic)?;
        let mut maps = DepthTopicReader::open(path, &found.topic)?;
        for j in 0..found.stamps_ns.len() {
            accumulator.add(maps.get(j)?.iter().copied(), norm);
        }
    }
    accumulator.finish().ok_or_else(|| EvalError::Mcap {
        path: paths.first().cloned().unwrap_or_default(),
        reason: "no valid depth pixel to average".into(),
    })
}

/// Sums of [`mean_normalized_depth`] (also used on a training set held in memory).
#[derive(Debug, Clone, Copy, Default)]
pub struct MeanDepthAccumulator {
    sum: f64,
    pixels: u64,
    maps: usize,
}

impl MeanDepthAccumulator {
    /// Adds one map of depths in metres.
    pub fn add(&mut self, metres: impl Iterator<Item = f32>, norm: &DepthNormalization) {
        for d in metres {
            let n = norm.to_normalized(d);
            // The evaluator's mask for normalised targets: not NaN and below 1 (spec §2).
            if n < 1.0 {
                self.sum += n as f64;
                self.pixels += 1;
            }
        }
        self.maps += 1;
    }

    /// The mean, or `None` without a valid pixel.
    pub fn finish(&self) -> Option<MeanDepth> {
        (self.pixels > 0).then(|| MeanDepth {
            normalized: (self.sum / self.pixels as f64) as f32,
            pixels: self.pixels,
            maps: self.maps,
        })
    }
}

/// Stamps sorted for nearest-stamp look-ups ([`pair_by_stamp`], ground-truth panels of `infer`).
#[derive(Debug, Clone, Default)]
pub struct StampIndex {
    sorted: Vec<(u64, usize)>,
}

impl StampIndex {
    /// Indexes `stamps` (any order); [`Self::nearest`] answers positions in `stamps`.
    pub fn new(stamps: &[u64]) -> Self {
        let mut sorted: Vec<(u64, usize)> = stamps.iter().copied().zip(0..).collect();
        sorted.sort();
        Self { sorted }
    }

    pub fn len(&self) -> usize {
        self.sorted.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sorted.is_empty()
    }

    /// The position of the stamp nearest `s`, if within `tolerance_ns`; ties go to the
    /// earlier stamp.
    pub fn nearest(&self, s: u64, tolerance_ns: u64) -> Option<usize> {
        let at = self.sorted.partition_point(|&(t, _)| t < s);
        let candidates = [at.checked_sub(1), Some(at)];
        let &(t, j) = candidates
            .into_iter()
            .flatten()
            .filter_map(|k| self.sorted.get(k))
            .min_by_key(|(t, _)| t.abs_diff(s))?;
        (t.abs_diff(s) <= tolerance_ns).then_some(j)
    }
}

/// For each prediction (by index), the target whose stamp is nearest, if within
/// `tolerance_ns`; ties go to the earlier target. Stamps may come in any order.
pub fn pair_by_stamp(pred: &[u64], target: &[u64], tolerance_ns: u64) -> Vec<(usize, usize)> {
    let index = StampIndex::new(target);
    pred.iter()
        .enumerate()
        .filter_map(|(i, &s)| Some((i, index.nearest(s, tolerance_ns)?)))
        .collect()
}

/// The depth maps (metres) of one image topic of an MCAP file, by position in stream order
/// (the positions of [`DepthTopic::stamps_ns`]), streamed front to back: asking for an earlier
/// position than the last restarts the stream, which costs time, not memory. The last map is
/// kept, so asking for it again is free.
pub struct DepthTopicReader {
    path: PathBuf,
    topic: String,
    stream: McapStream,
    /// Messages of the topic read so far.
    at: usize,
    cached: Option<(usize, Array2<f32>)>,
}

impl DepthTopicReader {
    pub fn open(path: &Path, topic: &str) -> Result<Self, EvalError> {
        Ok(Self {
            path: path.to_owned(),
            topic: topic.to_owned(),
            stream: McapStream::open(path)?,
            at: 0,
            cached: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// The map at position `j` of the topic.
    pub fn get(&mut self, j: usize) -> Result<&Array2<f32>, EvalError> {
        if self.cached.as_ref().is_none_or(|(k, _)| *k != j) {
            if j < self.at {
                self.stream = McapStream::open(&self.path)?;
                self.at = 0;
            }
            let topic = self.topic.clone();
            let want = |c: &ChannelInfo| is_image_schema(&c.schema) && c.topic == topic;
            let depth = loop {
                let msg = self.stream.next(&want)?.ok_or_else(|| EvalError::Mcap {
                    path: self.path.clone(),
                    reason: "file changed while reading".into(),
                })?;
                self.at += 1;
                if self.at - 1 == j {
                    break depth_of(&self.path, &msg)?;
                }
            };
            self.cached = Some((j, depth));
        }
        match &self.cached {
            Some((_, depth)) => Ok(depth),
            None => unreachable!("just cached"),
        }
    }
}

/// Options of [`evaluate_mcaps`].
#[derive(Debug, Clone)]
pub struct McapPairing {
    pub pred_topic: Option<String>,
    pub target_topic: Option<String>,
    pub tolerance_ns: u64,
}

impl Default for McapPairing {
    fn default() -> Self {
        Self {
            pred_topic: None,
            target_topic: None,
            // Half of MVSEC's 20 Hz depth period would pair neighbours; 10 ms does not.
            tolerance_ns: 10_000_000,
        }
    }
}

/// The outcome of [`evaluate_mcaps`].
#[derive(Debug, Clone)]
pub struct McapEvaluation {
    pub metrics: Metrics,
    pub pred_topic: String,
    pub target_topic: String,
    pub pred_count: usize,
    pub target_count: usize,
    /// Predictions paired with a target (each a frame of `metrics`).
    pub paired: usize,
    /// Either file was cut off (evaluated up to the cut).
    pub pred_truncated: bool,
    pub target_truncated: bool,
}

/// Scores a prediction MCAP against a ground-truth MCAP. Depth comes in metres from both
/// (`32FC1`, or `16UC1` millimetres with 0 = none), so `config.units` is taken as
/// [`Units::Metres`].
pub fn evaluate_mcaps(
    pred_path: &Path,
    target_path: &Path,
    pairing: &McapPairing,
    config: EvalConfig,
) -> Result<McapEvaluation, EvalError> {
    let pred = scan_depth_topic(pred_path, pairing.pred_topic.as_deref())?;
    let target = scan_depth_topic(target_path, pairing.target_topic.as_deref())?;
    let pairs = pair_by_stamp(&pred.stamps_ns, &target.stamps_ns, pairing.tolerance_ns);
    if pairs.is_empty() {
        return Err(EvalError::NoPairs {
            tolerance_ms: pairing.tolerance_ns as f64 / 1e6,
            pred_count: pred.stamps_ns.len(),
            target_count: target.stamps_ns.len(),
        });
    }
    let mut ev = Evaluator::new(EvalConfig {
        units: Units::Metres,
        ..config
    });
    // Targets needed, in the order the predictions need them; when a target is needed again
    // after a later one (unordered stamps) its stream restarts, which costs time, not memory.
    let mut pred_maps = DepthTopicReader::open(pred_path, &pred.topic)?;
    let mut target_maps = DepthTopicReader::open(target_path, &target.topic)?;
    for &(i, j) in &pairs {
        let pred_depth = pred_maps.get(i)?;
        let target_depth = target_maps.get(j)?;
        ev.add_frame(pred_depth.view(), target_depth.view())
            .map_err(|e| EvalError::Mcap {
                path: pred_path.to_owned(),
                reason: format!("prediction {i} against target {j}: {e}"),
            })?;
    }
    Ok(McapEvaluation {
        metrics: ev.finish(),
        pred_topic: pred.topic,
        target_topic: target.topic,
        pred_count: pred.stamps_ns.len(),
        target_count: target.stamps_ns.len(),
        paired: pairs.len(),
        pred_truncated: pred.truncated,
        target_truncated: target.truncated,
    })
}

fn depth_of(path: &Path, msg: &StreamMessage) -> Result<Array2<f32>, EvalError> {
    decode_image(path, &msg.channel, &msg.data)?
        .depth_metres()
        .map_err(|source| EvalError::Image {
            path: path.to_owned(),
            topic: msg.channel.topic.clone(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamp_pairing_nearest_within_tolerance() {
        let target = [100, 200, 300];
        let pred = [101, 149, 151, 260, 1000, 199];
        let pairs = pair_by_stamp(&pred, &target, 45);
        assert_eq!(pairs, vec![(0, 0), (3, 2), (5, 1)]);
        let pairs = pair_by_stamp(&pred, &target, 60);
        assert_eq!(pairs, vec![(0, 0), (1, 0), (2, 1), (3, 2), (5, 1)]);
        assert!(pair_by_stamp(&pred, &[], 10).is_empty());
    }
}
