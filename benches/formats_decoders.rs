//! Whole-file decoding throughput (events/s) of every recording format, through the engine's
//! one entry point (`Recording::open`, then every batch): container walking, decompression and
//! payload decoding included, the file in the page cache.
//!
//! `cargo bench -p ereformer-core --bench formats_decoders -- --warm-up-time 1 --measurement-time 3`
//!
//! The same files through faery, expelliarmus, the `evt3` package, `aedat`, h5py and `rosbags`:
//! `tools/bench/compare_decoders.sh` (one run, one table).

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ereformer_core::events::{ReaderOptions, Recording};

fn formats(name: &str) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/fixtures/formats"
    ))
    .join(name)
}

/// Events in the file, counted once outside the measurement.
fn decode_all(path: &std::path::Path) -> u64 {
    let rec = Recording::open(
        path,
        ReaderOptions {
            // A given size skips the derivation pass of files that state none.
            sensor_size: Some((1280, 720)),
            ..Default::default()
        },
    )
    .expect("fixture opens");
    rec.map(|b| b.expect("fixture decodes").events.len() as u64)
        .sum()
}

fn bench(c: &mut Criterion) {
    let files = [
        ("raw_evt3", "evt3_vga.raw"),
        ("raw_evt2", "evt2_gen3.raw"),
        ("dat", "cd_vga.dat"),
        ("aedat4_lz4", "davis346.aedat4"),
        ("hdf5_dsec_blosc", "dsec_events.h5"),
        ("hdf5_mvsec", "mvsec_sim_data.hdf5"),
        ("ros1_bag_evt3", "prophesee_evt3_ros1.bag"),
        ("rosbag2_db3_evt3", "prophesee_evt3_db3"),
        ("rosbag2_split_mcap", "davis346_mcap_split"),
    ];
    let mut g = c.benchmark_group("decode_file");
    for (label, name) in files {
        let path = formats(name);
        if !path.exists() {
            continue;
        }
        let events = decode_all(&path);
        g.throughput(Throughput::Elements(events));
        g.bench_function(label, |b| b.iter(|| decode_all(&path)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
