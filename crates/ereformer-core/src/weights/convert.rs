//! Saving any loadable checkpoint as safetensors, with its configuration in the metadata.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use super::{Checkpoint, Result, TensorValues, WeightsError, REFERENCE_PREFIX};

/// How floating-point tensors are stored (index buffers stay int64).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StorageDtype {
    #[default]
    F32,
    /// Half the size; exact enough for inference (the engine computes in f32).
    F16,
}

/// Writes `checkpoint` to `out` as safetensors under the reference's keys
/// (`transformerrecurrent.…`), with the configuration JSON in the metadata key `config`
/// (`config` replaces the checkpoint's own when given). The file appears atomically: it is
/// written beside `out` under a temporary name and renamed when complete.
pub fn save_safetensors(
    checkpoint: &Checkpoint,
    config: Option<&serde_json::Value>,
    out: &Path,
    dtype: StorageDtype,
    force: bool,
) -> Result<()> {
    let write_err = |reason: String| WeightsError::Write {
        path: out.to_owned(),
        reason,
    };
    if out.exists() && !force {
        return Err(write_err(
            "the file exists (pass --force to overwrite)".into(),
        ));
    }
    // Every tensor is needed here; `read_all` refuses a file beyond the cap before reading.
    let tensors = checkpoint.read_all()?;
    let mut buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    // Each tensor's values are dropped once its bytes are made, so the two are not both held
    // for the whole file.
    for (key, tensor) in tensors {
        let (dt, bytes) = match (&tensor.values, dtype) {
            (TensorValues::F32(v), StorageDtype::F32) => {
                (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
            (TensorValues::F32(v), StorageDtype::F16) => (
                Dtype::F16,
                v.iter()
                    .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                    .collect(),
            ),
            (TensorValues::I64(v), _) => {
                (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
        };
        buffers.push((format!("{REFERENCE_PREFIX}{key}"), dt, tensor.shape, bytes));
    }
    let views = buffers
        .iter()
        .map(|(k, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (k.clone(), v))
                .map_err(|e| write_err(format!("tensor `{k}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut metadata = HashMap::new();
    if let Some(config) = config.or(checkpoint.full_config.as_ref()) {
        metadata.insert("config".to_owned(), config.to_string());
    }
    metadata.insert(
        "converted_from".to_owned(),
        checkpoint
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    );
    let bytes =
        safetensors::serialize(views, Some(metadata)).map_err(|e| write_err(e.to_string()))?;
    crate::atomic::write_file(out, &bytes, force)
        .map(|_| ())
        .map_err(|e| write_err(e.to_string()))
}
