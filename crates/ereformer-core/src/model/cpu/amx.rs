//! Products of the linear layers on Intel's AMX tile unit, at single-precision accuracy.
//!
//! Xeons from Sapphire Rapids on have AMX: eight 1 KiB tile registers and a matrix unit whose
//! `TDPBF16PS` multiplies a 16×32 bf16 tile by a 32×16 one into 16×16 f32 accumulators, 8,192
//! multiply-adds an instruction: an order of magnitude more bf16 work a core than AVX-512 does
//! in f32 (decisions 0007 and 0013 have the measured rates).
//!
//! bf16 keeps 8 of f32's 24 significant bits, so a plain bf16 product would miss the golden
//! tolerances by three orders of magnitude. Every f32 is instead split into three bf16,
//! `x = hi + mid + lo`, each the nearest bf16 to what the ones before it leave; for normal
//! numbers the split is exact. A product is then the sum of the six partial products of
//! relative weight 2⁻¹⁶ or more,
//!
//! ```text
//! hi·hi + hi·mid + mid·hi + hi·lo + lo·hi + mid·mid
//! ```
//!
//! and what is left out (`mid·lo`, `lo·mid`, `lo·lo`) is below 2⁻²⁴ relative: f32 rounding.
//! The tile unit multiplies bf16 exactly and accumulates in f32 with round-to-nearest-even, so
//! the result is as accurate as an f32 FMA loop (against f64 its error is smaller than a
//! sequential f32 loop's on the network's shapes). Six products at sixteen times the FMA rate
//! still leave the tile unit ahead of AVX-512, by less on the wide products fed from L2 than in
//! a loop that stays in L1 (decision 0007).
//!
//! Layouts (bf16 stored as `u16`):
//! * weights, [`TilePanels`]: `[panel][chunk][part][16][16][2]`: a panel is 16 output columns
//!   (their count padded to even, so a kernel always covers 32), a chunk 32 inner rows, a part
//!   one of hi/mid/lo; inside a tile the VNNI order the unit reads (pairs of inner rows
//!   interleaved per column). The inner dimension is cut into segments (the whole of it, or
//!   the two halves of the GRViT gate, which is applied to two inputs), each padded to whole
//!   chunks, so a product with one segment starts at a chunk.
//! * activations, packed by each task for its 32 rows: `[chunk][part][32][32]`, so one tile
//!   (16 rows of a chunk) is 1 KiB of consecutive memory.
//!
//! A kernel call accumulates a 32 × 32 block of C in four tiles and runs all six products of a
//! chunk before the next: the order `lo·hi, hi·hi, mid·hi, mid·mid, hi·mid, hi·lo` changes one
//! operand pair at a time, so 24 tile products need 14 tile loads, not 24.
//!
//! Only used when [`super::isa::isa`] reports [`super::isa::Isa::Amx`]: the CPU has AMX-BF16
//! and AVX512-BF16 (which splits the activations), and the kernel granted this process the tile
//! state (Linux `arch_prctl`).

use super::isa::tile_unit_available;
use super::kernels::{Epilogue, Phase};
use super::threads::{for_each_task, Workers};
use super::view::Accumulate;
use super::view::BlockMut;
use std::cell::RefCell;

/// Inner rows of one chunk (one tile's depth in bf16).
const CHUNK: usize = 32;
/// Rows of activations one kernel call covers (two tiles).
const ROWS: usize = 32;
/// u16 values of one tile (16 rows of 64 bytes).
const TILE: usize = 512;

/// Nearest bf16 (ties to even) and what it leaves, as f32.
#[inline(always)]
fn split_once(x: f32) -> (u16, f32) {
    let bits = x.to_bits();
    let rounded = bits.wrapping_add(0x7FFF + ((bits >> 16) & 1));
    let hi = (rounded >> 16) as u16;
    (hi, x - widen(hi))
}

#[inline(always)]
fn widen(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x = hi + mid + lo` in bf16 (exact for normal `x` whose parts stay normal).
#[inline(always)]
fn split3(x: f32) -> [u16; 3] {
    let (hi, r) = split_once(x);
    let (mid, r) = split_once(r);
    let (lo, _) = split_once(r);
    [hi, mid, lo]
}

/// A right-hand operand `[k, n]` packed once, at load time, for the tile unit (see the module
/// documentation for the layout).
#[derive(Debug, Clone)]
pub struct TilePanels {
    data: Vec<u16>,
    k: usize,
    n: usize,
    /// Inner rows of one segment (divides `k`).
    seg: usize,
    /// Chunks of one segment.
    seg_chunks: usize,
    /// Chunks of the whole inner dimension.
    chunks: usize,
    /// 16-column panels, even.
    panels: usize,
}

impl TilePanels {
    /// Packs a row-major `[k, n]` matrix whose inner dimension is used in segments of `seg`
    /// rows (`seg` divides `k`; `seg = k` for one segment).
    pub fn new(w: &[f32], k: usize, n: usize, seg: usize) -> Self {
        assert!(
            w.len() >= k * n,
            "weight has {} values, not {k}×{n}",
            w.len()
        );
        assert!(
            seg > 0 && k % seg == 0,
            "segments of {seg} rows do not divide {k}"
        );
        let seg_chunks = seg.div_ceil(CHUNK);
        let chunks = (k / seg) * seg_chunks;
        let panels = n.div_ceil(16).next_multiple_of(2);
        let mut data = vec![0u16; panels * chunks * 3 * TILE];
        // One panel per task (the weights of a large network take a second or so serially).
        super::threads::for_each_chunk_mut(&mut data, chunks * 3 * TILE, |p, panel| {
            for col in p * 16..n.min(p * 16 + 16) {
                let j = col - p * 16;
                for kk in 0..k {
                    let (s, within) = (kk / seg, kk % seg);
                    let chunk = s * seg_chunks + within / CHUNK;
                    let row = within % CHUNK;
                    let at = chunk * 3 * TILE + (row / 2) * 32 + j * 2 + (row & 1);
                    for (q, v) in split3(w[kk * n + col]).into_iter().enumerate() {
                        panel[at + q * TILE] = v;
                    }
                }
            }
        });
        Self {
            data,
            k,
            n,
            seg,
            seg_chunks,
            chunks,
            panels,
        }
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// Inner rows of one segment.
    pub fn segment(&self) -> usize {
        self.seg
    }

    /// The values of the original `[k, n]` matrix: `hi + (mid + lo)`, which is exact for
    /// normal values.
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0.0; self.k * self.n];
        for kk in 0..self.k {
            let (s, within) = (kk / self.seg, kk % self.seg);
            let chunk = s * self.seg_chunks + within / CHUNK;
            let row = within % CHUNK;
            for col in 0..self.n {
                let (p, j) = (col / 16, col % 16);
                let at = (p * self.chunks + chunk) * 3 * TILE + (row / 2) * 32 + j * 2 + (row & 1);
                let [hi, mid, lo] = [0, 1, 2].map(|q| widen(self.data[at + q * TILE]));
                w[kk * self.n + col] = hi + (mid + lo);
            }
        }
        w
    }
}

/// The tile shapes every kernel uses: tmm0–3 accumulators (16 rows × 16 f32), tmm4–5 two
/// activation tiles (16 rows × 32 bf16), tmm6–7 two weight tiles (16 pair rows × 32 bf16).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Loads the tile configuration on this thread; [`release`] ends it.
///
/// # Safety
/// [`available`] must have returned true.
#[cfg(target_arch = "x86_64")]
unsafe fn configure() {
    let mut cfg = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [0; 16],
        rows: [0; 16],
    };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
}

/// Returns the tile registers to their initial state (so the OS need not save them).
///
/// # Safety
/// As for [`configure`].
#[cfg(target_arch = "x86_64")]
unsafe fn release() {
    std::arch::asm!("tilerelease", options(nostack, nomem));
}

/// Starts a 32 × 32 block of C in tmm0–3 (rows 0–15 | 16–31 × columns 0–15 | 16–31): loaded
/// from `c` (row stride `ldc_bytes`) when `load`, else zero.
///
/// # Safety
/// The tile configuration is loaded; with `load`, `c` covers the block.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn start_accumulators(c: *mut f32, ldc_bytes: usize, load: bool) {
    use std::arch::asm;
    if load {
        let c16 = (c as *mut u8).add(16 * ldc_bytes);
        asm!(
            "tileloadd tmm0, [{c} + {s}*1]",
            "tileloadd tmm1, [{c} + {s}*1 + 64]",
            "tileloadd tmm2, [{d} + {s}*1]",
            "tileloadd tmm3, [{d} + {s}*1 + 64]",
            c = in(reg) c, d = in(reg) c16, s = in(reg) ldc_bytes,
            options(nostack, readonly),
        );
    } else {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    }
}

/// Stores tmm0–3 as the 32 × 32 block of C at `c` (row stride `ldc_bytes`).
///
/// # Safety
/// The tile configuration is loaded; `c` covers the block.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_accumulators(c: *mut f32, ldc_bytes: usize) {
    let c16 = (c as *mut u8).add(16 * ldc_bytes);
    std::arch::asm!(
        "tilestored [{c} + {s}*1], tmm0",
        "tilestored [{c} + {s}*1 + 64], tmm1",
        "tilestored [{d} + {s}*1], tmm2",
        "tilestored [{d} + {s}*1 + 64], tmm3",
        c = in(reg) c, d = in(reg) c16, s = in(reg) ldc_bytes,
        options(nostack),
    );
}

/// `C[32, 32] (+)= A·B` over `chunks` chunks, all six products: `a` the task's packed
/// activations at its first chunk, `b0`/`b1` the two panels' tiles at the first chunk, `c`
/// with a row stride of `ldc_bytes`; `load` adds to what `c` holds.
///
/// # Safety
/// The tile configuration is loaded; every pointer covers what is read or written.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn block(
    a: *const u16,
    b0: *const u16,
    b1: *const u16,
    chunks: usize,
    c: *mut f32,
    ldc_bytes: usize,
    load: bool,
) {
    use std::arch::asm;
    start_accumulators(c, ldc_bytes, load);
    // Per chunk (bytes): activations hi/mid/lo at +0/+2048/+4096, their rows 16–31 1024
    // further; weights hi/mid/lo at +0/+1024/+2048 of each panel. tmm4–5 hold an activation
    // part, tmm6–7 a weight part. The next chunk's weights are fetched into L1 meanwhile: the
    // tile registers are not renamed, so a tile load that misses L1 stalls the unit.
    asm!(
        "2:",
        // lo·hi
        "tileloadd tmm4, [{a} + {s}*1 + 4096]",
        "tileloadd tmm5, [{a} + {s}*1 + 5120]",
        "tileloadd tmm6, [{b0} + {s}*1]",
        "tileloadd tmm7, [{b1} + {s}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b0} + 3072]", "prefetcht0 [{b0} + 3136]", "prefetcht0 [{b0} + 3200]",
        "prefetcht0 [{b0} + 3264]", "prefetcht0 [{b0} + 3328]", "prefetcht0 [{b0} + 3392]",
        "prefetcht0 [{b0} + 3456]", "prefetcht0 [{b0} + 3520]", "prefetcht0 [{b0} + 3584]",
        "prefetcht0 [{b0} + 3648]", "prefetcht0 [{b0} + 3712]", "prefetcht0 [{b0} + 3776]",
        "prefetcht0 [{b0} + 3840]", "prefetcht0 [{b0} + 3904]", "prefetcht0 [{b0} + 3968]",
        "prefetcht0 [{b0} + 4032]",
        "prefetcht0 [{a} + 6144]", "prefetcht0 [{a} + 6208]", "prefetcht0 [{a} + 6272]",
        "prefetcht0 [{a} + 6336]", "prefetcht0 [{a} + 6400]", "prefetcht0 [{a} + 6464]",
        "prefetcht0 [{a} + 6528]", "prefetcht0 [{a} + 6592]", "prefetcht0 [{a} + 6656]",
        "prefetcht0 [{a} + 6720]", "prefetcht0 [{a} + 6784]", "prefetcht0 [{a} + 6848]",
        "prefetcht0 [{a} + 6912]", "prefetcht0 [{a} + 6976]", "prefetcht0 [{a} + 7040]",
        "prefetcht0 [{a} + 7104]",
        // hi·hi
        "tileloadd tmm4, [{a} + {s}*1]",
        "tileloadd tmm5, [{a} + {s}*1 + 1024]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b1} + 3072]", "prefetcht0 [{b1} + 3136]", "prefetcht0 [{b1} + 3200]",
        "prefetcht0 [{b1} + 3264]", "prefetcht0 [{b1} + 3328]", "prefetcht0 [{b1} + 3392]",
        "prefetcht0 [{b1} + 3456]", "prefetcht0 [{b1} + 3520]", "prefetcht0 [{b1} + 3584]",
        "prefetcht0 [{b1} + 3648]", "prefetcht0 [{b1} + 3712]", "prefetcht0 [{b1} + 3776]",
        "prefetcht0 [{b1} + 3840]", "prefetcht0 [{b1} + 3904]", "prefetcht0 [{b1} + 3968]",
        "prefetcht0 [{b1} + 4032]",
        "prefetcht0 [{a} + 7168]", "prefetcht0 [{a} + 7232]", "prefetcht0 [{a} + 7296]",
        "prefetcht0 [{a} + 7360]", "prefetcht0 [{a} + 7424]", "prefetcht0 [{a} + 7488]",
        "prefetcht0 [{a} + 7552]", "prefetcht0 [{a} + 7616]", "prefetcht0 [{a} + 7680]",
        "prefetcht0 [{a} + 7744]", "prefetcht0 [{a} + 7808]", "prefetcht0 [{a} + 7872]",
        "prefetcht0 [{a} + 7936]", "prefetcht0 [{a} + 8000]", "prefetcht0 [{a} + 8064]",
        "prefetcht0 [{a} + 8128]",
        // mid·hi
        "tileloadd tmm4, [{a} + {s}*1 + 2048]",
        "tileloadd tmm5, [{a} + {s}*1 + 3072]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b0} + 4096]", "prefetcht0 [{b0} + 4160]", "prefetcht0 [{b0} + 4224]",
        "prefetcht0 [{b0} + 4288]", "prefetcht0 [{b0} + 4352]", "prefetcht0 [{b0} + 4416]",
        "prefetcht0 [{b0} + 4480]", "prefetcht0 [{b0} + 4544]", "prefetcht0 [{b0} + 4608]",
        "prefetcht0 [{b0} + 4672]", "prefetcht0 [{b0} + 4736]", "prefetcht0 [{b0} + 4800]",
        "prefetcht0 [{b0} + 4864]", "prefetcht0 [{b0} + 4928]", "prefetcht0 [{b0} + 4992]",
        "prefetcht0 [{b0} + 5056]",
        "prefetcht0 [{a} + 8192]", "prefetcht0 [{a} + 8256]", "prefetcht0 [{a} + 8320]",
        "prefetcht0 [{a} + 8384]", "prefetcht0 [{a} + 8448]", "prefetcht0 [{a} + 8512]",
        "prefetcht0 [{a} + 8576]", "prefetcht0 [{a} + 8640]", "prefetcht0 [{a} + 8704]",
        "prefetcht0 [{a} + 8768]", "prefetcht0 [{a} + 8832]", "prefetcht0 [{a} + 8896]",
        "prefetcht0 [{a} + 8960]", "prefetcht0 [{a} + 9024]", "prefetcht0 [{a} + 9088]",
        "prefetcht0 [{a} + 9152]",
        // mid·mid
        "tileloadd tmm6, [{b0} + {s}*1 + 1024]",
        "tileloadd tmm7, [{b1} + {s}*1 + 1024]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b1} + 4096]", "prefetcht0 [{b1} + 4160]", "prefetcht0 [{b1} + 4224]",
        "prefetcht0 [{b1} + 4288]", "prefetcht0 [{b1} + 4352]", "prefetcht0 [{b1} + 4416]",
        "prefetcht0 [{b1} + 4480]", "prefetcht0 [{b1} + 4544]", "prefetcht0 [{b1} + 4608]",
        "prefetcht0 [{b1} + 4672]", "prefetcht0 [{b1} + 4736]", "prefetcht0 [{b1} + 4800]",
        "prefetcht0 [{b1} + 4864]", "prefetcht0 [{b1} + 4928]", "prefetcht0 [{b1} + 4992]",
        "prefetcht0 [{b1} + 5056]",
        "prefetcht0 [{a} + 9216]", "prefetcht0 [{a} + 9280]", "prefetcht0 [{a} + 9344]",
        "prefetcht0 [{a} + 9408]", "prefetcht0 [{a} + 9472]", "prefetcht0 [{a} + 9536]",
        "prefetcht0 [{a} + 9600]", "prefetcht0 [{a} + 9664]", "prefetcht0 [{a} + 9728]",
        "prefetcht0 [{a} + 9792]", "prefetcht0 [{a} + 9856]", "prefetcht0 [{a} + 9920]",
        "prefetcht0 [{a} + 9984]", "prefetcht0 [{a} + 10048]", "prefetcht0 [{a} + 10112]",
        "prefetcht0 [{a} + 10176]",
        // hi·mid
        "tileloadd tmm4, [{a} + {s}*1]",
        "tileloadd tmm5, [{a} + {s}*1 + 1024]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b0} + 5120]", "prefetcht0 [{b0} + 5184]", "prefetcht0 [{b0} + 5248]",
        "prefetcht0 [{b0} + 5312]", "prefetcht0 [{b0} + 5376]", "prefetcht0 [{b0} + 5440]",
        "prefetcht0 [{b0} + 5504]", "prefetcht0 [{b0} + 5568]", "prefetcht0 [{b0} + 5632]",
        "prefetcht0 [{b0} + 5696]", "prefetcht0 [{b0} + 5760]", "prefetcht0 [{b0} + 5824]",
        "prefetcht0 [{b0} + 5888]", "prefetcht0 [{b0} + 5952]", "prefetcht0 [{b0} + 6016]",
        "prefetcht0 [{b0} + 6080]",
        "prefetcht0 [{a} + 10240]", "prefetcht0 [{a} + 10304]", "prefetcht0 [{a} + 10368]",
        "prefetcht0 [{a} + 10432]", "prefetcht0 [{a} + 10496]", "prefetcht0 [{a} + 10560]",
        "prefetcht0 [{a} + 10624]", "prefetcht0 [{a} + 10688]", "prefetcht0 [{a} + 10752]",
        "prefetcht0 [{a} + 10816]", "prefetcht0 [{a} + 10880]", "prefetcht0 [{a} + 10944]",
        "prefetcht0 [{a} + 11008]", "prefetcht0 [{a} + 11072]", "prefetcht0 [{a} + 11136]",
        "prefetcht0 [{a} + 11200]",
        // hi·lo
        "tileloadd tmm6, [{b0} + {s}*1 + 2048]",
        "tileloadd tmm7, [{b1} + {s}*1 + 2048]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "prefetcht0 [{b1} + 5120]", "prefetcht0 [{b1} + 5184]", "prefetcht0 [{b1} + 5248]",
        "prefetcht0 [{b1} + 5312]", "prefetcht0 [{b1} + 5376]", "prefetcht0 [{b1} + 5440]",
        "prefetcht0 [{b1} + 5504]", "prefetcht0 [{b1} + 5568]", "prefetcht0 [{b1} + 5632]",
        "prefetcht0 [{b1} + 5696]", "prefetcht0 [{b1} + 5760]", "prefetcht0 [{b1} + 5824]",
        "prefetcht0 [{b1} + 5888]", "prefetcht0 [{b1} + 5952]", "prefetcht0 [{b1} + 6016]",
        "prefetcht0 [{b1} + 6080]",
        "prefetcht0 [{a} + 11264]", "prefetcht0 [{a} + 11328]", "prefetcht0 [{a} + 11392]",
        "prefetcht0 [{a} + 11456]", "prefetcht0 [{a} + 11520]", "prefetcht0 [{a} + 11584]",
        "prefetcht0 [{a} + 11648]", "prefetcht0 [{a} + 11712]", "prefetcht0 [{a} + 11776]",
        "prefetcht0 [{a} + 11840]", "prefetcht0 [{a} + 11904]", "prefetcht0 [{a} + 11968]",
        "prefetcht0 [{a} + 12032]", "prefetcht0 [{a} + 12096]", "prefetcht0 [{a} + 12160]",
        "prefetcht0 [{a} + 12224]",
        "add {a}, 6144",
        "add {b0}, 3072",
        "add {b1}, 3072",
        "dec {n}",
        "jnz 2b",
        a = inout(reg) a => _,
        b0 = inout(reg) b0 => _,
        b1 = inout(reg) b1 => _,
        n = inout(reg) chunks => _,
        s = in(reg) 64usize,
        options(nostack, readonly),
    );
    store_accumulators(c, ldc_bytes);
}

/// [`block`] for activations read in place from a split map (see [`conv3x3_rows`]): chunk `i`
/// of the block starts `offsets[i]` bytes after `a`, its 32 rows `a_stride` bytes apart, the
/// parts hi/mid/lo of a row at +0/+64/+128.
///
/// # Safety
/// As for [`block`]; `offsets` holds `chunks` entries and every row read is inside the map.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn block_strided(
    a: *const u16,
    offsets: *const usize,
    a_stride: usize,
    b0: *const u16,
    b1: *const u16,
    chunks: usize,
    c: *mut f32,
    ldc_bytes: usize,
) {
    use std::arch::asm;
    start_accumulators(c, ldc_bytes, false);
    // The same six products in the same order as `block`; tmm4–5 hold rows 0–15 / 16–31 of
    // an activation part, tmm6–7 a weight part of the two panels.
    asm!(
        "2:",
        "mov {r}, {base}",
        "add {r}, [{offs}]",
        "lea {r16}, [{r} + {s16}]",
        // lo·hi
        "tileloadd tmm4, [{r} + {s}*1 + 128]",
        "tileloadd tmm5, [{r16} + {s}*1 + 128]",
        "tileloadd tmm6, [{b0} + {sb}*1]",
        "tileloadd tmm7, [{b1} + {sb}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        // hi·hi
        "tileloadd tmm4, [{r} + {s}*1]",
        "tileloadd tmm5, [{r16} + {s}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        // mid·hi
        "tileloadd tmm4, [{r} + {s}*1 + 64]",
        "tileloadd tmm5, [{r16} + {s}*1 + 64]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        // mid·mid
        "tileloadd tmm6, [{b0} + {sb}*1 + 1024]",
        "tileloadd tmm7, [{b1} + {sb}*1 + 1024]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        // hi·mid
        "tileloadd tmm4, [{r} + {s}*1]",
        "tileloadd tmm5, [{r16} + {s}*1]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        // hi·lo
        "tileloadd tmm6, [{b0} + {sb}*1 + 2048]",
        "tileloadd tmm7, [{b1} + {sb}*1 + 2048]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "add {offs}, 8",
        "add {b0}, 3072",
        "add {b1}, 3072",
        "dec {n}",
        "jnz 2b",
        base = in(reg) a,
        offs = inout(reg) offsets => _,
        b0 = inout(reg) b0 => _,
        b1 = inout(reg) b1 => _,
        n = inout(reg) chunks => _,
        s = in(reg) a_stride,
        s16 = in(reg) 16 * a_stride,
        sb = in(reg) 64usize,
        r = out(reg) _,
        r16 = out(reg) _,
        options(nostack, readonly),
    );
    store_accumulators(c, ldc_bytes);
}

/// The three bf16 parts (`hi`, `mid`, `lo`, each 32 packed values in order) of the 32 f32 in
/// `x0` (the first 16) and `x1`.
///
/// `VCVTNE2PS2BF16` (AVX512-BF16) rounds 32 values to the nearest bf16, ties to even, and packs
/// them in one instruction, faster than rounding with integer arithmetic (decisions 0008,
/// 0013). It
/// reads subnormal inputs as zero; the split of a normal value is exact.
///
/// # Safety
/// The CPU has AVX-512F, AVX-512BW and AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn split32(
    x0: std::arch::x86_64::__m512,
    x1: std::arch::x86_64::__m512,
) -> [std::arch::x86_64::__m512i; 3] {
    use std::arch::x86_64::*;
    // 32 values → their nearest bf16 (packed) and those bf16 widened back to f32.
    let round = |x0: __m512, x1: __m512| {
        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(x1, x0));
        let widen =
            |h: __m256i| _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)));
        (
            packed,
            widen(_mm512_castsi512_si256(packed)),
            widen(_mm512_extracti64x4_epi64::<1>(packed)),
        )
    };
    let (hi, h0, h1) = round(x0, x1);
    let (r0, r1) = (_mm512_sub_ps(x0, h0), _mm512_sub_ps(x1, h1));
    let (mid, m0, m1) = round(r0, r1);
    let (lo, _, _) = round(_mm512_sub_ps(r0, m0), _mm512_sub_ps(r1, m1));
    [hi, mid, lo]
}

/// Masked loads of the `width ≤ 32` values at `src` as two vectors (zeros past `width`).
///
/// # Safety
/// The CPU has AVX-512F; `src` holds `width` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn load32(
    src: *const f32,
    width: usize,
) -> (std::arch::x86_64::__m512, std::arch::x86_64::__m512) {
    use std::arch::x86_64::*;
    let mask = |h: usize| {
        let cols = 16usize.min(width.saturating_sub(h * 16));
        ((1u32 << cols) - 1) as u16
    };
    (
        _mm512_maskz_loadu_ps(mask(0), src),
        _mm512_maskz_loadu_ps(mask(1), src.wrapping_add(16)),
    )
}

/// Splits `rows ≤ 32` rows of activations (row stride `lda`), the inner columns of segments
/// `0..segments` (`seg` columns each, from the start of `a`), into `out` as
/// `[chunk][part][32][32]` ([`split32`]); rows past `rows` and columns past a segment's end
/// are zero.
///
/// # Safety
/// The CPU has AVX-512F, AVX-512BW and AVX512-BF16; `a` holds `rows` rows of
/// `segments · seg` columns at stride `lda`; `out` holds `3 · chunks · 1024` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn pack_activations(
    a: &[f32],
    lda: usize,
    rows: usize,
    seg: usize,
    seg_chunks: usize,
    segments: usize,
    out: &mut [u16],
) {
    use std::arch::x86_64::*;
    let chunks = segments * seg_chunks;
    let part = ROWS * CHUNK;
    assert!(out.len() >= 3 * chunks * part);
    assert!(rows <= ROWS && (rows == 0 || (rows - 1) * lda + segments * seg <= a.len()));
    let dst = out.as_mut_ptr();
    for ch in 0..chunks {
        let (s, j) = (ch / seg_chunks, ch % seg_chunks);
        let col0 = s * seg + j * CHUNK;
        let width = CHUNK.min(seg - j * CHUNK);
        for r in 0..ROWS {
            let width = if r < rows { width } else { 0 };
            let (x0, x1) = load32(a.as_ptr().wrapping_add(r * lda + col0), width);
            let at = ch * 3 * part + r * CHUNK;
            for (q, v) in split32(x0, x1).into_iter().enumerate() {
                _mm512_storeu_si512(dst.add(q * part + at) as *mut _, v);
            }
        }
    }
}

/// Prefetches one chunk of activations (6 KiB at `a`) and of two weight panels (3 KiB at
/// `b0`, `b1`), and `rows` rows of 32 f32 of C at `c` (row stride `ldc` values).
///
/// # Safety
/// None needed for correctness (prefetches never fault); `c` rows must be computable
/// addresses (inside or one past the C buffer).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn prefetch_block(
    a: *const u16,
    b0: *const u16,
    b1: *const u16,
    c: *const f32,
    ldc: usize,
    rows: usize,
) {
    use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    for line in 0..96 {
        _mm_prefetch::<_MM_HINT_T0>((a as *const i8).wrapping_add(line * 64));
    }
    for line in 0..48 {
        _mm_prefetch::<_MM_HINT_T0>((b0 as *const i8).wrapping_add(line * 64));
        _mm_prefetch::<_MM_HINT_T0>((b1 as *const i8).wrapping_add(line * 64));
    }
    for r in 0..rows {
        let row = c.wrapping_add(r * ldc) as *const i8;
        _mm_prefetch::<_MM_HINT_T0>(row);
        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(64));
    }
}

/// `C[rows ≤ 32, pairs] (+)= A·B` for the panel pairs `pairs` of `tp`, `kernel(b0, b1, c,
/// ldc_bytes, accumulate)` multiplying the block's activations by the pair's panels from
/// chunk `first_chunk` on; `prefetch_a` is where the activations start, `c` C's first row of
/// the block (row stride `ldc`, `tp.n` columns). Full 32 × 32 tiles are written in place,
/// edge ones through a scratch tile.
///
/// # Safety
/// The tile configuration is loaded; `kernel` reads only what the block's activations and
/// the pair's panels hold; `c` covers `rows` rows of `tp.n` columns at stride `ldc`.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn multiply_rows(
    kernel: impl Fn(*const u16, *const u16, *mut f32, usize, bool),
    prefetch_a: *const u16,
    tp: &TilePanels,
    first_chunk: usize,
    pairs: std::ops::Range<usize>,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    accumulate: bool,
    epilogue: Epilogue,
) {
    let n = tp.n;
    let mut edge = EdgeTile([0.0; ROWS * 32]);
    for pair in pairs {
        let col0 = pair * 32;
        let cols = 32.min(n - col0);
        let b0 = tp
            .data
            .as_ptr()
            .add((2 * pair * tp.chunks + first_chunk) * 3 * TILE);
        let b1 = b0.add(tp.chunks * 3 * TILE);
        let ct = c.add(col0);
        // The block's C rows, and the next block's first chunk, into L1 while this one
        // computes (its first tile loads would stall otherwise).
        prefetch_block(
            prefetch_a,
            b0.add(2 * tp.chunks * 3 * TILE),
            b1.add(2 * tp.chunks * 3 * TILE),
            ct,
            ldc,
            rows,
        );
        epilogue.apply(
            Phase::BeforeProduct,
            BlockMut::from_raw(ct, rows, cols, ldc),
            col0,
        );
        if rows == ROWS && cols == 32 {
            kernel(b0, b1, ct, ldc * 4, accumulate);
        } else {
            if accumulate {
                for r in 0..rows {
                    std::ptr::copy_nonoverlapping(
                        ct.add(r * ldc),
                        edge.0.as_mut_ptr().add(r * 32),
                        cols,
                    );
                }
            }
            let e = edge.0.as_mut_ptr();
            kernel(b0, b1, e, 128, accumulate);
            for r in 0..rows {
                std::ptr::copy_nonoverlapping(e.add(r * 32), ct.add(r * ldc), cols);
            }
        }
        epilogue.apply(
            Phase::AfterProduct,
            BlockMut::from_raw(ct, rows, cols, ldc),
            col0,
        );
    }
}

thread_local! {
    /// Each thread's packed activations (grown to the largest product, then reused).
    static PACKED: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// 32 × 32 f32 for the tiles at the edges of C.
#[repr(C, align(64))]
struct EdgeTile([f32; ROWS * 32]);

/// `C[m, n] (+)= A[m, from..from+len] · B[from..from+len, :]`, `a` starting at column `from`
/// (row stride `lda`), C row stride `ldc`; `from` and `len` whole segments of `tp`. Parallel
/// over 32-row blocks × groups of panel pairs when `threads`.
///
/// # Panics
/// When [`available`] is false, or the views or segments are out of range.
#[allow(clippy::too_many_arguments)]
pub fn gemm_rows(
    a: &[f32],
    lda: usize,
    m: usize,
    tp: &TilePanels,
    from: usize,
    len: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: Accumulate,
    epilogue: Epilogue,
    workers: Workers,
) {
    assert!(
        tile_unit_available(),
        "the AMX path needs AMX-BF16 and the OS's tile permission"
    );
    let n = tp.n;
    assert!(
        from % tp.seg == 0 && len % tp.seg == 0 && from + len <= tp.k,
        "rows {from}..{} are not whole {}-row segments of a {}-row weight",
        from + len,
        tp.seg,
        tp.k
    );
    if m == 0 || n == 0 || len == 0 {
        return;
    }
    assert!((m - 1) * lda + len <= a.len(), "A view out of bounds");
    assert!((m - 1) * ldc + n <= c.len(), "C view out of bounds");
    #[cfg(target_arch = "x86_64")]
    {
        let segments = len / tp.seg;
        let first_chunk = (from / tp.seg) * tp.seg_chunks;
        let pairs = tp.panels / 2;
        let row_blocks = m.div_ceil(ROWS);
        let cptr = super::threads::SharedMut::new(c);
        let run = |rb: usize, group: std::ops::Range<usize>| {
            let r0 = rb * ROWS;
            let rows = ROWS.min(m - r0);
            PACKED.with(|packed| {
                // SAFETY: `tile_unit_available()` was asserted; `a` holds the block's rows (asserted
                // above); tasks write disjoint 32×32 tiles of C, rows `r0..r0 + rows < m`.
                unsafe {
                    row_block_product(
                        &a[r0 * lda..],
                        lda,
                        rows,
                        tp,
                        first_chunk,
                        segments,
                        group,
                        cptr.at(r0 * ldc),
                        ldc,
                        accumulate.adds(),
                        epilogue,
                        &mut packed.borrow_mut(),
                    )
                }
            });
        };
        for_each_task(workers, 2 * m * n * len, row_blocks, pairs, 1, run);
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("AMX is x86-64 only");
}

/// One task of a product: splits the block's `rows ≤ 32` rows of `a` (row stride `lda`,
/// `segments` segments from the first column) into `packed` (grown as needed) and multiplies
/// them by the panel pairs `pairs` of `tp` from chunk `first_chunk` on into the block's C rows
/// at `c` (row stride `ldc`), with `epilogue` applied tile by tile.
///
/// # Safety
/// [`available`] returned true; `a` holds `rows` rows of `segments · tp.seg` values at stride
/// `lda`, `c` `rows` rows of `tp.n` values at stride `ldc` that nothing else accesses
/// meanwhile; `first_chunk + segments · tp.seg_chunks ≤ tp.chunks`.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn row_block_product(
    a: &[f32],
    lda: usize,
    rows: usize,
    tp: &TilePanels,
    first_chunk: usize,
    segments: usize,
    pairs: std::ops::Range<usize>,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    epilogue: Epilogue,
    packed: &mut Vec<u16>,
) {
    let chunks = segments * tp.seg_chunks;
    let a_len = chunks * 3 * ROWS * CHUNK;
    if packed.len() < a_len {
        packed.resize(a_len, 0);
    }
    pack_activations(a, lda, rows, tp.seg, tp.seg_chunks, segments, packed);
    configure();
    let a = packed.as_ptr();
    let kernel = |b0, b1, c, ldc_bytes, load| block(a, b0, b1, chunks, c, ldc_bytes, load);
    multiply_rows(
        kernel,
        a,
        tp,
        first_chunk,
        pairs,
        c,
        ldc,
        rows,
        accumulate,
        epilogue,
    );
    release();
}

/// A task's scratch for [`ffn_rows`]: its rows normalised, their hidden activations, and the
/// split copies of both.
#[derive(Default)]
struct FfnScratch {
    normed: Vec<f32>,
    hidden: Vec<f32>,
    packed_in: Vec<u16>,
    packed_hidden: Vec<u16>,
}

thread_local! {
    static FFN: RefCell<FfnScratch> = RefCell::new(FfnScratch::default());
}

/// The transformer FFN with its residual, `x ← x + fc2(GELU(fc1(LN(x))))`, on `m` rows of
/// `x` (`fc1.k()` wide, contiguous), 32 rows a task from the layer norm to the residual:
/// `norm(row, out)` normalises one row, `first`/`second` are fc1's GELU epilogue and fc2's
/// accumulating one ([`Epilogue::BiasFirst`] or none).
///
/// Each step is the one the separate passes take (the same row function, splits, tile
/// products and epilogues), so the result is theirs bit for bit; what goes is the traffic of
/// the whole-layer buffers between them: the normalised rows, and the hidden activations
/// written once and read back, four times the width of `x`, that a task now keeps in its cache.
///
/// # Panics
/// When [`available`] is false, the shapes do not chain (`fc1`: `[c, h]`, `fc2`: `[h, c]`,
/// one segment each), or `x` is shorter than `m` rows.
#[allow(clippy::too_many_arguments)]
pub fn ffn_rows(
    x: &mut [f32],
    m: usize,
    norm: impl Fn(&[f32], &mut [f32]) + Sync,
    fc1: &TilePanels,
    first: Epilogue,
    fc2: &TilePanels,
    second: Epilogue,
    workers: Workers,
) {
    assert!(
        tile_unit_available(),
        "the AMX path needs AMX-BF16 and the OS's tile permission"
    );
    let (c, hd) = (fc1.k, fc1.n);
    assert!(
        fc2.k == hd && fc2.n == c && fc1.seg == c && fc2.seg == hd,
        "an FFN of [{}, {}] (segments of {}) and [{}, {}] (segments of {})",
        fc1.k,
        fc1.n,
        fc1.seg,
        fc2.k,
        fc2.n,
        fc2.seg
    );
    assert!(
        matches!(first, Epilogue::Gelu | Epilogue::BiasGelu(_))
            && matches!(second, Epilogue::None | Epilogue::BiasFirst(_)),
        "an FFN's epilogues are a GELU and an accumulation"
    );
    assert!(x.len() >= m * c, "{m} rows of {c} in {} values", x.len());
    if m == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let xptr = super::threads::SharedMut::new(x);
        let run = |rb: usize| {
            let r0 = rb * ROWS;
            let rows = ROWS.min(m - r0);
            FFN.with(|scratch| {
                let scratch = &mut *scratch.borrow_mut();
                // SAFETY: this task alone reads and writes rows `r0..r0 + rows` of `x`
                // (inside it: asserted above).
                let xr = unsafe { std::slice::from_raw_parts_mut(xptr.at(r0 * c), rows * c) };
                scratch.normed.resize(rows * c, 0.0);
                for (row, out) in xr.chunks(c).zip(scratch.normed.chunks_mut(c)) {
                    norm(row, out);
                }
                scratch.hidden.resize(rows * hd, 0.0);
                // SAFETY: `tile_unit_available()` was asserted; the scratch rows hold `rows` rows of `c`
                // and `hd` values, `xr` `rows` rows of `c`; the panels chain (asserted).
                unsafe {
                    row_block_product(
                        &scratch.normed,
                        c,
                        rows,
                        fc1,
                        0,
                        1,
                        0..fc1.panels / 2,
                        scratch.hidden.as_mut_ptr(),
                        hd,
                        false,
                        first,
                        &mut scratch.packed_in,
                    );
                    row_block_product(
                        &scratch.hidden,
                        hd,
                        rows,
                        fc2,
                        0,
                        1,
                        0..fc2.panels / 2,
                        xr.as_mut_ptr(),
                        c,
                        true,
                        second,
                        &mut scratch.packed_hidden,
                    );
                }
            });
        };
        let blocks = m.div_ceil(ROWS);
        if workers == Workers::Pool && blocks > 1 {
            super::threads::for_each(blocks, run);
        } else {
            (0..blocks).for_each(run);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("AMX is x86-64 only");
}

thread_local! {
    /// Each thread's split copy of the input pixels of one convolution task.
    static MAP: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// A 3×3 convolution for the output pixels `j0..j0 + rows` of a bordered channel-last map
/// `inp` (`[pixels, cin]`, padded width `wp`, its zero border in place, as the head keeps
/// them): `C[j] = Σ_t inp[j + off_t] · W_t` with `off_t = (t / 3)·wp + t % 3`, `tp` packed
/// from the `[9·cin, n]` stack of the taps in segments of `cin`; `c` receives `rows` rows of
/// `tp.n`. Runs on the calling thread (one task of the caller's tiling).
///
/// The input pixels are split into bf16 parts once per task (`[pixel][chunk][part][32]`), and
/// the kernel reads its tiles straight from that map, 32 consecutive pixels a row apart, at
/// each tap's offset: no pixel is split nine times and nothing is copied.
///
/// # Panics
/// When [`available`] is false, `tp` is not such a stack, or a view is out of range.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_rows(
    inp: &[f32],
    cin: usize,
    wp: usize,
    j0: usize,
    rows: usize,
    tp: &TilePanels,
    c: &mut [f32],
) {
    assert!(
        tile_unit_available(),
        "the AMX path needs AMX-BF16 and the OS's tile permission"
    );
    assert!(
        tp.seg == cin && tp.k == 9 * cin,
        "a 3×3 convolution over {cin} channels needs {} rows in segments of {cin}, not {} in {}",
        9 * cin,
        tp.k,
        tp.seg
    );
    let n = tp.n;
    if rows == 0 || n == 0 {
        return;
    }
    assert!(c.len() >= rows * n, "C view out of bounds");
    // The last output pixel reads up to two rows and two columns further.
    let pixels = rows + 2 * wp + 2;
    assert!(
        (j0 + pixels) * cin <= inp.len(),
        "bordered input out of bounds"
    );
    #[cfg(target_arch = "x86_64")]
    MAP.with(|map| {
        let seg_chunks = tp.seg_chunks;
        let stride = seg_chunks * 3 * CHUNK; // u16 per pixel
        let mut map = map.borrow_mut();
        // One block past the last pixel stays zero: the last block's rows past `rows` read it.
        let len = (pixels + ROWS) * stride;
        if map.len() < len {
            map.resize(len, 0);
        }
        map[pixels * stride..len].fill(0);
        // Byte offset of each chunk (tap t, channels q·32..) from a block's first pixel.
        let offsets: Vec<usize> = (0..9)
            .flat_map(|t| (0..seg_chunks).map(move |q| ((t / 3) * wp + t % 3, q)))
            .map(|(off, q)| (off * stride + q * 3 * CHUNK) * 2)
            .collect();
        // SAFETY: `tile_unit_available()` implies AVX-512F/BW, AVX512-BF16 and the tile permission;
        // the map holds `pixels + 32` split pixels (the input range is asserted above), and a
        // block at `r0 < rows` reads pixels below `r0 + 32 + 2·wp + 2 ≤ pixels + 32`; `c`
        // holds `rows` rows of `n`.
        unsafe {
            split_pixels(
                &inp[j0 * cin..(j0 + pixels) * cin],
                cin,
                seg_chunks,
                &mut map,
            );
            configure();
            for r0 in (0..rows).step_by(ROWS) {
                let nr = ROWS.min(rows - r0);
                let a = map.as_ptr().add(r0 * stride);
                let kernel = |b0, b1, c, ldc_bytes, _| {
                    block_strided(
                        a,
                        offsets.as_ptr(),
                        stride * 2,
                        b0,
                        b1,
                        tp.chunks,
                        c,
                        ldc_bytes,
                    )
                };
                let ct = c.as_mut_ptr().add(r0 * n);
                multiply_rows(
                    kernel,
                    a,
                    tp,
                    0,
                    0..tp.panels / 2,
                    ct,
                    n,
                    nr,
                    false,
                    Epilogue::None,
                );
            }
            release();
        }
    });
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("AMX is x86-64 only");
}

/// Splits pixels of `cin` values into `out` as `[pixel][chunk][part][32]` (`seg_chunks`
/// chunks of 32 channels, those past `cin` zero).
///
/// # Safety
/// The CPU has AVX-512F/BW and AVX512-BF16; `out` holds `seg_chunks · 96` values per pixel of
/// `src`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn split_pixels(src: &[f32], cin: usize, seg_chunks: usize, out: &mut [u16]) {
    use std::arch::x86_64::*;
    let pixels = src.len() / cin;
    let stride = seg_chunks * 3 * CHUNK;
    assert!(out.len() >= pixels * stride && cin <= seg_chunks * CHUNK);
    let dst = out.as_mut_ptr();
    for px in 0..pixels {
        for q in 0..seg_chunks {
            let width = CHUNK.min(cin.saturating_sub(q * CHUNK));
            let (x0, x1) = load32(src.as_ptr().add(px * cin + q * CHUNK), width);
            let at = px * stride + q * 3 * CHUNK;
            for (part, v) in split32(x0, x1).into_iter().enumerate() {
                _mm512_storeu_si512(dst.add(at + part * CHUNK) as *mut _, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo_random(count: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..count)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) as f32
            })
            .collect()
    }

    #[test]
    fn three_bf16_parts_hold_every_bit_of_an_f32() {
        let mut values = pseudo_random(10_000, 1);
        values.extend([
            0.0,
            -0.0,
            1.0,
            -1.0,
            3.0e-30,
            -7.5e30,
            f32::EPSILON,
            1.0 + f32::EPSILON,
        ]);
        for (i, v) in values.iter_mut().enumerate() {
            *v *= 10f32.powi((i % 13) as i32 - 6);
        }
        let tp = TilePanels::new(&values, 100, 100, 50);
        let back = tp.unpack();
        for (x, y) in values[..10_000].iter().zip(&back) {
            assert_eq!(x.to_bits(), y.to_bits(), "{x} came back as {y}");
        }
    }

    /// Against an f64 product: no worse than 2⁻²² of Σ|a||b| per element (a sequential f32
    /// loop's bound is about k·2⁻²⁴ of it).
    #[test]
    fn tile_convolution_matches_f64() {
        if !tile_unit_available() {
            eprintln!("skipped: this CPU or OS offers no AMX-BF16 (the AVX-512 path runs instead)");
            return;
        }
        // Channels below, at and across a chunk; outputs below and across a panel pair; output
        // ranges that start inside the map and end on a partial block.
        for (cin, n, h, w, j0, rows) in [
            (96, 32, 9, 11, 0, 9 * 13),
            (40, 36, 5, 30, 32, 60),
            (6, 96, 4, 7, 0, 4 * 9),
            (64, 8, 3, 3, 5, 1),
        ] {
            let wp = w + 2;
            // A bordered map as the head keeps it: zero rows above and below, zero columns.
            let mut inp = pseudo_random((h + 3) * wp * cin, 5);
            for (px, v) in inp.chunks_mut(cin).enumerate() {
                let (y, x) = (px / wp, px % wp);
                if y == 0 || y > h || x == 0 || x > w {
                    v.fill(0.0);
                }
            }
            let taps = pseudo_random(9 * cin * n, 6);
            let tp = TilePanels::new(&taps, 9 * cin, n, cin);
            let mut got = vec![f32::NAN; rows * n];
            conv3x3_rows(&inp, cin, wp, j0, rows, &tp, &mut got);
            for r in 0..rows {
                for j in 0..n {
                    let (mut want, mut size) = (0f64, 0f64);
                    for t in 0..9 {
                        let px = j0 + r + (t / 3) * wp + t % 3;
                        for ci in 0..cin {
                            let p = inp[px * cin + ci] as f64 * taps[(t * cin + ci) * n + j] as f64;
                            want += p;
                            size += p.abs();
                        }
                    }
                    let err = (got[r * n + j] as f64 - want).abs();
                    assert!(
                        err <= size * 2f64.powi(-22) + 1e-30,
                        "conv {cin}→{n} at ({r}, {j}): {err} of {size}"
                    );
                }
            }
        }
    }

    fn check(m: usize, k: usize, n: usize, seg: usize, from: usize, len: usize, accumulate: bool) {
        let a = pseudo_random(m * k, 2);
        let b = pseudo_random(k * n, 3);
        let tp = TilePanels::new(&b, k, n, seg);
        let mut got = pseudo_random(m * n, 4);
        let start = got.clone();
        gemm_rows(
            &a[from..],
            k,
            m,
            &tp,
            from,
            len,
            &mut got,
            n,
            if accumulate {
                Accumulate::Add
            } else {
                Accumulate::Overwrite
            },
            Epilogue::None,
            Workers::Pool,
        );
        for r in 0..m {
            for j in 0..n {
                let (mut want, mut size) = (0f64, 0f64);
                for kk in from..from + len {
                    let p = a[r * k + kk] as f64 * b[kk * n + j] as f64;
                    want += p;
                    size += p.abs();
                }
                if accumulate {
                    want += start[r * n + j] as f64;
                    size += (start[r * n + j] as f64).abs();
                }
                let err = (got[r * n + j] as f64 - want).abs();
                assert!(
                    err <= size * 2f64.powi(-22) + 1e-30,
                    "{m}x{k}x{n} seg {seg} rows {from}+{len} acc {accumulate} at ({r}, {j}): {err} of {size}"
                );
            }
        }
    }

    #[test]
    fn tile_products_match_f64_at_every_edge() {
        if !tile_unit_available() {
            eprintln!("skipped: this CPU or OS offers no AMX-BF16 (the AVX-512 path runs instead)");
            return;
        }
        // Rows and columns not multiples of 32 (and below one tile), inner sizes below, at and
        // across a chunk, two segments used apart and together, overwrite and accumulate,
        // one thread and several.
        for (m, k, n, seg, from, len) in [
            (100, 96, 288, 96, 0, 96),
            (33, 40, 47, 40, 0, 40),
            (5, 7, 3, 7, 0, 7),
            (64, 384, 64, 384, 0, 384),
            (70, 12, 20, 6, 6, 6),
            (70, 12, 20, 6, 0, 12),
            (31, 192, 100, 96, 96, 96),
            (600, 64, 96, 64, 0, 64),
        ] {
            for accumulate in [false, true] {
                check(m, k, n, seg, from, len, accumulate);
            }
        }
    }

    #[test]
    fn fused_ffn_is_the_separate_passes_bit_for_bit() {
        if !tile_unit_available() {
            eprintln!("skipped: this CPU or OS offers no AMX-BF16 (the AVX-512 path runs instead)");
            return;
        }
        // A ragged last block, a block below one tile, widths not multiples of a chunk; with
        // and without biases; on the pool and serially.
        for (m, c, hd, biases) in [
            (100, 96, 384, true),
            (7, 40, 72, false),
            (65, 64, 256, true),
        ] {
            let w1 = pseudo_random(c * hd, 5);
            let w2 = pseudo_random(hd * c, 6);
            let (b1, b2) = (pseudo_random(hd, 7), pseudo_random(c, 8));
            let (fc1, fc2) = (
                TilePanels::new(&w1, c, hd, c),
                TilePanels::new(&w2, hd, c, hd),
            );
            let (first, second) = if biases {
                (Epilogue::BiasGelu(&b1), Epilogue::BiasFirst(&b2))
            } else {
                (Epilogue::Gelu, Epilogue::None)
            };
            let (gamma, beta) = (pseudo_random(c, 9), pseudo_random(c, 10));
            let norm = |row: &[f32], out: &mut [f32]| {
                super::super::kernels::layer_norm_row(row, &gamma, &beta, 1e-5, out)
            };
            let x: Vec<f32> = pseudo_random(m * c, 11).iter().map(|v| v * 3.0).collect();
            // The separate passes: LN of every row, fc1 with its GELU, fc2 into x.
            let mut want = x.clone();
            let mut normed = vec![0.0; m * c];
            for (row, out) in x.chunks(c).zip(normed.chunks_mut(c)) {
                norm(row, out);
            }
            let mut hidden = vec![0.0; m * hd];
            gemm_rows(
                &normed,
                c,
                m,
                &fc1,
                0,
                c,
                &mut hidden,
                hd,
                Accumulate::Overwrite,
                first,
                Workers::Pool,
            );
            let (add, pool) = (Accumulate::Add, Workers::Pool);
            gemm_rows(&hidden, hd, m, &fc2, 0, hd, &mut want, c, add, second, pool);
            for threads in [Workers::Pool, Workers::Caller] {
                let mut got = x.clone();
                ffn_rows(&mut got, m, norm, &fc1, first, &fc2, second, threads);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(g, w)| g.to_bits() == w.to_bits());
                assert!(same, "{m} rows of {c} → {hd}, biases {biases}, {threads:?}");
                assert_ne!(got, x, "the FFN added nothing");
            }
        }
    }
}
