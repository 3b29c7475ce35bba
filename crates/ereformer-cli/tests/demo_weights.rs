//! The demo weights the README runs (`weights/ereformer-demo-sim.safetensors`) load, run, and
//! still see depth: on a simulated sequence they were not trained on, they beat the training
//! set's mean log depth as a constant prediction. Catches a broken file, a loader or fp16
//! regression, or a network change that the weights no longer fit.

use std::path::{Path, PathBuf};
use std::process::Command;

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

fn demo_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/ereformer-demo-sim.safetensors")
}

/// The training set's mean normalised log depth (weights/README.md).
const TRAINING_MEAN: &str = "0.470164";
/// The bar, 30 % below the constant's Abs.Rel (measured on this clip: about 59 %).
const ABS_REL_FRACTION: f64 = 0.7;
/// δ<1.25 above the constant's by this much (measured: 0.49 against 0.14).
const DELTA_MARGIN: f64 = 0.15;

#[test]
fn demo_weights_beat_the_constant_on_a_held_out_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("heldout.mcap");
    // Seed 1000 is the held-out sequence of weights/README.md; its first 4 s here.
    run_ok(
        ereformer()
            .args(["simulate", "--seed", "1000", "--resolution", "128x96"])
            .args(["--duration", "4", "-q", "-o"])
            .arg(&seq),
    );
    let depth = dir.path().join("depth.mcap");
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
            .args(["--baseline", TRAINING_MEAN, "--json"]),
    );
    let m: serde_json::Value = serde_json::from_str(&json).unwrap();
    let get = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let base = &m["baseline"]["metrics"];
    let (abs_rel, base_abs_rel) = (get(&m, "abs_rel_diff"), get(base, "abs_rel_diff"));
    let (delta, base_delta) = (
        get(&m, "threshold_delta_1.25"),
        get(base, "threshold_delta_1.25"),
    );
    assert!(m["frames"].as_u64().unwrap() >= 70, "{m}");
    assert!(
        abs_rel < ABS_REL_FRACTION * base_abs_rel,
        "abs_rel {abs_rel} against the constant's {base_abs_rel}"
    );
    assert!(
        delta > base_delta + DELTA_MARGIN,
        "δ<1.25 {delta} against the constant's {base_delta}"
    );
}
