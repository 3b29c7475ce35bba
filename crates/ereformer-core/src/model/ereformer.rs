//! The whole EReFormer network (`TransformerRecurrent`, architecture §3): Swin encoder, four GRViT
//! units with their carried states, the bottleneck, the decoder with PatchSplitting and CASC
//! skip connections, and the head.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::nn::LayerNorm;
use burn::tensor::{Device, Tensor};

use super::casc::CrossSwinBlock;
use super::config::EreformerConfig;
use super::grid::{Grid, MergeLayout, SplitLayout, WindowLayout};
use super::grvit::Grvit;
use super::head::{Head, PixelWindow};
use super::interpolate::{BicubicResize, Corners};
use super::patch_embed::PatchEmbed;
use super::patch_merge::PatchMerging;
use super::patch_split::PatchSplitting;
use super::plan::{
    decoder_scale, record_shape, BlockId, Op, Plan, Value, ValueSlots, RESIZED_TRACE_CHANNELS,
};
use super::step::{RecurrentState, Resolution};
use super::swin::SwinBlock;
use super::trace::Trace;
use crate::weights::{
    param_id_for, Checkpoint, Init, ParamEntry, ParamLayout, RawTensor, Result, TensorValues,
    WeightLoader, WeightsError,
};

/// Side of the grids the GRViT position embeddings were learnt on, at scale 0 (224/4).
const POS_EMBED_GRID: usize = 56;

/// One encoder stage: its blocks and, for stages 0–2, the merge to the next scale.
#[derive(Module, Debug)]
pub struct EncoderStage {
    pub blocks: Vec<SwinBlock>,
    pub downsample: Option<PatchMerging>,
}

/// The mmseg-style Swin encoder (`SwinTransformer.*`).
#[derive(Module, Debug)]
pub struct SwinEncoder {
    pub patch_embed: PatchEmbed,
    pub stages: Vec<EncoderStage>,
    /// `norm0..norm3`, applied to each stage's output before it leaves the encoder.
    pub norms: Vec<LayerNorm>,
}

/// The decoder at one of the finer scales (1/16, 1/8, 1/4): upsample, cross-attend to the
/// GRViT output, fuse, two Swin blocks.
#[derive(Module, Debug)]
pub struct DecoderScale {
    pub split: PatchSplitting,
    pub queries: Vec<CrossSwinBlock>,
    pub blocks: Vec<SwinBlock>,
}

#[derive(Module, Debug)]
pub struct Ereformer {
    pub swin_transformer: SwinEncoder,
    /// `pos_embed_0..3`, `[1, G_i², C_i]` on the 56/28/14/7 grids.
    pub pos_embeds: Vec<burn::module::Param<Tensor<3>>>,
    pub grvits: Vec<Grvit>,
    /// `resblock_0`, `resblock_1`.
    pub resblocks: Vec<SwinBlock>,
    /// `decoder1_block0`, `decoder1_block1` (1/32).
    pub decoder1: Vec<SwinBlock>,
    /// Scales 1/16, 1/8, 1/4: `PatchSplitting{1,2,3}`, `decoder{2,3,4}_query*`, `decoder{2,3,4}_block*`.
    pub decoders: Vec<DecoderScale>,
    pub head: Head,
    pub window: usize,
    /// The checkpoint keys the network was built from, to write it back ([`Ereformer::export`]).
    #[module(skip)]
    pub keys: Arc<[ParamEntry]>,
    /// The step both backends execute ([`super::plan`]).
    #[module(skip)]
    pub plan: Arc<Plan>,
}

/// The burn backend's tables for one input size (architecture §5, §11.3): window layouts and
/// masks, merge and split gathers, the resized position embeddings, the head's resize
/// matrices. Built by [`Ereformer::resolution`].
#[derive(Debug, Clone)]
pub struct TensorTables {
    /// `[unshifted, shifted]` per scale.
    windows: Vec<[WindowLayout; 2]>,
    merges: Vec<MergeLayout>,
    /// Index 0 = PatchSplitting1 (1/32 → 1/16), 1 = 1/16 → 1/8, 2 = 1/8 → 1/4.
    splits: Vec<SplitLayout>,
    /// `P_i` `[1, N_i, C_i]`.
    pub pos_embeds: Vec<Tensor<3>>,
    head_resize: BicubicResize,
}

impl TensorTables {
    fn window(&self, scale: usize, shifted: bool) -> &WindowLayout {
        &self.windows[scale][shifted as usize]
    }
}

impl Ereformer {
    /// Builds the network from a checkpoint's tensors (keys of architecture §12). Every shape is
    /// checked and a tensor the network does not use is an error (the reference loads strictly).
    pub fn load(
        checkpoint: &Checkpoint,
        config: &EreformerConfig,
        device: &Device,
    ) -> Result<Self> {
        WeightLoader::with(checkpoint, device, |vb| Self::from_loader(vb, config))
    }

    /// A network with freshly drawn weights (the reference's initialisation, architecture §15.7;
    /// seeded, so the same seed gives the same weights), and those weights as a checkpoint carrying
    /// `config` in its metadata, ready to be saved.
    pub fn initialize(
        config: &EreformerConfig,
        seed: u64,
        device: &Device,
    ) -> Result<(Self, Checkpoint)> {
        config
            .validate()
            .map_err(|reason| crate::weights::WeightsError::Config {
                path: "<initialised>".into(),
                reason,
            })?;
        let (model, tensors) =
            WeightLoader::initialize(seed, device, |vb| Self::from_loader(vb, config))?;
        let checkpoint = Checkpoint::in_memory(
            format!("<initialised, seed {seed}>"),
            tensors,
            Some(serde_json::json!({
                "arch": "E2DepthTransformerRecurrent",
                "model": config.to_reference_json(),
                "init_seed": seed,
            })),
        );
        Ok((model, checkpoint))
    }

    fn from_loader(vb: &WeightLoader, config: &EreformerConfig) -> Result<Self> {
        let ws = config.window_size;
        let heads = config.num_heads;
        let c = config.widths();
        let plan = Plan::new(config.depths);
        // A Swin block of width `c[scale]` under its checkpoint key, shifted as its id says.
        let swin = |block: BlockId, scale: usize, ffn_hidden: usize| {
            SwinBlock::load(
                &vb.pp(block.key()),
                c[scale],
                heads[scale],
                ws,
                ffn_hidden,
                block.shifted(),
            )
        };
        let enc = vb.pp("SwinTransformer");
        let stages = (0..4)
            .map(|stage| {
                let blocks = (0..config.depths[stage])
                    .map(|index| swin(BlockId::Encoder { stage, index }, stage, 4 * c[stage]))
                    .collect::<Result<Vec<_>>>()?;
                let downsample = if stage < 3 {
                    let prefix = enc.pp("stages").pp(stage.to_string()).pp("downsample");
                    Some(PatchMerging::load(&prefix, c[stage])?)
                } else {
                    None
                };
                Ok(EncoderStage { blocks, downsample })
            })
            .collect::<Result<Vec<_>>>()?;
        let norms = (0..4)
            .map(|i| enc.pp(format!("norm{i}")).layer_norm(c[i], 1e-5))
            .collect::<Result<Vec<_>>>()?;
        let swin_transformer = SwinEncoder {
            patch_embed: PatchEmbed::load(&enc.pp("patch_embed"), config.in_chans, c[0])?,
            stages,
            norms,
        };
        let pos_embeds = (0..4)
            .map(|i| {
                let g = POS_EMBED_GRID >> i;
                vb.param(
                    &format!("pos_embed_{i}"),
                    [1, g * g, c[i]],
                    Init::TruncNormal(0.02),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let grvits = (0..4)
            .map(|i| Grvit::load(&vb.pp(format!("GRViT_{i}")), c[i], heads[i]))
            .collect::<Result<Vec<_>>>()?;
        // The bottleneck's and the first decoder's blocks at 1/32 have an FFN of twice the width.
        let resblocks = (0..2)
            .map(|j| swin(BlockId::Bottleneck(j), 3, 2 * c[3]))
            .collect::<Result<Vec<_>>>()?;
        let decoder1 = (0..2)
            .map(|j| swin(BlockId::Decoder1(j), 3, 2 * c[3]))
            .collect::<Result<Vec<_>>>()?;
        let decoders = (0..3)
            .map(|decoder| {
                let scale = decoder_scale(decoder);
                Ok(DecoderScale {
                    split: PatchSplitting::load(
                        &vb.pp(format!("PatchSplitting{}", decoder + 1)),
                        c[scale + 1],
                        c[scale],
                    )?,
                    queries: (0..2)
                        .map(|index| {
                            let block = BlockId::Query { decoder, index };
                            CrossSwinBlock::load(
                                &vb.pp(block.key()),
                                c[scale],
                                heads[scale],
                                ws,
                                block.shifted(),
                            )
                        })
                        .collect::<Result<Vec<_>>>()?,
                    blocks: (0..2)
                        .map(|index| swin(BlockId::Decoder { decoder, index }, scale, 4 * c[scale]))
                        .collect::<Result<Vec<_>>>()?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            swin_transformer,
            pos_embeds,
            grvits,
            resblocks,
            decoder1,
            decoders,
            head: Head::load(vb, c[0])?,
            window: ws,
            keys: vb.built().into(),
            plan: Arc::new(plan),
        })
    }

    /// The Swin block `id` names.
    fn swin_block(&self, id: BlockId) -> &SwinBlock {
        match id {
            BlockId::Encoder { stage, index } => &self.swin_transformer.stages[stage].blocks[index],
            BlockId::Bottleneck(j) => &self.resblocks[j],
            BlockId::Decoder1(j) => &self.decoder1[j],
            BlockId::Decoder { decoder, index } => &self.decoders[decoder].blocks[index],
            BlockId::Query { decoder, index } => {
                unreachable!("decoder{}_query{index} is a CASC block", decoder + 2)
            }
        }
    }

    /// The CASC block `id` names.
    fn cross_block(&self, id: BlockId) -> &CrossSwinBlock {
        match id {
            BlockId::Query { decoder, index } => &self.decoders[decoder].queries[index],
            other => unreachable!("{} is not a CASC block", other.key()),
        }
    }

    /// The current parameters under the reference's keys (architecture §12), index buffers
    /// included: what a checkpoint of this network holds (a trained network is saved from this).
    pub fn export(&self) -> Result<BTreeMap<String, RawTensor>> {
        struct Collect(HashMap<ParamId, (Vec<usize>, Vec<f32>)>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let tensor = param.val();
                let shape = tensor.dims().to_vec();
                if let Ok(values) = tensor.into_data().convert::<f32>().try_into_vec::<f32>() {
                    self.0.insert(param.id, (shape, values));
                }
            }
        }
        let mut collect = Collect(HashMap::new());
        self.visit(&mut collect);
        let mut out = BTreeMap::new();
        for entry in self.keys.iter() {
            let raw = match &entry.layout {
                ParamLayout::Index(shape, values) => RawTensor {
                    shape: shape.clone(),
                    values: TensorValues::I64(values.clone()),
                },
                layout => {
                    let (shape, values) =
                        collect.0.remove(&param_id_for(&entry.key)).ok_or_else(|| {
                            WeightsError::Write {
                                path: "<network>".into(),
                                reason: format!("parameter `{}` is not in the network", entry.key),
                            }
                        })?;
                    match (layout, shape.as_slice()) {
                        (ParamLayout::Transposed, &[rows, cols]) => RawTensor {
                            shape: vec![cols, rows],
                            values: TensorValues::F32(
                                (0..cols * rows)
                                    .map(|k| values[(k % rows) * cols + k / rows])
                                    .collect(),
                            ),
                        },
                        _ => RawTensor {
                            shape,
                            values: TensorValues::F32(values),
                        },
                    }
                }
            };
            out.insert(entry.key.clone(), raw);
        }
        Ok(out)
    }

    /// Expands every relative position bias table once, for inference (see
    /// [`super::attention::RelativePositionBias::cache_bias`]).
    pub fn cache_biases(&mut self) {
        for stage in &mut self.swin_transformer.stages {
            stage.blocks.iter_mut().for_each(SwinBlock::cache_bias);
        }
        self.resblocks.iter_mut().for_each(SwinBlock::cache_bias);
        self.decoder1.iter_mut().for_each(SwinBlock::cache_bias);
        for scale in &mut self.decoders {
            scale
                .queries
                .iter_mut()
                .for_each(CrossSwinBlock::cache_bias);
            scale.blocks.iter_mut().for_each(SwinBlock::cache_bias);
        }
    }

    /// Token widths `C_0..C_3` of the four scales.
    pub fn widths(&self) -> [usize; 4] {
        let c0 = self.swin_transformer.patch_embed.projection.weight.dims()[0];
        [c0, 2 * c0, 4 * c0, 8 * c0]
    }

    /// Input channels the network was built for.
    pub fn in_chans(&self) -> usize {
        self.swin_transformer.patch_embed.projection.weight.dims()[1]
    }

    /// Precomputes what depends on the input size (any H, W ≥ 1; architecture §11).
    pub fn resolution(&self, height: usize, width: usize) -> Resolution<TensorTables> {
        let device = self.head.norm.gamma.val().device();
        Resolution::new(height, width, |grids| {
            let windows = grids
                .iter()
                .map(|&g| {
                    [
                        WindowLayout::new(g, self.window, 0, &device),
                        WindowLayout::new(g, self.window, self.window / 2, &device),
                    ]
                })
                .collect();
            let merges = grids[..3]
                .iter()
                .map(|&g| MergeLayout::new(g, &device))
                .collect();
            let splits = (0..3)
                .map(|k| SplitLayout::new(grids[3 - k], grids[2 - k], &device))
                .collect();
            let pos_embeds = self
                .pos_embeds
                .iter()
                .zip(grids)
                .map(|(p, g)| resize_pos_embed(p.val(), g, &device))
                .collect();
            let head_resize = BicubicResize::new(
                (grids[0].h, grids[0].w),
                (height, width),
                Corners::Aligned,
                &device,
            );
            TensorTables {
                windows,
                merges,
                splits,
                pos_embeds,
                head_resize,
            }
        })
    }

    /// One step: `input [B, Cin, H, W]` with the states of the previous step (None after a
    /// reset) → normalised log depth `[B, 1, H, W]` in (0, 1) and the new states. Executes
    /// [`Ereformer::plan`] op by op.
    pub fn forward(
        &self,
        input: Tensor<4>,
        state: &RecurrentState,
        res: &Resolution<TensorTables>,
        trace: Option<&mut Trace>,
    ) -> (Tensor<4>, RecurrentState) {
        self.run(input, state, res, trace, None)
    }

    /// [`Ereformer::forward`] with the depth of one window per batch item only, `[B, 1, h, w]`
    /// ([`Head::forward_window`]): the network runs on the whole frame, and the head's
    /// full-resolution part on the windows. What training with `loss_window` differentiates.
    pub fn forward_windows(
        &self,
        input: Tensor<4>,
        state: &RecurrentState,
        res: &Resolution<TensorTables>,
        windows: &[PixelWindow],
    ) -> (Tensor<4>, RecurrentState) {
        self.run(input, state, res, None, Some(windows))
    }

    fn run(
        &self,
        input: Tensor<4>,
        state: &RecurrentState,
        res: &Resolution<TensorTables>,
        mut trace: Option<&mut Trace>,
        windows: Option<&[PixelWindow]>,
    ) -> (Tensor<4>, RecurrentState) {
        let t = &mut trace;
        let tables = &res.tables;
        let device = input.device();
        let dims = input.dims();
        let widths = self.widths();
        let mut values = StepValues {
            input: Some(input),
            previous: match &state.states {
                Some(s) => s.clone().map(Some),
                None => [None, None, None, None],
            },
            ..StepValues::default()
        };
        Trace::begin(t);
        for op in &self.plan.ops {
            match op {
                Op::PatchEmbed => {
                    let input = values.input.take().expect("the plan embeds the input once");
                    values.set(
                        Value::Running,
                        self.swin_transformer.patch_embed.forward(input),
                    );
                }
                Op::Swin { block, scale } => {
                    let x = values.take(Value::Running);
                    let window = tables.window(*scale, block.shifted());
                    values.set(Value::Running, self.swin_block(*block).forward(x, window));
                }
                Op::Cross { block, scale } => {
                    let q = values.take(Value::Running);
                    let kv = values.get(Value::Recurrent(*scale)).clone();
                    let window = tables.window(*scale, block.shifted());
                    values.set(
                        Value::Running,
                        self.cross_block(*block).forward(q, kv, window),
                    );
                }
                Op::StageNorm { stage } => {
                    let x = values.get(Value::Running).clone();
                    values.set(
                        Value::Feature(*stage),
                        self.swin_transformer.norms[*stage].forward(x),
                    );
                }
                Op::Merge { stage } => {
                    let merge = self.swin_transformer.stages[*stage]
                        .downsample
                        .as_ref()
                        .expect("stages 0–2 merge");
                    let x = values.take(Value::Running);
                    values.set(Value::Running, merge.forward(x, &tables.merges[*stage]));
                }
                Op::Grvit { unit, names } => {
                    let i = *unit;
                    let f = values.take(Value::Feature(i));
                    let o =
                        self.grvits[i].forward(f, values.previous[i].take(), &tables.pos_embeds[i]);
                    Trace::record(t, &names.attention, || super::snapshot(&o.attn));
                    Trace::record(t, &names.output, || super::snapshot(&o.out));
                    Trace::record(t, &names.state, || super::snapshot(&o.state));
                    values.set(Value::Recurrent(i), o.out);
                    values.next[i] = Some(o.state);
                }
                Op::Copy { from, to, .. } => {
                    let x = values.get(*from).clone();
                    values.set(*to, x);
                }
                Op::Add { to, from, .. } => {
                    let other = values.get(*from).clone();
                    let x = values.take(*to);
                    values.set(*to, x + other);
                }
                Op::Split { decoder } => {
                    let y = values.take(Value::Running);
                    let split = &self.decoders[*decoder].split;
                    values.set(Value::Upsampled, split.forward(y, &tables.splits[*decoder]));
                }
                Op::Head { names } => {
                    let y = values.take(Value::Running);
                    if let Some(windows) = windows {
                        let grid = res.grids[0];
                        let depth = self
                            .head
                            .forward_window(y, grid, &tables.head_resize, windows);
                        values.depth = Some(depth);
                        continue;
                    }
                    let head = self.head.forward(y, res.grids[0], &tables.head_resize);
                    Trace::record(t, &names.norm, || super::snapshot(&head.norm));
                    Trace::record(t, &names.unflatten, || super::snapshot(&head.unflatten));
                    Trace::record(t, &names.conv2d0, || super::snapshot(&head.conv2d0));
                    Trace::record(t, &names.resized, || {
                        let [b, c, h, w] = head.resized.dims();
                        let kept = RESIZED_TRACE_CHANNELS.min(c);
                        super::snapshot(&head.resized.clone().slice([0..b, 0..kept, 0..h, 0..w]))
                    });
                    Trace::record(t, &names.depth, || super::snapshot(&head.depth));
                    values.depth = Some(head.depth);
                }
                Op::Record { name, value, scale } => {
                    if Trace::wants_tensors(t) {
                        let data = match value {
                            Value::Input => super::snapshot(
                                values.input.as_ref().expect("the input is recorded first"),
                            ),
                            Value::PositionEmbedding(i) => super::snapshot(&tables.pos_embeds[*i]),
                            other => super::snapshot(values.get(*other)),
                        };
                        debug_assert_eq!(
                            data.shape().to_vec(),
                            record_shape(*value, *scale, dims, &res.grids, widths),
                            "{name}"
                        );
                        Trace::record(t, name, || data);
                    }
                }
                Op::EndStage(stage) => Trace::end(t, *stage, || {
                    let _ = device.sync();
                }),
            }
        }
        let depth = values.depth.expect("the plan ends with the head");
        let states = values
            .next
            .map(|s| s.expect("every GRViT unit gives its next state"));
        (
            depth,
            RecurrentState {
                states: Some(states),
            },
        )
    }
}

/// The tensors a burn step holds between the ops of its plan.
#[derive(Default)]
struct StepValues {
    input: Option<Tensor<4>>,
    tokens: ValueSlots<Option<Tensor<3>>>,
    /// The carried states, each taken by its GRViT unit.
    previous: [Option<Tensor<3>>; 4],
    next: [Option<Tensor<3>>; 4],
    depth: Option<Tensor<4>>,
}

impl StepValues {
    fn get(&mut self, value: Value) -> &Tensor<3> {
        self.tokens
            .slot(value)
            .as_ref()
            .unwrap_or_else(|| unreachable!("the plan reads {value:?} before writing it"))
    }

    fn take(&mut self, value: Value) -> Tensor<3> {
        self.tokens
            .slot(value)
            .take()
            .unwrap_or_else(|| unreachable!("the plan reads {value:?} before writing it"))
    }

    fn set(&mut self, value: Value, tensor: Tensor<3>) {
        *self.tokens.slot(value) = Some(tensor);
    }
}

/// `pos_embed_i` viewed channel-first on its G×G grid, bicubic (align_corners=False) to the
/// current grid, back to tokens (architecture §5).
fn resize_pos_embed(pos: Tensor<3>, grid: Grid, device: &Device) -> Tensor<3> {
    let [_, n, c] = pos.dims();
    let g = (n as f64).sqrt().round() as usize;
    let resize = BicubicResize::new((g, g), (grid.h, grid.w), Corners::PixelCentres, device);
    let map = pos.swap_dims(1, 2).reshape([1, c, g, g]);
    resize
        .forward(map)
        .reshape([1, c, grid.tokens()])
        .swap_dims(1, 2)
}
