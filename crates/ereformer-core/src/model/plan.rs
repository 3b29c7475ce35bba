//! One EReFormer step written down once, as data: the order of its layers, the value each
//! reads and writes, which checkpoint block it is, and the name and shape under which a trace
//! records each intermediate (architecture §3, §16). Both backends execute this one plan:
//! [`super::Ereformer::forward`] on burn tensors (any device, training) and
//! [`super::cpu::CpuNetwork::forward`] on host buffers with the native kernels. Neither has a
//! block sequence of its own, so what the readable burn code does is what the native path does.

use super::grid::Grid;
use super::trace::Stage;

/// A value a step holds between layers. All but [`Value::Input`] and
/// [`Value::PositionEmbedding`] are token rows `[B, N_s, C_s]` at the scale the op names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Value {
    /// The step's input `[B, Cin, H, W]`.
    Input,
    /// `pos_embed_i` resized to the grid of scale `i`, `[1, N_i, C_i]`.
    PositionEmbedding(usize),
    /// The activation the layers hand on (encoder, bottleneck, decoder).
    Running,
    /// Encoder stage `i`'s normalised output: GRViT_i's input.
    Feature(usize),
    /// GRViT_i's output: at scale 3 the bottleneck's input, at every scale the keys and values
    /// of the decoder's CASC blocks there.
    Recurrent(usize),
    /// A decoder scale's PatchSplitting output, kept for the skip addition after its CASC
    /// blocks.
    Upsampled,
}

/// One `T` per token value of a step ([`Value::Running`], [`Value::Feature`],
/// [`Value::Recurrent`], [`Value::Upsampled`]): where a backend keeps them.
#[derive(Debug, Default)]
pub struct ValueSlots<T> {
    pub running: T,
    pub features: [T; 4],
    pub recurrent: [T; 4],
    pub upsampled: T,
}

impl<T> ValueSlots<T> {
    /// The slot of `value`. The input and the position embeddings are not held here: a plan
    /// only reads them.
    pub fn slot(&mut self, value: Value) -> &mut T {
        match value {
            Value::Running => &mut self.running,
            Value::Feature(i) => &mut self.features[i],
            Value::Recurrent(i) => &mut self.recurrent[i],
            Value::Upsampled => &mut self.upsampled,
            Value::Input | Value::PositionEmbedding(_) => {
                unreachable!("{value:?} is read by a plan, never written")
            }
        }
    }
}

/// A Swin or CASC block of the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockId {
    /// `SwinTransformer.stages.{stage}.blocks.{index}`.
    Encoder { stage: usize, index: usize },
    /// `resblock_{index}`.
    Bottleneck(usize),
    /// `decoder1_block{index}` (scale 3).
    Decoder1(usize),
    /// `decoder{decoder + 2}_query{index}`: a CASC block.
    Query { decoder: usize, index: usize },
    /// `decoder{decoder + 2}_block{index}`.
    Decoder { decoder: usize, index: usize },
}

impl BlockId {
    /// The block's key prefix in the checkpoint (architecture §12); also its trace name.
    pub fn key(self) -> String {
        match self {
            Self::Encoder { stage, index } => {
                format!("SwinTransformer.stages.{stage}.blocks.{index}")
            }
            Self::Bottleneck(j) => format!("resblock_{j}"),
            Self::Decoder1(j) => format!("decoder1_block{j}"),
            Self::Query { decoder, index } => format!("decoder{}_query{index}", decoder + 2),
            Self::Decoder { decoder, index } => format!("decoder{}_block{index}", decoder + 2),
        }
    }

    /// Every second block of a pair works on windows shifted by half a window (architecture
    /// §4.2): the rule the loader builds each block with, and the window table it runs on.
    pub fn shifted(self) -> bool {
        let index = match self {
            Self::Encoder { index, .. }
            | Self::Query { index, .. }
            | Self::Decoder { index, .. } => index,
            Self::Bottleneck(j) | Self::Decoder1(j) => j,
        };
        index % 2 == 1
    }
}

/// Decoder `k` (0, 1, 2) works at scale `2 − k` (1/16, 1/8, 1/4) and upsamples from `3 − k`.
pub fn decoder_scale(decoder: usize) -> usize {
    2 - decoder
}

/// Names under which a GRViT unit's parts are recorded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrvitNames {
    pub attention: String,
    pub output: String,
    pub state: String,
}

/// Names under which the head's intermediates are recorded (architecture §9).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeadNames {
    /// The layer norm's output `[B, N_0, C_0]`.
    pub norm: String,
    /// The same, channel-first on the scale-0 grid `[B, C_0, h_0, w_0]`.
    pub unflatten: String,
    /// The first 3×3 convolution `[B, C_mid, h_0, w_0]`.
    pub conv2d0: String,
    /// The first eight channels of its bicubic resize to the input size.
    pub resized: String,
    /// The depth `[B, 1, H, W]`.
    pub depth: String,
}

/// How many channels of the resized head map a trace keeps.
pub const RESIZED_TRACE_CHANNELS: usize = 8;

/// One operation of a step. "Running" and the other values are [`Value`]s; each op says the
/// scale its token rows are at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Op {
    /// The 4×4 patch embedding and its norm: [`Value::Input`] → [`Value::Running`] at scale 0.
    PatchEmbed,
    /// A Swin block on [`Value::Running`] in place, at `scale`, on the window table that
    /// [`BlockId::shifted`] picks.
    Swin { block: BlockId, scale: usize },
    /// A CASC block: queries [`Value::Running`] (in place), keys and values
    /// [`Value::Recurrent`]`(scale)`.
    Cross { block: BlockId, scale: usize },
    /// `norm{stage}` of [`Value::Running`] → [`Value::Feature`]`(stage)`.
    StageNorm { stage: usize },
    /// Patch merging: [`Value::Running`] at `stage` → [`Value::Running`] at `stage + 1`.
    Merge { stage: usize },
    /// GRViT_unit: [`Value::Feature`]`(unit)` and the carried state `unit` →
    /// [`Value::Recurrent`]`(unit)` and the next state.
    Grvit { unit: usize, names: GrvitNames },
    /// `to ← from` at `scale`.
    Copy {
        from: Value,
        to: Value,
        scale: usize,
    },
    /// `to ← to + from` at `scale`.
    Add {
        to: Value,
        from: Value,
        scale: usize,
    },
    /// PatchSplitting{decoder + 1}: [`Value::Running`] at `3 − decoder` →
    /// [`Value::Upsampled`] at `2 − decoder`.
    Split { decoder: usize },
    /// The head on [`Value::Running`] at scale 0 → the step's depth.
    Head { names: HeadNames },
    /// A trace records `value` (token rows at `scale`) under `name`.
    Record {
        name: String,
        value: Value,
        scale: usize,
    },
    /// The step's time so far belongs to `stage` (architecture §16).
    EndStage(Stage),
}

/// The operations of one step, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    pub ops: Vec<Op>,
}

impl Plan {
    /// The step of a network with `depths[i]` Swin blocks in encoder stage `i`.
    pub fn new(depths: [usize; 4]) -> Self {
        let mut ops = Vec::new();
        let record = |name: String, value: Value, scale: usize| Op::Record { name, value, scale };
        for i in 0..4 {
            ops.push(record(
                format!("pos_embed_{i}.resized"),
                Value::PositionEmbedding(i),
                i,
            ));
        }
        ops.push(record("input".into(), Value::Input, 0));

        ops.push(Op::PatchEmbed);
        ops.push(record("encoder.patch_embed".into(), Value::Running, 0));
        for (stage, &depth) in depths.iter().enumerate() {
            for index in 0..depth {
                ops.push(Op::Swin {
                    block: BlockId::Encoder { stage, index },
                    scale: stage,
                });
            }
            ops.push(record(
                format!("encoder.stage{stage}.raw"),
                Value::Running,
                stage,
            ));
            ops.push(Op::StageNorm { stage });
            ops.push(record(
                format!("encoder.stage{stage}"),
                Value::Feature(stage),
                stage,
            ));
            if stage < 3 {
                ops.push(Op::Merge { stage });
                ops.push(record(
                    format!("encoder.stage{stage}.down"),
                    Value::Running,
                    stage + 1,
                ));
            }
        }
        ops.push(Op::EndStage(Stage::Encoder));

        for unit in 0..4 {
            ops.push(Op::Grvit {
                unit,
                names: GrvitNames {
                    attention: format!("GRViT_{unit}.attn"),
                    output: format!("GRViT_{unit}.out"),
                    state: format!("GRViT_{unit}.state"),
                },
            });
        }
        ops.push(Op::EndStage(Stage::Grvit));

        // Bottleneck: two blocks on GRViT_3's output, added back to it (architecture §7).
        let bottom = 3;
        ops.push(Op::Copy {
            from: Value::Recurrent(bottom),
            to: Value::Running,
            scale: bottom,
        });
        let block_with_record = |ops: &mut Vec<Op>, block: BlockId, scale: usize| {
            ops.push(Op::Swin { block, scale });
            ops.push(record(block.key(), Value::Running, scale));
        };
        for j in 0..2 {
            block_with_record(&mut ops, BlockId::Bottleneck(j), bottom);
        }
        ops.push(Op::Add {
            to: Value::Running,
            from: Value::Recurrent(bottom),
            scale: bottom,
        });
        ops.push(record("fuse_stage4".into(), Value::Running, bottom));
        for j in 0..2 {
            block_with_record(&mut ops, BlockId::Decoder1(j), bottom);
        }
        // Decoder scales 1/16, 1/8, 1/4: upsample, cross-attend to the GRViT output there,
        // add the upsampled map back, two Swin blocks (architecture §8).
        for decoder in 0..3 {
            let scale = decoder_scale(decoder);
            ops.push(Op::Split { decoder });
            ops.push(record(
                format!("PatchSplitting{}", decoder + 1),
                Value::Upsampled,
                scale,
            ));
            ops.push(Op::Copy {
                from: Value::Upsampled,
                to: Value::Running,
                scale,
            });
            for index in 0..2 {
                let block = BlockId::Query { decoder, index };
                ops.push(Op::Cross { block, scale });
                ops.push(record(block.key(), Value::Running, scale));
            }
            ops.push(Op::Add {
                to: Value::Running,
                from: Value::Upsampled,
                scale,
            });
            ops.push(record(
                format!("fuse_stage{}", scale + 1),
                Value::Running,
                scale,
            ));
            for index in 0..2 {
                block_with_record(&mut ops, BlockId::Decoder { decoder, index }, scale);
            }
        }
        ops.push(Op::EndStage(Stage::Decoder));

        ops.push(Op::Head {
            names: HeadNames {
                norm: "norm".into(),
                unflatten: "unflatten".into(),
                conv2d0: "conv2d0".into(),
                resized: "resized.ch0to7".into(),
                depth: "depth".into(),
            },
        });
        ops.push(Op::EndStage(Stage::Head));
        Self { ops }
    }
}

/// The shape a trace records `value` with: the input's for [`Value::Input`], `[1, N_s, C_s]`
/// for a position embedding, `[B, N_s, C_s]` for token rows.
pub fn record_shape(
    value: Value,
    scale: usize,
    input: [usize; 4],
    grids: &[Grid; 4],
    widths: [usize; 4],
) -> Vec<usize> {
    match value {
        Value::Input => input.to_vec(),
        Value::PositionEmbedding(i) => vec![1, grids[i].tokens(), widths[i]],
        _ => vec![input[0], grids[scale].tokens(), widths[scale]],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_names_every_traced_intermediate_once() {
        let plan = Plan::new([2, 2, 6, 2]);
        let mut names = Vec::new();
        for op in &plan.ops {
            match op {
                Op::Record { name, .. } => names.push(name.clone()),
                Op::Grvit { names: n, .. } => {
                    names.extend([n.attention.clone(), n.output.clone(), n.state.clone()])
                }
                Op::Head { names: n } => names.extend([
                    n.norm.clone(),
                    n.unflatten.clone(),
                    n.conv2d0.clone(),
                    n.resized.clone(),
                    n.depth.clone(),
                ]),
                _ => {}
            }
        }
        let count = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), count, "a trace name used twice");
        // 4 + 1 inputs, 1 + 4·2 + 3 encoder, 4·3 GRViT, 2 + 1 + 2 bottleneck, 3·6 decoder, 5 head.
        assert_eq!(count, 5 + 12 + 12 + 5 + 18 + 5);
        for want in [
            "encoder.stage2.down",
            "GRViT_3.state",
            "decoder4_query1",
            "fuse_stage1",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing");
        }
    }

    #[test]
    fn the_plan_runs_every_encoder_block_and_ends_every_stage_in_order() {
        let depths = [1, 3, 2, 5];
        let plan = Plan::new(depths);
        for (stage, &depth) in depths.iter().enumerate() {
            let blocks: Vec<usize> = plan
                .ops
                .iter()
                .filter_map(|op| match op {
                    Op::Swin {
                        block: BlockId::Encoder { stage: s, index },
                        scale,
                    } if *s == stage => {
                        assert_eq!(*scale, stage);
                        Some(*index)
                    }
                    _ => None,
                })
                .collect();
            assert_eq!(blocks, (0..depth).collect::<Vec<_>>());
        }
        let stages: Vec<Stage> = plan
            .ops
            .iter()
            .filter_map(|op| match op {
                Op::EndStage(s) => Some(*s),
                _ => None,
            })
            .collect();
        assert_eq!(
            stages,
            [Stage::Encoder, Stage::Grvit, Stage::Decoder, Stage::Head]
        );
        assert!(matches!(plan.ops.last(), Some(Op::EndStage(Stage::Head))));
    }

    #[test]
    fn block_keys_and_shifts_follow_the_checkpoint() {
        assert_eq!(
            BlockId::Encoder { stage: 2, index: 5 }.key(),
            "SwinTransformer.stages.2.blocks.5"
        );
        assert!(BlockId::Encoder { stage: 2, index: 5 }.shifted());
        assert_eq!(
            BlockId::Query {
                decoder: 0,
                index: 1
            }
            .key(),
            "decoder2_query1"
        );
        assert!(BlockId::Query {
            decoder: 0,
            index: 1
        }
        .shifted());
        assert_eq!(
            BlockId::Decoder {
                decoder: 2,
                index: 0
            }
            .key(),
            "decoder4_block0"
        );
        assert!(!BlockId::Decoder1(0).shifted());
        assert_eq!(BlockId::Bottleneck(1).key(), "resblock_1");
    }
}
