//! The native CPU path against the burn path: batches, odd sizes, state hand-over between the
//! paths, and flat scratch memory over many steps.

mod common;

use burn::tensor::{Device, Distribution, Tensor};
use common::{golden, max_abs_diff};
use ereformer_core::engine::{BackendPath, Engine, EngineConfig, LoadOptions, SizeChangePolicy};

fn device() -> Device {
    Device::flex()
}

fn engine(path: BackendPath) -> Engine {
    Engine::load(golden("tiny.pth.tar"), &LoadOptions::default(), &device())
        .expect("tiny checkpoint loads")
        .with_settings(EngineConfig {
            on_size_change: SizeChangePolicy::Reset,
            backend_path: path,
        })
}

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec().expect("f32")
}

fn random(shape: [usize; 4], seed: u64) -> Tensor<4> {
    let device = device();
    device.seed(seed);
    Tensor::random(shape, Distribution::Uniform(0.0, 1.0), &device)
}

#[test]
fn flex_device_defaults_to_native() {
    assert!(engine(BackendPath::Auto).uses_native_path());
    assert!(!engine(BackendPath::Burn).uses_native_path());
}

#[test]
fn native_path_releases_the_burn_weights() {
    // Holding the burn network beside the native copy would double the weights' memory.
    let mut native = engine(BackendPath::Auto);
    let params = native.num_params();
    assert!(native.model().is_some());
    native.step(random([1, 3, 16, 16], 0)).unwrap();
    assert!(native.model().is_none(), "burn weights still held");
    assert_eq!(native.num_params(), params);
    native.step(random([1, 3, 16, 16], 1)).unwrap();

    let mut burn = engine(BackendPath::Burn);
    burn.step(random([1, 3, 16, 16], 0)).unwrap();
    assert!(burn.model().is_some());
    assert_eq!(burn.num_params(), params);
}

#[test]
fn odd_sizes_match_the_burn_path() {
    let mut native = engine(BackendPath::Native);
    let mut burn = engine(BackendPath::Burn);
    for (i, (h, w)) in [(260, 346), (40, 72), (16, 16), (1, 1), (7, 9)]
        .into_iter()
        .enumerate()
    {
        for step in 0..2 {
            let x = random([1, 3, h, w], (10 * i + step) as u64);
            let a = values(native.step(x.clone()).unwrap());
            let b = values(burn.step(x).unwrap());
            let diff = max_abs_diff(&a, &b);
            assert!(diff <= 1e-4, "{h}x{w} step {step}: native vs burn {diff:e}");
        }
        // The carried states agree too.
        let (sa, sb) = (native.state(), burn.state());
        for (x, y) in sa
            .states
            .as_ref()
            .unwrap()
            .iter()
            .zip(sb.states.as_ref().unwrap())
        {
            let (x, y): (Vec<f32>, Vec<f32>) = (
                x.to_data().try_to_vec().unwrap(),
                y.to_data().try_to_vec().unwrap(),
            );
            let scale = y.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            assert!(max_abs_diff(&x, &y) <= 5e-5 * scale, "{h}x{w}: state");
        }
    }
}

#[test]
fn batch_of_two_equals_two_singles() {
    let mut batched = engine(BackendPath::Native);
    let mut single_a = engine(BackendPath::Native);
    let mut single_b = engine(BackendPath::Native);
    for step in 0..3 {
        let a = random([1, 3, 48, 80], 100 + step);
        let b = random([1, 3, 48, 80], 200 + step);
        let da = values(single_a.step(a.clone()).unwrap());
        let db = values(single_b.step(b.clone()).unwrap());
        let both = values(batched.step(Tensor::cat(vec![a, b], 0)).unwrap());
        let n = da.len();
        assert!(max_abs_diff(&both[..n], &da) < 1e-6, "step {step}: first");
        assert!(max_abs_diff(&both[n..], &db) < 1e-6, "step {step}: second");
    }
}

#[test]
fn state_moves_between_paths() {
    // Two steps native then one burn equals three burn steps.
    let mut mixed = engine(BackendPath::Native);
    let mut burn = engine(BackendPath::Burn);
    let xs: Vec<_> = (0..3).map(|s| random([1, 3, 64, 96], 300 + s)).collect();
    for x in &xs[..2] {
        mixed.step(x.clone()).unwrap();
        burn.step(x.clone()).unwrap();
    }
    let state = mixed.state().clone();
    let mut via_burn = engine(BackendPath::Burn);
    via_burn.set_state(state, (1, 64, 96)).unwrap();
    let a = values(via_burn.step(xs[2].clone()).unwrap());
    let b = values(burn.step(xs[2].clone()).unwrap());
    assert!(max_abs_diff(&a, &b) < 1e-5);
}

#[test]
fn scratch_memory_stays_flat_over_many_steps() {
    let mut native = engine(BackendPath::Native);
    let x = random([1, 3, 48, 80], 7);
    native.step(x.clone()).unwrap();
    let after_first = native.native_stats().workspace_elements;
    assert!(after_first > 0);
    for _ in 0..50 {
        native.step(x.clone()).unwrap();
        assert_eq!(native.native_stats().workspace_elements, after_first);
    }
}
