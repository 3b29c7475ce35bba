//! The prediction head (architecture §10): LN (eps 1e-6), a 3×3 convolution at 1/4 scale, an
//! align-corners bicubic resize to the input size, then 3×3 + ReLU, 1×1 and a sigmoid.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::LayerNorm;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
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

/// A window of the full-resolution depth map: rows `row0..row0 + height`, columns
/// `col0..col0 + width`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelWindow {
    pub row0: usize,
    pub col0: usize,
    pub height: usize,
    pub width: usize,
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

    /// The depth of one window per batch item, `[B, 1, h, w]` (all windows of one size), equal
    /// to those windows of [`Head::forward`]'s depth: the full-resolution part of the head, the
    /// resize and the two convolutions that make most of the network's work at a sensor's size,
    /// runs on the window and a one-pixel border only (zeros beyond the map's edges, as the
    /// 3×3 convolution's padding), not on the whole map. For training on whole frames with the
    /// loss on a window of each.
    pub fn forward_window(
        &self,
        y: Tensor<3>,
        grid: Grid,
        resize: &BicubicResize,
        windows: &[PixelWindow],
    ) -> Tensor<4> {
        let [b, _, c] = y.dims();
        assert_eq!(windows.len(), b, "one window per batch item");
        let unflatten = self
            .norm
            .forward(y)
            .swap_dims(1, 2)
            .reshape([b, c, grid.h, grid.w]);
        let conv2d0 = self.conv2d0.forward(unflatten);
        let [_, c0, h0, w0] = conv2d0.dims();
        // The 3×3 convolution's zero padding is in the window's border rows and columns.
        let unpadded = ConvOptions::new([1, 1], [0, 0], [1, 1], 1);
        let depth = windows
            .iter()
            .enumerate()
            .map(|(i, win)| {
                let (r, k) = (win.row0 as isize, win.col0 as isize);
                let resized = resize.forward_window(
                    conv2d0.clone().slice([i..i + 1, 0..c0, 0..h0, 0..w0]),
                    r - 1..r + win.height as isize + 1,
                    k - 1..k + win.width as isize + 1,
                );
                let hidden = conv2d(
                    resized,
                    self.conv1.weight.val(),
                    self.conv1.bias.as_ref().map(|p| p.val()),
                    unpadded.clone(),
                );
                sigmoid(self.conv2.forward(relu(hidden)))
            })
            .collect();
        Tensor::cat(depth, 0)
    }
}
