//! `ereformer infer` end to end on real recordings: every representation and output format,
//! one output per bin, monotonic stamps, byte-identical reruns, clean errors.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::fixture;
use ereformer_core::depth::image_msg::decode_cdr;

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run ereformer");
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run ereformer");
    assert!(!out.status.success(), "unexpectedly succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Untrained tiny weights for `in_chans` channels (fast enough for tests).
fn weights(dir: &Path, in_chans: usize) -> PathBuf {
    let path = dir.join(format!("tiny{in_chans}.safetensors"));
    if !path.exists() {
        run_ok(
            ereformer()
                .args([
                    "init",
                    "--preset",
                    "tiny",
                    "--in-chans",
                    &in_chans.to_string(),
                    "-o",
                ])
                .arg(&path),
        );
    }
    path
}

/// A small window of the DAVIS346 demo recording: 64×96 pixels, 0.3 s = 6 bins of 50 ms.
fn infer(
    dir: &Path,
    input: &str,
    in_chans: usize,
    extra: &[&str],
    output: &Path,
) -> serde_json::Value {
    let out = run_ok(
        ereformer()
            .arg("infer")
            .arg(fixture(input))
            .arg("--weights")
            .arg(weights(dir, in_chans))
            .args(["--crop", "100..164,120..216", "--json", "-q", "-o"])
            .arg(output)
            .args(extra)
            .args(if extra.contains(&"--end") {
                &[][..]
            } else {
                &["--end", "0.3"][..]
            }),
    );
    serde_json::from_str(&out).expect("summary JSON")
}

fn mcap_depth_messages(path: &Path, topic: &str) -> Vec<(u64, u64, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary, so viewers can seek");
    assert!(!summary.chunk_indexes.is_empty(), "chunk indexes present");
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == topic)
        .map(|m| (m.log_time, m.publish_time, m.data.into_owned()))
        .collect()
}

#[test]
fn every_representation_runs_with_one_output_per_bin() {
    let dir = tempfile::tempdir().unwrap();
    for (repr, chans) in [
        ("frame", 3),
        ("histogram", 2),
        ("voxel", 5),
        ("voxel:3", 3),
        ("time_surface", 2),
    ] {
        let out = dir.path().join(format!("{repr}.mcap"));
        let summary = infer(
            dir.path(),
            "davis346_dvs_ros1.mcap",
            chans,
            &["--representation", repr],
            &out,
        );
        assert_eq!(summary["bins"], 6, "{repr}: {summary}");
        let msgs = mcap_depth_messages(&out, "/dvs/depth");
        assert_eq!(msgs.len(), 6, "{repr}: one depth image per bin");
        let stamps: Vec<u64> = msgs.iter().map(|m| m.0).collect();
        assert!(
            stamps.windows(2).all(|w| w[1] > w[0]),
            "{repr}: stamps increase: {stamps:?}"
        );
        assert!(
            stamps.windows(2).all(|w| w[1] - w[0] == 50_000_000),
            "{repr}: 50 ms apart"
        );
        for (_, _, data) in &msgs {
            let img = decode_cdr(data).unwrap();
            assert_eq!((img.height, img.width), (64, 96));
            assert_eq!(img.encoding, "32FC1");
            let depth = img.depth_metres().unwrap();
            assert!(
                depth
                    .iter()
                    .all(|d| d.is_finite() && *d >= 1.9 && *d <= 80.0),
                "{repr}: metric depth"
            );
        }
    }
}

#[test]
fn channel_mismatch_is_a_clear_error_and_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.mcap");
    let err = run_err(
        ereformer()
            .arg("infer")
            .arg(fixture("davis346_dvs_ros1.mcap"))
            .arg("--weights")
            .arg(weights(dir.path(), 3))
            .args(["--representation", "voxel", "-o"])
            .arg(&out),
    );
    assert!(
        err.contains("5 channels") && err.contains("takes 3"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn every_output_format_and_reruns_are_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let mcap_a = dir.path().join("a.mcap");
    let mcap_b = dir.path().join("b.mcap");
    infer(
        dir.path(),
        "davis346_dvs_ros1.mcap",
        3,
        &["--preview"],
        &mcap_a,
    );
    infer(
        dir.path(),
        "davis346_dvs_ros1.mcap",
        3,
        &["--preview"],
        &mcap_b,
    );
    assert_eq!(
        std::fs::read(&mcap_a).unwrap(),
        std::fs::read(&mcap_b).unwrap(),
        "deterministic MCAP"
    );
    assert_eq!(
        mcap_depth_messages(&mcap_a, "/dvs/depth/preview").len(),
        6,
        "preview topic"
    );

    let mm = dir.path().join("mm.mcap");
    infer(
        dir.path(),
        "davis346_dvs_ros1.mcap",
        3,
        &["--units", "mm"],
        &mm,
    );
    let first = decode_cdr(&mcap_depth_messages(&mm, "/dvs/depth")[0].2)
        .unwrap()
        .encoding
        .to_string();
    assert_eq!(first, "16UC1");

    for (format, ext) in [("npy", "npy"), ("png16", "png"), ("preview", "png")] {
        let out = dir.path().join(format);
        let summary = infer(
            dir.path(),
            "davis346_dvs_ros1.mcap",
            3,
            &["--format", format],
            &out,
        );
        let files: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        let frames = files.iter().filter(|f| f.ends_with(ext)).count();
        assert_eq!(
            frames as u64,
            summary["bins"].as_u64().unwrap(),
            "{format}: {files:?}"
        );
        let stamps = std::fs::read_to_string(out.join("timestamps.txt")).unwrap();
        assert_eq!(
            stamps.lines().filter(|l| !l.starts_with('#')).count(),
            frames,
            "{format}: timestamps"
        );
        let again = dir.path().join(format!("{format}-again"));
        infer(
            dir.path(),
            "davis346_dvs_ros1.mcap",
            3,
            &["--format", format],
            &again,
        );
        for f in &files {
            assert_eq!(
                std::fs::read(out.join(f)).unwrap(),
                std::fs::read(again.join(f)).unwrap(),
                "{format}/{f}"
            );
        }
    }

    // An existing output is kept unless --force.
    let err = run_err(
        ereformer()
            .arg("infer")
            .arg(fixture("davis346_dvs_ros1.mcap"))
            .arg("--weights")
            .arg(weights(dir.path(), 3))
            .args(["--end", "0.1", "-o"])
            .arg(&mcap_a),
    );
    assert!(err.contains("exists"), "{err}");
    infer(
        dir.path(),
        "davis346_dvs_ros1.mcap",
        3,
        &["--force"],
        &mcap_a,
    );
}

#[test]
fn evt3_recordings_are_stamped_in_ros_time() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("evt3.mcap");
    // 640×480 Prophesee recording; crop a 64×96 window, 3 bins.
    let summary = infer(dir.path(), "evt3_vga_cdr.mcap", 3, &["--end", "0.15"], &out);
    assert!(summary["bins"].as_u64().unwrap() >= 2, "{summary}");
    let msgs = mcap_depth_messages(&out, "/depth");
    let msgs = if msgs.is_empty() {
        let bytes = std::fs::read(&out).unwrap();
        let topic = mcap::MessageStream::new(&bytes)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .channel
            .topic
            .clone();
        mcap_depth_messages(&out, &topic)
    } else {
        msgs
    };
    // Sensor time starts near zero; ROS time of 2023 is ~1.68e18 ns.
    assert!(
        msgs[0].0 > 1_600_000_000_000_000_000,
        "stamp {} is not ROS time",
        msgs[0].0
    );
}

#[test]
fn start_and_end_select_a_window() {
    let dir = tempfile::tempdir().unwrap();
    let whole = infer(
        dir.path(),
        "davis346_dvs_ros1.mcap",
        3,
        &[],
        &dir.path().join("a.mcap"),
    );
    let later = run_ok(
        ereformer()
            .arg("infer")
            .arg(fixture("davis346_dvs_ros1.mcap"))
            .arg("--weights")
            .arg(weights(dir.path(), 3))
            .args([
                "--crop",
                "100..164,120..216",
                "--start",
                "100ms",
                "--end",
                "300000us",
                "--json",
                "-q",
                "-o",
            ])
            .arg(dir.path().join("b.mcap")),
    );
    let later: serde_json::Value = serde_json::from_str(&later).unwrap();
    assert_eq!(whole["bins"], 6);
    assert_eq!(later["bins"], 4);
    assert!(later["events"].as_u64().unwrap() < whole["events"].as_u64().unwrap());
}

#[test]
fn ctrl_c_leaves_a_complete_output_of_the_bins_done() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("interrupted.mcap");
    // 2 ms bins over the full frame: hundreds of bins, far more than run before the signal.
    let mut child = ereformer()
        .arg("infer")
        .arg(fixture("davis346_dvs_ros1.mcap"))
        .arg("--weights")
        .arg(weights(dir.path(), 3))
        .args(["--bin-ms", "2", "-q", "-o"])
        .arg(&out)
        .spawn()
        .unwrap();
    // Wait until the job is running (its partial output exists), then interrupt it.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let started = std::fs::read_dir(dir.path())
            .unwrap()
            .any(|e| e.unwrap().file_name().to_string_lossy().contains("partial"));
        if started || std::time::Instant::now() > deadline {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    std::thread::sleep(std::time::Duration::from_millis(1500));
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "interrupted runs exit with 130");
    let msgs = mcap_depth_messages(&out, "/dvs/depth");
    assert!(
        !msgs.is_empty() && msgs.len() < 500,
        "{} frames",
        msgs.len()
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

// ---------------------------------------------------------------------------------------------
// Batches: several recordings, or windows of one, in one network batch

const CROP: &str = "100..164,120..216";

/// `(log_time, depth metres)` of every depth message of an MCAP output.
fn depth_maps(path: &Path, topic: &str) -> Vec<(u64, Vec<f32>)> {
    mcap_depth_messages(path, topic)
        .into_iter()
        .map(|(t, _, data)| {
            let img = decode_cdr(&data).unwrap();
            (t, img.depth_metres().unwrap().iter().copied().collect())
        })
        .collect()
}

/// Largest relative difference (depth is exp of the network output, so 1e-5 there is a few
/// 1e-5 here).
fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(1e-6))
        .fold(0.0, f32::max)
}

fn assert_same_maps(batched: &[(u64, Vec<f32>)], alone: &[(u64, Vec<f32>)], what: &str) {
    assert_eq!(batched.len(), alone.len(), "{what}: frame count");
    assert!(!alone.is_empty(), "{what}: frames");
    for (k, (b, a)) in batched.iter().zip(alone).enumerate() {
        assert_eq!(b.0, a.0, "{what}: stamp of frame {k}");
        let d = max_rel_diff(&a.1, &b.1);
        assert!(d < 1e-4, "{what}: frame {k} differs by {d} (relative)");
    }
}

#[test]
fn a_batch_of_recordings_equals_separate_runs() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path(), 3);
    // Two DAVIS346 recordings of different lengths (the second is 0.2 s: it ends first and
    // drops out of the batch) and a Prophesee VGA one, all cropped to 64×96.
    let inputs = [
        "davis346_dvs_ros1.mcap",
        "davis346_libcaer_cmp_ros1.mcap",
        "evt3_vga_cdr.mcap",
    ];
    let out = dir.path().join("batch");
    let summary: serde_json::Value = serde_json::from_str(&run_ok(
        ereformer()
            .arg("infer")
            .args(inputs.iter().map(|i| fixture(i)))
            .arg("--weights")
            .arg(&w)
            .args([
                "--crop",
                CROP,
                "--end",
                "0.3",
                "--format",
                "mcap",
                "--preview",
            ])
            .args(["--json", "-q", "-o"])
            .arg(&out),
    ))
    .unwrap();
    assert_eq!(summary["batch"], 3, "{summary}");
    let bins: Vec<u64> = summary["streams"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["bins"].as_u64().unwrap())
        .collect();
    assert_eq!(bins[0], 6, "{summary}");
    assert!(bins[1] < bins[0], "different lengths: {bins:?}");
    assert_eq!(summary["bins"].as_u64().unwrap(), bins.iter().sum::<u64>());
    assert_eq!(
        summary["steps"].as_u64().unwrap(),
        *bins.iter().max().unwrap()
    );
    for (k, input) in inputs.iter().enumerate() {
        let stem = input.trim_end_matches(".mcap");
        let batched = out.join(format!("{stem}.mcap"));
        assert_eq!(
            summary["streams"][k]["output"].as_str().unwrap(),
            batched.to_str().unwrap()
        );
        let alone = dir.path().join(format!("{stem}-alone.mcap"));
        let single = infer(dir.path(), input, 3, &["--preview"], &alone);
        assert_eq!(single["bins"].as_u64().unwrap(), bins[k], "{input}");
        for key in ["events", "resets", "dropped_out_of_sensor", "dropped_other"] {
            assert_eq!(single[key], summary["streams"][k][key], "{input}: {key}");
        }
        // The topic comes from each input: /dvs/depth for the DAVIS files, else /depth.
        let topic = single_topic(&alone);
        assert_same_maps(
            &depth_maps(&batched, &topic),
            &depth_maps(&alone, &topic),
            input,
        );
        assert_eq!(
            mcap_depth_messages(&batched, &format!("{topic}/preview")).len(),
            bins[k] as usize,
            "{input}: previews"
        );
    }
}

/// The depth topic of an output (the one not ending in /preview).
fn single_topic(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    summary
        .channels
        .values()
        .map(|c| c.topic.clone())
        .find(|t| !t.ends_with("/preview"))
        .unwrap()
}

#[test]
fn batch_windows_equal_start_end_runs() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path(), 3);
    let out = dir.path().join("windows");
    let summary: serde_json::Value = serde_json::from_str(&run_ok(
        ereformer()
            .arg("infer")
            .arg(fixture("davis346_dvs_ros1.mcap"))
            .arg("--weights")
            .arg(&w)
            .args([
                "--crop", CROP, "--end", "0.3", "--batch", "3", "--format", "npy",
            ])
            .args(["--units", "normalized"])
            .args(["--json", "-q", "-o"])
            .arg(&out),
    ))
    .unwrap();
    let streams = summary["streams"].as_array().unwrap();
    assert_eq!(streams.len(), 3, "{summary}");
    let windows: Vec<(i64, i64)> = streams
        .iter()
        .map(|s| {
            (
                s["start_us"].as_i64().unwrap(),
                s["end_us"].as_i64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        windows,
        [(0, 100_000), (100_000, 200_000), (200_000, 300_000)],
        "equal, contiguous, whole bins"
    );
    for (k, (start, end)) in windows.iter().enumerate() {
        assert_eq!(streams[k]["bins"], 2, "{summary}");
        let batched = out.join(format!("davis346_dvs_ros1_w{k:03}"));
        let alone = dir.path().join(format!("alone{k}"));
        run_ok(
            ereformer()
                .arg("infer")
                .arg(fixture("davis346_dvs_ros1.mcap"))
                .arg("--weights")
                .arg(&w)
                .args([
                    "--crop",
                    CROP,
                    "--format",
                    "npy",
                    "--units",
                    "normalized",
                    "-q",
                ])
                .args([
                    "--start",
                    &format!("{start}us"),
                    "--end",
                    &format!("{end}us"),
                ])
                .arg("-o")
                .arg(&alone),
        );
        assert_eq!(
            std::fs::read(batched.join("timestamps.txt")).unwrap(),
            std::fs::read(alone.join("timestamps.txt")).unwrap(),
            "window {k}: stamps"
        );
        for i in 0..2 {
            let name = format!("{i:010}.npy");
            let read = |p: PathBuf| -> Vec<f32> {
                let a: ndarray::Array2<f32> = ndarray_npy::read_npy(p).unwrap();
                a.iter().copied().collect()
            };
            // The network's own output: the batch and the lone run agree to 1e-5.
            let (b, a) = (read(batched.join(&name)), read(alone.join(&name)));
            let d = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-5, "window {k} frame {i}: {d}");
        }
    }
}

#[test]
fn different_sensor_sizes_in_a_batch_are_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mixed");
    let err = run_err(
        ereformer()
            .arg("infer")
            .arg(fixture("davis346_dvs_ros1.mcap"))
            .arg(fixture("evt3_vga_cdr.mcap"))
            .arg("--weights")
            .arg(weights(dir.path(), 3))
            .args(["--end", "0.1", "-o"])
            .arg(&out),
    );
    assert!(
        err.contains("davis346_dvs_ros1.mcap")
            && err.contains("evt3_vga_cdr.mcap")
            && err.contains("[3, 260, 346]")
            && err.contains("[3, 480, 640]")
            && err.contains("--crop"),
        "{err}"
    );
    assert!(!out.exists(), "no output folder left behind");
}

// ---------------------------------------------------------------------------------------------
// Ground truth in side-by-side previews

use common::synthetic::SyntheticRecording;

fn read_png(path: &Path) -> (usize, usize, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

/// Pixels `[x0, x1)` of an RGB image: (non-black, grey 128, total).
fn panel_counts(img: &(usize, usize, Vec<u8>), x0: usize, x1: usize) -> (usize, usize, usize) {
    let (w, h, data) = img;
    let (mut lit, mut grey) = (0, 0);
    for y in 0..*h {
        for x in x0..x1 {
            let p = &data[(y * w + x) * 3..(y * w + x) * 3 + 3];
            if p != [0, 0, 0] {
                lit += 1;
            }
            if p == [128, 128, 128] {
                grey += 1;
            }
        }
    }
    (lit, grey, (x1 - x0) * h)
}

fn synthetic(dir: &Path, name: &str, rec: &SyntheticRecording) -> PathBuf {
    let path = dir.join(name);
    rec.write(&path);
    path
}

fn infer_synthetic(dir: &Path, input: &Path, extra: &[&str], output: &Path) -> serde_json::Value {
    serde_json::from_str(&run_ok(
        ereformer()
            .arg("infer")
            .arg(input)
            .arg("--weights")
            .arg(weights(dir, 3))
            .args(["--side-by-side", "--json", "-q", "-o"])
            .arg(output)
            .args(extra),
    ))
    .unwrap()
}

#[test]
fn side_by_side_previews_show_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    // 96×64, 0.5 s of events, depth maps at the ends of the 50 ms bins except 200 and 250 ms.
    let rec = SyntheticRecording {
        depth_gap_ms: Some((200, 300)),
        ..SyntheticRecording::default()
    };
    let input = synthetic(dir.path(), "synthetic.mcap", &rec);
    let out = dir.path().join("previews");
    let summary = infer_synthetic(dir.path(), &input, &["--format", "preview"], &out);
    assert_eq!(summary["bins"], 10, "{summary}");
    let gt = &summary["ground_truth"];
    assert_eq!(gt["topic"], "/davis/left/depth_image_raw", "{summary}");
    assert_eq!(
        (gt["maps"].as_u64(), gt["paired"].as_u64()),
        (Some(8), Some(8))
    );
    for i in 0..10u64 {
        let img = read_png(&out.join(format!("{i:010}.png")));
        assert_eq!(
            (img.0, img.1),
            (3 * 96, 64),
            "events | depth | ground truth"
        );
        let (lit, grey, total) = panel_counts(&img, 192, 288);
        if i == 3 || i == 4 {
            // No map within 10 ms of 200 / 250 ms: black, marked NO GT.
            assert!(
                grey > 20 && lit == grey,
                "frame {i}: {lit} lit, {grey} grey"
            );
        } else {
            // Every pixel but the no-depth column is coloured.
            assert_eq!(lit, total - 64, "frame {i}: ground truth panel");
        }
    }
    // The ground truth panel is the map through the same colour map, cropped as the input.
    let cropped = dir.path().join("cropped");
    infer_synthetic(
        dir.path(),
        &input,
        &[
            "--format",
            "preview",
            "--crop",
            "8..40,16..64",
            "--end",
            "0.1",
        ],
        &cropped,
    );
    let img = read_png(&cropped.join("0000000000.png"));
    assert_eq!((img.0, img.1), (3 * 48, 32));
    let map = rec.depth_map(0);
    let expected = ndarray::Array2::from_shape_fn((32, 48), |(y, x)| map[(y + 8) * 96 + x + 16]);
    let style = ereformer_core::output::PreviewStyle::default();
    let panel = ereformer_core::output::preview::colorize_depth(expected.view(), &style);
    for y in 0..32 {
        for x in 0..48 {
            let at = (y * img.0 + 96 + x) * 3;
            assert_eq!(&img.2[at..at + 3], &panel.pixel(x, y)[..], "({x}, {y})");
        }
    }

    // The MCAP preview topic gets the same three panels.
    let mcap_out = dir.path().join("gt.mcap");
    infer_synthetic(
        dir.path(),
        &input,
        &["--preview", "--end", "0.1"],
        &mcap_out,
    );
    let previews = mcap_depth_messages(&mcap_out, "/davis/left/depth/preview");
    assert_eq!(previews.len(), 2);
    let img = decode_cdr(&previews[0].2).unwrap();
    assert_eq!(
        (img.width, img.height, img.encoding.as_ref()),
        (288, 64, "rgb8")
    );
    let third = (img.width as usize, img.height as usize, img.data.to_vec());
    assert_eq!(panel_counts(&third, 192, 288).0, 96 * 64 - 64);
}

#[test]
fn ground_truth_from_a_separate_file_or_none() {
    let dir = tempfile::tempdir().unwrap();
    let both = synthetic(dir.path(), "both.mcap", &SyntheticRecording::default());
    let events_only = synthetic(
        dir.path(),
        "events.mcap",
        &SyntheticRecording {
            depth: false,
            ..SyntheticRecording::default()
        },
    );
    let depth_only = synthetic(
        dir.path(),
        "depth.mcap",
        &SyntheticRecording {
            events: false,
            depth_topic: "/gt/depth".into(),
            depth_encoding: "16UC1",
            ..SyntheticRecording::default()
        },
    );
    let args = ["--format", "preview", "--end", "0.15"];
    let together = dir.path().join("together");
    infer_synthetic(dir.path(), &both, &args, &together);
    let apart = dir.path().join("apart");
    let summary = infer_synthetic(
        dir.path(),
        &events_only,
        &[&args[..], &["--ground-truth", depth_only.to_str().unwrap()]].concat(),
        &apart,
    );
    assert_eq!(summary["ground_truth"]["topic"], "/gt/depth", "{summary}");
    for i in 0..3 {
        let name = format!("{i:010}.png");
        let (a, b) = (
            read_png(&together.join(&name)),
            read_png(&apart.join(&name)),
        );
        assert_eq!((a.0, b.0), (288, 288));
        // 16UC1 millimetres round to 1 mm: the colours agree but for rounding.
        let (la, _, _) = panel_counts(&a, 192, 288);
        let (lb, _, _) = panel_counts(&b, 192, 288);
        assert_eq!(la, lb, "{name}");
        let near = a.2.iter().zip(&b.2).all(|(x, y)| x.abs_diff(*y) <= 1);
        assert!(near, "{name}: same panels");
    }
    // Without a depth topic anywhere: events | depth only, and no ground-truth summary.
    let plain = dir.path().join("plain");
    let summary = infer_synthetic(dir.path(), &events_only, &args, &plain);
    assert!(summary["ground_truth"].is_null(), "{summary}");
    assert_eq!(read_png(&plain.join("0000000000.png")).0, 192);
    // An explicit ground-truth file without a depth topic is an error.
    let err = run_err(
        ereformer()
            .arg("infer")
            .arg(&events_only)
            .arg("--weights")
            .arg(weights(dir.path(), 3))
            .args(["--side-by-side", "--format", "preview", "--ground-truth"])
            .arg(&events_only)
            .arg("-o")
            .arg(dir.path().join("never")),
    );
    assert!(err.contains("no sensor_msgs/Image topic"), "{err}");
}

// The demo weights the README runs (`weights/ereformer-demo-sim.safetensors`) load, run, and
// still see depth at the sensor's own size and at a small one: on simulated sequences they were
// not trained on, a street and a room at DAVIS346's 346x260 and a street at 128x96, each whole,
// they beat the best constant prediction on the same frames (the sequence's own mean log depth).
// Catches a broken file, a loader or fp16 regression, or a network change that the weights no
// longer fit.

fn demo_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/ereformer-demo-sim.safetensors")
}

/// Abs.Rel below this share of the constant's. Measured on these clips: 0.85 (the street's first
/// 3 s at 346x260, before the recurrent state has settled; 0.59 over its 10 s), 0.64 (room), 0.43
/// (128x96).
const ABS_REL_FRACTION: f64 = 0.9;
/// δ<1.25 above the constant's by this much (measured: 0.52 against 0.22, 0.65 against 0.42,
/// 0.53 against 0.20).
const DELTA_MARGIN: f64 = 0.15;

#[test]
fn demo_weights_beat_the_constant_on_held_out_sequences() {
    let dir = tempfile::tempdir().unwrap();
    // Held-out seeds of weights/README.md (never trained on), their first seconds here.
    for (scene, seed, size, seconds) in [
        ("street", "424242", "346x260", "3"),
        ("room", "6001", "346x260", "3"),
        ("street", "6006", "128x96", "4"),
    ] {
        let name = format!("{scene}-{seed}-{size}");
        let seq = dir.path().join(format!("{name}.mcap"));
        run_ok(
            ereformer()
                .args([
                    "simulate",
                    "--scene",
                    scene,
                    "--seed",
                    seed,
                    "--resolution",
                    size,
                ])
                .args(["--duration", seconds, "-q", "-o"])
                .arg(&seq),
        );
        let depth = dir.path().join(format!("{name}-depth.mcap"));
        run_ok(
            ereformer()
                .arg("infer")
                .arg(&seq)
                .arg("--weights")
                .arg(demo_weights())
                .args(["-q", "-o"])
                .arg(&depth),
        );
        let json = run_ok(
            ereformer()
                .args(["eval", "--pred"])
                .arg(&depth)
                .arg("--target")
                .arg(&seq)
                .arg("--baseline-from")
                .arg(&seq)
                .arg("--json"),
        );
        let m: serde_json::Value = serde_json::from_str(&json).unwrap();
        let get = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let base = &m["baseline"]["metrics"];
        let (abs_rel, base_abs_rel) = (get(&m, "abs_rel_diff"), get(base, "abs_rel_diff"));
        let (delta, base_delta) = (
            get(&m, "threshold_delta_1.25"),
            get(base, "threshold_delta_1.25"),
        );
        assert!(m["frames"].as_u64().unwrap() >= 50, "{name}: {m}");
        assert!(
            abs_rel < ABS_REL_FRACTION * base_abs_rel,
            "{name}: abs_rel {abs_rel} against the constant's {base_abs_rel}"
        );
        assert!(
            delta > base_delta + DELTA_MARGIN,
            "{name}: δ<1.25 {delta} against the constant's {base_delta}"
        );
    }
}
