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
