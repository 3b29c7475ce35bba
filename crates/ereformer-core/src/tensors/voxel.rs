//! The E2VID/E2Depth voxel grid and the reference's normalisation (representations §3.3,
//! MUST (ref): `events_to_voxel_grid`, `DENSE_Data.normalize_voxelgrid`).

use ndarray::Array3;

use crate::events::Event;

/// `[bins, height, width]`. `t_first`/`t_last` are the first and last events in array order;
/// each event splits its polarity weight (±1) between bins `trunc(τ)` and `trunc(τ)+1`.
pub fn build_voxel(events: &[Event], bins: usize, width: usize, height: usize) -> Array3<f32> {
    let plane = width * height;
    let mut data = vec![0.0f32; bins * plane];
    if let (Some(first), Some(last)) = (events.first(), events.last()) {
        let t_first = first.t;
        let mut dt = last.t.wrapping_sub(t_first);
        if dt == 0 {
            dt = 1;
        }
        let dt = dt as f64;
        let scale = (bins as f64) - 1.0;
        for e in events {
            let (x, y) = (e.x as usize, e.y as usize);
            if x >= width || y >= height {
                continue;
            }
            // In f64, in the reference's order: ((B-1) * (t - t_first)) / ΔT.
            let tau = (scale * (e.t.wrapping_sub(t_first) as f64)) / dt;
            // Events are never unsorted here (binning rule 2), so τ >= 0.
            if tau.is_nan() || tau < 0.0 {
                continue;
            }
            let i = tau.trunc();
            let delta = tau - i;
            let i = i as usize;
            let v = if e.p == 1 { 1.0f64 } else { -1.0 };
            let px = y * width + x;
            if i < bins {
                let c = &mut data[i * plane + px];
                *c = (*c as f64 + v * (1.0 - delta)) as f32;
            }
            if i + 1 < bins {
                let c = &mut data[(i + 1) * plane + px];
                *c = (*c as f64 + v * delta) as f32;
            }
        }
    }
    Array3::from_shape_vec((bins, height, width), data)
        .unwrap_or_else(|_| Array3::zeros((bins, height, width)))
}

/// Joint normalisation over the non-zero cells: `(v - mean) / std` (population std); cells
/// that are zero stay 0; if there are none or `std == 0` the tensor is returned unchanged
/// (the reference's quirk).
pub fn normalize_voxel(t: &mut Array3<f32>) {
    match t.as_slice_mut() {
        Some(cells) => normalize_cells(cells),
        // Not contiguous (never the case for tensors built here): normalise a copy.
        None => {
            let mut cells: Vec<f32> = t.iter().copied().collect();
            normalize_cells(&mut cells);
            for (v, n) in t.iter_mut().zip(cells) {
                *v = n;
            }
        }
    }
}

fn normalize_cells(cells: &mut [f32]) {
    let (mut n, mut sum) = (0u64, 0.0f64);
    for &v in cells.iter() {
        if v != 0.0 {
            n += 1;
            sum += v as f64;
        }
    }
    if n == 0 {
        return;
    }
    let mean = sum / n as f64;
    let mut var = 0.0f64;
    for &v in cells.iter() {
        if v != 0.0 {
            let d = v as f64 - mean;
            var += d * d;
        }
    }
    let std = (var / n as f64).sqrt();
    if std.is_nan() || std <= 0.0 {
        return;
    }
    // Multiplying by 1/std differs from dividing by at most 1 ulp in f64, far below the f32
    // result's precision.
    let inv = 1.0 / std;
    for v in cells.iter_mut() {
        if *v != 0.0 {
            *v = ((*v as f64 - mean) * inv) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_event_lands_in_the_last_bin_and_empty_is_zero() {
        let ev = |t, p| Event { t, x: 0, y: 0, p };
        let v = build_voxel(&[ev(0, 1), ev(10, 0)], 3, 1, 1);
        assert_eq!(v.iter().copied().collect::<Vec<_>>(), vec![1.0, 0.0, -1.0]);
        let v = build_voxel(&[], 3, 2, 2);
        assert!(v.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn normalisation_keeps_zeros_and_skips_constant() {
        let mut t = Array3::from_shape_vec((1, 1, 3), vec![1.0, 0.0, 3.0]).unwrap();
        normalize_voxel(&mut t);
        assert_eq!(t.iter().copied().collect::<Vec<_>>(), vec![-1.0, 0.0, 1.0]);
        let mut t = Array3::from_shape_vec((1, 1, 2), vec![2.0, 2.0]).unwrap();
        normalize_voxel(&mut t);
        assert_eq!(t.iter().copied().collect::<Vec<_>>(), vec![2.0, 2.0]);
    }
}
