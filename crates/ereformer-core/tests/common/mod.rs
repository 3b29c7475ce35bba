//! Test helpers shared by the integration tests: where `shared/` (specs, fixtures, golden data)
//! lies relative to the repository, and [`synthetic`] recordings with a ground-truth depth
//! topic beside the events.
#![allow(dead_code)]

pub mod synthetic;

use std::collections::BTreeMap;
use std::path::PathBuf;

/// `shared/` beside the repository root (`../shared` from it), or `$EREFORMER_SHARED`.
pub fn shared_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("EREFORMER_SHARED") {
        return PathBuf::from(dir);
    }
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared"))
}

pub fn fixture(name: &str) -> PathBuf {
    shared_dir().join("fixtures").join(name)
}

pub fn golden(name: &str) -> PathBuf {
    shared_dir().join("golden").join(name)
}

/// A golden tensor as f32 values with its shape.
#[derive(Debug, Clone)]
pub struct GoldenTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Reads every f32 tensor of a safetensors file.
pub fn read_safetensors(path: &std::path::Path) -> BTreeMap<String, GoldenTensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = safetensors::SafeTensors::deserialize(&bytes).expect("golden safetensors");
    file.iter()
        .filter(|(_, v)| v.dtype() == safetensors::Dtype::F32)
        .map(|(name, view)| {
            let values = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (
                name.to_owned(),
                GoldenTensor {
                    shape: view.shape().to_vec(),
                    values,
                },
            )
        })
        .collect()
}

/// `max |a − b|`.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

pub fn max_abs(a: &[f32]) -> f32 {
    a.iter().map(|x| x.abs()).fold(0.0, f32::max)
}
