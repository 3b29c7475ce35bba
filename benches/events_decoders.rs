//! Decoder throughput (events/s): evt3, libcaer_cmp and dvs_msgs arrays, from the fixtures'
//! message payloads, decoded in memory (no I/O, no decompression).
//!
//! `cargo bench -p ereformer-core --bench events_decoders -- --warm-up-time 1 --measurement-time 3`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ereformer_core::events::mcap_reader::{McapItem, MessageRecord};
use ereformer_core::events::{McapReader, TopicDecoder, TopicMeta};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/fixtures"
    ))
    .join(name)
}

/// All messages of the file's (single) topic, and its metadata.
fn messages(name: &str) -> (TopicMeta, Vec<MessageRecord>) {
    let mut r = McapReader::open(&fixture(name), Default::default()).expect("fixture");
    let mut schemas = std::collections::HashMap::new();
    let mut meta = None;
    let mut out = Vec::new();
    while let Ok(Some(item)) = r.next_item() {
        match item {
            McapItem::Schema(s) => {
                schemas.insert(s.id, s);
            }
            McapItem::Channel(c) => {
                let s = &schemas[&c.schema_id];
                meta = Some(TopicMeta {
                    topic: c.topic,
                    schema: s.name.clone(),
                    schema_encoding: s.encoding.clone(),
                    message_encoding: c.message_encoding,
                });
            }
            McapItem::Message(m) => out.push(m),
        }
    }
    (meta.expect("a channel"), out)
}

fn bench_file(c: &mut Criterion, label: &str, name: &str) {
    let (meta, msgs) = messages(name);
    let file = fixture(name);
    let mut probe = TopicDecoder::new(&file, meta.clone()).unwrap();
    let events: u64 = msgs
        .iter()
        .map(|m| probe.decode(m).unwrap().events.len() as u64)
        .sum();
    let bytes: u64 = msgs.iter().map(|m| m.data.len() as u64).sum();
    let mut g = c.benchmark_group("decode_bytes");
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function(label, |b| {
        b.iter(|| {
            let mut d = TopicDecoder::new(&file, meta.clone()).unwrap();
            msgs.iter()
                .map(|m| d.decode(m).unwrap().events.len())
                .sum::<usize>()
        })
    });
    g.finish();
    let mut g = c.benchmark_group("decode");
    g.throughput(Throughput::Elements(events));
    g.bench_function(label, |b| {
        b.iter(|| {
            let mut d = TopicDecoder::new(&file, meta.clone()).unwrap();
            let mut n = 0usize;
            for m in &msgs {
                n += d.decode(m).unwrap().events.len();
            }
            n
        })
    });
    g.finish();
}

fn decoders(c: &mut Criterion) {
    bench_file(c, "evt3 (evt3_trigger_cdr)", "evt3_trigger_cdr.mcap");
    bench_file(
        c,
        "libcaer_cmp (davis346 ros2bag)",
        "davis346_libcaer_cmp_ros2bag.mcap",
    );
    bench_file(c, "dvs_msgs cdr (davis346)", "davis346_dvs_cdr.mcap");
    bench_file(c, "dvs_msgs ros1 (davis346)", "davis346_dvs_ros1.mcap");
}

fn reader(c: &mut Criterion) {
    // Whole pipeline from the file: MCAP container, zstd chunks, message fields, payloads.
    let file = fixture("davis346_dvs_ros1.mcap");
    let mut g = c.benchmark_group("read_file");
    g.throughput(Throughput::Elements(571_266));
    g.bench_function("EventReader davis346_dvs_ros1 (zstd)", |b| {
        b.iter(|| {
            let r = ereformer_core::events::EventReader::open(&file, Default::default()).unwrap();
            r.map(|b| b.unwrap().events.len()).sum::<usize>()
        })
    });
    g.finish();
}

criterion_group!(benches, decoders, reader);
criterion_main!(benches);
