//! Configuration validation: the reference's JSON `config['model']` section, a config file and
//! overrides, merged with what a checkpoint's tensor shapes determine.
//!
//! Input: up to four parts separated by NUL bytes: the checkpoint's own model section (JSON),
//! a config file (JSON), overrides (JSON), and shape bytes for the checkpoint's key tensors
//! (small numbers, or 8-byte little-endian values after a leading 0xff).
#![no_main]

use std::collections::BTreeMap;
use std::path::PathBuf;

use ereformer_core::model::config::EreformerConfig;
use ereformer_core::weights::{Checkpoint, RawTensor, TensorValues};
use serde_json::Value;

fn tensor(shape: Vec<usize>) -> RawTensor {
    RawTensor {
        shape,
        values: TensorValues::F32(Vec::new()),
    }
}

/// A checkpoint holding only the tensors the configuration is derived from.
fn checkpoint(shape_bytes: &[u8], model_config: Option<Value>) -> Checkpoint {
    let dims: Vec<usize> = match shape_bytes.split_first() {
        Some((0xff, rest)) => rest
            .chunks(8)
            .map(|c| {
                let mut a = [0u8; 8];
                a[..c.len()].copy_from_slice(c);
                u64::from_le_bytes(a) as usize
            })
            .collect(),
        _ => shape_bytes.iter().map(|&b| b as usize).collect(),
    };
    let d = |i: usize, default: usize| dims.get(i).copied().unwrap_or(default);
    let mut tensors = BTreeMap::new();
    tensors.insert(
        "SwinTransformer.patch_embed.projection.weight".to_string(),
        tensor(vec![d(0, 6), d(1, 3), d(2, 4), d(3, 4)]),
    );
    for i in 0..4 {
        let depth = d(4 + i, 2) % 8;
        for b in 0..depth {
            tensors.insert(
                format!("SwinTransformer.stages.{i}.blocks.{b}.norm1.weight"),
                tensor(vec![d(0, 6) << i]),
            );
        }
        tensors.insert(
            format!("SwinTransformer.stages.{i}.blocks.0.attn.w_msa.relative_position_bias_table"),
            tensor(vec![d(8 + 2 * i, 169), d(9 + 2 * i, 2 + i)]),
        );
    }
    // Only the shapes matter here: the configuration is derived without reading values.
    Checkpoint::in_memory(PathBuf::from("fuzz.safetensors"), tensors, model_config)
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let mut parts = data.splitn(4, |&b| b == 0);
    let mut json = || {
        parts
            .next()
            .and_then(|p| serde_json::from_slice::<Value>(p).ok())
    };
    let (own, file, overrides) = (json(), json(), json());
    let shape_bytes = parts.next().unwrap_or(&[]);

    for v in [&own, &file, &overrides].into_iter().flatten() {
        if let Ok(cfg) = EreformerConfig::from_reference_json(v) {
            if cfg.validate().is_ok() {
                let back = EreformerConfig::from_reference_json(&cfg.to_reference_json())
                    .expect("a valid configuration reads back");
                assert_eq!(back, cfg);
            }
        }
    }
    let ckpt = checkpoint(shape_bytes, own);
    if let Ok(derived) = EreformerConfig::from_weights(&ckpt) {
        let _ = derived.validate();
    }
    if let Ok(cfg) = EreformerConfig::resolve(&ckpt, file.as_ref(), overrides.as_ref()) {
        assert!(
            cfg.validate().is_ok(),
            "resolve returned an invalid configuration"
        );
    }
});
