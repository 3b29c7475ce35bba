//! `ereformer predict`, `convert` and `init` end to end through the binary.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::process::Command;

use common::{golden, max_abs_diff, read_safetensors};
use ereformer_core::depth::{CLIP_DISTANCE_M, REG_FACTOR};
use ndarray::{Array4, Array5, ArrayD, Axis};
use ndarray_npy::{read_npy, write_npy};

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

fn golden_inputs() -> (Array4<f32>, Array4<f32>) {
    let g = read_safetensors(&golden("tiny.golden.safetensors"));
    let stack = |what: &str, c: usize| {
        let mut v = Vec::new();
        for t in 0..3 {
            v.extend_from_slice(&g[&format!("step{t}.{what}")].values);
        }
        Array4::from_shape_vec((3, c, 48, 80), v).unwrap()
    };
    (stack("input", 3), stack("depth", 1))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run ereformer");
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run ereformer");
    assert!(!out.status.success(), "unexpectedly succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn predict_reproduces_golden_depth_with_state_carried() {
    let dir = tempfile::tempdir().unwrap();
    let (inputs, depth) = golden_inputs();
    let input = dir.path().join("events.npy");
    write_npy(&input, &inputs).unwrap();
    let output = dir.path().join("depth.npy");
    run_ok(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&output),
    );
    let ours: ArrayD<f32> = read_npy(&output).unwrap();
    assert_eq!(ours.shape(), &[3, 1, 48, 80]);
    let diff = max_abs_diff(ours.as_slice().unwrap(), depth.as_slice().unwrap());
    assert!(diff <= 1e-5, "max diff {diff}");

    // An existing output is kept unless --force.
    let err = run_err(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&output),
    );
    assert!(err.contains("exists"), "{err}");

    // Metres: D_max · exp(α (y − 1)).
    let metres = dir.path().join("metres.npy");
    run_ok(
        ereformer()
            .args(["predict", "--units", "metres", "--weights"])
            .arg(golden("tiny.safetensors"))
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&metres),
    );
    let m: ArrayD<f32> = read_npy(&metres).unwrap();
    for (y, d) in depth.iter().zip(m.iter()) {
        let expected = CLIP_DISTANCE_M * (REG_FACTOR * (y - 1.0)).exp();
        assert!((d - expected).abs() <= 1e-3 * expected, "{d} vs {expected}");
    }
}

#[test]
fn predict_batched_stack_keeps_one_state_per_element() {
    let dir = tempfile::tempdir().unwrap();
    let (inputs, depth) = golden_inputs();
    // Element 0 is the golden sequence, element 1 the same frames reversed in time.
    let mut batched = Array5::<f32>::zeros((3, 2, 3, 48, 80));
    for t in 0..3 {
        batched
            .index_axis_mut(Axis(0), t)
            .index_axis_mut(Axis(0), 0)
            .assign(&inputs.index_axis(Axis(0), t));
        batched
            .index_axis_mut(Axis(0), t)
            .index_axis_mut(Axis(0), 1)
            .assign(&inputs.index_axis(Axis(0), 2 - t));
    }
    let input = dir.path().join("batched.npy");
    write_npy(&input, &batched).unwrap();
    let output = dir.path().join("depth.npy");
    run_ok(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&output),
    );
    let ours: ArrayD<f32> = read_npy(&output).unwrap();
    assert_eq!(ours.shape(), &[3, 2, 1, 48, 80]);
    let first = ours.index_axis(Axis(1), 0).to_owned();
    assert!(max_abs_diff(first.as_slice().unwrap(), depth.as_slice().unwrap()) <= 1e-5);
    // Element 1 at its first step sees frame 2 with a fresh state: not golden step 2 (which had state).
    let second_t0 = ours
        .index_axis(Axis(0), 0)
        .index_axis(Axis(0), 1)
        .to_owned();
    let golden_t2 = depth.index_axis(Axis(0), 2).to_owned();
    assert!(max_abs_diff(second_t0.as_slice().unwrap(), golden_t2.as_slice().unwrap()) > 1e-4);
}

#[test]
fn predict_rejects_wrong_shapes_and_channels() {
    let dir = tempfile::tempdir().unwrap();
    let bad_rank = dir.path().join("rank3.npy");
    write_npy(&bad_rank, &ndarray::Array3::<f32>::zeros((3, 48, 80))).unwrap();
    let err = run_err(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&bad_rank)
            .arg("--output")
            .arg(dir.path().join("o.npy")),
    );
    assert!(
        err.contains("[3, 48, 80]") && err.contains("dimensions"),
        "{err}"
    );

    let five = dir.path().join("five.npy");
    write_npy(&five, &Array4::<f32>::zeros((2, 5, 48, 80))).unwrap();
    let err = run_err(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&five)
            .arg("--output")
            .arg(dir.path().join("o.npy")),
    );
    assert!(
        err.contains("5 channels") && err.contains("takes 3"),
        "{err}"
    );

    let f64_input = dir.path().join("f64.npy");
    write_npy(&f64_input, &Array4::<f64>::zeros((1, 3, 48, 80))).unwrap();
    let err = run_err(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&f64_input)
            .arg("--output")
            .arg(dir.path().join("o.npy")),
    );
    assert!(err.contains("float32"), "{err}");
    assert!(
        !dir.path().join("o.npy").exists(),
        "no output after an error"
    );
}

#[test]
fn convert_then_predict_gives_identical_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (inputs, _) = golden_inputs();
    let input = dir.path().join("events.npy");
    write_npy(&input, &inputs).unwrap();
    let converted = dir.path().join("tiny.safetensors");
    run_ok(
        ereformer()
            .arg("convert")
            .arg(golden("tiny.pth.tar"))
            .arg(&converted),
    );
    let err = run_err(
        ereformer()
            .arg("convert")
            .arg(golden("tiny.pth.tar"))
            .arg(&converted),
    );
    assert!(err.contains("exists"), "{err}");
    let (a, b) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    run_ok(
        ereformer()
            .args(["predict", "--weights"])
            .arg(golden("tiny.pth.tar"))
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&a),
    );
    run_ok(
        ereformer()
            .args(["predict", "--weights"])
            .arg(&converted)
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&b),
    );
    assert_eq!(std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
}

#[test]
fn init_writes_loadable_untrained_weights() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("tiny5.safetensors");
    run_ok(
        ereformer()
            .args([
                "init",
                "--preset",
                "tiny",
                "--in-chans",
                "5",
                "--seed",
                "3",
                "-o",
            ])
            .arg(&weights),
    );
    let input = dir.path().join("voxels.npy");
    write_npy(&input, &Array4::<f32>::from_elem((2, 5, 40, 72), 0.25)).unwrap();
    let output = dir.path().join("depth.npy");
    run_ok(
        ereformer()
            .args(["predict", "--weights"])
            .arg(&weights)
            .arg("--input")
            .arg(&input)
            .arg("--output")
            .arg(&output),
    );
    let ours: ArrayD<f32> = read_npy(&output).unwrap();
    assert_eq!(ours.shape(), &[2, 1, 40, 72]);
    assert!(ours.iter().all(|v| *v > 0.0 && *v < 1.0));
}
