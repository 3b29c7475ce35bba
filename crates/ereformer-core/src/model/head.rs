//! The prediction head (architecture §10): LN (eps 1e-6), a 3×3 convolution at 1/4 scale, an
//! align-corners bicubic resize to the input size, then 3×3 + ReLU, 1×1 and a sigmoid.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::LayerNorm;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::Tensor;

use super::grid::Grid;
use super::interpolate::BicubicResize;
use crate::weights::{Result, WeightLoader};

/// Width of the head's hidden maps; fixed in the reference whatever `embed_dim` is.
pub const HEAD_WIDTH: usize = 96;
const HEAD_HIDDEN: usize = 32;

/// Intermediate maps of the head, for inspection.
pub struct HeadOutput {
    pub norm: Tensor<3>,
    pub unflatten: Tensor<4>,
    pub conv2d0: Tensor<4>,
    pub resized: Tensor<4>,
    pub depth: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct Head {
    pub norm: LayerNorm,
    pub conv2d0: Conv2d,
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl Head {
    /// `top` is the state dict's root: the head's keys are `norm.*`, `conv2d0.*`, `head.0.*`,
    /// `head.2.*`.
    pub fn load(top: &WeightLoader, dim: usize) -> Result<Self> {
        Ok(Self {
            norm: top.pp("norm").layer_norm(dim, 1e-6)?,
            conv2d0: top.pp("conv2d0").conv2d([dim, HEAD_WIDTH], 3, 1, 1)?,
            conv1: top
                .pp("head")
                .pp("0")
                .conv2d([HEAD_WIDTH, HEAD_HIDDEN], 3, 1, 1)?,
            conv2: top.pp("head").pp("2").conv2d([HEAD_HIDDEN, 1], 1, 1, 0)?,
        })
    }

    pub fn forward(&self, y: Tensor<3>, grid: Grid, resize: &BicubicResize) -> HeadOutput {
        let [b, _, c] = y.dims();
        let norm = self.norm.forward(y);
        let unflatten = norm.clone().swap_dims(1, 2).reshape([b, c, grid.h, grid.w]);
        let conv2d0 = self.conv2d0.forward(unflatten.clone());
        let resized = resize.forward(conv2d0.clone());
        let depth = sigmoid(
            self.conv2
                .forward(relu(self.conv1.forward(resized.clone()))),
        );
        HeadOutput {
            norm,
            unflatten,
            conv2d0,
            resized,
            depth,
        }
    }
}
