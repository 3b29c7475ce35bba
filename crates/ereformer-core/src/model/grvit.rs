//! Gate Recurrent ViT unit (`GRViT_i`, architecture §6): linear attention over the current features
//! and the carried state, a sigmoid update gate producing the next state, and an MLP.
//!
//! The reference computes `(φ(q)·φ(k)ᵀ)·v` with an N×N matrix; nothing non-linear sits between
//! the products, so this computes `φ(q)·(φ(k)ᵀ·v)` instead: `[heads, d, d]` in the middle,
//! `4·N·C·d` FLOP instead of `4·N²·C`, and no N×N buffer at any resolution.

use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use burn::tensor::activation::{elu, sigmoid};
use burn::tensor::Tensor;

use super::ffn::FeedForward;
use crate::weights::{Result, WeightLoader};

/// What one GRViT call produces.
#[derive(Debug, Clone)]
pub struct GrvitOutput {
    /// The unit's output, fed to the decoder.
    pub out: Tensor<3>,
    /// The next recurrent state s'.
    pub state: Tensor<3>,
    /// The projected attention `a` (kept for inspection and parity tests).
    pub attn: Tensor<3>,
}

#[derive(Module, Debug)]
pub struct Grvit {
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub qkv_input: Linear,
    pub qkv_state: Linear,
    pub proj: Linear,
    pub norm3: LayerNorm,
    pub update_gate: Linear,
    pub mlp: FeedForward,
    pub heads: usize,
}

/// φ(x) = ELU(x) + 1.
fn phi<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    elu(x, 1.0).add_scalar(1.0)
}

impl Grvit {
    pub fn load(vb: &WeightLoader, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            norm1: vb.pp("norm1").layer_norm(dim, 1e-5)?,
            norm2: vb.pp("norm2").layer_norm(dim, 1e-5)?,
            qkv_input: vb.pp("qkv_input").linear(dim, 3 * dim, false)?,
            qkv_state: vb.pp("qkv_state").linear(dim, 3 * dim, false)?,
            proj: vb.pp("proj").linear(dim, dim, true)?,
            norm3: vb.pp("norm3").layer_norm(dim, 1e-5)?,
            update_gate: vb.pp("update_gate").linear(2 * dim, dim, true)?,
            mlp: FeedForward::load(
                &vb.pp("mlp").pp("fc1"),
                &vb.pp("mlp").pp("fc2"),
                dim,
                2 * dim,
            )?,
            heads,
        })
    }

    /// `x` the normed encoder output `[B, N, C]`, `state` the previous s' (None = zeros, the
    /// first step after a reset), `pos` the position embedding resized to the grid `[1, N, C]`.
    pub fn forward(&self, x: Tensor<3>, state: Option<Tensor<3>>, pos: &Tensor<3>) -> GrvitOutput {
        let [b, n, c] = x.dims();
        let (heads, d) = (self.heads, c / self.heads);
        let s = state.unwrap_or_else(|| Tensor::zeros([b, n, c], &x.device()));
        let xp = x.clone() + pos.clone();
        let qkv = self.qkv_input.forward(self.norm1.forward(xp.clone()))
            + self.qkv_state.forward(self.norm2.forward(s.clone()));
        let split = |t: Tensor<3>| t.reshape([b, n, heads, d]).swap_dims(1, 2);
        let q = split(qkv.clone().narrow(2, 0, c));
        let k = split(qkv.clone().narrow(2, c, c));
        let v = split(qkv.narrow(2, 2 * c, c));
        // Un-normalised linear attention without scale or softmax (quirk 2), associatively.
        let kv = phi(k).swap_dims(2, 3).matmul(v);
        let o = phi(q).matmul(kv).swap_dims(1, 2).reshape([b, n, c]);
        let a = self.proj.forward(o);
        let out = xp + a.clone();
        // The gate sees the features without the position embedding, x first.
        let u = sigmoid(self.update_gate.forward(Tensor::cat(vec![x, s.clone()], 2)));
        let state = s * (u.clone().neg().add_scalar(1.0)) + a.clone() * u;
        let out = out.clone() + self.mlp.forward(self.norm3.forward(out));
        GrvitOutput {
            out,
            state,
            attn: a,
        }
    }
}
