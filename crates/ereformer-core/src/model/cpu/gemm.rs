//! Matrix multiplies for the native CPU path.
//!
//! Every product of the network is `C = A·B (+ C)` on row-major f32 buffers with arbitrary
//! strides. Two libraries are wired in and selectable at run time ([`set_gemm_backend`]) so
//! they can be compared on the network's real shapes (`benches/cpu_kernels.rs`): bluss'
//! `matrixmultiply` (with its `threading` feature: its own 2-level thread tree for large
//! products, single-threaded below ~16 K elements, so calls from inside rayon tasks stay
//! serial) and sarah-quinones' `gemm` (rayon-parallel). Both pick AVX-512 / AVX2+FMA kernels
//! by run-time detection, so the binary runs on any x86-64.

use std::sync::atomic::{AtomicU8, Ordering};

/// Which library runs the large products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GemmBackend {
    MatrixMultiply,
    Gemm,
}

static BACKEND: AtomicU8 = AtomicU8::new(0);

/// Selects the library for every later product (process-wide; for benchmarks).
pub fn set_gemm_backend(backend: GemmBackend) {
    BACKEND.store(backend as u8, Ordering::Relaxed);
}

pub fn gemm_backend() -> GemmBackend {
    match BACKEND.load(Ordering::Relaxed) {
        1 => GemmBackend::Gemm,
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
    match backend {
        // SAFETY: every view was bounds-checked above.
        GemmBackend::MatrixMultiply => unsafe {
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

/// A linear layer `y = x·Wᵀ + b`, the weight kept as burn stores it: `[in, out]` row-major,
/// which is exactly the right-hand operand.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub d_in: usize,
    pub d_out: usize,
}

impl Linear {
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
