//! The whole network on host buffers: the step's [`Plan`] executed op by op, as
//! [`crate::model::Ereformer::forward`] executes it on burn tensors, with the same math and
//! order of operations, fused kernels and reused scratch buffers.

use std::sync::Arc;

use burn::tensor::TensorData;

use super::threads;

use super::attention::window_attention;
use super::gemm::gemm_serial;
use super::head::{conv3x3_tiled, relu_project_sigmoid, resize_cols, resize_rows, Taps};
use super::kernels::{
    add_assign_parallel, add_rows, gate_update_row, layer_norm_parallel, layer_norm_row,
    phi_inplace, Epilogue, LnParams,
};
use super::params::{Block, Ffn, GrvitParams, Params};
use super::threads::Workers;
use super::view::{Accumulate, BlockMut, Mat};
use crate::model::ereformer::Ereformer;
use crate::model::grid::{Grid, WindowTables};
use crate::model::interpolate::{bicubic_matrix, Corners};
use crate::model::plan::{
    record_shape, GrvitNames, HeadNames, Op, Plan, Value, ValueSlots, RESIZED_TRACE_CHANNELS,
};
use crate::model::step::{state_shapes, RecurrentState, Resolution};
use crate::model::trace::Trace;

/// The native backend's tables for one input size: window tables per scale and shift, the
/// resized position embeddings, the head's 4-tap resize tables.
#[derive(Debug, Clone)]
pub struct HostTables {
    /// `[unshifted, shifted]` per scale.
    pub windows: Vec<[WindowTables; 2]>,
    /// `P_i` `[N_i, C_i]`.
    pub pos_embeds: Vec<Vec<f32>>,
    pub head_rows: Taps,
    pub head_cols: Taps,
}

/// Reused scratch memory of [`CpuNetwork::forward`], one buffer per role; buffers only ever
/// grow, so after the first step at a size nothing more is allocated.
#[derive(Debug, Default)]
pub struct Workspace {
    /// The plan's token values, `[B·N, C]` rows each.
    values: ValueSlots<Vec<f32>>,
    /// The patch embedding's im2col rows `[B·N_0, Cin·16]`, then its product before the norm.
    patches: Vec<f32>,
    embedded: Vec<f32>,
    /// A layer's normalised input (in window slots or token rows), and the second one: the
    /// keys' and values' source of a CASC block, GRViT's state, an FFN's input.
    normed: Vec<f32>,
    normed_second: Vec<f32>,
    /// `[q | k | v]` rows (window slots, or GRViT's tokens).
    qkv: Vec<f32>,
    /// The same on token rows, before the gather into windows (mostly padded grids).
    qkv_tokens: Vec<f32>,
    /// Attention output (window slots), and on token rows after the scatter.
    attended: Vec<f32>,
    attended_tokens: Vec<f32>,
    /// An attention output's projection.
    projected: Vec<f32>,
    /// GRViT's per-head `φ(k)ᵀ v` products `[B·heads, d, d]`.
    kv_products: Vec<f32>,
    /// GRViT's update gate before the sigmoid.
    gate: Vec<f32>,
    /// An FFN's hidden activations `[rows, 4C]`.
    hidden: Vec<f32>,
    /// PatchSplitting's channel-increasing product `[B·N, 4·C_out]`.
    split_product: Vec<f32>,
    /// The head's maps: normalised with a zero border, after conv2d0, resized along the
    /// columns, resized with a zero border, after conv1.
    head_normed: Vec<f32>,
    head_conv0: Vec<f32>,
    head_columns: Vec<f32>,
    head_resized: Vec<f32>,
    head_conv1: Vec<f32>,
}

impl Workspace {
    /// Total capacity of every scratch buffer, in f32 elements.
    pub fn capacity(&self) -> usize {
        let v = &self.values;
        let single = [
            &v.running,
            &v.upsampled,
            &self.patches,
            &self.embedded,
            &self.normed,
            &self.normed_second,
            &self.qkv,
            &self.qkv_tokens,
            &self.attended,
            &self.attended_tokens,
            &self.projected,
            &self.kv_products,
            &self.gate,
            &self.hidden,
            &self.split_product,
            &self.head_normed,
            &self.head_conv0,
            &self.head_columns,
            &self.head_resized,
            &self.head_conv1,
        ];
        single.iter().map(|v| v.capacity()).sum::<usize>()
            + v.features
                .iter()
                .chain(&v.recurrent)
                .map(Vec::capacity)
                .sum::<usize>()
    }

    /// Sets a token value of the plan (`values` as `[B·N, C]` rows), for [`CpuNetwork::run`].
    pub fn set(&mut self, value: Value, values: &[f32]) {
        buf(self.value(value), values.len()).copy_from_slice(values);
    }

    /// The buffer holding a token value of the plan.
    fn value(&mut self, value: Value) -> &mut Vec<f32> {
        self.values.slot(value)
    }
}

/// `v[..len]`, growing `v` first if needed (never shrinking; stale contents are kept).
fn buf(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// Records a host buffer under `name` when the trace wants tensors.
fn put(trace: &mut Option<&mut Trace>, name: &str, shape: Vec<usize>, values: &[f32]) {
    Trace::record(trace, name, || TensorData::new(values.to_vec(), shape));
}

/// The EReFormer network as native CPU kernels, built from a loaded [`Ereformer`].
#[derive(Debug, Clone)]
pub struct CpuNetwork {
    p: Params,
    /// The step, as the burn network executes it.
    plan: Arc<Plan>,
}

impl CpuNetwork {
    /// Copies (and re-lays out) every parameter of `model`; the caller keeps it.
    pub fn new(model: &Ereformer) -> Self {
        // A clone shares the tensors' storage: nothing is copied twice.
        Self::from_model(model.clone())
    }

    /// Takes over `model`'s parameters, releasing each burn module once it is converted (the
    /// peak memory is then the native weights plus one module, not both networks).
    pub fn from_model(model: Ereformer) -> Self {
        let plan = model.plan.clone();
        Self {
            p: Params::from_model(model),
            plan,
        }
    }

    /// The step this network executes.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn widths(&self) -> [usize; 4] {
        self.p.widths
    }

    pub fn in_chans(&self) -> usize {
        self.p.in_chans
    }

    /// Precomputes what depends on the input size (any H, W ≥ 1).
    pub fn resolution(&self, height: usize, width: usize) -> Resolution<HostTables> {
        let ws = self.p.window;
        Resolution::new(height, width, |grids| {
            let windows = grids
                .iter()
                .map(|&g| {
                    [
                        WindowTables::new(g, ws, 0),
                        WindowTables::new(g, ws, ws / 2),
                    ]
                })
                .collect();
            let pos_embeds = self
                .p
                .pos_embeds
                .iter()
                .zip(grids)
                .zip(self.p.widths)
                .map(|(((pos, g), grid), c)| resize_pos_embed(pos, *g, grid, c))
                .collect();
            HostTables {
                windows,
                pos_embeds,
                head_rows: Taps::new(grids[0].h, height, Corners::Aligned),
                head_cols: Taps::new(grids[0].w, width, Corners::Aligned),
            }
        })
    }

    /// Shapes of the recurrent states for `batch` inputs of `height × width`.
    pub fn state_shapes(&self, batch: usize, height: usize, width: usize) -> [[usize; 3]; 4] {
        state_shapes(batch, height, width, self.p.widths)
    }

    /// One step: `input [B, Cin, H, W]` (NCHW, contiguous) → depth `[B, 1, H, W]`; `state` is
    /// read and replaced by the new states. Runs on the native path's own thread pool
    /// ([`super::threads`]).
    pub fn forward(
        &self,
        input: &[f32],
        dims: [usize; 4],
        state: &mut RecurrentState<Vec<f32>>,
        res: &Resolution<HostTables>,
        ws: &mut Workspace,
        trace: Option<&mut Trace>,
    ) -> Vec<f32> {
        self.run(&self.plan.ops, input, dims, state, res, ws, trace)
    }

    /// Runs `ops`, the plan or a part of it, on the values the workspace holds (a part's
    /// inputs set with [`Workspace::set`]); returns the depth if the ops end with the head
    /// (else nothing). Benchmarks time the network's parts this way.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        ops: &[Op],
        input: &[f32],
        dims: [usize; 4],
        state: &mut RecurrentState<Vec<f32>>,
        res: &Resolution<HostTables>,
        ws: &mut Workspace,
        mut trace: Option<&mut Trace>,
    ) -> Vec<f32> {
        super::threads::install(move || {
            let [batch, cin, h, w] = dims;
            assert_eq!(cin, self.p.in_chans, "input channels");
            assert_eq!((h, w), (res.height, res.width), "resolution");
            assert_eq!(input.len(), batch * cin * h * w, "input length");
            let shapes = self.state_shapes(batch, h, w);
            if state.states.is_none() {
                *state = RecurrentState::zeros(shapes);
            }
            assert!(state.fits(shapes), "state size");
            let states = state.states.as_mut().expect("states set above");
            let t = &mut trace;
            let (c, g) = (self.p.widths, res.grids);
            // Token rows `[B, N_s, C_s]` at `scale`, in floats.
            let len = |scale: usize| batch * g[scale].tokens() * c[scale];
            let mut depth = Vec::new();
            Trace::begin(t);
            for op in ops {
                match op {
                    Op::PatchEmbed => self.patch_embed(input, dims, g[0], ws),
                    Op::Swin { block, scale } => {
                        let win = &res.tables.windows[*scale][block.shifted() as usize];
                        self.swin_block(self.p.block(*block), batch, win, ws)
                    }
                    Op::Cross { block, scale } => {
                        let win = &res.tables.windows[*scale][block.shifted() as usize];
                        self.cross_block(self.p.block(*block), batch, *scale, win, ws)
                    }
                    Op::StageNorm { stage } => {
                        let norm = &self.p.norms[*stage];
                        let f = buf(&mut ws.values.features[*stage], len(*stage));
                        let rows = batch * g[*stage].tokens();
                        let (gamma, beta) = (&norm.gamma, &norm.beta);
                        layer_norm_parallel(
                            &ws.values.running,
                            f,
                            rows,
                            c[*stage],
                            gamma,
                            beta,
                            norm.eps,
                        );
                    }
                    Op::Merge { stage } => self.merge(*stage, batch, g[*stage], ws),
                    Op::Grvit { unit, names } => {
                        let i = *unit;
                        let n = g[i].tokens();
                        let s = &mut states[i];
                        self.grvit(i, batch, n, s, &res.tables.pos_embeds[i], ws, names, t);
                    }
                    Op::Copy { from, to, scale } => {
                        let source = std::mem::take(ws.value(*from));
                        let n = len(*scale);
                        buf(ws.value(*to), n).copy_from_slice(&source[..n]);
                        *ws.value(*from) = source;
                    }
                    Op::Add { to, from, scale } => {
                        let source = std::mem::take(ws.value(*from));
                        let n = len(*scale);
                        add_assign_parallel(&mut ws.value(*to)[..n], &source[..n]);
                        *ws.value(*from) = source;
                    }
                    Op::Split { decoder } => {
                        let to = crate::model::plan::decoder_scale(*decoder);
                        self.split(*decoder, batch, g[to + 1], g[to], ws)
                    }
                    Op::Head { names } => {
                        depth = self.head(batch, res, ws, names, t);
                        put(t, &names.depth, vec![batch, 1, h, w], &depth);
                    }
                    Op::Record { name, value, scale } => {
                        if Trace::wants_tensors(t) {
                            let shape = record_shape(*value, *scale, dims, &g, c);
                            match value {
                                Value::Input => put(t, name, shape, input),
                                Value::PositionEmbedding(i) => {
                                    put(t, name, shape, &res.tables.pos_embeds[*i])
                                }
                                other => {
                                    let n = len(*scale);
                                    put(t, name, shape, &ws.value(*other)[..n])
                                }
                            }
                        }
                    }
                    Op::EndStage(stage) => Trace::end(t, *stage, || {}),
                }
            }
            depth
        })
    }

    /// 4×4 stride-4 convolution over the zero-padded input (im2col + GEMM), then its LN →
    /// [`Value::Running`].
    fn patch_embed(&self, input: &[f32], dims: [usize; 4], g0: Grid, ws: &mut Workspace) {
        let [batch, cin, h, w] = dims;
        let k = cin * 16;
        let rows = batch * g0.tokens();
        let patches = buf(&mut ws.patches, rows * k);
        threads::for_each_chunk_mut(patches, k, |row, out| {
            let (b, tok) = (row / g0.tokens(), row % g0.tokens());
            let (r, c) = (tok / g0.w, tok % g0.w);
            for ci in 0..cin {
                for ky in 0..4 {
                    let y = 4 * r + ky;
                    for kx in 0..4 {
                        let x = 4 * c + kx;
                        out[ci * 16 + ky * 4 + kx] = if y < h && x < w {
                            input[((b * cin + ci) * h + y) * w + x]
                        } else {
                            0.0
                        };
                    }
                }
            }
        });
        let c0 = self.p.widths[0];
        let embedded = buf(&mut ws.embedded, rows * c0);
        self.p.embed.forward(patches, rows, k, embedded);
        let norm = &self.p.embed_norm;
        let x = buf(&mut ws.values.running, rows * c0);
        layer_norm_parallel(embedded, x, rows, c0, &norm.gamma, &norm.beta, norm.eps);
    }

    /// `x + W-MSA(LN1(x))`, then `x + FFN(LN2(x))`, on [`Value::Running`] in place.
    fn swin_block(&self, blk: &Block, batch: usize, win: &WindowTables, ws: &mut Workspace) {
        let c = blk.dim;
        let s = batch * win.slots();
        if win.mostly_padded() {
            // On the tokens, then into the windows (see `WindowTables::mostly_padded`).
            let n = batch * win.grid.tokens();
            let t = buf(&mut ws.normed, n * c);
            let ln = &blk.norm1;
            layer_norm_parallel(&ws.values.running, t, n, c, &ln.gamma, &ln.beta, ln.eps);
            let rows = buf(&mut ws.qkv_tokens, n * 3 * c);
            blk.qkv.forward(t, n, c, rows);
            let fill = blk.qkv.bias_or_zero();
            win.gather(rows, batch, 3 * c, &fill, buf(&mut ws.qkv, s * 3 * c));
            self.attend_and_project(blk, batch, win, ws);
        } else if let Some(group) = fused_window_group(batch, win) {
            window_block_fused(blk, batch, win, &mut ws.values.running, None, group);
        } else {
            let t = buf(&mut ws.normed, s * c);
            win.gather_norm(&ws.values.running, batch, c, &blk.norm1, t);
            let qkv = buf(&mut ws.qkv, s * 3 * c);
            blk.qkv.forward(t, s, c, qkv);
            self.attend_and_project(blk, batch, win, ws);
        }
        ffn(&blk.norm2, &blk.ffn, batch * win.grid.tokens(), c, ws);
    }

    /// CASC: queries [`Value::Running`] (decoder), keys and values [`Value::Recurrent`]`(scale)`.
    fn cross_block(
        &self,
        blk: &Block,
        batch: usize,
        scale: usize,
        win: &WindowTables,
        ws: &mut Workspace,
    ) {
        let c = blk.dim;
        let s = batch * win.slots();
        let (kv, norm_kv) = blk.cross.as_ref().expect("CASC block");
        if win.mostly_padded() {
            let n = batch * win.grid.tokens();
            let (ln_q, t) = (&blk.norm1, buf(&mut ws.normed, n * c));
            layer_norm_parallel(
                &ws.values.running,
                t,
                n,
                c,
                &ln_q.gamma,
                &ln_q.beta,
                ln_q.eps,
            );
            let tk = buf(&mut ws.normed_second, n * c);
            layer_norm_parallel(
                &ws.values.recurrent[scale],
                tk,
                n,
                c,
                &norm_kv.gamma,
                &norm_kv.beta,
                norm_kv.eps,
            );
            let rows = buf(&mut ws.qkv_tokens, n * 3 * c);
            blk.qkv
                .forward_to(t, n, c, rows, 3 * c, Accumulate::Overwrite);
            kv.forward_to(tk, n, c, &mut rows[c..], 3 * c, Accumulate::Overwrite);
            let mut fill = blk.qkv.bias_or_zero();
            fill.extend(kv.bias_or_zero());
            win.gather(rows, batch, 3 * c, &fill, buf(&mut ws.qkv, s * 3 * c));
            self.attend_and_project(blk, batch, win, ws);
        } else if let Some(group) = fused_window_group(batch, win) {
            let cross = Some((&ws.values.recurrent[scale][..], kv, norm_kv));
            window_block_fused(blk, batch, win, &mut ws.values.running, cross, group);
        } else {
            let t = buf(&mut ws.normed, s * c);
            win.gather_norm(&ws.values.running, batch, c, &blk.norm1, t);
            let tk = buf(&mut ws.normed_second, s * c);
            win.gather_norm(&ws.values.recurrent[scale], batch, c, norm_kv, tk);
            let qkv = buf(&mut ws.qkv, s * 3 * c);
            blk.qkv
                .forward_to(t, s, c, qkv, 3 * c, Accumulate::Overwrite);
            kv.forward_to(tk, s, c, &mut qkv[c..], 3 * c, Accumulate::Overwrite);
            self.attend_and_project(blk, batch, win, ws);
        }
        ffn(&blk.norm2, &blk.ffn, batch * win.grid.tokens(), c, ws);
    }

    /// Window attention on the `[q | k | v]` slots, `proj`, un-window and residual-add into
    /// [`Value::Running`].
    fn attend_and_project(
        &self,
        blk: &Block,
        batch: usize,
        win: &WindowTables,
        ws: &mut Workspace,
    ) {
        let c = blk.dim;
        let m = win.window * win.window;
        let s = batch * win.slots();
        let o = buf(&mut ws.attended, s * c);
        window_attention(
            &ws.qkv,
            o,
            batch * win.windows,
            m,
            c,
            blk.heads,
            &blk.bias,
            win.mask.as_deref(),
            win.windows,
        );
        if win.mostly_padded() {
            let n = batch * win.grid.tokens();
            let o_tokens = buf(&mut ws.attended_tokens, n * c);
            win.scatter(o, batch, c, o_tokens);
            let a = buf(&mut ws.projected, n * c);
            blk.proj.forward(o_tokens, n, c, a);
            add_assign_parallel(&mut ws.values.running[..n * c], a);
        } else {
            let a = buf(&mut ws.projected, s * c);
            blk.proj.forward(o, s, c, a);
            win.scatter_add(a, batch, c, &mut ws.values.running);
        }
    }

    /// Patch merge of [`Value::Running`] on grid `g` (channel-major 2×2 gather fused with its
    /// LN, then the reduction) → [`Value::Running`] on the coarser grid.
    fn merge(&self, i: usize, batch: usize, g: Grid, ws: &mut Workspace) {
        let c = self.p.widths[i];
        let out = g.coarser();
        let rows = batch * out.tokens();
        let merge = &self.p.merges[i];
        let t = buf(&mut ws.normed, rows * 4 * c);
        let x = &ws.values.running;
        threads::for_each_chunk_mut(t, 4 * c, |row, dst| {
            let (b, tok) = (row / out.tokens(), row % out.tokens());
            let (r, cc) = (tok / out.w, tok % out.w);
            GATHER.with(|cell| {
                let mut tmp = cell.borrow_mut();
                tmp.resize(4 * c, 0.0);
                for (p, (ki, kj)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                    let (sr, sc) = (2 * r + ki, 2 * cc + kj);
                    if sr < g.h && sc < g.w {
                        let src = &x[(b * g.tokens() + sr * g.w + sc) * c..][..c];
                        for (ch, &v) in src.iter().enumerate() {
                            tmp[ch * 4 + p] = v;
                        }
                    } else {
                        for ch in 0..c {
                            tmp[ch * 4 + p] = 0.0;
                        }
                    }
                }
                layer_norm_row(
                    &tmp,
                    &merge.norm.gamma,
                    &merge.norm.beta,
                    merge.norm.eps,
                    dst,
                );
            });
        });
        let x = buf(&mut ws.values.running, rows * 2 * c);
        merge.reduction.forward(t, rows, 4 * c, x);
    }

    /// PatchSplitting `k` of [`Value::Running`] (grid `from`) to grid `to` →
    /// [`Value::Upsampled`] (architecture §8, quirk 4).
    fn split(&self, k: usize, batch: usize, from: Grid, to: Grid, ws: &mut Workspace) {
        let split = &self.p.decoders[k].split;
        let cin = split.increase.d_in;
        let cout = split.increase.d_out / 4;
        let rows_in = batch * from.tokens();
        let y = buf(&mut ws.split_product, rows_in * 4 * cout);
        split.increase.forward(&ws.values.running, rows_in, cin, y);
        let u = buf(&mut ws.values.upsampled, batch * to.tokens() * cout);
        let (kept_h, kept_w) = (to.h / 2, to.w / 2);
        let y = &*y;
        threads::for_each_chunk_mut(u, cout, |row, dst| {
            let (b, tok) = (row / to.tokens(), row % to.tokens());
            let (r, c) = (tok / to.w, tok % to.w);
            let (rr, cc) = (r / 2, c / 2);
            GATHER.with(|cell| {
                let mut tmp = cell.borrow_mut();
                tmp.resize(cout, 0.0);
                if rr < kept_h && cc < kept_w && rr < from.h && cc < from.w {
                    let src = &y[(b * from.tokens() + rr * from.w + cc) * 4 * cout..][..4 * cout];
                    let p = 2 * (r % 2) + c % 2;
                    for (ch, t) in tmp.iter_mut().enumerate() {
                        *t = src[ch * 4 + p];
                    }
                } else {
                    tmp.fill(0.0);
                }
                layer_norm_row(
                    &tmp,
                    &split.norm.gamma,
                    &split.norm.beta,
                    split.norm.eps,
                    dst,
                );
            });
        });
    }

    /// GRViT_i (architecture §6) on [`Value::Feature`]`(i)` with state `s` (updated in place)
    /// → [`Value::Recurrent`]`(i)`.
    #[allow(clippy::too_many_arguments)]
    fn grvit(
        &self,
        i: usize,
        batch: usize,
        n: usize,
        s: &mut [f32],
        pos: &[f32],
        ws: &mut Workspace,
        names: &GrvitNames,
        trace: &mut Option<&mut Trace>,
    ) {
        let p: &GrvitParams = &self.p.grvits[i];
        let (c, heads) = (p.dim, p.heads);
        let d = c / heads;
        let rows = batch * n;
        let f = &ws.values.features[i][..rows * c];
        // xp = x + P.
        let xp = buf(&mut ws.values.recurrent[i], rows * c);
        threads::for_each_chunk_mut(xp, c, |row, o| {
            let x = &f[row * c..][..c];
            let pr = &pos[(row % n) * c..][..c];
            for ((o, &x), &pv) in o.iter_mut().zip(x).zip(pr) {
                *o = x + pv;
            }
        });
        let t = buf(&mut ws.normed, rows * c);
        layer_norm_parallel(xp, t, rows, c, &p.norm1.gamma, &p.norm1.beta, p.norm1.eps);
        let t2 = buf(&mut ws.normed_second, rows * c);
        layer_norm_parallel(s, t2, rows, c, &p.norm2.gamma, &p.norm2.beta, p.norm2.eps);
        let qkv = buf(&mut ws.qkv, rows * 3 * c);
        p.qkv_input.forward(t, rows, c, qkv);
        p.qkv_state
            .forward_to(t2, rows, c, qkv, 3 * c, Accumulate::Add);
        threads::for_each_chunk_mut(qkv, 3 * c * 16, |_, chunk| {
            chunk
                .chunks_mut(3 * c)
                .for_each(|row| phi_inplace(&mut row[..2 * c]))
        });
        // Associative, un-normalised linear attention: KV_h = φ(k_h)ᵀ v_h, o_h = φ(q_h) KV_h.
        let qkv = &*qkv;
        let kvm = buf(&mut ws.kv_products, batch * heads * d * d);
        threads::for_each_chunk_mut(kvm, d * d, |bh, out| {
            let (b, h) = (bh / heads, bh % heads);
            let base = &qkv[b * n * 3 * c..];
            let kt = Mat::tr(&base[c + h * d..], d, n, 3 * c);
            let v = Mat::rm(&base[2 * c + h * d..], n, d, 3 * c);
            gemm_serial(kt, v, out, d, Accumulate::Overwrite);
        });
        let kvm = &*kvm;
        let o = buf(&mut ws.attended, rows * c);
        const CHUNK: usize = 256;
        threads::for_each_chunk_mut(o, CHUNK * c, |ci, oc| {
            let r0 = ci * CHUNK;
            let nr = oc.len() / c;
            // Rows of one chunk may straddle two batch elements: split at the boundary.
            let mut r = 0;
            while r < nr {
                let row = r0 + r;
                let b = row / n;
                let take = ((b + 1) * n - row).min(nr - r);
                for h in 0..heads {
                    let q = Mat::rm(&qkv[row * 3 * c + h * d..], take, d, 3 * c);
                    let kv = Mat::rm(&kvm[(b * heads + h) * d * d..], d, d, d);
                    gemm_serial(q, kv, &mut oc[r * c + h * d..], c, Accumulate::Overwrite);
                }
                r += take;
            }
        });
        let a = buf(&mut ws.projected, rows * c);
        p.proj.forward(o, rows, c, a);
        // out = xp + a.
        let out = &mut ws.values.recurrent[i][..rows * c];
        add_assign_parallel(out, a);
        // u = σ(gate([x ; s])), s' = s(1 − u) + a·u.
        let gate = buf(&mut ws.gate, rows * c);
        let whole = Accumulate::Overwrite;
        p.gate
            .forward_cols(f, rows, c, gate, c, whole, 0, c, Epilogue::None);
        let bias = p.gate.bias_epilogue();
        p.gate
            .forward_cols(s, rows, c, gate, c, Accumulate::Add, c, c, bias);
        let a = &ws.projected[..rows * c];
        threads::for_each_chunk_mut(&mut s[..rows * c], c * 64, |i, s| {
            let at = i * c * 64..i * c * 64 + s.len();
            gate_update_row(&gate[at.clone()], &a[at], s)
        });
        let shape = || vec![batch, n, c];
        put(trace, &names.attention, shape(), a);
        // The MLP on the output, in place: the FFN works on the running value's buffer.
        std::mem::swap(&mut ws.values.running, &mut ws.values.recurrent[i]);
        ffn(&p.norm3, &p.mlp, rows, c, ws);
        std::mem::swap(&mut ws.values.running, &mut ws.values.recurrent[i]);
        put(
            trace,
            &names.output,
            shape(),
            &ws.values.recurrent[i][..rows * c],
        );
        put(trace, &names.state, shape(), s);
    }

    /// LN (eps 1e-6) → conv2d0 (3×3) → bicubic (align corners) to H×W → 3×3 + ReLU → 1×1 →
    /// sigmoid, per batch element. Maps are kept channel-last with a one-pixel zero border so
    /// each 3×3 convolution is nine shifted GEMMs over the flattened padded rows.
    fn head(
        &self,
        batch: usize,
        res: &Resolution<HostTables>,
        ws: &mut Workspace,
        names: &HeadNames,
        trace: &mut Option<&mut Trace>,
    ) -> Vec<f32> {
        let g0 = res.grids[0];
        let (h0, w0) = (g0.h, g0.w);
        let (hh, ww) = (res.height, res.width);
        let c0 = self.p.widths[0];
        let conv0 = &self.p.conv2d0;
        let conv1 = &self.p.conv1;
        let (mid, hidden) = (conv0.cout, conv1.cout);
        let wp0 = w0 + 2;
        let wp1 = ww + 2;
        let mut depth = vec![0.0f32; batch * hh * ww];
        let recording = Trace::wants_tensors(trace);
        let mut rec_norm = Vec::new();
        let mut rec_unflat = Vec::new();
        let mut rec_conv0 = Vec::new();
        let mut rec_resized = Vec::new();
        for b in 0..batch {
            let y = &ws.values.running[b * g0.tokens() * c0..(b + 1) * g0.tokens() * c0];
            let norm = &self.p.head_norm;
            let pad0 = buf(&mut ws.head_normed, (h0 + 3) * wp0 * c0);
            pad0.fill(0.0);
            threads::for_each_chunk_mut(
                &mut pad0[wp0 * c0..(h0 + 1) * wp0 * c0],
                wp0 * c0,
                |r, prow| {
                    for col in 0..w0 {
                        let src = &y[(r * w0 + col) * c0..][..c0];
                        layer_norm_row(
                            src,
                            &norm.gamma,
                            &norm.beta,
                            norm.eps,
                            &mut prow[(col + 1) * c0..][..c0],
                        );
                    }
                },
            );
            if recording {
                for r in 0..h0 {
                    for col in 0..w0 {
                        rec_norm.extend_from_slice(&pad0[((r + 1) * wp0 + col + 1) * c0..][..c0]);
                    }
                }
                for ch in 0..c0 {
                    for r in 0..h0 {
                        for col in 0..w0 {
                            rec_unflat.push(pad0[((r + 1) * wp0 + col + 1) * c0 + ch]);
                        }
                    }
                }
            }
            let out0 = buf(&mut ws.head_conv0, h0 * wp0 * mid);
            conv3x3_tiled(pad0, h0, wp0, conv0, out0, 8, |tile| {
                let rows = tile.len() / mid;
                add_rows(BlockMut::new(tile, rows, mid, mid), &conv0.bias)
            });
            if recording {
                for ch in 0..mid {
                    for r in 0..h0 {
                        for col in 0..w0 {
                            rec_conv0.push(out0[(r * wp0 + col) * mid + ch]);
                        }
                    }
                }
            }
            // Bicubic: columns (w0 → W) on the h0 rows, then rows (h0 → H) into the padded map.
            let cols = buf(&mut ws.head_columns, h0 * ww * mid);
            resize_cols(out0, h0, wp0, mid, &res.tables.head_cols, cols, ww);
            let pad1 = buf(&mut ws.head_resized, (hh + 3) * wp1 * mid);
            resize_rows(cols, ww, mid, &res.tables.head_rows, pad1, hh, wp1);
            if recording {
                let chans = mid.min(RESIZED_TRACE_CHANNELS);
                for ch in 0..chans {
                    for r in 0..hh {
                        for col in 0..ww {
                            rec_resized.push(pad1[((r + 1) * wp1 + col + 1) * mid + ch]);
                        }
                    }
                }
            }
            let out1 = buf(&mut ws.head_conv1, hh * wp1 * hidden);
            let (w2, b2) = (&self.p.conv2.0, self.p.conv2.1);
            let b1 = &conv1.bias;
            conv3x3_tiled(pad1, hh, wp1, conv1, out1, 8, |tile| {
                relu_project_sigmoid(tile, hidden, b1, w2, b2)
            });
            let dst = &mut depth[b * hh * ww..(b + 1) * hh * ww];
            for r in 0..hh {
                for col in 0..ww {
                    dst[r * ww + col] = out1[(r * wp1 + col) * hidden];
                }
            }
        }
        if recording {
            put(trace, &names.norm, vec![batch, g0.tokens(), c0], &rec_norm);
            put(
                trace,
                &names.unflatten,
                vec![batch, c0, h0, w0],
                &rec_unflat,
            );
            put(trace, &names.conv2d0, vec![batch, mid, h0, w0], &rec_conv0);
            let kept = mid.min(RESIZED_TRACE_CHANNELS);
            put(
                trace,
                &names.resized,
                vec![batch, kept, hh, ww],
                &rec_resized,
            );
        }
        depth
    }
}

thread_local! {
    static GATHER: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A task's scratch for [`window_block_fused`]: its slots' normalised rows (queries, and the
/// keys' and values' source in a CASC block), `[q | k | v]`, the attention output and its
/// projection.
#[derive(Default)]
struct WindowScratch {
    t: Vec<f32>,
    tk: Vec<f32>,
    qkv: Vec<f32>,
    o: Vec<f32>,
    a: Vec<f32>,
}

thread_local! {
    static WINDOW_GROUP: std::cell::RefCell<WindowScratch> =
        std::cell::RefCell::new(WindowScratch::default());
}

/// Windows a task of [`window_block_fused`] takes, when the block runs that way (at least
/// three groups a worker). Among groups of 1–8 windows the one whose slots waste the least of
/// the tile unit's 32-row product blocks (5 windows of 49 slots: 245 of 256 rows), the larger
/// on a tie. The result is the separate passes' bit for bit, in less time (decision 0010).
fn fused_window_group(batch: usize, win: &WindowTables) -> Option<usize> {
    let m = win.window * win.window;
    let windows = batch * win.windows;
    let workers = threads::current_num_threads();
    (1..=8)
        .filter(|&g| windows.div_ceil(g) >= 3 * workers)
        .min_by_key(|&g| {
            let rows = g * m;
            // Wasted rows per 1,000 (then the larger group).
            (
                (rows.next_multiple_of(32) - rows) * 1000 / rows,
                usize::MAX - g,
            )
        })
}

/// `x + W-MSA(LN1(x))` (with `cross = (source, kv, its LN)` the CASC block's cross-attention,
/// keys and values from the source) on `x` in place, a group of `group` windows a task from
/// the gather to the residual: LN into the windows, the qkv (and kv) products, the attention,
/// `proj`, and the add back onto the windows' tokens, all in the task's cache.
///
/// Each step is the separate passes' (the same row norm, tile products, which treat every
/// row alike, attention kernel and add), so the result is theirs bit for bit; what goes is
/// the whole-layer `[q | k | v]`, attention and projection buffers and their traffic.
fn window_block_fused(
    blk: &Block,
    batch: usize,
    win: &WindowTables,
    x: &mut [f32],
    cross: Option<(&[f32], &super::gemm::Linear, &LnParams)>,
    group: usize,
) {
    let c = blk.dim;
    let m = win.window * win.window;
    let n = win.grid.tokens();
    let total = batch * win.windows;
    assert!(
        x.len() >= batch * n * c,
        "{batch}×{n} tokens of {c} in {}",
        x.len()
    );
    let xptr = super::threads::SharedMut::new(x);
    let task = |gi: usize| {
        let (w0, w1) = (gi * group, ((gi + 1) * group).min(total));
        let rows = (w1 - w0) * m;
        WINDOW_GROUP.with(|cell| {
            let sc = &mut *cell.borrow_mut();
            // SAFETY: every token has exactly one slot, so the tasks' token rows are disjoint;
            // this task alone reads and then writes the rows of its slots' tokens (inside `x`,
            // asserted above).
            let x_row = |r: usize| unsafe { std::slice::from_raw_parts_mut(xptr.at(r * c), c) };
            let gather_norm = |src: Option<&[f32]>, ln: &LnParams, out: &mut Vec<f32>| {
                out.resize(rows * c, 0.0);
                for (i, row) in out.chunks_mut(c).enumerate() {
                    match win.token_row(w0 * m + i) {
                        Some(r) => {
                            let src = src.map_or(&*x_row(r), |s| &s[r * c..][..c]);
                            layer_norm_row(src, &ln.gamma, &ln.beta, ln.eps, row)
                        }
                        None => row.fill(0.0),
                    }
                }
            };
            gather_norm(None, &blk.norm1, &mut sc.t);
            sc.qkv.resize(rows * 3 * c, 0.0);
            match cross {
                None => blk.qkv.forward(&sc.t, rows, c, &mut sc.qkv),
                Some((source, kv, norm_kv)) => {
                    gather_norm(Some(source), norm_kv, &mut sc.tk);
                    let (qkv, rest) = (&mut sc.qkv, Accumulate::Overwrite);
                    blk.qkv.forward_to(&sc.t, rows, c, qkv, 3 * c, rest);
                    kv.forward_to(&sc.tk, rows, c, &mut qkv[c..], 3 * c, rest);
                }
            }
            sc.o.resize(rows * c, 0.0);
            for w in w0..w1 {
                let wi = w % win.windows;
                let mask = win.mask.as_deref().map(|mk| &mk[wi * m * m..][..m * m]);
                let at = w - w0;
                super::attention::window_attention_one(
                    &sc.qkv[at * m * 3 * c..][..m * 3 * c],
                    &mut sc.o[at * m * c..][..m * c],
                    m,
                    c,
                    blk.heads,
                    &blk.bias,
                    mask,
                );
            }
            sc.a.resize(rows * c, 0.0);
            blk.proj.forward(&sc.o, rows, c, &mut sc.a);
            for (i, a) in sc.a.chunks(c).enumerate() {
                if let Some(r) = win.token_row(w0 * m + i) {
                    super::kernels::add_assign(x_row(r), a);
                }
            }
        });
    };
    threads::for_each(total.div_ceil(group), task);
}

/// Rows of one task of [`ffn_fused`]: two of the vector kernels' 48-row blocks.
const FFN_GROUP_ROWS: usize = 96;

/// Rows a worker needs before the FFN runs as one chain of products a task; with fewer, the
/// separate products' column split keeps the cores busier. 256 (≥ 512 rows on 2 threads)
/// fuses the FFNs of the first two scales; 128 or 32 measured no better on the tile unit.
const FUSED_FFN_ROWS_PER_WORKER: usize = 256;

/// A task's scratch for [`ffn_fused`]: its rows normalised and their hidden activations.
#[derive(Default)]
struct FfnScratch {
    normed: Vec<f32>,
    hidden: Vec<f32>,
}

thread_local! {
    static FFN: std::cell::RefCell<FfnScratch> = std::cell::RefCell::new(FfnScratch::default());
}

/// `x ← x + fc2(GELU(fc1(LN(x))))` on `rows` rows of `x`, [`FFN_GROUP_ROWS`] rows a task from
/// the layer norm to the residual, the hidden activations (four times the width of `x`) in
/// the task's cache instead of a whole-layer buffer written once and read back.
///
/// Each step is the separate passes' (the same row norm, products, which treat every row
/// alike, and epilogues), so the result is theirs bit for bit, in less time (decision 0010).
fn ffn_fused(norm: &LnParams, f: &Ffn, x: &mut [f32], rows: usize, c: usize) {
    let hd = f.fc1.d_out;
    threads::for_each_chunk_mut(&mut x[..rows * c], FFN_GROUP_ROWS * c, |_, xr| {
        FFN.with(|cell| {
            let sc = &mut *cell.borrow_mut();
            let n = xr.len() / c;
            sc.normed.resize(n * c, 0.0);
            for (row, out) in xr.chunks(c).zip(sc.normed.chunks_mut(c)) {
                layer_norm_row(row, &norm.gamma, &norm.beta, norm.eps, out);
            }
            sc.hidden.resize(n * hd, 0.0);
            f.fc1.forward_gelu(&sc.normed, n, c, &mut sc.hidden);
            f.fc2.forward_to(&sc.hidden, n, hd, xr, c, Accumulate::Add);
        });
    });
}

/// `x ← x + fc2(GELU(fc1(LN(x))))` on [`Value::Running`]: with enough rows as one chain of products a
/// task, on the tile unit [`super::amx::ffn_rows`] (32 rows a task; [`ffn_fused`] is slower
/// there, decision 0010), else [`ffn_fused`].
fn ffn(norm: &LnParams, f: &Ffn, rows: usize, c: usize, ws: &mut Workspace) {
    if rows >= FUSED_FFN_ROWS_PER_WORKER * threads::current_num_threads() {
        if let (Some(fc1), Some(fc2)) = (f.fc1.weight.tiles(), f.fc2.weight.tiles()) {
            let (first, second) = (f.fc1.gelu_epilogue(), f.fc2.accumulating_epilogue());
            let normalise = |row: &[f32], out: &mut [f32]| {
                layer_norm_row(row, &norm.gamma, &norm.beta, norm.eps, out)
            };
            let x = &mut ws.values.running;
            super::amx::ffn_rows(x, rows, normalise, fc1, first, fc2, second, Workers::Pool);
        } else {
            ffn_fused(norm, f, &mut ws.values.running, rows, c);
        }
        return;
    }
    let t = buf(&mut ws.normed_second, rows * c);
    layer_norm_parallel(
        &ws.values.running,
        t,
        rows,
        c,
        &norm.gamma,
        &norm.beta,
        norm.eps,
    );
    let hd = f.fc1.d_out;
    let h = buf(&mut ws.hidden, rows * hd);
    f.fc1.forward_gelu(t, rows, c, h);
    let x = &mut ws.values.running[..rows * c];
    f.fc2.forward_to(h, rows, hd, x, c, Accumulate::Add);
}

/// `pos [G², C]` viewed as `[C, G, G]`, bicubic (align_corners=False) to the grid, as `[N, C]`
/// (architecture §5), with the same f32 resampling matrices as the burn path.
fn resize_pos_embed(pos: &[f32], g: usize, grid: Grid, c: usize) -> Vec<f32> {
    let ry = bicubic_matrix(g, grid.h, Corners::PixelCentres);
    let rx = bicubic_matrix(g, grid.w, Corners::PixelCentres);
    // First along x: tmp[gy, X, c] = Σ_gx rx[X, gx] pos[gy·G + gx, c].
    let mut tmp = vec![0.0f32; g * grid.w * c];
    for gy in 0..g {
        for xx in 0..grid.w {
            let dst = &mut tmp[(gy * grid.w + xx) * c..][..c];
            for gx in 0..g {
                let wv = rx[xx * g + gx];
                if wv != 0.0 {
                    let src = &pos[(gy * g + gx) * c..][..c];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += wv * s;
                    }
                }
            }
        }
    }
    let mut out = vec![0.0f32; grid.tokens() * c];
    for yy in 0..grid.h {
        for gy in 0..g {
            let wv = ry[yy * g + gy];
            if wv != 0.0 {
                for xx in 0..grid.w {
                    let src = &tmp[(gy * grid.w + xx) * c..][..c];
                    let dst = &mut out[(yy * grid.w + xx) * c..][..c];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += wv * s;
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::cpu::attention::expand_bias;
    use crate::model::cpu::gemm::Linear;

    fn values(count: usize, seed: usize) -> Vec<f32> {
        (0..count)
            .map(|i| (((i * 7919 + seed * 104_729) % 1000) as f32 * 1e-3 - 0.5) * 0.4)
            .collect()
    }

    fn norm(c: usize, seed: usize) -> LnParams {
        LnParams {
            gamma: values(c, seed).iter().map(|v| 1.0 + v).collect(),
            beta: values(c, seed + 1),
            eps: 1e-5,
        }
    }

    fn bitwise_equal(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    fn linear(d_in: usize, d_out: usize, seed: usize) -> Linear {
        Linear::new(
            values(d_in * d_out, seed),
            Some(values(d_out, seed + 1)),
            d_in,
            d_out,
        )
    }

    #[test]
    fn fused_ffn_is_the_separate_passes_bit_for_bit() {
        // A ragged last group; with and without biases; widths on the tile unit (where the CPU
        // has one) and below it.
        for (rows, c, hd, biases) in [(250, 96, 384, true), (100, 40, 160, false)] {
            let bias = |n: usize, seed: usize| biases.then(|| values(n, seed));
            let f = Ffn {
                fc1: Linear::new(values(c * hd, 1), bias(hd, 2), c, hd),
                fc2: Linear::new(values(hd * c, 3), bias(c, 4), hd, c),
            };
            let ln = norm(c, 5);
            let x = values(rows * c, 6);
            let mut normed = vec![0.0; rows * c];
            layer_norm_parallel(&x, &mut normed, rows, c, &ln.gamma, &ln.beta, ln.eps);
            let mut hidden = vec![0.0; rows * hd];
            f.fc1.forward_gelu(&normed, rows, c, &mut hidden);
            let mut want = x.clone();
            f.fc2
                .forward_to(&hidden, rows, hd, &mut want, c, Accumulate::Add);
            let mut got = x.clone();
            threads::install(|| ffn_fused(&ln, &f, &mut got, rows, c));
            assert!(
                bitwise_equal(&got, &want),
                "{rows} rows of {c} → {hd}, biases {biases}"
            );
            assert_ne!(got, x, "the FFN added nothing");
        }
    }

    #[test]
    fn fused_window_block_is_the_separate_passes_bit_for_bit() {
        // 96 channels in 3 heads of 32 (the specialised kernel, and the tile unit where the
        // CPU has one), a 19×30 grid: padded windows, shifted and not; self- and
        // cross-attention; groups that do and do not divide the windows.
        let (c, heads, ws, batch) = (96, 3, 7, 2);
        let grid = Grid { h: 19, w: 30 };
        let table = values((2 * ws - 1) * (2 * ws - 1) * heads, 40);
        for (shift, cross, group) in [(3, false, 5), (0, false, 2), (3, true, 3), (0, true, 1)] {
            let win = WindowTables::new(grid, ws, shift);
            let kv = cross.then(|| (linear(c, 2 * c, 30), norm(c, 32)));
            let blk = Block {
                dim: c,
                heads,
                shifted: shift > 0,
                norm1: norm(c, 1),
                qkv: linear(c, if cross { c } else { 3 * c }, 3),
                cross: kv,
                proj: linear(c, c, 5),
                bias: expand_bias(&table, heads, ws),
                norm2: norm(c, 7),
                ffn: Ffn {
                    fc1: linear(c, 4 * c, 9),
                    fc2: linear(4 * c, c, 11),
                },
            };
            let n = batch * grid.tokens();
            let x = values(n * c, 20);
            let source = values(n * c, 21);
            // The separate passes (as `swin_block` / `cross_block` and `attend_and_project`).
            let s = batch * win.slots();
            let m = ws * ws;
            let mut t = vec![0.0; s * c];
            win.gather_norm(&x, batch, c, &blk.norm1, &mut t);
            let mut qkv = vec![0.0; s * 3 * c];
            match &blk.cross {
                None => blk.qkv.forward(&t, s, c, &mut qkv),
                Some((kv, norm_kv)) => {
                    let mut tk = vec![0.0; s * c];
                    win.gather_norm(&source, batch, c, norm_kv, &mut tk);
                    blk.qkv
                        .forward_to(&t, s, c, &mut qkv, 3 * c, Accumulate::Overwrite);
                    kv.forward_to(&tk, s, c, &mut qkv[c..], 3 * c, Accumulate::Overwrite);
                }
            }
            let mut o = vec![0.0; s * c];
            let mask = win.mask.as_deref();
            let windows = batch * win.windows;
            window_attention(
                &qkv,
                &mut o,
                windows,
                m,
                c,
                heads,
                &blk.bias,
                mask,
                win.windows,
            );
            let mut a = vec![0.0; s * c];
            blk.proj.forward(&o, s, c, &mut a);
            let mut want = x.clone();
            win.scatter_add(&a, batch, c, &mut want);

            let mut got = x.clone();
            let kv_source = blk.cross.as_ref().map(|(kv, ln)| (&source[..], kv, ln));
            threads::install(|| window_block_fused(&blk, batch, &win, &mut got, kv_source, group));
            assert!(
                bitwise_equal(&got, &want),
                "shift {shift}, cross {cross:?}, group {group}"
            );
            assert_ne!(got, x, "the block added nothing");
        }
    }
}
