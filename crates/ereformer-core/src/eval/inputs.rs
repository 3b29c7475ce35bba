//! Where evaluation data comes from: folders of `.npy` maps as the reference's `test.py` writes
//! them (evaluation §1), or MCAP files with a depth `sensor_msgs/Image` topic (MVSEC's
//! `/davis/left/depth_image_raw` layout, or what [`crate::output`] writes), paired by stamp.
//!
//! MCAP files are streamed twice, never held whole: once for the stamps, once in lock-step
//! for the pixels, so a long recording costs one frame of memory per side.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use ndarray::{Array2, ArrayD, Ix2};
use ndarray_npy::ReadNpyExt;

use super::{EvalConfig, EvalError, Evaluator, Metrics, Units};
use crate::depth::image_msg::{decode_cdr, decode_ros1, ImageMsg};
use crate::depth::DepthNormalization;
use crate::events::containers::MessageContainer;
use crate::events::formats::hdf5::{self, MvsecDepth};
use crate::events::mcap_reader::{McapItem, McapReader, Warning};
use crate::events::recording::{detect_format, open_container, RecordingFormat};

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

/// Where the messages of a depth stream come from: the hardened MCAP reader, or a ROS 1 bag /
/// rosbag2 container yielding the same records.
enum ItemSource {
    Mcap(McapReader<BufReader<File>>),
    Container(Box<dyn MessageContainer>),
}

/// A front-to-back message stream over a recording with ROS messages (MCAP, ROS 1 bag,
/// rosbag2), through the same readers as the events, so damaged and hostile files end in the
/// same clear errors.
struct McapStream {
    source: ItemSource,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, ChannelInfo>,
    /// The file ended inside a record (a recording cut off): every complete message before
    /// the cut was yielded, as the event reader does.
    truncated: bool,
}

/// One message of a stream.
struct StreamMessage {
    channel: ChannelInfo,
    data: Vec<u8>,
    /// File offset of the message record, or of the chunk that holds it.
    offset: u64,
}

impl McapStream {
    fn open(path: &Path) -> Result<Self, EvalError> {
        let format = detect_format(path)?;
        let source = match format {
            RecordingFormat::Mcap => ItemSource::Mcap(McapReader::open(path, Default::default())?),
            RecordingFormat::Ros1Bag | RecordingFormat::Rosbag2 => {
                ItemSource::Container(open_container(path, format, false)?)
            }
            // RAW, DAT, AEDAT4 and DSEC files carry events only.
            _ => {
                return Err(EvalError::NoDepthTopic {
                    path: path.to_owned(),
                })
            }
        };
        Ok(Self {
            source,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            truncated: false,
        })
    }

    /// Goes back to the record at `offset` of an MCAP file, keeping the schemas and channels
    /// read before it; `false` for other containers, which can only restart.
    fn resume_at(&mut self, path: &Path, offset: u64) -> Result<bool, EvalError> {
        match &mut self.source {
            ItemSource::Mcap(m) => {
                *m = McapReader::open_at(path, Default::default(), offset)?;
                self.truncated = false;
                Ok(true)
            }
            ItemSource::Container(_) => Ok(false),
        }
    }

    /// The next message whose topic passes `want`; `None` at the end of the file.
    fn next(
        &mut self,
        want: &dyn Fn(&ChannelInfo) -> bool,
    ) -> Result<Option<StreamMessage>, EvalError> {
        loop {
            let item = match &mut self.source {
                ItemSource::Mcap(m) => m.next_item()?,
                ItemSource::Container(c) => c.next_item()?,
            };
            let Some(item) = item else {
                let warnings = match &mut self.source {
                    ItemSource::Mcap(m) => m.take_warnings(),
                    ItemSource::Container(c) => c.take_warnings(),
                };
                if warnings
                    .iter()
                    .any(|w| matches!(w, Warning::Truncated { .. }))
                {
                    self.truncated = true;
                }
                return Ok(None);
            };
            match item {
                McapItem::Schema(s) => {
                    self.schemas.insert(s.id, s.name);
                }
                McapItem::Channel(c) => {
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
                McapItem::Message(m) => {
                    if let Some(ch) = self.channels.get(&m.channel_id) {
                        if want(ch) {
                            return Ok(Some(StreamMessage {
                                channel: ch.clone(),
                                data: m.data,
                                offset: m.offset,
                            }));
                        }
                    }
                }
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
    if let Some(gt) = Hdf5Depth::open(path, topic)? {
        return Ok(DepthTopic {
            topic: gt.topic.clone(),
            stamps_ns: gt.stamps_ns()?,
            truncated: false,
        });
    }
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
    if let Some(gt) = Hdf5Depth::open(path, Some(topic))? {
        let stamps = gt.stamps_ns()?;
        let mut maps = Vec::with_capacity(stamps.len());
        for (j, stamp) in stamps.into_iter().enumerate() {
            maps.push((stamp, gt.maps.read(j)?));
        }
        return Ok(maps);
    }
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
            // The evaluator's mask for normalised targets: not NaN and below 1 (evaluation §2).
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

/// The ground-truth depth of MVSEC's HDF5 layout: `davis/<camera>/depth_image_raw` with its
/// `_ts` stamps, in the `*_gt.hdf5` file beside a `*_data.hdf5` (either may be given).
struct Hdf5Depth {
    maps: MvsecDepth,
    /// The ROS topic MVSEC's bags carry the same maps on, so outputs and messages name them
    /// alike whatever the container.
    topic: String,
}

impl Hdf5Depth {
    /// `Ok(None)` when `path` is not HDF5. `topic` picks the camera (`/davis/right/...` or
    /// `davis/right`); the left one by default.
    fn open(path: &Path, topic: Option<&str>) -> Result<Option<Self>, EvalError> {
        if path.is_dir() || detect_format(path)? != RecordingFormat::Hdf5 {
            return Ok(None);
        }
        let camera = topic.map(|t| {
            t.trim_start_matches('/')
                .trim_end_matches('/')
                .trim_end_matches("/depth_image_raw")
                .to_owned()
        });
        let gt = mvsec_ground_truth_file(path);
        // DSEC files, and MVSEC data files without their `_gt` beside them, hold no depth.
        if !matches!(
            hdf5::probe(&gt, camera.as_deref()),
            Ok(hdf5::Hdf5Layout::MvsecDepth { .. })
        ) {
            return Err(EvalError::NoDepthTopic {
                path: path.to_owned(),
            });
        }
        let maps = MvsecDepth::open(&gt, camera.as_deref())?;
        let topic = format!("/{}/depth_image_raw", maps.camera());
        Ok(Some(Self { maps, topic }))
    }

    fn stamps_ns(&self) -> Result<Vec<u64>, EvalError> {
        self.maps
            .stamps_ns()
            .into_iter()
            .enumerate()
            .map(|(j, s)| {
                u64::try_from(s).map_err(|_| EvalError::Topic {
                    path: self.maps.path().to_owned(),
                    reason: format!("{}: depth stamp {j} is negative ({s} ns)", self.topic),
                })
            })
            .collect()
    }
}

/// MVSEC ships events in `NAME_data.hdf5` and depth in `NAME_gt.hdf5`: given the data file,
/// the ground-truth file beside it when there is one; else `path` itself.
pub fn mvsec_ground_truth_file(path: &Path) -> PathBuf {
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
        return path.to_owned();
    };
    match name.rfind("_data.") {
        Some(at) => {
            let gt = path.with_file_name(format!("{}_gt.{}", &name[..at], &name[at + 6..]));
            if gt.is_file() {
                gt
            } else {
                path.to_owned()
            }
        }
        None => path.to_owned(),
    }
}

/// Where a [`DepthTopicReader`] reads its maps.
enum MapSource {
    Messages(McapStream),
    Hdf5(Hdf5Depth),
}

/// The depth maps (metres) of one image topic of a recording, by position in stream order
/// (the positions of [`DepthTopic::stamps_ns`]). Message containers are streamed front to back;
/// asking for an earlier position than the last goes back to the MCAP chunk (or record) that
/// holds it, so pairing maps whose stamps are out of order costs a chunk a map, not a pass over
/// the file (ROS 1 bags and rosbag2 folders restart the stream). HDF5 ground truth reads the one
/// map asked for. The last map is kept, so asking for it again is free.
pub struct DepthTopicReader {
    path: PathBuf,
    topic: String,
    source: MapSource,
    /// Messages of the topic read so far.
    at: usize,
    /// The file offset of each of those messages (its record's, or its chunk's).
    offsets: Vec<u64>,
    cached: Option<(usize, Array2<f32>)>,
}

impl DepthTopicReader {
    pub fn open(path: &Path, topic: &str) -> Result<Self, EvalError> {
        let source = match Hdf5Depth::open(path, Some(topic))? {
            Some(gt) => MapSource::Hdf5(gt),
            None => MapSource::Messages(McapStream::open(path)?),
        };
        Ok(Self {
            path: path.to_owned(),
            topic: topic.to_owned(),
            source,
            at: 0,
            offsets: Vec::new(),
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
            let depth = match &mut self.source {
                MapSource::Hdf5(gt) => gt.maps.read(j)?,
                MapSource::Messages(stream) => {
                    if j < self.at {
                        let offset = self.offsets[j];
                        if stream.resume_at(&self.path, offset)? {
                            // Offsets grow in file order: the chunk's first message of the topic.
                            self.at = self.offsets.partition_point(|&o| o < offset);
                        } else {
                            *stream = McapStream::open(&self.path)?;
                            self.at = 0;
                        }
                        self.offsets.truncate(self.at);
                    }
                    let topic = self.topic.clone();
                    let want = |c: &ChannelInfo| is_image_schema(&c.schema) && c.topic == topic;
                    loop {
                        let msg = stream.next(&want)?.ok_or_else(|| EvalError::Mcap {
                            path: self.path.clone(),
                            reason: "file changed while reading".into(),
                        })?;
                        self.at += 1;
                        self.offsets.push(msg.offset);
                        if self.at - 1 == j {
                            break depth_of(&self.path, &msg)?;
                        }
                    }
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

    /// Maps asked for out of order (stamps that run backwards) come back right, the reader
    /// going back chunk by chunk rather than from the start of the file.
    #[test]
    fn depth_maps_read_backwards_across_chunks() {
        use crate::output::{create, DepthFrame, DepthWriter, OutputConfig, OutputFormat};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("depth.mcap");
        let writer_config = OutputConfig::new(&path, OutputFormat::Mcap);
        let mut writer = create(&writer_config).unwrap();
        let n = 24u64;
        for k in 0..n {
            // 64 KiB of incompressible-ish depth per map: the file holds several chunks.
            let depth = ndarray::Array2::from_shape_fn((128, 128), |(r, c)| {
                1.0 + ((k * 7919 + r as u64 * 131 + c as u64 * 17) % 1000) as f32 / 7.0
            });
            // Stamps run backwards through the file.
            let stamp = 1_000_000_000 + (n - k) * 50_000_000;
            writer.write(&DepthFrame::new(k, stamp, depth)).unwrap();
        }
        writer.finish().unwrap();
        let topic = scan_depth_topic(&path, None).unwrap();
        assert_eq!(topic.stamps_ns.len(), n as usize);
        let mut reader = DepthTopicReader::open(&path, &topic.topic).unwrap();
        let last = reader.get(n as usize - 1).unwrap().clone();
        assert!(
            reader.offsets.windows(2).any(|w| w[0] != w[1]),
            "one chunk only"
        );
        for j in (0..n as usize).rev() {
            let map = reader.get(j).unwrap();
            let want = 1.0 + ((j as u64 * 7919 + 3 * 131 + 5 * 17) % 1000) as f32 / 7.0;
            assert_eq!(map[[3, 5]], want, "map {j}");
        }
        assert_eq!(reader.get(n as usize - 1).unwrap(), &last);
    }
}
