//! Checkpoint loading (architecture §12–§14).
//!
//! A [`Checkpoint`] is the flat table of named tensors a network is built from, plus the
//! hyper-parameters found beside them. It reads the reference trainer's `*.pth.tar` files
//! (torch zip pickle, `state_dict` nested in the dict, keys prefixed `transformerrecurrent.`)
//! through `burn-store`'s PyTorch reader, and safetensors files with the same keys through the
//! `safetensors` crate. Opening one reads names and shapes; a tensor's values are read only
//! when a caller asks for that key with the shape it expects, within
//! [`MAX_MATERIALISED_BYTES`] in all. [`WeightLoader`] hands tensors out by key, checks every
//! shape and reports what was missing or left over, so a wrong file is an error naming the key
//! and both shapes instead of a panic deep in a matmul.

mod checkpoint;
mod convert;
mod init;
mod loader;
pub mod swin;

pub use checkpoint::{
    Checkpoint, CheckpointFormat, RawTensor, TensorKind, TensorValues, MAX_MATERIALISED_BYTES,
    REFERENCE_PREFIX,
};
pub use convert::{save_safetensors, StorageDtype};
pub use init::Init;
pub use loader::{param_id_for, ParamEntry, ParamLayout, WeightLoader};
pub use swin::{init_encoder, EncoderInit};

use std::path::PathBuf;

/// Everything that can go wrong between a file on disk and a built network.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a checkpoint (neither a PyTorch zip pickle nor safetensors): {reason}")]
    NotACheckpoint { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Malformed { path: PathBuf, reason: String },
    #[error("{path}: tensor `{key}` has unsupported dtype {dtype}")]
    UnsupportedDtype {
        path: PathBuf,
        key: String,
        dtype: String,
    },
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?})")]
    MissingKey {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
    },
    #[error("{path}: tensor `{key}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path}: tensor `{key}` holds {found}, expected {expected}")]
    BadValue {
        path: PathBuf,
        key: String,
        expected: String,
        found: String,
    },
    #[error("{path}: {count} unexpected tensor(s) the model does not use: {}", keys.join(", "))]
    UnexpectedKeys {
        path: PathBuf,
        count: usize,
        keys: Vec<String>,
    },
    /// Reading `key` would take what one checkpoint hands out past
    /// [`MAX_MATERIALISED_BYTES`]: a file claiming more than any network this engine runs.
    #[error(
        "{path}: tensor `{key}` of shape {shape:?} needs {bytes} bytes, which with the {so_far} \
         bytes already read from this checkpoint goes beyond the cap of {cap} bytes \
         (MAX_MATERIALISED_BYTES)"
    )]
    OverCap {
        path: PathBuf,
        key: String,
        shape: Vec<usize>,
        bytes: u64,
        so_far: u64,
        cap: u64,
    },
    #[error("{path}: invalid model configuration: {reason}")]
    Config { path: PathBuf, reason: String },
    #[error("cannot write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
}

pub type Result<T> = std::result::Result<T, WeightsError>;
