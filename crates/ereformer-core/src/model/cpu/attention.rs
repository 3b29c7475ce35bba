//! Shifted-window attention on host buffers (architecture §4.2, §9): the per-size window tables
//! (gather, scatter, −100 mask) and the per-window softmax attention kernel.

use std::cell::RefCell;

use super::threads;

use super::gemm::gemm_serial;
use super::isa::{vector, Vector};
use super::kernels::{layer_norm_row, softmax_in_place, softmax_row, LnParams};
use super::view::{Accumulate, Mat};
use crate::model::grid::{relative_position_index, WindowTables, PAD_SLOT};

/// The native kernels' gathers and scatters over a partition's tables.
impl WindowTables {
    /// Window slots per batch element.
    pub fn slots(&self) -> usize {
        self.windows * self.window * self.window
    }

    /// `out[b, slot] = LN(x[b, token(slot)])`, or 0 for a padded slot (the zero padding comes
    /// after the norm, architecture §4.2): LN fused into the window gather.
    pub fn gather_norm(&self, x: &[f32], batch: usize, c: usize, ln: &LnParams, out: &mut [f32]) {
        self.for_each_slot(x, batch, c, out, |row, src| match src {
            Some(src) => layer_norm_row(src, &ln.gamma, &ln.beta, ln.eps, row),
            None => row.fill(0.0),
        });
    }

    /// Whether at least a fifth of the slots are padding (stages whose grid is not a multiple of
    /// the window: at 256×336 the 16×21 grid has 441 slots for 336 tokens, the 8×11 one 196
    /// for 88). There the window's linear layers run on the tokens alone, and the padded
    /// slots, whose input is exactly zero, take the layer's bias; elsewhere the extra pass
    /// over the rows costs more than the skipped products.
    pub fn mostly_padded(&self) -> bool {
        5 * self.slots() >= 6 * self.grid.tokens()
    }

    /// `out[b, slot] = rows[b, token(slot)]`, or `fill` for a padded slot; rows `width` wide.
    pub fn gather(&self, rows: &[f32], batch: usize, width: usize, fill: &[f32], out: &mut [f32]) {
        assert_eq!(fill.len(), width, "padding row");
        self.for_each_slot(rows, batch, width, out, |row, src| {
            row.copy_from_slice(src.unwrap_or(fill))
        });
    }

    /// `out[b, token] = win[b, slot(token)]`: un-partition, un-shift and crop.
    pub fn scatter(&self, win: &[f32], batch: usize, c: usize, out: &mut [f32]) {
        self.for_each_token(win, batch, c, out, |row, src| row.copy_from_slice(src));
    }

    /// `x[b, token] += win[b, slot(token)]`: un-partition, un-shift, crop and the residual add.
    pub fn scatter_add(&self, win: &[f32], batch: usize, c: usize, x: &mut [f32]) {
        self.for_each_token(win, batch, c, x, super::kernels::add_assign);
    }

    /// The token row (over the batch, `b · N + token`) of slot `s` (`b · slots + slot`), or
    /// `None` for a padded slot.
    pub fn token_row(&self, s: usize) -> Option<usize> {
        let slots = self.slots();
        match self.partition[s % slots] {
            PAD_SLOT => None,
            t => Some((s / slots) * self.grid.tokens() + t as usize),
        }
    }

    /// `f(out[b, slot], tokens[b, token(slot)])` for every slot, `None` for a padded one (rows
    /// `width` wide), in parallel.
    fn for_each_slot(
        &self,
        tokens: &[f32],
        batch: usize,
        width: usize,
        out: &mut [f32],
        f: impl Fn(&mut [f32], Option<&[f32]>) + Sync,
    ) {
        threads::for_each_chunk_mut(
            &mut out[..batch * self.slots() * width],
            width * 64,
            |chunk, rows| {
                for (i, row) in rows.chunks_mut(width).enumerate() {
                    let src = self
                        .token_row(chunk * 64 + i)
                        .map(|r| &tokens[r * width..][..width]);
                    f(row, src);
                }
            },
        );
    }

    /// `f(out[b, token], win[b, slot(token)])` for every token (rows `width` wide), in
    /// parallel.
    fn for_each_token(
        &self,
        win: &[f32],
        batch: usize,
        width: usize,
        out: &mut [f32],
        f: impl Fn(&mut [f32], &[f32]) + Sync,
    ) {
        let n = self.grid.tokens();
        let slots = self.slots();
        threads::for_each_chunk_mut(&mut out[..batch * n * width], width * 64, |chunk, rows| {
            for (i, row) in rows.chunks_mut(width).enumerate() {
                let t = chunk * 64 + i;
                let (b, tok) = (t / n, t % n);
                f(
                    row,
                    &win[(b * slots + self.reverse[tok] as usize) * width..][..width],
                );
            }
        });
    }
}

/// The relative position bias of one block expanded to `[heads, ws², ws²]`.
pub fn expand_bias(table: &[f32], heads: usize, ws: usize) -> Vec<f32> {
    let m = ws * ws;
    let index = relative_position_index(ws);
    let mut out = vec![0.0; heads * m * m];
    for h in 0..heads {
        for (ab, &t) in index.iter().enumerate() {
            out[h * m * m + ab] = table[t as usize * heads + h];
        }
    }
    out
}

/// Largest window (tokens) the specialised kernel handles: ws ≤ 8.
const MP: usize = 64;

/// Softmax attention of all heads of one window, head width `D` known at compile time, for
/// windows of `m ≤ 64` tokens: register-blocked loops over a transposed K and a stack logits
/// tile instead of general GEMM calls (a 49×49×32 product is far too small for packing).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn window_heads<const D: usize>(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    scale: f32,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    let rs = 3 * c;
    let mut kt = [[0.0f32; MP]; D];
    let mut s = [[0.0f32; MP]; MP];
    for h in 0..heads {
        let q0 = h * D;
        let k0 = c + h * D;
        let v0 = 2 * c + h * D;
        for (j, row) in base.chunks(rs).take(m).enumerate() {
            let kr = &row[k0..k0 + D];
            for dd in 0..D {
                kt[dd][j] = kr[dd];
            }
        }
        let bh = &bias[h * m * m..(h + 1) * m * m];
        // Logits, four query rows at a time.
        let mut i = 0;
        while i < m {
            let mut acc = [[0.0f32; MP]; 4];
            let rows = [
                i,
                (i + 1).min(m - 1),
                (i + 2).min(m - 1),
                (i + 3).min(m - 1),
            ];
            let qs = rows.map(|r| &base[r * rs + q0..r * rs + q0 + D]);
            for dd in 0..D {
                let kr = &kt[dd];
                for r in 0..4 {
                    let qv = qs[r][dd];
                    for j in 0..MP {
                        acc[r][j] += qv * kr[j];
                    }
                }
            }
            for r in 0..4.min(m - i) {
                let row = i + r;
                let srow = &mut s[row][..m];
                let brow = &bh[row * m..(row + 1) * m];
                match mask {
                    Some(mk) => {
                        let mrow = &mk[row * m..(row + 1) * m];
                        for j in 0..m {
                            srow[j] = acc[r][j] * scale + brow[j] + mrow[j];
                        }
                    }
                    None => {
                        for j in 0..m {
                            srow[j] = acc[r][j] * scale + brow[j];
                        }
                    }
                }
                softmax_in_place(srow);
            }
            i += 4;
        }
        // o = P·V, eight rows at a time.
        let mut i = 0;
        while i < m {
            let n_rows = 8.min(m - i);
            let mut acc = [[0.0f32; D]; 8];
            for j in 0..m {
                let vr = &base[j * rs + v0..j * rs + v0 + D];
                for r in 0..8 {
                    let p = s[(i + r).min(m - 1)][j];
                    for dd in 0..D {
                        acc[r][dd] += p * vr[dd];
                    }
                }
            }
            for (r, a) in acc.iter().enumerate().take(n_rows) {
                o[(i + r) * c + h * D..(i + r) * c + h * D + D].copy_from_slice(a);
            }
            i += 8;
        }
    }
}

super::kernels::dispatch! {
    #[allow(clippy::too_many_arguments)]
    fn window_heads_d32_portable(base: &[f32], o: &mut [f32], m: usize, c: usize, heads: usize, scale: f32, bias: &[f32], mask: Option<&[f32]>) {
        window_heads::<32>(base, o, m, c, heads, scale, bias, mask)
    }
}

/// The bounds the raw-pointer d = 32 kernels rely on: one window of `m ≤ MP` rows of `[q|k|v]`
/// (`3c` wide) in `base`, `m` output rows of `c` in `o`, `heads` heads of 32 channels, the
/// heads' `[m, m]` biases and the window's mask.
fn check_d32_window(
    base: &[f32],
    o: &[f32],
    m: usize,
    c: usize,
    heads: usize,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    let rs = 3 * c;
    assert!(m >= 1 && m <= MP && base.len() >= (m - 1) * rs + 3 * c && o.len() >= (m - 1) * c + c);
    assert!(bias.len() >= heads * m * m && mask.is_none_or(|mk| mk.len() >= m * m));
    assert!(c >= heads * 32);
}

/// [`window_heads`] for `D = 32` with AVX2 + FMA: 2 query rows × 32 keys (logits) and 2 rows ×
/// 32 channels (P·V) per register tile, eight accumulators each, fused multiply-adds. The
/// portable version's 4 × 64 and 8 × 32 tiles do not fit AVX2's 16 registers and spill.
///
/// # Safety
/// The CPU must have AVX2 and FMA; the slices as for [`window_heads`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn window_heads_d32_avx2(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    scale: f32,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    use std::arch::x86_64::*;
    const D: usize = 32;
    let rs = 3 * c;
    check_d32_window(base, o, m, c, heads, bias, mask);
    // Kᵀ, zero beyond m so that the padded key columns are finite (and unused).
    let mut kt = [[0.0f32; MP]; D];
    let mut s = [[0.0f32; MP]; MP];
    let b = base.as_ptr();
    for h in 0..heads {
        let (q0, k0, v0) = (h * D, c + h * D, 2 * c + h * D);
        for j in 0..m {
            for dd in 0..D {
                kt[dd][j] = base[j * rs + k0 + dd];
            }
        }
        let bh = &bias[h * m * m..(h + 1) * m * m];
        let key_blocks = m.div_ceil(D);
        let mut i = 0;
        while i < m {
            let i1 = (i + 1).min(m - 1);
            let (qa, qb) = (b.add(i * rs + q0), b.add(i1 * rs + q0));
            for jb in 0..key_blocks {
                let j0 = jb * D;
                let z = _mm256_setzero_ps();
                let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
                let (mut b0, mut b1, mut b2, mut b3) = (z, z, z, z);
                for (dd, krow) in kt.iter().enumerate() {
                    let kp = krow.as_ptr().add(j0);
                    let (k_0, k_1) = (_mm256_loadu_ps(kp), _mm256_loadu_ps(kp.add(8)));
                    let (k_2, k_3) = (_mm256_loadu_ps(kp.add(16)), _mm256_loadu_ps(kp.add(24)));
                    let x = _mm256_set1_ps(*qa.add(dd));
                    a0 = _mm256_fmadd_ps(x, k_0, a0);
                    a1 = _mm256_fmadd_ps(x, k_1, a1);
                    a2 = _mm256_fmadd_ps(x, k_2, a2);
                    a3 = _mm256_fmadd_ps(x, k_3, a3);
                    let y = _mm256_set1_ps(*qb.add(dd));
                    b0 = _mm256_fmadd_ps(y, k_0, b0);
                    b1 = _mm256_fmadd_ps(y, k_1, b1);
                    b2 = _mm256_fmadd_ps(y, k_2, b2);
                    b3 = _mm256_fmadd_ps(y, k_3, b3);
                }
                for (row, acc) in [(i, [a0, a1, a2, a3]), (i1, [b0, b1, b2, b3])] {
                    let sp = s[row].as_mut_ptr().add(j0);
                    for (q, v) in acc.iter().enumerate() {
                        _mm256_storeu_ps(sp.add(8 * q), *v);
                    }
                }
            }
            for row in [i, i1].into_iter().take(if i1 > i { 2 } else { 1 }) {
                let srow = &mut s[row][..m];
                let brow = &bh[row * m..(row + 1) * m];
                match mask {
                    Some(mk) => {
                        let mrow = &mk[row * m..(row + 1) * m];
                        for j in 0..m {
                            srow[j] = srow[j] * scale + brow[j] + mrow[j];
                        }
                    }
                    None => {
                        for j in 0..m {
                            srow[j] = srow[j] * scale + brow[j];
                        }
                    }
                }
                softmax_in_place(srow);
            }
            i += 2;
        }
        // o = P·V, two rows at a time.
        let mut i = 0;
        while i < m {
            let i1 = (i + 1).min(m - 1);
            let z = _mm256_setzero_ps();
            let (mut a0, mut a1, mut a2, mut a3) = (z, z, z, z);
            let (mut b0, mut b1, mut b2, mut b3) = (z, z, z, z);
            for j in 0..m {
                let vp = b.add(j * rs + v0);
                let (v_0, v_1) = (_mm256_loadu_ps(vp), _mm256_loadu_ps(vp.add(8)));
                let (v_2, v_3) = (_mm256_loadu_ps(vp.add(16)), _mm256_loadu_ps(vp.add(24)));
                let x = _mm256_set1_ps(s[i][j]);
                a0 = _mm256_fmadd_ps(x, v_0, a0);
                a1 = _mm256_fmadd_ps(x, v_1, a1);
                a2 = _mm256_fmadd_ps(x, v_2, a2);
                a3 = _mm256_fmadd_ps(x, v_3, a3);
                let y = _mm256_set1_ps(s[i1][j]);
                b0 = _mm256_fmadd_ps(y, v_0, b0);
                b1 = _mm256_fmadd_ps(y, v_1, b1);
                b2 = _mm256_fmadd_ps(y, v_2, b2);
                b3 = _mm256_fmadd_ps(y, v_3, b3);
            }
            let rows = if i1 > i { 2 } else { 1 };
            for (row, acc) in [(i, [a0, a1, a2, a3]), (i1, [b0, b1, b2, b3])]
                .into_iter()
                .take(rows)
            {
                let op = o.as_mut_ptr().add(row * c + h * D);
                for (q, v) in acc.iter().enumerate() {
                    _mm256_storeu_ps(op.add(8 * q), *v);
                }
            }
            i += 2;
        }
    }
}

/// [`window_heads`] for `D = 32` with AVX-512: 4 query rows × up to 64 keys (logits, `KB`
/// blocks of 16) and 8 rows × 32 channels (P·V) per register tile, fused multiply-adds, masked
/// loads at the window's edge. Kᵀ is built with scalar copies: the generic kernel's
/// compilation for AVX-512 turned that transpose into gathers and its products into separate
/// multiplies and adds (decision 0006).
///
/// # Safety
/// The CPU must have AVX-512 F/VL/DQ, AVX2 and FMA; the slices as for [`window_heads`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn window_heads_d32_avx512(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    scale: f32,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    const D: usize = 32;
    let rs = 3 * c;
    check_d32_window(base, o, m, c, heads, bias, mask);
    // Kᵀ, zero beyond m so that the padded key columns are finite (and unused).
    let mut kt = [[0.0f32; MP]; D];
    let mut s = [[0.0f32; MP]; MP];
    let b = base.as_ptr();
    for h in 0..heads {
        let (q0, k0, v0) = (h * D, c + h * D, 2 * c + h * D);
        for j in 0..m {
            let kr = &base[j * rs + k0..j * rs + k0 + D];
            for (dd, &v) in kr.iter().enumerate() {
                kt[dd][j] = v;
            }
        }
        let bh = &bias[h * m * m..(h + 1) * m * m];
        let logits = LogitsArgs {
            b,
            rs,
            q0,
            m,
            scale,
            bh,
            mask,
        };
        match m.div_ceil(16) {
            1 => logits_softmax_avx512::<1>(&logits, &kt, &mut s),
            2 => logits_softmax_avx512::<2>(&logits, &kt, &mut s),
            3 => logits_softmax_avx512::<3>(&logits, &kt, &mut s),
            _ => logits_softmax_avx512::<4>(&logits, &kt, &mut s),
        }
        probs_times_v_avx512(b, rs, v0, m, &s, o.as_mut_ptr().add(h * D), c);
    }
}

/// What the logits pass of one head reads.
#[cfg(target_arch = "x86_64")]
struct LogitsArgs<'a> {
    /// The window's `[q | k | v]` rows, `rs` apart; this head's queries start at column `q0`.
    b: *const f32,
    rs: usize,
    q0: usize,
    m: usize,
    scale: f32,
    /// `[m, m]` relative-position bias of this head, and the window's shift mask.
    bh: &'a [f32],
    mask: Option<&'a [f32]>,
}

/// Rows of `s` ← softmax(scale · Q·Kᵀ + bias (+ mask)) over `16·KB ≥ m` key columns.
///
/// # Safety
/// AVX-512 as for [`window_heads_d32_avx512`]; `args.b` holds `m` rows of `rs` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
unsafe fn logits_softmax_avx512<const KB: usize>(
    args: &LogitsArgs,
    kt: &[[f32; MP]; 32],
    s: &mut [[f32; MP]; MP],
) {
    use std::arch::x86_64::*;
    let LogitsArgs {
        b,
        rs,
        q0,
        m,
        scale,
        bh,
        mask,
    } = *args;
    let vscale = _mm512_set1_ps(scale);
    // The key columns of each block of 16 that lie inside the window.
    let lanes: [__mmask16; KB] = std::array::from_fn(|q| {
        let count = (m - (16 * q).min(m)).min(16);
        ((1u32 << count) - 1) as __mmask16
    });
    let mut i = 0;
    while i < m {
        let qp = [0, 1, 2, 3].map(|r| b.add((i + r).min(m - 1) * rs + q0));
        let mut acc = [[_mm512_setzero_ps(); KB]; 4];
        for (dd, krow) in kt.iter().enumerate() {
            let kp = krow.as_ptr();
            let kv: [__m512; KB] = std::array::from_fn(|q| _mm512_loadu_ps(kp.add(16 * q)));
            for r in 0..4 {
                let x = _mm512_set1_ps(*qp[r].add(dd));
                for q in 0..KB {
                    acc[r][q] = _mm512_fmadd_ps(x, kv[q], acc[r][q]);
                }
            }
        }
        // The softmax while the row is in registers: the key columns beyond m count as −∞ in
        // the maximum and as 0 in the sum, and are stored as 0.
        for (r, acc) in acc.iter().enumerate().take(m - i) {
            let row = i + r;
            let mut v = [_mm512_setzero_ps(); KB];
            let mut row_max = _mm512_set1_ps(f32::NEG_INFINITY);
            for q in 0..KB {
                let at = row * m + 16 * q;
                let mut x = _mm512_mul_ps(acc[q], vscale);
                x = _mm512_add_ps(x, _mm512_maskz_loadu_ps(lanes[q], bh.as_ptr().add(at)));
                if let Some(mk) = mask {
                    x = _mm512_add_ps(x, _mm512_maskz_loadu_ps(lanes[q], mk.as_ptr().add(at)));
                }
                v[q] = x;
                row_max = _mm512_mask_max_ps(row_max, lanes[q], row_max, x);
            }
            let row_max = _mm512_set1_ps(_mm512_reduce_max_ps(row_max));
            let mut sum = _mm512_setzero_ps();
            for x in v.iter_mut() {
                *x = super::kernels::exp_avx512(_mm512_sub_ps(*x, row_max));
            }
            for (q, x) in v.iter_mut().enumerate() {
                *x = _mm512_maskz_mov_ps(lanes[q], *x);
                sum = _mm512_add_ps(sum, *x);
            }
            let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
            let sp = s[row].as_mut_ptr();
            for (q, &x) in v.iter().enumerate() {
                _mm512_storeu_ps(sp.add(16 * q), _mm512_mul_ps(x, inv));
            }
        }
        i += 4;
    }
}

/// `o[i, 0..32] = Σ_j s[i][j] · v_j` for the `m` rows of one head (`o` rows `c` apart).
///
/// # Safety
/// AVX-512 as for [`window_heads_d32_avx512`]; `b` holds `m` rows of `rs` values with this
/// head's values at column `v0`, `o` `m` rows of 32 values `c` apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
unsafe fn probs_times_v_avx512(
    b: *const f32,
    rs: usize,
    v0: usize,
    m: usize,
    s: &[[f32; MP]; MP],
    o: *mut f32,
    c: usize,
) {
    use std::arch::x86_64::*;
    let mut i = 0;
    while i < m {
        let sr = [0, 1, 2, 3, 4, 5, 6, 7].map(|r| s[(i + r).min(m - 1)].as_ptr());
        let mut acc = [[_mm512_setzero_ps(); 2]; 8];
        for j in 0..m {
            let vp = b.add(j * rs + v0);
            let (x0, x1) = (_mm512_loadu_ps(vp), _mm512_loadu_ps(vp.add(16)));
            for r in 0..8 {
                let p = _mm512_set1_ps(*sr[r].add(j));
                acc[r][0] = _mm512_fmadd_ps(p, x0, acc[r][0]);
                acc[r][1] = _mm512_fmadd_ps(p, x1, acc[r][1]);
            }
        }
        for (r, a) in acc.iter().enumerate().take(m - i) {
            let op = o.add((i + r) * c);
            _mm512_storeu_ps(op, a[0]);
            _mm512_storeu_ps(op.add(16), a[1]);
        }
        i += 8;
    }
}

/// Softmax attention of all heads of one window with `d = 32`: the AVX2 + FMA kernel where the
/// CPU has it, else the portable one.
#[allow(clippy::too_many_arguments)]
fn window_heads_d32(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    scale: f32,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    match vector() {
        // SAFETY: `vector()` reported AVX-512; the kernel checks its slice bounds.
        #[cfg(target_arch = "x86_64")]
        Vector::Avx512 => unsafe {
            window_heads_d32_avx512(base, o, m, c, heads, scale, bias, mask)
        },
        // SAFETY: `vector()` reported AVX2 and FMA; the kernel checks its slice bounds.
        #[cfg(target_arch = "x86_64")]
        Vector::Avx2 => unsafe { window_heads_d32_avx2(base, o, m, c, heads, scale, bias, mask) },
        _ => window_heads_d32_portable(base, o, m, c, heads, scale, bias, mask),
    }
}

thread_local! {
    static LOGITS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Softmax attention in every window and head.
///
/// `qkv` holds one row of `3C` per window slot (`[q | k | v]`, each `[heads][d]`), `out` gets
/// one row of `C` per slot (heads concatenated). `bias` is `[heads, m, m]`, `mask`
/// `[windows, m, m]`.
#[allow(clippy::too_many_arguments)]
pub fn window_attention(
    qkv: &[f32],
    out: &mut [f32],
    total_windows: usize,
    m: usize,
    c: usize,
    heads: usize,
    bias: &[f32],
    mask: Option<&[f32]>,
    windows_per_batch: usize,
) {
    attention_impl(
        qkv,
        out,
        total_windows,
        m,
        c,
        heads,
        bias,
        mask,
        windows_per_batch,
        WindowKernel::Best,
    )
}

/// Which kernel attends within a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WindowKernel {
    /// [`window_attention_one`]: register-tiled where the window fits, else per-head products.
    Best,
    /// Always the per-head products (what the register-tiled kernels are tested against).
    #[cfg_attr(not(test), allow(dead_code))]
    Products,
}

#[allow(clippy::too_many_arguments)]
fn attention_impl(
    qkv: &[f32],
    out: &mut [f32],
    total_windows: usize,
    m: usize,
    c: usize,
    heads: usize,
    bias: &[f32],
    mask: Option<&[f32]>,
    windows_per_batch: usize,
    kernel: WindowKernel,
) {
    let rs = 3 * c;
    threads::for_each_chunk_mut(&mut out[..total_windows * m * c], m * c, |w, o| {
        let base = &qkv[w * m * rs..(w + 1) * m * rs];
        let mask = mask.map(|mk| {
            let wi = w % windows_per_batch;
            &mk[wi * m * m..(wi + 1) * m * m]
        });
        match kernel {
            WindowKernel::Best => window_attention_one(base, o, m, c, heads, bias, mask),
            WindowKernel::Products => attend_with_gemms(base, o, m, c, heads, bias, mask),
        }
    });
}

/// Softmax attention of all heads of one window, on the calling thread: `base` holds the
/// window's `m` rows of `[q | k | v]` (`3c` wide), `o` gets its `m` rows of `c`; `bias` is
/// `[heads, m, m]`, `mask` the window's `[m, m]` shift mask.
#[allow(clippy::too_many_arguments)]
pub fn window_attention_one(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    let d = c / heads;
    if d == 32 && m <= MP {
        let scale = (d as f32).powf(-0.5);
        return window_heads_d32(base, o, m, c, heads, scale, bias, mask);
    }
    attend_with_gemms(base, o, m, c, heads, bias, mask)
}

/// [`window_attention_one`] through general serial GEMMs (any head width and window size).
fn attend_with_gemms(
    base: &[f32],
    o: &mut [f32],
    m: usize,
    c: usize,
    heads: usize,
    bias: &[f32],
    mask: Option<&[f32]>,
) {
    let d = c / heads;
    let scale = (d as f32).powf(-0.5);
    let rs = 3 * c;
    LOGITS.with(|cell| {
        let mut logits = cell.borrow_mut();
        if logits.len() < m * m {
            logits.resize(m * m, 0.0);
        }
        let logits = &mut logits[..m * m];
        for h in 0..heads {
            let q = Mat::rm(&base[h * d..], m, d, rs);
            let kt = Mat::tr(&base[c + h * d..], d, m, rs);
            gemm_serial(q, kt, logits, m, Accumulate::Overwrite);
            let bh = &bias[h * m * m..(h + 1) * m * m];
            match mask {
                Some(mk) => {
                    for ((l, &b), &mv) in logits.iter_mut().zip(bh).zip(mk) {
                        *l = *l * scale + b + mv;
                    }
                }
                None => {
                    for (l, &b) in logits.iter_mut().zip(bh) {
                        *l = *l * scale + b;
                    }
                }
            }
            logits.chunks_mut(m).for_each(softmax_row);
            let v = Mat::rm(&base[2 * c + h * d..], m, d, rs);
            let p = Mat::rm(logits, m, m, m);
            gemm_serial(p, v, &mut o[h * d..], c, Accumulate::Overwrite);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Grid;

    #[test]
    fn token_rows_go_into_the_windows_and_back() {
        // 5×9 in 7×7 windows, shifted by 3: 98 slots for 45 tokens.
        let win = WindowTables::new(Grid { h: 5, w: 9 }, 7, 3);
        assert!(win.mostly_padded());
        // Swin-T at 256×336: the first stage (64×84 in 70×84) is not, the third (16×21) is.
        assert!(!WindowTables::new(Grid { h: 64, w: 84 }, 7, 3).mostly_padded());
        assert!(WindowTables::new(Grid { h: 16, w: 21 }, 7, 0).mostly_padded());
        let (batch, width) = (2, 3);
        let n = win.grid.tokens();
        let rows: Vec<f32> = (0..batch * n * width).map(|i| i as f32).collect();
        let fill = [-1.0, -2.0, -3.0];
        let mut slots = vec![0.0; batch * win.slots() * width];
        win.gather(&rows, batch, width, &fill, &mut slots);
        let padded = slots.chunks(width).filter(|r| *r == fill).count();
        assert_eq!(padded, batch * (win.slots() - n));
        let mut back = vec![0.0; rows.len()];
        win.scatter(&slots, batch, width, &mut back);
        assert_eq!(back, rows);
        // The gather is the window partition of the token rows: what `scatter_add` undoes.
        let mut added = vec![0.0; rows.len()];
        win.scatter_add(&slots, batch, width, &mut added);
        assert_eq!(added, rows);
    }

    #[test]
    fn every_d32_kernel_matches_the_generic_one() {
        let (m, c, heads) = (64, 96, 3);
        let qkv: Vec<f32> = (0..m * 3 * c)
            .map(|i| (((i * 7919) % 1000) as f32 * 1e-3 - 0.5) * 2.0)
            .collect();
        let bias: Vec<f32> = (0..heads * m * m)
            .map(|i| ((i % 13) as f32 - 6.0) * 0.1)
            .collect();
        let mask: Vec<f32> = (0..m * m)
            .map(|i| if (i / 7) % 5 == 0 { -100.0 } else { 0.0 })
            .collect();
        for mk in [None, Some(&mask[..])] {
            for mm in [49, 16, 1, 33, 64, 17, 32] {
                let bias = &bias[..heads * mm * mm];
                let mk = mk.map(|k| &k[..mm * mm]);
                // The generic kernel as compiled for baseline x86-64 is the reference.
                let mut want = vec![0.0; m * c];
                window_heads::<32>(&qkv, &mut want, mm, c, heads, 0.17, bias, mk);
                let mut got = vec![vec![0.0; m * c]; 4];
                // Its run-time dispatched compilation (AVX-512 where the CPU has it) …
                window_heads_d32_portable(&qkv, &mut got[0], mm, c, heads, 0.17, bias, mk);
                // … the kernel the network picks …
                window_heads_d32(&qkv, &mut got[1], mm, c, heads, 0.17, bias, mk);
                // … and the AVX2 kernel, whenever the CPU can run it.
                #[cfg(target_arch = "x86_64")]
                if crate::model::cpu::isa::detected().vector() >= Vector::Avx2 {
                    // SAFETY: AVX2 and FMA were detected.
                    unsafe {
                        window_heads_d32_avx2(&qkv, &mut got[2], mm, c, heads, 0.17, bias, mk)
                    };
                } else {
                    got[2].clone_from(&want);
                }
                #[cfg(not(target_arch = "x86_64"))]
                got[2].clone_from(&want);
                // … and the AVX-512 kernel.
                #[cfg(target_arch = "x86_64")]
                if crate::model::cpu::isa::detected().vector() >= Vector::Avx512 {
                    // SAFETY: AVX-512 was detected.
                    unsafe {
                        window_heads_d32_avx512(&qkv, &mut got[3], mm, c, heads, 0.17, bias, mk)
                    };
                } else {
                    got[3].clone_from(&want);
                }
                #[cfg(not(target_arch = "x86_64"))]
                got[3].clone_from(&want);
                for (which, g) in got.iter().enumerate() {
                    let diff = want
                        .iter()
                        .zip(g)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f32::max);
                    assert!(diff < 1e-5, "kernel {which}, m {mm}: {diff}");
                }
            }
        }
    }

    #[test]
    fn specialised_kernel_matches_gemm_path() {
        let (windows, m, c, heads) = (3, 49, 64, 2);
        let qkv: Vec<f32> = (0..windows * m * 3 * c)
            .map(|i| (((i * 7919) % 1000) as f32 * 1e-3 - 0.5) * 2.0)
            .collect();
        let bias: Vec<f32> = (0..heads * m * m)
            .map(|i| ((i % 13) as f32 - 6.0) * 0.1)
            .collect();
        let mask: Vec<f32> = (0..windows * m * m)
            .map(|i| if (i / 7) % 5 == 0 { -100.0 } else { 0.0 })
            .collect();
        for mk in [None, Some(&mask[..])] {
            let mut a = vec![0.0; windows * m * c];
            let mut b = vec![0.0; windows * m * c];
            let best = WindowKernel::Best;
            attention_impl(&qkv, &mut a, windows, m, c, heads, &bias, mk, windows, best);
            let products = WindowKernel::Products;
            attention_impl(
                &qkv, &mut b, windows, m, c, heads, &bias, mk, windows, products,
            );
            let diff = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(diff < 1e-5, "specialised vs gemm: {diff}");
        }
    }
}
