//! Never a panic on bytes: random and mutated payloads through every decoder, the CDR/ROS 1
//! message readers, and mutated MCAP files through the reader. Errors are fine; panics and
//! endless loops are not. Case counts are kept modest so the suite stays fast.

mod common;

use std::io::Cursor;
use std::path::Path;

use ereformer_core::events::codecs::{PacketContext, PayloadCodec, PayloadEncoding};
use ereformer_core::events::message::{parse_event_array, parse_event_packet, Serialization};
use ereformer_core::events::{EventReader, EventSink, ReaderOptions};
use proptest::prelude::*;

const ENCODINGS: [PayloadEncoding; 5] = [
    PayloadEncoding::Evt3,
    PayloadEncoding::LibcaerCmp,
    PayloadEncoding::Libcaer,
    PayloadEncoding::Mono,
    PayloadEncoding::Trigger,
];

fn fixture_bytes(name: &str) -> Vec<u8> {
    std::fs::read(common::fixture(name)).expect("fixture")
}

fn drain<R: std::io::Read>(r: Result<EventReader<R>, ereformer_core::events::EventsError>) {
    if let Ok(r) = r {
        // Bounded: the reader ends at the first error or the end of the data.
        for (i, b) in r.enumerate() {
            assert!(i < 1_000_000);
            if b.is_err() {
                break;
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2048),
                            split in 0usize..2048,
                            tb in any::<u64>(), w in any::<u32>(), h in any::<u32>()) {
        for enc in ENCODINGS {
            let mut c = PayloadCodec::new(enc);
            let mut sink = EventSink::default();
            let ctx = PacketContext { time_base_ns: tb, width: w, height: h };
            let _ = c.decode_message(&ctx, &bytes, &mut sink);
            // Fed in two pieces it gives the same result as in one.
            let mut c2 = PayloadCodec::new(enc);
            let mut sink2 = EventSink::default();
            use ereformer_core::events::PayloadDecoder;
            c2.begin_message(&ctx);
            let s = split.min(bytes.len());
            let r1 = c2.feed(&bytes[..s], &mut sink2);
            let r2 = if r1.is_ok() { c2.feed(&bytes[s..], &mut sink2) } else { r1.clone() };
            c2.end_message();
            if r1.is_ok() && r2.is_ok() {
                let mut c3 = PayloadCodec::new(enc);
                let mut sink3 = EventSink::default();
                prop_assert!(c3.decode_message(&ctx, &bytes, &mut sink3).is_ok());
                prop_assert_eq!(sink2, sink3);
            }
        }
    }

    #[test]
    fn message_readers_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        for ser in [Serialization::Cdr, Serialization::Ros1] {
            let _ = parse_event_packet(&bytes, ser);
            let mut sink = EventSink::default();
            let _ = parse_event_array(&bytes, ser, &mut sink);
        }
    }
}

/// Valid messages with a few bytes changed, for each message layout and serialization.
fn sample_messages() -> Vec<(Vec<u8>, Serialization, bool)> {
    let mut out = Vec::new();
    for (name, ser, array) in [
        ("evt3_vga_cdr.mcap", Serialization::Cdr, false),
        ("evt3_vga_ros1.mcap", Serialization::Ros1, false),
        ("davis346_dvs_cdr.mcap", Serialization::Cdr, true),
        ("davis346_dvs_ros1.mcap", Serialization::Ros1, true),
    ] {
        let mut reader =
            ereformer_core::events::McapReader::open(&common::fixture(name), Default::default())
                .unwrap();
        while let Ok(Some(item)) = reader.next_item() {
            if let ereformer_core::events::mcap_reader::McapItem::Message(m) = item {
                let mut data = m.data;
                data.truncate(4096);
                out.push((data, ser, array));
                break;
            }
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn mutated_messages_never_panic(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
                                    cut in any::<usize>()) {
        for (mut data, ser, array) in sample_messages() {
            for (i, v) in &edits {
                let n = data.len();
                data[i % n] = *v;
            }
            data.truncate(cut % (data.len() + 1));
            let mut sink = EventSink::default();
            if array {
                let _ = parse_event_array(&data, ser, &mut sink);
            } else if let Ok(p) = parse_event_packet(&data, ser) {
                let mut c = PayloadCodec::new(PayloadEncoding::Evt3);
                let ctx = PacketContext { time_base_ns: p.time_base, width: p.width, height: p.height };
                let _ = c.decode_message(&ctx, p.events, &mut sink);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn mutated_mcap_files_never_panic(which in 0usize..5,
                                      edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
                                      cut in proptest::option::of(any::<usize>())) {
        let names = ["variant_chunked_zstd.mcap", "variant_chunked_lz4.mcap", "variant_chunked_none.mcap",
                     "variant_unchunked.mcap", "variant_no_summary.mcap"];
        let mut bytes = fixture_bytes(names[which]);
        for (i, v) in &edits {
            let n = bytes.len();
            bytes[i % n] = *v;
        }
        if let Some(c) = cut {
            bytes.truncate(c % (bytes.len() + 1));
        }
        drain(EventReader::from_seekable(Cursor::new(&bytes), Path::new("mutated.mcap"), ReaderOptions::default()));
        drain(EventReader::from_stream(&bytes[..], Path::new("mutated.mcap"), ReaderOptions { lenient: true, ..Default::default() }));
        let _ = ereformer_core::events::info::info_from_seekable(Cursor::new(&bytes), Path::new("m.mcap"), &Default::default());
    }
}

/// Mutations aimed at record and chunk length fields (hostile lengths, formats §6.4).
#[test]
fn hostile_lengths_in_every_record_are_errors_not_allocations() {
    for name in [
        "variant_chunked_zstd.mcap",
        "variant_chunked_lz4.mcap",
        "variant_unchunked.mcap",
    ] {
        let bytes = fixture_bytes(name);
        // Walk the top-level records and set each length (and, in chunks, each size field) huge.
        let mut offsets = Vec::new();
        let mut pos = 8usize;
        while pos + 9 <= bytes.len() {
            let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
            offsets.push((pos, bytes[pos]));
            pos += 9 + len;
        }
        for (off, op) in offsets {
            for field in [off + 1, off + 9 + 16, off + 9 + 28, off + 9 + 32] {
                if op != 0x06 && field != off + 1 {
                    continue;
                }
                for v in [u64::MAX, 1 << 63, 1 << 40] {
                    let mut m = bytes.clone();
                    if field + 8 <= m.len() {
                        m[field..field + 8].copy_from_slice(&v.to_le_bytes());
                    }
                    drain(EventReader::from_seekable(
                        Cursor::new(&m),
                        Path::new("h.mcap"),
                        ReaderOptions::default(),
                    ));
                    drain(EventReader::from_stream(
                        &m[..],
                        Path::new("h.mcap"),
                        ReaderOptions::default(),
                    ));
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Mutations in the summary section and footer (read by the crate's SummaryReader).
    #[test]
    fn mutated_summaries_never_panic(which in 0usize..3,
                                     edits in proptest::collection::vec((0usize..4096, any::<u8>()), 1..6)) {
        let names = ["variant_chunked_zstd.mcap", "variant_unchunked.mcap", "davis346_libcaer_cmp_ros2bag.mcap"];
        let mut bytes = fixture_bytes(names[which]);
        let n = bytes.len();
        for (i, v) in &edits {
            bytes[n - 1 - (i % n.min(4096))] = *v;
        }
        drain(EventReader::from_seekable(Cursor::new(&bytes), Path::new("mutated.mcap"), ReaderOptions::default()));
        let _ = ereformer_core::events::info::info_from_seekable(Cursor::new(&bytes), Path::new("m.mcap"), &Default::default());
    }
}
