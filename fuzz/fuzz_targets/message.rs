//! Event message fields (EventPacket, EventArray in CDR and ROS 1) and one topic's decoder
//! over a sequence of messages: the message layer, then the payload codecs, with decoder
//! state carried from message to message as in a recording.
//!
//! Input: one selector byte (schema name and message encoding of the topic), then messages,
//! each a little-endian u16 length and that many bytes.
#![no_main]

use std::path::Path;

use ereformer_core::events::mcap_reader::MessageRecord;
use ereformer_core::events::message::{parse_event_array, parse_event_packet, Serialization};
use ereformer_core::events::{EventSink, TopicDecoder, TopicMeta};

const SCHEMAS: [&str; 8] = [
    "event_camera_msgs/msg/EventPacket",
    "event_camera_msgs/EventPacket",
    "event_array_msgs/msg/EventArray",
    "dvs_msgs/msg/EventArray",
    "dvs_msgs/EventArray",
    "prophesee_event_msgs/msg/EventArray",
    "prophesee_event_msgs/EventArray",
    "sensor_msgs/msg/Image",
];

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let Some((&sel, mut data)) = input.split_first() else {
        return;
    };
    let meta = TopicMeta {
        topic: "/events".into(),
        schema: SCHEMAS[(sel & 7) as usize].into(),
        schema_encoding: "ros2msg".into(),
        message_encoding: if sel & 8 != 0 { "ros1" } else { "cdr" }.into(),
    };
    let decoder = TopicDecoder::new(Path::new("fuzz.mcap"), meta);
    let mut decoder = decoder.ok();
    let mut index = 0u64;
    while data.len() >= 2 {
        let len = (u16::from_le_bytes([data[0], data[1]]) as usize).min(data.len() - 2);
        let msg = &data[2..2 + len];
        data = &data[2 + len..];

        for ser in [Serialization::Cdr, Serialization::Ros1] {
            if let Ok(p) = parse_event_packet(msg, ser) {
                assert!(p.events.len() <= msg.len());
            }
            let mut sink = EventSink::default();
            let res = parse_event_array(msg, ser, &mut sink);
            if let Ok(h) = res {
                for e in &sink.events {
                    assert!(u32::from(e.x) < h.width && u32::from(e.y) < h.height);
                }
            }
        }

        if let Some(d) = decoder.as_mut() {
            let rec = MessageRecord {
                channel_id: 1,
                sequence: index as u32,
                log_time: index,
                publish_time: index,
                data: msg.to_vec(),
                offset: index,
            };
            match d.decode(&rec) {
                Ok(b) => {
                    assert_eq!(b.message_index, d.messages() - 1);
                    for e in &b.events {
                        assert!(u32::from(e.x) < b.width && u32::from(e.y) < b.height);
                    }
                }
                Err(e) => {
                    let _ = (e.to_string(), e.kind(), e.offset());
                }
            }
            index += 1;
        }
    }
});
