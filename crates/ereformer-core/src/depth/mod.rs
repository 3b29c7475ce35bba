//! Depth conventions shared by everything downstream of the network: the conversion between
//! metric depth and the network's normalised log depth (`shared/specs/event-representations.md`
//! §5, reference `DENSE_Data.prepare_depth` and `evaluation.py`), the [`DepthFrame`] handed to
//! the writers, and the `sensor_msgs/Image` layout depth travels in ([`image_msg`]).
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

/// Constants of the normalised log depth (spec §5). The defaults are the reference's.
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
            clip_distance: 80.0,
            reg_factor: 3.70378,
            eps: 1e-6,
        }
    }
}

impl DepthNormalization {
    /// Normalised log depth `n` to metres, `D · exp(α · (n − 1))`, every step in f32 as the
    /// reference evaluation does it (no clamp, no eps), so `n = 0` gives 1.97042 m.
    pub fn to_metres(&self, n: f32) -> f32 {
        (self.reg_factor * (n - 1.0)).exp() * self.clip_distance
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

    #[test]
    fn zero_maps_above_the_f64_threshold() {
        // The reference quirk of evaluation.md §2: n = 0 is a valid target.
        let norm = DepthNormalization::default();
        assert!(norm.min_depth_m() as f64 > norm.min_depth_threshold_m());
        assert!((norm.min_depth_m() - 1.97042).abs() < 1e-5);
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
