//! One event topic: its type, serialization and decoder state (formats §6.5; formats §8: decoder
//! state lives per topic), and topic selection.

use std::path::{Path, PathBuf};

use super::codecs::{PacketContext, PayloadCodec, PayloadDecoder, PayloadEncoding};
use super::error::{DecodeError, EventsError, MAX_SENSOR_PIXELS, MAX_SENSOR_SIDE};
use super::event::{EventBatch, EventSink, MAX_BATCH_EVENTS};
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

/// Picks the topic to read: the named one, or the only event topic (formats §6.5: otherwise an
/// error listing the candidates with their types and message counts).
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

/// Payload bytes handed to the codec at a time, so a batch can stop near
/// [`MAX_BATCH_EVENTS`] inside a message (4 KiB make at most 24,576 EVT3 events).
pub const PAYLOAD_FEED_BYTES: usize = 4096;

/// Where a batch comes from: the message's fields every batch of it repeats.
#[derive(Debug, Clone, Copy)]
struct Part {
    offset: u64,
    log_time_ns: u64,
    stamp_ns: i64,
    width: u32,
    height: u32,
}

/// The rest of an EventPacket's payload, while a message with more events than one batch
/// holds is decoded batch by batch (a copy of the undecoded bytes: rare, and it lets
/// [`TopicDecoder::decode`] borrow the message).
#[derive(Debug, Clone)]
struct PendingPayload {
    rest: Vec<u8>,
    next: usize,
    part: Part,
}

/// Decodes the messages of one event topic in stream order, keeping the payload decoder's
/// state across them. A message yields one [`EventBatch`], or several of at most about
/// [`MAX_BATCH_EVENTS`] events when its payload holds more ([`Self::decode`], then
/// [`Self::next_part`] until `None`), so memory follows the batch, not the message.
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
    pending: Option<PendingPayload>,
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
            pending: None,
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

    /// Messages begun so far.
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

    /// Decodes one message of this topic: its first batch. When the message holds more events
    /// than a batch, [`Self::next_part`] gives the rest; a new message may only be decoded
    /// once it returns `None` (the payload decoder's state runs through both).
    pub fn decode(&mut self, msg: &MessageRecord) -> Result<EventBatch, EventsError> {
        debug_assert!(self.pending.is_none(), "a message's rest was not decoded");
        self.pending = None;
        match self.kind {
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
                check_sensor_size(&self.file, &self.meta.topic, msg.offset, p.width, p.height)?;
                if self.codec.as_ref().map(|c| c.encoding()) != Some(encoding) {
                    self.codec = Some(PayloadCodec::new(encoding));
                }
                let ctx = PacketContext {
                    time_base_ns: p.time_base,
                    width: p.width,
                    height: p.height,
                };
                if let Some(codec) = self.codec.as_mut() {
                    codec.begin_message(&ctx);
                }
                if self.frame_id.as_deref() != Some(p.frame_id) {
                    self.frame_id = Some(p.frame_id.to_string());
                }
                self.sensor = Some((p.width, p.height));
                self.messages += 1;
                let part = Part {
                    offset: msg.offset,
                    log_time_ns: msg.log_time,
                    stamp_ns: p.stamp_ns,
                    width: p.width,
                    height: p.height,
                };
                let (batch, next) = self.decode_payload(p.events, 0, part)?;
                if next < p.events.len() {
                    self.pending = Some(PendingPayload {
                        rest: p.events[next..].to_vec(),
                        next: 0,
                        part,
                    });
                }
                Ok(batch)
            }
            MessageKind::EventArray => {
                let mut sink = EventSink::default();
                let h = parse_event_array(&msg.data, self.ser, &mut sink)
                    .map_err(|e| self.msg_err(msg.offset, e))?;
                check_sensor_size(&self.file, &self.meta.topic, msg.offset, h.width, h.height)?;
                if self.frame_id.as_deref() != Some(h.frame_id) {
                    self.frame_id = Some(h.frame_id.to_string());
                }
                self.sensor = Some((h.width, h.height));
                self.messages += 1;
                let part = Part {
                    offset: msg.offset,
                    log_time_ns: msg.log_time,
                    stamp_ns: h.stamp_ns,
                    width: h.width,
                    height: h.height,
                };
                Ok(self.batch(part, sink))
            }
        }
    }

    /// The next batch of the message [`Self::decode`] began, if its payload held more events
    /// than one batch; `None` once the message is done.
    pub fn next_part(&mut self) -> Option<Result<EventBatch, EventsError>> {
        let mut pending = self.pending.take()?;
        Some(
            self.decode_payload(&pending.rest, pending.next, pending.part)
                .map(|(batch, next)| {
                    if next < pending.rest.len() {
                        pending.next = next;
                        self.pending = Some(pending);
                    }
                    batch
                }),
        )
    }

    /// Feeds `payload[next..]` to the codec until the batch is full or the payload ends; the
    /// batch and where the undecoded bytes begin.
    fn decode_payload(
        &mut self,
        payload: &[u8],
        mut next: usize,
        part: Part,
    ) -> Result<(EventBatch, usize), EventsError> {
        let mut sink = EventSink::default();
        // A typical density, never more than a batch: the header's length is the file's word.
        sink.events
            .reserve(((payload.len() - next) / 2).min(MAX_BATCH_EVENTS));
        if let Some(codec) = self.codec.as_mut() {
            while next < payload.len()
                && sink.events.len() < MAX_BATCH_EVENTS
                && sink.triggers.len() < MAX_BATCH_EVENTS
            {
                let n = PAYLOAD_FEED_BYTES.min(payload.len() - next);
                let fed = codec.feed(&payload[next..next + n], &mut sink);
                next += n;
                if let Err(e) = fed {
                    codec.end_message();
                    return Err(self.msg_err(part.offset, e));
                }
            }
            if next == payload.len() {
                codec.end_message();
            }
        } else {
            next = payload.len();
        }
        Ok((self.batch(part, sink), next))
    }

    fn batch(&self, part: Part, sink: EventSink) -> EventBatch {
        EventBatch {
            message_index: self.messages - 1,
            offset: part.offset,
            log_time_ns: part.log_time_ns,
            header_stamp_ns: part.stamp_ns,
            width: part.width,
            height: part.height,
            events: sink.events,
            triggers: sink.triggers,
            dropped: sink.dropped,
            time_jumps: sink.time_jumps,
        }
    }
}

/// Refuses a sensor size no camera has before anything is sized from it: tensors, histograms
/// and the network's grids all follow the sensor, so a header claiming 100000 x 100000 would
/// otherwise ask for hundreds of gigabytes.
pub fn check_sensor_size(
    file: &Path,
    topic: &str,
    offset: u64,
    width: u32,
    height: u32,
) -> Result<(), EventsError> {
    if width > MAX_SENSOR_SIDE
        || height > MAX_SENSOR_SIDE
        || u64::from(width) * u64::from(height) > MAX_SENSOR_PIXELS
    {
        return Err(EventsError::SensorTooLarge {
            file: file.to_path_buf(),
            topic: topic.to_owned(),
            offset,
            width,
            height,
        });
    }
    Ok(())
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
