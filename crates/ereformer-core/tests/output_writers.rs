//! Every depth writer, read back with an independent reader: MCAP through the mcap crate's
//! reader (summary, indexes) and the CDR decoder, npy through ndarray-npy, PNG through the png
//! crate. Also atomicity (no output unless finished, no silent overwrite) and determinism.

use std::path::{Path, PathBuf};

use ereformer_core::depth::image_msg::{decode_cdr, IMAGE_ROS2MSG, IMAGE_SCHEMA_NAME};
use ereformer_core::depth::{DepthFrame, DepthNormalization};
use ereformer_core::eval::inputs::read_npy_map;
use ereformer_core::output::{
    create, metres_to_millimetres, DepthUnits, DepthWriter, OutputConfig, OutputError, OutputFormat,
};
use ndarray::{Array2, Array3};
use ndarray_npy::ReadNpyExt;

const T0: u64 = 1_600_000_000_000_000_000;

fn frames() -> Vec<DepthFrame> {
    (0..5u64)
        .map(|k| {
            let depth = Array2::from_shape_fn((6, 8), |(y, x)| {
                if (x + y + k as usize).rem_euclid(11) == 0 {
                    f32::NAN
                } else {
                    2.0 + 0.75 * x as f32 + 3.0 * y as f32 + k as f32
                }
            });
            let mut f = DepthFrame::new(k, T0 + k * 50_000_000, depth);
            f.events = Some(Array3::from_shape_fn((2, 6, 8), |(c, y, x)| {
                ((x * 3 + y + c) % 4 == 0) as u8 as f32
            }));
            f.ground_truth_m = Some(f.depth_m.mapv(|d| d * 1.1));
            f
        })
        .collect()
}

fn write_all(config: &OutputConfig, frames: &[DepthFrame]) -> ereformer_core::output::Summary {
    let mut w = create(config).unwrap();
    for f in frames {
        w.write(f).unwrap();
    }
    w.finish().unwrap()
}

fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn same_bits(a: f32, b: f32) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

#[test]
fn mcap_round_trip_with_preview() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.mcap");
    let mut config = OutputConfig::new(&path, OutputFormat::Mcap);
    config.topic = "/dvxplorer/depth".into();
    config.frame_id = "dvx".into();
    config.preview = true;
    let input = frames();
    let summary = write_all(&config, &input);
    assert_eq!(summary.frames, 5);
    assert_eq!(summary.first_stamp_ns, Some(T0));
    assert_eq!(listing(dir.path()), vec!["out.mcap"]);

    let bytes = std::fs::read(&path).unwrap();
    // Summary with chunk indexes and statistics, so viewers can seek.
    let s = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("summary section");
    let stats = s.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, 10);
    assert!(!s.chunk_indexes.is_empty());
    assert!(s.chunk_indexes.iter().all(|c| c.compression == "zstd"));
    assert!(s
        .chunk_indexes
        .iter()
        .all(|c| !c.message_index_offsets.is_empty()));

    let mut depth_seen = 0;
    for (k, msg) in mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .enumerate()
    {
        let schema = msg.channel.schema.as_ref().unwrap();
        assert_eq!(schema.name, IMAGE_SCHEMA_NAME);
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(&schema.data[..], IMAGE_ROS2MSG.as_bytes());
        assert_eq!(msg.channel.message_encoding, "cdr");
        assert_eq!(&msg.data[..4], &[0, 1, 0, 0]);
        let img = decode_cdr(&msg.data).unwrap();
        let f = &input[k / 2];
        assert_eq!(img.stamp_ns, f.stamp_ns);
        assert_eq!(msg.log_time, f.stamp_ns);
        assert_eq!(msg.publish_time, f.stamp_ns);
        assert_eq!(img.frame_id, "dvx");
        assert!(!img.is_bigendian);
        if msg.channel.topic == "/dvxplorer/depth" {
            depth_seen += 1;
            assert_eq!((img.height, img.width, img.step), (6, 8, 32));
            assert_eq!(img.encoding, "32FC1");
            let d = img.depth_metres().unwrap();
            assert!(d
                .iter()
                .zip(f.depth_m.iter())
                .all(|(a, b)| same_bits(*a, *b)));
        } else {
            assert_eq!(msg.channel.topic, "/dvxplorer/depth/preview");
            assert_eq!(img.encoding, "rgb8");
            assert_eq!((img.height, img.width, img.step), (6, 8, 24));
            assert_eq!(img.data.len(), 6 * 8 * 3);
        }
    }
    assert_eq!(depth_seen, 5);
}

#[test]
fn mcap_millimetres() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mm.mcap");
    let mut config = OutputConfig::new(&path, OutputFormat::Mcap);
    config.units = Some(DepthUnits::Millimetres);
    let input = frames();
    write_all(&config, &input);
    let bytes = std::fs::read(&path).unwrap();
    let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    assert_eq!(msgs.len(), 5);
    for (msg, f) in msgs.iter().zip(&input) {
        let img = decode_cdr(&msg.data).unwrap();
        assert_eq!(img.encoding, "16UC1");
        assert_eq!(img.step, 16);
        for (px, d) in img.data.chunks_exact(2).zip(f.depth_m.iter()) {
            assert_eq!(
                u16::from_le_bytes([px[0], px[1]]),
                metres_to_millimetres(*d)
            );
        }
    }
}

#[test]
fn npy_folder_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("npy");
    let input = frames();
    write_all(&OutputConfig::new(&out, OutputFormat::Npy), &input);
    let mut names = listing(&out);
    assert_eq!(names.pop().unwrap(), "timestamps.txt");
    assert_eq!(names[0], "0000000000.npy");
    assert_eq!(names.len(), 5);
    for f in &input {
        let file = std::fs::File::open(out.join(format!("{:010}.npy", f.index))).unwrap();
        let back = Array2::<f32>::read_npy(file).unwrap();
        assert!(back
            .iter()
            .zip(f.depth_m.iter())
            .all(|(a, b)| same_bits(*a, *b)));
    }
    let ts = std::fs::read_to_string(out.join("timestamps.txt")).unwrap();
    let lines: Vec<&str> = ts.lines().collect();
    assert_eq!(lines.len(), 5);
    assert_eq!(lines[1], format!("0000000001 {}", T0 + 50_000_000));

    // Normalised units: what the network gives, readable by the evaluation.
    let norm = DepthNormalization::default();
    let out_n = dir.path().join("npy_norm");
    let mut config = OutputConfig::new(&out_n, OutputFormat::Npy);
    config.units = Some(DepthUnits::Normalized);
    let mut given = input[0].clone();
    given.normalized = Some(given.depth_m.mapv(|d| norm.to_normalized(d) * 0.5));
    write_all(&config, &[given.clone(), input[1].clone()]);
    let n0 = read_npy_map(&out_n.join("0000000000.npy")).unwrap();
    assert!(n0
        .iter()
        .zip(given.normalized.as_ref().unwrap())
        .all(|(a, b)| same_bits(*a, *b)));
    let n1 = read_npy_map(&out_n.join("0000000001.npy")).unwrap();
    let want = input[1].depth_m.mapv(|d| norm.to_normalized(d));
    assert!(n1.iter().zip(want.iter()).all(|(a, b)| same_bits(*a, *b)));
}

#[test]
fn png16_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("png");
    let mut input = frames();
    input[0].depth_m[[0, 1]] = 100.0; // saturates
    write_all(&OutputConfig::new(&out, OutputFormat::Png16), &input);
    for f in &input {
        let file = std::fs::File::open(out.join(format!("{:010}.png", f.index))).unwrap();
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (8, 6));
        assert_eq!(info.color_type, png::ColorType::Grayscale);
        assert_eq!(info.bit_depth, png::BitDepth::Sixteen);
        for (px, d) in buf.chunks_exact(2).zip(f.depth_m.iter()) {
            let mm = u16::from_be_bytes([px[0], px[1]]);
            assert_eq!(mm, metres_to_millimetres(*d));
            if d.is_nan() {
                assert_eq!(mm, 0);
            }
        }
    }
    let first = std::fs::File::open(out.join("0000000000.png")).unwrap();
    let mut r = png::Decoder::new(std::io::BufReader::new(first))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    r.next_frame(&mut buf).unwrap();
    assert_eq!(u16::from_be_bytes([buf[2], buf[3]]), 65535);
    assert!(out.join("timestamps.txt").is_file());
}

#[test]
fn preview_folder_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("preview");
    let mut config = OutputConfig::new(&out, OutputFormat::Preview);
    config.side_by_side = true;
    write_all(&config, &frames());
    let file = std::fs::File::open(out.join("0000000003.png")).unwrap();
    let mut r = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    // events | prediction | ground truth
    assert_eq!((info.width, info.height), (24, 6));
    assert_eq!(info.color_type, png::ColorType::Rgb);
}

#[test]
fn unfinished_or_failed_writers_leave_nothing() {
    for format in [
        OutputFormat::Mcap,
        OutputFormat::Npy,
        OutputFormat::Png16,
        OutputFormat::Preview,
    ] {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out");
        let mut w = create(&OutputConfig::new(&target, format)).unwrap();
        let input = frames();
        w.write(&input[0]).unwrap();
        // Mid-way error: a frame whose ground truth has the wrong shape.
        let mut bad = input[1].clone();
        bad.ground_truth_m = Some(Array2::zeros((2, 2)));
        assert!(matches!(w.write(&bad), Err(OutputError::Shape { .. })));
        drop(w);
        assert!(
            listing(dir.path()).is_empty(),
            "{format:?}: {:?}",
            listing(dir.path())
        );
    }
}

#[test]
fn existing_output_needs_force() {
    for format in [OutputFormat::Mcap, OutputFormat::Npy] {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out");
        if format == OutputFormat::Mcap {
            std::fs::write(&target, b"precious").unwrap();
        } else {
            std::fs::create_dir(&target).unwrap();
            std::fs::write(target.join("precious"), b"precious").unwrap();
        }
        let mut config = OutputConfig::new(&target, format);
        assert!(matches!(create(&config), Err(OutputError::Exists { .. })));

        // The target appears while writing: finish refuses and the original stays.
        let dir2 = tempfile::tempdir().unwrap();
        let late = dir2.path().join("late");
        let mut w = create(&OutputConfig::new(&late, format)).unwrap();
        w.write(&frames()[0]).unwrap();
        std::fs::write(&late, b"precious").unwrap();
        assert!(matches!(w.finish(), Err(OutputError::Exists { .. })));
        assert_eq!(std::fs::read(&late).unwrap(), b"precious");
        assert_eq!(listing(dir2.path()), vec!["late"]);

        config.force = true;
        let summary = write_all(&config, &frames());
        assert_eq!(summary.path, target);
        assert_eq!(listing(dir.path()), vec!["out"]);
        if format == OutputFormat::Mcap {
            assert_eq!(&std::fs::read(&target).unwrap()[..8], mcap::MAGIC);
        } else {
            assert!(!target.join("precious").exists());
            assert!(target.join("timestamps.txt").exists());
        }
    }
}

#[test]
fn interrupted_run_finishes_into_a_valid_file() {
    // Ctrl-C: stop feeding frames and finish what was written.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("partial.mcap");
    let mut w = create(&OutputConfig::new(&path, OutputFormat::Mcap)).unwrap();
    for f in &frames()[..2] {
        w.write(f).unwrap();
    }
    assert!(!path.exists());
    w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(mcap::MessageStream::new(&bytes).unwrap().count(), 2);
}

#[test]
fn identical_input_gives_identical_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let read_tree = |p: &PathBuf| -> Vec<(String, Vec<u8>)> {
        if p.is_file() {
            return vec![(String::new(), std::fs::read(p).unwrap())];
        }
        listing(p)
            .into_iter()
            .map(|n| {
                let b = std::fs::read(p.join(&n)).unwrap();
                (n, b)
            })
            .collect()
    };
    for format in [
        OutputFormat::Mcap,
        OutputFormat::Npy,
        OutputFormat::Png16,
        OutputFormat::Preview,
    ] {
        let a = dir.path().join(format!("{format:?}-a"));
        let b = dir.path().join(format!("{format:?}-b"));
        for p in [&a, &b] {
            let mut config = OutputConfig::new(p, format);
            config.preview = true;
            config.side_by_side = true;
            write_all(&config, &frames());
        }
        assert_eq!(read_tree(&a), read_tree(&b), "{format:?}");
    }
}

#[test]
fn units_a_format_cannot_store_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = OutputConfig::new(dir.path().join("x.mcap"), OutputFormat::Mcap);
    config.units = Some(DepthUnits::Normalized);
    assert!(matches!(create(&config), Err(OutputError::Units { .. })));
    let mut config = OutputConfig::new(dir.path().join("p"), OutputFormat::Png16);
    config.units = Some(DepthUnits::Metres);
    assert!(matches!(create(&config), Err(OutputError::Units { .. })));
    assert!(listing(dir.path()).is_empty());
}

#[test]
fn folder_outputs_refuse_a_repeated_index() {
    let dir = tempfile::tempdir().unwrap();
    for format in [
        OutputFormat::Npy,
        OutputFormat::Png16,
        OutputFormat::Preview,
    ] {
        let mut w = create(&OutputConfig::new(
            dir.path().join(format!("{format:?}")),
            format,
        ))
        .unwrap();
        let f = &frames()[0];
        w.write(f).unwrap();
        let err = w.write(f).unwrap_err();
        assert!(
            matches!(err, OutputError::DuplicateIndex { index: 0, .. }),
            "{err}"
        );
    }
    // An MCAP stream may repeat an index (it only sets the sequence number).
    let mut w = create(&OutputConfig::new(
        dir.path().join("x.mcap"),
        OutputFormat::Mcap,
    ))
    .unwrap();
    w.write(&frames()[0]).unwrap();
    w.write(&frames()[0]).unwrap();
    assert_eq!(w.finish().unwrap().frames, 2);
}
