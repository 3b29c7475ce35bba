//! Memory stays bounded by the largest chunk, whatever the file length (issue 3): a synthetic
//! recording of many zstd chunks is streamed while the reader's held bytes are tracked.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use ereformer_core::events::{EventReader, ReaderOptions};

/// A CDR EventPacket (spec §2.3 layout, frame_id "cam").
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
