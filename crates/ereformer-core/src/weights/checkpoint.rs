//! A checkpoint file's table of named tensors (architecture §13): what each tensor is (shape,
//! element type, where its bytes lie) is known when the file is opened, its values only once a
//! caller asks for that key with the shape it expects.
//!
//! A file can claim far more than it holds: a stride-0 view (`torch.zeros(1).expand(2**31)`)
//! keeps one element and declares two thousand million, and a safetensors header can name
//! offsets past the end of the file. Reading every tensor up front let such a file, or one
//! whose extra tensors nobody uses, decide how much memory a load allocates. Here nothing is
//! read before its shape has been checked, and everything read from one checkpoint counts
//! against [`MAX_MATERIALISED_BYTES`].

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use burn_store::pytorch::PytorchReader;
use pytorch_reader::{DType as PtDType, PickleValue};
use safetensors::tensor::Metadata as StMetadata;
use safetensors::Dtype as StDtype;
use serde_json::Value;

use super::{Result, WeightsError};

/// Prefix of every key in the reference trainer's state dict (the wrapper's attribute name).
pub const REFERENCE_PREFIX: &str = "transformerrecurrent.";

/// Most bytes of tensor values one [`Checkpoint`] hands out in all, counted as the engine holds
/// them (4 bytes per float whatever the file stored, 8 per integer).
///
/// 2 GiB holds 512 M f32 values. An EReFormer on a Swin-L-sized encoder (the largest Swin;
/// about 200 M parameters, 0.8 GB as f32) fits more than twice over, which leaves room for
/// wider variants and for f64 files (read as f32). A file that needs more is not a
/// network this engine runs but one claiming more than it holds (a single expanded view of 2³¹
/// elements is 8 GiB), and it is refused before the allocation is made.
pub const MAX_MATERIALISED_BYTES: u64 = 2 << 30;

// What the choice above promises, kept true if the value is ever changed.
const _: () = assert!(
    MAX_MATERIALISED_BYTES >= 2 * 200_000_000 * 4 && MAX_MATERIALISED_BYTES < (1 << 31) * 4
);

/// The container a checkpoint came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// `torch.save` zip pickle (`*.pth.tar`, `*.pth`, `*.pt`).
    Pytorch,
    /// safetensors (also the format a checkpoint built in memory is saved in).
    Safetensors,
}

/// What a tensor's values are once read: every floating-point type the files store becomes
/// f32, every integer type i64 (the index buffers).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TensorKind {
    Float,
    Integer,
}

impl TensorKind {
    /// Bytes one element takes once read ([`TensorValues`]).
    fn element_bytes(self) -> u64 {
        match self {
            TensorKind::Float => 4,
            TensorKind::Integer => 8,
        }
    }
}

/// The values of one tensor, converted to the widest type the engine needs.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorValues {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

impl TensorValues {
    fn kind(&self) -> TensorKind {
        match self {
            TensorValues::F32(_) => TensorKind::Float,
            TensorValues::I64(_) => TensorKind::Integer,
        }
    }

    fn len(&self) -> usize {
        match self {
            TensorValues::F32(v) => v.len(),
            TensorValues::I64(v) => v.len(),
        }
    }
}

/// One named tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    pub shape: Vec<usize>,
    pub values: TensorValues,
}

/// Where one tensor's values are.
#[derive(Debug, Clone)]
enum Stored {
    /// Given by the program ([`Checkpoint::in_memory`], [`Checkpoint::insert`]).
    Memory(TensorValues),
    /// A torch storage, gathered by `pytorch-reader` (which checked at open that the view
    /// stays inside its storage) when read.
    Pytorch(pytorch_reader::Tensor),
    /// `len` bytes at `offset` of a safetensors file (checked at open to lie inside it).
    Safetensors {
        file: Arc<Mutex<File>>,
        dtype: StDtype,
        offset: u64,
        len: usize,
    },
}

#[derive(Debug, Clone)]
struct Entry {
    shape: Vec<usize>,
    kind: TensorKind,
    stored: Stored,
}

/// A checkpoint's tensors (keys without the `transformerrecurrent.` prefix) and the model
/// section of its configuration, if it carried one.
///
/// Opening reads names, shapes and element types; [`Checkpoint::read`] reads one tensor's
/// values after checking its shape, so tensors no caller asks for are never materialised.
#[derive(Debug)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub format: CheckpointFormat,
    /// `config['model']` of a `.pth.tar`, or the `model` section of the safetensors
    /// metadata `config` (or the whole object when it has no `model` section).
    pub model_config: Option<Value>,
    /// The whole configuration object, kept so `convert` can carry it over unchanged.
    pub full_config: Option<Value>,
    tensors: BTreeMap<String, Entry>,
    /// Bytes handed out by [`Checkpoint::read`] from the file so far (atomic so that a
    /// checkpoint stays `Sync`).
    materialised: AtomicU64,
}

impl Clone for Checkpoint {
    fn clone(&self) -> Self {
        Self {
            path: self.path.clone(),
            format: self.format,
            model_config: self.model_config.clone(),
            full_config: self.full_config.clone(),
            tensors: self.tensors.clone(),
            materialised: AtomicU64::new(self.materialised.load(Ordering::Relaxed)),
        }
    }
}

impl Checkpoint {
    /// Opens a checkpoint, telling the format from the file's first bytes rather than its name.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let mut magic = [0u8; 8];
        let read = File::open(path)
            .and_then(|mut f| read_up_to(&mut f, &mut magic))
            .map_err(|source| io_error(path, source))?;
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

    /// A checkpoint of tensors the program holds (freshly initialised or trained weights),
    /// named `name` in messages, ready to be saved as safetensors.
    pub fn in_memory(
        name: impl Into<PathBuf>,
        tensors: BTreeMap<String, RawTensor>,
        full_config: Option<Value>,
    ) -> Self {
        let tensors = tensors
            .into_iter()
            .map(|(key, t)| {
                let entry = Entry {
                    shape: t.shape,
                    kind: t.values.kind(),
                    stored: Stored::Memory(t.values),
                };
                (key, entry)
            })
            .collect();
        Self {
            path: name.into(),
            format: CheckpointFormat::Safetensors,
            model_config: full_config.as_ref().and_then(model_section),
            full_config,
            tensors,
            materialised: AtomicU64::new(0),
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
            let kind = match tensor.dtype() {
                PtDType::F32 | PtDType::F64 | PtDType::F16 | PtDType::BF16 => TensorKind::Float,
                PtDType::I64 => TensorKind::Integer,
                other => {
                    return Err(WeightsError::UnsupportedDtype {
                        path: path.to_owned(),
                        key: name,
                        dtype: format!("{other:?}"),
                    })
                }
            };
            let entry = Entry {
                shape: tensor.shape().to_vec(),
                kind,
                stored: Stored::Pytorch(tensor),
            };
            tensors.insert(strip_prefix(&name), entry);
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
            model_config,
            full_config,
            tensors,
            materialised: AtomicU64::new(0),
        })
    }

    /// Parses the header only (safetensors' own parser, on the header bytes alone, which checks
    /// each byte range against its shape) and checks every range against the file's length;
    /// the bytes stay in the file.
    fn open_safetensors(path: &Path) -> Result<Self> {
        let not_ckpt = |reason: String| WeightsError::NotACheckpoint {
            path: path.to_owned(),
            reason,
        };
        let mut file = File::open(path).map_err(|source| io_error(path, source))?;
        let file_len = file
            .metadata()
            .map_err(|source| io_error(path, source))?
            .len();
        let mut prefix = [0u8; 8];
        file.read_exact(&mut prefix)
            .map_err(|source| io_error(path, source))?;
        let header_len = u64::from_le_bytes(prefix);
        // `looks_like_safetensors` saw the header inside the file; the same bound as
        // safetensors' own (100 MB) keeps a hostile header from sizing the buffer.
        const MAX_HEADER: u64 = 100_000_000;
        if header_len > MAX_HEADER || header_len.saturating_add(8) > file_len {
            return Err(not_ckpt(format!(
                "its header claims {header_len} bytes (the file has {file_len}, at most \
                 {MAX_HEADER} are accepted)"
            )));
        }
        let mut header = vec![0u8; header_len as usize];
        file.read_exact(&mut header)
            .map_err(|source| io_error(path, source))?;
        let metadata: StMetadata = serde_json::from_slice(&header)
            .map_err(|e| not_ckpt(format!("its header is not safetensors JSON: {e}")))?;
        let data_start = 8 + header_len;
        let data_len = file_len - data_start;
        let file = Arc::new(Mutex::new(file));
        let mut tensors = BTreeMap::new();
        // By name, so that the first bad tensor reported is the same on every run.
        let infos: BTreeMap<String, _> = metadata.tensors().into_iter().collect();
        for (name, info) in infos {
            let shape = info.shape.clone();
            let kind = match info.dtype {
                StDtype::F32 | StDtype::F16 | StDtype::BF16 | StDtype::F64 => TensorKind::Float,
                StDtype::I64 => TensorKind::Integer,
                other => {
                    return Err(WeightsError::UnsupportedDtype {
                        path: path.to_owned(),
                        key: name,
                        dtype: format!("{other:?}"),
                    })
                }
            };
            // safetensors' parser has checked that the ranges follow each other and that each
            // matches its shape and type; only the file's length is left to check.
            let (start, end) = info.data_offsets;
            if end < start || end as u64 > data_len {
                return Err(WeightsError::Malformed {
                    path: path.to_owned(),
                    reason: format!(
                        "tensor `{name}` of shape {shape:?} ({:?}) claims bytes {start}..{end} \
                         of the data section, which holds only {data_len} bytes",
                        info.dtype
                    ),
                });
            }
            let entry = Entry {
                shape,
                kind,
                stored: Stored::Safetensors {
                    file: Arc::clone(&file),
                    dtype: info.dtype,
                    offset: data_start + start as u64,
                    len: end - start,
                },
            };
            tensors.insert(strip_prefix(&name), entry);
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
            model_config,
            full_config,
            tensors,
            materialised: AtomicU64::new(0),
        })
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Every key, in order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// The shape of a tensor, if the checkpoint has it (as the file claims it: nothing is read).
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.tensors.get(key).map(|t| t.shape.as_slice())
    }

    /// What a tensor's values are once read, if the checkpoint has it.
    pub fn kind(&self, key: &str) -> Option<TensorKind> {
        self.tensors.get(key).map(|t| t.kind)
    }

    /// Number of floating-point parameters (index buffers excluded), from the shapes alone.
    pub fn parameter_count(&self) -> usize {
        self.tensors
            .values()
            .filter(|t| t.kind == TensorKind::Float)
            .map(|t| t.shape.iter().product::<usize>())
            .fold(0, usize::saturating_add)
    }

    /// The values of `key`, which must have exactly `expected` as its shape: a missing key
    /// and another shape are errors naming both shapes, found before a byte is read. Values
    /// read from the file count against [`MAX_MATERIALISED_BYTES`].
    pub fn read(&self, key: &str, expected: &[usize]) -> Result<RawTensor> {
        let entry = self
            .tensors
            .get(key)
            .ok_or_else(|| WeightsError::MissingKey {
                path: self.path.clone(),
                key: key.to_owned(),
                expected: expected.to_vec(),
            })?;
        if entry.shape != expected {
            return Err(WeightsError::ShapeMismatch {
                path: self.path.clone(),
                key: key.to_owned(),
                expected: expected.to_vec(),
                found: entry.shape.clone(),
            });
        }
        let elements = element_count(&entry.shape);
        if let Stored::Memory(values) = &entry.stored {
            if elements != Some(values.len() as u64) {
                return Err(self.malformed(
                    key,
                    format!("{} values for shape {:?}", values.len(), entry.shape),
                ));
            }
            return Ok(RawTensor {
                shape: entry.shape.clone(),
                values: values.clone(),
            });
        }
        let bytes = elements.and_then(|n| n.checked_mul(entry.kind.element_bytes()));
        self.reserve(key, &entry.shape, bytes)?;
        let values = self.read_stored(key, entry)?;
        if Some(values.len() as u64) != elements {
            return Err(self.malformed(
                key,
                format!("read {} values for shape {:?}", values.len(), entry.shape),
            ));
        }
        Ok(RawTensor {
            shape: entry.shape.clone(),
            values,
        })
    }

    /// Every tensor, for a caller that needs them all (`convert`, Swin tooling). Refused
    /// before anything is read when they would go beyond [`MAX_MATERIALISED_BYTES`] together.
    pub fn read_all(&self) -> Result<BTreeMap<String, RawTensor>> {
        let mut total = self.materialised.load(Ordering::Relaxed);
        for (key, entry) in &self.tensors {
            if matches!(entry.stored, Stored::Memory(_)) {
                continue;
            }
            let bytes =
                element_count(&entry.shape).and_then(|n| n.checked_mul(entry.kind.element_bytes()));
            total = match bytes.and_then(|b| total.checked_add(b)) {
                Some(t) if t <= MAX_MATERIALISED_BYTES => t,
                _ => return Err(self.over_cap(key, &entry.shape, bytes, total)),
            };
        }
        self.tensors
            .iter()
            .map(|(key, entry)| Ok((key.clone(), self.read(key, &entry.shape)?)))
            .collect()
    }

    /// Puts `tensor` under `key` (replacing what was there), held in memory.
    pub fn insert(&mut self, key: impl Into<String>, tensor: RawTensor) {
        let entry = Entry {
            shape: tensor.shape,
            kind: tensor.values.kind(),
            stored: Stored::Memory(tensor.values),
        };
        self.tensors.insert(key.into(), entry);
    }

    /// Takes `key` out of the table; whether it was there.
    pub fn remove(&mut self, key: &str) -> bool {
        self.tensors.remove(key).is_some()
    }

    /// Counts `bytes` against the cap, or refuses them without counting.
    fn reserve(&self, key: &str, shape: &[usize], bytes: Option<u64>) -> Result<()> {
        let mut current = self.materialised.load(Ordering::Relaxed);
        loop {
            let next = match bytes.and_then(|b| current.checked_add(b)) {
                Some(next) if next <= MAX_MATERIALISED_BYTES => next,
                _ => return Err(self.over_cap(key, shape, bytes, current)),
            };
            match self.materialised.compare_exchange_weak(
                current,
                next,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => return Ok(()),
                Err(actual) => current = actual,
            }
        }
    }

    fn read_stored(&self, key: &str, entry: &Entry) -> Result<TensorValues> {
        match &entry.stored {
            Stored::Memory(values) => Ok(values.clone()),
            Stored::Pytorch(tensor) => {
                let bytes = tensor
                    .read()
                    .map_err(|e| self.malformed(key, e.to_string()))?;
                // pytorch-reader hands bytes over in native order.
                let values = match tensor.dtype() {
                    PtDType::F32 => TensorValues::F32(convert(&bytes, f32::from_ne_bytes)),
                    PtDType::F64 => {
                        TensorValues::F32(convert(&bytes, |b| f64::from_ne_bytes(b) as f32))
                    }
                    PtDType::F16 => {
                        TensorValues::F32(convert(&bytes, |b| half::f16::from_ne_bytes(b).to_f32()))
                    }
                    PtDType::BF16 => TensorValues::F32(convert(&bytes, |b| {
                        half::bf16::from_ne_bytes(b).to_f32()
                    })),
                    PtDType::I64 => TensorValues::I64(convert(&bytes, i64::from_ne_bytes)),
                    other => {
                        return Err(WeightsError::UnsupportedDtype {
                            path: self.path.clone(),
                            key: key.to_owned(),
                            dtype: format!("{other:?}"),
                        })
                    }
                };
                Ok(values)
            }
            Stored::Safetensors {
                file,
                dtype,
                offset,
                len,
            } => {
                let mut bytes = vec![0u8; *len];
                {
                    // A poisoned lock only means another read panicked; the file handle
                    // itself is intact, and every read seeks first.
                    let mut file = file.lock().unwrap_or_else(PoisonError::into_inner);
                    file.seek(SeekFrom::Start(*offset))
                        .and_then(|_| file.read_exact(&mut bytes))
                        .map_err(|e| {
                            self.malformed(key, format!("reading {len} bytes at {offset}: {e}"))
                        })?;
                }
                let values = match dtype {
                    StDtype::F32 => TensorValues::F32(convert(&bytes, f32::from_le_bytes)),
                    StDtype::F64 => {
                        TensorValues::F32(convert(&bytes, |b| f64::from_le_bytes(b) as f32))
                    }
                    StDtype::F16 => {
                        TensorValues::F32(convert(&bytes, |b| half::f16::from_le_bytes(b).to_f32()))
                    }
                    StDtype::BF16 => TensorValues::F32(convert(&bytes, |b| {
                        half::bf16::from_le_bytes(b).to_f32()
                    })),
                    StDtype::I64 => TensorValues::I64(convert(&bytes, i64::from_le_bytes)),
                    other => {
                        return Err(WeightsError::UnsupportedDtype {
                            path: self.path.clone(),
                            key: key.to_owned(),
                            dtype: format!("{other:?}"),
                        })
                    }
                };
                Ok(values)
            }
        }
    }

    fn malformed(&self, key: &str, reason: String) -> WeightsError {
        WeightsError::Malformed {
            path: self.path.clone(),
            reason: format!("tensor `{key}`: {reason}"),
        }
    }

    /// `bytes` is `None` when the size overflows 64 bits (reported as `u64::MAX`).
    fn over_cap(
        &self,
        key: &str,
        shape: &[usize],
        bytes: Option<u64>,
        so_far: u64,
    ) -> WeightsError {
        WeightsError::OverCap {
            path: self.path.clone(),
            key: key.to_owned(),
            shape: shape.to_vec(),
            bytes: bytes.unwrap_or(u64::MAX),
            so_far,
            cap: MAX_MATERIALISED_BYTES,
        }
    }
}

/// The product of a shape's extents, `None` when it overflows.
fn element_count(shape: &[usize]) -> Option<u64> {
    shape
        .iter()
        .try_fold(1u64, |n, &d| n.checked_mul(u64::try_from(d).ok()?))
}

/// Decodes fixed-size elements; a trailing partial element (which the callers' length checks
/// rule out) is dropped.
fn convert<const N: usize, T>(bytes: &[u8], decode: impl Fn([u8; N]) -> T) -> Vec<T> {
    bytes
        .chunks_exact(N)
        .map(|c| {
            let mut b = [0u8; N];
            b.copy_from_slice(c);
            decode(b)
        })
        .collect()
}

fn io_error(path: &Path, source: std::io::Error) -> WeightsError {
    WeightsError::Io {
        path: path.to_owned(),
        source,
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
        .map_err(|source| io_error(path, source))?
        .len();
    if header_len == 0 || header_len.saturating_add(8) > file_len {
        return Ok(false);
    }
    let mut first = [0u8; 9];
    let n = File::open(path)
        .and_then(|mut f| read_up_to(&mut f, &mut first))
        .map_err(|source| io_error(path, source))?;
    Ok(n == 9 && first[8] == b'{')
}

fn strip_prefix(name: &str) -> String {
    let name = name.strip_prefix("module.").unwrap_or(name);
    name.strip_prefix(REFERENCE_PREFIX)
        .unwrap_or(name)
        .to_owned()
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file of `tensors` (f32 or i64, under exactly these keys).
    fn safetensors_file(tensors: &[(&str, Vec<usize>, TensorValues)]) -> tempfile::NamedTempFile {
        let bytes: Vec<(String, StDtype, Vec<usize>, Vec<u8>)> = tensors
            .iter()
            .map(|(k, shape, values)| match values {
                TensorValues::F32(v) => (
                    k.to_string(),
                    StDtype::F32,
                    shape.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                ),
                TensorValues::I64(v) => (
                    k.to_string(),
                    StDtype::I64,
                    shape.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                ),
            })
            .collect();
        let views = bytes.iter().map(|(k, dt, shape, b)| {
            let view = safetensors::tensor::TensorView::new(*dt, shape.clone(), b).unwrap();
            (k.clone(), view)
        });
        let file = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(file.path(), safetensors::serialize(views, None).unwrap()).unwrap();
        file
    }

    #[test]
    fn safetensors_values_are_read_per_key_and_counted() {
        let file = safetensors_file(&[
            (
                "transformerrecurrent.a.weight",
                vec![2, 3],
                TensorValues::F32(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            ),
            (
                "transformerrecurrent.a.index",
                vec![2],
                TensorValues::I64(vec![7, -1]),
            ),
        ]);
        let checkpoint = Checkpoint::open(file.path()).unwrap();
        assert_eq!(checkpoint.len(), 2);
        assert_eq!(checkpoint.shape("a.weight"), Some(&[2, 3][..]));
        assert_eq!(checkpoint.kind("a.index"), Some(TensorKind::Integer));
        assert_eq!(checkpoint.parameter_count(), 6);
        assert_eq!(checkpoint.materialised.load(Ordering::Relaxed), 0);

        let index = checkpoint.read("a.index", &[2]).unwrap();
        assert_eq!(index.values, TensorValues::I64(vec![7, -1]));
        let weight = checkpoint.read("a.weight", &[2, 3]).unwrap();
        assert_eq!(
            weight.values,
            TensorValues::F32(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        );
        assert_eq!(checkpoint.materialised.load(Ordering::Relaxed), 16 + 24);
    }

    #[test]
    fn a_shape_error_comes_before_any_read() {
        let file = safetensors_file(&[("w", vec![4], TensorValues::F32(vec![0.0; 4]))]);
        let checkpoint = Checkpoint::open(file.path()).unwrap();
        let err = checkpoint.read("w", &[2, 2]).unwrap_err();
        assert!(
            matches!(&err, WeightsError::ShapeMismatch { key, expected, found, .. }
                if key == "w" && expected == &vec![2, 2] && found == &vec![4]),
            "{err}"
        );
        let err = checkpoint.read("v", &[4]).unwrap_err();
        assert!(
            matches!(&err, WeightsError::MissingKey { key, .. } if key == "v"),
            "{err}"
        );
        assert_eq!(checkpoint.materialised.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn a_header_past_the_end_of_the_file_is_malformed() {
        let header = r#"{"w":{"dtype":"F32","shape":[3],"data_offsets":[0,12]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0; 8]);
        let file = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(file.path(), bytes).unwrap();
        let err = Checkpoint::open(file.path()).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, WeightsError::Malformed { .. }), "{text}");
        assert!(
            text.contains("`w`") && text.contains("[3]") && text.contains("holds only 8 bytes"),
            "{text}"
        );
        // A range that disagrees with its shape is refused by safetensors' own parser.
        let header = r#"{"w":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0; 8]);
        std::fs::write(file.path(), bytes).unwrap();
        let err = Checkpoint::open(file.path()).unwrap_err();
        assert!(matches!(err, WeightsError::NotACheckpoint { .. }), "{err}");
    }

    #[test]
    fn in_memory_tensors_are_checked_and_not_counted() {
        let mut tensors = BTreeMap::new();
        tensors.insert(
            "a".to_owned(),
            RawTensor {
                shape: vec![2],
                values: TensorValues::F32(vec![1.0, 2.0]),
            },
        );
        let mut checkpoint = Checkpoint::in_memory("<test>", tensors, None);
        assert_eq!(checkpoint.read("a", &[2]).unwrap().shape, vec![2]);
        assert_eq!(checkpoint.materialised.load(Ordering::Relaxed), 0);
        // A caller that edits a shape without the values is told, not obeyed.
        checkpoint.insert(
            "b",
            RawTensor {
                shape: vec![3],
                values: TensorValues::F32(vec![1.0, 2.0]),
            },
        );
        let err = checkpoint.read("b", &[3]).unwrap_err();
        assert!(matches!(err, WeightsError::Malformed { .. }), "{err}");
        assert!(checkpoint.remove("b"));
        assert!(!checkpoint.contains("b"));
    }
}
