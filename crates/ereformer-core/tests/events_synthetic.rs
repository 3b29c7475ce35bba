//! Synthetic recordings written with the `mcap` crate's writer: memory stays bounded by the
//! largest chunk whatever the file length (a file of many zstd chunks is streamed while the
//! reader's held bytes are tracked), seekable and stream reading agree, and topic selection
//! with several event topics.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use ereformer_core::events::{EventReader, ReaderOptions};

/// A CDR EventPacket (formats §7.3 layout, frame_id "cam").
fn packet(stamp_s: i32, payload: &[u8]) -> Vec<u8> {
    let mut d = vec![0u8, 1, 0, 0];
    d.extend(stamp_s.to_le_bytes());
    d.extend(0u32.to_le_bytes());
    d.extend(4u32.to_le_bytes());
    d.extend(b"cam\0");
    d.extend(480u32.to_le_bytes());
    d.extend(640u32.to_le_bytes());
    d.extend(0u64.to_le_bytes());
    d.extend(0u64.to_le_bytes());
    d.extend(5u32.to_le_bytes());
    d.extend(b"evt3\0");
    d.push(0);
    d.extend([0, 0]);
    d.extend((payload.len() as u32).to_le_bytes());
    d.extend(payload);
    d
}

/// `messages` EVT3 packets of `events_per_message` events each, in chunks of ~64 KiB.
fn recording(messages: u32, events_per_message: u32) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(64 * 1024))
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let schema = w
        .add_schema("event_camera_msgs/msg/EventPacket", "ros2msg", b"")
        .unwrap();
    let ch = w
        .add_channel(schema, "/events", "cdr", &BTreeMap::new())
        .unwrap();
    let mut t: u32 = 0;
    for m in 0..messages {
        let mut words: Vec<u16> = Vec::new();
        for i in 0..events_per_message {
            words.push(0x8000 | ((t >> 12) & 0xFFF) as u16);
            words.push(0x6000 | (t & 0xFFF) as u16);
            words.push((i % 480) as u16);
            words.push(0x2000 | (((i * 7) % 640) as u16) | if i % 2 == 0 { 0x800 } else { 0 });
            t += 1;
        }
        let payload: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: m,
            log_time: m as u64,
            publish_time: m as u64,
        };
        w.write_to_known_channel(&header, &packet(m as i32, &payload))
            .unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn stream_peak(bytes: &[u8], expect_events: u64) -> usize {
    let mut r =
        EventReader::from_stream(bytes, Path::new("synthetic.mcap"), ReaderOptions::default())
            .unwrap();
    let mut peak = 0;
    let mut events = 0;
    while let Some(b) = r.next() {
        events += b.unwrap().events.len() as u64;
        peak = peak.max(r.buffered_bytes());
    }
    assert_eq!(events, expect_events);
    peak.max(r.peak_buffered_bytes())
}

#[test]
fn memory_is_bounded_by_the_largest_chunk_not_the_file() {
    let short = recording(40, 2000);
    let long = recording(800, 2000);
    // 800 messages of 16 KiB payload: 12.8 MB of records in ~200 chunks (zstd makes the file
    // itself smaller).
    assert!(long.len() > 4_000_000, "{} bytes", long.len());
    let peak_short = stream_peak(&short, 40 * 2000);
    let peak_long = stream_peak(&long, 800 * 2000);
    eprintln!(
        "peak held: {peak_short} bytes (40 messages), {peak_long} bytes (800 messages, {} byte file)",
        long.len()
    );
    // One message is 16 KiB of payload, a chunk ~64 KiB uncompressed (plus one message).
    assert!(
        peak_long < 512 * 1024,
        "peak {peak_long} bytes for a {} byte file",
        long.len()
    );
    assert!(
        peak_long <= peak_short * 2,
        "peak grew with the file: {peak_short} -> {peak_long}"
    );
}

#[test]
fn seekable_and_stream_agree_on_a_synthetic_file() {
    let bytes = recording(30, 500);
    let r = EventReader::from_seekable(
        Cursor::new(&bytes),
        Path::new("s.mcap"),
        ReaderOptions::default(),
    )
    .unwrap();
    let a: Vec<_> = r.map(|b| b.unwrap().events).collect();
    let r = EventReader::from_stream(&bytes[..], Path::new("s.mcap"), ReaderOptions::default())
        .unwrap();
    let b: Vec<_> = r.map(|b| b.unwrap().events).collect();
    assert_eq!(a, b);
    assert_eq!(a.iter().map(Vec::len).sum::<usize>(), 30 * 500);
}

/// Two event topics and one other: selection needs a name (error lists both with their types
/// and counts); by name, the other event topic is skipped with a warning; `info` reports all.
#[test]
fn two_event_topics_need_a_name() {
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let schema = w
        .add_schema("event_camera_msgs/msg/EventPacket", "ros2msg", b"")
        .unwrap();
    let other = w.add_schema("sensor_msgs/msg/Imu", "ros2msg", b"").unwrap();
    let a = w
        .add_channel(schema, "/left", "cdr", &BTreeMap::new())
        .unwrap();
    let b = w
        .add_channel(schema, "/right", "cdr", &BTreeMap::new())
        .unwrap();
    let imu = w
        .add_channel(other, "/imu", "cdr", &BTreeMap::new())
        .unwrap();
    let payload: Vec<u8> = [0x8000u16, 0x6001, 0x0002, 0x2803]
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .collect();
    for (i, ch) in [a, b, imu, a].into_iter().enumerate() {
        let h = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: i as u64,
            publish_time: i as u64,
        };
        w.write_to_known_channel(&h, &packet(0, &payload)).unwrap();
    }
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();

    let e = EventReader::from_seekable(
        Cursor::new(&bytes),
        Path::new("two.mcap"),
        ReaderOptions::default(),
    )
    .err()
    .unwrap();
    assert_eq!(e.kind(), "ambiguous_topic");
    let msg = e.to_string();
    assert!(
        msg.contains("/left (event_camera_msgs/msg/EventPacket, 2 messages)"),
        "{msg}"
    );
    assert!(
        msg.contains("/right (event_camera_msgs/msg/EventPacket, 1 messages)"),
        "{msg}"
    );

    let opts = ReaderOptions {
        topic: Some("/left".into()),
        ..Default::default()
    };
    let mut r =
        EventReader::from_seekable(Cursor::new(&bytes), Path::new("two.mcap"), opts).unwrap();
    let batches: Vec<_> = r.by_ref().map(|b| b.unwrap()).collect();
    assert_eq!(batches.len(), 2);
    assert_eq!(
        batches[0].events[0],
        ereformer_core::events::Event {
            t: 1,
            x: 3,
            y: 2,
            p: 1
        }
    );
    assert!(r
        .warnings()
        .iter()
        .any(|w| w.to_string().contains("/right")));

    let info = ereformer_core::events::info::info_from_seekable(
        Cursor::new(&bytes),
        Path::new("two.mcap"),
        &Default::default(),
    );
    assert!(info.error.is_none());
    let topics: Vec<_> = info
        .info
        .topics
        .iter()
        .map(|t| {
            (
                t.topic.as_deref().unwrap_or(""),
                t.messages.unwrap_or(0),
                t.events.as_ref().map(|e| e.events),
            )
        })
        .collect();
    assert_eq!(
        topics,
        vec![
            ("/left", 2, Some(2)),
            ("/right", 1, Some(1)),
            ("/imu", 1, None)
        ]
    );
}
