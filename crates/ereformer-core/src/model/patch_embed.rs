//! Patch embedding (`SwinTransformer.patch_embed`, architecture §4.1): a 4×4 stride-4 convolution
//! over the zero-padded input, flattened to tokens and layer-normed.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::LayerNorm;
use burn::tensor::Tensor;

use crate::weights::{Result, WeightLoader};

#[derive(Module, Debug)]
pub struct PatchEmbed {
    pub projection: Conv2d,
    pub norm: LayerNorm,
}

impl PatchEmbed {
    pub fn load(vb: &WeightLoader, in_chans: usize, dim: usize) -> Result<Self> {
        Ok(Self {
            projection: vb.pp("projection").conv2d([in_chans, dim], 4, 4, 0)?,
            norm: vb.pp("norm").layer_norm(dim, 1e-5)?,
        })
    }

    /// `[B, Cin, H, W]` → `[B, ceil(H/4)·ceil(W/4), C0]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, c, h, w] = x.dims();
        let (hp, wp) = (h.div_ceil(4) * 4, w.div_ceil(4) * 4);
        // Zero padding at the bottom and right only, to whole patches.
        let x = if (hp, wp) != (h, w) {
            let padded = Tensor::zeros([b, c, hp, wp], &x.device());
            padded.slice_assign([0..b, 0..c, 0..h, 0..w], x)
        } else {
            x
        };
        let y = self.projection.forward(x);
        let [b, d, gh, gw] = y.dims();
        let tokens = y.reshape([b, d, gh * gw]).swap_dims(1, 2);
        self.norm.forward(tokens)
    }
}
