//! Test helpers shared by the integration tests: where `shared/` (fixtures, golden data)
//! lies relative to the repository, [`synthetic`] recordings with a ground-truth depth topic
//! beside the events, and [`address_limit`] for running a hostile-input test in a child
//! process under `RLIMIT_AS`.
#![allow(dead_code)]

#[cfg(unix)]
pub mod address_limit;
pub mod synthetic;

// Not every test file that includes `common` runs children.
#[cfg(unix)]
#[allow(unused_imports)]
pub use address_limit::{limit_address_space, run_under_address_limit, LimitedRun, FOUR_GIB};

use std::collections::BTreeMap;
use std::path::PathBuf;

/// `shared/` beside the repository root (`../shared` from it), or `$EREFORMER_SHARED`.
pub fn shared_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("EREFORMER_SHARED") {
        return PathBuf::from(dir);
    }
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared"))
}

pub fn fixture(name: &str) -> PathBuf {
    shared_dir().join("fixtures").join(name)
}

pub fn golden(name: &str) -> PathBuf {
    shared_dir().join("golden").join(name)
}

/// A golden tensor as f32 values with its shape.
#[derive(Debug, Clone)]
pub struct GoldenTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Reads every f32 tensor of a safetensors file.
pub fn read_safetensors(path: &std::path::Path) -> BTreeMap<String, GoldenTensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = safetensors::SafeTensors::deserialize(&bytes).expect("golden safetensors");
    file.iter()
        .filter(|(_, v)| v.dtype() == safetensors::Dtype::F32)
        .map(|(name, view)| {
            let values = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (
                name.to_owned(),
                GoldenTensor {
                    shape: view.shape().to_vec(),
                    values,
                },
            )
        })
        .collect()
}

/// `max |a − b|`.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

pub fn max_abs(a: &[f32]) -> f32 {
    a.iter().map(|x| x.abs()).fold(0.0, f32::max)
}

/// A labelled recording in MVSEC's layout for training tests: `dvs_msgs/EventArray` (ROS 1) on
/// `/davis/left/events` and `sensor_msgs/Image` 32FC1 metres (CDR, through the engine's own
/// serialiser) on `/davis/left/depth_image_raw`, one depth map every `period_ns` from `t0_ns`.
/// Between depth stamps k−1 and k there are exactly `k + 1` events, all at column `k % w`, so
/// a test can tell which interval a bin came from; depth map k is `2 + x + k` metres with NaN
/// in the top-left pixel.
pub struct TrainingMcap {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub t0_ns: u64,
    pub period_ns: u64,
}

impl TrainingMcap {
    /// `frames` depth maps of 32x48 at 20 Hz, the training tests' small recording.
    pub fn small(frames: usize) -> Self {
        Self {
            frames,
            height: 32,
            width: 48,
            t0_ns: 1_600_000_000_000_000_000,
            period_ns: 50_000_000,
        }
    }

    pub fn depth(&self, k: usize) -> ndarray::Array2<f32> {
        ndarray::Array2::from_shape_fn((self.height, self.width), |(y, x)| {
            if x == 0 && y == 0 {
                f32::NAN
            } else {
                2.0 + x as f32 + k as f32
            }
        })
    }

    pub fn stamp_ns(&self, k: usize) -> u64 {
        self.t0_ns + k as u64 * self.period_ns
    }

    fn events_msg(&self, k: usize) -> Vec<u8> {
        let stamp = self.stamp_ns(k) - self.period_ns / 2;
        let mut b = Vec::new();
        b.extend_from_slice(&0u32.to_le_bytes());
        b.extend_from_slice(&((stamp / 1_000_000_000) as u32).to_le_bytes());
        b.extend_from_slice(&((stamp % 1_000_000_000) as u32).to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(b"left");
        b.extend_from_slice(&(self.height as u32).to_le_bytes());
        b.extend_from_slice(&(self.width as u32).to_le_bytes());
        let n = k + 1;
        b.extend_from_slice(&(n as u32).to_le_bytes());
        for e in 0..n {
            // Spread inside (stamp_{k-1}, stamp_k), strictly before stamp_k.
            let t = self.stamp_ns(k) - self.period_ns
                + 1_000
                + e as u64 * (self.period_ns / (2 * n as u64 + 2));
            b.extend_from_slice(&((k % self.width) as u16).to_le_bytes());
            b.extend_from_slice(&((e % self.height) as u16).to_le_bytes());
            b.extend_from_slice(&((t / 1_000_000_000) as u32).to_le_bytes());
            b.extend_from_slice(&((t % 1_000_000_000) as u32).to_le_bytes());
            b.push((e % 2) as u8);
        }
        b
    }

    pub fn write(&self, path: &std::path::Path) {
        use ereformer_core::depth::image_msg::{encode_cdr, ImageMsg};
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut w = mcap::WriteOptions::new().create(file).unwrap();
        let ev_schema = w
            .add_schema(
                "dvs_msgs/EventArray",
                "ros1msg",
                b"Header header\nuint32 height\nuint32 width\nEvent[] events\n",
            )
            .unwrap();
        let img_schema = w
            .add_schema(
                "sensor_msgs/msg/Image",
                "ros2msg",
                b"std_msgs/Header header\n",
            )
            .unwrap();
        let events = w
            .add_channel(ev_schema, "/davis/left/events", "ros1", &BTreeMap::new())
            .unwrap();
        let depth = w
            .add_channel(
                img_schema,
                "/davis/left/depth_image_raw",
                "cdr",
                &BTreeMap::new(),
            )
            .unwrap();
        for k in 0..self.frames {
            let stamp = self.stamp_ns(k);
            if k > 0 {
                let header = mcap::records::MessageHeader {
                    channel_id: events,
                    sequence: k as u32,
                    log_time: stamp - self.period_ns / 2,
                    publish_time: stamp - self.period_ns / 2,
                };
                w.write_to_known_channel(&header, &self.events_msg(k))
                    .unwrap();
            }
            let map = self.depth(k);
            let data: Vec<u8> = map.iter().flat_map(|v| v.to_le_bytes()).collect();
            let msg = ImageMsg {
                stamp_ns: stamp,
                frame_id: "left".into(),
                height: self.height as u32,
                width: self.width as u32,
                encoding: "32FC1".into(),
                is_bigendian: false,
                step: (self.width * 4) as u32,
                data: std::borrow::Cow::Owned(data),
            };
            let header = mcap::records::MessageHeader {
                channel_id: depth,
                sequence: k as u32,
                log_time: stamp,
                publish_time: stamp,
            };
            w.write_to_known_channel(&header, &encode_cdr(&msg))
                .unwrap();
        }
        w.finish().unwrap();
    }
}

/// Writes `tensors` as a safetensors file under exactly these keys (no prefix), f32 and i64.
pub fn write_raw_safetensors(
    path: &std::path::Path,
    tensors: &BTreeMap<String, ereformer_core::weights::RawTensor>,
) {
    use ereformer_core::weights::TensorValues;
    let buffers: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, t)| match &t.values {
            TensorValues::F32(v) => (
                k.clone(),
                safetensors::Dtype::F32,
                t.shape.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            TensorValues::I64(v) => (
                k.clone(),
                safetensors::Dtype::I64,
                t.shape.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = buffers
        .iter()
        .map(|(k, dt, shape, bytes)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes).unwrap(),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    std::fs::write(path, bytes).unwrap();
}
