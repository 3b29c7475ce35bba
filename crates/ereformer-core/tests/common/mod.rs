//! Test helpers shared by the integration tests: where `shared/` (specs, fixtures, golden data)
//! lies relative to the repository.
#![allow(dead_code)]

use std::path::PathBuf;

/// `shared/` beside the repository root (`../shared` from it), or `$EREFORMER_SHARED`.
pub fn shared_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("EREFORMER_SHARED") {
        return PathBuf::from(dir);
    }
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared"))
}

/// A file of `shared/fixtures/`.
pub fn fixture(name: &str) -> PathBuf {
    shared_dir().join("fixtures").join(name)
}

/// A file of `shared/golden/`.
pub fn golden(name: &str) -> PathBuf {
    shared_dir().join("golden").join(name)
}
