//! Element-wise and row kernels of the native CPU path: layer norm, exact (erf) GELU, softmax,
//! φ = ELU + 1, sigmoid, and their parallel drivers.
//!
//! Two kinds of bodies: loops written so that LLVM vectorises them, compiled for each level
//! (baseline x86-64, AVX2+FMA, AVX-512) by [`dispatch`]; and hand-written AVX-512 intrinsics
//! for the layer norm and the GELU, where the compiler's loops did not keep the fused
//! multiply-adds (the other levels run the loops). Either way the version is selected by
//! matching on [`super::isa::vector`], so binaries still run on CPUs without AVX-512.
//! Products' epilogues ([`Epilogue`]) live here too: they are element-wise passes over one
//! task's block of a product's output.

use super::isa::{vector, Vector};
use super::threads;
use super::view::BlockMut;

/// Compiles `$body` for AVX-512 and AVX2+FMA besides the baseline and dispatches at run time.
macro_rules! dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn inner($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
                unsafe fn v4($($arg: $ty),*) { inner($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) { inner($($arg),*) }
                match $crate::model::cpu::isa::vector() {
                    // SAFETY: `vector()` never reports a level the CPU lacks.
                    $crate::model::cpu::isa::Vector::Avx512 => return unsafe { v4($($arg),*) },
                    // SAFETY: as above.
                    $crate::model::cpu::isa::Vector::Avx2 => return unsafe { v3($($arg),*) },
                    $crate::model::cpu::isa::Vector::Portable => {}
                }
            }
            inner($($arg),*)
        }
    };
}
pub(crate) use dispatch;

/// Rows per parallel task for element-wise passes (keeps tasks ≥ ~32 K elements).
fn rows_per_task(cols: usize) -> usize {
    (32768 / cols.max(1)).max(1)
}

/// `e^x` in f32 (Cephes' `expf`: range reduction by ln 2 and a degree-6 polynomial; ≤ 2 ulp),
/// branch-free so that loops over it vectorise. NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let y = p * r * r + r + 1.0;
    // 2ⁿ from n's bits: adding 1.5·2²³ puts the integer n (|n| ≤ 127 here) in the low mantissa
    // bits. `n as i32` would do the same but saturates, which LLVM does not vectorise.
    let n_bits = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    y * scale
}

/// [`exp`] on sixteen lanes, operation for operation (and so bit for bit) the scalar version,
/// for the AVX-512 kernels that keep their values in registers.
///
/// # Safety
/// The CPU must have AVX-512 F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub unsafe fn exp_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let s = _mm512_set1_ps;
    // `clamp` keeps a NaN: `max`/`min` return their second operand when either is NaN.
    let x = _mm512_min_ps(s(88.0), _mm512_max_ps(s(-87.0), x));
    let n = _mm512_add_ps(_mm512_mul_ps(x, s(std::f32::consts::LOG2_E)), s(0.5));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(n);
    let r = _mm512_add_ps(
        _mm512_sub_ps(x, _mm512_mul_ps(n, s(0.693_359_4))),
        _mm512_mul_ps(n, s(2.121_944_4e-4)),
    );
    let mut p = s(1.987_569_1e-4);
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        5.000_000_1e-1,
    ] {
        p = _mm512_add_ps(_mm512_mul_ps(p, r), s(c));
    }
    let y = _mm512_add_ps(
        _mm512_add_ps(_mm512_mul_ps(_mm512_mul_ps(p, r), r), r),
        s(1.0),
    );
    let n_bits = _mm512_sub_epi32(
        _mm512_castps_si512(_mm512_add_ps(n, s(12_582_912.0))),
        _mm512_set1_epi32(0x4B40_0000),
    );
    let scale = _mm512_slli_epi32::<23>(_mm512_add_epi32(n_bits, _mm512_set1_epi32(127)));
    _mm512_mul_ps(y, _mm512_castsi512_ps(scale))
}

/// `Σ f(x)` over eight partial sums: a sequential f32 sum does not vectorise (LLVM keeps the
/// order of a strict floating-point reduction), eight independent lanes do.
#[inline(always)]
pub fn sum_lanes(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            acc[l] += f(c[l]);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// The largest value, over eight lanes (as [`sum_lanes`]).
#[inline(always)]
pub fn max_lanes(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            acc[l] = acc[l].max(c[l]);
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    acc.iter().fold(tail, |m, &v| m.max(v))
}

/// Softmax of one row in place; inlined into the attention kernels so that it is compiled
/// for their target features.
#[inline(always)]
pub fn softmax_in_place(x: &mut [f32]) {
    let max = max_lanes(x);
    for v in x.iter_mut() {
        *v = exp(*v - max);
    }
    let inv = 1.0 / sum_lanes(x, |v| v);
    for v in x.iter_mut() {
        *v *= inv;
    }
}

/// `erf(x)` in f32 (the rational approximation Eigen and XLA use; ~1 ulp on [−4, 4], ±1 beyond).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_6e-3;
    p = p * x2 + -1.609_603_3e-2;
    p *= x;
    let mut q = -1.456_607_2e-5f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_4e-3;
    q = q * x2 + -1.426_474e-2;
    // At the clamp erf is ±1 to f32 precision, and the quotient is an ulp or two inside; the
    // GELU of a large negative input is then exactly 0 rather than about −6e-8·|x|.
    if x2 >= 16.0 {
        1.0f32.copysign(x)
    } else {
        (p / q).clamp(-1.0, 1.0)
    }
}

#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// φ(x) = ELU(x) + 1.
#[inline(always)]
pub fn phi(x: f32) -> f32 {
    if x > 0.0 {
        x + 1.0
    } else {
        exp(x)
    }
}

/// A layer norm's parameters.
#[derive(Debug, Clone)]
pub struct LnParams {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub eps: f32,
}

/// Layer norm of one row into `out` (biased variance, two passes).
pub fn layer_norm_row(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    match vector() {
        // SAFETY: `vector()` reported AVX-512; the kernel checks its bounds.
        #[cfg(target_arch = "x86_64")]
        Vector::Avx512 => unsafe { layer_norm_row_avx512(x, gamma, beta, eps, out) },
        _ => layer_norm_row_loops(x, gamma, beta, eps, out),
    }
}

/// [`layer_norm_row`] with AVX-512 intrinsics: each pass over the row sums into two 16-lane
/// accumulators, so that a row of 96 is three dependent adds a pass instead of the plain
/// loop's twelve (its eight-lane sum is one chain of adds, latency-bound on rows this short).
/// The normalisation itself is the plain loop's arithmetic.
///
/// # Safety
/// The CPU must have AVX-512 F/VL/DQ, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
unsafe fn layer_norm_row_avx512(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let c = x.len();
    assert!(gamma.len() >= c && beta.len() >= c && out.len() >= c);
    let lanes = |j: usize| (((1u32 << (c - j).min(16)) - 1) as __mmask16, j);
    let load = |j: usize| {
        let (mask, j) = lanes(j);
        _mm512_maskz_loadu_ps(mask, x.as_ptr().add(j))
    };
    // Σ f(x) over 16-lane blocks, alternating two accumulators; masked lanes add 0.
    let sum = |f: &dyn Fn(__m512, __mmask16) -> __m512| {
        let (mut a, mut b) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        let mut j = 0;
        while j < c {
            a = _mm512_add_ps(a, f(load(j), lanes(j).0));
            j += 16;
            if j < c {
                b = _mm512_add_ps(b, f(load(j), lanes(j).0));
                j += 16;
            }
        }
        _mm512_reduce_add_ps(_mm512_add_ps(a, b))
    };
    let n = c as f32;
    let mean = sum(&|v, _| v) / n;
    let vmean = _mm512_set1_ps(mean);
    let var = sum(&|v, mask| {
        let d = _mm512_maskz_sub_ps(mask, v, vmean);
        _mm512_mul_ps(d, d)
    }) / n;
    let inv = _mm512_set1_ps(1.0 / (var + eps).sqrt());
    let mut j = 0;
    while j < c {
        let (mask, _) = lanes(j);
        let g = _mm512_maskz_loadu_ps(mask, gamma.as_ptr().add(j));
        let b = _mm512_maskz_loadu_ps(mask, beta.as_ptr().add(j));
        let y = _mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(load(j), vmean), inv), g);
        _mm512_mask_storeu_ps(out.as_mut_ptr().add(j), mask, _mm512_add_ps(y, b));
        j += 16;
    }
}

dispatch! {
    /// [`layer_norm_row`] as plain loops (compiled for AVX2 and baseline x86-64).
    fn layer_norm_row_loops(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
        let n = x.len() as f32;
        let mean = sum_lanes(x, |v| v) / n;
        let var = sum_lanes(x, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &b) in out.iter_mut().zip(x).zip(gamma).zip(beta) {
            *o = (v - mean) * inv * g + b;
        }
    }
}

dispatch! {
    /// Softmax of one row in place.
    pub fn softmax_row(x: &mut [f32]) {
        softmax_in_place(x)
    }
}

dispatch! {
    /// `x ← φ(x)` over a strided sub-row (the q and k parts of a GRViT qkv row).
    pub fn phi_inplace(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = phi(*v);
        }
    }
}

dispatch! {
    /// GRViT gate and state update on one row: `u = σ(g)`, `s ← s(1 − u) + a·u`.
    pub fn gate_update_row(gate: &[f32], a: &[f32], s: &mut [f32]) {
        for ((sv, &g), &av) in s.iter_mut().zip(gate).zip(a) {
            let u = sigmoid(g);
            *sv = *sv * (1.0 - u) + av * u;
        }
    }
}

dispatch! {
    pub fn add_assign(x: &mut [f32], y: &[f32]) {
        for (a, &b) in x.iter_mut().zip(y) {
            *a += b;
        }
    }
}

dispatch! {
    /// `x[r, c] += b[c]` on a block of a product's output (its bias).
    pub fn add_rows(x: BlockMut, b: &[f32]) {
        let mut x = x;
        assert!(b.len() >= x.cols(), "a bias of {} for {} columns", b.len(), x.cols());
        for r in 0..x.rows() {
            for (v, &bb) in x.row(r).iter_mut().zip(b) {
                *v += bb;
            }
        }
    }
}

/// `x[r, c] ← GELU(x[r, c] + b[c])` (no `b`: `GELU(x)`) on a block of a product's output (the
/// FFN's first product).
pub fn bias_gelu_rows(x: BlockMut, b: Option<&[f32]>) {
    assert!(
        b.is_none_or(|b| b.len() >= x.cols()),
        "a bias of {} for {} columns",
        b.map_or(0, <[f32]>::len),
        x.cols()
    );
    match vector() {
        // SAFETY: `vector()` reported AVX-512; the bias covers the block's columns (asserted).
        #[cfg(target_arch = "x86_64")]
        Vector::Avx512 => unsafe { bias_gelu_rows_avx512(x, b) },
        _ => bias_gelu_rows_loops(x, b),
    }
}

/// [`bias_gelu_rows`] with AVX-512 intrinsics: [`gelu`] with erf's polynomials evaluated by
/// fused multiply-adds and its quotient as `p · (1/q)`, the reciprocal from `VRCP14PS` and
/// one Newton step (about 2⁻²⁸ relative). Faster than the plain loop's compilation, which
/// keeps Rust's separate multiplies and adds and a `VDIVPS` (decisions 0010, 0013); as accurate
/// against an f64 GELU
/// (`the_gelu_row_matches_an_f64_gelu` runs at the CPU's level).
///
/// # Safety
/// The CPU must have AVX-512 F/VL/DQ, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
unsafe fn bias_gelu_rows_avx512(mut x: BlockMut, b: Option<&[f32]>) {
    use std::arch::x86_64::*;
    let cols = x.cols();
    let s = _mm512_set1_ps;
    let erf = |z: __m512| {
        // `clamp` keeps a NaN: `max`/`min` return their second operand when either is NaN.
        let z = _mm512_min_ps(s(4.0), _mm512_max_ps(s(-4.0), z));
        let z2 = _mm512_mul_ps(z, z);
        let mut p = s(-2.726_142_3e-10);
        for c in [
            2.770_681_4e-8,
            -2.101_024e-6,
            -5.692_506_4e-5,
            -7.349_906_3e-4,
            -2.954_6e-3,
            -1.609_603_3e-2,
        ] {
            p = _mm512_fmadd_ps(p, z2, s(c));
        }
        p = _mm512_mul_ps(p, z);
        let mut q = s(-1.456_607_2e-5);
        for c in [
            -2.133_740_6e-4,
            -1.682_827e-3,
            -7.373_329_4e-3,
            -1.426_474e-2,
        ] {
            q = _mm512_fmadd_ps(q, z2, s(c));
        }
        let r0 = _mm512_rcp14_ps(q);
        let r = _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(q, r0, s(1.0)), r0);
        let ratio = _mm512_min_ps(s(1.0), _mm512_max_ps(s(-1.0), _mm512_mul_ps(p, r)));
        // At the clamp, ±1 exactly (as the scalar version).
        let sign = _mm512_and_ps(z, s(-0.0));
        let one = _mm512_or_ps(sign, s(1.0));
        _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(z2, s(16.0)), ratio, one)
    };
    for r in 0..x.rows() {
        let row = x.row(r).as_mut_ptr();
        let mut j = 0;
        while j < cols {
            let lanes = (cols - j).min(16);
            let mask = ((1u32 << lanes) - 1) as __mmask16;
            let mut v = _mm512_maskz_loadu_ps(mask, row.add(j));
            if let Some(b) = b {
                v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mask, b.as_ptr().add(j)));
            }
            let e = erf(_mm512_mul_ps(v, s(std::f32::consts::FRAC_1_SQRT_2)));
            let g = _mm512_mul_ps(_mm512_mul_ps(s(0.5), v), _mm512_add_ps(s(1.0), e));
            _mm512_mask_storeu_ps(row.add(j), mask, g);
            j += 16;
        }
    }
}

dispatch! {
    /// [`bias_gelu_rows`] as plain loops (compiled for AVX2 and baseline x86-64).
    fn bias_gelu_rows_loops(x: BlockMut, b: Option<&[f32]>) {
        let mut x = x;
        for r in 0..x.rows() {
            let row = x.row(r);
            match b {
                Some(b) => {
                    for (v, &bb) in row.iter_mut().zip(b) {
                        *v = gelu(*v + bb);
                    }
                }
                None => row.iter_mut().for_each(|v| *v = gelu(*v)),
            }
        }
    }
}

/// What a product does to each block of C around computing it, while the block is in L1: the
/// layers' bias and the FFN's GELU, without a pass of their own over C (and without a
/// parallel loop of their own). The arithmetic and its order are those of the separate
/// passes, so the results are the same bit for bit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Epilogue<'a> {
    None,
    /// `C ← A·B + b` (or `C ← (C + A·B) + b` when accumulating).
    Bias(&'a [f32]),
    /// `C ← GELU(A·B + b)`.
    BiasGelu(&'a [f32]),
    /// `C ← GELU(A·B)`.
    Gelu,
    /// `C ← (C + b) + A·B`: the bias goes into C before the product adds to it.
    BiasFirst(&'a [f32]),
}

/// When an epilogue's part runs, relative to the product into the same block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    BeforeProduct,
    AfterProduct,
}

impl Epilogue<'_> {
    /// Panics unless a bias covers the product's `n` columns.
    pub(super) fn check(&self, n: usize) {
        if let Self::Bias(b) | Self::BiasGelu(b) | Self::BiasFirst(b) = self {
            assert!(b.len() >= n, "a bias of {} for {n} outputs", b.len());
        }
    }

    /// Applies the part that comes at `phase` to the block `c` of C, whose first column is
    /// column `col0` of the product.
    pub(super) fn apply(self, phase: Phase, c: BlockMut, col0: usize) {
        let cols = c.cols();
        match (self, phase) {
            (Self::BiasFirst(b), Phase::BeforeProduct) | (Self::Bias(b), Phase::AfterProduct) => {
                add_rows(c, &b[col0..col0 + cols])
            }
            (Self::BiasGelu(b), Phase::AfterProduct) => {
                bias_gelu_rows(c, Some(&b[col0..col0 + cols]))
            }
            (Self::Gelu, Phase::AfterProduct) => bias_gelu_rows(c, None),
            _ => {}
        }
    }
}

/// Layer norm of `rows` rows of width `c` from `x` into `out`, in parallel.
pub fn layer_norm_parallel(
    x: &[f32],
    out: &mut [f32],
    rows: usize,
    c: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    let per = rows_per_task(c);
    threads::for_each_chunk_mut(&mut out[..rows * c], per * c, |i, o| {
        let x = &x[i * per * c..][..o.len()];
        o.chunks_mut(c)
            .zip(x.chunks(c))
            .for_each(|(o, x)| layer_norm_row(x, gamma, beta, eps, o))
    });
}

/// `x += y`, in parallel.
pub fn add_assign_parallel(x: &mut [f32], y: &[f32]) {
    assert!(
        y.len() >= x.len(),
        "adding {} values to {}",
        y.len(),
        x.len()
    );
    threads::for_each_chunk_mut(x, 32768, |i, a| add_assign(a, &y[i * 32768..][..a.len()]));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn erf64(x: f64) -> f64 {
        // Maclaurin series; exact to ~1e-13 for |x| ≤ 3.
        let mut term = x;
        let mut sum = x;
        for n in 1..200 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn vector_exp_is_the_scalar_one_bit_for_bit() {
        if super::super::isa::detected().vector() < Vector::Avx512 {
            return;
        }
        let mut xs: Vec<f32> = (0..4000).map(|i| -95.0 + i as f32 * 0.0471).collect();
        xs.extend([
            0.0,
            -0.0,
            88.0,
            -87.0,
            1e-30,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NAN,
        ]);
        while xs.len() % 16 != 0 {
            xs.push(0.25);
        }
        for lanes in xs.chunks(16) {
            let mut got = [0.0f32; 16];
            // SAFETY: AVX-512 was detected; both pointers cover 16 values.
            unsafe {
                use std::arch::x86_64::*;
                let v = exp_avx512(_mm512_loadu_ps(lanes.as_ptr()));
                _mm512_storeu_ps(got.as_mut_ptr(), v);
            }
            for (&x, &g) in lanes.iter().zip(&got) {
                let want = exp(x);
                assert!(
                    g.to_bits() == want.to_bits() || (g.is_nan() && want.is_nan()),
                    "exp({x}): {g} against {want}"
                );
            }
        }
    }

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let rel = ((exp(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 5e-7, "exp relative error {worst}");
        // The ends of the range (2ⁿ from n = −126 to 127), beyond it clamped, NaN kept.
        for x in [-87.0f32, -86.5, 87.5, 88.0] {
            let rel = ((exp(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            assert!(rel < 5e-7, "exp({x}): relative error {rel}");
        }
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(exp(f32::NAN).is_nan());
        let mut row = [0.5f32, f32::NAN, 1.0];
        softmax_in_place(&mut row);
        assert!(row.iter().all(|v| v.is_nan()), "{row:?}");
    }

    #[test]
    fn erf_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -3.0f32;
        while x <= 3.0 {
            worst = worst.max((erf(x) as f64 - erf64(x as f64)).abs());
            x += 0.001;
        }
        assert!(worst < 1e-6, "erf error {worst}");
        assert!((erf(10.0) - 1.0).abs() < 1e-6 && (erf(-10.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_gelu_row_matches_an_f64_gelu() {
        // At the level this CPU runs (`EREFORMER_CPU_ISA` picks another).
        let x: Vec<f32> = (0..40_001).map(|i| (i as f32 - 20_000.0) * 5e-4).collect();
        let bias: Vec<f32> = (0..x.len())
            .map(|i| ((i % 7) as f32 - 3.0) * 0.25)
            .collect();
        let mut y = x.clone();
        bias_gelu_rows(BlockMut::new(&mut y, 1, x.len(), x.len()), Some(&bias));
        for ((&a, &bb), &got) in x.iter().zip(&bias).zip(&y) {
            let v = (a + bb) as f64;
            let z = v / std::f64::consts::SQRT_2;
            // `erf64` holds to |x| ≤ 3; beyond, the asymptotic series of erfc (its next term
            // is below 1e-3 of the sum there).
            let erf = if z.abs() <= 3.0 {
                erf64(z)
            } else {
                let (x2, mut term, mut sum) = (z * z, 1.0, 1.0);
                for k in 1..5 {
                    term *= -((2 * k - 1) as f64) / (2.0 * x2);
                    sum += term;
                }
                let erfc = (-x2).exp() / (z.abs() * std::f64::consts::PI.sqrt()) * sum;
                z.signum() * (1.0 - erfc)
            };
            let want = 0.5 * v * (1.0 + erf);
            let err = (got as f64 - want).abs();
            // erf is within about 1e-7 of the truth near ±1 (see `erf_is_accurate`).
            assert!(
                err <= 3e-7 * v.abs().max(1.0),
                "GELU({v}): {got} against {want}"
            );
        }
        let mut far = [-50.0f32, 50.0];
        bias_gelu_rows(BlockMut::new(&mut far, 1, 2, 2), Some(&[0.0, 0.0]));
        assert_eq!(far, [0.0, 50.0]);
        // Row lengths that are not multiples of 16.
        for len in [1, 15, 17, 33] {
            let mut row = vec![0.5f32; len];
            bias_gelu_rows(BlockMut::new(&mut row, 1, len, len), Some(&vec![0.0; len]));
            assert!(row.iter().all(|&g| (g - gelu(0.5)).abs() < 1e-7));
        }
    }

    #[test]
    fn layer_norm_matches_an_f64_one_at_every_width() {
        // At the level this CPU runs; widths below, at and between 16-lane blocks.
        for c in [1, 5, 16, 17, 40, 96, 100, 384, 768] {
            let x: Vec<f32> = (0..c)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.13 + 4.0)
                .collect();
            let gamma: Vec<f32> = (0..c).map(|i| 1.0 + (i % 7) as f32 * 0.1).collect();
            let beta: Vec<f32> = (0..c).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
            let mut out = vec![f32::NAN; c + 3];
            layer_norm_row(&x, &gamma, &beta, 1e-5, &mut out[..c]);
            let mean = x.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
            let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / c as f64;
            for i in 0..c {
                let want =
                    (x[i] as f64 - mean) / (var + 1e-5).sqrt() * gamma[i] as f64 + beta[i] as f64;
                let err = (out[i] as f64 - want).abs();
                assert!(
                    err < 2e-6 * want.abs().max(1.0),
                    "width {c}, {i}: {} against {want}",
                    out[i]
                );
            }
            assert!(out[c..].iter().all(|v| v.is_nan()), "wrote past the row");
        }
    }

    #[test]
    fn dispatched_kernels_agree_with_scalar() {
        let x: Vec<f32> = (0..100).map(|i| (i as f32 - 50.0) * 0.1).collect();
        let mut y = x.clone();
        bias_gelu_rows(BlockMut::new(&mut y, 1, 100, 100), Some(&vec![0.0; 100]));
        for (a, b) in x.iter().zip(&y) {
            assert!((gelu(*a) - b).abs() < 1e-6);
        }
        let mut s = x.clone();
        softmax_row(&mut s);
        assert!((s.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}
