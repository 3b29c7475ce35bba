//! Depth conventions shared by everything downstream of the network: the conversion between metric
//! depth and the network's normalised log depth (`docs/representations.md` §5, reference
//! `DENSE_Data.prepare_depth` and `evaluation.py`), the [`DepthFrame`] handed to the writers, and
//! the `sensor_msgs/Image` layout depth travels in ([`image_msg`]).
//!
//! It sits apart from [`crate::eval`] and [`crate::output`] so that the engine, the writers and
//! the evaluation all convert depth the same way without knowing each other.
//!
//! ```
//! use ereformer_core::depth::DepthNormalization;
//! let norm = DepthNormalization::default();
//! assert_eq!(norm.to_metres(1.0), 80.0);
//! assert_eq!(norm.to_normalized(80.0), 1.0);
//! assert!(norm.to_normalized(f32::NAN).is_nan());
//! ```

pub mod image_msg;

use ndarray::{Array2, Array3, ArrayView2};

/// `D`, metres: the reference's `clip_distance`, the depth the normalised log depth maps to 1.
pub const CLIP_DISTANCE_M: f32 = 80.0;
/// `α`: the reference's `reg_factor`, the scale of the normalised log depth.
pub const REG_FACTOR: f32 = 3.70378;

/// Constants of the normalised log depth (representations §5). The defaults are the reference's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthNormalization {
    /// `D`, metres: depth at or beyond this maps to 1.0.
    pub clip_distance: f32,
    /// `α` (`reg_factor`). Not the 5.70378 of `ImageDepthWriter`, which is display-only.
    pub reg_factor: f32,
    /// Added before the logarithm in the forward direction only (the inverse has no eps).
    pub eps: f32,
}

impl Default for DepthNormalization {
    fn default() -> Self {
        Self {
            clip_distance: CLIP_DISTANCE_M,
            reg_factor: REG_FACTOR,
            eps: 1e-6,
        }
    }
}

impl DepthNormalization {
    /// Normalised log depth `n` to metres, `D · exp(α · (n − 1))`, every step in f32 as the
    /// reference evaluation does it (no clamp, no eps), so `n = 0` gives 1.97042 m. The `exp`
    /// is numpy's ([`numpy_expf`]), so metres are bit-identical to the reference's.
    pub fn to_metres(&self, n: f32) -> f32 {
        numpy_expf(self.reg_factor * (n - 1.0)) * self.clip_distance
    }

    /// Metres to normalised log depth, `clamp(1 + ln(clamp(d, 0, D)/D + eps)/α, 0, 1)` in f32.
    /// NaN stays NaN (the reference's `np.clip` passes it through, and so does `f32::clamp`).
    pub fn to_normalized(&self, d: f32) -> f32 {
        let clipped = d.clamp(0.0, self.clip_distance);
        (1.0 + (clipped / self.clip_distance + self.eps).ln() / self.reg_factor).clamp(0.0, 1.0)
    }

    /// The smallest depth the network can express (`n = 0`), in metres (f32, 1.97042 m).
    pub fn min_depth_m(&self) -> f32 {
        self.to_metres(0.0)
    }

    /// The threshold the reference's mask compares against: `exp(−α) · D` in f64 (1.9704198…),
    /// slightly below [`Self::min_depth_m`], which is why targets at `n = 0` count as valid.
    pub fn min_depth_threshold_m(&self) -> f64 {
        (-(self.reg_factor as f64)).exp() * self.clip_distance as f64
    }
}

/// `exp` in f32 exactly as numpy's SIMD loops compute it (AVX2/AVX512F and the universal
/// intrinsics kernel, `npyv_exp_FLOAT_kernel`: Cody-Waite reduction by ln 2 with fused
/// multiply-adds, a (5,2) rational approximation, scaling by 2^k). numpy's float32 `exp` is
/// not correctly rounded (it differs from libm in about 40 % of the golden's pixels), and one
/// ulp moves a median: the reference's `median_diff` keys are only reproduced to their 1e-7
/// tolerance with numpy's own rounding.
#[allow(clippy::excessive_precision)]
pub fn numpy_expf(x: f32) -> f32 {
    // numpy's constants (`npy_math_internal`/`simd` headers), as written there.
    const XMAX: f32 = 88.72283935546875;
    const XMIN: f32 = -103.97208404541015625;
    const LOG2E: f32 = std::f32::consts::LOG2_E; // NPY_LOG2Ef = 0x1.715476p+0
    const C1: f32 = -6.93145752e-1;
    const C2: f32 = -1.42860677e-6;
    const P: [f32; 6] = [
        9.999999999980870924916e-01,
        7.257664613233124478488e-01,
        2.473615434895520810817e-01,
        5.114512081637298353406e-02,
        6.757896990527504603057e-03,
        5.082762527590693718096e-04,
    ];
    const Q: [f32; 3] = [
        1.000000000000000000000e+00,
        -2.742335390411667452936e-01,
        2.159509375685829852307e-02,
    ];
    if x.is_nan() {
        return x;
    }
    if x >= XMAX {
        return f32::INFINITY;
    }
    if x <= XMIN {
        return 0.0;
    }
    let k = (x * LOG2E).round_ties_even();
    let y = k.mul_add(C2, k.mul_add(C1, x));
    let num = [P[3], P[2], P[1], P[0]]
        .iter()
        .fold(P[5].mul_add(y, P[4]), |acc, &p| acc.mul_add(y, p));
    let den = Q[2].mul_add(y, Q[1]).mul_add(y, Q[0]);
    // 2^k is exact; split so that k below -126 (subnormal results) does not overflow a shift.
    let k = k as i32;
    let (k1, k2) = (k / 2, k - k / 2);
    (num / den) * 2f32.powi(k1) * 2f32.powi(k2)
}

/// A whole map of normalised log depth to metres (see [`DepthNormalization::to_metres`]).
pub fn normalized_to_metres(n: ArrayView2<f32>, norm: &DepthNormalization) -> Array2<f32> {
    n.mapv(|v| norm.to_metres(v))
}

/// A whole map of metres to normalised log depth (see [`DepthNormalization::to_normalized`]).
pub fn metres_to_normalized(d: ArrayView2<f32>, norm: &DepthNormalization) -> Array2<f32> {
    d.mapv(|v| norm.to_normalized(v))
}

/// One predicted depth map on its way to a writer.
#[derive(Debug, Clone)]
pub struct DepthFrame {
    /// Frame number in the output sequence; names the file in folder outputs.
    pub index: u64,
    /// ROS time of the frame (ns since the Unix epoch), written as the message stamp.
    pub stamp_ns: u64,
    /// Depth in metres, `[H, W]`. NaN means no depth.
    pub depth_m: Array2<f32>,
    /// The network's normalised log depth, when known; writers asked for normalised output
    /// derive it from `depth_m` otherwise (which loses nothing inside (1.97 m, 80 m)).
    pub normalized: Option<Array2<f32>>,
    /// Optional polarity event counts `[2, H, W]` (channel 0 = ON), for preview panels.
    pub events: Option<Array3<f32>>,
    /// Optional ground-truth depth in metres `[H, W]`, for preview panels.
    pub ground_truth_m: Option<Array2<f32>>,
    /// A ground-truth panel is wanted but no ground-truth map lies near this frame's stamp:
    /// side-by-side previews show a black panel marked "NO GT" in its place.
    pub ground_truth_absent: bool,
}

impl DepthFrame {
    /// A frame with depth only.
    pub fn new(index: u64, stamp_ns: u64, depth_m: Array2<f32>) -> Self {
        Self {
            index,
            stamp_ns,
            depth_m,
            normalized: None,
            events: None,
            ground_truth_m: None,
            ground_truth_absent: false,
        }
    }

    /// A frame from the network's normalised output, converted to metres with `norm`.
    pub fn from_normalized(
        index: u64,
        stamp_ns: u64,
        normalized: Array2<f32>,
        norm: &DepthNormalization,
    ) -> Self {
        let depth_m = normalized_to_metres(normalized.view(), norm);
        Self {
            normalized: Some(normalized),
            ..Self::new(index, stamp_ns, depth_m)
        }
    }

    /// `(height, width)` of the depth map.
    pub fn dims(&self) -> (usize, usize) {
        self.depth_m.dim()
    }

    /// Normalised log depth, as given or derived from metres.
    pub fn normalized_or_derived(&self, norm: &DepthNormalization) -> Array2<f32> {
        match &self.normalized {
            Some(n) => n.clone(),
            None => metres_to_normalized(self.depth_m.view(), norm),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (input bits, numpy output bits); 24 of these differ from the correctly rounded exp.
    const NUMPY_EXP: [(u32, u32); 48] = [
        (0xbff245c8, 0x3e1a45a2),
        (0xc00306bd, 0x3e042eca),
        (0xc04152a8, 0x3d47c184),
        (0xc0735196, 0x3cb6ebfa),
        (0xbe0ec180, 0x3f5eafe2),
        (0xbf139e90, 0x3f0fd10f),
        (0xc052ac6f, 0x3d18523c),
        (0xc072dab0, 0x3cb8410b),
        (0xbf7f35c8, 0x3ebcefb5),
        (0xbf9fa85e, 0x3e931552),
        (0xc05e7870, 0x3cfd5c39),
        (0xbfd8be3e, 0x3e3c530c),
        (0xbf8bdcda, 0x3eabaebe),
        (0xc053e451, 0x3d1572f8),
        (0xbf839474, 0x3eb728cd),
        (0xbfd1828c, 0x3e4745de),
        (0xc024d1fa, 0x3d9be9ed),
        (0xc00cb22c, 0x3de34b41),
        (0xbeaf9810, 0x3f35acd9),
        (0xbde1c3a0, 0x3f654783),
        (0xc05d9732, 0x3d006f08),
        (0xc040e63c, 0x3d49150b),
        (0xc0567f9c, 0x3d0f7c0c),
        (0xc009c3c2, 0x3dedf24f),
        (0xc0514a99, 0x3d1ba588),
        (0xbfa8d298, 0x3e88eb8e),
        (0xbfe7c5aa, 0x3e277615),
        (0xc049d676, 0x3d2edf1c),
        (0xbefdc8c8, 0x3f1bf1fc),
        (0xbf9b3c5a, 0x3e9840d5),
        (0xbefed060, 0x3f1ba1c7),
        (0xbfe830e0, 0x3e26ea0d),
        (0xc07a1682, 0x3ca48ff7),
        (0xbf094238, 0x3f15c1ac),
        (0xbfc4416a, 0x3e5d038d),
        (0xbfce64d2, 0x3e4c2f05),
        (0xc0676425, 0x3cdc6562),
        (0xbf505690, 0x3ee2e614),
        (0xc00093fd, 0x3e095653),
        (0xbf864dee, 0x3eb34d4f),
        (0xc06d0abb, 0x3cc9c561),
        (0x00000000, 0x3f800000),
        (0xbf800000, 0x3ebc5ab1),
        (0xbf000000, 0x3f1b4598),
        (0x40200000, 0x4142eb7e),
        (0xc0e80000, 0x3a3a2aff),
        (0xc2b00000, 0x0041edc4),
        (0x42700000, 0x6abcede4),
    ];

    #[test]
    fn zero_maps_above_the_f64_threshold() {
        // The reference quirk of evaluation §2: n = 0 is a valid target.
        let norm = DepthNormalization::default();
        assert!(norm.min_depth_m() as f64 > norm.min_depth_threshold_m());
        assert!((norm.min_depth_m() - 1.97042).abs() < 1e-5);
    }

    #[test]
    fn numpy_expf_matches_numpy() {
        // Values from numpy 2.4 (AVX512F) `np.exp(np.float32(x))`, as bits.
        for (x, bits) in NUMPY_EXP {
            let got = numpy_expf(f32::from_bits(x));
            assert_eq!(got.to_bits(), bits, "exp({})", f32::from_bits(x));
        }
        assert!(numpy_expf(f32::NAN).is_nan());
        assert_eq!(numpy_expf(100.0), f32::INFINITY);
        assert_eq!(numpy_expf(-200.0), 0.0);
        for x in [-20.0f32, -3.7, -1.0, -1e-3, 0.0, 0.5, 3.0, 40.0] {
            let rel = (numpy_expf(x) as f64 - (x as f64).exp()).abs() / (x as f64).exp();
            assert!(rel < 3e-7, "{x}: {rel}");
        }
    }

    #[test]
    fn round_trip_inside_the_range() {
        let norm = DepthNormalization::default();
        for d in [2.5f32, 7.5, 10.0, 33.3, 79.0] {
            let back = norm.to_metres(norm.to_normalized(d));
            assert!((back - d).abs() / d < 1e-4, "{d} -> {back}");
        }
        assert_eq!(norm.to_normalized(1.0), 0.0);
        assert_eq!(norm.to_normalized(500.0), 1.0);
        assert_eq!(norm.to_normalized(-3.0), 0.0);
    }
}
