//! `ereformer train` end to end: two steps on a small labelled recording, a checkpoint that
//! `infer` can load, a log line per step, and a resume that refuses a finished run's settings.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::process::Command;

use common::TrainingMcap;

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

/// The model configuration a safetensors file carries in its metadata.
fn model_config(path: &std::path::Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let config: serde_json::Value =
        serde_json::from_str(header["__metadata__"]["config"].as_str().unwrap()).unwrap();
    config["model"].clone()
}

/// `frames` depth maps of 32x48 at 20 Hz with events between them, as `dir/seq.mcap`.
fn small_recording(dir: &std::path::Path, frames: usize) -> std::path::PathBuf {
    let data = dir.join("seq.mcap");
    TrainingMcap::small(frames).write(&data);
    data
}

#[test]
fn shape_options_are_checked_and_only_shape_fresh_weights() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    let bad = ereformer()
        .args([
            "init",
            "--preset",
            "tiny",
            "--embed-dim",
            "8",
            "--num-heads",
            "3,2,2,4",
        ])
        .args(["-o", weights.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(
        msg.contains("not divisible") && msg.contains("stage 0"),
        "{msg}"
    );
    let three = ereformer()
        .args(["init", "--preset", "tiny", "--depths", "2,2,2"])
        .args(["-o", weights.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!three.status.success());
    assert!(String::from_utf8_lossy(&three.stderr).contains("four"));
    assert!(!weights.exists(), "nothing written on a bad shape");

    let ok = ereformer()
        .args([
            "init",
            "--preset",
            "tiny",
            "--embed-dim",
            "8",
            "--depths",
            "1,1,2,1",
        ])
        .args(["--num-heads", "1,2,2,4", "-o", weights.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let model = model_config(&weights);
    assert_eq!(model["embed_dim"], 8, "{model}");
    assert_eq!(model["depth"], serde_json::json!([1, 1, 2, 1]), "{model}");

    // Weights from a file already have a shape.
    let data = small_recording(dir.path(), 3);
    let clash = ereformer()
        .args([
            "train",
            data.to_str().unwrap(),
            "--weights",
            weights.to_str().unwrap(),
        ])
        .args([
            "--embed-dim",
            "16",
            "-o",
            dir.path().join("run").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!clash.status.success());
    assert!(String::from_utf8_lossy(&clash.stderr).contains("already have a shape"));
}

#[test]
fn two_steps_write_a_loadable_checkpoint_and_a_log() {
    let dir = tempfile::tempdir().unwrap();
    let data = small_recording(dir.path(), 5);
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
            // A shape of its own: 8 wide, heads 1,2,2,4.
            "--embed-dim",
            "8",
            "--num-heads",
            "1,2,2,4",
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
            "--si-lambda",
            "0.5",
            "--loss-window",
            "16x24",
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
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("step-000002.train.json")).unwrap())
            .unwrap();
    assert_eq!(state["si_lambda"], 0.5, "{state}");
    assert_eq!(state["loss_window"], serde_json::json!([16, 24]), "{state}");
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps = lines.iter().filter(|l| l["event"] == "step").count();
    assert_eq!(steps, 2);
    let validation = lines
        .iter()
        .find(|l| l["event"] == "validation")
        .expect("a validation line");
    assert!(validation["metrics"]["abs_rel_diff"]
        .as_f64()
        .is_some_and(f64::is_finite));
    // Beside it, the training set's mean log depth as a constant prediction.
    let baseline = &validation["metrics"]["baseline"];
    assert!(
        baseline["metrics"]["abs_rel_diff"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "{validation}"
    );
    let c = baseline["constant_normalized"].as_f64().unwrap();
    assert!(c > 0.0 && c < 1.0, "{c}");
    // The checkpoint has the asked-for shape.
    let model = model_config(&ckpt);
    assert_eq!(model["embed_dim"], 8, "{model}");
    assert_eq!(
        model["num_heads"],
        serde_json::json!([1, 2, 2, 4]),
        "{model}"
    );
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

#[test]
fn a_scale_invariant_lambda_outside_0_to_1_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = small_recording(dir.path(), 5);
    let out = dir.path().join("run");
    let run = ereformer()
        .args([
            "train",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args([
            "--batch-size",
            "1",
            "--sequence-length",
            "2",
            "--crop-size",
            "32x48",
        ])
        .args(["--si-lambda", "1.5", "--quiet"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("λ must be in [0, 1], not 1.5"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!out.join("step-000001.safetensors").exists());
}

#[test]
fn whole_frames_train_recordings_of_two_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let mut inputs = Vec::new();
    for (name, height, width) in [("small.mcap", 32, 48), ("large.mcap", 40, 64)] {
        let path = dir.path().join(name);
        TrainingMcap {
            frames: 3,
            height,
            width,
            t0_ns: 1_600_000_000_000_000_000,
            period_ns: 50_000_000,
        }
        .write(&path);
        inputs.push(path);
    }
    let train = |out: &str, extra: &[&str]| {
        ereformer()
            .arg("train")
            .args(&inputs)
            .arg("--val")
            .args(&inputs)
            .args(["--out", dir.path().join(out).to_str().unwrap()])
            .args(["--embed-dim", "8", "--num-heads", "1,2,2,4"])
            .args(["--sequence-length", "2", "--crop-size", "whole", "--quiet"])
            .args(extra)
            .output()
            .unwrap()
    };
    // One sequence of each size: no batch of two sequences of one size.
    let two = train("two", &["--batch-size", "2", "--steps", "1"]);
    assert!(!two.status.success());
    let msg = String::from_utf8_lossy(&two.stderr);
    assert!(msg.contains("of one size"), "{msg}");
    // Whole frames are cropped back to their size: scales below 1 cannot be.
    let shrink = train("shrink", &["--batch-size", "1", "--scales", "0.9,1"]);
    assert!(!shrink.status.success());
    assert!(String::from_utf8_lossy(&shrink.stderr).contains("scales must be ≥ 1"));

    let ok = train(
        "run",
        &[
            "--batch-size",
            "1",
            "--steps",
            "2",
            "--scales",
            "1,1.2",
            "--val-every",
            "2",
        ],
    );
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let log = std::fs::read_to_string(dir.path().join("run/log.jsonl")).unwrap();
    let validation: serde_json::Value = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|l| l["event"] == "validation")
        .expect("a validation line");
    // Both recordings whole: 2 items each.
    assert_eq!(validation["metrics"]["frames"], 4, "{validation}");
}
