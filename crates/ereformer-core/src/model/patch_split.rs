//! Patch splitting (`PatchSplitting1/2/3`, architecture §8): the decoder's upsampling, a linear
//! increase to 4·Cout followed by the inverse of the merge's 2×2 re-arrangement.
//!
//! The target grid is the encoder's own grid at the finer scale (architecture §8, §11), which
//! equals the reference's `img_size`-derived target wherever the reference runs.

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::Tensor;

use super::grid::SplitLayout;
use crate::weights::{Result, WeightLoader};

#[derive(Module, Debug)]
pub struct PatchSplitting {
    pub increase: Linear,
    pub norm: LayerNorm,
}

impl PatchSplitting {
    pub fn load(vb: &WeightLoader, dim_in: usize, dim_out: usize) -> Result<Self> {
        Ok(Self {
            increase: vb.pp("increase").linear(dim_in, 4 * dim_out, false)?,
            norm: vb.pp("norm").layer_norm(dim_out, 1e-5)?,
        })
    }

    /// `[B, h·w, Cin]` → `[B, th·tw, Cout]`; positions with no source (odd targets) are zero
    /// before the norm, so they come out as the norm's β (quirk 4).
    pub fn forward(&self, x: Tensor<3>, layout: &SplitLayout) -> Tensor<3> {
        self.norm.forward(layout.scatter(self.increase.forward(x)))
    }
}
