//! The stateful engine around the network: reset, batches, sizes, and errors that name what
//! is wrong.

mod common;

use burn::tensor::{Device, Tensor, TensorData};
use common::{golden, max_abs_diff, read_safetensors};
use ereformer_core::engine::{
    tensor_to_array4, BackendPath, Engine, EngineConfig, EngineError, LoadOptions, SizeChangePolicy,
};
use ereformer_core::model::{Ereformer, Preset};
use ereformer_core::weights::{save_safetensors, Checkpoint, StorageDtype, WeightsError};

fn device() -> Device {
    Device::flex()
}

fn tiny_engine() -> Engine {
    Engine::load(golden("tiny.pth.tar"), &LoadOptions::default(), &device())
        .expect("tiny checkpoint loads")
}

fn golden_input(name: &str) -> Tensor<4> {
    let g = read_safetensors(&golden("tiny.golden.safetensors"));
    let t = &g[name];
    Tensor::from_data(TensorData::new(t.values.clone(), [1, 3, 48, 80]), &device())
}

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec().expect("f32")
}

#[test]
fn reset_then_rerun_reproduces_step_zero() {
    let mut engine = tiny_engine();
    let first = values(engine.step(golden_input("step0.input")).unwrap());
    let second = values(engine.step(golden_input("step1.input")).unwrap());
    engine.reset();
    let again = values(engine.step(golden_input("step0.input")).unwrap());
    assert_eq!(
        first, again,
        "after reset the state starts from zeros again"
    );
    // And the carried state matters: step 1 on a fresh engine differs from step 1 after step 0.
    let mut fresh = tiny_engine();
    let cold = values(fresh.step(golden_input("step1.input")).unwrap());
    assert!(
        max_abs_diff(&second, &cold) > 1e-4,
        "state carried across steps changes the output"
    );
}

#[test]
fn batch_elements_keep_their_own_states() {
    let (a0, a1) = (golden_input("step0.input"), golden_input("step1.input"));
    let (b0, b1) = (golden_input("step2.input"), golden_input("step0.input"));
    let mut single_a = tiny_engine();
    let mut single_b = tiny_engine();
    let mut batched = tiny_engine();
    for (a, b) in [(a0, b0), (a1, b1)] {
        let da = values(single_a.step(a.clone()).unwrap());
        let db = values(single_b.step(b.clone()).unwrap());
        let both = values(batched.step(Tensor::cat(vec![a, b], 0)).unwrap());
        let n = da.len();
        assert!(max_abs_diff(&both[..n], &da) < 1e-5);
        assert!(max_abs_diff(&both[n..], &db) < 1e-5);
    }
}

fn engine_on(path: BackendPath) -> Engine {
    tiny_engine().with_settings(EngineConfig {
        backend_path: path,
        ..EngineConfig::default()
    })
}

#[test]
fn resetting_one_element_leaves_the_others_states_untouched() {
    let inputs: Vec<Tensor<4>> = (0..3)
        .map(|k| golden_input(&format!("step{k}.input")))
        .collect();
    for path in [BackendPath::Native, BackendPath::Burn] {
        let mut batched = engine_on(path);
        let mut single_a = engine_on(path);
        let mut single_b = engine_on(path);
        // Two steps of (a, b) batched; then element 0 starts again while element 1 goes on.
        for k in 0..2 {
            let (a, b) = (inputs[k].clone(), inputs[2 - k].clone());
            single_a.step(a.clone()).unwrap();
            single_b.step(b.clone()).unwrap();
            batched.step(Tensor::cat(vec![a, b], 0)).unwrap();
        }
        batched.reset_element(0).unwrap();
        single_a.reset();
        let (a, b) = (inputs[1].clone(), inputs[0].clone());
        let da = values(single_a.step(a.clone()).unwrap());
        let db = values(single_b.step(b.clone()).unwrap());
        let both = values(batched.step(Tensor::cat(vec![a.clone(), b], 0)).unwrap());
        let n = da.len();
        assert!(
            max_abs_diff(&both[..n], &da) < 1e-5,
            "{path:?}: reset element"
        );
        assert!(
            max_abs_diff(&both[n..], &db) < 1e-5,
            "{path:?}: untouched element"
        );
        // The reset element now equals a fresh engine's first step on the same input.
        let fresh = values(engine_on(path).step(a).unwrap());
        assert!(
            max_abs_diff(&both[..n], &fresh) < 1e-5,
            "{path:?}: fresh state"
        );
        assert!(batched.reset_element(2).is_err(), "out of the batch");
    }
}

#[test]
fn retained_elements_go_on_with_their_own_states() {
    let inputs: Vec<Tensor<4>> = (0..3)
        .map(|k| golden_input(&format!("step{k}.input")))
        .collect();
    for path in [BackendPath::Native, BackendPath::Burn] {
        let mut batched = engine_on(path);
        let mut singles: Vec<Engine> = (0..3).map(|_| engine_on(path)).collect();
        let element = |e: usize, k: usize| inputs[(e + k) % 3].clone();
        for k in 0..2 {
            for (e, single) in singles.iter_mut().enumerate() {
                single.step(element(e, k)).unwrap();
            }
            let all = Tensor::cat((0..3).map(|e| element(e, k)).collect(), 0);
            batched.step(all).unwrap();
        }
        // Element 1 ends; 2 and 0 go on, in that order.
        batched.retain_elements(&[2, 0]).unwrap();
        assert_eq!(batched.state_size(), Some((2, 48, 80)));
        let both = values(
            batched
                .step(Tensor::cat(vec![element(2, 2), element(0, 2)], 0))
                .unwrap(),
        );
        let d2 = values(singles[2].step(element(2, 2)).unwrap());
        let d0 = values(singles[0].step(element(0, 2)).unwrap());
        let n = d0.len();
        assert!(max_abs_diff(&both[..n], &d2) < 1e-5, "{path:?}: element 2");
        assert!(max_abs_diff(&both[n..], &d0) < 1e-5, "{path:?}: element 0");
        assert!(batched.retain_elements(&[5]).is_err());
        batched.retain_elements(&[]).unwrap();
        assert_eq!(batched.state_size(), None, "keeping none is a reset");
    }
}

#[test]
fn any_input_size_runs() {
    let mut engine = tiny_engine().with_settings(EngineConfig {
        on_size_change: SizeChangePolicy::Reset,
        ..EngineConfig::default()
    });
    for (h, w) in [(260, 346), (40, 72), (16, 16), (1, 1), (7, 9)] {
        let x = Tensor::<4>::ones([1, 3, h, w], &device()).mul_scalar(0.5);
        let depth = tensor_to_array4(engine.step(x).unwrap()).unwrap();
        assert_eq!(depth.shape(), &[1, 1, h, w]);
        assert!(
            depth.iter().all(|v| v.is_finite() && *v > 0.0 && *v < 1.0),
            "{h}x{w}: depth in (0,1)"
        );
    }
}

#[test]
fn size_change_with_state_is_a_clear_error_by_default() {
    let mut engine = tiny_engine();
    engine
        .step(Tensor::zeros([1, 3, 48, 80], &device()))
        .unwrap();
    let err = engine
        .step(Tensor::zeros([1, 3, 64, 96], &device()))
        .unwrap_err();
    assert!(matches!(err, EngineError::SizeChanged { .. }), "{err}");
    assert!(
        err.to_string().contains("48, 80") && err.to_string().contains("64, 96"),
        "{err}"
    );
    engine.reset();
    engine
        .step(Tensor::zeros([1, 3, 64, 96], &device()))
        .unwrap();
}

#[test]
fn wrong_channel_count_is_an_error() {
    let mut engine = tiny_engine();
    let err = engine
        .step(Tensor::zeros([1, 5, 48, 80], &device()))
        .unwrap_err();
    assert!(
        err.to_string().contains("5 channels") && err.to_string().contains("takes 3"),
        "{err}"
    );
}

#[test]
fn not_a_checkpoint_is_an_error() {
    let dir = std::env::temp_dir().join(format!("ereformer-engine-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("garbage.pth.tar");
    std::fs::write(&path, b"this is not a checkpoint at all").unwrap();
    let err = Checkpoint::open(&path).unwrap_err();
    assert!(matches!(err, WeightsError::NotACheckpoint { .. }), "{err}");
    assert!(err.to_string().contains("garbage.pth.tar"));
    // A fixture MCAP is a real file of another kind.
    let err = Checkpoint::open(common::fixture("variant_unchunked.mcap")).unwrap_err();
    assert!(matches!(err, WeightsError::NotACheckpoint { .. }), "{err}");
}

fn tampered(edit: impl FnOnce(&mut Checkpoint)) -> WeightsError {
    let mut checkpoint = Checkpoint::open(golden("tiny.safetensors")).unwrap();
    edit(&mut checkpoint);
    match Engine::from_checkpoint(&checkpoint, &LoadOptions::default(), &device()) {
        Ok(_) => panic!("a tampered checkpoint loaded"),
        Err(EngineError::Weights(e)) => e,
        Err(e) => panic!("unexpected error kind: {e}"),
    }
}

#[test]
fn missing_unexpected_and_misshaped_keys_are_named() {
    let key = "GRViT_1.proj.weight";
    let err = tampered(|c| {
        c.remove(key);
    });
    assert!(
        matches!(&err, WeightsError::MissingKey { key: k, expected, .. } if k == key && expected == &vec![12, 12]),
        "{err}"
    );

    let err = tampered(|c| {
        let mut t = c.read(key, &[12, 12]).unwrap();
        t.shape = vec![6, 24];
        c.insert(key, t);
    });
    let text = err.to_string();
    assert!(
        text.contains(key) && text.contains("[6, 24]") && text.contains("[12, 12]"),
        "{text}"
    );

    let err = tampered(|c| {
        let t = c.read(key, &[12, 12]).unwrap();
        c.insert("GRViT_1.extra.weight", t);
    });
    assert!(err.to_string().contains("GRViT_1.extra.weight"), "{err}");
}

#[test]
fn config_disagreeing_with_weights_is_an_error() {
    let checkpoint = Checkpoint::open(golden("tiny.pth.tar")).unwrap();
    let options = LoadOptions {
        config_file: None,
        overrides: Some(serde_json::json!({ "num_heads": [3, 3, 4, 6] })),
    };
    let err = Engine::from_checkpoint(&checkpoint, &options, &device())
        .err()
        .expect("must fail");
    assert!(
        err.to_string().contains("num_heads") || err.to_string().contains("weights have"),
        "{err}"
    );
}

#[test]
fn pth_config_is_read() {
    let checkpoint = Checkpoint::open(golden("tiny.pth.tar")).unwrap();
    let model = checkpoint.model_config.as_ref().expect("config['model']");
    assert_eq!(model["embed_dim"], 6);
    assert_eq!(checkpoint.len(), 466);
}

#[test]
fn converted_checkpoint_gives_identical_results() {
    let dir = std::env::temp_dir().join(format!("ereformer-convert-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny-converted.safetensors");
    let _ = std::fs::remove_file(&out);
    let checkpoint = Checkpoint::open(golden("tiny.pth.tar")).unwrap();
    save_safetensors(&checkpoint, None, &out, StorageDtype::F32, false).unwrap();
    // Refuses to overwrite without force.
    assert!(save_safetensors(&checkpoint, None, &out, StorageDtype::F32, false).is_err());
    let converted = Checkpoint::open(&out).unwrap();
    assert_eq!(converted.model_config, checkpoint.model_config);
    let mut a = Engine::from_checkpoint(&checkpoint, &LoadOptions::default(), &device()).unwrap();
    let mut b = Engine::from_checkpoint(&converted, &LoadOptions::default(), &device()).unwrap();
    let x = golden_input("step0.input");
    assert_eq!(
        values(a.step(x.clone()).unwrap()),
        values(b.step(x).unwrap())
    );
}

#[test]
fn initialised_preset_round_trips_through_a_file() {
    let config = Preset::Tiny.config();
    let (model, checkpoint) = Ereformer::initialize(&config, 7, &device()).unwrap();
    let (_, again) = Ereformer::initialize(&config, 7, &device()).unwrap();
    assert_eq!(
        checkpoint.read_all().unwrap(),
        again.read_all().unwrap(),
        "same seed, same weights"
    );
    assert_eq!(
        checkpoint.len(),
        466,
        "every key of the reference's state dict"
    );
    let dir = std::env::temp_dir().join(format!("ereformer-init-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny-random.safetensors");
    save_safetensors(&checkpoint, None, &out, StorageDtype::F16, true).unwrap();
    let loaded = Engine::load(&out, &LoadOptions::default(), &device()).unwrap();
    assert_eq!(loaded.config(), &config);
    let mut direct = Engine::new(model, config, device());
    let mut from_file = loaded;
    let x = golden_input("step0.input");
    let (a, b) = (
        values(direct.step(x.clone()).unwrap()),
        values(from_file.step(x).unwrap()),
    );
    // f16 storage rounds the weights: close, not identical.
    assert!(max_abs_diff(&a, &b) < 5e-3, "{}", max_abs_diff(&a, &b));
}
