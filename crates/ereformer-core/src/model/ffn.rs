//! The two-layer GELU feed-forward network of every transformer block (architecture §2, §4.2).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::gelu;
use burn::tensor::Tensor;

use crate::weights::{Result, WeightLoader};

/// `fc2(GELU(fc1(x)))` with the exact (erf) GELU; dropout is identity at inference.
#[derive(Module, Debug)]
pub struct FeedForward {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl FeedForward {
    /// `fc1` and `fc2` are loaded from the two given scopes: Swin blocks name them
    /// `ffn.layers.0.0` / `ffn.layers.1`, GRViT `mlp.fc1` / `mlp.fc2`.
    pub fn load(fc1: &WeightLoader, fc2: &WeightLoader, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fc1: fc1.linear(dim, hidden, true)?,
            fc2: fc2.linear(hidden, dim, true)?,
        })
    }

    /// Swin's naming (`ffn.layers.0.0`, `ffn.layers.1`).
    pub fn load_swin(vb: &WeightLoader, dim: usize, hidden: usize) -> Result<Self> {
        let ffn = vb.pp("ffn").pp("layers");
        Self::load(&ffn.pp("0").pp("0"), &ffn.pp("1"), dim, hidden)
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }
}
