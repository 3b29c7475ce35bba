//! The head's image-sized work: 3×3 convolutions as shifted GEMMs over channel-last maps with a
//! zero border, and the separable 4-tap bicubic resize (architecture §5.2, §10, §18.8).
//!
//! A map of h×w pixels with C channels is stored as `[(h + 3)·(w + 2), C]`: one zero row above,
//! one zero column each side, two zero rows below. Output pixel `j = y·(w+2) + x` of a 3×3
//! convolution (x < w; the two extra columns per row are computed and ignored) is then
//! `Σ_{ky,kx} in[j + ky·(w+2) + kx] · W[ky, kx]`: nine GEMMs on row-shifted views of one
//! buffer, no im2col copy at all.

use super::threads::{self, Workers};

use super::gemm::packed_gemm_rows;
use super::kernels::dispatch;
use super::params::ConvTaps;
use super::view::Accumulate;
use crate::model::interpolate::{bicubic_matrix, Corners};

/// A 1-D resampling with at most four taps per output (PyTorch bicubic).
#[derive(Debug, Clone)]
pub struct Taps {
    pub index: Vec<[u32; 4]>,
    pub weight: Vec<[f32; 4]>,
}

impl Taps {
    /// From the same f32 matrix the burn path multiplies by (so both paths use identical
    /// weights): the non-zero entries of each row.
    pub fn new(n_in: usize, n_out: usize, corners: Corners) -> Self {
        let matrix = bicubic_matrix(n_in, n_out, corners);
        let mut index = Vec::with_capacity(n_out);
        let mut weight = Vec::with_capacity(n_out);
        for row in matrix.chunks(n_in.max(1)).take(n_out) {
            let mut idx = [0u32; 4];
            let mut w = [0f32; 4];
            let mut k = 0;
            for (i, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    assert!(k < 4, "bicubic row with more than four taps");
                    idx[k] = i as u32;
                    w[k] = v;
                    k += 1;
                }
            }
            index.push(idx);
            weight.push(w);
        }
        Self { index, weight }
    }
}

dispatch! {
    /// One output row of the column pass: `dst[X] = Σ_k w[X][k] · src[idx[X][k]]` per channel.
    fn resize_row(src: &[f32], stride: usize, index: &[[u32; 4]], weight: &[[f32; 4]], ch: usize, dst: &mut [f32]) {
        for ((d, idx), w) in dst.chunks_mut(ch).zip(index).zip(weight) {
            let s0 = &src[idx[0] as usize * stride..][..ch];
            let s1 = &src[idx[1] as usize * stride..][..ch];
            let s2 = &src[idx[2] as usize * stride..][..ch];
            let s3 = &src[idx[3] as usize * stride..][..ch];
            for i in 0..ch {
                d[i] = w[0] * s0[i] + w[1] * s1[i] + w[2] * s2[i] + w[3] * s3[i];
            }
        }
    }
}

dispatch! {
    /// `dst = Σ_k w[k] · rows[k]` (the row pass).
    fn combine_rows(r0: &[f32], r1: &[f32], r2: &[f32], r3: &[f32], w: [f32; 4], dst: &mut [f32]) {
        for i in 0..dst.len() {
            dst[i] = w[0] * r0[i] + w[1] * r1[i] + w[2] * r2[i] + w[3] * r3[i];
        }
    }
}

dispatch! {
    /// The head's last layers on a tile of pixels (`hidden` values each, `b1` still to add):
    /// ReLU, the 1×1 convolution to one channel (`w2`, `b2`) and the sigmoid; the depth lands
    /// in each pixel's first value. The dot product keeps sixteen partial sums (channel
    /// `k` in lane `k % 16`) so that it stays in one vector register.
    pub fn relu_project_sigmoid(tile: &mut [f32], hidden: usize, b1: &[f32], w2: &[f32], b2: f32) {
        let full = hidden / 16 * 16;
        for px in tile.chunks_exact_mut(hidden) {
            let mut lanes = [0f32; 16];
            for k0 in (0..full).step_by(16) {
                let (v, b, w) = (&px[k0..k0 + 16], &b1[k0..k0 + 16], &w2[k0..k0 + 16]);
                for l in 0..16 {
                    lanes[l] += (v[l] + b[l]).max(0.0) * w[l];
                }
            }
            for k in full..hidden {
                lanes[k - full] += (px[k] + b1[k]).max(0.0) * w2[k];
            }
            let mut width = 16;
            while width > 1 {
                width /= 2;
                for l in 0..width {
                    lanes[l] += lanes[l + width];
                }
            }
            px[0] = super::kernels::sigmoid(b2 + lanes[0]);
        }
    }
}

/// Column pass: `inp [h, wp, ch]` (valid columns `0..w_in`) → `out [h, w_out, ch]`.
pub fn resize_cols(
    inp: &[f32],
    h: usize,
    wp: usize,
    ch: usize,
    taps: &Taps,
    out: &mut [f32],
    w_out: usize,
) {
    threads::for_each_chunk_mut(&mut out[..h * w_out * ch], w_out * ch, |r, dst| {
        resize_row(
            &inp[r * wp * ch..(r + 1) * wp * ch],
            ch,
            &taps.index,
            &taps.weight,
            ch,
            dst,
        )
    });
}

/// Row pass: `cols [h_in, w, ch]` → the bordered map `pad [(h_out + 3)·wp, ch]` (border zeroed).
pub fn resize_rows(
    cols: &[f32],
    w: usize,
    ch: usize,
    taps: &Taps,
    pad: &mut [f32],
    h_out: usize,
    wp: usize,
) {
    let row_len = wp * ch;
    pad[..row_len].fill(0.0);
    pad[(h_out + 1) * row_len..(h_out + 3) * row_len].fill(0.0);
    threads::for_each_chunk_mut(
        &mut pad[row_len..(h_out + 1) * row_len],
        row_len,
        |y, prow| {
            prow[..ch].fill(0.0);
            prow[(w + 1) * ch..].fill(0.0);
            let idx = taps.index[y];
            let row = |k: usize| &cols[idx[k] as usize * w * ch..][..w * ch];
            combine_rows(
                row(0),
                row(1),
                row(2),
                row(3),
                taps.weight[y],
                &mut prow[ch..(w + 1) * ch],
            );
        },
    );
}

/// 3×3 convolution (padding 1) of the bordered map `inp` (`h` rows of padded width `wp`) into
/// `out [h·wp, cout]`, in tiles of `tile_rows` image rows (one task each, so a tile's output
/// stays in cache for `epilogue`).
pub fn conv3x3_tiled(
    inp: &[f32],
    h: usize,
    wp: usize,
    conv: &ConvTaps,
    out: &mut [f32],
    tile_rows: usize,
    epilogue: impl Fn(&mut [f32]) + Sync,
) {
    assert_eq!(conv.k, 3, "3×3 convolution");
    let (cin, cout) = (conv.cin, conv.cout);
    assert!(inp.len() >= (h + 3) * wp * cin, "bordered input");
    threads::for_each_chunk_mut(
        &mut out[..h * wp * cout],
        tile_rows * wp * cout,
        |ti, tile| {
            let rows = tile.len() / cout;
            let j0 = ti * tile_rows * wp;
            if let Some(tp) = conv.packed.tiles() {
                super::amx::conv3x3_rows(inp, cin, wp, j0, rows, tp, tile);
                epilogue(tile);
                return;
            }
            for t in 0..9 {
                let (ky, kx) = (t / 3, t % 3);
                let off = (j0 + ky * wp + kx) * cin;
                packed_gemm_rows(
                    &inp[off..],
                    cin,
                    rows,
                    &conv.packed,
                    t * cin,
                    cin,
                    tile,
                    cout,
                    // The first tap writes the tile, the others add to it.
                    if t > 0 {
                        Accumulate::Add
                    } else {
                        Accumulate::Overwrite
                    },
                    super::kernels::Epilogue::None,
                    Workers::Caller,
                );
            }
            epilogue(tile);
        },
    );
}
