//! Matrix multiplies for the native CPU path.
//!
//! Every product of the network is `C = A·B (+ C)` on row-major f32 buffers with strides.
//! The layers' products use [`packed_gemm_rows`]: weights packed once at load time, our own
//! micro-kernels (or the tile unit's, [`super::amx`]). Products of two activations (attention
//! logits, GRViT's `φ(k)ᵀ v`) go through a library, [`gemm_serial`]: bluss' `matrixmultiply`,
//! or for narrow outputs sarah-quinones' `gemm`, whose kernels are faster there (decision
//! 0013). Both libraries pick AVX-512 / AVX2+FMA kernels by run-time detection.

use super::isa::{uses_tile_unit, vector, Vector};
use super::kernels::{Epilogue, Phase};
use super::threads::{self, for_each_task, SharedMut, Workers};
use super::view::{Accumulate, BlockMut, Mat};

/// Which library runs a product of two activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Library {
    MatrixMultiply,
    Gemm,
}

impl Library {
    /// Narrow products (n ≤ 64: the head's 3×3 taps with 32 outputs, GRViT's d×d heads) run
    /// faster in `gemm`'s kernels than in matrixmultiply's (decision 0013).
    fn for_shape(k: usize, n: usize) -> Self {
        if n <= 64 && k >= 16 {
            Self::Gemm
        } else {
            Self::MatrixMultiply
        }
    }
}

/// `C[m, n] (row stride rsc) = A·B` or `+= A·B`, through a library, parallel over row blocks
/// (or column blocks when the rows are few) on the native path's pool: the reference product
/// `ereformer bench` compares the network's rate with.
pub fn gemm(a: Mat, b: Mat, c: &mut [f32], rsc: usize, accumulate: Accumulate) {
    library_product(a, b, c, rsc, accumulate, Workers::Pool)
}

/// [`gemm`] on the calling thread alone (for calls from parallel loops).
pub fn gemm_serial(a: Mat, b: Mat, c: &mut [f32], rsc: usize, accumulate: Accumulate) {
    library_product(a, b, c, rsc, accumulate, Workers::Caller)
}

fn library_product(
    a: Mat,
    b: Mat,
    c: &mut [f32],
    rsc: usize,
    accumulate: Accumulate,
    workers: Workers,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "inner dimensions");
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * rsc + n <= c.len(), "output view out of bounds");
    if k == 0 {
        if accumulate == Accumulate::Overwrite {
            for r in 0..m {
                c[r * rsc..r * rsc + n].fill(0.0);
            }
        }
        return;
    }
    a.check();
    b.check();
    let library = Library::for_shape(k, n);
    // Threaded products are cut into row blocks (or column blocks when the rows are few), one
    // serial product each, on the native path's pool.
    if workers == Workers::Pool && m * n * k >= 1 << 20 {
        let tasks = (threads::current_num_threads() * 2).max(1);
        if m >= tasks * 64 {
            // Row blocks (multiples of 32 rows).
            let per = m.div_ceil(tasks).div_ceil(32) * 32;
            let limit = (m - 1) * rsc + n;
            threads::for_each_chunk_mut(&mut c[..limit], per * rsc, |i, cc| {
                let r0 = i * per;
                let sub = Mat {
                    data: &a.data[r0 * a.rs..],
                    rows: per.min(m - r0),
                    ..a
                };
                library_product(sub, b, cc, rsc, accumulate, Workers::Caller);
            });
            return;
        }
        if n >= 128 {
            // Few rows, many outputs (the coarse scales): column blocks of B and C.
            let per = n.div_ceil(tasks).div_ceil(32) * 32;
            let cptr = SharedMut::new(c);
            threads::for_each(n.div_ceil(per), |i| {
                let c0 = i * per;
                let block = Mat {
                    data: &b.data[c0 * b.cs..],
                    cols: per.min(n - c0),
                    ..b
                };
                // SAFETY: the blocks write disjoint columns of C, all inside `c` (checked
                // above), and the views of A and B were checked too.
                unsafe { serial_product(library, a, block, cptr.at(c0), rsc, accumulate) }
            });
            return;
        }
    }
    // SAFETY: every view was bounds-checked above.
    unsafe { serial_product(library, a, b, c.as_mut_ptr(), rsc, accumulate) }
}

/// `C (+)= A·B` on one thread, through `library`.
///
/// # Safety
/// The views of A and B must be in bounds (`Mat::check`), and `c` must point at `m` rows of
/// `n` writable floats with row stride `rsc`, not read or written by anything else meanwhile.
unsafe fn serial_product(
    library: Library,
    a: Mat,
    b: Mat,
    c: *mut f32,
    rsc: usize,
    accumulate: Accumulate,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let accumulate = accumulate.adds();
    match library {
        // SAFETY (both arms): this function's contract; each library reads the views of A
        // and B and writes the m × n block of C at `c`, nothing else.
        Library::MatrixMultiply => unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.data.as_ptr(),
                a.rs as isize,
                a.cs as isize,
                b.data.as_ptr(),
                b.rs as isize,
                b.cs as isize,
                if accumulate { 1.0 } else { 0.0 },
                c,
                rsc as isize,
                1,
            )
        },
        Library::Gemm => unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c,
                1,
                rsc as isize,
                accumulate,
                a.data.as_ptr(),
                a.cs as isize,
                a.rs as isize,
                b.data.as_ptr(),
                b.cs as isize,
                b.rs as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        },
    }
}

/// Width of a column panel of [`PackedB`]: two AVX2 registers.
const NB: usize = 16;
/// Rows of one micro-tile: 6 × 16 accumulators are 12 of AVX2's 16 registers.
const MR: usize = 6;
/// Rows of A one task multiplies with every panel it owns (kept in L1/L2 across panels).
const MC: usize = 48;

/// A right-hand operand `[k, n]` packed once, at load time, into column panels of 16
/// (`[n/16][k][16]`, the last panel zero-padded), for [`packed_gemm`]: the micro-kernel then
/// reads B contiguously and the activations in place (broadcast from their rows), so a product
/// packs nothing per call (matrixmultiply packs A and B on every call, which on the network's
/// short inner dimensions cost about a third of its kernel time). [`PackedB::for_tiles`]
/// packs for the AMX tile unit instead where the CPU has one ([`super::amx::TilePanels`]).
#[derive(Debug, Clone)]
pub struct PackedB {
    store: Store,
    k: usize,
    n: usize,
}

/// Output columns from which a product runs faster on the tile unit: the activations are
/// split once per product, a cost that the columns share: from 96 columns on the whole step
/// is shorter on the tile unit (decisions 0007, 0009 and 0013 have the per-width figures).
pub const TILES_MIN_COLS: usize = 96;

#[derive(Debug, Clone)]
enum Store {
    /// f32 panels for the vector kernels.
    Panels(Vec<f32>),
    /// bf16 parts for the tile unit.
    Tiles(super::amx::TilePanels),
}

impl PackedB {
    /// Packs a row-major `[k, n]` matrix for the vector kernels (any row range of it can be
    /// multiplied).
    pub fn new(w: &[f32], k: usize, n: usize) -> Self {
        assert!(
            w.len() >= k * n,
            "weight has {} values, not {k}×{n}",
            w.len()
        );
        let count = n.div_ceil(NB);
        let mut panels = vec![0.0; count * k * NB];
        for p in 0..count {
            let cols = NB.min(n - p * NB);
            for kk in 0..k {
                let dst = (p * k + kk) * NB;
                panels[dst..dst + cols]
                    .copy_from_slice(&w[kk * n + p * NB..kk * n + p * NB + cols]);
            }
        }
        Self {
            store: Store::Panels(panels),
            k,
            n,
        }
    }

    /// Packs for the tile unit when [`uses_tile_unit`] and the product is wide enough
    /// to repay splitting its activations into bf16 parts ([`TILES_MIN_COLS`]), else as
    /// [`PackedB::new`]. The products will use its rows in whole segments of `segment` rows
    /// (which divides `k`).
    pub fn for_tiles(w: &[f32], k: usize, n: usize, segment: usize) -> Self {
        if n >= TILES_MIN_COLS {
            Self::on_tile_unit(w, k, n, segment)
        } else {
            Self::new(w, k, n)
        }
    }

    /// Packs for the tile unit when [`uses_tile_unit`] (in segments of `segment` rows,
    /// which must divide `k`), else as [`PackedB::new`].
    fn on_tile_unit(w: &[f32], k: usize, n: usize, segment: usize) -> Self {
        if uses_tile_unit() && segment > 0 && k % segment == 0 {
            Self {
                store: Store::Tiles(super::amx::TilePanels::new(w, k, n, segment)),
                k,
                n,
            }
        } else {
            Self::new(w, k, n)
        }
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// Packs the stacked taps `[k·k·cin, cout]` of a convolution: on the tile unit (in
    /// segments of `cin`, one per tap) whenever [`uses_tile_unit`], whatever the width:
    /// each input pixel is split once for all nine taps ([`super::amx::conv3x3_rows`]), so
    /// even the head's 32 output channels repay it. Else as [`PackedB::new`].
    pub fn for_convolution(w: &[f32], k: usize, n: usize, cin: usize) -> Self {
        Self::on_tile_unit(w, k, n, cin)
    }

    /// The tile unit's packing, when the products run there.
    pub fn tiles(&self) -> Option<&super::amx::TilePanels> {
        match &self.store {
            Store::Tiles(tp) => Some(tp),
            Store::Panels(_) => None,
        }
    }

    /// Whether the products run on the tile unit.
    pub fn on_tiles(&self) -> bool {
        matches!(self.store, Store::Tiles(_))
    }

    /// The values of the original `[k, n]` matrix (for export and tests).
    pub fn unpack(&self) -> Vec<f32> {
        let panels = match &self.store {
            Store::Panels(panels) => panels,
            Store::Tiles(tiles) => return tiles.unpack(),
        };
        let mut w = vec![0.0; self.k * self.n];
        for p in 0..self.n.div_ceil(NB) {
            let cols = NB.min(self.n - p * NB);
            for kk in 0..self.k {
                let src = (p * self.k + kk) * NB;
                w[kk * self.n + p * NB..kk * self.n + p * NB + cols]
                    .copy_from_slice(&panels[src..src + cols]);
            }
        }
        w
    }

    /// The f32 panels (tests of the vector kernels build these with [`PackedB::new`]).
    #[cfg(test)]
    fn panels(&self) -> &[f32] {
        match &self.store {
            Store::Panels(panels) => panels,
            Store::Tiles(_) => panic!("packed for the tile unit"),
        }
    }
}

/// One `R × 16` tile of `C (+)= A·B` over `k` (portable: plain multiply-adds, which compilers
/// vectorise; no `mul_add`, which without FMA hardware is a slow library call).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn micro_portable<const R: usize>(
    a: &[f32],
    lda: usize,
    bp: &[f32],
    k: usize,
    mut c: BlockMut,
    accumulate: bool,
) {
    let cols = c.cols();
    let mut acc = [[0.0f32; NB]; R];
    for (kk, b) in bp.chunks_exact(NB).take(k).enumerate() {
        for r in 0..R {
            let av = a[r * lda + kk];
            for j in 0..NB {
                acc[r][j] += av * b[j];
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let row = c.row(r);
        if accumulate {
            for (y, v) in row.iter_mut().zip(a) {
                *y += v;
            }
        } else {
            row.copy_from_slice(&a[..cols]);
        }
    }
}

/// [`micro_portable`] with AVX2 + FMA on a full 6-row tile: 12 accumulators held in named
/// registers (an array of them is kept on the stack by the compiler, which made the kernel
/// three times slower). A tile of fewer rows repeats its first row and stores only `rows`.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `a` must hold `rows` rows of `k` values at stride `lda`,
/// `bp` `k` panel rows, and `c` `rows` rows of `cols` values at stride `ldc`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_avx2(
    rows: usize,
    a: *const f32,
    lda: usize,
    bp: *const f32,
    k: usize,
    c: *mut f32,
    ldc: usize,
    cols: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let row = |r: usize| if r < rows { a.add(r * lda) } else { a };
    let (a0, a1, a2, a3, a4, a5) = (row(0), row(1), row(2), row(3), row(4), row(5));
    let z = _mm256_setzero_ps();
    let (mut c00, mut c01, mut c10, mut c11, mut c20, mut c21) = (z, z, z, z, z, z);
    let (mut c30, mut c31, mut c40, mut c41, mut c50, mut c51) = (z, z, z, z, z, z);
    for kk in 0..k {
        let b0 = _mm256_loadu_ps(bp.add(kk * NB));
        let b1 = _mm256_loadu_ps(bp.add(kk * NB + 8));
        let v = _mm256_broadcast_ss(&*a0.add(kk));
        c00 = _mm256_fmadd_ps(v, b0, c00);
        c01 = _mm256_fmadd_ps(v, b1, c01);
        let v = _mm256_broadcast_ss(&*a1.add(kk));
        c10 = _mm256_fmadd_ps(v, b0, c10);
        c11 = _mm256_fmadd_ps(v, b1, c11);
        let v = _mm256_broadcast_ss(&*a2.add(kk));
        c20 = _mm256_fmadd_ps(v, b0, c20);
        c21 = _mm256_fmadd_ps(v, b1, c21);
        let v = _mm256_broadcast_ss(&*a3.add(kk));
        c30 = _mm256_fmadd_ps(v, b0, c30);
        c31 = _mm256_fmadd_ps(v, b1, c31);
        let v = _mm256_broadcast_ss(&*a4.add(kk));
        c40 = _mm256_fmadd_ps(v, b0, c40);
        c41 = _mm256_fmadd_ps(v, b1, c41);
        let v = _mm256_broadcast_ss(&*a5.add(kk));
        c50 = _mm256_fmadd_ps(v, b0, c50);
        c51 = _mm256_fmadd_ps(v, b1, c51);
    }
    let acc = [
        (c00, c01),
        (c10, c11),
        (c20, c21),
        (c30, c31),
        (c40, c41),
        (c50, c51),
    ];
    for (r, &(lo, hi)) in acc.iter().enumerate().take(rows) {
        let out = c.add(r * ldc);
        if cols == NB {
            let (mut lo, mut hi) = (lo, hi);
            if accumulate {
                lo = _mm256_add_ps(lo, _mm256_loadu_ps(out));
                hi = _mm256_add_ps(hi, _mm256_loadu_ps(out.add(8)));
            }
            _mm256_storeu_ps(out, lo);
            _mm256_storeu_ps(out.add(8), hi);
        } else {
            let mut tmp = [0.0f32; NB];
            _mm256_storeu_ps(tmp.as_mut_ptr(), lo);
            _mm256_storeu_ps(tmp.as_mut_ptr().add(8), hi);
            for (j, v) in tmp.iter().enumerate().take(cols) {
                if accumulate {
                    *out.add(j) += v;
                } else {
                    *out.add(j) = *v;
                }
            }
        }
    }
}

/// Rows of one AVX-512 micro-tile: 12 rows × 2 panels (32 columns) are 24 of its 32 registers,
/// leaving room for the two panel rows and a broadcast.
const MR512: usize = 12;

/// `rows ≤ 12` rows × `PANELS` (1 or 2) adjacent panels of `C (+)= A·B` over `k` with
/// AVX-512: per step of k, `PANELS` panel-row loads and 12 broadcasts feed `12·PANELS` FMAs.
/// A tile of fewer rows repeats its first row and stores only `rows`; `cols` (≤ 16·PANELS)
/// columns are stored, through masks at the edge.
///
/// # Safety
/// The CPU must have AVX-512F; `a` must hold `rows` rows of `k` values at stride `lda`, `bp`
/// `k` rows of `PANELS` panels `panel_stride` apart, and `c` `rows` rows of `cols` values at
/// stride `ldc`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_avx512<const PANELS: usize>(
    rows: usize,
    a: *const f32,
    lda: usize,
    bp: *const f32,
    panel_stride: usize,
    k: usize,
    c: *mut f32,
    ldc: usize,
    cols: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let row = |r: usize| if r < rows { a.add(r * lda) } else { a };
    let (a0, a1, a2, a3, a4, a5) = (row(0), row(1), row(2), row(3), row(4), row(5));
    let (a6, a7, a8, a9, a10, a11) = (row(6), row(7), row(8), row(9), row(10), row(11));
    let bq = bp.add(if PANELS == 2 { panel_stride } else { 0 });
    let z = _mm512_setzero_ps();
    let (mut c00, mut c10, mut c20, mut c30, mut c40, mut c50) = (z, z, z, z, z, z);
    let (mut c60, mut c70, mut c80, mut c90, mut ca0, mut cb0) = (z, z, z, z, z, z);
    let (mut c01, mut c11, mut c21, mut c31, mut c41, mut c51) = (z, z, z, z, z, z);
    let (mut c61, mut c71, mut c81, mut c91, mut ca1, mut cb1) = (z, z, z, z, z, z);
    macro_rules! step {
        ($ar:ident, $lo:ident, $hi:ident, $kk:ident, $b0:ident, $b1:ident) => {
            let v = _mm512_set1_ps(*$ar.add($kk));
            $lo = _mm512_fmadd_ps(v, $b0, $lo);
            if PANELS == 2 {
                $hi = _mm512_fmadd_ps(v, $b1, $hi);
            }
        };
    }
    if PANELS == 2 && rows == MR512 && k > 0 {
        // The full tile (nearly every tile of the network's products): the same loop in
        // assembly, because LLVM spills row pointers to the stack in this loop (12 rows, two
        // panels and a counter want more general registers than x86-64 has). Here four row
        // pointers walk along k and reach the other eight rows through one stride register
        // (`[p + l]`, `[p + l*2]`).
        std::arch::asm!(
            "2:",
            "vmovups zmm24, zmmword ptr [{bp}]",
            "vmovups zmm25, zmmword ptr [{bp} + {ps}]",
            "vbroadcastss zmm26, dword ptr [{p0}]",
            "vfmadd231ps zmm0, zmm26, zmm24",
            "vfmadd231ps zmm1, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p0} + {l}]",
            "vfmadd231ps zmm2, zmm26, zmm24",
            "vfmadd231ps zmm3, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p0} + {l}*2]",
            "vfmadd231ps zmm4, zmm26, zmm24",
            "vfmadd231ps zmm5, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p3}]",
            "vfmadd231ps zmm6, zmm26, zmm24",
            "vfmadd231ps zmm7, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p3} + {l}]",
            "vfmadd231ps zmm8, zmm26, zmm24",
            "vfmadd231ps zmm9, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p3} + {l}*2]",
            "vfmadd231ps zmm10, zmm26, zmm24",
            "vfmadd231ps zmm11, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p6}]",
            "vfmadd231ps zmm12, zmm26, zmm24",
            "vfmadd231ps zmm13, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p6} + {l}]",
            "vfmadd231ps zmm14, zmm26, zmm24",
            "vfmadd231ps zmm15, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p6} + {l}*2]",
            "vfmadd231ps zmm16, zmm26, zmm24",
            "vfmadd231ps zmm17, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p9}]",
            "vfmadd231ps zmm18, zmm26, zmm24",
            "vfmadd231ps zmm19, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p9} + {l}]",
            "vfmadd231ps zmm20, zmm26, zmm24",
            "vfmadd231ps zmm21, zmm26, zmm25",
            "vbroadcastss zmm26, dword ptr [{p9} + {l}*2]",
            "vfmadd231ps zmm22, zmm26, zmm24",
            "vfmadd231ps zmm23, zmm26, zmm25",
            "add {p0}, 4",
            "add {p3}, 4",
            "add {p6}, 4",
            "add {p9}, 4",
            "add {bp}, 64",
            "dec {n}",
            "jnz 2b",
            bp = inout(reg) bp => _,
            ps = in(reg) panel_stride * 4,
            l = in(reg) lda * 4,
            p0 = inout(reg) a0 => _,
            p3 = inout(reg) a3 => _,
            p6 = inout(reg) a6 => _,
            p9 = inout(reg) a9 => _,
            n = inout(reg) k => _,
            out("zmm24") _,
            out("zmm25") _,
            out("zmm26") _,
            inout("zmm0") c00,
            inout("zmm1") c01,
            inout("zmm2") c10,
            inout("zmm3") c11,
            inout("zmm4") c20,
            inout("zmm5") c21,
            inout("zmm6") c30,
            inout("zmm7") c31,
            inout("zmm8") c40,
            inout("zmm9") c41,
            inout("zmm10") c50,
            inout("zmm11") c51,
            inout("zmm12") c60,
            inout("zmm13") c61,
            inout("zmm14") c70,
            inout("zmm15") c71,
            inout("zmm16") c80,
            inout("zmm17") c81,
            inout("zmm18") c90,
            inout("zmm19") c91,
            inout("zmm20") ca0,
            inout("zmm21") ca1,
            inout("zmm22") cb0,
            inout("zmm23") cb1,
            options(nostack, readonly),
        );
    } else {
        for kk in 0..k {
            let b0 = _mm512_loadu_ps(bp.add(kk * NB));
            let b1 = if PANELS == 2 {
                _mm512_loadu_ps(bq.add(kk * NB))
            } else {
                z
            };
            step!(a0, c00, c01, kk, b0, b1);
            step!(a1, c10, c11, kk, b0, b1);
            step!(a2, c20, c21, kk, b0, b1);
            step!(a3, c30, c31, kk, b0, b1);
            step!(a4, c40, c41, kk, b0, b1);
            step!(a5, c50, c51, kk, b0, b1);
            step!(a6, c60, c61, kk, b0, b1);
            step!(a7, c70, c71, kk, b0, b1);
            step!(a8, c80, c81, kk, b0, b1);
            step!(a9, c90, c91, kk, b0, b1);
            step!(a10, ca0, ca1, kk, b0, b1);
            step!(a11, cb0, cb1, kk, b0, b1);
        }
    }
    let acc = [
        (c00, c01),
        (c10, c11),
        (c20, c21),
        (c30, c31),
        (c40, c41),
        (c50, c51),
        (c60, c61),
        (c70, c71),
        (c80, c81),
        (c90, c91),
        (ca0, ca1),
        (cb0, cb1),
    ];
    let mask = |n: usize| -> __mmask16 { ((1u32 << n.min(NB)) - 1) as __mmask16 };
    let (m0, m1) = (mask(cols), mask(cols.saturating_sub(NB)));
    for (r, &(lo, hi)) in acc.iter().enumerate().take(rows) {
        let out = c.add(r * ldc);
        for (half, v, m) in [(0, lo, m0), (1, hi, m1)].into_iter().take(PANELS) {
            let p = out.add(half * NB);
            let v = if accumulate {
                _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, p))
            } else {
                v
            };
            _mm512_mask_storeu_ps(p, m, v);
        }
    }
}

/// Rows of one micro-tile at `level`.
fn tile_rows(level: Vector) -> usize {
    if level == Vector::Avx512 {
        MR512
    } else {
        MR
    }
}

/// One tile of `c.rows() ≤ tile_rows(level)` rows × `panels` (1 or 2) adjacent panels, the
/// block `c` (`c.cols()` of the panels' columns) stored: dispatches on the level and the row
/// count. `bp` starts at the first panel's row of the product's first k; the second panel
/// starts `panel_stride` later.
#[allow(clippy::too_many_arguments)]
fn tile(
    level: Vector,
    a: &[f32],
    lda: usize,
    bp: &[f32],
    panel_stride: usize,
    panels: usize,
    k: usize,
    mut c: BlockMut,
    accumulate: bool,
) {
    let (rows, cols, ldc) = (c.rows(), c.cols(), c.ld());
    assert!(rows >= 1 && rows <= tile_rows(level) && (1..=2).contains(&panels));
    assert!(cols > (panels - 1) * NB && cols <= panels * NB);
    assert!(a.len() > (rows - 1) * lda + k - 1);
    assert!(bp.len() >= (panels - 1) * panel_stride + k * NB);
    #[cfg(target_arch = "x86_64")]
    if level == Vector::Avx512 {
        let (a, bp, c) = (a.as_ptr(), bp.as_ptr(), c.as_mut_ptr());
        // SAFETY: the level is `vector()`'s or below, so the CPU has AVX-512; the slices hold the rows and panel rows the kernel
        // reads (asserted above), and it writes exactly the block `c` owns.
        unsafe {
            if panels == 2 {
                micro_avx512::<2>(rows, a, lda, bp, panel_stride, k, c, ldc, cols, accumulate)
            } else {
                micro_avx512::<1>(rows, a, lda, bp, panel_stride, k, c, ldc, cols, accumulate)
            }
        }
        return;
    }
    if panels == 2 {
        // Two 16-column tiles (AVX2 has registers for one).
        let (left, right) = c.split_cols(NB);
        tile(level, a, lda, bp, 0, 1, k, left, accumulate);
        return tile(
            level,
            a,
            lda,
            &bp[panel_stride..],
            0,
            1,
            k,
            right,
            accumulate,
        );
    }
    #[cfg(target_arch = "x86_64")]
    if level == Vector::Avx2 {
        // SAFETY: the level is `vector()`'s or below, so the CPU has AVX2 and FMA; `a` and `bp` as asserted above; the kernel
        // writes exactly the block `c` owns.
        unsafe {
            micro_avx2(
                rows,
                a.as_ptr(),
                lda,
                bp.as_ptr(),
                k,
                c.as_mut_ptr(),
                ldc,
                cols,
                accumulate,
            )
        };
        return;
    }
    macro_rules! go {
        ($r:literal) => {
            micro_portable::<$r>(a, lda, bp, k, c, accumulate)
        };
    }
    match rows {
        6 => go!(6),
        5 => go!(5),
        4 => go!(4),
        3 => go!(3),
        2 => go!(2),
        _ => go!(1),
    }
}

/// `C[m, n] (+)= A[m, from..from+len] · B[from..from+len, :]` for row-major A (row stride
/// `lda`, `a` starting at column `from`) and C (row stride `ldc`), B pre-packed; `len` rows of
/// B starting at row `from` (a product with one part of a concatenated input), with
/// `epilogue` applied block by block. Parallel over tiles of 48 rows × a group of panels, as
/// many tasks as keep both cores busy.
#[allow(clippy::too_many_arguments)]
pub fn packed_gemm_rows(
    a: &[f32],
    lda: usize,
    m: usize,
    pb: &PackedB,
    from: usize,
    len: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: Accumulate,
    epilogue: Epilogue,
    workers: Workers,
) {
    let (k, n) = (len, pb.n);
    if m == 0 || n == 0 {
        return;
    }
    epilogue.check(n);
    assert!(
        accumulate.adds() || !matches!(epilogue, Epilogue::BiasFirst(_)),
        "a bias added before a product that overwrites C"
    );
    assert!(
        from + len <= pb.k,
        "rows {from}..{} of a {}-row weight",
        from + len,
        pb.k
    );
    assert!(
        k == 0 || (m - 1) * lda + k <= a.len(),
        "A view out of bounds"
    );
    assert!((m - 1) * ldc + n <= c.len(), "C view out of bounds");
    if k == 0 {
        if accumulate == Accumulate::Overwrite {
            for r in 0..m {
                c[r * ldc..r * ldc + n].fill(0.0);
            }
        }
        let mut block = BlockMut::new(c, m, n, ldc);
        epilogue.apply(Phase::BeforeProduct, block.reborrow(), 0);
        epilogue.apply(Phase::AfterProduct, block, 0);
        return;
    }
    let panels_f32 = match &pb.store {
        Store::Tiles(tiles) => {
            return super::amx::gemm_rows(
                a, lda, m, tiles, from, len, c, ldc, accumulate, epilogue, workers,
            )
        }
        Store::Panels(panels) => panels,
    };
    let level = vector();
    // AVX-512 tiles span two panels; a task's panel group then holds whole pairs.
    let pair = if level == Vector::Avx512 { 2 } else { 1 };
    let mr = tile_rows(level);
    let panels = n.div_ceil(NB);
    let row_blocks = m.div_ceil(MC);
    let panel_stride = pb.k * NB;
    let cptr = SharedMut::new(c);
    let run = |rb: usize, group: std::ops::Range<usize>| {
        let r0 = rb * MC;
        let rows = MC.min(m - r0);
        let (mut p, end) = (group.start, group.end);
        while p < end {
            let span = pair.min(end - p);
            let cols = (span * NB).min(n - p * NB);
            let start = (p * pb.k + from) * NB;
            let bp = &panels_f32[start..start + (span - 1) * panel_stride + k * NB];
            // SAFETY: rows `r0..r0 + rows` × columns `p·NB..p·NB + cols` lie inside `c` (its
            // view was checked above), and no other task has this row block and these panels.
            let mut block =
                unsafe { BlockMut::from_raw(cptr.at(r0 * ldc + p * NB), rows, cols, ldc) };
            // The epilogue on the whole row block × panel span at once (48 × 32 floats, in L1).
            epilogue.apply(Phase::BeforeProduct, block.reborrow(), p * NB);
            let mut r = 0;
            while r < rows {
                let tr = mr.min(rows - r);
                let at = (r0 + r) * lda;
                let part = block.reborrow().sub_rows(r, tr);
                tile(
                    level,
                    &a[at..],
                    lda,
                    bp,
                    panel_stride,
                    span,
                    k,
                    part,
                    accumulate.adds(),
                );
                r += tr;
            }
            epilogue.apply(Phase::AfterProduct, block, p * NB);
            p += span;
        }
    };
    for_each_task(workers, 2 * m * n * k, row_blocks, panels, pair, run);
}

/// `C (+)= A·B` with pre-packed B (all of its rows), parallel.
pub fn packed_gemm(
    a: &[f32],
    lda: usize,
    m: usize,
    pb: &PackedB,
    c: &mut [f32],
    ldc: usize,
    accumulate: Accumulate,
) {
    let whole = (0, pb.k);
    packed_gemm_rows(
        a,
        lda,
        m,
        pb,
        whole.0,
        whole.1,
        c,
        ldc,
        accumulate,
        Epilogue::None,
        Workers::Pool,
    )
}

/// A linear layer `y = x·Wᵀ + b`, the weight held only pre-packed ([`PackedB`] of burn's
/// `[in, out]` layout, which is the right-hand operand), so the native path keeps one copy.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: PackedB,
    pub bias: Option<Vec<f32>>,
    pub d_in: usize,
    pub d_out: usize,
}

impl Linear {
    /// `weight`: row-major `[d_in, d_out]`.
    pub fn new(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize) -> Self {
        Self::with_segments(weight, bias, d_in, d_out, d_in)
    }

    /// A layer whose input features are used in segments of `segment` (which divides
    /// `d_in`) by [`Linear::forward_cols`]: the GRViT gate takes `[x ; s]` as two products.
    pub fn with_segments(
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        d_in: usize,
        d_out: usize,
        segment: usize,
    ) -> Self {
        Self {
            weight: PackedB::for_tiles(&weight, d_in, d_out, segment),
            bias,
            d_in,
            d_out,
        }
    }

    /// `y[rows, d_out] = x[rows, d_in]·W + b`; `x` has row stride `rsx`.
    pub fn forward(&self, x: &[f32], rows: usize, rsx: usize, y: &mut [f32]) {
        self.forward_to(x, rows, rsx, y, self.d_out, Accumulate::Overwrite);
    }

    /// With an explicit output row stride; [`Accumulate::Add`] adds the layer's output to `y`
    /// (the bias first, then the product).
    pub fn forward_to(
        &self,
        x: &[f32],
        rows: usize,
        rsx: usize,
        y: &mut [f32],
        rsy: usize,
        accumulate: Accumulate,
    ) {
        let epilogue = match accumulate {
            Accumulate::Add => self.accumulating_epilogue(),
            Accumulate::Overwrite => self.bias_epilogue(),
        };
        self.forward_cols(x, rows, rsx, y, rsy, accumulate, 0, self.d_in, epilogue);
    }

    /// `y = GELU(x·W + b)` (row stride `d_out`): the FFN's first layer.
    pub fn forward_gelu(&self, x: &[f32], rows: usize, rsx: usize, y: &mut [f32]) {
        let epilogue = self.gelu_epilogue();
        let whole = Accumulate::Overwrite;
        self.forward_cols(x, rows, rsx, y, self.d_out, whole, 0, self.d_in, epilogue);
    }

    /// Uses only the input features `from..from+len` of the weight (a product with one part
    /// of a concatenated input) and applies `epilogue` (the bias is the caller's choice:
    /// [`Linear::bias_epilogue`] on the last part).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_cols(
        &self,
        x: &[f32],
        rows: usize,
        rsx: usize,
        y: &mut [f32],
        rsy: usize,
        accumulate: Accumulate,
        from: usize,
        len: usize,
        epilogue: Epilogue,
    ) {
        packed_gemm_rows(
            x,
            rsx,
            rows,
            &self.weight,
            from,
            len,
            y,
            rsy,
            accumulate,
            epilogue,
            Workers::Pool,
        );
    }

    /// The bias as an epilogue (`Epilogue::None` without one).
    pub fn bias_epilogue(&self) -> Epilogue<'_> {
        self.bias.as_deref().map_or(Epilogue::None, Epilogue::Bias)
    }

    /// The layer's bias followed by the GELU ([`Linear::forward_gelu`]).
    pub fn gelu_epilogue(&self) -> Epilogue<'_> {
        self.bias
            .as_deref()
            .map_or(Epilogue::Gelu, Epilogue::BiasGelu)
    }

    /// The layer's bias added to C before the product accumulates onto it
    /// ([`Linear::forward_to`] with `accumulate`).
    pub fn accumulating_epilogue(&self) -> Epilogue<'_> {
        self.bias
            .as_deref()
            .map_or(Epilogue::None, Epilogue::BiasFirst)
    }

    /// The layer's output for an input of zeros: its bias, or zeros without one.
    pub fn bias_or_zero(&self) -> Vec<f32> {
        self.bias.clone().unwrap_or_else(|| vec![0.0; self.d_out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn packed_product_matches_matrixmultiply() {
        // Edges: rows not a multiple of 6 or 48, columns not of 16, one row, long k, few rows
        // and many columns (the panel split), a row sub-range of B.
        let shapes: &[(usize, usize, usize)] = if cfg!(miri) {
            // The same edges at sizes an interpreter gets through.
            &[(53, 7, 21), (13, 4, 96), (1, 5, 32), (2, 1, 1), (50, 2, 40)]
        } else {
            &[
                (100, 96, 288),
                (13, 40, 96),
                (7, 384, 64),
                (1, 5, 32),
                (53, 7, 21),
                (5, 3072, 40),
                (84, 96, 3072),
                (2, 1, 1),
            ]
        };
        for &(m, k, n) in shapes {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 31) % 17) as f32 * 0.1 - 0.8)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 7) % 23) as f32 * 0.05 - 0.5)
                .collect();
            let pb = PackedB::new(&b, k, n);
            assert_eq!(pb.unpack(), b);
            for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
                let mut want = vec![1.0; m * n];
                let (a_view, b_view) = (Mat::rm(&a, m, k, k), Mat::rm(&b, k, n, n));
                gemm_serial(a_view, b_view, &mut want, n, accumulate);
                let mut got = vec![1.0; m * n];
                packed_gemm(&a, k, m, &pb, &mut got, n, accumulate);
                let diff = max_diff(&want, &got);
                assert!(diff < 1e-3, "{m}x{k}x{n} {accumulate:?}: {diff}");
            }
            // Rows from..from+len of B against the columns from..from+len of A.
            if k >= 4 {
                let (from, len) = (1, k / 2);
                let mut want = vec![0.0; m * n];
                let a_view = Mat::rm(&a[from..], m, len, k);
                let b_view = Mat::rm(&b[from * n..], len, n, n);
                gemm_serial(a_view, b_view, &mut want, n, Accumulate::Overwrite);
                let mut got = vec![0.0; m * n];
                packed_gemm_rows(
                    &a[from..],
                    k,
                    m,
                    &pb,
                    from,
                    len,
                    &mut got,
                    n,
                    Accumulate::Overwrite,
                    Epilogue::None,
                    Workers::Pool,
                );
                let diff = max_diff(&want, &got);
                assert!(diff < 1e-3, "{m}x{k}x{n} rows {from}+{len}: {diff}");
            }
        }
    }

    #[test]
    fn linear_layers_pick_the_tile_unit_where_it_pays_and_agree_with_f32() {
        // Wide layers go to the tile unit at level `amx` (narrow ones and other levels keep
        // f32 panels); either way a product in two segments (the GRViT gate's [x ; s])
        // equals matrixmultiply's.
        let (m, d, n) = (70, 64, 160);
        let a: Vec<f32> = (0..m * 2 * d)
            .map(|i| ((i * 13) % 29) as f32 * 0.07 - 1.0)
            .collect();
        let w: Vec<f32> = (0..2 * d * n)
            .map(|i| ((i * 5) % 31) as f32 * 0.03 - 0.45)
            .collect();
        let gate = Linear::with_segments(w.clone(), None, 2 * d, n, d);
        assert_eq!(gate.weight.on_tiles(), uses_tile_unit());
        // The 96-wide layers of the first stage are the narrowest on the tile unit.
        let at = |cols: usize| {
            Linear::new(w[..2 * d * cols].to_vec(), None, 2 * d, cols)
                .weight
                .on_tiles()
        };
        assert_eq!(at(TILES_MIN_COLS), uses_tile_unit());
        assert!(!at(TILES_MIN_COLS - 32));
        assert_eq!(gate.weight.unpack(), w);
        let mut want = vec![0.0; m * n];
        let (a_view, w_view) = (Mat::rm(&a, m, 2 * d, 2 * d), Mat::rm(&w, 2 * d, n, n));
        gemm_serial(a_view, w_view, &mut want, n, Accumulate::Overwrite);
        let mut got = vec![0.0; m * n];
        let (first, then) = (Accumulate::Overwrite, Accumulate::Add);
        gate.forward_cols(&a, m, 2 * d, &mut got, n, first, 0, d, Epilogue::None);
        gate.forward_cols(&a[d..], m, 2 * d, &mut got, n, then, d, d, Epilogue::None);
        let diff = max_diff(&want, &got);
        assert!(diff < 1e-4, "two segments against one product: {diff}");
    }

    #[test]
    fn epilogues_equal_the_separate_passes_bit_for_bit() {
        // The bias, the bias before an accumulating product and the GELU, applied block by
        // block inside the product, give exactly what a pass after (or before) it gives: on
        // f32 panels (n = 96) and, at level `amx`, on the tile unit (n = 160); with a row
        // stride wider than the output and ragged row blocks.
        use super::super::kernels::bias_gelu_rows;
        // Two row blocks (the second ragged) either way; a short k under Miri.
        let (m, k) = (70, if cfg!(miri) { 4 } else { 64 });
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 13) % 29) as f32 * 0.07 - 1.0)
            .collect();
        for n in [96, 160] {
            let w: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5) % 31) as f32 * 0.03 - 0.45)
                .collect();
            let b: Vec<f32> = (0..n).map(|j| (j % 7) as f32 * 0.11 - 0.3).collect();
            let layer = Linear::new(w.clone(), Some(b.clone()), k, n);
            let plain = Linear::new(w, None, k, n);
            let rs = n + 24;
            let start: Vec<f32> = (0..m * rs).map(|i| (i % 17) as f32 * 0.05 - 0.4).collect();
            let product = |y: &mut [f32], accumulate: Accumulate| {
                layer.forward_cols(&a, m, k, y, rs, accumulate, 0, k, Epilogue::None)
            };
            let rows = |y: &mut [f32], f: &dyn Fn(&mut [f32])| {
                y.chunks_mut(rs).for_each(|row| f(&mut row[..n]))
            };
            let add_bias = |row: &mut [f32]| row.iter_mut().zip(&b).for_each(|(v, &bb)| *v += bb);
            // C = A·W + b.
            let mut want = start.clone();
            product(&mut want, Accumulate::Overwrite);
            rows(&mut want, &add_bias);
            let mut got = start.clone();
            layer.forward_to(&a, m, k, &mut got, rs, Accumulate::Overwrite);
            assert_eq!(want, got, "bias after, n = {n}");
            // C = (C + b) + A·W.
            let mut want = start.clone();
            rows(&mut want, &add_bias);
            product(&mut want, Accumulate::Add);
            let mut got = start.clone();
            layer.forward_to(&a, m, k, &mut got, rs, Accumulate::Add);
            assert_eq!(want, got, "bias before an accumulating product, n = {n}");
            // C = GELU(A·W + b), and GELU(A·W) without a bias.
            let mut want = vec![0.0; m * n];
            let whole = Accumulate::Overwrite;
            layer.forward_cols(&a, m, k, &mut want, n, whole, 0, k, Epilogue::None);
            bias_gelu_rows(BlockMut::new(&mut want, m, n, n), Some(&b));
            let mut got = vec![0.0; m * n];
            layer.forward_gelu(&a, m, k, &mut got);
            assert_eq!(want, got, "bias and GELU, n = {n}");
            let mut want = vec![0.0; m * n];
            plain.forward_cols(&a, m, k, &mut want, n, whole, 0, k, Epilogue::None);
            bias_gelu_rows(BlockMut::new(&mut want, m, n, n), Some(&vec![0.0; n]));
            let mut got = vec![0.0; m * n];
            plain.forward_gelu(&a, m, k, &mut got);
            assert_eq!(want, got, "GELU without a bias, n = {n}");
        }
    }

    #[test]
    fn every_level_computes_the_same_tiles() {
        // All rows counts of both tile heights, one and two panels, full and ragged columns,
        // overwrite and accumulate, at every level this CPU has, against the portable tile.
        let (k, n) = (37, 32);
        let rows_max = MR512;
        let a: Vec<f32> = (0..rows_max * k)
            .map(|i| (i % 11) as f32 * 0.3 - 1.0)
            .collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
        let pb = PackedB::new(&b, k, n);
        let stride = k * NB;
        let levels: Vec<Vector> = [Vector::Avx2, Vector::Avx512]
            .into_iter()
            .filter(|&l| l <= vector())
            .collect();
        for level in levels {
            for rows in 1..=tile_rows(level) {
                for (panels, cols) in [(1, 16), (1, 9), (2, 32), (2, 17), (2, 30)] {
                    for accumulate in [false, true] {
                        let mut want = vec![0.5; rows * n];
                        let mut got = vec![0.5; rows * n];
                        for r0 in (0..rows).step_by(MR) {
                            let tr = MR.min(rows - r0);
                            let block = BlockMut::new(&mut want[r0 * n..], tr, cols, n);
                            let a = &a[r0 * k..];
                            tile(
                                Vector::Portable,
                                a,
                                k,
                                pb.panels(),
                                stride,
                                panels,
                                k,
                                block,
                                accumulate,
                            );
                        }
                        let block = BlockMut::new(&mut got, rows, cols, n);
                        tile(
                            level,
                            &a,
                            k,
                            pb.panels(),
                            stride,
                            panels,
                            k,
                            block,
                            accumulate,
                        );
                        let diff = max_diff(&want, &got);
                        assert!(
                            diff < 1e-4,
                            "{level:?} rows {rows} panels {panels} cols {cols} accumulate {accumulate}: {diff}"
                        );
                        // Columns past `cols` are untouched.
                        for r in 0..rows {
                            assert!(got[r * n + cols..r * n + n].iter().all(|&v| v == 0.5));
                        }
                    }
                }
            }
        }
    }
}
