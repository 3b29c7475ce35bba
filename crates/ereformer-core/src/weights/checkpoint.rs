//! Reading checkpoint files into a flat table of named tensors (spec §13).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use burn_store::pytorch::PytorchReader;
use pytorch_reader::{DType as PtDType, PickleValue};
use safetensors::{Dtype as StDtype, SafeTensors};
use serde_json::Value;

use super::{Result, WeightsError};

/// Prefix of every key in the reference trainer's state dict (the wrapper's attribute name).
pub const REFERENCE_PREFIX: &str = "transformerrecurrent.";

/// The container a checkpoint came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// `torch.save` zip pickle (`*.pth.tar`, `*.pth`, `*.pt`).
    Pytorch,
    /// safetensors.
    Safetensors,
}

/// The values of one tensor, converted to the widest type the engine needs.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorValues {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// One named tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    pub shape: Vec<usize>,
    pub values: TensorValues,
}

/// A checkpoint's tensors (keys without the `transformerrecurrent.` prefix) and the model
/// section of its configuration, if it carried one.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub format: CheckpointFormat,
    pub tensors: BTreeMap<String, RawTensor>,
    /// `config['model']` of a `.pth.tar`, or the `model` section of the safetensors
    /// metadata `config` (or the whole object when it has no `model` section).
    pub model_config: Option<Value>,
    /// The whole configuration object, kept so `convert` can carry it over unchanged.
    pub full_config: Option<Value>,
}

impl Checkpoint {
    /// Opens a checkpoint, telling the format from the file's first bytes rather than its name.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let mut magic = [0u8; 8];
        let read = File::open(path)
            .and_then(|mut f| read_up_to(&mut f, &mut magic))
            .map_err(|source| WeightsError::Io {
                path: path.to_owned(),
                source,
            })?;
        let magic = &magic[..read];
        if magic.starts_with(b"PK\x03\x04") {
            Self::open_pytorch(path)
        } else if read == 8 && looks_like_safetensors(path, magic)? {
            Self::open_safetensors(path)
        } else {
            Err(WeightsError::NotACheckpoint {
                path: path.to_owned(),
                reason: format!(
                    "its first bytes {:02x?} are neither a zip archive nor a safetensors header",
                    magic
                ),
            })
        }
    }

    fn open_pytorch(path: &Path) -> Result<Self> {
        let not_ckpt = |e: pytorch_reader::PytorchError| WeightsError::NotACheckpoint {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        // The trainer nests the weights under `state_dict`; a bare `torch.save(model.state_dict())`
        // has them at the top level.
        let reader = match PytorchReader::with_top_level_key(path, "state_dict") {
            Ok(r) => r,
            Err(_) => PytorchReader::new(path).map_err(not_ckpt)?,
        };
        let mut tensors = BTreeMap::new();
        for (name, tensor) in reader.into_tensors() {
            let shape = tensor.shape().to_vec();
            let bytes = tensor.read().map_err(|e| WeightsError::Malformed {
                path: path.to_owned(),
                reason: format!("tensor `{name}`: {e}"),
            })?;
            let values = match tensor.dtype() {
                PtDType::F32 => TensorValues::F32(le_f32(&bytes)),
                PtDType::F64 => TensorValues::F32(
                    bytes
                        .chunks_exact(8)
                        .map(|c| f64::from_ne_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                        .collect(),
                ),
                PtDType::F16 => TensorValues::F32(
                    bytes
                        .chunks_exact(2)
                        .map(|c| half::f16::from_ne_bytes([c[0], c[1]]).to_f32())
                        .collect(),
                ),
                PtDType::BF16 => TensorValues::F32(
                    bytes
                        .chunks_exact(2)
                        .map(|c| half::bf16::from_ne_bytes([c[0], c[1]]).to_f32())
                        .collect(),
                ),
                PtDType::I64 => TensorValues::I64(
                    bytes
                        .chunks_exact(8)
                        .map(|c| i64::from_ne_bytes(c.try_into().unwrap_or([0; 8])))
                        .collect(),
                ),
                other => {
                    return Err(WeightsError::UnsupportedDtype {
                        path: path.to_owned(),
                        key: name,
                        dtype: format!("{other:?}"),
                    })
                }
            };
            tensors.insert(strip_prefix(&name), RawTensor { shape, values });
        }
        if tensors.is_empty() {
            return Err(WeightsError::NotACheckpoint {
                path: path.to_owned(),
                reason: "the pickle holds no tensors".into(),
            });
        }
        let full_config = match PytorchReader::read_pickle_data(path, Some("config")) {
            Ok(value) => Some(pickle_to_json(&value)),
            Err(_) => None,
        };
        let model_config = full_config.as_ref().and_then(model_section);
        Ok(Self {
            path: path.to_owned(),
            format: CheckpointFormat::Pytorch,
            tensors,
            model_config,
            full_config,
        })
    }

    fn open_safetensors(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
            path: path.to_owned(),
            source,
        })?;
        let not_ckpt = |e: safetensors::SafeTensorError| WeightsError::NotACheckpoint {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        let (_, metadata) = SafeTensors::read_metadata(&bytes).map_err(not_ckpt)?;
        let file = SafeTensors::deserialize(&bytes).map_err(not_ckpt)?;
        let mut tensors = BTreeMap::new();
        for (name, view) in file.iter() {
            let data = view.data();
            let values = match view.dtype() {
                StDtype::F32 => TensorValues::F32(le_f32(data)),
                StDtype::F16 => TensorValues::F32(
                    data.chunks_exact(2)
                        .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                        .collect(),
                ),
                StDtype::BF16 => TensorValues::F32(
                    data.chunks_exact(2)
                        .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                        .collect(),
                ),
                StDtype::F64 => TensorValues::F32(
                    data.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                        .collect(),
                ),
                StDtype::I64 => TensorValues::I64(
                    data.chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                        .collect(),
                ),
                other => {
                    return Err(WeightsError::UnsupportedDtype {
                        path: path.to_owned(),
                        key: name.to_owned(),
                        dtype: format!("{other:?}"),
                    })
                }
            };
            tensors.insert(
                strip_prefix(name),
                RawTensor {
                    shape: view.shape().to_vec(),
                    values,
                },
            );
        }
        let full_config =
            match metadata.metadata().as_ref().and_then(|m| m.get("config")) {
                Some(text) => Some(serde_json::from_str::<Value>(text).map_err(|e| {
                    WeightsError::Malformed {
                        path: path.to_owned(),
                        reason: format!("metadata `config` is not JSON: {e}"),
                    }
                })?),
                None => None,
            };
        let model_config = full_config.as_ref().and_then(model_section);
        Ok(Self {
            path: path.to_owned(),
            format: CheckpointFormat::Safetensors,
            tensors,
            model_config,
            full_config,
        })
    }

    /// The shape of a tensor, if the checkpoint has it.
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(|t| t.shape.as_slice())
    }

    /// Number of floating-point parameters (index buffers excluded).
    pub fn parameter_count(&self) -> usize {
        self.tensors
            .values()
            .filter(|t| matches!(t.values, TensorValues::F32(_)))
            .map(|t| t.shape.iter().product::<usize>())
            .sum()
    }
}

fn read_up_to(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        let n = f.read(&mut buf[filled..])?;
        if n == 0 {
            break;
        }
        filled += n;
    }
    Ok(filled)
}

/// A safetensors file starts with a u64 header length followed by a JSON object.
fn looks_like_safetensors(path: &Path, magic: &[u8]) -> Result<bool> {
    let header_len = u64::from_le_bytes(magic.try_into().unwrap_or([0; 8]));
    let file_len = std::fs::metadata(path)
        .map_err(|source| WeightsError::Io {
            path: path.to_owned(),
            source,
        })?
        .len();
    if header_len == 0 || header_len.saturating_add(8) > file_len {
        return Ok(false);
    }
    let mut first = [0u8; 9];
    let n = File::open(path)
        .and_then(|mut f| read_up_to(&mut f, &mut first))
        .map_err(|source| WeightsError::Io {
            path: path.to_owned(),
            source,
        })?;
    Ok(n == 9 && first[8] == b'{')
}

fn strip_prefix(name: &str) -> String {
    let name = name.strip_prefix("module.").unwrap_or(name);
    name.strip_prefix(REFERENCE_PREFIX)
        .unwrap_or(name)
        .to_owned()
}

fn le_f32(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The `model` section of a trainer config, or the object itself when it looks like one.
fn model_section(config: &Value) -> Option<Value> {
    match config.get("model") {
        Some(model @ Value::Object(_)) => Some(model.clone()),
        _ if config.get("embed_dim").is_some() => Some(config.clone()),
        _ => None,
    }
}

fn pickle_to_json(value: &PickleValue) -> Value {
    match value {
        PickleValue::None => Value::Null,
        PickleValue::Bool(b) => Value::Bool(*b),
        PickleValue::Int(i) => Value::from(*i),
        PickleValue::Float(f) => serde_json::Number::from_f64(*f)
            .map(Value::Number)
            .unwrap_or(Value::Null),
        PickleValue::String(s) => Value::String(s.clone()),
        PickleValue::List(items) => Value::Array(items.iter().map(pickle_to_json).collect()),
        PickleValue::Dict(map) => {
            let sorted: BTreeMap<&String, &PickleValue> = map.iter().collect();
            Value::Object(
                sorted
                    .into_iter()
                    .map(|(k, v)| (k.clone(), pickle_to_json(v)))
                    .collect(),
            )
        }
        // Bytes and Python objects without a JSON counterpart carry no hyper-parameters.
        PickleValue::Bytes(_) | PickleValue::Unsupported(_) => Value::Null,
    }
}
