//! Parity with the reference PyTorch implementation: every intermediate and the output of the
//! tiny golden model, at both golden sizes, loaded from both checkpoint formats
//! (`shared/golden/README.md`, *Tolerances*).

mod common;

use std::collections::BTreeSet;

use burn::tensor::{Device, Tensor, TensorData};
use common::{golden, max_abs, max_abs_diff, read_safetensors, GoldenTensor};
use ereformer_core::engine::{BackendPath, Engine, EngineConfig, LoadOptions};
use ereformer_core::model::Trace;

fn device() -> Device {
    Device::flex()
}

fn input_tensor(t: &GoldenTensor, device: &Device) -> Tensor<4> {
    let s = &t.shape;
    Tensor::from_data(
        TensorData::new(t.values.clone(), [s[0], s[1], s[2], s[3]]),
        device,
    )
}

/// Runs the engine over the golden run's steps and checks every golden tensor it recorded.
/// Every golden tensor must be recorded by both paths (the native path records the same names).
fn check_run(checkpoint: &str, golden_file: &str, steps: usize, path: BackendPath) {
    check_run_on(checkpoint, golden_file, steps, path, &device());
}

fn check_run_on(
    checkpoint: &str,
    golden_file: &str,
    steps: usize,
    path: BackendPath,
    device: &Device,
) {
    let mut engine = Engine::load(golden(checkpoint), &LoadOptions::default(), device)
        .expect("load")
        .with_settings(EngineConfig {
            backend_path: path,
            ..EngineConfig::default()
        });
    assert_eq!(engine.uses_native_path(), path == BackendPath::Native);
    let golden = read_safetensors(&golden(golden_file));
    let mut checked = BTreeSet::new();
    let mut worst = (0.0f32, String::new());
    // Every mismatch is listed, not just the first by name, so a divergence can be traced to
    // the first layer (in network order) where it starts.
    let mut failures = Vec::new();
    for step in 0..steps {
        let input = &golden[&format!("step{step}.input")];
        let mut trace = Trace::default();
        engine
            .step_traced(input_tensor(input, device), &mut trace)
            .expect("step");
        for (name, data) in &trace.tensors {
            let key = if name.starts_with("pos_embed") {
                name.clone()
            } else {
                format!("step{step}.{name}")
            };
            let Some(expected) = golden.get(&key) else {
                continue;
            };
            let ours: Vec<f32> = data.try_to_vec().expect("f32 data");
            assert_eq!(data.shape().to_vec(), expected.shape, "{key}: shape");
            let diff = max_abs_diff(&ours, &expected.values);
            let bound = if name == "depth" {
                1e-5
            } else {
                5e-5 * max_abs(&expected.values).max(1.0)
            };
            if diff > bound {
                failures.push(format!("{key}: max |rust − golden| = {diff:e} > {bound:e}"));
            }
            let rel = diff / max_abs(&expected.values).max(1.0);
            if rel > worst.0 {
                worst = (rel, key.clone());
            }
            checked.insert(key);
        }
    }
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
    let all: BTreeSet<String> = golden.keys().cloned().collect();
    let missed: Vec<_> = all.difference(&checked).collect();
    assert!(
        missed.is_empty(),
        "golden tensors never compared: {missed:?}"
    );
    eprintln!(
        "{golden_file} via {checkpoint} ({path:?}): {} tensors, worst relative {:e} ({})",
        checked.len(),
        worst.0,
        worst.1
    );
}

macro_rules! parity_tests {
    ($($name:ident: $ckpt:expr, $file:expr, $steps:expr;)*) => {
        mod burn_path {
            use super::*;
            $(#[test] fn $name() { check_run($ckpt, $file, $steps, BackendPath::Burn) })*
        }
        mod native_path {
            use super::*;
            $(#[test] fn $name() { check_run($ckpt, $file, $steps, BackendPath::Native) })*
        }
    };
}

parity_tests! {
    pth_checkpoint_matches_golden_48x80: "tiny.pth.tar", "tiny.golden.safetensors", 3;
    safetensors_checkpoint_matches_golden_48x80: "tiny.safetensors", "tiny.golden.safetensors", 3;
    pth_checkpoint_matches_golden_64x96: "tiny.pth.tar", "tiny.golden64x96.safetensors", 2;
    safetensors_checkpoint_matches_golden_64x96: "tiny.safetensors", "tiny.golden64x96.safetensors", 2;
}

/// The same parity on burn's wgpu backend (in CI on Mesa's lavapipe CPU Vulkan driver).
#[cfg(feature = "wgpu")]
mod wgpu {
    use super::*;

    fn device() -> Device {
        Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
    }

    #[test]
    fn wgpu_matches_golden_48x80() {
        check_run_on(
            "tiny.pth.tar",
            "tiny.golden.safetensors",
            3,
            BackendPath::Burn,
            &device(),
        );
    }

    #[test]
    fn wgpu_matches_golden_64x96() {
        check_run_on(
            "tiny.safetensors",
            "tiny.golden64x96.safetensors",
            2,
            BackendPath::Burn,
            &device(),
        );
    }
}
