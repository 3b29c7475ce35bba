//! Matrix multiplies for the native CPU path.
//!
//! Every product of the network is `C = A·B (+ C)` on row-major f32 buffers with arbitrary
//! strides. Two libraries are wired in and selectable at run time ([`set_gemm_backend`]) so
//! they can be compared on the network's real shapes (`benches/cpu_kernels.rs`): bluss'
//! `matrixmultiply` (serial; parallelised here by rayon over row or column blocks, or by its
//! own thread tree when built with the `matmul-threading` feature) and sarah-quinones' `gemm`
//! (rayon-parallel). Both pick AVX-512 / AVX2+FMA kernels by run-time detection, so the binary
//! runs on any x86-64.

use std::sync::atomic::{AtomicU8, Ordering};

/// Which library runs the large products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GemmBackend {
    /// `matrixmultiply`, threaded by rayon over row blocks (each block one serial call).
    MatrixMultiply,
    /// `matrixmultiply` with its own thread tree.
    MatrixMultiplyThreaded,
    Gemm,
}

static BACKEND: AtomicU8 = AtomicU8::new(0);

/// Selects the library for every later product (process-wide; for benchmarks).
pub fn set_gemm_backend(backend: GemmBackend) {
    BACKEND.store(backend as u8, Ordering::Relaxed);
}

pub fn gemm_backend() -> GemmBackend {
    match BACKEND.load(Ordering::Relaxed) {
        1 => GemmBackend::MatrixMultiplyThreaded,
        2 => GemmBackend::Gemm,
        _ => GemmBackend::MatrixMultiply,
    }
}

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major with row stride `rs`.
    pub fn rm(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    /// The transpose of a row-major `[cols, rows]` matrix with row stride `rs`.
    pub fn tr(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: 1,
            cs: rs,
        }
    }

    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
            assert!(last < self.data.len(), "matrix view out of bounds");
        }
    }
}

/// `C[m, n] (row stride rsc) = A·B`, or `C += A·B` when `accumulate`.
pub fn gemm(a: Mat, b: Mat, c: &mut [f32], rsc: usize, accumulate: bool) {
    gemm_with(gemm_backend(), a, b, c, rsc, accumulate, true)
}

/// [`gemm`] without any threading inside (for calls from parallel loops).
pub fn gemm_serial(a: Mat, b: Mat, c: &mut [f32], rsc: usize, accumulate: bool) {
    gemm_with(GemmBackend::MatrixMultiply, a, b, c, rsc, accumulate, false)
}

pub fn gemm_with(
    backend: GemmBackend,
    a: Mat,
    b: Mat,
    c: &mut [f32],
    rsc: usize,
    accumulate: bool,
    threads: bool,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "inner dimensions");
    if m == 0 || n == 0 {
        return;
    }
    if m > 0 && n > 0 {
        assert!((m - 1) * rsc + n <= c.len(), "output view out of bounds");
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                c[r * rsc..r * rsc + n].fill(0.0);
            }
        }
        return;
    }
    a.check();
    b.check();
    // Narrow products (n ≤ 64: the head's 3×3 taps with 32 outputs, GRViT's d×d heads) run
    // faster in `gemm`'s kernels than in matrixmultiply's (measured 0.75 ms against 2.3 ms on
    // 2704×96×32); its serial mode is used inside parallel loops.
    let backend = if backend == GemmBackend::MatrixMultiply && n <= 64 && k >= 16 {
        GemmBackend::Gemm
    } else {
        backend
    };
    if backend == GemmBackend::MatrixMultiply && threads && m * n * k >= 1 << 20 {
        a.check();
        b.check();
        use rayon::prelude::*;
        let tasks = (rayon::current_num_threads() * 2).max(1);
        if m >= tasks * 64 {
            // Row blocks (multiples of 32 rows), one serial product each.
            let per = m.div_ceil(tasks).div_ceil(32) * 32;
            let limit = (m - 1) * rsc + n;
            c[..limit]
                .par_chunks_mut(per * rsc)
                .enumerate()
                .for_each(|(i, cc)| {
                    let r0 = i * per;
                    let sub = Mat {
                        data: &a.data[r0 * a.rs..],
                        rows: per.min(m - r0),
                        ..a
                    };
                    gemm_with(
                        GemmBackend::MatrixMultiply,
                        sub,
                        b,
                        cc,
                        rsc,
                        accumulate,
                        false,
                    );
                });
            return;
        }
        if n >= 128 {
            // Few rows, many outputs (the coarse scales): column blocks of B and C.
            let per = n.div_ceil(tasks).div_ceil(32) * 32;
            let blocks = n.div_ceil(per);
            let cptr = SendPtr(c.as_mut_ptr());
            (0..blocks).into_par_iter().for_each(|i| {
                let c0 = i * per;
                let cols = per.min(n - c0);
                // SAFETY: the blocks write disjoint columns of C, all inside `c` (checked
                // above), and the views of A and B were checked too.
                unsafe {
                    matrixmultiply::sgemm(
                        m,
                        k,
                        cols,
                        1.0,
                        a.data.as_ptr(),
                        a.rs as isize,
                        a.cs as isize,
                        b.data.as_ptr().add(c0 * b.cs),
                        b.rs as isize,
                        b.cs as isize,
                        if accumulate { 1.0 } else { 0.0 },
                        cptr.get().add(c0),
                        rsc as isize,
                        1,
                    )
                }
            });
            return;
        }
    }
    match backend {
        // SAFETY: every view was bounds-checked above.
        GemmBackend::MatrixMultiply | GemmBackend::MatrixMultiplyThreaded => unsafe {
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
                c.as_mut_ptr(),
                rsc as isize,
                1,
            )
        },
        GemmBackend::Gemm => unsafe {
            let par = if threads && m * n * k >= 1 << 16 {
                gemm::Parallelism::Rayon(0)
            } else {
                gemm::Parallelism::None
            };
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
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
                par,
            )
        },
    }
}

/// A right-hand operand `[k, n]` pre-packed at load time into column panels `[n/NB][k][NB]`
/// (NB = 64 or 32), for [`packed_gemm`]: the activations are then read in place (broadcast
/// from their rows) and nothing is packed per call.
#[derive(Debug, Clone)]
pub struct PackedB {
    panels: Vec<f32>,
    k: usize,
    n: usize,
    nb: usize,
}

impl PackedB {
    /// `None` when `n` is not a multiple of 32 (the tiny test model's widths).
    pub fn new(w: &[f32], k: usize, n: usize) -> Option<Self> {
        let nb = if n % 64 == 0 {
            64
        } else if n % 32 == 0 {
            32
        } else {
            return None;
        };
        let mut panels = Vec::with_capacity(k * n);
        for p in 0..n / nb {
            for kk in 0..k {
                panels.extend_from_slice(&w[kk * n + p * nb..kk * n + (p + 1) * nb]);
            }
        }
        Some(Self { panels, k, n, nb })
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn micro<const NB: usize, const R: usize>(
    a: &[f32],
    lda: usize,
    bp: &[f32],
    k: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let mut acc = [[0.0f32; NB]; R];
    let rows: [&[f32]; R] = std::array::from_fn(|r| &a[r * lda..r * lda + k]);
    for (kk, b) in bp.chunks_exact(NB).take(k).enumerate() {
        let b: &[f32; NB] = b.try_into().expect("panel row");
        for r in 0..R {
            let av = rows[r][kk];
            for j in 0..NB {
                acc[r][j] += av * b[j];
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let row = &mut c[r * ldc..r * ldc + NB];
        if accumulate {
            for j in 0..NB {
                row[j] += a[j];
            }
        } else {
            row.copy_from_slice(a);
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn packed_block<const NB: usize, const R: usize>(
    a: &[f32],
    lda: usize,
    rows: usize,
    pb: &PackedB,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let k = pb.k;
    for p in 0..pb.n / NB {
        let bp = &pb.panels[p * k * NB..(p + 1) * k * NB];
        let mut r0 = 0;
        while r0 + R <= rows {
            micro::<NB, R>(
                &a[r0 * lda..],
                lda,
                bp,
                k,
                &mut c[r0 * ldc + p * NB..],
                ldc,
                accumulate,
            );
            r0 += R;
        }
        while r0 < rows {
            micro::<NB, 1>(
                &a[r0 * lda..],
                lda,
                bp,
                k,
                &mut c[r0 * ldc + p * NB..],
                ldc,
                accumulate,
            );
            r0 += 1;
        }
    }
}

super::kernels::dispatch! {
    /// `C[rows, n] (+)= A[rows, k] · B` for row-major A (row stride `lda`) and packed B.
    fn packed_rows(a: &[f32], lda: usize, rows: usize, pb: &PackedB, c: &mut [f32], ldc: usize, accumulate: bool) {
        if pb.nb == 64 {
            packed_block::<64, 6>(a, lda, rows, pb, c, ldc, accumulate)
        } else {
            packed_block::<32, 12>(a, lda, rows, pb, c, ldc, accumulate)
        }
    }
}

/// `C (+)= A·B` with pre-packed B, parallel over row blocks.
pub fn packed_gemm(
    a: &[f32],
    lda: usize,
    m: usize,
    pb: &PackedB,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    if m == 0 {
        return;
    }
    assert!((m - 1) * lda + pb.k <= a.len(), "A view out of bounds");
    assert!((m - 1) * ldc + pb.n <= c.len(), "C view out of bounds");
    use rayon::prelude::*;
    const ROWS: usize = 96;
    let limit = (m - 1) * ldc + pb.n;
    c[..limit]
        .par_chunks_mut(ROWS * ldc)
        .enumerate()
        .for_each(|(i, cc)| {
            let r0 = i * ROWS;
            let rows = ROWS.min(m - r0);
            packed_rows(&a[r0 * lda..], lda, rows, pb, cc, ldc, accumulate);
        });
}

/// A linear layer `y = x·Wᵀ + b`, the weight kept as burn stores it: `[in, out]` row-major,
/// which is exactly the right-hand operand. (No pre-packed copy: [`packed_gemm`]'s portable
/// micro-kernel measured 2.5× slower than matrixmultiply on the network's shapes, and a second
/// copy of every weight would cost as much memory as the weights themselves.)
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub d_in: usize,
    pub d_out: usize,
}

impl Linear {
    pub fn new(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize) -> Self {
        Self {
            weight,
            bias,
            d_in,
            d_out,
        }
    }

    /// `y[rows, d_out] = x[rows, d_in]·W (+ b)`; `x` has row stride `rsx`.
    pub fn forward(&self, x: &[f32], rows: usize, rsx: usize, y: &mut [f32]) {
        self.forward_to(x, rows, rsx, y, self.d_out, false);
    }

    /// With an explicit output row stride; `accumulate` adds to `y` (the bias too).
    pub fn forward_to(
        &self,
        x: &[f32],
        rows: usize,
        rsx: usize,
        y: &mut [f32],
        rsy: usize,
        accumulate: bool,
    ) {
        self.forward_cols(x, rows, rsx, y, rsy, accumulate, 0, self.d_in);
    }

    /// Uses only the input features `from..from+len` of the weight (a product with one part
    /// of a concatenated input).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_cols(
        &self,
        x: &[f32],
        rows: usize,
        rsx: usize,
        y: &mut [f32],
        rsy: usize,
        accumulate: bool,
        from: usize,
        len: usize,
    ) {
        let a = Mat::rm(x, rows, len, rsx);
        let b = Mat::rm(
            &self.weight[from * self.d_out..],
            len,
            self.d_out,
            self.d_out,
        );
        gemm(a, b, y, rsy, accumulate);
    }

    /// Adds the bias to every row of `y` (row stride `rsy`).
    pub fn add_bias(&self, y: &mut [f32], rows: usize, rsy: usize) {
        if let Some(bias) = &self.bias {
            super::kernels::add_row_parallel(y, rows, rsy, bias);
        }
    }
}

/// A raw pointer that may cross threads (disjoint writes only).
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only for writes to disjoint parts of one buffer, joined before it is read.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_product_matches_matrixmultiply() {
        for (m, k, n) in [(100, 96, 288), (13, 40, 96), (7, 384, 64), (1, 5, 32)] {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 31) % 17) as f32 * 0.1 - 0.8)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 7) % 23) as f32 * 0.05 - 0.5)
                .collect();
            let mut want = vec![1.0; m * n];
            gemm_with(
                GemmBackend::MatrixMultiplyThreaded,
                Mat::rm(&a, m, k, k),
                Mat::rm(&b, k, n, n),
                &mut want,
                n,
                true,
                false,
            );
            let pb = PackedB::new(&b, k, n).expect("packable");
            let mut got = vec![1.0; m * n];
            packed_gemm(&a, k, m, &pb, &mut got, n, true);
            let diff = want
                .iter()
                .zip(&got)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(diff < 1e-3, "{m}x{k}x{n}: {diff}");
        }
    }
}
