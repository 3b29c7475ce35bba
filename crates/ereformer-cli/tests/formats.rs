//! Every command that takes a recording, on every format of `shared/fixtures/formats/`:
//! `info --json`, `infer` with `--start/--end`, and `eval` / `train` on MVSEC's HDF5 pair
//! (the format with depth), all through the one entry point of the core.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

fn formats(name: &str) -> PathBuf {
    common::fixture("formats").join(name)
}

fn have_fixtures() -> bool {
    formats("EXPECTED.json").exists()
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

fn weights(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.safetensors");
    if !path.exists() {
        run_ok(
            ereformer()
                .args(["init", "--preset", "tiny", "-o"])
                .arg(&path),
        );
    }
    path
}

/// Every readable format, with a window of `--start`/`--end` that holds events and the bins
/// of 50 ms it gives (mvsec_style.hdf5 holds one 30 ms packet).
const RECORDINGS: &[(&str, &str, &str, u64)] = &[
    ("prophesee_evt3_ros1.bag", "0", "150ms", 3),
    ("prophesee_evt3_db3", "0", "150ms", 3),
    ("libcaer_rollover_db3", "0", "150ms", 3),
    ("davis346_mcap_split", "0", "150ms", 3),
    ("evt3_vga.raw", "100ms", "250ms", 3),
    ("evt2_gen3.raw", "0", "150ms", 3),
    ("cd_vga.dat", "100ms", "250ms", 3),
    ("davis346.aedat4", "0", "100ms", 2),
    ("dsec_events.h5", "200ms", "350ms", 3),
    ("mvsec_style.hdf5", "0", "50ms", 1),
    ("mvsec_sim_data.hdf5", "100ms", "250ms", 3),
];

#[test]
fn info_json_for_every_format() {
    if !have_fixtures() {
        return;
    }
    let exp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(formats("EXPECTED.json")).unwrap()).unwrap();
    for (name, ..) in RECORDINGS {
        let out = run_ok(ereformer().arg("info").arg(formats(name)).arg("--json"));
        let info: serde_json::Value = serde_json::from_str(&out).unwrap();
        let want = &exp["files"][name]["topics"][0];
        let got = &info["topics"][0];
        for key in [
            "events",
            "on",
            "off",
            "triggers",
            "first_t_us",
            "last_t_us",
            "width",
            "height",
        ] {
            assert_eq!(got[key], want[key], "{name}: {key}");
        }
        assert_eq!(
            got["topic"],
            want.get("topic").cloned().unwrap_or_default(),
            "{name}"
        );
        assert_eq!(
            got.get("messages").is_some(),
            want.get("messages").is_some(),
            "{name}"
        );
        // The table names the format.
        let table = run_ok(ereformer().arg("info").arg(formats(name)));
        assert!(
            table.contains(info["format"].as_str().unwrap()),
            "{name}: {table}"
        );
    }
}

#[test]
fn infer_with_start_and_end_on_every_format() {
    if !have_fixtures() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path());
    for (name, start, end, want_bins) in RECORDINGS {
        let out = dir.path().join(format!("{}.mcap", name.replace('.', "_")));
        let summary = run_ok(
            ereformer()
                .arg("infer")
                .arg(formats(name))
                .arg("--weights")
                .arg(&w)
                .args(["--resize", "64x96", "--start", start, "--end", end])
                .args(["--json", "-q", "-o"])
                .arg(&out),
        );
        let s: serde_json::Value = serde_json::from_str(&summary).unwrap();
        let bins = s["bins"].as_u64().unwrap();
        // The last bin may end early where the recording does.
        assert!(
            bins == *want_bins || bins + 1 == *want_bins,
            "{name}: {bins} bins, expected {want_bins}: {s}"
        );
        assert!(s["events"].as_u64().unwrap() > 0, "{name}: {s}");
        assert!(out.is_file(), "{name}");
    }
}

/// MVSEC's layout end to end: events from `_data.hdf5`, depth from the `_gt.hdf5` beside it.
/// The simulator's own depth MCAP scores perfectly against the `_gt.hdf5`, and the HDF5 pair
/// trains.
#[test]
fn eval_and_train_on_mvsec_hdf5() {
    if !have_fixtures() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // The pair's maps are the ground truth itself: as a prediction they score perfectly.
    let out = run_ok(
        ereformer()
            .arg("eval")
            .arg("--pred")
            .arg(formats("mvsec_sim_gt.hdf5"))
            .arg("--target")
            .arg(formats("mvsec_sim_data.hdf5"))
            .arg("--json"),
    );
    let itself: serde_json::Value = serde_json::from_str(&out).unwrap();
    // Metric depth passes through the evaluator's float32 log-depth normalisation, which leaves
    // about 1e-5 of Abs.Rel even for identical maps.
    assert!(itself["abs_rel_diff"].as_f64().unwrap() < 1e-4, "{itself}");
    assert_eq!(
        itself["threshold_delta_1.25"].as_f64(),
        Some(1.0),
        "{itself}"
    );
    assert_eq!(itself["frames"], 21, "{itself}");

    // A prediction written by `infer` pairs with the ground truth by stamp.
    let pred = dir.path().join("pred.mcap");
    run_ok(
        ereformer()
            .arg("infer")
            .arg(formats("mvsec_sim_data.hdf5"))
            .arg("--weights")
            .arg(weights(dir.path()))
            .args(["--end", "500ms", "-q", "-o"])
            .arg(&pred),
    );
    let out = run_ok(
        ereformer()
            .arg("eval")
            .arg("--pred")
            .arg(&pred)
            .arg("--target")
            .arg(formats("mvsec_sim_data.hdf5"))
            .args(["--json", "--tolerance-ms", "1"]),
    );
    let m: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(m["abs_rel_diff"].as_f64().unwrap() > 0.0, "{m}");

    // The fixture pair was written from `simulate --seed 5 --resolution 128x96 --duration 1`:
    // that MCAP's depth scores perfectly against the `_gt.hdf5`, and its events give the same
    // depth predictions as the `_data.hdf5`'s.
    let sim = dir.path().join("sim.mcap");
    run_ok(
        ereformer()
            .args([
                "simulate",
                "--seed",
                "5",
                "--resolution",
                "128x96",
                "--duration",
                "1",
                "-o",
            ])
            .arg(&sim),
    );
    let out = run_ok(
        ereformer()
            .arg("eval")
            .arg("--pred")
            .arg(&sim)
            .arg("--target")
            .arg(formats("mvsec_sim_gt.hdf5"))
            .arg("--json"),
    );
    let m: serde_json::Value = serde_json::from_str(&out).unwrap();
    // Every metric as for the ground truth against itself: the same maps at the same stamps.
    assert_eq!(m, itself);
    let from_mcap = dir.path().join("pred_from_mcap");
    let from_hdf5 = dir.path().join("pred_from_hdf5");
    for (input, out) in [
        (&sim, &from_mcap),
        (&formats("mvsec_sim_data.hdf5"), &from_hdf5),
    ] {
        run_ok(
            ereformer()
                .arg("infer")
                .arg(input)
                .arg("--weights")
                .arg(weights(dir.path()))
                .args(["--end", "500ms", "--format", "npy", "-q", "-o"])
                .arg(out),
        );
    }
    let names = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|n| n.to_string_lossy().ends_with(".npy"))
            .collect();
        v.sort();
        v
    };
    let (a, b) = (names(&from_mcap), names(&from_hdf5));
    assert!((9..=10).contains(&a.len()), "{} maps", a.len());
    assert_eq!(a, b);
    for n in &a {
        assert_eq!(
            std::fs::read(from_mcap.join(n)).unwrap(),
            std::fs::read(from_hdf5.join(n)).unwrap(),
            "{n:?}"
        );
    }

    let run = dir.path().join("run");
    run_ok(
        ereformer()
            .arg("train")
            .arg(formats("mvsec_sim_data.hdf5"))
            .args(["--out"])
            .arg(&run)
            .args([
                "--preset",
                "tiny",
                "--embed-dim",
                "8",
                "--num-heads",
                "1,2,2,4",
            ])
            .args([
                "--steps",
                "1",
                "--batch-size",
                "1",
                "--sequence-length",
                "2",
            ])
            .args(["--crop-size", "64x96"]),
    );
    assert!(run.join("log.jsonl").is_file());
}

#[test]
fn help_lists_every_format() {
    for args in [&["--help"][..], &["infer", "--help"], &["info", "--help"]] {
        let out = run_ok(ereformer().args(args));
        for f in [
            "MCAP",
            "rosbag2",
            "ROS 1 bag",
            "EVT 2.0, 2.1, 3.0",
            "DAT",
            "AEDAT 4",
            "DSEC",
            "MVSEC",
        ] {
            assert!(out.contains(f), "{args:?}: {f}");
        }
    }
}

#[test]
fn damaged_and_unknown_files_are_clear_errors() {
    if !have_fixtures() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("notes.txt");
    std::fs::write(&junk, "hello").unwrap();
    let w = weights(dir.path());
    for (path, needle) in [
        (formats("damaged_packet_size.aedat4"), "107451"),
        (junk.clone(), "not a recording"),
    ] {
        let out = ereformer()
            .arg("infer")
            .arg(&path)
            .arg("--weights")
            .arg(&w)
            .args(["-q", "-o"])
            .arg(dir.path().join("x.mcap"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{}", path.display());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{}: {err}", path.display());
        assert!(!err.contains("panicked"), "{err}");
    }
}
