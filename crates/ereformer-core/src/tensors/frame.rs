//! The reference's `frame` input (representations §3.1, MUST (ref)).
//!
//! E2Depth's `events_to_rgb` (white canvas; each event overwrites its pixel: ON blue, OFF red),
//! read back by `cv2.imread` as BGR and divided by 255: no event (1,1,1), last ON (1,0,0),
//! last OFF (0,0,1).

use ndarray::Array3;

use crate::events::Event;

/// Builds `[3, height, width]`; events outside are skipped. `swap_colors` exchanges ON and OFF.
pub fn build_frame(
    events: &[Event],
    width: usize,
    height: usize,
    swap_colors: bool,
) -> Array3<f32> {
    let plane = width * height;
    let mut data = vec![1.0f32; 3 * plane];
    for e in events {
        let (x, y) = (e.x as usize, e.y as usize);
        if x >= width || y >= height {
            continue;
        }
        let i = y * width + x;
        let on = (e.p == 1) != swap_colors;
        // ON: B=1, G=0, R=0; OFF: B=0, G=0, R=1.
        data[i] = if on { 1.0 } else { 0.0 };
        data[plane + i] = 0.0;
        data[2 * plane + i] = if on { 0.0 } else { 1.0 };
    }
    Array3::from_shape_vec((3, height, width), data)
        .unwrap_or_else(|_| Array3::zeros((3, height, width)))
}
