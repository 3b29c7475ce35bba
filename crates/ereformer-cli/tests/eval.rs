//! `ereformer eval` end to end: the golden `tiny_events` prediction and target written as
//! `test.py` writes them, scored by the binary, against the reference's metrics.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::Command;

use ndarray::{Array3, Axis};
use ndarray_npy::WriteNpyExt;
use safetensors::SafeTensors;

use common::{shared_dir, TrainingMcap};

fn golden() -> (Array3<f32>, Array3<f32>, serde_json::Value) {
    let path = shared_dir().join("golden/tiny_events.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let tensor = |name: &str| {
        let t = st.tensor(name).unwrap();
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let s = t.shape();
        Array3::from_shape_vec((s[0], s[1], s[2]), v).unwrap()
    };
    let metrics = serde_json::from_str(&meta.metadata().as_ref().unwrap()["metrics"]).unwrap();
    (tensor("depth.pred"), tensor("depth.target"), metrics)
}

fn write_folder(dir: &Path, maps: &Array3<f32>) {
    std::fs::create_dir_all(dir).unwrap();
    for (i, m) in maps.outer_iter().enumerate() {
        let file = std::fs::File::create(dir.join(format!("{i:010}.npy"))).unwrap();
        m.insert_axis(Axis(0)).to_owned().write_npy(file).unwrap();
    }
}

fn ereformer(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn golden_metrics_through_the_cli() {
    let (pred, target, reference) = golden();
    let dir = tempfile::tempdir().unwrap();
    let (pd, td) = (dir.path().join("pred_depth"), dir.path().join("gt"));
    write_folder(&pd, &pred);
    write_folder(&td, &target);
    let (p, t) = (pd.to_str().unwrap(), td.to_str().unwrap());

    let out = ereformer(&["eval", "--pred", p, "--target", t, "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["frames"], 3);
    let got = got.as_object().unwrap();
    assert_eq!(got.len(), 57);
    for (name, want) in reference.as_object().unwrap() {
        let key = name.strip_prefix('_').unwrap();
        let (g, w) = (got[key].as_f64().unwrap(), want.as_f64().unwrap());
        let floor = if key.ends_with("median_diff") {
            1e-7
        } else {
            0.0
        };
        assert!(
            (g - w).abs() <= (1e-6 * w.abs()).max(floor),
            "{key}: {g} vs {w}"
        );
    }

    let table = ereformer(&["eval", "--pred", p, "--target", t]);
    assert!(table.status.success());
    let text = String::from_utf8(table.stdout).unwrap();
    assert!(
        text.contains("abs_rel_diff") && text.contains("< 10 m"),
        "{text}"
    );
}

#[test]
fn bad_inputs_fail_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let (pd, td) = (dir.path().join("p"), dir.path().join("t"));
    write_folder(&pd, &Array3::from_elem((2, 4, 5), 0.5));
    write_folder(&td, &Array3::from_elem((2, 5, 4), 0.5));
    let (p, t) = (pd.to_str().unwrap(), td.to_str().unwrap());
    let out = ereformer(&["eval", "--pred", p, "--target", t]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("0000000000.npy") && err.contains("shape"),
        "{err}"
    );

    let missing = dir.path().join("missing");
    let out = ereformer(&["eval", "--pred", p, "--target", missing.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing"));
}

#[test]
fn constant_baseline_from_training_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = (dir.path().join("train.mcap"), dir.path().join("val.mcap"));
    let recording = |frames| TrainingMcap {
        frames,
        height: 4,
        width: 6,
        t0_ns: 1_600_000_000_000_000_000,
        period_ns: 50_000_000,
    };
    recording(3).write(&train);
    recording(2).write(&val);
    let out = ereformer(&[
        "eval",
        "--pred",
        val.to_str().unwrap(),
        "--target",
        val.to_str().unwrap(),
        "--baseline-from",
        train.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Training depth is 2 + x + k m (x < 6, k < 3) but for one NaN pixel per map.
    let norm = ereformer_core::depth::DepthNormalization::default();
    let values: Vec<f64> = (0..3)
        .flat_map(|k| recording(3).depth(k).into_iter().filter(|d| !d.is_nan()))
        .map(|d| norm.to_normalized(d) as f64)
        .collect();
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let baseline = &json["baseline"];
    let c = baseline["constant_normalized"].as_f64().unwrap();
    assert!((c - mean).abs() < 1e-6, "{c} vs {mean}");
    assert_eq!(baseline["metrics"]["frames"], 2);
    let constant_abs_rel = baseline["metrics"]["abs_rel_diff"].as_f64().unwrap();
    assert!(constant_abs_rel > 0.05, "{constant_abs_rel}");
    assert!(json["abs_rel_diff"].as_f64().unwrap() < 1e-4);

    // The table says how far below the constant the prediction is; out of range is refused.
    let with_baseline = |c: &str| {
        let (v, b) = (val.to_str().unwrap(), "--baseline");
        ereformer(&["eval", "--pred", v, "--target", v, b, c])
    };
    let text = with_baseline("0.5");
    assert!(text.status.success());
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("constant baseline: 0.500000"), "{text}");
    assert!(
        text.contains("against the constant: abs_rel_diff"),
        "{text}"
    );
    let bad = with_baseline("3");
    assert!(!bad.status.success());
}
