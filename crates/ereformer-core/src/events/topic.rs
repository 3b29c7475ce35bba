//! One event topic: its type, serialization and decoder state (spec `event-formats.md` §1.5,
//! §3 "Decoder state lives per topic"), and topic selection.

use std::path::{Path, PathBuf};

use super::codecs::{PacketContext, PayloadCodec, PayloadEncoding};
use super::error::{DecodeError, EventsError};
use super::event::{EventBatch, EventSink};
use super::mcap_reader::MessageRecord;
use super::message::{parse_event_array, parse_event_packet, MessageKind, Serialization};

/// What identifies a topic: name, schema and message encoding as stored in the file.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct TopicMeta {
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
}

/// A topic that could be read, for topic selection and error messages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicCandidate {
    pub meta: TopicMeta,
    pub messages: Option<u64>,
}

fn describe(cands: &[&TopicCandidate]) -> String {
    if cands.is_empty() {
        return "none".to_string();
    }
    cands
        .iter()
        .map(|c| match c.messages {
            Some(n) => format!("{} ({}, {n} messages)", c.meta.topic, c.meta.schema),
            None => format!("{} ({})", c.meta.topic, c.meta.schema),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Picks the topic to read: the named one, or the only event topic (spec: otherwise an error
/// listing the candidates with their types and message counts).
pub fn select_topic(
    file: &Path,
    candidates: &[TopicCandidate],
    wanted: Option<&str>,
) -> Result<TopicMeta, EventsError> {
    let events: Vec<&TopicCandidate> = candidates
        .iter()
        .filter(|c| MessageKind::from_schema_name(&c.meta.schema).is_some())
        .collect();
    match wanted {
        Some(name) => match candidates.iter().find(|c| c.meta.topic == name) {
            Some(c) if MessageKind::from_schema_name(&c.meta.schema).is_some() => {
                Ok(c.meta.clone())
            }
            Some(c) => Err(EventsError::UnsupportedSchema {
                file: file.to_path_buf(),
                topic: c.meta.topic.clone(),
                schema: c.meta.schema.clone(),
            }),
            None => Err(EventsError::TopicNotFound {
                file: file.to_path_buf(),
                topic: name.to_string(),
                candidates: describe(&events),
            }),
        },
        None => match events.as_slice() {
            [only] => Ok(only.meta.clone()),
            [] => Err(EventsError::NoEventTopic {
                file: file.to_path_buf(),
                topics: describe(&candidates.iter().collect::<Vec<_>>()),
            }),
            many => Err(EventsError::AmbiguousTopic {
                file: file.to_path_buf(),
                candidates: describe(many),
            }),
        },
    }
}

/// Decodes the messages of one event topic in stream order, keeping the payload decoder's
/// state across them.
#[derive(Debug, Clone)]
pub struct TopicDecoder {
    file: PathBuf,
    meta: TopicMeta,
    kind: MessageKind,
    ser: Serialization,
    codec: Option<PayloadCodec>,
    messages: u64,
    frame_id: Option<String>,
    sensor: Option<(u32, u32)>,
}

impl TopicDecoder {
    /// Checks the type and message encoding (errors list what is supported).
    pub fn new(file: &Path, meta: TopicMeta) -> Result<Self, EventsError> {
        let kind = MessageKind::from_schema_name(&meta.schema).ok_or_else(|| {
            EventsError::UnsupportedSchema {
                file: file.to_path_buf(),
                topic: meta.topic.clone(),
                schema: meta.schema.clone(),
            }
        })?;
        let ser =
            Serialization::from_message_encoding(&meta.message_encoding).ok_or_else(|| {
                EventsError::UnsupportedMessageEncoding {
                    file: file.to_path_buf(),
                    topic: meta.topic.clone(),
                    encoding: meta.message_encoding.clone(),
                }
            })?;
        Ok(Self {
            file: file.to_path_buf(),
            meta,
            kind,
            ser,
            codec: None,
            messages: 0,
            frame_id: None,
            sensor: None,
        })
    }

    pub fn meta(&self) -> &TopicMeta {
        &self.meta
    }

    pub fn kind(&self) -> MessageKind {
        self.kind
    }

    /// The payload encoding (EventPackets only; known after the first message).
    pub fn encoding(&self) -> Option<PayloadEncoding> {
        self.codec.as_ref().map(|c| c.encoding())
    }

    pub fn frame_id(&self) -> Option<&str> {
        self.frame_id.as_deref()
    }

    /// `(width, height)` from the latest message.
    pub fn sensor_size(&self) -> Option<(u32, u32)> {
        self.sensor
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn msg_err(&self, offset: u64, source: DecodeError) -> EventsError {
        EventsError::Message {
            file: self.file.clone(),
            topic: self.meta.topic.clone(),
            offset,
            source,
        }
    }

    /// Decodes one message of this topic.
    pub fn decode(&mut self, msg: &MessageRecord) -> Result<EventBatch, EventsError> {
        let mut sink = EventSink::default();
        let (stamp_ns, width, height) = match self.kind {
            MessageKind::EventPacket => {
                let p = parse_event_packet(&msg.data, self.ser)
                    .map_err(|e| self.msg_err(msg.offset, e))?;
                let encoding: PayloadEncoding =
                    p.encoding
                        .parse()
                        .map_err(|_| EventsError::UnsupportedEncoding {
                            file: self.file.clone(),
                            topic: self.meta.topic.clone(),
                            offset: msg.offset,
                            encoding: p.encoding.to_string(),
                        })?;
                if p.is_bigendian {
                    return Err(EventsError::BigEndian {
                        file: self.file.clone(),
                        topic: self.meta.topic.clone(),
                        offset: msg.offset,
                    });
                }
                if self.codec.as_ref().map(|c| c.encoding()) != Some(encoding) {
                    self.codec = Some(PayloadCodec::new(encoding));
                }
                let ctx = PacketContext {
                    time_base_ns: p.time_base,
                    width: p.width,
                    height: p.height,
                };
                if let Some(codec) = self.codec.as_mut() {
                    // Reserve for a typical density; EVT3 packs up to 12 events in 2 bytes but
                    // that is rare, and a Vec grows anyway.
                    sink.events.reserve(p.events.len() / 2);
                    let res = codec.decode_message(&ctx, p.events, &mut sink);
                    res.map_err(|e| self.msg_err(msg.offset, e))?;
                }
                if self.frame_id.as_deref() != Some(p.frame_id) {
                    self.frame_id = Some(p.frame_id.to_string());
                }
                (p.stamp_ns, p.width, p.height)
            }
            MessageKind::EventArray => {
                let h = parse_event_array(&msg.data, self.ser, &mut sink)
                    .map_err(|e| self.msg_err(msg.offset, e))?;
                if self.frame_id.as_deref() != Some(h.frame_id) {
                    self.frame_id = Some(h.frame_id.to_string());
                }
                (h.stamp_ns, h.width, h.height)
            }
        };
        self.sensor = Some((width, height));
        let batch = EventBatch {
            message_index: self.messages,
            offset: msg.offset,
            log_time_ns: msg.log_time,
            header_stamp_ns: stamp_ns,
            width,
            height,
            events: sink.events,
            triggers: sink.triggers,
            dropped: sink.dropped,
        };
        self.messages += 1;
        Ok(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cand(topic: &str, schema: &str, n: u64) -> TopicCandidate {
        TopicCandidate {
            meta: TopicMeta {
                topic: topic.into(),
                schema: schema.into(),
                schema_encoding: "ros2msg".into(),
                message_encoding: "cdr".into(),
            },
            messages: Some(n),
        }
    }

    #[test]
    fn selection_is_automatic_only_with_one_event_topic() {
        let f = Path::new("f.mcap");
        let one = [
            cand("/imu", "sensor_msgs/msg/Imu", 9),
            cand("/ev", "dvs_msgs/msg/EventArray", 3),
        ];
        assert_eq!(select_topic(f, &one, None).unwrap().topic, "/ev");
        let two = [
            one[0].clone(),
            one[1].clone(),
            cand("/ev2", "event_camera_msgs/EventPacket", 4),
        ];
        let e = select_topic(f, &two, None).unwrap_err();
        assert_eq!(e.kind(), "ambiguous_topic");
        let msg = e.to_string();
        assert!(
            msg.contains("/ev (dvs_msgs/msg/EventArray, 3 messages)"),
            "{msg}"
        );
        assert!(
            msg.contains("/ev2 (event_camera_msgs/EventPacket, 4 messages)"),
            "{msg}"
        );
        assert!(!msg.contains("/imu"), "{msg}");
        assert_eq!(select_topic(f, &two, Some("/ev2")).unwrap().topic, "/ev2");
        assert_eq!(
            select_topic(f, &two, Some("/imu")).unwrap_err().kind(),
            "unsupported_schema"
        );
        assert_eq!(
            select_topic(f, &one[..1], None).unwrap_err().kind(),
            "unsupported_schema"
        );
    }
}
