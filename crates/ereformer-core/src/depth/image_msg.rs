//! `sensor_msgs/Image`, the message depth maps travel in: ROS 2 CDR encoding for the writer,
//! CDR and ROS 1 decoding for ground truth (formats §7.1, §7.2). Depth follows REP 118: `32FC1`
//! metres or `16UC1` millimetres with 0 = no depth.
//!
//! Encoding uses the field writers of [`crate::events::cdr`] and [`crate::events::ros1`];
//! decoding keeps its own small cursor, whose errors name image fields.

use std::borrow::Cow;

use ndarray::Array2;

use crate::events::cdr::CdrWriter;
use crate::events::ros1::Ros1Writer;

/// Schema name written to MCAP (the ROS 2 spelling).
pub const IMAGE_SCHEMA_NAME: &str = "sensor_msgs/msg/Image";

/// Schema name in ROS 1 files (MVSEC's converted bags).
pub const IMAGE_SCHEMA_NAME_ROS1: &str = "sensor_msgs/Image";

/// The `ros1msg` schema text, dependencies concatenated as rosbag stores them.
pub const IMAGE_ROS1MSG: &str = "\
# This message contains an uncompressed image
Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data

================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
";

/// The `ros2msg` schema text, dependencies concatenated in the layout `ros2 bag` writes and
/// `mcap-ros2-support` parses (80 `=`, then `MSG: pkg/Type`).
pub const IMAGE_ROS2MSG: &str = "\
# This message contains an uncompressed image
std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data

================================================================================
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
# Time, in seconds and nanoseconds since the Unix epoch.
int32 sec
uint32 nanosec
";

/// Errors decoding an image message or reading depth out of it.
#[derive(Debug, thiserror::Error)]
pub enum DepthError {
    #[error("sensor_msgs/Image ({encoding}): message ends at byte {len}, {field} needs {need} more bytes")]
    Truncated {
        encoding: &'static str,
        field: &'static str,
        len: usize,
        need: usize,
    },
    #[error("sensor_msgs/Image (cdr): unsupported encapsulation {header:02x?} (only CDR little-endian 00 01 is supported)")]
    Encapsulation { header: [u8; 2] },
    #[error("sensor_msgs/Image: string field {field} is not UTF-8")]
    NotUtf8 { field: &'static str },
    #[error("sensor_msgs/Image: negative stamp {sec} s")]
    NegativeStamp { sec: i64 },
    #[error("sensor_msgs/Image: stamp nanoseconds {nsec} are not below 10^9 (corrupt stamp)")]
    BadNanoseconds { nsec: u32 },
    #[error("sensor_msgs/Image: encoding {encoding:?} is not a depth encoding (expected 32FC1 or 16UC1)")]
    NotDepth { encoding: String },
    #[error("sensor_msgs/Image {width}x{height} {encoding}: step {step} and {len} data bytes do not hold the image")]
    BadLayout {
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        len: usize,
    },
}

/// A decoded (or to-be-encoded) `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageMsg<'a> {
    /// `header.stamp` as ns since the epoch.
    pub stamp_ns: u64,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: Cow<'a, [u8]>,
}

const NS_PER_S: u64 = 1_000_000_000;

/// ROS 2 CDR, little-endian, as `rmw`/rosbag2 writes it: alignment is measured from the byte
/// after the 4-byte encapsulation header.
pub fn encode_cdr(msg: &ImageMsg<'_>) -> Vec<u8> {
    let mut w =
        CdrWriter::with_capacity(60 + msg.frame_id.len() + msg.encoding.len() + msg.data.len());
    w.time_ns(msg.stamp_ns);
    w.string(&msg.frame_id);
    w.u32(msg.height);
    w.u32(msg.width);
    w.string(&msg.encoding);
    w.bool(msg.is_bigendian);
    w.u32(msg.step);
    w.byte_sequence(&msg.data);
    w.finish()
}

/// ROS 1, as MVSEC's bags (and their MCAP conversions) carry depth. ROS 1 headers have a
/// `seq`, which the message itself does not keep, so the caller passes it.
pub fn encode_ros1(msg: &ImageMsg<'_>, seq: u32) -> Vec<u8> {
    let mut w =
        Ros1Writer::with_capacity(40 + msg.frame_id.len() + msg.encoding.len() + msg.data.len());
    w.header(seq, msg.stamp_ns, &msg.frame_id);
    w.u32(msg.height);
    w.u32(msg.width);
    w.string(&msg.encoding);
    w.bool(msg.is_bigendian);
    w.u32(msg.step);
    w.byte_array(&msg.data);
    w.finish()
}

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Where alignment is measured from (4 for CDR, unused for ROS 1).
    origin: usize,
    aligned: bool,
    encoding: &'static str,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], DepthError> {
        if self.aligned {
            let align = n.clamp(1, 4);
            let rel = self.pos - self.origin;
            self.pos += (align - rel % align) % align;
        }
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or(DepthError::Truncated {
                encoding: self.encoding,
                field,
                len: self.buf.len(),
                need: (self.pos + n).saturating_sub(self.buf.len()),
            })?;
        let bytes = &self.buf[self.pos.min(self.buf.len())..end];
        self.pos = end;
        Ok(bytes)
    }
    fn u32(&mut self, field: &'static str) -> Result<u32, DepthError> {
        let b = self.take(4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u8(&mut self, field: &'static str) -> Result<u8, DepthError> {
        Ok(self.take(1, field)?[0])
    }
    fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], DepthError> {
        let len = self.u32(field)? as usize;
        // Byte arrays are not aligned beyond their u32 length.
        let was = self.aligned;
        self.aligned = false;
        let out = self.take(len, field);
        self.aligned = was;
        out
    }
    fn string(&mut self, field: &'static str, nul: bool) -> Result<String, DepthError> {
        let mut raw = self.bytes(field)?;
        if nul {
            if let Some((&0, rest)) = raw.split_last() {
                raw = rest;
            }
        }
        String::from_utf8(raw.to_vec()).map_err(|_| DepthError::NotUtf8 { field })
    }
}

/// Decodes a ROS 2 CDR `sensor_msgs/msg/Image`.
pub fn decode_cdr(buf: &[u8]) -> Result<ImageMsg<'_>, DepthError> {
    if buf.len() < 4 {
        return Err(DepthError::Truncated {
            encoding: "cdr",
            field: "encapsulation header",
            len: buf.len(),
            need: 4 - buf.len(),
        });
    }
    if buf[0] != 0x00 || buf[1] != 0x01 {
        return Err(DepthError::Encapsulation {
            header: [buf[0], buf[1]],
        });
    }
    let mut c = Cursor {
        buf,
        pos: 4,
        origin: 4,
        aligned: true,
        encoding: "cdr",
    };
    let sec = c.u32("header.stamp.sec")? as i32;
    let nanosec = c.u32("header.stamp.nanosec")?;
    if sec < 0 {
        return Err(DepthError::NegativeStamp { sec: sec as i64 });
    }
    if nanosec >= 1_000_000_000 {
        return Err(DepthError::BadNanoseconds { nsec: nanosec });
    }
    let frame_id = c.string("header.frame_id", true)?;
    decode_body(c, sec as u64 * NS_PER_S + nanosec as u64, frame_id, true)
}

/// Decodes a ROS 1 `sensor_msgs/Image` (header with `seq`, no alignment).
pub fn decode_ros1(buf: &[u8]) -> Result<ImageMsg<'_>, DepthError> {
    let mut c = Cursor {
        buf,
        pos: 0,
        origin: 0,
        aligned: false,
        encoding: "ros1",
    };
    let _seq = c.u32("header.seq")?;
    let sec = c.u32("header.stamp.secs")?;
    let nsec = c.u32("header.stamp.nsecs")?;
    if nsec >= 1_000_000_000 {
        return Err(DepthError::BadNanoseconds { nsec });
    }
    let frame_id = c.string("header.frame_id", false)?;
    decode_body(c, sec as u64 * NS_PER_S + nsec as u64, frame_id, false)
}

fn decode_body<'a>(
    mut c: Cursor<'a>,
    stamp_ns: u64,
    frame_id: String,
    nul: bool,
) -> Result<ImageMsg<'a>, DepthError> {
    let height = c.u32("height")?;
    let width = c.u32("width")?;
    let encoding = c.string("encoding", nul)?;
    let is_bigendian = c.u8("is_bigendian")? != 0;
    let step = c.u32("step")?;
    let data = c.bytes("data")?;
    Ok(ImageMsg {
        stamp_ns,
        frame_id,
        height,
        width,
        encoding,
        is_bigendian,
        step,
        data: Cow::Borrowed(data),
    })
}

impl ImageMsg<'_> {
    /// Depth in metres, `[height, width]`: `32FC1` as is (either byte order), `16UC1` and
    /// `mono16` as millimetres with 0 → NaN (REP 118's "no depth").
    pub fn depth_metres(&self) -> Result<Array2<f32>, DepthError> {
        let (h, w) = (self.height as usize, self.width as usize);
        let bpp = match self.encoding.as_str() {
            "32FC1" => 4,
            "16UC1" | "mono16" => 2,
            _ => {
                return Err(DepthError::NotDepth {
                    encoding: self.encoding.clone(),
                })
            }
        };
        let row_bytes = w * bpp;
        let step = self.step as usize;
        let fits = step >= row_bytes
            && h.checked_mul(step)
                .is_some_and(|n| h == 0 || n - (step - row_bytes) <= self.data.len());
        if !fits {
            return Err(DepthError::BadLayout {
                width: self.width,
                height: self.height,
                encoding: self.encoding.clone(),
                step: self.step,
                len: self.data.len(),
            });
        }
        let mut out = Array2::<f32>::zeros((h, w));
        if w == 0 {
            // No pixels, however many rows the header claims: walking 4 billion empty rows
            // would take seconds.
            return Ok(out);
        }
        for (y, mut row) in out.rows_mut().into_iter().enumerate() {
            let src = &self.data[y * step..y * step + row_bytes];
            for (x, v) in row.iter_mut().enumerate() {
                let b = &src[x * bpp..(x + 1) * bpp];
                *v = if bpp == 4 {
                    let a = [b[0], b[1], b[2], b[3]];
                    if self.is_bigendian {
                        f32::from_be_bytes(a)
                    } else {
                        f32::from_le_bytes(a)
                    }
                } else {
                    let a = [b[0], b[1]];
                    let mm = if self.is_bigendian {
                        u16::from_be_bytes(a)
                    } else {
                        u16::from_le_bytes(a)
                    };
                    if mm == 0 {
                        f32::NAN
                    } else {
                        mm as f32 / 1000.0
                    }
                };
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ImageMsg<'static> {
        let data: Vec<u8> = [1.5f32, f32::NAN, 80.0, 2.0, 3.0, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        ImageMsg {
            stamp_ns: 1_600_000_000_123_456_789,
            frame_id: "cam".into(),
            height: 2,
            width: 3,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: 12,
            data: Cow::Owned(data),
        }
    }

    #[test]
    fn cdr_layout_and_round_trip() {
        let msg = sample();
        let bytes = encode_cdr(&msg);
        assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
        // sec, nanosec, frame_id len 4 ("cam\0"): height starts at origin offset 16.
        assert_eq!(&bytes[4 + 8..4 + 12], &4u32.to_le_bytes());
        assert_eq!(&bytes[4 + 16..4 + 20], &2u32.to_le_bytes());
        // encoding "32FC1\0" (len 6) at 24..34, is_bigendian at 34, padding to 36 for step.
        assert_eq!(bytes[4 + 34], 0);
        assert_eq!(&bytes[4 + 36..4 + 40], &12u32.to_le_bytes());
        assert_eq!(&bytes[4 + 40..4 + 44], &24u32.to_le_bytes());
        assert_eq!(bytes.len(), 4 + 44 + 24);
        let back = decode_cdr(&bytes).unwrap();
        assert_eq!(back, msg);
        let depth = back.depth_metres().unwrap();
        assert_eq!(depth[[0, 0]], 1.5);
        assert!(depth[[0, 1]].is_nan());
        assert_eq!(depth[[1, 2]], 4.0);
    }

    #[test]
    fn ros1_decoding() {
        let mut b = Vec::new();
        b.extend_from_slice(&7u32.to_le_bytes());
        b.extend_from_slice(&10u32.to_le_bytes());
        b.extend_from_slice(&5u32.to_le_bytes());
        b.extend_from_slice(&3u32.to_le_bytes());
        b.extend_from_slice(b"cam");
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&5u32.to_le_bytes());
        b.extend_from_slice(b"16UC1");
        b.push(0);
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(&1500u16.to_le_bytes());
        b.extend_from_slice(&0u16.to_le_bytes());
        let msg = decode_ros1(&b).unwrap();
        assert_eq!(msg.stamp_ns, 10_000_000_005);
        assert_eq!(msg.frame_id, "cam");
        let d = msg.depth_metres().unwrap();
        assert_eq!(d[[0, 0]], 1.5);
        assert!(d[[0, 1]].is_nan());
    }

    #[test]
    fn ros1_round_trip() {
        let msg = sample();
        let bytes = encode_ros1(&msg, 9);
        assert_eq!(&bytes[..4], &9u32.to_le_bytes());
        assert_eq!(bytes.len(), 12 + 4 + 3 + 8 + 4 + 5 + 1 + 4 + 4 + 24);
        assert_eq!(decode_ros1(&bytes).unwrap(), msg);
    }

    #[test]
    fn an_image_without_columns_is_empty_at_once() {
        // Found by fuzzing (depth_image target): 2,717,908,992 rows of width 0 and no data
        // passed the layout check and were walked row by row.
        let bytes = b"\x00\x01\x00\x00\x00\xf1Se\x05\x00\x00\x00\x04\x00\x00\x00ca\x00\x00\
                      \x00\x00\x00\xa2\x00\x00\x00\x00\x06\x00\x00\x0016UC1\x00\x00\x00\x00\x00\
                      \x00\x00\x00\x00\x00\x00\x00";
        let msg = decode_cdr(bytes).unwrap();
        assert_eq!((msg.height, msg.width), (0xa200_0000, 0));
        assert_eq!(msg.depth_metres().unwrap().dim(), (0xa200_0000, 0));
    }

    #[test]
    fn truncated_and_bad_layout_are_errors() {
        let bytes = encode_cdr(&sample());
        for cut in [0, 3, 10, 30, bytes.len() - 1] {
            assert!(decode_cdr(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut msg = sample();
        msg.step = 8;
        assert!(matches!(
            msg.depth_metres(),
            Err(DepthError::BadLayout { .. })
        ));
    }
}
