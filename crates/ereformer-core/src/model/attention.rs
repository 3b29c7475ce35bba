//! Window multi-head attention with relative position bias: the self-attention of Swin blocks
//! (`attn.w_msa.qkv`) and the cross-attention of CASC blocks (`attn.w_msa.q` / `kv`)
//! (architecture §4.2, §9).

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::softmax;
use burn::tensor::{Int, Tensor, TensorData};

use super::grid::{relative_position_index, WindowLayout};
use crate::weights::{Init, Result, WeightLoader};

/// The learnt `[(2ws−1)², heads]` bias table, expanded once to `[heads, ws², ws²]`.
#[derive(Module, Debug)]
pub struct RelativePositionBias {
    pub relative_position_bias_table: Param<Tensor<2>>,
    pub window: usize,
    /// The expanded bias, cached for inference by [`RelativePositionBias::cache_bias`]; training
    /// leaves it empty so that gradients reach the table.
    #[module(skip)]
    frozen: Option<Tensor<3>>,
}

impl RelativePositionBias {
    pub fn load(vb: &WeightLoader, window: usize, heads: usize) -> Result<Self> {
        let t = (2 * window - 1) * (2 * window - 1);
        let m = window * window;
        vb.check_index(
            "relative_position_index",
            &[m, m],
            &relative_position_index(window),
        )?;
        Ok(Self {
            relative_position_bias_table: vb.param(
                "relative_position_bias_table",
                [t, heads],
                Init::TruncNormal(0.02),
            )?,
            window,
            frozen: None,
        })
    }

    /// `[heads, ws², ws²]`.
    pub fn bias(&self) -> Tensor<3> {
        if let Some(frozen) = &self.frozen {
            return frozen.clone();
        }
        let table = self.relative_position_bias_table.val();
        let [_, heads] = table.dims();
        let m = self.window * self.window;
        let index = relative_position_index(self.window);
        let index = Tensor::<1, Int>::from_data(TensorData::new(index, [m * m]), &table.device());
        table
            .select(0, index)
            .reshape([m, m, heads])
            .permute([2, 0, 1])
    }

    /// Computes the expanded bias once; it no longer follows the table afterwards.
    pub fn cache_bias(&mut self) {
        self.frozen = None;
        self.frozen = Some(self.bias());
    }
}

/// `softmax(q·d^−½·kᵀ + bias (+ mask)) · v` per window and head; inputs `[B·nW, ws², C]`.
pub fn windowed_attention(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    bias: Tensor<3>,
    mask: Option<&Tensor<3>>,
) -> Tensor<3> {
    let [bw, m, c] = q.dims();
    let d = c / heads;
    let split = |t: Tensor<3>| t.reshape([bw, m, heads, d]).swap_dims(1, 2);
    let q = split(q).mul_scalar((d as f64).powf(-0.5));
    let (k, v) = (split(k), split(v));
    let mut logits = q.matmul(k.swap_dims(2, 3)) + bias.unsqueeze::<4>();
    if let Some(mask) = mask {
        let nw = mask.dims()[0];
        logits = (logits.reshape([bw / nw, nw, heads, m, m])
            + mask.clone().reshape([1, nw, 1, m, m]))
        .reshape([bw, heads, m, m]);
    }
    softmax(logits, 3)
        .matmul(v)
        .swap_dims(1, 2)
        .reshape([bw, m, c])
}

/// Swin's shifted-window self-attention (`attn.w_msa`).
#[derive(Module, Debug)]
pub struct WindowSelfAttention {
    pub qkv: Linear,
    pub proj: Linear,
    pub bias: RelativePositionBias,
    pub heads: usize,
}

impl WindowSelfAttention {
    pub fn load(vb: &WeightLoader, dim: usize, heads: usize, window: usize) -> Result<Self> {
        Ok(Self {
            qkv: vb.pp("qkv").linear(dim, 3 * dim, true)?,
            proj: vb.pp("proj").linear(dim, dim, true)?,
            bias: RelativePositionBias::load(vb, window, heads)?,
            heads,
        })
    }

    /// `t` is the normed `[B, N, C]` map; returns the attention output on the same grid.
    pub fn forward(&self, t: Tensor<3>, layout: &WindowLayout) -> Tensor<3> {
        let c = t.dims()[2];
        let qkv = self.qkv.forward(layout.partition(t));
        let q = qkv.clone().narrow(2, 0, c);
        let k = qkv.clone().narrow(2, c, c);
        let v = qkv.narrow(2, 2 * c, c);
        let o = windowed_attention(q, k, v, self.heads, self.bias.bias(), layout.mask.as_ref());
        layout.reverse(self.proj.forward(o))
    }
}

/// CASC's cross-attention (`attn.w_msa` with `q` and `kv`): queries from the decoder, keys
/// and values from the GRViT output, both windowed and shifted alike (architecture §9).
#[derive(Module, Debug)]
pub struct WindowCrossAttention {
    pub q: Linear,
    pub kv: Linear,
    pub proj: Linear,
    pub bias: RelativePositionBias,
    pub heads: usize,
}

impl WindowCrossAttention {
    pub fn load(vb: &WeightLoader, dim: usize, heads: usize, window: usize) -> Result<Self> {
        Ok(Self {
            q: vb.pp("q").linear(dim, dim, true)?,
            kv: vb.pp("kv").linear(dim, 2 * dim, true)?,
            proj: vb.pp("proj").linear(dim, dim, true)?,
            bias: RelativePositionBias::load(vb, window, heads)?,
            heads,
        })
    }

    pub fn forward(&self, t_query: Tensor<3>, t_kv: Tensor<3>, layout: &WindowLayout) -> Tensor<3> {
        let c = t_query.dims()[2];
        let q = self.q.forward(layout.partition(t_query));
        let kv = self.kv.forward(layout.partition(t_kv));
        let k = kv.clone().narrow(2, 0, c);
        let v = kv.narrow(2, c, c);
        let o = windowed_attention(q, k, v, self.heads, self.bias.bias(), layout.mask.as_ref());
        layout.reverse(self.proj.forward(o))
    }
}
