//! Handing a checkpoint's tensors to the network's constructors, key by key.

use std::cell::RefCell;
use std::collections::BTreeSet;

use burn::module::{Param, ParamId};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};

use super::init::{Init, Initializer};
use super::{Checkpoint, RawTensor, Result, TensorKind, TensorValues, WeightsError};

/// Where a loader's tensors come from.
#[derive(Clone, Copy)]
enum Source<'a> {
    /// A file's tensors, checked against the model's shapes.
    Checkpoint(&'a Checkpoint),
    /// Freshly drawn values (a preset with random weights), recorded as they are drawn.
    Init(&'a RefCell<Initializer>),
}

/// How a built parameter relates to its checkpoint tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParamLayout {
    /// Stored as in the checkpoint.
    Plain,
    /// A Linear weight: burn keeps `[in, out]`, the checkpoint `[out, in]`.
    Transposed,
    /// An int64 index buffer the model derives (not a parameter): its shape and values.
    Index(Vec<usize>, Vec<i64>),
}

/// One checkpoint key the network was built from, so that the trained parameters can be
/// written back under the reference's keys ([`crate::model::Ereformer::export`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamEntry {
    pub key: String,
    pub layout: ParamLayout,
}

/// The parameter id of the tensor stored under `key`: derived from the key (FNV-1a), not drawn,
/// so that an optimiser state saved by one process (keyed by parameter id) applies to the same
/// network loaded again by another (`ereformer train --resume`).
pub fn param_id_for(key: &str) -> ParamId {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    ParamId::from(h)
}

/// Gives out a checkpoint's tensors by key with their shapes checked, and remembers which
/// keys were taken so that [`WeightLoader::finish`] can reject a checkpoint with tensors the
/// model does not use (the reference loads strictly).
///
/// `prefix` scopes keys the way the state dict nests them (`pp("GRViT_0").pp("norm1")`), so
/// every constructor names exactly the keys of the reference (architecture §12).
pub struct WeightLoader<'a> {
    source: Source<'a>,
    device: Device,
    prefix: String,
    used: &'a RefCell<BTreeSet<String>>,
    built: &'a RefCell<Vec<ParamEntry>>,
}

impl<'a> WeightLoader<'a> {
    fn root(
        source: Source<'a>,
        device: Device,
        used: &'a RefCell<BTreeSet<String>>,
        built: &'a RefCell<Vec<ParamEntry>>,
    ) -> Self {
        Self {
            source,
            device,
            prefix: String::new(),
            used,
            built,
        }
    }

    /// Every key built so far, in build order.
    pub fn built(&self) -> Vec<ParamEntry> {
        self.built.borrow().clone()
    }

    fn note(&self, key: String, layout: ParamLayout) {
        self.built.borrow_mut().push(ParamEntry { key, layout });
    }

    /// A trainable parameter holding `tensor`, identified by its key.
    fn keyed_param<const D: usize>(
        &self,
        key: String,
        tensor: Tensor<D>,
        layout: ParamLayout,
    ) -> Param<Tensor<D>> {
        // `from_tensor` marks the parameter trainable; only its id is replaced.
        let (_, tensor, mapper) = Param::from_tensor(tensor).consume();
        let param = Param::from_mapped_value(param_id_for(&key), tensor, mapper);
        self.note(key, layout);
        param
    }

    /// Runs `build` with a loader that draws every tensor afresh (reference-style
    /// initialisation, seeded), and returns what was built with the drawn tensors as a
    /// checkpoint that can be saved and loaded again.
    pub fn initialize<T>(
        seed: u64,
        device: &Device,
        build: impl FnOnce(&WeightLoader<'_>) -> Result<T>,
    ) -> Result<(T, std::collections::BTreeMap<String, RawTensor>)> {
        let used = RefCell::new(BTreeSet::new());
        let built = RefCell::new(Vec::new());
        let init = RefCell::new(Initializer::new(seed));
        let loader = WeightLoader::root(Source::Init(&init), device.clone(), &used, &built);
        let built = build(&loader)?;
        Ok((built, init.into_inner().into_tensors()))
    }

    /// Runs `build` with a loader over `checkpoint`, then checks that every floating-point
    /// tensor was used. Index buffers (`relative_position_index`) may be left untaken: they
    /// are derived, and [`WeightLoader::check_index`] verifies them where the model wants to.
    pub fn with<T>(
        checkpoint: &'a Checkpoint,
        device: &Device,
        build: impl FnOnce(&WeightLoader<'_>) -> Result<T>,
    ) -> Result<T> {
        let used = RefCell::new(BTreeSet::new());
        let built = RefCell::new(Vec::new());
        let loader = WeightLoader::root(
            Source::Checkpoint(checkpoint),
            device.clone(),
            &used,
            &built,
        );
        let built = build(&loader)?;
        let used = used.into_inner();
        // Judged by the shapes and kinds the file declares: an unused tensor is never read.
        let unexpected: Vec<String> = checkpoint
            .keys()
            .filter(|k| !used.contains(*k) && checkpoint.kind(k) == Some(TensorKind::Float))
            .map(|k| format!("{k} {:?}", checkpoint.shape(k).unwrap_or_default()))
            .collect();
        if !unexpected.is_empty() {
            return Err(WeightsError::UnexpectedKeys {
                path: checkpoint.path.clone(),
                count: unexpected.len(),
                keys: unexpected.into_iter().take(12).collect(),
            });
        }
        Ok(built)
    }

    /// A loader whose keys start with `name.` below the current prefix.
    pub fn pp(&self, name: impl AsRef<str>) -> WeightLoader<'a> {
        let name = name.as_ref();
        WeightLoader {
            source: self.source,
            device: self.device.clone(),
            prefix: if self.prefix.is_empty() {
                name.to_owned()
            } else {
                format!("{}.{}", self.prefix, name)
            },
            used: self.used,
            built: self.built,
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_owned()
        } else {
            format!("{}.{}", self.prefix, name)
        }
    }

    /// The values of `name`, which must have exactly `shape`; `init` says how to draw them
    /// when the loader initialises instead of reading.
    pub fn values(&self, name: &str, shape: &[usize], init: Init) -> Result<Vec<f32>> {
        let key = self.key(name);
        let checkpoint = match self.source {
            Source::Checkpoint(c) => c,
            Source::Init(initializer) => {
                self.used.borrow_mut().insert(key.clone());
                return Ok(initializer.borrow_mut().draw(key, shape, init));
            }
        };
        // Shape first, values after: a tensor is read only at the shape the model expects.
        let raw = checkpoint.read(&key, shape)?;
        let TensorValues::F32(values) = raw.values else {
            return Err(WeightsError::BadValue {
                path: checkpoint.path.clone(),
                key,
                expected: "floating-point values".into(),
                found: "integers".into(),
            });
        };
        self.used.borrow_mut().insert(key);
        Ok(values)
    }

    /// A parameter tensor of rank `D`.
    pub fn tensor<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Tensor<D>> {
        let values = self.values(name, &shape, init)?;
        Ok(Tensor::from_data(
            TensorData::new(values, shape),
            &self.device,
        ))
    }

    pub fn param<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Param<Tensor<D>>> {
        let tensor = self.tensor(name, shape, init)?;
        Ok(self.keyed_param(self.key(name), tensor, ParamLayout::Plain))
    }

    /// `Linear(d_in → d_out)` from `weight [d_out, d_in]` (PyTorch layout) and `bias [d_out]`.
    pub fn linear(&self, d_in: usize, d_out: usize, bias: bool) -> Result<Linear> {
        // PyTorch's default Linear weights (the reference's own init leaves them, architecture
        // §15.7), biases zeroed by its `init_weights()`.
        let weight = self.tensor("weight", [d_out, d_in], Init::fan_in_uniform(d_in))?;
        let bias = if bias {
            Some(self.param("bias", [d_out], Init::Zeros)?)
        } else {
            None
        };
        // burn stores `[d_in, d_out]` so that forward is `x · W`.
        let mut linear = LinearConfig::new(d_in, d_out)
            .with_bias(false)
            .init(&self.device);
        linear.weight = self.keyed_param(
            self.key("weight"),
            weight.transpose(),
            ParamLayout::Transposed,
        );
        linear.bias = bias;
        Ok(linear)
    }

    pub fn layer_norm(&self, dim: usize, eps: f64) -> Result<LayerNorm> {
        let mut norm = LayerNormConfig::new(dim)
            .with_epsilon(eps)
            .init(&self.device);
        norm.gamma = self.param("weight", [dim], Init::Ones)?;
        norm.beta = Some(self.param("bias", [dim], Init::Zeros)?);
        Ok(norm)
    }

    /// A square-kernel `Conv2d` with bias, `weight [out, in, k, k]`.
    pub fn conv2d(
        &self,
        channels: [usize; 2],
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Conv2d> {
        let [c_in, c_out] = channels;
        let mut conv = Conv2dConfig::new(channels, [kernel, kernel])
            .with_stride([stride, stride])
            .with_padding(PaddingConfig2d::Explicit(
                padding, padding, padding, padding,
            ))
            .init(&self.device);
        let fan_in = c_in * kernel * kernel;
        conv.weight = self.param(
            "weight",
            [c_out, c_in, kernel, kernel],
            Init::fan_in_uniform(fan_in),
        )?;
        conv.bias = Some(self.param("bias", [c_out], Init::fan_in_uniform(fan_in))?);
        Ok(conv)
    }

    /// Checks an int64 index buffer against the values the model derives, when present.
    pub fn check_index(&self, name: &str, shape: &[usize], expected: &[i64]) -> Result<()> {
        let key = self.key(name);
        let checkpoint = match self.source {
            Source::Checkpoint(c) => c,
            Source::Init(initializer) => {
                // Written out like the reference's buffer so the file loads there too.
                initializer
                    .borrow_mut()
                    .record_index(key.clone(), shape, expected);
                self.note(key, ParamLayout::Index(shape.to_vec(), expected.to_vec()));
                return Ok(());
            }
        };
        self.note(
            key.clone(),
            ParamLayout::Index(shape.to_vec(), expected.to_vec()),
        );
        if !checkpoint.contains(&key) {
            return Ok(());
        }
        let raw = checkpoint.read(&key, shape)?;
        let path = || checkpoint.path.clone();
        let ok = match &raw.values {
            TensorValues::I64(v) => v.as_slice() == expected,
            TensorValues::F32(v) => v.iter().zip(expected).all(|(a, b)| *a as i64 == *b),
        };
        if !ok {
            return Err(WeightsError::BadValue {
                path: path(),
                key,
                expected: "the relative position index of a square window".into(),
                found: "other values".into(),
            });
        }
        self.used.borrow_mut().insert(key);
        Ok(())
    }
}
