//! The network's parameters copied out of a loaded burn [`Ereformer`] into host buffers, laid
//! out as the native kernels want them (no second weight loader: every value is read from the
//! burn modules with `.val().to_data()`).

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::nn::{LayerNorm, Linear as BurnLinear};
use burn::tensor::Tensor;

use super::attention::expand_bias;
use super::gemm::{Linear, PackedB};
use super::kernels::LnParams;
use crate::model::attention::RelativePositionBias;
use crate::model::ereformer::Ereformer;
use crate::model::ffn::FeedForward;
use crate::model::plan::BlockId;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 parameter")
}

fn param<const D: usize>(p: &Param<Tensor<D>>) -> Vec<f32> {
    values(p.val())
}

pub fn layer_norm(ln: &LayerNorm, eps: f32) -> LnParams {
    let gamma = param(&ln.gamma);
    let beta = ln
        .beta
        .as_ref()
        .map(param)
        .unwrap_or_else(|| vec![0.0; gamma.len()]);
    LnParams { gamma, beta, eps }
}

pub fn linear(l: &BurnLinear) -> Linear {
    linear_in_parts(l, 1)
}

/// A linear layer applied to its input as `parts` equal products (the GRViT gate's `[x ; s]`).
pub fn linear_in_parts(l: &BurnLinear, parts: usize) -> Linear {
    let [d_in, d_out] = l.weight.val().dims();
    Linear::with_segments(
        param(&l.weight),
        l.bias.as_ref().map(param),
        d_in,
        d_out,
        d_in / parts,
    )
}

/// A 3×3 (or k×k) convolution as one `[cin, cout]` matrix per tap, taps row-major.
#[derive(Debug, Clone)]
pub struct ConvTaps {
    /// `[k·k, cin, cout]`: tap `t` is a `[cin, cout]` right-hand operand.
    pub taps: Vec<f32>,
    /// The same taps stacked as one pre-packed `[k·k·cin, cout]` operand (the head's
    /// convolutions are small: the second copy costs a few hundred kB).
    pub packed: PackedB,
    pub bias: Vec<f32>,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
}

pub fn conv_taps(conv: &Conv2d) -> ConvTaps {
    let [cout, cin, kh, kw] = conv.weight.val().dims();
    assert_eq!(kh, kw, "square kernels only");
    let w = param(&conv.weight);
    let mut taps = vec![0.0; kh * kw * cin * cout];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..kh * kw {
                taps[(t * cin + ci) * cout + co] = w[(co * cin + ci) * kh * kw + t];
            }
        }
    }
    let bias = conv
        .bias
        .as_ref()
        .map(param)
        .unwrap_or_else(|| vec![0.0; cout]);
    ConvTaps {
        // 3×3 kernels run as nine shifted products (`head::conv3x3_tiled`), on the tile unit
        // where there is one.
        packed: if kh == 3 {
            PackedB::for_convolution(&taps, kh * kw * cin, cout, cin)
        } else {
            PackedB::new(&taps, kh * kw * cin, cout)
        },
        taps,
        bias,
        cin,
        cout,
        k: kh,
    }
}

#[derive(Debug, Clone)]
pub struct Ffn {
    pub fc1: Linear,
    pub fc2: Linear,
}

fn ffn(f: &FeedForward) -> Ffn {
    Ffn {
        fc1: linear(&f.fc1),
        fc2: linear(&f.fc2),
    }
}

fn bias(b: &RelativePositionBias, heads: usize) -> Vec<f32> {
    expand_bias(&param(&b.relative_position_bias_table), heads, b.window)
}

/// A Swin block, or a CASC block when `cross` is set (then `qkv` holds `[q | kv]`, applied to
/// different inputs, and `norm_kv` is the key/value norm).
#[derive(Debug, Clone)]
pub struct Block {
    pub dim: usize,
    pub heads: usize,
    pub shifted: bool,
    pub norm1: LnParams,
    pub qkv: Linear,
    pub cross: Option<(Linear, LnParams)>,
    pub proj: Linear,
    pub bias: Vec<f32>,
    pub norm2: LnParams,
    pub ffn: Ffn,
}

#[derive(Debug, Clone)]
pub struct Merge {
    pub norm: LnParams,
    pub reduction: Linear,
}

#[derive(Debug, Clone)]
pub struct Split {
    pub increase: Linear,
    pub norm: LnParams,
}

#[derive(Debug, Clone)]
pub struct GrvitParams {
    pub dim: usize,
    pub heads: usize,
    pub norm1: LnParams,
    pub norm2: LnParams,
    pub qkv_input: Linear,
    pub qkv_state: Linear,
    pub proj: Linear,
    pub norm3: LnParams,
    pub gate: Linear,
    pub mlp: Ffn,
}

#[derive(Debug, Clone)]
pub struct DecoderParams {
    pub split: Split,
    pub queries: Vec<Block>,
    pub blocks: Vec<Block>,
}

#[derive(Debug, Clone)]
pub struct Params {
    pub window: usize,
    pub in_chans: usize,
    pub widths: [usize; 4],
    /// Patch embedding as a `[Cin·16, C0]` matrix (im2col order `ci·16 + ky·4 + kx`).
    pub embed: Linear,
    pub embed_norm: LnParams,
    pub stages: Vec<Vec<Block>>,
    pub merges: Vec<Merge>,
    pub norms: Vec<LnParams>,
    /// `pos_embed_i` `[G², C_i]` and G.
    pub pos_embeds: Vec<(Vec<f32>, usize)>,
    pub grvits: Vec<GrvitParams>,
    pub resblocks: Vec<Block>,
    pub decoder1: Vec<Block>,
    pub decoders: Vec<DecoderParams>,
    pub head_norm: LnParams,
    pub conv2d0: ConvTaps,
    pub conv1: ConvTaps,
    /// The final 1×1 convolution `[hidden]` and its bias.
    pub conv2: (Vec<f32>, f32),
}

const EPS: f32 = 1e-5;

impl Params {
    /// The Swin or CASC block `id` names.
    pub fn block(&self, id: BlockId) -> &Block {
        match id {
            BlockId::Encoder { stage, index } => &self.stages[stage][index],
            BlockId::Bottleneck(j) => &self.resblocks[j],
            BlockId::Decoder1(j) => &self.decoder1[j],
            BlockId::Query { decoder, index } => &self.decoders[decoder].queries[index],
            BlockId::Decoder { decoder, index } => &self.decoders[decoder].blocks[index],
        }
    }
}

fn swin(b: &crate::model::swin::SwinBlock) -> Block {
    let heads = b.attn.heads;
    let qkv = linear(&b.attn.qkv);
    Block {
        dim: qkv.d_in,
        heads,
        shifted: b.shifted,
        norm1: layer_norm(&b.norm1, EPS),
        qkv,
        cross: None,
        proj: linear(&b.attn.proj),
        bias: bias(&b.attn.bias, heads),
        norm2: layer_norm(&b.norm2, EPS),
        ffn: ffn(&b.ffn),
    }
}

fn casc(b: &crate::model::casc::CrossSwinBlock) -> Block {
    let heads = b.attn.heads;
    let q = linear(&b.attn.q);
    Block {
        dim: q.d_in,
        heads,
        shifted: b.shifted,
        norm1: layer_norm(&b.norm1, EPS),
        qkv: q,
        cross: Some((linear(&b.attn.kv), layer_norm(&b.norm2, EPS))),
        proj: linear(&b.attn.proj),
        bias: bias(&b.attn.bias, heads),
        norm2: layer_norm(&b.norm3, EPS),
        ffn: ffn(&b.ffn),
    }
}

impl Params {
    /// Converts `model`, dropping each of its modules as soon as it has been copied out, so
    /// the burn weights and the native ones (which on the tile unit take 1.5× the space) are
    /// never all in memory at once: the peak is the native weights plus one module.
    pub fn from_model(model: Ereformer) -> Self {
        let Ereformer {
            swin_transformer: enc,
            pos_embeds,
            grvits,
            resblocks,
            decoder1,
            decoders,
            head,
            window,
            ..
        } = model;
        let pe = &enc.patch_embed.projection;
        let [c0, cin, kh, kw] = pe.weight.val().dims();
        assert_eq!((kh, kw), (4, 4), "4×4 patch embedding");
        // [C0, Cin·16] → [Cin·16, C0].
        let w = param(&pe.weight);
        let k = cin * 16;
        let mut wt = vec![0.0; k * c0];
        for o in 0..c0 {
            for i in 0..k {
                wt[i * c0 + o] = w[o * k + i];
            }
        }
        let embed = Linear::new(wt, pe.bias.as_ref().map(param), k, c0);
        let embed_norm = layer_norm(&enc.patch_embed.norm, EPS);
        let norms = enc.norms.iter().map(|n| layer_norm(n, EPS)).collect();
        let (mut stages, mut merges) = (Vec::new(), Vec::new());
        for stage in enc.stages {
            stages.push(stage.blocks.into_iter().map(|b| swin(&b)).collect());
            if let Some(m) = stage.downsample {
                merges.push(Merge {
                    norm: layer_norm(&m.norm, EPS),
                    reduction: linear(&m.reduction),
                });
            }
        }
        let widths = [c0, 2 * c0, 4 * c0, 8 * c0];
        let pos_embeds = pos_embeds
            .into_iter()
            .map(|p| {
                let [_, n, _] = p.val().dims();
                (param(&p), (n as f64).sqrt().round() as usize)
            })
            .collect();
        let grvits = grvits
            .into_iter()
            .map(|g| {
                let qkv_input = linear(&g.qkv_input);
                GrvitParams {
                    dim: qkv_input.d_in,
                    heads: g.heads,
                    norm1: layer_norm(&g.norm1, EPS),
                    norm2: layer_norm(&g.norm2, EPS),
                    qkv_input,
                    qkv_state: linear(&g.qkv_state),
                    proj: linear(&g.proj),
                    norm3: layer_norm(&g.norm3, EPS),
                    gate: linear_in_parts(&g.update_gate, 2),
                    mlp: ffn(&g.mlp),
                }
            })
            .collect();
        let resblocks = resblocks.into_iter().map(|b| swin(&b)).collect();
        let decoder1 = decoder1.into_iter().map(|b| swin(&b)).collect();
        let decoders = decoders
            .into_iter()
            .map(|d| DecoderParams {
                split: Split {
                    increase: linear(&d.split.increase),
                    norm: layer_norm(&d.split.norm, EPS),
                },
                queries: d.queries.into_iter().map(|b| casc(&b)).collect(),
                blocks: d.blocks.into_iter().map(|b| swin(&b)).collect(),
            })
            .collect();
        let conv2 = conv_taps(&head.conv2);
        assert_eq!(
            (conv2.k, conv2.cout),
            (1, 1),
            "1×1 convolution to one channel"
        );
        Self {
            window,
            in_chans: cin,
            widths,
            embed,
            embed_norm,
            stages,
            merges,
            norms,
            pos_embeds,
            grvits,
            resblocks,
            decoder1,
            decoders,
            head_norm: layer_norm(&head.norm, 1e-6),
            conv2d0: conv_taps(&head.conv2d0),
            conv1: conv_taps(&head.conv1),
            conv2: (conv2.taps, conv2.bias[0]),
        }
    }
}
