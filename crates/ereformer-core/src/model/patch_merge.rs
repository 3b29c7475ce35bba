//! Patch merging (`SwinTransformer.stages.i.downsample`, architecture §4.3): 2×2 neighbourhoods
//! concatenated channel-major (`nn.Unfold` order), layer-normed and reduced to 2C.

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;

use super::grid::MergeLayout;
use crate::weights::{Result, WeightLoader};

#[derive(Module, Debug)]
pub struct PatchMerging {
    pub norm: LayerNorm,
    pub reduction: Linear,
}

impl PatchMerging {
    pub fn load(vb: &WeightLoader, dim: usize) -> Result<Self> {
        Ok(Self {
            norm: vb.pp("norm").layer_norm(4 * dim, 1e-5)?,
            reduction: vb.pp("reduction").linear(4 * dim, 2 * dim, false)?,
        })
    }

    /// `[B, h·w, C]` → `[B, ceil(h/2)·ceil(w/2), 2C]`.
    pub fn forward(&self, x: Tensor<3>, layout: &MergeLayout) -> Tensor<3> {
        self.reduction.forward(self.norm.forward(layout.gather(x)))
    }
}
