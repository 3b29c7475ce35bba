//! The input side end to end: recording → EventReader → Binner → TensorBuilder, as the engine
//! will chain them (README demo file, DAVIS346 346x260, MVSEC crop).

mod common;

use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
use ereformer_core::events::{EventReader, ReaderOptions};
use ereformer_core::tensors::{Crop, TensorBuilder, TensorOptions};

#[test]
fn davis346_streams_into_cropped_tensors() {
    let mut reader = EventReader::open(
        &common::fixture("davis346_dvs_ros1.mcap"),
        ReaderOptions::default(),
    )
    .unwrap();
    let sensor = reader.sensor_size().unwrap().unwrap();
    assert_eq!(sensor, (346, 260));
    let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, sensor);
    let opts = TensorOptions {
        crop: Some(Crop::MVSEC),
        ..Default::default()
    };
    let mut frame = TensorBuilder::new("frame".parse().unwrap(), sensor, opts.clone()).unwrap();
    let mut voxel = TensorBuilder::new("voxel".parse().unwrap(), sensor, opts).unwrap();
    let mut events = 0;
    let mut bins = 0;
    let mut resets = 0;
    for bin in Binner::new(reader, cfg).unwrap() {
        let bin = bin.unwrap();
        events += bin.events.len();
        bins += 1;
        resets += bin.reset as usize;
        assert_eq!(frame.build(&bin).shape(), &[3, 224, 224]);
        let v = voxel.build(&bin);
        assert_eq!(v.shape(), &[5, 224, 224]);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    // 1.0 s of events in 50 ms windows from the first event: 20 full windows and the last event.
    assert_eq!(events, 571_266);
    assert!((20..=21).contains(&bins), "{bins} bins");
    assert_eq!(resets, 1);
}
