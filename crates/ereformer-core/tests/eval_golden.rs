//! The evaluation against the reference's own numbers: `depth.pred` / `depth.target` of
//! `shared/golden/tiny_events.safetensors` and its `metrics` metadata, computed by running the
//! reference `evaluation.py` (`shared/golden/README-events.md`). Tolerance: 1e-6 relative,
//! absolute floor 1e-7 for the `*_median_diff` keys.

mod common;

use ereformer_core::eval::inputs::{evaluate_npy_folders, read_npy_map};
use ereformer_core::eval::{EvalConfig, EvalError, Evaluator, Metrics, Units};
use ndarray::{Array3, Axis};
use ndarray_npy::WriteNpyExt;
use safetensors::SafeTensors;

struct Golden {
    pred: Array3<f32>,
    target: Array3<f32>,
    metrics: serde_json::Map<String, serde_json::Value>,
}

fn golden() -> Golden {
    let path = common::golden("tiny_events.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let tensor = |name: &str| {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::F32);
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let s = t.shape();
        Array3::from_shape_vec((s[0], s[1], s[2]), v).unwrap()
    };
    let meta = meta.metadata().as_ref().unwrap();
    let metrics: serde_json::Value = serde_json::from_str(&meta["metrics"]).unwrap();
    let depth: serde_json::Value = serde_json::from_str(&meta["depth"]).unwrap();
    assert_eq!(depth["clip_distance"], 80.0);
    assert_eq!(depth["reg_factor"], 3.70378);
    Golden {
        pred: tensor("depth.pred"),
        target: tensor("depth.target"),
        metrics: metrics.as_object().unwrap().clone(),
    }
}

/// Checks all 56 values and returns the worst relative error.
fn check(metrics: &Metrics, reference: &serde_json::Map<String, serde_json::Value>) -> f64 {
    assert_eq!(reference.len(), 56);
    assert_eq!(metrics.entries().len(), 56);
    let mut worst = 0.0f64;
    for (name, value) in reference {
        let want = value.as_f64().unwrap();
        let got = metrics
            .get(name)
            .unwrap_or_else(|| panic!("missing {name}"));
        let floor = if name.ends_with("median_diff") {
            1e-7
        } else {
            0.0
        };
        let err = (got - want).abs();
        let rel = if want == 0.0 { err } else { err / want.abs() };
        if std::env::var_os("EVAL_GOLDEN_VERBOSE").is_some() {
            println!("{name:32} {got:.9} {want:.9} {rel:.2e}");
        }
        assert!(
            err <= (1e-6 * want.abs()).max(floor),
            "{name}: got {got}, reference {want}"
        );
        worst = worst.max(rel);
    }
    worst
}

#[test]
fn golden_metrics_in_memory() {
    let g = golden();
    let mut ev = Evaluator::new(EvalConfig::default());
    for (p, t) in g.pred.outer_iter().zip(g.target.outer_iter()) {
        ev.add_frame(p, t).unwrap();
    }
    let m = ev.finish();
    assert_eq!(m.frames, 3);
    let worst = check(&m, &g.metrics);
    println!("worst relative error against the reference metrics: {worst:.3e}");
    // Names serialise without the leading underscore.
    let json = serde_json::to_value(&m).unwrap();
    assert!(json.get("threshold_delta_1.25^2").is_some());
    assert!(json.get("10_mean_depth_error").is_some());
    assert_eq!(json["frames"], 3);
}

#[test]
fn golden_metrics_from_npy_folders_as_test_py_writes_them() {
    let g = golden();
    let dir = tempfile::tempdir().unwrap();
    let (pd, td) = (dir.path().join("pred_depth"), dir.path().join("gt"));
    std::fs::create_dir_all(&pd).unwrap();
    std::fs::create_dir_all(&td).unwrap();
    for i in 0..3 {
        let name = format!("{i:010}.npy");
        // [1, H, W] float32, as test.py saves; the prediction also as float64 [H, W].
        let t = g
            .target
            .index_axis(Axis(0), i)
            .insert_axis(Axis(0))
            .to_owned();
        t.write_npy(std::fs::File::create(td.join(&name)).unwrap())
            .unwrap();
        let p = g.pred.index_axis(Axis(0), i).mapv(|v| v as f64);
        p.write_npy(std::fs::File::create(pd.join(&name)).unwrap())
            .unwrap();
    }
    std::fs::write(pd.join("timestamps.txt"), "ignored").unwrap();
    let m = evaluate_npy_folders(&pd, &td, EvalConfig::default()).unwrap();
    check(&m, &g.metrics);
    assert_eq!(
        read_npy_map(&td.join("0000000001.npy")).unwrap().dim(),
        (64, 96)
    );
}

#[test]
fn golden_metrics_from_metres() {
    // Metric depth in, through the loader's normalisation: the same mask and (to f32
    // round-trip precision) the same numbers.
    let g = golden();
    let norm = EvalConfig::default().normalization();
    let mut ev = Evaluator::new(EvalConfig {
        units: Units::Metres,
        ..EvalConfig::default()
    });
    for (p, t) in g.pred.outer_iter().zip(g.target.outer_iter()) {
        let (p_m, t_m) = (p.mapv(|v| norm.to_metres(v)), t.mapv(|v| norm.to_metres(v)));
        ev.add_frame(p_m.view(), t_m.view()).unwrap();
    }
    let m = ev.finish();
    for (name, v) in &g.metrics {
        let want = v.as_f64().unwrap();
        let got = m.get(name).unwrap();
        assert!(
            (got - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{name}: {got} vs {want}"
        );
    }
}

#[test]
fn mismatched_folders_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (pd, td) = (dir.path().join("p"), dir.path().join("t"));
    std::fs::create_dir_all(&pd).unwrap();
    std::fs::create_dir_all(&td).unwrap();
    let a = ndarray::Array2::<f32>::from_elem((4, 5), 0.5);
    let b = ndarray::Array2::<f32>::from_elem((5, 4), 0.5);
    a.write_npy(std::fs::File::create(pd.join("a.npy")).unwrap())
        .unwrap();
    b.write_npy(std::fs::File::create(td.join("a.npy")).unwrap())
        .unwrap();
    let err = evaluate_npy_folders(&pd, &td, EvalConfig::default()).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("[4, 5]") || msg.contains("(4, 5)"), "{msg}");
    assert!(msg.contains("(5, 4)") || msg.contains("[5, 4]"), "{msg}");

    // Different names and counts: nothing to pair.
    b.write_npy(std::fs::File::create(td.join("b.npy")).unwrap())
        .unwrap();
    std::fs::remove_file(td.join("a.npy")).unwrap();
    b.write_npy(std::fs::File::create(td.join("c.npy")).unwrap())
        .unwrap();
    let err = evaluate_npy_folders(&pd, &td, EvalConfig::default()).unwrap_err();
    assert!(
        matches!(
            err,
            EvalError::CountMismatch {
                pred_count: 1,
                target_count: 2,
                ..
            }
        ),
        "{err}"
    );

    // Wrong rank.
    ndarray::Array3::<f32>::zeros((2, 4, 5))
        .write_npy(std::fs::File::create(pd.join("a.npy")).unwrap())
        .unwrap();
    let err = read_npy_map(&pd.join("a.npy")).unwrap_err();
    assert!(matches!(err, EvalError::NpyShape { .. }), "{err}");
    // Not npy at all.
    std::fs::write(pd.join("a.npy"), b"garbage").unwrap();
    assert!(matches!(
        read_npy_map(&pd.join("a.npy")),
        Err(EvalError::Npy { .. })
    ));
}
