//! Small synthetic MCAP recordings for tests that need what no fixture has: an event topic
//! (ROS 1 `dvs_msgs/EventArray`) beside a ground-truth depth topic (ROS 1
//! `sensor_msgs/Image`, `32FC1` metres or `16UC1` millimetres, laid out as MVSEC's
//! `/davis/left/depth_image_raw`), in one file or in two. The events are not a simulation of
//! anything: deterministic pseudo-random pixels and polarities, evenly spread in time.
//!
//! ```ignore
//! let rec = SyntheticRecording::default();   // 96×64, 0.5 s, depth at 20 Hz
//! rec.write(&dir.join("synthetic.mcap"));
//! ```

use std::collections::BTreeMap;
use std::path::Path;

/// MVSEC's ground-truth depth topic.
pub const MVSEC_DEPTH_TOPIC: &str = "/davis/left/depth_image_raw";

/// What [`SyntheticRecording::write`] writes.
#[derive(Debug, Clone)]
pub struct SyntheticRecording {
    pub width: u32,
    pub height: u32,
    /// ROS time of the first event, ns.
    pub t0_ns: u64,
    pub duration_ms: u64,
    /// One event message per period.
    pub message_period_ms: u64,
    pub events_per_message: usize,
    /// Write the event topic.
    pub events: bool,
    pub event_topic: String,
    /// Write the depth topic: one map per period, the first at `t0 + depth_period` (so maps
    /// fall on the ends of bins of that length).
    pub depth: bool,
    pub depth_topic: String,
    pub depth_period_ms: u64,
    /// `"32FC1"` (metres) or `"16UC1"` (millimetres).
    pub depth_encoding: &'static str,
    /// No maps are written with a stamp in `[from, to)` ms after `t0` (for "no ground truth
    /// near this bin").
    pub depth_gap_ms: Option<(u64, u64)>,
    pub frame_id: String,
}

impl Default for SyntheticRecording {
    fn default() -> Self {
        Self {
            width: 96,
            height: 64,
            t0_ns: 1_506_117_900_000_000_000,
            duration_ms: 500,
            message_period_ms: 10,
            events_per_message: 400,
            events: true,
            event_topic: "/davis/left/events".to_owned(),
            depth: true,
            depth_topic: MVSEC_DEPTH_TOPIC.to_owned(),
            depth_period_ms: 50,
            depth_encoding: "32FC1",
            depth_gap_ms: None,
            frame_id: "left_cam".to_owned(),
        }
    }
}

fn push_header(b: &mut Vec<u8>, seq: u32, stamp_ns: u64, frame_id: &str) {
    b.extend_from_slice(&seq.to_le_bytes());
    b.extend_from_slice(&((stamp_ns / 1_000_000_000) as u32).to_le_bytes());
    b.extend_from_slice(&((stamp_ns % 1_000_000_000) as u32).to_le_bytes());
    b.extend_from_slice(&(frame_id.len() as u32).to_le_bytes());
    b.extend_from_slice(frame_id.as_bytes());
}

/// A ROS 1 `sensor_msgs/Image` of depth `values` (`height × width`, row-major, metres; NaN =
/// no depth) in `encoding` (`32FC1`, or `16UC1` millimetres with 0 = no depth).
pub fn ros1_depth_image(
    stamp_ns: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    encoding: &str,
    values: &[f32],
) -> Vec<u8> {
    assert_eq!(values.len(), (width * height) as usize);
    let mut b = Vec::new();
    push_header(&mut b, 0, stamp_ns, frame_id);
    b.extend_from_slice(&height.to_le_bytes());
    b.extend_from_slice(&width.to_le_bytes());
    b.extend_from_slice(&(encoding.len() as u32).to_le_bytes());
    b.extend_from_slice(encoding.as_bytes());
    b.push(0); // little-endian
    let (bpp, data): (u32, Vec<u8>) = match encoding {
        "16UC1" => (
            2,
            values
                .iter()
                .flat_map(|&d| {
                    let mm = if d.is_nan() || d <= 0.0 {
                        0
                    } else {
                        (d * 1000.0).round().min(65535.0) as u16
                    };
                    mm.to_le_bytes()
                })
                .collect(),
        ),
        "32FC1" => (4, values.iter().flat_map(|v| v.to_le_bytes()).collect()),
        other => panic!("no depth encoding {other}"),
    };
    b.extend_from_slice(&(width * bpp).to_le_bytes());
    b.extend_from_slice(&(data.len() as u32).to_le_bytes());
    b.extend_from_slice(&data);
    b
}

/// A ROS 1 `dvs_msgs/EventArray` of `(x, y, t_ns, polarity)` events.
pub fn ros1_event_array(
    stamp_ns: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    events: &[(u16, u16, u64, bool)],
) -> Vec<u8> {
    let mut b = Vec::new();
    push_header(&mut b, 0, stamp_ns, frame_id);
    b.extend_from_slice(&height.to_le_bytes());
    b.extend_from_slice(&width.to_le_bytes());
    b.extend_from_slice(&(events.len() as u32).to_le_bytes());
    for &(x, y, t, p) in events {
        b.extend_from_slice(&x.to_le_bytes());
        b.extend_from_slice(&y.to_le_bytes());
        b.extend_from_slice(&((t / 1_000_000_000) as u32).to_le_bytes());
        b.extend_from_slice(&((t % 1_000_000_000) as u32).to_le_bytes());
        b.push(p as u8);
    }
    b
}

const EVENT_ARRAY_MSG: &str = "Header header\nuint32 height\nuint32 width\nEvent[] events\n\
================================================================================\n\
MSG: dvs_msgs/Event\nuint16 x\nuint16 y\ntime ts\nbool polarity\n\
================================================================================\n\
MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

const IMAGE_MSG: &str = "Header header\nuint32 height\nuint32 width\nstring encoding\n\
uint8 is_bigendian\nuint32 step\nuint8[] data\n\
================================================================================\n\
MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

impl SyntheticRecording {
    /// The depth map `k` (stamped `t0 + (k + 1)·depth_period`), metres, row-major: a ramp
    /// from 3 m (left) to 30 m (right) that shifts with `k`, with a NaN (no depth) column.
    pub fn depth_map(&self, k: u64) -> Vec<f32> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = Vec::with_capacity(w * h);
        for _y in 0..h {
            for x in 0..w {
                let col = (x + k as usize) % w;
                out.push(if col == w / 2 {
                    f32::NAN
                } else {
                    3.0 + 27.0 * col as f32 / (w - 1).max(1) as f32
                });
            }
        }
        out
    }

    /// Stamps (ns) of the depth maps written, with their map numbers.
    pub fn depth_stamps(&self) -> Vec<(u64, u64)> {
        if !self.depth {
            return Vec::new();
        }
        let period = self.depth_period_ms * 1_000_000;
        (0..)
            .map(|k| (k, self.t0_ns + (k + 1) * period))
            .take_while(|&(_, s)| s <= self.t0_ns + self.duration_ms * 1_000_000)
            .filter(|&(_, s)| {
                let ms = (s - self.t0_ns) / 1_000_000;
                self.depth_gap_ms.is_none_or(|(a, b)| !(a..b).contains(&ms))
            })
            .collect()
    }

    /// Writes the recording (ROS 1 profile, zstd chunks, with a summary).
    pub fn write(&self, path: &Path) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile("ros1")
            .compression(Some(mcap::Compression::Zstd))
            .create(file)
            .unwrap();
        let events_channel = self.events.then(|| {
            let schema = w
                .add_schema("dvs_msgs/EventArray", "ros1msg", EVENT_ARRAY_MSG.as_bytes())
                .unwrap();
            w.add_channel(schema, &self.event_topic, "ros1", &BTreeMap::new())
                .unwrap()
        });
        let depth_channel = self.depth.then(|| {
            let schema = w
                .add_schema("sensor_msgs/Image", "ros1msg", IMAGE_MSG.as_bytes())
                .unwrap();
            w.add_channel(schema, &self.depth_topic, "ros1", &BTreeMap::new())
                .unwrap()
        });
        // Messages in log-time order: event packets and depth maps interleaved.
        let mut messages: Vec<(u64, u16, Vec<u8>)> = Vec::new();
        if let Some(ch) = events_channel {
            let period = self.message_period_ms * 1_000_000;
            let n = self.events_per_message as u64;
            let mut seed = 0x2545_f491_4f6c_dd1du64;
            let mut next = || {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                seed
            };
            let messages_count = self.duration_ms / self.message_period_ms;
            for m in 0..messages_count {
                let start = self.t0_ns + m * period;
                let events: Vec<_> = (0..n)
                    .map(|i| {
                        let r = next();
                        (
                            (r % self.width as u64) as u16,
                            ((r >> 20) % self.height as u64) as u16,
                            start + i * period / n,
                            (r >> 40) & 1 == 1,
                        )
                    })
                    .collect();
                let stamp = start + period - 1;
                let data =
                    ros1_event_array(stamp, &self.frame_id, self.width, self.height, &events);
                messages.push((stamp, ch, data));
            }
        }
        if let Some(ch) = depth_channel {
            for (k, stamp) in self.depth_stamps() {
                let data = ros1_depth_image(
                    stamp,
                    &self.frame_id,
                    self.width,
                    self.height,
                    self.depth_encoding,
                    &self.depth_map(k),
                );
                messages.push((stamp, ch, data));
            }
        }
        messages.sort_by_key(|m| (m.0, m.1));
        for (seq, (stamp, channel_id, data)) in messages.into_iter().enumerate() {
            let header = mcap::records::MessageHeader {
                channel_id,
                sequence: seq as u32,
                log_time: stamp,
                publish_time: stamp,
            };
            w.write_to_known_channel(&header, &data).unwrap();
        }
        w.finish().unwrap();
    }
}
