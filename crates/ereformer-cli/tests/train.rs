//! `ereformer train` end to end: two steps on a small labelled recording, a checkpoint that
//! `infer` can load, a log line per step, and a resume that refuses a finished run's settings.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::process::Command;

use common::TrainingMcap;

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

#[test]
fn two_steps_write_a_loadable_checkpoint_and_a_log() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("seq.mcap");
    TrainingMcap {
        frames: 5,
        height: 32,
        width: 48,
        t0_ns: 1_600_000_000_000_000_000,
        period_ns: 50_000_000,
    }
    .write(&data);
    let out = dir.path().join("run");
    let status = ereformer()
        .args([
            "train",
            data.to_str().unwrap(),
            "--val",
            data.to_str().unwrap(),
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--preset",
            "tiny",
            "--steps",
            "2",
        ])
        .args([
            "--batch-size",
            "1",
            "--sequence-length",
            "2",
            "--crop-size",
            "32x48",
        ])
        .args([
            "--scales",
            "1",
            "--lr",
            "1e-3",
            "--val-every",
            "2",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let ckpt = out.join("step-000002.safetensors");
    assert!(ckpt.exists() && out.join("step-000002.optim.bpk").exists());
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps = lines.iter().filter(|l| l["event"] == "step").count();
    assert_eq!(steps, 2);
    assert!(lines.iter().any(|l| l["event"] == "validation"
        && l["metrics"]["abs_rel_diff"]
            .as_f64()
            .is_some_and(f64::is_finite)));
    // The checkpoint is an ordinary weights file.
    let depth = dir.path().join("depth");
    let status = ereformer()
        .args([
            "infer",
            data.to_str().unwrap(),
            "--weights",
            ckpt.to_str().unwrap(),
        ])
        .args(["-o", depth.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    // A second run into the same folder is refused without --resume or --force.
    let again = ereformer()
        .args([
            "train",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "2",
        ])
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
}
