//! PyTorch's bicubic interpolation as a pair of resampling matrices (architecture §5.2).
//!
//! A separable resize `out = R_y · in · R_xᵀ` is two matrix products, so the same code runs on
//! every backend and in autodiff, and the matrices are built once per input size.

use std::ops::Range;

use burn::tensor::{Device, Tensor, TensorData};

const A: f64 = -0.75;

fn cubic_weights(t: f64) -> [f64; 4] {
    let w0 = ((A * (t + 1.0) - 5.0 * A) * (t + 1.0) + 8.0 * A) * (t + 1.0) - 4.0 * A;
    let w1 = ((A + 2.0) * t - (A + 3.0)) * t * t + 1.0;
    let u = 1.0 - t;
    let w2 = ((A + 2.0) * u - (A + 3.0)) * u * u + 1.0;
    let v = 2.0 - t;
    let w3 = ((A * v - 5.0 * A) * v + 8.0 * A) * v - 4.0 * A;
    [w0, w1, w2, w3]
}

/// Where the output samples sit on the input axis: PyTorch's `align_corners`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corners {
    /// `align_corners=True`: the first and last samples of both axes coincide (the head).
    Aligned,
    /// `align_corners=False`: samples at pixel centres, `(dst + ½)·n/m − ½` (the position
    /// embeddings).
    PixelCentres,
}

/// The `[m, n]` matrix resampling a length-`n` axis to length `m` the way
/// `F.interpolate(mode='bicubic')` does: taps clamped to the border, A = −0.75, no antialias.
pub fn bicubic_matrix(n: usize, m: usize, corners: Corners) -> Vec<f32> {
    let mut matrix = vec![0.0f64; m * n];
    if n == 0 {
        return Vec::new();
    }
    let align_corners = corners == Corners::Aligned;
    let scale = if align_corners {
        if m > 1 {
            (n as f64 - 1.0) / (m as f64 - 1.0)
        } else {
            0.0
        }
    } else {
        n as f64 / m as f64
    };
    for dst in 0..m {
        let src = if align_corners {
            dst as f64 * scale
        } else {
            (dst as f64 + 0.5) * scale - 0.5
        };
        let i0 = src.floor();
        let t = src - i0;
        let weights = cubic_weights(t);
        for (k, w) in weights.iter().enumerate() {
            let idx = (i0 as i64 - 1 + k as i64).clamp(0, n as i64 - 1) as usize;
            matrix[dst * n + idx] += w;
        }
    }
    matrix.into_iter().map(|v| v as f32).collect()
}

/// Rows `range` of a row-major matrix with `n` columns; rows outside it are zeros.
fn window_rows(matrix: &[f32], n: usize, range: Range<isize>) -> Vec<f32> {
    let m = (matrix.len() / n.max(1)) as isize;
    let mut out = vec![0.0f32; range.len() * n];
    for (i, row) in range.enumerate() {
        if (0..m).contains(&row) {
            let row = row as usize;
            out[i * n..(i + 1) * n].copy_from_slice(&matrix[row * n..(row + 1) * n]);
        }
    }
    out
}

/// Bicubic resize of the last two axes of `[.., h, w]` maps, precomputed for one size pair.
#[derive(Debug, Clone)]
pub struct BicubicResize {
    /// `[1, 1, H_out, h]`
    rows: Tensor<4>,
    /// `[1, 1, w, W_out]` (transposed, so the product is `x · cols`)
    cols: Tensor<4>,
    /// The same two matrices on the host, `[H_out, h]` and `[W_out, w]`, from which
    /// [`BicubicResize::forward_window`] takes the rows of a window.
    row_weights: Vec<f32>,
    col_weights: Vec<f32>,
    pub from: (usize, usize),
    pub to: (usize, usize),
}

impl BicubicResize {
    pub fn new(
        from: (usize, usize),
        to: (usize, usize),
        corners: Corners,
        device: &Device,
    ) -> Self {
        let row_weights = bicubic_matrix(from.0, to.0, corners);
        let col_weights = bicubic_matrix(from.1, to.1, corners);
        let rows = TensorData::new(row_weights.clone(), [to.0, from.0]);
        let cols = TensorData::new(col_weights.clone(), [to.1, from.1]);
        let rows = Tensor::<2>::from_data(rows, device);
        let cols = Tensor::<2>::from_data(cols, device);
        Self {
            rows: rows.unsqueeze(),
            cols: cols.transpose().unsqueeze(),
            row_weights,
            col_weights,
            from,
            to,
        }
    }

    /// Rows `rows` and columns `cols` of the resized map, as signed ranges that may reach past
    /// its edges: positions outside it come out 0 (a convolution's zero padding), the others
    /// as [`BicubicResize::forward`] computes them, without computing the rest of the map.
    pub fn forward_window(
        &self,
        x: Tensor<4>,
        rows: Range<isize>,
        cols: Range<isize>,
    ) -> Tensor<4> {
        let [b, c, _, _] = x.dims();
        let device = x.device();
        let (h, w) = (rows.len(), cols.len());
        let row_m = window_rows(&self.row_weights, self.from.0, rows);
        let col_m = window_rows(&self.col_weights, self.from.1, cols);
        let row_m = Tensor::<2>::from_data(TensorData::new(row_m, [h, self.from.0]), &device);
        let col_m = Tensor::<2>::from_data(TensorData::new(col_m, [w, self.from.1]), &device);
        let x = x.matmul(
            col_m
                .transpose()
                .unsqueeze::<4>()
                .expand([b, c, self.from.1, w]),
        );
        row_m
            .unsqueeze::<4>()
            .expand([b, c, h, self.from.0])
            .matmul(x)
    }

    /// `[B, C, h, w]` → `[B, C, H_out, W_out]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, _, _] = x.dims();
        let x = x.matmul(self.cols.clone().expand([b, c, self.from.1, self.to.1]));
        self.rows
            .clone()
            .expand([b, c, self.to.0, self.from.0])
            .matmul(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_when_sizes_match_without_align() {
        let m = bicubic_matrix(5, 5, Corners::PixelCentres);
        for i in 0..5 {
            for j in 0..5 {
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (m[i * 5 + j] - expected).abs() < 1e-6,
                    "{i},{j}: {}",
                    m[i * 5 + j]
                );
            }
        }
    }

    #[test]
    fn rows_sum_to_one() {
        let (aligned, centres) = (Corners::Aligned, Corners::PixelCentres);
        for (n, m, corners) in [
            (56, 12, centres),
            (12, 48, aligned),
            (3, 7, centres),
            (1, 4, aligned),
        ] {
            let mat = bicubic_matrix(n, m, corners);
            for r in 0..m {
                let s: f32 = mat[r * n..(r + 1) * n].iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "{n}->{m} row {r}: {s}");
            }
        }
    }

    #[test]
    fn align_corners_keeps_end_points() {
        let mat = bicubic_matrix(12, 48, Corners::Aligned);
        assert!((mat[0] - 1.0).abs() < 1e-6);
        assert!((mat[47 * 12 + 11] - 1.0).abs() < 1e-6);
    }
}
