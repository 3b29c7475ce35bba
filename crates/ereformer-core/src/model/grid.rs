//! Token grids, window partitions, shift masks and merge/split gathers (architecture §2, §4.2,
//! §4.3, §8, §11.3).
//!
//! Every re-arrangement the network makes between a `[B, h·w, C]` token map and its windows,
//! 2×2 neighbourhoods or upsampled grid is a pure permutation with zero fill, so each is
//! precomputed once per input size as a gather index into the tokens followed by one zero
//! row. Padding, cyclic shift, partition, un-shift and crop then cost one `select` each, on
//! any backend.

use burn::tensor::{Device, Int, Tensor, TensorData};

/// An h×w token grid, tokens in row-major order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Grid {
    pub h: usize,
    pub w: usize,
}

impl Grid {
    pub fn new(h: usize, w: usize) -> Self {
        Self { h, w }
    }

    pub fn tokens(&self) -> usize {
        self.h * self.w
    }

    /// The grid one scale coarser (a patch merge: `ceil(h/2) × ceil(w/2)`).
    pub fn coarser(&self) -> Grid {
        Grid::new(self.h.div_ceil(2), self.w.div_ceil(2))
    }
}

/// The four scales' grids for an H×W input: `h_i = ceil(H / 2^(i+2))` (architecture §2).
pub fn scale_grids(height: usize, width: usize) -> [Grid; 4] {
    let g0 = Grid::new(height.div_ceil(4), width.div_ceil(4));
    let g1 = g0.coarser();
    let g2 = g1.coarser();
    let g3 = g2.coarser();
    [g0, g1, g2, g3]
}

fn index_tensor(values: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// Appends one zero token to `[B, N, C]`, the source of every padded position.
fn with_zero_token(x: Tensor<3>) -> Tensor<3> {
    let [b, _, c] = x.dims();
    let zero = Tensor::zeros([b, 1, c], &x.device());
    Tensor::cat(vec![x, zero], 1)
}

/// `Bias_h[a, b] = T[(ia − ib + ws − 1)·(2ws − 1) + (ja − jb + ws − 1), h]` as a flat
/// `[ws²·ws²]` index (the reference's `relative_position_index` buffer, architecture §4.2).
pub fn relative_position_index(ws: usize) -> Vec<i64> {
    let m = ws * ws;
    let mut index = Vec::with_capacity(m * m);
    for a in 0..m {
        let (ia, ja) = (a / ws, a % ws);
        for b in 0..m {
            let (ib, jb) = (b / ws, b % ws);
            let row = ia + ws - 1 - ib;
            let col = ja + ws - 1 - jb;
            index.push((row * (2 * ws - 1) + col) as i64);
        }
    }
    index
}

/// Marks a padded window slot: its input is exactly zero (quirk 3).
pub const PAD_SLOT: u32 = u32::MAX;

/// The index tables of one grid's shifted-window partition (zero padding to whole windows, the
/// cyclic shift `roll(−s, −s)` on the padded grid, the −100 mask between shifted regions; see
/// [`WindowLayout`]), computed once per input size. The burn path's [`WindowLayout`] uploads
/// them as tensors; the native kernels gather and scatter with them directly
/// (`model/cpu/attention.rs`).
#[derive(Debug, Clone)]
pub struct WindowTables {
    pub grid: Grid,
    pub window: usize,
    pub shift: usize,
    /// Windows per batch element.
    pub windows: usize,
    /// `[windows·ws²]`: the token of each slot, or [`PAD_SLOT`].
    pub partition: Vec<u32>,
    /// `[N]`: the slot of each token, undoing shift and padding.
    pub reverse: Vec<u32>,
    /// `[windows, ws², ws²]` when shifted: 0 within a region, −100 across.
    pub mask: Option<Vec<f32>>,
}

impl WindowTables {
    pub fn new(grid: Grid, ws: usize, shift: usize) -> Self {
        let hp = grid.h.div_ceil(ws) * ws;
        let wp = grid.w.div_ceil(ws) * ws;
        let (nwr, nwc) = (hp / ws, wp / ws);
        let m = ws * ws;
        let slot =
            |pr: usize, pc: usize| ((pr / ws) * nwc + pc / ws) * m + (pr % ws) * ws + pc % ws;
        let mut partition = vec![PAD_SLOT; nwr * nwc * m];
        for pr in 0..hp {
            for pc in 0..wp {
                let (r, c) = ((pr + shift) % hp, (pc + shift) % wp);
                if r < grid.h && c < grid.w {
                    partition[slot(pr, pc)] = (r * grid.w + c) as u32;
                }
            }
        }
        let mut reverse = Vec::with_capacity(grid.tokens());
        for r in 0..grid.h {
            for c in 0..grid.w {
                let (pr, pc) = ((r + hp - shift % hp) % hp, (c + wp - shift % wp) % wp);
                reverse.push(slot(pr, pc) as u32);
            }
        }
        let mask = (shift > 0).then(|| {
            let region = |p: usize, len: usize| {
                if p < len.saturating_sub(ws) {
                    0
                } else if p < len.saturating_sub(shift) {
                    1
                } else {
                    2
                }
            };
            let mut values = Vec::with_capacity(nwr * nwc * m * m);
            for wr in 0..nwr {
                for wc in 0..nwc {
                    let label = |a: usize| {
                        let (pr, pc) = (wr * ws + a / ws, wc * ws + a % ws);
                        3 * region(pr, hp) + region(pc, wp)
                    };
                    for a in 0..m {
                        for b in 0..m {
                            values.push(if label(a) == label(b) { 0.0f32 } else { -100.0 });
                        }
                    }
                }
            }
            values
        });
        Self {
            grid,
            window: ws,
            shift,
            windows: nwr * nwc,
            partition,
            reverse,
            mask,
        }
    }
}

/// Shifted-window partition of one grid: zero padding to whole windows, the cyclic shift
/// `roll(−s, −s)` on the padded grid, and the −100 mask between shifted regions (architecture §4.2,
/// quirk 3: padding is not masked, windows are never clamped, the mask lives on the padded grid).
#[derive(Debug, Clone)]
pub struct WindowLayout {
    pub grid: Grid,
    pub window: usize,
    pub shift: usize,
    /// Windows per batch element.
    pub windows: usize,
    /// `[windows·ws²]` token index (or N for a padded position) for each window slot.
    partition: Tensor<1, Int>,
    /// `[N]` window slot of each token, undoing shift and padding.
    reverse: Tensor<1, Int>,
    /// `[windows, ws², ws²]`, present when shifted.
    pub mask: Option<Tensor<3>>,
}

impl WindowLayout {
    pub fn new(grid: Grid, window: usize, shift: usize, device: &Device) -> Self {
        let tables = WindowTables::new(grid, window, shift);
        let n = grid.tokens() as i64;
        let m = window * window;
        let partition = (tables.partition.iter())
            .map(|&t| if t == PAD_SLOT { n } else { i64::from(t) })
            .collect();
        let reverse = tables.reverse.iter().map(|&s| i64::from(s)).collect();
        let mask = (tables.mask).map(|values| {
            Tensor::from_data(TensorData::new(values, [tables.windows, m, m]), device)
        });
        Self {
            grid,
            window,
            shift,
            windows: tables.windows,
            partition: index_tensor(partition, device),
            reverse: index_tensor(reverse, device),
            mask,
        }
    }

    /// `[B, N, C]` → `[B·windows, ws², C]`.
    pub fn partition(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, _, c] = x.dims();
        with_zero_token(x)
            .select(1, self.partition.clone())
            .reshape([b * self.windows, self.window * self.window, c])
    }

    /// `[B·windows, ws², C]` → `[B, N, C]`.
    pub fn reverse(&self, windows: Tensor<3>) -> Tensor<3> {
        let [bw, m, c] = windows.dims();
        let b = bw / self.windows;
        windows
            .reshape([b, self.windows * m, c])
            .select(1, self.reverse.clone())
    }
}

/// The 2×2 gather of a patch merge, channel-major (`c·4 + 2ki + kj`, architecture §4.3).
#[derive(Debug, Clone)]
pub struct MergeLayout {
    pub input: Grid,
    pub output: Grid,
    gather: Tensor<1, Int>,
}

impl MergeLayout {
    pub fn new(input: Grid, device: &Device) -> Self {
        let output = input.coarser();
        let n = input.tokens() as i64;
        let mut gather = Vec::with_capacity(output.tokens() * 4);
        for r in 0..output.h {
            for c in 0..output.w {
                for (ki, kj) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (sr, sc) = (2 * r + ki, 2 * c + kj);
                    gather.push(if sr < input.h && sc < input.w {
                        (sr * input.w + sc) as i64
                    } else {
                        n
                    });
                }
            }
        }
        Self {
            input,
            output,
            gather: index_tensor(gather, device),
        }
    }

    /// `[B, N, C]` → `[B, N', 4C]`.
    pub fn gather(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, _, c] = x.dims();
        let n_out = self.output.tokens();
        with_zero_token(x)
            .select(1, self.gather.clone())
            .reshape([b, n_out, 4, c])
            .swap_dims(2, 3)
            .reshape([b, n_out, 4 * c])
    }
}

/// The inverse re-arrangement of a patch split (architecture §8): `out[2R+ki, 2Cc+kj, c] =
/// y[R, Cc, c·4 + 2ki + kj]` for the kept `th//2 × tw//2` input tokens, zero elsewhere
/// (quirk 4: an odd target drops the last input row/column and leaves a zero one).
#[derive(Debug, Clone)]
pub struct SplitLayout {
    pub input: Grid,
    pub output: Grid,
    gather: Tensor<1, Int>,
}

impl SplitLayout {
    pub fn new(input: Grid, output: Grid, device: &Device) -> Self {
        let zero = (input.tokens() * 4) as i64;
        let (kept_h, kept_w) = (output.h / 2, output.w / 2);
        let mut gather = Vec::with_capacity(output.tokens());
        for r in 0..output.h {
            for c in 0..output.w {
                let (rr, cc) = (r / 2, c / 2);
                gather.push(
                    if rr < kept_h && cc < kept_w && rr < input.h && cc < input.w {
                        ((rr * input.w + cc) * 4 + 2 * (r % 2) + c % 2) as i64
                    } else {
                        zero
                    },
                );
            }
        }
        Self {
            input,
            output,
            gather: index_tensor(gather, device),
        }
    }

    /// `[B, N_in, 4C]` (channel-major groups of four) → `[B, N_out, C]`.
    pub fn scatter(&self, y: Tensor<3>) -> Tensor<3> {
        let [b, n_in, c4] = y.dims();
        let c = c4 / 4;
        let parts = y
            .reshape([b, n_in, c, 4])
            .swap_dims(2, 3)
            .reshape([b, n_in * 4, c]);
        with_zero_token(parts).select(1, self.gather.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_follow_nested_ceilings() {
        let g = scale_grids(48, 80);
        assert_eq!(g.map(|g| (g.h, g.w)), [(12, 20), (6, 10), (3, 5), (2, 3)]);
        let g = scale_grids(260, 346);
        assert_eq!(
            g.map(|g| (g.h, g.w)),
            [(65, 87), (33, 44), (17, 22), (9, 11)]
        );
    }

    #[test]
    fn relative_index_matches_reference_corners() {
        let idx = relative_position_index(7);
        assert_eq!(idx.len(), 49 * 49);
        // a = b: both offsets zero → centre of the 13×13 table.
        assert_eq!(idx[0], 6 * 13 + 6);
        // a = 0, b = 48 (bottom-right): offsets (−6, −6) → row 0, col 0.
        assert_eq!(idx[48], 0);
        // a = 48, b = 0: offsets (+6, +6) → last entry.
        assert_eq!(idx[48 * 49], 168);
    }
}
