//! Training data: MCAP recordings with an event topic and a depth topic (MVSEC's layout, or what
//! `ereformer simulate` writes), cut into sequences of L consecutive (events, depth) pairs
//! (architecture §15.1, §15.3, §15.4).
//!
//! Item k of a recording is the bin of events between depth stamps k−1 and k (binned with
//! [`BinningMode::Stamps`]) turned into the network input by a [`TensorBuilder`], paired with
//! depth map k. The first depth map has no interval before it and is not an item. Every
//! recording is read once and kept in memory.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::TrainError;
use crate::binning::{Binner, BinningConfig, BinningMode};
use crate::depth::DepthNormalization;
use crate::eval::inputs::{read_depth_maps, scan_depth_topic, MeanDepthAccumulator};
use crate::events::{ReaderOptions, Recording as EventRecording};
use crate::tensors::{Representation, TensorBuilder, TensorOptions};

/// How recordings are read and sequences are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetConfig {
    /// Event topic; `None` picks the only one.
    pub event_topic: Option<String>,
    /// Depth topic; `None` picks the only depth image topic (else MVSEC's).
    pub depth_topic: Option<String>,
    pub representation: Representation,
    /// L, the steps of one sequence (16).
    pub sequence_length: usize,
    /// Training crop `(height, width)`; `None`: whole frames, every sequence at its own
    /// recording's size (rescaled by at least 1 and cropped back to that size), so that one set
    /// can mix sensor sizes.
    pub crop: Option<(usize, usize)>,
    /// Scale ratios drawn per sequence ({0.9, 1, 1.1}).
    pub scales: Vec<f64>,
    /// Horizontal flip with probability ½.
    pub flip: bool,
    pub normalization: DepthNormalization,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            event_topic: None,
            depth_topic: None,
            representation: Representation::Frame,
            sequence_length: 16,
            crop: Some((224, 224)),
            scales: vec![0.9, 1.0, 1.1],
            flip: true,
            normalization: DepthNormalization::default(),
        }
    }
}

/// One (input, depth) pair at full sensor size.
#[derive(Debug, Clone)]
pub struct Item {
    /// `[C, H, W]`.
    pub input: Array3<f32>,
    /// Metres, NaN where there is no ground truth.
    pub depth_m: Array2<f32>,
    pub stamp_ns: u64,
}

/// A recording's items, in time order.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    pub items: Vec<Item>,
    /// Sensor `(height, width)`.
    pub size: (usize, usize),
}

impl Recording {
    /// Reads `path`: the depth topic's maps and stamps, then the events binned between them.
    pub fn load(path: &Path, config: &DatasetConfig) -> Result<Self, TrainError> {
        let topic = scan_depth_topic(path, config.depth_topic.as_deref())?;
        let maps = read_depth_maps(path, &topic.topic)?;
        let data_err = |reason: String| TrainError::Data {
            path: path.to_owned(),
            reason,
        };
        if maps.len() < 2 {
            return Err(data_err(format!(
                "depth topic {} has {} map(s); pairing events with depth needs at least 2",
                topic.topic,
                maps.len()
            )));
        }
        let stamps_us: Vec<i64> = maps.iter().map(|(s, _)| (*s / 1000) as i64).collect();
        if let Some(k) = (1..stamps_us.len()).find(|&k| stamps_us[k] <= stamps_us[k - 1]) {
            return Err(data_err(format!(
                "depth stamps must increase: map {k} at {} µs follows {} µs",
                stamps_us[k],
                stamps_us[k - 1]
            )));
        }
        // Files that state no sensor size (MVSEC's HDF5) take the depth maps' size: ground
        // truth is at the sensor's resolution.
        let map_size = maps
            .first()
            .map(|(_, m)| (m.dim().1 as u32, m.dim().0 as u32));
        let mut reader = EventRecording::open(
            path,
            ReaderOptions {
                topic: config.event_topic.clone(),
                sensor_size: map_size,
                ..Default::default()
            },
        )?;
        let sensor = reader.sensor_size()?.ok_or_else(|| {
            data_err(format!(
                "event topic {} gives no sensor size",
                reader.topic_name().unwrap_or("of the file")
            ))
        })?;
        let size = (sensor.1 as usize, sensor.0 as usize);
        if let Some((k, (_, map))) = maps.iter().enumerate().find(|(_, (_, m))| m.dim() != size) {
            return Err(data_err(format!(
                "depth map {k} is {}x{} but the event sensor is {}x{} (height x width)",
                map.dim().0,
                map.dim().1,
                size.0,
                size.1
            )));
        }
        let mut builder =
            TensorBuilder::new(config.representation, sensor, TensorOptions::default())?;
        let binner = Binner::new(
            reader.by_ref(),
            BinningConfig::new(BinningMode::Stamps(stamps_us), sensor),
        )?;
        let mut maps = maps.into_iter();
        let mut items = Vec::new();
        for bin in binner {
            let bin = bin?;
            if bin.reset && bin.index > 0 {
                builder.reset();
            }
            let input = builder.build(&bin);
            let Some((stamp_ns, depth_m)) = maps.next() else {
                break;
            };
            // Bin 0 ends at the first depth stamp but starts wherever the events do.
            if bin.index > 0 {
                items.push(Item {
                    input,
                    depth_m,
                    stamp_ns,
                });
            }
        }
        Ok(Self {
            path: path.to_owned(),
            items,
            size,
        })
    }
}

/// Where a sequence starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SequenceRef {
    pub recording: usize,
    pub start: usize,
}

/// How one sequence is transformed; the same for all its steps, inputs and depth alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    pub scale: f64,
    pub flip: bool,
    /// Top-left corner of the crop in the rescaled image.
    pub row0: usize,
    pub col0: usize,
}

/// One step of a batch: inputs `[B, C, h, w]` and normalised targets `[B, 1, h, w]`, row-major.
#[derive(Debug, Clone)]
pub struct BatchStep {
    pub input: Vec<f32>,
    pub target: Vec<f32>,
}

/// A batch of B sequences of L steps at the crop size.
#[derive(Debug, Clone)]
pub struct Batch {
    pub steps: Vec<BatchStep>,
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
}

/// The recordings of a training set and its non-overlapping sequences (windows start every L
/// items, as the reference's `step_size` = L).
#[derive(Debug, Clone)]
pub struct TrainingSet {
    pub recordings: Vec<Recording>,
    pub sequences: Vec<SequenceRef>,
    pub config: DatasetConfig,
}

impl TrainingSet {
    pub fn load(paths: &[PathBuf], config: &DatasetConfig) -> Result<Self, TrainError> {
        if config.sequence_length == 0 {
            return Err(TrainError::Config("the sequence length must be ≥ 1".into()));
        }
        let recordings = paths
            .iter()
            .map(|p| Recording::load(p, config))
            .collect::<Result<Vec<_>, _>>()?;
        Self::from_recordings(recordings, config)
    }

    pub fn from_recordings(
        recordings: Vec<Recording>,
        config: &DatasetConfig,
    ) -> Result<Self, TrainError> {
        let l = config.sequence_length;
        let min_scale = config.scales.iter().copied().fold(f64::INFINITY, f64::min);
        if config.scales.is_empty() || !(min_scale > 0.0) {
            return Err(TrainError::Config(format!(
                "scales must be > 0, got {:?}",
                config.scales
            )));
        }
        if config.crop.is_none() && min_scale < 1.0 {
            return Err(TrainError::Config(format!(
                "whole-frame training rescales and crops back to the sensor's size: scales must be ≥ 1, got {:?}",
                config.scales
            )));
        }
        let mut sequences = Vec::new();
        for (r, rec) in recordings.iter().enumerate() {
            let (ch, cw) = config.crop.unwrap_or(rec.size);
            let (h, w) = scaled(rec.size, min_scale);
            if h < ch || w < cw {
                return Err(TrainError::Data {
                    path: rec.path.clone(),
                    reason: format!(
                        "the {ch}x{cw} crop does not fit the {}x{} sensor rescaled by {min_scale} ({h}x{w})",
                        rec.size.0, rec.size.1
                    ),
                });
            }
            sequences.extend((0..rec.items.len() / l).map(|k| SequenceRef {
                recording: r,
                start: k * l,
            }));
        }
        Ok(Self {
            recordings,
            sequences,
            config: config.clone(),
        })
    }

    /// The `(height, width)` a sequence is trained at: the crop, or its recording's size.
    pub fn train_size(&self, seq: SequenceRef) -> (usize, usize) {
        self.config
            .crop
            .unwrap_or(self.recordings[seq.recording].size)
    }

    /// The batches of epoch `epoch`, as indices into [`TrainingSet::sequences`]: the seeded
    /// shuffle walked in order, each sequence joining the open batch of its training size and a
    /// batch closing once it holds `batch_size`; a size's last incomplete batch is left out.
    /// With one size this is the shuffle cut into consecutive batches.
    pub fn epoch_batches(&self, batch_size: usize, seed: u64, epoch: u64) -> Vec<Vec<usize>> {
        let mut open: Vec<((usize, usize), Vec<usize>)> = Vec::new();
        let mut batches = Vec::new();
        for i in epoch_order(self.sequences.len(), seed, epoch) {
            let size = self.train_size(self.sequences[i]);
            let slot = match open.iter().position(|(s, _)| *s == size) {
                Some(k) => k,
                None => {
                    open.push((size, Vec::with_capacity(batch_size)));
                    open.len() - 1
                }
            };
            open[slot].1.push(i);
            if open[slot].1.len() == batch_size {
                batches.push(std::mem::take(&mut open[slot].1));
            }
        }
        batches
    }

    /// Batches in every epoch (the same in each: the shuffle changes which, not how many).
    pub fn batches_per_epoch(&self, batch_size: usize) -> usize {
        self.epoch_batches(batch_size, 0, 0).len()
    }

    /// The mean normalised log depth of every valid ground-truth pixel (the best constant
    /// prediction in log depth; `None` without a valid pixel).
    pub fn mean_normalized_depth(&self) -> Option<f32> {
        let mut acc = MeanDepthAccumulator::default();
        for item in self.recordings.iter().flat_map(|r| &r.items) {
            acc.add(item.depth_m.iter().copied(), &self.config.normalization);
        }
        acc.finish().map(|m| m.normalized)
    }

    pub fn augmentation(&self, seq: SequenceRef, rng: &mut ChaCha8Rng) -> Augmentation {
        let c = &self.config;
        let scale = c.scales[rng.random_range(0..c.scales.len())];
        let flip = c.flip && rng.random_bool(0.5);
        let (h, w) = scaled(self.recordings[seq.recording].size, scale);
        let (ch, cw) = self.train_size(seq);
        Augmentation {
            scale,
            flip,
            row0: rng.random_range(0..=h - ch),
            col0: rng.random_range(0..=w - cw),
        }
    }

    /// Assembles a batch from sequences and their transformations; they must share one
    /// training size (as [`TrainingSet::epoch_batches`] groups them).
    pub fn batch(&self, picks: &[(SequenceRef, Augmentation)]) -> Result<Batch, TrainError> {
        let (ch, cw) = match picks.first() {
            Some((seq, _)) => self.train_size(*seq),
            None => return Err(TrainError::Config("a batch needs a sequence".into())),
        };
        if let Some((seq, _)) = picks.iter().find(|(s, _)| self.train_size(*s) != (ch, cw)) {
            let (h, w) = self.train_size(*seq);
            return Err(TrainError::Config(format!(
                "one batch mixes training sizes {ch}x{cw} and {h}x{w}"
            )));
        }
        let channels = self.config.representation.channels();
        let norm = self.config.normalization;
        let steps = (0..self.config.sequence_length)
            .map(|t| {
                let mut input = Vec::with_capacity(picks.len() * channels * ch * cw);
                let mut target = Vec::with_capacity(picks.len() * ch * cw);
                for (seq, aug) in picks {
                    let rec = &self.recordings[seq.recording];
                    let item = &rec.items[seq.start + t];
                    let map = SampleMap::new(rec.size, *aug, (ch, cw));
                    for c in 0..channels {
                        let plane = item.input.index_axis(ndarray::Axis(0), c);
                        map.gather(|r, col| plane[[r, col]], &mut input);
                    }
                    // Rescaling by r brings the scene 1/r closer (the reference divides the
                    // depth by r).
                    map.gather(
                        |r, col| norm.to_normalized(item.depth_m[[r, col]] / aug.scale as f32),
                        &mut target,
                    );
                }
                BatchStep { input, target }
            })
            .collect();
        Ok(Batch {
            steps,
            batch: picks.len(),
            channels,
            height: ch,
            width: cw,
        })
    }
}

/// `(int(H·r), int(W·r))`, as the reference's resize.
fn scaled(size: (usize, usize), r: f64) -> (usize, usize) {
    ((size.0 as f64 * r) as usize, (size.1 as f64 * r) as usize)
}

/// Output pixel → source pixel of one augmentation: nearest-neighbour rescale (PyTorch's
/// `floor(dst · in / out)`, as [`crate::tensors::resize_nearest`]), flip, crop.
struct SampleMap {
    rows: Vec<usize>,
    cols: Vec<usize>,
}

impl SampleMap {
    fn new(size: (usize, usize), aug: Augmentation, crop: (usize, usize)) -> Self {
        let (h, w) = size;
        let (sh, sw) = scaled(size, aug.scale);
        let rows = (0..crop.0)
            .map(|i| ((i + aug.row0) * h / sh).min(h - 1))
            .collect();
        let cols = (0..crop.1)
            .map(|j| {
                let x = j + aug.col0;
                let x = if aug.flip { sw - 1 - x } else { x };
                (x * w / sw).min(w - 1)
            })
            .collect();
        Self { rows, cols }
    }

    fn gather(&self, value: impl Fn(usize, usize) -> f32, out: &mut Vec<f32>) {
        for &r in &self.rows {
            out.extend(self.cols.iter().map(|&c| value(r, c)));
        }
    }
}

/// The order of the sequences in epoch `epoch`: a seeded shuffle, so that a resumed run sees
/// the same order.
pub fn epoch_order(count: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..count).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch, 0x5eed_0f_e90c));
    for i in (1..count).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    order
}

/// A seed for `(seed, a, b)`: splitmix64 of their combination, so that nearby steps draw
/// unrelated augmentations.
pub fn mix(seed: u64, a: u64, b: u64) -> u64 {
    let mut z = seed ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.rotate_left(32);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording(n: usize, size: (usize, usize)) -> Recording {
        let (h, w) = size;
        Recording {
            path: "mem".into(),
            items: (0..n)
                .map(|k| Item {
                    input: Array3::from_shape_fn((3, h, w), |(c, y, x)| {
                        (c * 100 + y * w + x) as f32
                    }),
                    depth_m: Array2::from_shape_fn((h, w), |(y, x)| {
                        2.0 + (y * w + x) as f32 + k as f32
                    }),
                    stamp_ns: k as u64,
                })
                .collect(),
            size,
        }
    }

    #[test]
    fn sequences_are_non_overlapping_windows_of_l() {
        let config = DatasetConfig {
            sequence_length: 4,
            crop: Some((2, 3)),
            ..DatasetConfig::default()
        };
        let set =
            TrainingSet::from_recordings(vec![recording(9, (4, 5)), recording(4, (4, 5))], &config)
                .unwrap();
        let starts: Vec<_> = set
            .sequences
            .iter()
            .map(|s| (s.recording, s.start))
            .collect();
        assert_eq!(starts, vec![(0, 0), (0, 4), (1, 0)]);
    }

    #[test]
    fn flip_and_crop_move_inputs_and_depth_together() {
        let config = DatasetConfig {
            sequence_length: 1,
            crop: Some((2, 3)),
            ..DatasetConfig::default()
        };
        let set = TrainingSet::from_recordings(vec![recording(1, (4, 5))], &config).unwrap();
        let seq = set.sequences[0];
        let aug = Augmentation {
            scale: 1.0,
            flip: true,
            row0: 1,
            col0: 2,
        };
        let batch = set.batch(&[(seq, aug)]).unwrap();
        // Rows 1..3; flipped columns x = 2, 3, 4 of the flipped image are 2, 1, 0 of the source.
        let step = &batch.steps[0];
        assert_eq!(&step.input[..6], &[7.0, 6.0, 5.0, 12.0, 11.0, 10.0]);
        let norm = DepthNormalization::default();
        assert_eq!(step.target[0], norm.to_normalized(2.0 + 7.0));
        assert_eq!(step.target[5], norm.to_normalized(2.0 + 10.0));
    }

    #[test]
    fn a_crop_larger_than_the_sensor_is_an_error() {
        let config = DatasetConfig {
            crop: Some((8, 8)),
            ..DatasetConfig::default()
        };
        let err = TrainingSet::from_recordings(vec![recording(1, (4, 5))], &config).unwrap_err();
        assert!(err.to_string().contains("8x8 crop"), "{err}");
    }

    #[test]
    fn whole_frames_batch_each_size_apart() {
        let config = DatasetConfig {
            sequence_length: 2,
            crop: None,
            scales: vec![1.0, 1.5],
            ..DatasetConfig::default()
        };
        // Sizes: 4x5 (3 sequences), 6x8 (2), 6x8 (2 more): 7 sequences, batches of 2.
        let recs = vec![
            recording(6, (4, 5)),
            recording(4, (6, 8)),
            recording(4, (6, 8)),
        ];
        let set = TrainingSet::from_recordings(recs, &config).unwrap();
        assert_eq!(set.sequences.len(), 7);
        assert_eq!(set.batches_per_epoch(2), 1 + 2);
        for epoch in 0..4 {
            let batches = set.epoch_batches(2, 9, epoch);
            assert_eq!(batches.len(), 3);
            let mut seen = std::collections::HashSet::new();
            for b in &batches {
                assert_eq!(b.len(), 2);
                assert!(
                    b.iter().all(|&i| seen.insert(i)),
                    "a sequence twice in epoch {epoch}"
                );
                let sizes: Vec<_> = b
                    .iter()
                    .map(|&i| set.train_size(set.sequences[i]))
                    .collect();
                assert_eq!(sizes[0], sizes[1]);
                let picks: Vec<_> = b
                    .iter()
                    .map(|&i| {
                        let seq = set.sequences[i];
                        let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
                        (seq, set.augmentation(seq, &mut rng))
                    })
                    .collect();
                let batch = set.batch(&picks).unwrap();
                assert_eq!((batch.height, batch.width), sizes[0]);
                assert_eq!(batch.steps[0].target.len(), 2 * sizes[0].0 * sizes[0].1);
            }
        }
        // One size: the shuffle cut into consecutive batches, as with a crop.
        let one = TrainingSet::from_recordings(vec![recording(8, (4, 5))], &config).unwrap();
        let order = epoch_order(4, 9, 1);
        assert_eq!(
            one.epoch_batches(2, 9, 1),
            vec![order[..2].to_vec(), order[2..].to_vec()]
        );
    }

    #[test]
    fn a_batch_of_two_sizes_is_an_error() {
        let config = DatasetConfig {
            sequence_length: 1,
            crop: None,
            scales: vec![1.0],
            ..DatasetConfig::default()
        };
        let set =
            TrainingSet::from_recordings(vec![recording(1, (4, 5)), recording(1, (6, 8))], &config)
                .unwrap();
        let aug = Augmentation {
            scale: 1.0,
            flip: false,
            row0: 0,
            col0: 0,
        };
        let err = set
            .batch(&[(set.sequences[0], aug), (set.sequences[1], aug)])
            .unwrap_err();
        assert!(err.to_string().contains("4x5 and 6x8"), "{err}");
        let config = DatasetConfig {
            scales: vec![0.9, 1.0],
            ..config
        };
        let err = TrainingSet::from_recordings(vec![recording(1, (4, 5))], &config).unwrap_err();
        assert!(err.to_string().contains("scales must be ≥ 1"), "{err}");
    }

    #[test]
    fn epoch_order_is_a_seeded_permutation() {
        let a = epoch_order(10, 3, 1);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..10).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(10, 3, 1));
        assert_ne!(a, epoch_order(10, 3, 2));
    }
}
