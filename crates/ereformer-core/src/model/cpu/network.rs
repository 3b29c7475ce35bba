//! The whole network on host buffers: same math, same quirks and same order of operations as
//! [`crate::model::Ereformer::forward`], with fused kernels and reused scratch buffers.

use std::collections::BTreeMap;
use std::time::Instant;

use super::threads;

use super::attention::window_attention;
use super::gemm::gemm_serial;
use super::head::{conv3x3_tiled, relu_project_sigmoid, resize_cols, resize_rows, Taps};
use super::kernels::{
    add_assign_parallel, add_rows, gate_update_row, layer_norm_parallel, layer_norm_row,
    phi_inplace, Epilogue, LnParams,
};
use super::params::{Block, Ffn, GrvitParams, Params};
use super::view::{BlockMut, Mat};
use crate::model::ereformer::{Ereformer, Stage};
use crate::model::grid::{scale_grids, Grid, WindowTables};
use crate::model::interpolate::bicubic_matrix;

/// Everything that depends on the input size: window tables per scale and shift, the resized
/// position embeddings, the head's 4-tap resize tables.
#[derive(Debug, Clone)]
pub struct CpuResolution {
    pub height: usize,
    pub width: usize,
    pub grids: [Grid; 4],
    /// `[unshifted, shifted]` per scale.
    pub windows: Vec<[WindowTables; 2]>,
    /// `P_i` `[N_i, C_i]`.
    pub pos_embeds: Vec<Vec<f32>>,
    pub head_rows: Taps,
    pub head_cols: Taps,
}

/// The four recurrent states as host buffers `[B, N_i, C_i]`; zeros after a reset (architecture
/// §6.3: a missing state is zeros).
#[derive(Debug, Clone, Default)]
pub struct CpuState {
    pub batch: usize,
    pub size: (usize, usize),
    pub states: [Vec<f32>; 4],
}

impl CpuState {
    /// Zero states for `batch` inputs of `height × width`.
    pub fn zeros(net: &CpuNetwork, batch: usize, height: usize, width: usize) -> Self {
        let grids = scale_grids(height, width);
        Self {
            batch,
            size: (height, width),
            states: std::array::from_fn(|i| vec![0.0; batch * grids[i].tokens() * net.widths()[i]]),
        }
    }

    pub fn fits(&self, batch: usize, height: usize, width: usize) -> bool {
        self.batch == batch && self.size == (height, width)
    }
}

/// Reused scratch memory of [`CpuNetwork::forward`]; buffers only ever grow, so after the first
/// step at a size nothing more is allocated.
#[derive(Debug, Default)]
pub struct Workspace {
    x: Vec<f32>,
    t: Vec<f32>,
    t2: Vec<f32>,
    qkv: Vec<f32>,
    o: Vec<f32>,
    a: Vec<f32>,
    hid: Vec<f32>,
    u: Vec<f32>,
    kvm: Vec<f32>,
    feats: [Vec<f32>; 4],
    outs: [Vec<f32>; 4],
    pad0: Vec<f32>,
    conv0: Vec<f32>,
    cols: Vec<f32>,
    pad1: Vec<f32>,
    conv1: Vec<f32>,
}

impl Workspace {
    /// Total capacity of every scratch buffer, in f32 elements.
    pub fn capacity(&self) -> usize {
        let single = [
            &self.x,
            &self.t,
            &self.t2,
            &self.qkv,
            &self.o,
            &self.a,
            &self.hid,
            &self.u,
            &self.kvm,
            &self.pad0,
            &self.conv0,
            &self.cols,
            &self.pad1,
            &self.conv1,
        ];
        single.iter().map(|v| v.capacity()).sum::<usize>()
            + self
                .feats
                .iter()
                .chain(&self.outs)
                .map(Vec::capacity)
                .sum::<usize>()
    }
}

/// `v[..len]`, growing `v` first if needed (never shrinking; stale contents are kept).
fn buf(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// What a native step records: named intermediates (names as in [`crate::model::Trace`]) and
/// the time spent in each stage.
#[derive(Debug, Default)]
pub struct CpuTrace {
    pub record_tensors: bool,
    pub time_stages: bool,
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    pub stage_seconds: BTreeMap<Stage, f64>,
}

struct Rec<'a> {
    trace: Option<&'a mut CpuTrace>,
    start: Instant,
}

impl Rec<'_> {
    fn on(&self) -> bool {
        self.trace.as_ref().is_some_and(|t| t.record_tensors)
    }

    fn put(&mut self, name: &str, shape: Vec<usize>, values: &[f32]) {
        if let Some(t) = self.trace.as_deref_mut() {
            if t.record_tensors {
                t.tensors.insert(name.to_owned(), (shape, values.to_vec()));
            }
        }
    }

    fn end(&mut self, stage: Stage) {
        if let Some(t) = self.trace.as_deref_mut() {
            if t.time_stages {
                let now = Instant::now();
                *t.stage_seconds.entry(stage).or_default() += (now - self.start).as_secs_f64();
                self.start = now;
            }
        }
    }
}

/// The EReFormer network as native CPU kernels, built from a loaded [`Ereformer`].
#[derive(Debug, Clone)]
pub struct CpuNetwork {
    p: Params,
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
        Self {
            p: Params::from_model(model),
        }
    }

    pub fn widths(&self) -> [usize; 4] {
        self.p.widths
    }

    pub fn in_chans(&self) -> usize {
        self.p.in_chans
    }

    /// Precomputes what depends on the input size (any H, W ≥ 1).
    pub fn resolution(&self, height: usize, width: usize) -> CpuResolution {
        let ws = self.p.window;
        let grids = scale_grids(height, width);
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
        CpuResolution {
            height,
            width,
            grids,
            windows,
            pos_embeds,
            head_rows: Taps::new(grids[0].h, height, true),
            head_cols: Taps::new(grids[0].w, width, true),
        }
    }

    /// One step: `input [B, Cin, H, W]` (NCHW, contiguous) → depth `[B, 1, H, W]`; `state` is
    /// read and replaced by the new states. Runs on the native path's own thread pool
    /// ([`super::threads`]).
    pub fn forward(
        &self,
        input: &[f32],
        dims: [usize; 4],
        state: &mut CpuState,
        res: &CpuResolution,
        ws: &mut Workspace,
        trace: Option<&mut CpuTrace>,
    ) -> Vec<f32> {
        super::threads::install(|| self.forward_on_pool(input, dims, state, res, ws, trace))
    }

    fn forward_on_pool(
        &self,
        input: &[f32],
        dims: [usize; 4],
        state: &mut CpuState,
        res: &CpuResolution,
        ws: &mut Workspace,
        trace: Option<&mut CpuTrace>,
    ) -> Vec<f32> {
        let [batch, cin, h, w] = dims;
        assert_eq!(cin, self.p.in_chans, "input channels");
        assert_eq!((h, w), (res.height, res.width), "resolution");
        assert!(state.fits(batch, h, w), "state size");
        assert_eq!(input.len(), batch * cin * h * w, "input length");
        let mut rec = Rec {
            trace,
            start: Instant::now(),
        };
        let c = self.p.widths;
        let g = res.grids;
        if rec.on() {
            for (i, p) in res.pos_embeds.iter().enumerate() {
                rec.put(
                    &format!("pos_embed_{i}.resized"),
                    vec![1, g[i].tokens(), c[i]],
                    p,
                );
            }
            rec.put("input", dims.to_vec(), input);
        }

        // Encoder.
        self.patch_embed(input, dims, g[0], ws);
        rec.put(
            "encoder.patch_embed",
            vec![batch, g[0].tokens(), c[0]],
            &ws.x[..batch * g[0].tokens() * c[0]],
        );
        for i in 0..4 {
            let n = g[i].tokens();
            for blk in &self.p.stages[i] {
                self.swin_block(blk, batch, &res.windows[i][blk.shifted as usize], ws);
            }
            let len = batch * n * c[i];
            rec.put(
                &format!("encoder.stage{i}.raw"),
                vec![batch, n, c[i]],
                &ws.x[..len],
            );
            let norm = &self.p.norms[i];
            let f = buf(&mut ws.feats[i], len);
            layer_norm_parallel(&ws.x, f, batch * n, c[i], &norm.gamma, &norm.beta, norm.eps);
            rec.put(&format!("encoder.stage{i}"), vec![batch, n, c[i]], f);
            if i < 3 {
                self.merge(i, batch, g[i], ws);
                let m = g[i + 1].tokens();
                rec.put(
                    &format!("encoder.stage{i}.down"),
                    vec![batch, m, c[i + 1]],
                    &ws.x[..batch * m * c[i + 1]],
                );
            }
        }
        rec.end(Stage::Encoder);

        for i in 0..4 {
            self.grvit(
                i,
                batch,
                g[i].tokens(),
                &mut state.states[i],
                &res.pos_embeds[i],
                ws,
                &mut rec,
            );
        }
        rec.end(Stage::Grvit);

        // Bottleneck and decoder.
        let (n3, c3) = (g[3].tokens(), c[3]);
        let len3 = batch * n3 * c3;
        buf(&mut ws.x, len3).copy_from_slice(&ws.outs[3][..len3]);
        for (j, blk) in self.p.resblocks.iter().enumerate() {
            self.swin_block(blk, batch, &res.windows[3][blk.shifted as usize], ws);
            rec.put(&format!("resblock_{j}"), vec![batch, n3, c3], &ws.x[..len3]);
        }
        add_assign_parallel(&mut ws.x[..len3], &ws.outs[3][..len3]);
        rec.put("fuse_stage4", vec![batch, n3, c3], &ws.x[..len3]);
        for (j, blk) in self.p.decoder1.iter().enumerate() {
            self.swin_block(blk, batch, &res.windows[3][blk.shifted as usize], ws);
            rec.put(
                &format!("decoder1_block{j}"),
                vec![batch, n3, c3],
                &ws.x[..len3],
            );
        }
        for (k, dec) in self.p.decoders.iter().enumerate() {
            let scale = 2 - k;
            let name = k + 2;
            let (n, cs) = (g[scale].tokens(), c[scale]);
            let len = batch * n * cs;
            self.split(k, batch, g[scale + 1], g[scale], ws);
            rec.put(
                &format!("PatchSplitting{}", k + 1),
                vec![batch, n, cs],
                &ws.u[..len],
            );
            buf(&mut ws.x, len).copy_from_slice(&ws.u[..len]);
            for (j, blk) in dec.queries.iter().enumerate() {
                self.cross_block(
                    blk,
                    batch,
                    scale,
                    &res.windows[scale][blk.shifted as usize],
                    ws,
                );
                rec.put(
                    &format!("decoder{name}_query{j}"),
                    vec![batch, n, cs],
                    &ws.x[..len],
                );
            }
            add_assign_parallel(&mut ws.x[..len], &ws.u[..len]);
            rec.put(
                &format!("fuse_stage{}", scale + 1),
                vec![batch, n, cs],
                &ws.x[..len],
            );
            for (j, blk) in dec.blocks.iter().enumerate() {
                self.swin_block(blk, batch, &res.windows[scale][blk.shifted as usize], ws);
                rec.put(
                    &format!("decoder{name}_block{j}"),
                    vec![batch, n, cs],
                    &ws.x[..len],
                );
            }
        }
        rec.end(Stage::Decoder);

        let depth = self.head(batch, res, ws, &mut rec);
        rec.end(Stage::Head);
        rec.put("depth", vec![batch, 1, h, w], &depth);
        depth
    }

    /// Kernel benchmarks: runs one part of the network at `res` on a deterministic input
    /// (`part`: `"merge0"`, `"split2"`, `"grvit0"`, `"block0"` (the first encoder block),
    /// `"head"`).
    #[doc(hidden)]
    pub fn bench_part(&self, part: &str, res: &CpuResolution, ws: &mut Workspace) {
        super::threads::install(|| self.bench_part_on_pool(part, res, ws))
    }

    fn bench_part_on_pool(&self, part: &str, res: &CpuResolution, ws: &mut Workspace) {
        let g = res.grids;
        let c = self.p.widths;
        let fill = |v: &mut Vec<f32>, len: usize| {
            let b = buf(v, len);
            for (i, x) in b.iter_mut().enumerate() {
                *x = ((i * 7919) % 1000) as f32 * 1e-3 - 0.5;
            }
        };
        let (name, idx) = part.split_at(part.len() - 1);
        let i: usize = idx.parse().unwrap_or(0);
        match name {
            "merge" => {
                fill(&mut ws.x, g[i].tokens() * c[i]);
                self.merge(i, 1, g[i], ws);
            }
            "split" => {
                let scale = 2 - i;
                fill(&mut ws.x, g[scale + 1].tokens() * c[scale + 1]);
                self.split(i, 1, g[scale + 1], g[scale], ws);
            }
            "grvit" => {
                fill(&mut ws.feats[i], g[i].tokens() * c[i]);
                let mut s = vec![0.1; g[i].tokens() * c[i]];
                let mut rec = Rec {
                    trace: None,
                    start: Instant::now(),
                };
                self.grvit(
                    i,
                    1,
                    g[i].tokens(),
                    &mut s,
                    &res.pos_embeds[i],
                    ws,
                    &mut rec,
                );
            }
            "block" => {
                fill(&mut ws.x, g[0].tokens() * c[0]);
                let blk = &self.p.stages[0][i];
                self.swin_block(blk, 1, &res.windows[0][blk.shifted as usize], ws);
            }
            "hea" => {
                fill(&mut ws.x, g[0].tokens() * c[0]);
                let mut rec = Rec {
                    trace: None,
                    start: Instant::now(),
                };
                self.head(1, res, ws, &mut rec);
            }
            other => panic!("unknown part {other}"),
        }
    }

    /// 4×4 stride-4 convolution over the zero-padded input (im2col + GEMM), then its LN → `x`.
    fn patch_embed(&self, input: &[f32], dims: [usize; 4], g0: Grid, ws: &mut Workspace) {
        let [batch, cin, h, w] = dims;
        let k = cin * 16;
        let rows = batch * g0.tokens();
        let cols = buf(&mut ws.t, rows * k);
        threads::for_each_chunk_mut(cols, k, |row, out| {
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
        let o = buf(&mut ws.o, rows * c0);
        self.p.embed.forward(cols, rows, k, o);
        let norm = &self.p.embed_norm;
        let x = buf(&mut ws.x, rows * c0);
        layer_norm_parallel(o, x, rows, c0, &norm.gamma, &norm.beta, norm.eps);
    }

    /// `x + W-MSA(LN1(x))`, then `x + FFN(LN2(x))`, on `ws.x` in place.
    fn swin_block(&self, blk: &Block, batch: usize, win: &WindowTables, ws: &mut Workspace) {
        let c = blk.dim;
        let s = batch * win.slots();
        if win.mostly_padded() {
            // On the tokens, then into the windows (see `WindowTables::mostly_padded`).
            let n = batch * win.grid.tokens();
            let t = buf(&mut ws.t, n * c);
            let ln = &blk.norm1;
            layer_norm_parallel(&ws.x, t, n, c, &ln.gamma, &ln.beta, ln.eps);
            let rows = buf(&mut ws.hid, n * 3 * c);
            blk.qkv.forward(t, n, c, rows);
            let fill = blk.qkv.bias_or_zero();
            win.gather(rows, batch, 3 * c, &fill, buf(&mut ws.qkv, s * 3 * c));
            self.attend_and_project(blk, batch, win, ws);
        } else if let Some(group) = fused_window_group(batch, win) {
            window_block_fused(blk, batch, win, &mut ws.x, None, group);
        } else {
            let t = buf(&mut ws.t, s * c);
            win.gather_norm(&ws.x, batch, c, &blk.norm1, t);
            let qkv = buf(&mut ws.qkv, s * 3 * c);
            blk.qkv.forward(t, s, c, qkv);
            self.attend_and_project(blk, batch, win, ws);
        }
        ffn(&blk.norm2, &blk.ffn, batch * win.grid.tokens(), c, ws);
    }

    /// CASC: queries `ws.x` (decoder), keys/values the GRViT output at `scale`.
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
            let (ln_q, t) = (&blk.norm1, buf(&mut ws.t, n * c));
            layer_norm_parallel(&ws.x, t, n, c, &ln_q.gamma, &ln_q.beta, ln_q.eps);
            let tk = buf(&mut ws.t2, n * c);
            layer_norm_parallel(
                &ws.outs[scale],
                tk,
                n,
                c,
                &norm_kv.gamma,
                &norm_kv.beta,
                norm_kv.eps,
            );
            let rows = buf(&mut ws.hid, n * 3 * c);
            blk.qkv.forward_to(t, n, c, rows, 3 * c, false);
            kv.forward_to(tk, n, c, &mut rows[c..], 3 * c, false);
            let mut fill = blk.qkv.bias_or_zero();
            fill.extend(kv.bias_or_zero());
            win.gather(rows, batch, 3 * c, &fill, buf(&mut ws.qkv, s * 3 * c));
            self.attend_and_project(blk, batch, win, ws);
        } else if let Some(group) = fused_window_group(batch, win) {
            let cross = Some((&ws.outs[scale][..], kv, norm_kv));
            window_block_fused(blk, batch, win, &mut ws.x, cross, group);
        } else {
            let t = buf(&mut ws.t, s * c);
            win.gather_norm(&ws.x, batch, c, &blk.norm1, t);
            let tk = buf(&mut ws.t2, s * c);
            win.gather_norm(&ws.outs[scale], batch, c, norm_kv, tk);
            let qkv = buf(&mut ws.qkv, s * 3 * c);
            blk.qkv.forward_to(t, s, c, qkv, 3 * c, false);
            kv.forward_to(tk, s, c, &mut qkv[c..], 3 * c, false);
            self.attend_and_project(blk, batch, win, ws);
        }
        ffn(&blk.norm2, &blk.ffn, batch * win.grid.tokens(), c, ws);
    }

    /// Window attention on `ws.qkv`, `proj`, un-window and residual-add into `ws.x`.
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
        let o = buf(&mut ws.o, s * c);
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
            let o_tokens = buf(&mut ws.a, n * c);
            win.scatter(o, batch, c, o_tokens);
            let a = buf(&mut ws.t, n * c);
            blk.proj.forward(o_tokens, n, c, a);
            add_assign_parallel(&mut ws.x[..n * c], a);
        } else {
            let a = buf(&mut ws.a, s * c);
            blk.proj.forward(o, s, c, a);
            win.scatter_add(a, batch, c, &mut ws.x);
        }
    }

    /// Patch merge of `ws.x` on grid `g` (channel-major 2×2 gather fused with its LN, then the
    /// reduction) → `ws.x` on the coarser grid.
    fn merge(&self, i: usize, batch: usize, g: Grid, ws: &mut Workspace) {
        let c = self.p.widths[i];
        let out = g.coarser();
        let rows = batch * out.tokens();
        let merge = &self.p.merges[i];
        let t = buf(&mut ws.t, rows * 4 * c);
        let x = &ws.x;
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
        let x = buf(&mut ws.x, rows * 2 * c);
        merge.reduction.forward(t, rows, 4 * c, x);
    }

    /// PatchSplitting `k` of `ws.x` (grid `from`) to grid `to` → `ws.u` (architecture §8, quirk 4).
    fn split(&self, k: usize, batch: usize, from: Grid, to: Grid, ws: &mut Workspace) {
        let split = &self.p.decoders[k].split;
        let cin = split.increase.d_in;
        let cout = split.increase.d_out / 4;
        let rows_in = batch * from.tokens();
        let y = buf(&mut ws.hid, rows_in * 4 * cout);
        split.increase.forward(&ws.x, rows_in, cin, y);
        let u = buf(&mut ws.u, batch * to.tokens() * cout);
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

    /// GRViT_i (architecture §6) on `ws.feats[i]` with state `s` (updated in place) → `ws.outs[i]`.
    #[allow(clippy::too_many_arguments)]
    fn grvit(
        &self,
        i: usize,
        batch: usize,
        n: usize,
        s: &mut [f32],
        pos: &[f32],
        ws: &mut Workspace,
        rec: &mut Rec,
    ) {
        let p: &GrvitParams = &self.p.grvits[i];
        let (c, heads) = (p.dim, p.heads);
        let d = c / heads;
        let rows = batch * n;
        let f = &ws.feats[i][..rows * c];
        // xp = x + P.
        let xp = buf(&mut ws.outs[i], rows * c);
        threads::for_each_chunk_mut(xp, c, |row, o| {
            let x = &f[row * c..][..c];
            let pr = &pos[(row % n) * c..][..c];
            for ((o, &x), &pv) in o.iter_mut().zip(x).zip(pr) {
                *o = x + pv;
            }
        });
        let t = buf(&mut ws.t, rows * c);
        layer_norm_parallel(xp, t, rows, c, &p.norm1.gamma, &p.norm1.beta, p.norm1.eps);
        let t2 = buf(&mut ws.t2, rows * c);
        layer_norm_parallel(s, t2, rows, c, &p.norm2.gamma, &p.norm2.beta, p.norm2.eps);
        let qkv = buf(&mut ws.qkv, rows * 3 * c);
        p.qkv_input.forward(t, rows, c, qkv);
        p.qkv_state.forward_to(t2, rows, c, qkv, 3 * c, true);
        threads::for_each_chunk_mut(qkv, 3 * c * 16, |_, chunk| {
            chunk
                .chunks_mut(3 * c)
                .for_each(|row| phi_inplace(&mut row[..2 * c]))
        });
        // Associative, un-normalised linear attention: KV_h = φ(k_h)ᵀ v_h, o_h = φ(q_h) KV_h.
        let qkv = &*qkv;
        let kvm = buf(&mut ws.kvm, batch * heads * d * d);
        threads::for_each_chunk_mut(kvm, d * d, |bh, out| {
            let (b, h) = (bh / heads, bh % heads);
            let base = &qkv[b * n * 3 * c..];
            let kt = Mat::tr(&base[c + h * d..], d, n, 3 * c);
            let v = Mat::rm(&base[2 * c + h * d..], n, d, 3 * c);
            gemm_serial(kt, v, out, d, false);
        });
        let kvm = &*kvm;
        let o = buf(&mut ws.o, rows * c);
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
                    gemm_serial(q, kv, &mut oc[r * c + h * d..], c, false);
                }
                r += take;
            }
        });
        let a = buf(&mut ws.a, rows * c);
        p.proj.forward(o, rows, c, a);
        // out = xp + a.
        let out = &mut ws.outs[i][..rows * c];
        add_assign_parallel(out, a);
        // u = σ(gate([x ; s])), s' = s(1 − u) + a·u.
        let gate = buf(&mut ws.t, rows * c);
        p.gate
            .forward_cols(f, rows, c, gate, c, false, 0, c, Epilogue::None);
        let bias = p.gate.bias_epilogue();
        p.gate.forward_cols(s, rows, c, gate, c, true, c, c, bias);
        let a = &ws.a[..rows * c];
        threads::for_each_chunk_mut(&mut s[..rows * c], c * 64, |i, s| {
            let at = i * c * 64..i * c * 64 + s.len();
            gate_update_row(&gate[at.clone()], &a[at], s)
        });
        rec.put(&format!("GRViT_{i}.attn"), vec![batch, n, c], a);
        // MLP on the output, in place.
        std::mem::swap(&mut ws.x, &mut ws.outs[i]);
        ffn(&p.norm3, &p.mlp, rows, c, ws);
        std::mem::swap(&mut ws.x, &mut ws.outs[i]);
        rec.put(
            &format!("GRViT_{i}.out"),
            vec![batch, n, c],
            &ws.outs[i][..rows * c],
        );
        rec.put(&format!("GRViT_{i}.state"), vec![batch, n, c], s);
    }

    /// LN (eps 1e-6) → conv2d0 (3×3) → bicubic (align corners) to H×W → 3×3 + ReLU → 1×1 →
    /// sigmoid, per batch element. Maps are kept channel-last with a one-pixel zero border so
    /// each 3×3 convolution is nine shifted GEMMs over the flattened padded rows.
    fn head(
        &self,
        batch: usize,
        res: &CpuResolution,
        ws: &mut Workspace,
        rec: &mut Rec,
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
        let recording = rec.on();
        let mut rec_norm = Vec::new();
        let mut rec_unflat = Vec::new();
        let mut rec_conv0 = Vec::new();
        let mut rec_resized = Vec::new();
        for b in 0..batch {
            let y = &ws.x[b * g0.tokens() * c0..(b + 1) * g0.tokens() * c0];
            let norm = &self.p.head_norm;
            let pad0 = buf(&mut ws.pad0, (h0 + 3) * wp0 * c0);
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
            let out0 = buf(&mut ws.conv0, h0 * wp0 * mid);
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
            let cols = buf(&mut ws.cols, h0 * ww * mid);
            resize_cols(out0, h0, wp0, mid, &res.head_cols, cols, ww);
            let pad1 = buf(&mut ws.pad1, (hh + 3) * wp1 * mid);
            resize_rows(cols, ww, mid, &res.head_rows, pad1, hh, wp1);
            if recording {
                let chans = mid.min(8);
                for ch in 0..chans {
                    for r in 0..hh {
                        for col in 0..ww {
                            rec_resized.push(pad1[((r + 1) * wp1 + col + 1) * mid + ch]);
                        }
                    }
                }
            }
            let out1 = buf(&mut ws.conv1, hh * wp1 * hidden);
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
            rec.put("norm", vec![batch, g0.tokens(), c0], &rec_norm);
            rec.put("unflatten", vec![batch, c0, h0, w0], &rec_unflat);
            rec.put("conv2d0", vec![batch, mid, h0, w0], &rec_conv0);
            rec.put(
                "resized.ch0to7",
                vec![batch, mid.min(8), hh, ww],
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
                    blk.qkv
                        .forward_to(&sc.t, rows, c, &mut sc.qkv, 3 * c, false);
                    kv.forward_to(&sc.tk, rows, c, &mut sc.qkv[c..], 3 * c, false);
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
            f.fc2.forward_to(&sc.hidden, n, hd, xr, c, true);
        });
    });
}

/// `x ← x + fc2(GELU(fc1(LN(x))))` on `ws.x`: with enough rows as one chain of products a
/// task, on the tile unit [`super::amx::ffn_rows`] (32 rows a task; [`ffn_fused`] is slower
/// there, decision 0010), else [`ffn_fused`].
fn ffn(norm: &LnParams, f: &Ffn, rows: usize, c: usize, ws: &mut Workspace) {
    if rows >= FUSED_FFN_ROWS_PER_WORKER * threads::current_num_threads() {
        if let (Some(fc1), Some(fc2)) = (f.fc1.weight.tiles(), f.fc2.weight.tiles()) {
            let (first, second) = (f.fc1.gelu_epilogue(), f.fc2.accumulating_epilogue());
            let normalise = |row: &[f32], out: &mut [f32]| {
                layer_norm_row(row, &norm.gamma, &norm.beta, norm.eps, out)
            };
            super::amx::ffn_rows(&mut ws.x, rows, normalise, fc1, first, fc2, second, true);
        } else {
            ffn_fused(norm, f, &mut ws.x, rows, c);
        }
        return;
    }
    let t = buf(&mut ws.t2, rows * c);
    layer_norm_parallel(&ws.x, t, rows, c, &norm.gamma, &norm.beta, norm.eps);
    let hd = f.fc1.d_out;
    let h = buf(&mut ws.hid, rows * hd);
    f.fc1.forward_gelu(t, rows, c, h);
    f.fc2
        .forward_to(h, rows, hd, &mut ws.x[..rows * c], c, true);
}

/// `pos [G², C]` viewed as `[C, G, G]`, bicubic (align_corners=False) to the grid, as `[N, C]`
/// (architecture §5), with the same f32 resampling matrices as the burn path.
fn resize_pos_embed(pos: &[f32], g: usize, grid: Grid, c: usize) -> Vec<f32> {
    let ry = bicubic_matrix(g, grid.h, false);
    let rx = bicubic_matrix(g, grid.w, false);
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
            f.fc2.forward_to(&hidden, rows, hd, &mut want, c, true);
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
                    blk.qkv.forward_to(&t, s, c, &mut qkv, 3 * c, false);
                    kv.forward_to(&tk, s, c, &mut qkv[c..], 3 * c, false);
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
