//! Crop and resize (representations §4).

use ndarray::{s, Array3};

/// A crop window: rows `row0..row0+height`, columns `col0..col0+width` (half-open).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    pub row0: usize,
    pub col0: usize,
    pub height: usize,
    pub width: usize,
}

impl Crop {
    /// The reference's test crop for 260x346 sensors: `[:, 33:257, 121:345]`, 224x224.
    pub const MVSEC: Crop = Crop {
        row0: 33,
        col0: 121,
        height: 224,
        width: 224,
    };
}

/// Applies a crop that has been checked to fit.
pub fn crop(t: &Array3<f32>, c: &Crop) -> Array3<f32> {
    t.slice(s![.., c.row0..c.row0 + c.height, c.col0..c.col0 + c.width])
        .to_owned()
}

/// Nearest-neighbour resize to `(height, width)`, picking source index
/// `floor(dst * in / out)` (PyTorch's `mode="nearest"`).
pub fn resize_nearest(t: &Array3<f32>, height: usize, width: usize) -> Array3<f32> {
    let (c, h, w) = t.dim();
    let rows: Vec<usize> = (0..height)
        .map(|i| (i * h / height.max(1)).min(h.saturating_sub(1)))
        .collect();
    let cols: Vec<usize> = (0..width)
        .map(|j| (j * w / width.max(1)).min(w.saturating_sub(1)))
        .collect();
    let mut out = Array3::<f32>::zeros((c, height, width));
    if h == 0 || w == 0 {
        return out;
    }
    for ch in 0..c {
        for (i, &r) in rows.iter().enumerate() {
            for (j, &col) in cols.iter().enumerate() {
                out[[ch, i, j]] = t[[ch, r, col]];
            }
        }
    }
    out
}
