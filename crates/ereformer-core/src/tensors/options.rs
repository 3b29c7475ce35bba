//! Tensor options (representations §3.1–§3.4, §4).

use super::crop::Crop;

/// Options of [`super::TensorBuilder`].
#[derive(Debug, Clone, PartialEq)]
pub struct TensorOptions {
    /// Keep `[row0..row0+h, col0..col0+w]` after building (the reference's MVSEC crop is
    /// [`Crop::MVSEC`]).
    pub crop: Option<Crop>,
    /// Resize to `(height, width)` after the crop, nearest neighbour (an engine extension; the
    /// reference does not resize at inference, and nearest keeps `frame` values in {0, 1}).
    pub resize: Option<(usize, usize)>,
    /// Frame: positive events red instead of blue (default false, the reference's colours).
    pub swap_colors: bool,
    /// Voxel: apply the reference's `normalize_voxelgrid` (default true).
    pub normalize_voxel: bool,
    /// Histogram: clip counts at this value.
    pub histogram_clip: Option<u32>,
    /// Histogram: divide by the clip (or the maximum).
    pub histogram_normalize: bool,
    /// Time surface decay τ in µs (default 50 000).
    pub time_surface_tau_us: f64,
}

impl Default for TensorOptions {
    fn default() -> Self {
        Self {
            crop: None,
            resize: None,
            swap_colors: false,
            normalize_voxel: true,
            histogram_clip: None,
            histogram_normalize: false,
            time_surface_tau_us: 50_000.0,
        }
    }
}
