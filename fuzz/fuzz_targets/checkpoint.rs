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
        eprintln!("{:?}: {} tensors", ckpt.format, ckpt.tensors.len());
    }
    for t in ckpt.tensors.values() {
        let n = match &t.values {
            TensorValues::F32(v) => v.len(),
            TensorValues::I64(v) => v.len(),
        };
        // Every value of the stated shape is there (the readers check sizes).
        assert_eq!(
            Some(n),
            t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
        );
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
