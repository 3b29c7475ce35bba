//! Swin Transformer block (mmseg `SwinBlock`, architecture §4.2): the encoder's
//! `stages.i.blocks.j`, the bottleneck `resblock_*` and every `decoder*_block*`.

use burn::module::Module;
use burn::nn::LayerNorm;
use burn::tensor::Tensor;

use super::attention::WindowSelfAttention;
use super::ffn::FeedForward;
use super::grid::WindowLayout;
use crate::weights::{Result, WeightLoader};

/// `x + W-MSA(LN1(x))`, then `x + FFN(LN2(x))`; shifted when `shifted` (architecture §4.2).
#[derive(Module, Debug)]
pub struct SwinBlock {
    pub norm1: LayerNorm,
    pub attn: WindowSelfAttention,
    pub norm2: LayerNorm,
    pub ffn: FeedForward,
    pub shifted: bool,
}

impl SwinBlock {
    pub fn load(
        vb: &WeightLoader,
        dim: usize,
        heads: usize,
        window: usize,
        ffn_hidden: usize,
        shifted: bool,
    ) -> Result<Self> {
        Ok(Self {
            norm1: vb.pp("norm1").layer_norm(dim, 1e-5)?,
            attn: WindowSelfAttention::load(&vb.pp("attn").pp("w_msa"), dim, heads, window)?,
            norm2: vb.pp("norm2").layer_norm(dim, 1e-5)?,
            ffn: FeedForward::load_swin(vb, dim, ffn_hidden)?,
            shifted,
        })
    }

    /// `layout` must be the grid's shifted layout when `self.shifted`, else the unshifted one.
    pub fn forward(&self, x: Tensor<3>, layout: &WindowLayout) -> Tensor<3> {
        let x = x.clone() + self.attn.forward(self.norm1.forward(x), layout);
        x.clone() + self.ffn.forward(self.norm2.forward(x))
    }

    pub fn cache_bias(&mut self) {
        self.attn.bias.cache_bias();
    }
}
