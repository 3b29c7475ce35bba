//! The whole EReFormer network (`TransformerRecurrent`, architecture §3): Swin encoder, four GRViT
//! units with their carried states, the bottleneck, the decoder with PatchSplitting and CASC
//! skip connections, and the head.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::nn::LayerNorm;
use burn::tensor::{Device, Tensor, TensorData};

use super::casc::CrossSwinBlock;
use super::config::EreformerConfig;
use super::grid::{scale_grids, Grid, MergeLayout, SplitLayout, WindowLayout};
use super::grvit::Grvit;
use super::head::Head;
use super::interpolate::BicubicResize;
use super::patch_embed::PatchEmbed;
use super::patch_merge::PatchMerging;
use super::patch_split::PatchSplitting;
use super::swin::SwinBlock;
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
}

/// Everything that depends on the input size but not on the step: window layouts and masks,
/// merge/split gathers, the resized position embeddings and the head's resize matrices
/// (architecture §5, §11.3). Built once per size by [`Ereformer::resolution`].
#[derive(Debug, Clone)]
pub struct Resolution {
    pub height: usize,
    pub width: usize,
    pub grids: [Grid; 4],
    /// `[unshifted, shifted]` per scale.
    windows: Vec<[WindowLayout; 2]>,
    merges: Vec<MergeLayout>,
    /// Index 0 = PatchSplitting1 (1/32 → 1/16), 1 = 1/16 → 1/8, 2 = 1/8 → 1/4.
    splits: Vec<SplitLayout>,
    /// `P_i` `[1, N_i, C_i]`.
    pub pos_embeds: Vec<Tensor<3>>,
    head_resize: BicubicResize,
}

impl Resolution {
    fn window(&self, scale: usize, shifted: bool) -> &WindowLayout {
        &self.windows[scale][shifted as usize]
    }
}

/// The four recurrent states `[s'_0, …, s'_3]`, each `[B, N_i, C_i]` (architecture §6.3).
#[derive(Debug, Clone, Default)]
pub struct RecurrentState {
    pub states: Option<[Tensor<3>; 4]>,
}

/// The parts of a step, as the reference's FLOP table splits them (architecture §16).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Encoder,
    Grvit,
    Decoder,
    Head,
}

/// What a step records besides its result: named intermediate tensors (parity tests,
/// debugging; names follow `shared/golden/README.md` without the `step{t}.` prefix) and the
/// time spent in each [`Stage`] (benchmarks; the device is synchronised at stage ends).
#[derive(Debug)]
pub struct Trace {
    pub record_tensors: bool,
    pub time_stages: bool,
    pub tensors: BTreeMap<String, TensorData>,
    pub stage_seconds: BTreeMap<Stage, f64>,
    stage_start: Option<std::time::Instant>,
}

impl Default for Trace {
    fn default() -> Self {
        Self::tensors()
    }
}

impl Trace {
    /// Records every named intermediate.
    pub fn tensors() -> Self {
        Self {
            record_tensors: true,
            time_stages: false,
            tensors: BTreeMap::new(),
            stage_seconds: BTreeMap::new(),
            stage_start: None,
        }
    }

    /// Times the stages only.
    pub fn timing() -> Self {
        Self {
            record_tensors: false,
            time_stages: true,
            ..Self::tensors()
        }
    }

    fn record<const D: usize>(trace: &mut Option<&mut Trace>, name: &str, tensor: &Tensor<D>) {
        if let Some(trace) = trace.as_deref_mut() {
            if trace.record_tensors {
                trace
                    .tensors
                    .insert(name.to_owned(), super::snapshot(tensor));
            }
        }
    }

    fn begin(trace: &mut Option<&mut Trace>) {
        if let Some(trace) = trace.as_deref_mut() {
            if trace.time_stages {
                trace.stage_start = Some(std::time::Instant::now());
            }
        }
    }

    /// Ends `stage` once the device has finished the work queued for it.
    fn end(trace: &mut Option<&mut Trace>, stage: Stage, device: &Device) {
        if let Some(trace) = trace.as_deref_mut() {
            if let (true, Some(start)) = (trace.time_stages, trace.stage_start) {
                let _ = device.sync();
                let now = std::time::Instant::now();
                *trace.stage_seconds.entry(stage).or_default() += (now - start).as_secs_f64();
                trace.stage_start = Some(now);
            }
        }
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
        let enc = vb.pp("SwinTransformer");
        let stages = (0..4)
            .map(|i| {
                let stage = enc.pp("stages").pp(i.to_string());
                let blocks = (0..config.depths[i])
                    .map(|j| {
                        SwinBlock::load(
                            &stage.pp("blocks").pp(j.to_string()),
                            c[i],
                            heads[i],
                            ws,
                            4 * c[i],
                            j % 2 == 1,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                let downsample = if i < 3 {
                    Some(PatchMerging::load(&stage.pp("downsample"), c[i])?)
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
        let bottleneck = |name: &str, shifted: bool| {
            SwinBlock::load(&vb.pp(name), c[3], heads[3], ws, 2 * c[3], shifted)
        };
        let resblocks = vec![
            bottleneck("resblock_0", false)?,
            bottleneck("resblock_1", true)?,
        ];
        let decoder1 = vec![
            bottleneck("decoder1_block0", false)?,
            bottleneck("decoder1_block1", true)?,
        ];
        let decoders = (0..3)
            .map(|k| {
                // k = 0 works at scale 2 (1/16) with decoder2_*, … k = 2 at scale 0 with decoder4_*.
                let scale = 2 - k;
                let (dim, nh) = (c[scale], heads[scale]);
                let name = k + 2;
                Ok(DecoderScale {
                    split: PatchSplitting::load(
                        &vb.pp(format!("PatchSplitting{}", k + 1)),
                        c[scale + 1],
                        dim,
                    )?,
                    queries: (0..2)
                        .map(|j| {
                            CrossSwinBlock::load(
                                &vb.pp(format!("decoder{name}_query{j}")),
                                dim,
                                nh,
                                ws,
                                j == 1,
                            )
                        })
                        .collect::<Result<Vec<_>>>()?,
                    blocks: (0..2)
                        .map(|j| {
                            SwinBlock::load(
                                &vb.pp(format!("decoder{name}_block{j}")),
                                dim,
                                nh,
                                ws,
                                4 * dim,
                                j == 1,
                            )
                        })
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
        })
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

    /// Input channels the network was built for.
    pub fn in_chans(&self) -> usize {
        self.swin_transformer.patch_embed.projection.weight.dims()[1]
    }

    /// Precomputes what depends on the input size (any H, W ≥ 1; architecture §11).
    pub fn resolution(&self, height: usize, width: usize) -> Resolution {
        let device = self.head.norm.gamma.val().device();
        let grids = scale_grids(height, width);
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
        let head_resize =
            BicubicResize::new((grids[0].h, grids[0].w), (height, width), true, &device);
        Resolution {
            height,
            width,
            grids,
            windows,
            merges,
            splits,
            pos_embeds,
            head_resize,
        }
    }

    /// One step: `input [B, Cin, H, W]` with the states of the previous step (None after a
    /// reset) → normalised log depth `[B, 1, H, W]` in (0, 1) and the new states.
    pub fn forward(
        &self,
        input: Tensor<4>,
        state: &RecurrentState,
        res: &Resolution,
        mut trace: Option<&mut Trace>,
    ) -> (Tensor<4>, RecurrentState) {
        let t = &mut trace;
        let device = input.device();
        Trace::begin(t);
        if t.is_some() {
            for (i, p) in res.pos_embeds.iter().enumerate() {
                Trace::record(t, &format!("pos_embed_{i}.resized"), p);
            }
            Trace::record(t, "input", &input);
        }
        let enc = &self.swin_transformer;
        let mut x = enc.patch_embed.forward(input);
        Trace::record(t, "encoder.patch_embed", &x);
        let mut features = Vec::with_capacity(4);
        for (i, stage) in enc.stages.iter().enumerate() {
            for block in &stage.blocks {
                x = block.forward(x, res.window(i, block.shifted));
            }
            Trace::record(t, &format!("encoder.stage{i}.raw"), &x);
            let f = enc.norms[i].forward(x.clone());
            Trace::record(t, &format!("encoder.stage{i}"), &f);
            features.push(f);
            if let Some(merge) = &stage.downsample {
                x = merge.forward(x, &res.merges[i]);
                Trace::record(t, &format!("encoder.stage{i}.down"), &x);
            }
        }

        Trace::end(t, Stage::Encoder, &device);

        let previous: [Option<Tensor<3>>; 4] = match &state.states {
            Some(s) => s.clone().map(Some),
            None => [None, None, None, None],
        };
        let mut g = Vec::with_capacity(4);
        let mut next = Vec::with_capacity(4);
        for (i, (f, s)) in features.into_iter().zip(previous).enumerate() {
            let o = self.grvits[i].forward(f, s, &res.pos_embeds[i]);
            Trace::record(t, &format!("GRViT_{i}.attn"), &o.attn);
            Trace::record(t, &format!("GRViT_{i}.out"), &o.out);
            Trace::record(t, &format!("GRViT_{i}.state"), &o.state);
            g.push(o.out);
            next.push(o.state);
        }

        Trace::end(t, Stage::Grvit, &device);

        let g3 = g[3].clone();
        let mut r = g3.clone();
        for (j, block) in self.resblocks.iter().enumerate() {
            r = block.forward(r, res.window(3, block.shifted));
            Trace::record(t, &format!("resblock_{j}"), &r);
        }
        let mut y = r + g3;
        Trace::record(t, "fuse_stage4", &y);
        for (j, block) in self.decoder1.iter().enumerate() {
            y = block.forward(y, res.window(3, block.shifted));
            Trace::record(t, &format!("decoder1_block{j}"), &y);
        }
        for (k, dec) in self.decoders.iter().enumerate() {
            let scale = 2 - k;
            let name = k + 2;
            let u = dec.split.forward(y, &res.splits[k]);
            Trace::record(t, &format!("PatchSplitting{}", k + 1), &u);
            let mut q = u.clone();
            for (j, block) in dec.queries.iter().enumerate() {
                q = block.forward(q, g[scale].clone(), res.window(scale, block.shifted));
                Trace::record(t, &format!("decoder{name}_query{j}"), &q);
            }
            y = u + q;
            Trace::record(t, &format!("fuse_stage{}", scale + 1), &y);
            for (j, block) in dec.blocks.iter().enumerate() {
                y = block.forward(y, res.window(scale, block.shifted));
                Trace::record(t, &format!("decoder{name}_block{j}"), &y);
            }
        }

        Trace::end(t, Stage::Decoder, &device);

        let head = self.head.forward(y, res.grids[0], &res.head_resize);
        Trace::end(t, Stage::Head, &device);
        if t.is_some() {
            Trace::record(t, "norm", &head.norm);
            Trace::record(t, "unflatten", &head.unflatten);
            Trace::record(t, "conv2d0", &head.conv2d0);
            let [b, _, h, w] = head.resized.dims();
            Trace::record(
                t,
                "resized.ch0to7",
                &head
                    .resized
                    .clone()
                    .slice([0..b, 0..8.min(head.resized.dims()[1]), 0..h, 0..w]),
            );
            Trace::record(t, "depth", &head.depth);
        }
        let states: [Tensor<3>; 4] = match next.try_into() {
            Ok(s) => s,
            Err(_) => unreachable!("four GRViT units always give four states"),
        };
        (
            head.depth,
            RecurrentState {
                states: Some(states),
            },
        )
    }
}

/// `pos_embed_i` viewed channel-first on its G×G grid, bicubic (align_corners=False) to the
/// current grid, back to tokens (architecture §5).
fn resize_pos_embed(pos: Tensor<3>, grid: Grid, device: &Device) -> Tensor<3> {
    let [_, n, c] = pos.dims();
    let g = (n as f64).sqrt().round() as usize;
    let resize = BicubicResize::new((g, g), (grid.h, grid.w), false, device);
    let map = pos.swap_dims(1, 2).reshape([1, c, g, g]);
    resize
        .forward(map)
        .reshape([1, c, grid.tokens()])
        .swap_dims(1, 2)
}
