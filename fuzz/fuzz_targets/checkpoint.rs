//! Checkpoint opening: format detection, the PyTorch zip pickle (`.pth.tar`) and safetensors
//! readers, then the configuration derived from the weights and validated against what the
//! checkpoint states. `Checkpoint::open` takes a path: the input is written to a scratch file
//! in memory (`/dev/shm`) once per execution.
#![no_main]

use std::sync::OnceLock;

use ereformer_core::model::config::EreformerConfig;
use ereformer_core::weights::{Checkpoint, TensorValues};
use ereformer_fuzz::{verbose, Scratch};

static SCRATCH: OnceLock<Scratch> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let scratch = SCRATCH.get_or_init(|| Scratch::new("checkpoint"));
    let path = scratch.write("weights.pth.tar", data);
    let ckpt = match Checkpoint::open(&path) {
        Ok(c) => c,
        Err(e) => {
            if verbose() {
                eprintln!("open: {e}");
            }
            return;
        }
    };
    if verbose() {
        eprintln!("{:?}: {} tensors", ckpt.format, ckpt.len());
    }
    // Every tensor read at its stated shape has every value (the readers check sizes), or is
    // refused (over the cap, a bad view) with an error; asking for another shape is an error.
    let keys: Vec<String> = ckpt.keys().map(str::to_owned).collect();
    for key in &keys {
        let Some(shape) = ckpt.shape(key).map(<[usize]>::to_vec) else {
            continue;
        };
        // A view may claim far more elements than the file stores (a torch `expand`): reading
        // one is allowed up to the checkpoint's cap, which is the defence; past 64 MiB here
        // the fuzzer would only measure the cap against its own RSS limit.
        let elements = shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d as u64));
        if elements.is_none_or(|n| n > 16 << 20) {
            continue;
        }
        if let Ok(t) = ckpt.read(key, &shape) {
            let n = match &t.values {
                TensorValues::F32(v) => v.len(),
                TensorValues::I64(v) => v.len(),
            };
            assert_eq!(
                Some(n),
                shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
            );
        }
        let mut other = shape.clone();
        other.push(2);
        assert!(ckpt.read(key, &other).is_err(), "{key}: a shape it does not have");
    }
    let _ = ckpt.parameter_count();
    if let Ok(derived) = EreformerConfig::from_weights(&ckpt) {
        let _ = derived.validate();
    }
    match EreformerConfig::resolve(&ckpt, None, None) {
        Ok(cfg) => assert!(
            cfg.validate().is_ok(),
            "resolve returned an invalid configuration"
        ),
        Err(e) if verbose() => eprintln!("resolve: {e}"),
        Err(_) => {}
    }
});
