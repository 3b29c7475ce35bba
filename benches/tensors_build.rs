//! Tensor building throughput (events/s) for each representation, on a 50 ms bin of the
//! DAVIS346 recording (346x260, ~28k events), with the MVSEC crop.
//!
//! `cargo bench -p ereformer-core --bench tensors_build -- --warm-up-time 1 --measurement-time 3`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
use ereformer_core::events::{EventReader, ReaderOptions};
use ereformer_core::tensors::{Crop, TensorBuilder, TensorOptions};

fn tensors(c: &mut Criterion) {
    let file = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/fixtures"
    ))
    .join("davis346_dvs_ros1.mcap");
    let reader = EventReader::open(&file, ReaderOptions::default()).unwrap();
    let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, (346, 260));
    let bins: Vec<_> = Binner::new(reader, cfg)
        .unwrap()
        .map(|b| b.unwrap())
        .collect();
    let bin = bins.iter().max_by_key(|b| b.events.len()).unwrap().clone();
    let mut g = c.benchmark_group("tensor");
    g.throughput(Throughput::Elements(bin.events.len() as u64));
    for (repr, normalize) in [
        ("frame", true),
        ("histogram", true),
        ("voxel:5", false),
        ("voxel:5", true),
        ("time_surface", true),
    ] {
        let opts = TensorOptions {
            crop: Some(Crop::MVSEC),
            normalize_voxel: normalize,
            ..Default::default()
        };
        let label = match (repr, normalize) {
            ("voxel:5", false) => "voxel:5 raw".to_string(),
            ("voxel:5", true) => "voxel:5 normalised".to_string(),
            _ => repr.to_string(),
        };
        let mut b = TensorBuilder::new(repr.parse().unwrap(), (346, 260), opts).unwrap();
        g.bench_function(label, |bench| bench.iter(|| b.build(&bin)));
    }
    g.finish();
    let mut g = c.benchmark_group("binning");
    let total: usize = bins.iter().map(|b| b.events.len()).sum();
    g.throughput(Throughput::Elements(total as u64));
    let events: Vec<_> = bins.iter().flat_map(|b| b.events.iter().copied()).collect();
    g.bench_function("duration 50 ms (davis346, 1 s)", |bench| {
        bench.iter(|| {
            let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, (346, 260));
            Binner::from_events(events.clone(), cfg).unwrap().count()
        })
    });
    g.finish();
}

criterion_group!(benches, tensors);
criterion_main!(benches);
