//! Cross-attention skip connection (`CrossSwinBlock`, the `decoder{2,3,4}_query{0,1}`
//! modules; architecture §9): decoder queries attend to the GRViT output in shifted windows.

use burn::module::Module;
use burn::nn::LayerNorm;
use burn::tensor::Tensor;

use super::attention::WindowCrossAttention;
use super::ffn::FeedForward;
use super::grid::WindowLayout;
use crate::weights::{Result, WeightLoader};

#[derive(Module, Debug)]
pub struct CrossSwinBlock {
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub attn: WindowCrossAttention,
    pub norm3: LayerNorm,
    pub ffn: FeedForward,
    pub shifted: bool,
}

impl CrossSwinBlock {
    pub fn load(
        vb: &WeightLoader,
        dim: usize,
        heads: usize,
        window: usize,
        shifted: bool,
    ) -> Result<Self> {
        Ok(Self {
            norm1: vb.pp("norm1").layer_norm(dim, 1e-5)?,
            norm2: vb.pp("norm2").layer_norm(dim, 1e-5)?,
            attn: WindowCrossAttention::load(&vb.pp("attn").pp("w_msa"), dim, heads, window)?,
            norm3: vb.pp("norm3").layer_norm(dim, 1e-5)?,
            ffn: FeedForward::load_swin(vb, dim, 4 * dim)?,
            shifted,
        })
    }

    /// `q` the decoder's map, `g` the GRViT output at the same scale.
    pub fn forward(&self, q: Tensor<3>, g: Tensor<3>, layout: &WindowLayout) -> Tensor<3> {
        let attended =
            self.attn
                .forward(self.norm1.forward(q.clone()), self.norm2.forward(g), layout);
        let q = q + attended;
        q.clone() + self.ffn.forward(self.norm3.forward(q))
    }

    pub fn cache_bias(&mut self) {
        self.attn.bias.cache_bias();
    }
}
