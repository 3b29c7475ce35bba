//! Event message types and their fields (formats §6.5, §7.3, §7.4).
//!
//! Types are recognised by schema name only, whatever the schema encoding, in both the
//! `pkg/Type` and `pkg/msg/Type` spellings; schema text is never parsed.

use super::cdr::CdrReader;
use super::error::DecodeError;
use super::event::EventSink;
use super::ros1::Ros1Reader;

/// The message layouts the engine reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageKind {
    /// `event_camera_msgs/EventPacket` and the legacy `event_array_msgs/EventArray`: an encoded
    /// payload (formats §7.3).
    EventPacket,
    /// `dvs_msgs/EventArray` and `prophesee_event_msgs/EventArray`: an array of events
    /// (formats §7.4).
    EventArray,
}

impl MessageKind {
    /// Recognises a schema name (`pkg/Type` or `pkg/msg/Type`).
    pub fn from_schema_name(name: &str) -> Option<Self> {
        let (pkg, ty) = match name.trim().split('/').collect::<Vec<_>>().as_slice() {
            [pkg, ty] => (*pkg, *ty),
            [pkg, "msg", ty] => (*pkg, *ty),
            _ => return None,
        };
        match (pkg, ty) {
            ("event_camera_msgs", "EventPacket") | ("event_array_msgs", "EventArray") => {
                Some(MessageKind::EventPacket)
            }
            ("dvs_msgs", "EventArray") | ("prophesee_event_msgs", "EventArray") => {
                Some(MessageKind::EventArray)
            }
            _ => None,
        }
    }
}

/// Channel message encodings (formats §6.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Serialization {
    Cdr,
    Ros1,
}

impl Serialization {
    pub fn from_message_encoding(enc: &str) -> Option<Self> {
        match enc {
            "cdr" => Some(Serialization::Cdr),
            "ros1" => Some(Serialization::Ros1),
            _ => None,
        }
    }
}

/// The fields of an EventPacket, borrowing the message bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventPacket<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub height: u32,
    pub width: u32,
    pub seq: u64,
    pub time_base: u64,
    pub encoding: &'a str,
    pub is_bigendian: bool,
    pub events: &'a [u8],
}

/// The header fields of an EventArray (its events go straight into a sink).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventArrayHeader<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
    pub height: u32,
    pub width: u32,
}

/// A ROS time's nanoseconds field: below 10^9, or the time is corrupt (a value past it would
/// move the stamp by up to 4 s without a trace).
fn nanoseconds(field: &'static str, at: usize, nsec: u32) -> Result<u32, DecodeError> {
    if nsec < 1_000_000_000 {
        Ok(nsec)
    } else {
        Err(DecodeError::Invalid {
            field,
            at,
            reason: format!("{nsec} ns is not below 10^9"),
        })
    }
}

fn stamp_ns(sec: i64, nsec: u32) -> i64 {
    sec.saturating_mul(1_000_000_000)
        .saturating_add(nsec as i64)
}

/// The field reads both serializations share; they differ in alignment and in the header.
trait FieldReader<'a> {
    fn u8(&mut self, field: &'static str) -> Result<u8, DecodeError>;
    fn u32(&mut self, field: &'static str) -> Result<u32, DecodeError>;
    fn u64(&mut self, field: &'static str) -> Result<u64, DecodeError>;
    fn string(&mut self, field: &'static str) -> Result<&'a str, DecodeError>;
    fn byte_sequence(&mut self, field: &'static str) -> Result<&'a [u8], DecodeError>;
    /// `std_msgs/Header`: (stamp in ns, frame_id). ROS 1 has a `seq` and an unsigned `secs`;
    /// ROS 2 has no `seq` and a signed `sec`.
    fn header(&mut self) -> Result<(i64, &'a str), DecodeError>;
}

impl<'a> FieldReader<'a> for CdrReader<'a> {
    fn u8(&mut self, f: &'static str) -> Result<u8, DecodeError> {
        CdrReader::u8(self, f)
    }
    fn u32(&mut self, f: &'static str) -> Result<u32, DecodeError> {
        CdrReader::u32(self, f)
    }
    fn u64(&mut self, f: &'static str) -> Result<u64, DecodeError> {
        CdrReader::u64(self, f)
    }
    fn string(&mut self, f: &'static str) -> Result<&'a str, DecodeError> {
        CdrReader::string(self, f)
    }
    fn byte_sequence(&mut self, f: &'static str) -> Result<&'a [u8], DecodeError> {
        CdrReader::byte_sequence(self, f)
    }
    fn header(&mut self) -> Result<(i64, &'a str), DecodeError> {
        let sec = self.i32("header.stamp.sec")?;
        let at = self.position();
        let nsec = CdrReader::u32(self, "header.stamp.nanosec")?;
        let nsec = nanoseconds("header.stamp.nanosec", at, nsec)?;
        let frame_id = CdrReader::string(self, "header.frame_id")?;
        Ok((stamp_ns(sec as i64, nsec), frame_id))
    }
}

impl<'a> FieldReader<'a> for Ros1Reader<'a> {
    fn u8(&mut self, f: &'static str) -> Result<u8, DecodeError> {
        Ros1Reader::u8(self, f)
    }
    fn u32(&mut self, f: &'static str) -> Result<u32, DecodeError> {
        Ros1Reader::u32(self, f)
    }
    fn u64(&mut self, f: &'static str) -> Result<u64, DecodeError> {
        Ros1Reader::u64(self, f)
    }
    fn string(&mut self, f: &'static str) -> Result<&'a str, DecodeError> {
        Ros1Reader::string(self, f)
    }
    fn byte_sequence(&mut self, f: &'static str) -> Result<&'a [u8], DecodeError> {
        self.byte_array(f)
    }
    fn header(&mut self) -> Result<(i64, &'a str), DecodeError> {
        let _seq = Ros1Reader::u32(self, "header.seq")?;
        let sec = Ros1Reader::u32(self, "header.stamp.secs")?;
        let at = self.position();
        let nsec = Ros1Reader::u32(self, "header.stamp.nsecs")?;
        let nsec = nanoseconds("header.stamp.nsecs", at, nsec)?;
        let frame_id = Ros1Reader::string(self, "header.frame_id")?;
        Ok((stamp_ns(sec as i64, nsec), frame_id))
    }
}

fn event_packet<'a>(r: &mut impl FieldReader<'a>) -> Result<EventPacket<'a>, DecodeError> {
    let (stamp_ns, frame_id) = r.header()?;
    Ok(EventPacket {
        stamp_ns,
        frame_id,
        height: r.u32("height")?,
        width: r.u32("width")?,
        seq: r.u64("seq")?,
        time_base: r.u64("time_base")?,
        encoding: r.string("encoding")?,
        is_bigendian: r.u8("is_bigendian")? != 0,
        events: r.byte_sequence("events")?,
    })
}

/// Parses an EventPacket (formats §7.3) in either serialization.
pub fn parse_event_packet(data: &[u8], ser: Serialization) -> Result<EventPacket<'_>, DecodeError> {
    match ser {
        Serialization::Cdr => event_packet(&mut CdrReader::new(data)?),
        Serialization::Ros1 => event_packet(&mut Ros1Reader::new(data)),
    }
}

/// `header, height, width` of an EventArray.
fn array_header<'a>(r: &mut impl FieldReader<'a>) -> Result<EventArrayHeader<'a>, DecodeError> {
    let (stamp_ns, frame_id) = r.header()?;
    Ok(EventArrayHeader {
        stamp_ns,
        frame_id,
        height: r.u32("height")?,
        width: r.u32("width")?,
    })
}

#[inline(always)]
fn event_time_us(sec: i64, nsec: u32) -> i64 {
    // Formats §7.4: ts.sec * 10^6 + floor(ts.nsec / 1000).
    sec * 1_000_000 + (nsec / 1000) as i64
}

/// Parses a dvs_msgs / prophesee_event_msgs EventArray (formats §7.4), pushing its events into
/// `sink` (out-of-sensor events are counted in `sink.dropped`).
pub fn parse_event_array<'a>(
    data: &'a [u8],
    ser: Serialization,
    sink: &mut EventSink,
) -> Result<EventArrayHeader<'a>, DecodeError> {
    match ser {
        Serialization::Cdr => {
            let mut r = CdrReader::new(data)?;
            let header = array_header(&mut r)?;
            let (width, height) = (header.width, header.height);
            let n = r.sequence_len("events")?;
            // Each element needs at least 13 bytes: reject a hostile count before reserving.
            if n > r.remaining() / 13 + 1 {
                return Err(DecodeError::Truncated {
                    field: "events",
                    at: r.position() + 4,
                    need: n.saturating_mul(13),
                    len: data.len(),
                });
            }
            sink.events.reserve(n);
            for _ in 0..n {
                // Field by field with the running-offset rule: element 0 and the rest differ.
                let x = r.u16("events[].x")?;
                let y = r.u16("events[].y")?;
                let s = r.i32("events[].ts.sec")?;
                let at = r.position();
                let ns = r.u32("events[].ts.nanosec")?;
                let ns = nanoseconds("events[].ts.nanosec", at, ns)?;
                let p = r.bool("events[].polarity")?;
                sink.push_checked(
                    event_time_us(s as i64, ns),
                    x as u32,
                    y as u32,
                    p,
                    width,
                    height,
                );
            }
            Ok(header)
        }
        Serialization::Ros1 => {
            let mut r = Ros1Reader::new(data);
            let header = array_header(&mut r)?;
            let (width, height) = (header.width, header.height);
            let n = r.u32("events")? as usize;
            let at = r.position();
            let bytes = r.bytes(n.saturating_mul(13), "events")?;
            sink.events.reserve(n);
            for (i, e) in bytes.chunks_exact(13).enumerate() {
                let x = u16::from_le_bytes([e[0], e[1]]);
                let y = u16::from_le_bytes([e[2], e[3]]);
                let s = u32::from_le_bytes([e[4], e[5], e[6], e[7]]);
                let ns = u32::from_le_bytes([e[8], e[9], e[10], e[11]]);
                let ns = nanoseconds("events[].ts.nsec", at + i * 13 + 8, ns)?;
                let p = match e[12] {
                    0 => false,
                    1 => true,
                    v => {
                        return Err(DecodeError::Invalid {
                            field: "events[].polarity",
                            at: at + i * 13 + 12,
                            reason: format!("bool byte is {v}, not 0 or 1"),
                        })
                    }
                };
                sink.push_checked(
                    event_time_us(s as i64, ns),
                    x as u32,
                    y as u32,
                    p,
                    width,
                    height,
                );
            }
            Ok(header)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recognises_both_spellings() {
        use MessageKind::*;
        assert_eq!(
            MessageKind::from_schema_name("event_camera_msgs/msg/EventPacket"),
            Some(EventPacket)
        );
        assert_eq!(
            MessageKind::from_schema_name("event_camera_msgs/EventPacket"),
            Some(EventPacket)
        );
        assert_eq!(
            MessageKind::from_schema_name("event_array_msgs/msg/EventArray"),
            Some(EventPacket)
        );
        assert_eq!(
            MessageKind::from_schema_name("dvs_msgs/EventArray"),
            Some(EventArray)
        );
        assert_eq!(
            MessageKind::from_schema_name("prophesee_event_msgs/msg/EventArray"),
            Some(EventArray)
        );
        assert_eq!(MessageKind::from_schema_name("sensor_msgs/msg/Image"), None);
        assert_eq!(
            MessageKind::from_schema_name("event_camera_msgs/srv/EventPacket"),
            None
        );
    }

    #[test]
    fn cdr_event_packet_fields_follow_the_alignment_rule() {
        // Offsets from the origin: frame_id "camera" (L=7) ends at 19, so height is padded to
        // 20, width at 24, seq padded to 32, time_base at 40 (the example of formats §7.3; the
        // fixtures follow the rule too).
        let mut o = Vec::new();
        let pad = |o: &mut Vec<u8>, n: usize| {
            while !o.len().is_multiple_of(n) {
                o.push(0xEE)
            }
        };
        o.extend(5i32.to_le_bytes());
        o.extend(6u32.to_le_bytes());
        o.extend(7u32.to_le_bytes());
        o.extend(b"camera\0");
        pad(&mut o, 4);
        assert_eq!(o.len(), 20);
        o.extend(480u32.to_le_bytes());
        o.extend(640u32.to_le_bytes());
        pad(&mut o, 8);
        assert_eq!(o.len(), 32);
        o.extend(9u64.to_le_bytes());
        o.extend(77u64.to_le_bytes());
        o.extend(5u32.to_le_bytes());
        o.extend(b"evt3\0");
        o.push(0);
        pad(&mut o, 4);
        o.extend(2u32.to_le_bytes());
        o.extend([1, 2]);
        let mut d = vec![0u8, 1, 0, 0];
        d.extend(o);
        let p = parse_event_packet(&d, Serialization::Cdr).unwrap();
        assert_eq!((p.width, p.height, p.seq, p.time_base), (640, 480, 9, 77));
        assert_eq!(p.frame_id, "camera");
        assert_eq!(p.encoding, "evt3");
        assert_eq!(p.events, &[1, 2]);
        assert_eq!(p.stamp_ns, 5_000_000_006);
    }
}
