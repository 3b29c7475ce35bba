//! One simulated sequence as an MCAP file in the layout of MVSEC's recordings (converted from
//! their ROS 1 bags): `dvs_msgs/EventArray` on `/davis/left/events`, `sensor_msgs/Image`
//! `32FC1` depth in metres on `/davis/left/depth_image_raw`, `geometry_msgs/PoseStamped` on
//! `/davis/left/pose`. ROS 1 serialisation by default (as those conversions), CDR with the
//! ROS 2 profile. zstd chunks with message indexes and a summary, written atomically.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use ::mcap::records::{MessageHeader, Metadata};
use ::mcap::Writer;

use super::camera::Pose;
use super::SimError;
use crate::atomic::PartialFile;
use crate::depth::image_msg::{
    encode_cdr, encode_ros1, ImageMsg, IMAGE_ROS1MSG, IMAGE_ROS2MSG, IMAGE_SCHEMA_NAME,
    IMAGE_SCHEMA_NAME_ROS1,
};
use crate::events::cdr::CdrWriter;
use crate::events::ros1::Ros1Writer;
use crate::events::Event;
use crate::output::mcap::{commit_mcap, create_mcap};

/// Which ROS serialisation the file uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RosProfile {
    /// ROS 1 messages (`ros1msg` schemas): MVSEC's bags converted to MCAP.
    #[default]
    Ros1,
    /// ROS 2 CDR messages (`ros2msg` schemas).
    Ros2,
}

impl std::str::FromStr for RosProfile {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ros1" => Ok(RosProfile::Ros1),
            "ros2" => Ok(RosProfile::Ros2),
            _ => Err(format!("profile `{s}`: expected ros1 or ros2")),
        }
    }
}

/// Topics, rates and stamps of the file.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RecordingConfig {
    pub profile: RosProfile,
    /// Ground-truth depth (and pose) rate, Hz: 20 is MVSEC's, the paper's 50 ms bins.
    pub depth_hz: f64,
    /// Events per message: one packet per window of this many µs.
    pub packet_us: u32,
    /// ROS time of simulated time 0, ns since the epoch (recordings carry epoch stamps).
    pub start_time_ns: u64,
    pub event_topic: String,
    pub depth_topic: String,
    pub pose_topic: String,
    /// `header.frame_id` of events and depth (the camera) and of poses (the world).
    pub camera_frame: String,
    pub world_frame: String,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            profile: RosProfile::Ros1,
            depth_hz: 20.0,
            packet_us: 1000,
            // 2020-09-13T12:26:40Z: an epoch time like a real recording's, and a round one.
            start_time_ns: 1_600_000_000_000_000_000,
            event_topic: "/davis/left/events".into(),
            depth_topic: "/davis/left/depth_image_raw".into(),
            pose_topic: "/davis/left/pose".into(),
            camera_frame: "davis_left".into(),
            world_frame: "world".into(),
        }
    }
}

impl RecordingConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.depth_hz > 0.0 && self.depth_hz <= 1000.0) {
            return Err(SimError::Config(format!(
                "depth rate {} Hz is outside (0, 1000]",
                self.depth_hz
            )));
        }
        if self.packet_us == 0 {
            return Err(SimError::Config(
                "packet length must be at least 1 µs".into(),
            ));
        }
        Ok(())
    }
}

/// `dvs_msgs/EventArray`, ROS 1 definition as rpg_dvs_ros ships it.
pub const EVENT_ARRAY_ROS1MSG: &str = "\
# This message contains an array of events
Header header
uint32 height
uint32 width
Event[] events

================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id

================================================================================
MSG: dvs_msgs/Event
uint16 x
uint16 y
time ts
bool polarity
";

/// `dvs_msgs/msg/EventArray`, ROS 2 definition.
pub const EVENT_ARRAY_ROS2MSG: &str = "\
std_msgs/Header header
uint32 height
uint32 width
dvs_msgs/Event[] events

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec

================================================================================
MSG: dvs_msgs/Event
uint16 x
uint16 y
builtin_interfaces/Time ts
bool polarity
";

const POSE_PARTS: &str = "
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation

================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z

================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
";

fn pose_schema(profile: RosProfile) -> String {
    match profile {
        RosProfile::Ros1 => format!(
            "Header header\nPose pose\n\n{}\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\n\
             string frame_id\n{POSE_PARTS}",
            "=".repeat(80)
        ),
        RosProfile::Ros2 => format!(
            "std_msgs/Header header\ngeometry_msgs/Pose pose\n\n{sep}\nMSG: std_msgs/Header\n\
             builtin_interfaces/Time stamp\nstring frame_id\n\n{sep}\nMSG: \
             builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n{}",
            POSE_PARTS
                .replace("\nPoint position", "\ngeometry_msgs/Point position")
                .replace(
                    "\nQuaternion orientation",
                    "\ngeometry_msgs/Quaternion orientation"
                ),
            sep = "=".repeat(80)
        ),
    }
}

/// Counts of what a [`SequenceWriter`] wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordingCounts {
    pub events: u64,
    pub on: u64,
    pub off: u64,
    pub event_messages: u64,
    pub depth_frames: u64,
    pub poses: u64,
}

/// Writes one sequence. Events arrive in time order, in any slices; they are cut into
/// packets of `packet_us` windows, and a packet is always closed before a depth frame so the
/// file stays in time order across topics.
pub struct SequenceWriter {
    // Field order matters on drop: the mcap writer (which finalises into the temporary on
    // drop) goes before the temporary's path, which deletes it.
    writer: Writer<BufWriter<File>>,
    partial: PartialFile,
    path: PathBuf,
    config: RecordingConfig,
    width: u32,
    height: u32,
    event_channel: u16,
    depth_channel: u16,
    pose_channel: u16,
    packet: Vec<Event>,
    /// Index of the packet window `packet` belongs to.
    window: i64,
    counts: RecordingCounts,
}

impl SequenceWriter {
    /// Opens `path` (refusing an existing file unless `force`); `metadata` goes into an MCAP
    /// Metadata record named `ereformer_sim`.
    pub fn create(
        path: &Path,
        force: bool,
        config: &RecordingConfig,
        width: u32,
        height: u32,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let profile = match config.profile {
            RosProfile::Ros1 => "ros1",
            RosProfile::Ros2 => "ros2",
        };
        let (mut writer, partial) = create_mcap(path, force, profile)?;
        let err = |source| SimError::Mcap {
            path: path.to_owned(),
            source,
        };
        // Metadata first: written after add_schema it would close a chunk holding only the
        // schema and channels, a chunk without messages.
        writer
            .write_metadata(&Metadata {
                name: "ereformer_sim".to_owned(),
                metadata,
            })
            .map_err(err)?;
        let (schema_enc, msg_enc) = match config.profile {
            RosProfile::Ros1 => ("ros1msg", "ros1"),
            RosProfile::Ros2 => ("ros2msg", "cdr"),
        };
        let (event_name, event_text, image_name, image_text, pose_name) = match config.profile {
            RosProfile::Ros1 => (
                "dvs_msgs/EventArray",
                EVENT_ARRAY_ROS1MSG,
                IMAGE_SCHEMA_NAME_ROS1,
                IMAGE_ROS1MSG,
                "geometry_msgs/PoseStamped",
            ),
            RosProfile::Ros2 => (
                "dvs_msgs/msg/EventArray",
                EVENT_ARRAY_ROS2MSG,
                IMAGE_SCHEMA_NAME,
                IMAGE_ROS2MSG,
                "geometry_msgs/msg/PoseStamped",
            ),
        };
        let none = BTreeMap::new();
        let s = writer
            .add_schema(event_name, schema_enc, event_text.as_bytes())
            .map_err(err)?;
        let event_channel = writer
            .add_channel(s, &config.event_topic, msg_enc, &none)
            .map_err(err)?;
        let s = writer
            .add_schema(image_name, schema_enc, image_text.as_bytes())
            .map_err(err)?;
        let depth_channel = writer
            .add_channel(s, &config.depth_topic, msg_enc, &none)
            .map_err(err)?;
        let s = writer
            .add_schema(
                pose_name,
                schema_enc,
                pose_schema(config.profile).as_bytes(),
            )
            .map_err(err)?;
        let pose_channel = writer
            .add_channel(s, &config.pose_topic, msg_enc, &none)
            .map_err(err)?;
        Ok(Self {
            writer,
            partial,
            path: path.to_owned(),
            config: config.clone(),
            width,
            height,
            event_channel,
            depth_channel,
            pose_channel,
            packet: Vec::new(),
            window: 0,
            counts: RecordingCounts::default(),
        })
    }

    fn stamp_ns(&self, t_us: i64) -> u64 {
        self.config
            .start_time_ns
            .saturating_add_signed(t_us.saturating_mul(1000))
    }

    fn put(&mut self, channel: u16, sequence: u64, t_us: i64, data: &[u8]) -> Result<(), SimError> {
        let stamp = self.stamp_ns(t_us);
        let header = MessageHeader {
            channel_id: channel,
            // Wraps after 2^32 messages, which the MCAP spec allows for sequence numbers.
            sequence: sequence as u32,
            log_time: stamp,
            publish_time: stamp,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|source| SimError::Mcap {
                path: self.path.clone(),
                source,
            })
    }

    /// Adds events (times in µs of simulated time, non-decreasing across calls).
    pub fn push_events(&mut self, events: &[Event]) -> Result<(), SimError> {
        let p = self.config.packet_us as i64;
        for e in events {
            let w = e.t.div_euclid(p);
            if w != self.window {
                self.flush_packet()?;
                self.window = w;
            }
            self.packet.push(*e);
        }
        Ok(())
    }

    fn flush_packet(&mut self) -> Result<(), SimError> {
        let Some(last) = self.packet.last() else {
            return Ok(());
        };
        // The driver's convention: a packet is stamped with its last event.
        let t_last = last.t;
        let stamp = self.stamp_ns(t_last);
        let data = self.encode_packet(stamp);
        let on = self.packet.iter().filter(|e| e.p == 1).count() as u64;
        self.counts.events += self.packet.len() as u64;
        self.counts.on += on;
        self.counts.off += self.packet.len() as u64 - on;
        self.packet.clear();
        let seq = self.counts.event_messages;
        self.counts.event_messages += 1;
        self.put(self.event_channel, seq, t_last, &data)
    }

    fn encode_packet(&self, stamp_ns: u64) -> Vec<u8> {
        let frame = &self.config.camera_frame;
        let base = self.config.start_time_ns;
        let event_ns = |e: &Event| base.saturating_add_signed(e.t.saturating_mul(1000));
        match self.config.profile {
            RosProfile::Ros1 => {
                let mut w = Ros1Writer::with_capacity(32 + frame.len() + 13 * self.packet.len());
                w.header(self.counts.event_messages as u32, stamp_ns, frame);
                w.u32(self.height);
                w.u32(self.width);
                w.u32(self.packet.len() as u32);
                for e in &self.packet {
                    w.u16(e.x);
                    w.u16(e.y);
                    w.time_ns(event_ns(e));
                    w.bool(e.p == 1);
                }
                w.finish()
            }
            RosProfile::Ros2 => {
                let mut w = CdrWriter::with_capacity(32 + frame.len() + 16 * self.packet.len());
                w.time_ns(stamp_ns);
                w.string(frame);
                w.u32(self.height);
                w.u32(self.width);
                w.u32(self.packet.len() as u32);
                for e in &self.packet {
                    w.u16(e.x);
                    w.u16(e.y);
                    w.time_ns(event_ns(e));
                    w.bool(e.p == 1);
                }
                w.finish()
            }
        }
    }

    /// Writes a depth map (z-depth in metres, NaN = no geometry; row-major) taken at `t_us`.
    pub fn write_depth(&mut self, t_us: i64, depth: &[f32]) -> Result<(), SimError> {
        self.flush_packet()?;
        let msg = ImageMsg {
            stamp_ns: self.stamp_ns(t_us),
            frame_id: self.config.camera_frame.clone(),
            height: self.height,
            width: self.width,
            encoding: "32FC1".to_owned(),
            is_bigendian: false,
            step: self.width * 4,
            data: Cow::Owned(depth.iter().flat_map(|d| d.to_le_bytes()).collect()),
        };
        let seq = self.counts.depth_frames;
        let data = match self.config.profile {
            RosProfile::Ros1 => encode_ros1(&msg, seq as u32),
            RosProfile::Ros2 => encode_cdr(&msg),
        };
        self.counts.depth_frames += 1;
        self.put(self.depth_channel, seq, t_us, &data)
    }

    /// Writes the camera pose at `t_us`: the camera (optical frame) in the world.
    pub fn write_pose(&mut self, t_us: i64, pose: &Pose) -> Result<(), SimError> {
        let stamp = self.stamp_ns(t_us);
        let p = pose.position;
        let q = pose.rotation.quaternion();
        let values = [p.x, p.y, p.z, q[0], q[1], q[2], q[3]];
        let frame = &self.config.world_frame;
        let seq = self.counts.poses;
        let data = match self.config.profile {
            RosProfile::Ros1 => {
                let mut w = Ros1Writer::with_capacity(72 + frame.len());
                w.header(seq as u32, stamp, frame);
                values.iter().for_each(|&v| w.f64(v));
                w.finish()
            }
            RosProfile::Ros2 => {
                let mut w = CdrWriter::with_capacity(80 + frame.len());
                w.time_ns(stamp);
                w.string(frame);
                values.iter().for_each(|&v| w.f64(v));
                w.finish()
            }
        };
        self.counts.poses += 1;
        self.put(self.pose_channel, seq, t_us, &data)
    }

    pub fn counts(&self) -> RecordingCounts {
        let mut c = self.counts;
        let pending = self.packet.len() as u64;
        let on = self.packet.iter().filter(|e| e.p == 1).count() as u64;
        c.events += pending;
        c.on += on;
        c.off += pending - on;
        c
    }

    /// Closes the last packet, writes the summary and moves the file into place.
    pub fn finish(mut self) -> Result<(PathBuf, RecordingCounts), SimError> {
        self.flush_packet()?;
        let counts = self.counts;
        let SequenceWriter {
            writer,
            partial,
            path,
            ..
        } = self;
        Ok((commit_mcap(writer, partial, &path)?, counts))
    }
}
