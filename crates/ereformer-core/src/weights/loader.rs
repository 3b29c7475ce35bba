//! Handing a checkpoint's tensors to the network's constructors, key by key.

use std::cell::RefCell;
use std::collections::BTreeSet;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};

use super::{Checkpoint, Result, TensorValues, WeightsError};

/// Gives out a checkpoint's tensors by key with their shapes checked, and remembers which
/// keys were taken so that [`WeightLoader::finish`] can reject a checkpoint with tensors the
/// model does not use (the reference loads strictly).
///
/// `prefix` scopes keys the way the state dict nests them (`pp("GRViT_0").pp("norm1")`), so
/// every constructor names exactly the keys of the reference (spec §12).
pub struct WeightLoader<'a> {
    checkpoint: &'a Checkpoint,
    device: Device,
    prefix: String,
    used: &'a RefCell<BTreeSet<String>>,
}

impl<'a> WeightLoader<'a> {
    /// Call [`WeightLoader::with`] to get a loader; `used` collects the keys taken.
    fn new(checkpoint: &'a Checkpoint, device: Device, used: &'a RefCell<BTreeSet<String>>) -> Self {
        Self {
            checkpoint,
            device,
            prefix: String::new(),
            used,
        }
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
        let loader = WeightLoader::new(checkpoint, device.clone(), &used);
        let built = build(&loader)?;
        let used = used.into_inner();
        let unexpected: Vec<String> = checkpoint
            .tensors
            .iter()
            .filter(|(k, t)| !used.contains(*k) && matches!(t.values, TensorValues::F32(_)))
            .map(|(k, t)| format!("{k} {:?}", t.shape))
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
            checkpoint: self.checkpoint,
            device: self.device.clone(),
            prefix: if self.prefix.is_empty() {
                name.to_owned()
            } else {
                format!("{}.{}", self.prefix, name)
            },
            used: self.used,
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

    /// The values of `name`, which must have exactly `shape`.
    pub fn values(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let key = self.key(name);
        let path = || self.checkpoint.path.clone();
        let raw = self
            .checkpoint
            .tensors
            .get(&key)
            .ok_or_else(|| WeightsError::MissingKey {
                path: path(),
                key: key.clone(),
                expected: shape.to_vec(),
            })?;
        if raw.shape != shape {
            return Err(WeightsError::ShapeMismatch {
                path: path(),
                key,
                expected: shape.to_vec(),
                found: raw.shape.clone(),
            });
        }
        let TensorValues::F32(values) = &raw.values else {
            return Err(WeightsError::BadValue {
                path: path(),
                key,
                expected: "floating-point values".into(),
                found: "integers".into(),
            });
        };
        self.used.borrow_mut().insert(key);
        Ok(values.clone())
    }

    /// A parameter tensor of rank `D`.
    pub fn tensor<const D: usize>(&self, name: &str, shape: [usize; D]) -> Result<Tensor<D>> {
        let values = self.values(name, &shape)?;
        Ok(Tensor::from_data(TensorData::new(values, shape), &self.device))
    }

    pub fn param<const D: usize>(&self, name: &str, shape: [usize; D]) -> Result<Param<Tensor<D>>> {
        Ok(Param::from_tensor(self.tensor(name, shape)?))
    }

    /// `Linear(d_in → d_out)` from `weight [d_out, d_in]` (PyTorch layout) and `bias [d_out]`.
    pub fn linear(&self, d_in: usize, d_out: usize, bias: bool) -> Result<Linear> {
        let weight = self.tensor("weight", [d_out, d_in])?;
        let bias = if bias {
            Some(self.param("bias", [d_out])?)
        } else {
            None
        };
        // burn stores `[d_in, d_out]` so that forward is `x · W`.
        let mut linear = LinearConfig::new(d_in, d_out).with_bias(false).init(&self.device);
        linear.weight = Param::from_tensor(weight.transpose());
        linear.bias = bias;
        Ok(linear)
    }

    pub fn layer_norm(&self, dim: usize, eps: f64) -> Result<LayerNorm> {
        let mut norm = LayerNormConfig::new(dim).with_epsilon(eps).init(&self.device);
        norm.gamma = self.param("weight", [dim])?;
        norm.beta = Some(self.param("bias", [dim])?);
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
            .with_padding(PaddingConfig2d::Explicit(padding, padding, padding, padding))
            .init(&self.device);
        conv.weight = self.param("weight", [c_out, c_in, kernel, kernel])?;
        conv.bias = Some(self.param("bias", [c_out])?);
        Ok(conv)
    }

    /// Checks an int64 index buffer against the values the model derives, when present.
    pub fn check_index(&self, name: &str, shape: &[usize], expected: &[i64]) -> Result<()> {
        let key = self.key(name);
        let Some(raw) = self.checkpoint.tensors.get(&key) else {
            return Ok(());
        };
        let path = || self.checkpoint.path.clone();
        if raw.shape != shape {
            return Err(WeightsError::ShapeMismatch {
                path: path(),
                key,
                expected: shape.to_vec(),
                found: raw.shape.clone(),
            });
        }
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

    /// The shape of `name` below the prefix, if present (to derive hyper-parameters).
    pub fn shape_of(&self, name: &str) -> Option<&'a [usize]> {
        self.checkpoint.shape(&self.key(name))
    }
}
