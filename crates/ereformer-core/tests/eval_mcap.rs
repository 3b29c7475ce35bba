//! Evaluation from MCAP: a prediction written by the MCAP depth writer against a ROS 1
//! ground-truth file laid out like MVSEC (`/davis/left/depth_image_raw`, `32FC1` metres),
//! paired by nearest stamp within the tolerance.

use std::collections::BTreeMap;
use std::path::Path;

use ereformer_core::depth::DepthFrame;
use ereformer_core::eval::inputs::{
    evaluate_mcaps, mean_normalized_depth, pair_by_stamp, McapPairing, MVSEC_DEPTH_TOPIC,
};
use ereformer_core::eval::{EvalConfig, EvalError, Evaluator, Units};
use ereformer_core::output::{create, DepthUnits, DepthWriter, OutputConfig, OutputFormat};
use ndarray::Array2;

const T0: u64 = 1_506_117_900_000_000_000;
const PERIOD: u64 = 50_000_000;

fn target(k: u64) -> Array2<f32> {
    Array2::from_shape_fn((5, 7), |(y, x)| {
        if (x * y + k as usize).rem_euclid(5) == 0 {
            f32::NAN
        } else {
            3.0 + 4.0 * y as f32 + x as f32 * 0.5 + k as f32
        }
    })
}

fn prediction(k: u64) -> Array2<f32> {
    target(k).mapv(|d| if d.is_nan() { 20.0 } else { d * 1.07 + 0.3 })
}

/// ROS 1 `sensor_msgs/Image`, as rosbag → MCAP conversion writes MVSEC's depth.
fn ros1_image(stamp_ns: u64, depth: &Array2<f32>) -> Vec<u8> {
    let (h, w) = depth.dim();
    let mut b = Vec::new();
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&((stamp_ns / 1_000_000_000) as u32).to_le_bytes());
    b.extend_from_slice(&((stamp_ns % 1_000_000_000) as u32).to_le_bytes());
    let frame = b"left_cam";
    b.extend_from_slice(&(frame.len() as u32).to_le_bytes());
    b.extend_from_slice(frame);
    b.extend_from_slice(&(h as u32).to_le_bytes());
    b.extend_from_slice(&(w as u32).to_le_bytes());
    b.extend_from_slice(&5u32.to_le_bytes());
    b.extend_from_slice(b"32FC1");
    b.push(0);
    b.extend_from_slice(&((w * 4) as u32).to_le_bytes());
    b.extend_from_slice(&((w * h * 4) as u32).to_le_bytes());
    for v in depth.iter() {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

fn write_ground_truth(path: &Path, n: u64) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    // Uncompressed small chunks, so that a cut-off copy still holds complete chunks.
    let mut w = mcap::WriteOptions::new()
        .profile("ros1")
        .compression(None)
        .chunk_size(Some(512))
        .create(file)
        .unwrap();
    let schema = w
        .add_schema(
            "sensor_msgs/Image",
            "ros1msg",
            b"Header header\nuint32 height\n",
        )
        .unwrap();
    let ch = w
        .add_channel(schema, MVSEC_DEPTH_TOPIC, "ros1", &BTreeMap::new())
        .unwrap();
    // A second, non-depth image topic that must be ignored.
    let other = w
        .add_channel(schema, "/davis/left/image_raw", "ros1", &BTreeMap::new())
        .unwrap();
    for k in 0..n {
        let stamp = T0 + k * PERIOD;
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: k as u32,
            log_time: stamp,
            publish_time: stamp,
        };
        w.write_to_known_channel(&header, &ros1_image(stamp, &target(k)))
            .unwrap();
        let mut gray = ros1_image(stamp, &target(k));
        // Turn the encoding into "mono8" so it is not a depth topic.
        let at = gray.windows(5).position(|s| s == b"32FC1").unwrap();
        gray.splice(at..at + 5, b"mono8".iter().copied());
        let header = mcap::records::MessageHeader {
            channel_id: other,
            ..header
        };
        w.write_to_known_channel(&header, &gray).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn prediction_mcap_against_mvsec_like_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.mcap");
    write_ground_truth(&gt, 6);

    // Predictions 3 ms late, frame 2 missing, plus one 20 ms off (beyond tolerance).
    let pred = dir.path().join("pred.mcap");
    let mut config = OutputConfig::new(&pred, OutputFormat::Mcap);
    config.topic = "/davis/left/depth".into();
    config.preview = true; // an rgb8 topic that must not count as depth
    let mut w = create(&config).unwrap();
    let mut expected = Evaluator::new(EvalConfig {
        units: Units::Metres,
        ..EvalConfig::default()
    });
    for (i, k) in [0u64, 1, 3, 4, 5].into_iter().enumerate() {
        let offset = if k == 5 { 20_000_000 } else { 3_000_000 };
        let frame = DepthFrame::new(i as u64, T0 + k * PERIOD + offset, prediction(k));
        w.write(&frame).unwrap();
        if k != 5 {
            expected
                .add_frame(prediction(k).view(), target(k).view())
                .unwrap();
        }
    }
    w.finish().unwrap();

    let out = evaluate_mcaps(&pred, &gt, &McapPairing::default(), EvalConfig::default()).unwrap();
    assert_eq!(out.pred_topic, "/davis/left/depth");
    assert_eq!(out.target_topic, MVSEC_DEPTH_TOPIC);
    assert_eq!((out.pred_count, out.target_count, out.paired), (5, 6, 4));
    let want = expected.finish();
    assert_eq!(out.metrics, want);

    // A tighter tolerance pairs nothing.
    let tight = McapPairing {
        tolerance_ns: 1_000_000,
        ..McapPairing::default()
    };
    let err = evaluate_mcaps(&pred, &gt, &tight, EvalConfig::default()).unwrap_err();
    assert!(matches!(err, EvalError::NoPairs { .. }), "{err}");

    // Millimetre predictions decode back to metres (to the millimetre).
    let pred_mm = dir.path().join("pred_mm.mcap");
    let mut config = OutputConfig::new(&pred_mm, OutputFormat::Mcap);
    config.units = Some(DepthUnits::Millimetres);
    let mut w = create(&config).unwrap();
    w.write(&DepthFrame::new(0, T0, prediction(0))).unwrap();
    w.finish().unwrap();
    let out = evaluate_mcaps(
        &pred_mm,
        &gt,
        &McapPairing::default(),
        EvalConfig::default(),
    )
    .unwrap();
    assert_eq!(out.paired, 1);
    assert!(out.metrics.get("abs_rel_diff").unwrap() > 0.05);
}

#[test]
fn topic_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.mcap");
    write_ground_truth(&gt, 2);
    let pairing = McapPairing {
        target_topic: Some("/nope".into()),
        ..McapPairing::default()
    };
    let err = evaluate_mcaps(&gt, &gt, &pairing, EvalConfig::default()).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("gt.mcap") && msg.contains("/nope"), "{msg}");
    assert_eq!(pair_by_stamp(&[5], &[5], 0), vec![(0, 0)]);
}

#[test]
fn cut_off_ground_truth_is_evaluated_up_to_the_cut() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.mcap");
    write_ground_truth(&gt, 6);
    let bytes = std::fs::read(&gt).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();

    let pred = dir.path().join("pred.mcap");
    let mut w = create(&OutputConfig::new(&pred, OutputFormat::Mcap)).unwrap();
    for k in 0..6u64 {
        w.write(&DepthFrame::new(k, T0 + k * PERIOD, prediction(k)))
            .unwrap();
    }
    w.finish().unwrap();
    let out = evaluate_mcaps(&pred, &cut, &McapPairing::default(), EvalConfig::default()).unwrap();
    assert!(out.target_truncated && !out.pred_truncated);
    assert!(
        out.target_count > 0 && out.target_count < 6,
        "{}",
        out.target_count
    );
    assert_eq!(out.paired, out.target_count);
}

#[test]
fn mean_normalized_depth_over_files_and_baseline_through_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write_ground_truth(&a, 3);
    write_ground_truth(&b, 2);
    let norm = ereformer_core::depth::DepthNormalization::default();
    // By hand: every non-NaN target of both files (all are under 80 m), normalised.
    let mut values = Vec::new();
    for n in [3u64, 2] {
        for k in 0..n {
            values.extend(
                target(k)
                    .iter()
                    .filter(|d| !d.is_nan())
                    .map(|&d| norm.to_normalized(d) as f64),
            );
        }
    }
    let want = values.iter().sum::<f64>() / values.len() as f64;
    let mean = mean_normalized_depth(&[a.clone(), b.clone()], None, &norm).unwrap();
    assert_eq!((mean.maps, mean.pixels), (5, values.len() as u64));
    assert!(
        (mean.normalized as f64 - want).abs() < 1e-6,
        "{} vs {want}",
        mean.normalized
    );

    // The baseline of an MCAP evaluation is that constant scored on the paired frames.
    let config = EvalConfig {
        constant_baseline: Some(mean.normalized),
        ..EvalConfig::default()
    };
    let out = evaluate_mcaps(&a, &a, &McapPairing::default(), config).unwrap();
    let baseline = out.metrics.baseline.clone().expect("baseline");
    let mut by_hand = Evaluator::new(EvalConfig {
        units: Units::Metres,
        ..EvalConfig::default()
    });
    for k in 0..3 {
        let constant = Array2::from_elem((5, 7), norm.to_metres(mean.normalized));
        by_hand
            .add_frame(constant.view(), target(k).view())
            .unwrap();
    }
    assert_eq!(baseline.metrics, by_hand.finish());
    assert!(out.metrics.get("abs_rel_diff").unwrap() < 1e-4);

    // A file without depth is a clear error naming it.
    let events_only = dir.path().join("none.mcap");
    std::fs::write(&events_only, b"not an mcap").unwrap();
    let err = mean_normalized_depth(&[events_only], None, &norm).unwrap_err();
    assert!(err.to_string().contains("none.mcap"), "{err}");
}
