//! Event histogram (representations §3.2, an engine rule).

use ndarray::Array3;

use crate::events::Event;

/// `[2, height, width]`: channel 0 counts ON events, channel 1 OFF events; optional clip and
/// normalisation (by the clip if given, else by the maximum when it is > 0).
pub fn build_histogram(
    events: &[Event],
    width: usize,
    height: usize,
    clip: Option<u32>,
    normalize: bool,
) -> Array3<f32> {
    let plane = width * height;
    let mut counts = vec![0u32; 2 * plane];
    for e in events {
        let (x, y) = (e.x as usize, e.y as usize);
        if x >= width || y >= height {
            continue;
        }
        let c = if e.p == 1 { 0 } else { 1 };
        let i = c * plane + y * width + x;
        counts[i] = counts[i].saturating_add(1);
    }
    if let Some(clip) = clip {
        for c in counts.iter_mut() {
            *c = (*c).min(clip);
        }
    }
    let divisor = if normalize {
        match clip {
            Some(c) if c > 0 => c as f32,
            _ => counts.iter().copied().max().filter(|&m| m > 0).unwrap_or(1) as f32,
        }
    } else {
        1.0
    };
    let data: Vec<f32> = counts.iter().map(|&c| c as f32 / divisor).collect();
    Array3::from_shape_vec((2, height, width), data)
        .unwrap_or_else(|_| Array3::zeros((2, height, width)))
}
