//! Global time surface (representations §3.4; tonic's `to_timesurface_numpy` with the channels
//! swapped).

use ndarray::Array3;

use crate::events::Event;

/// Per pixel and polarity, the time of the latest accepted event; persists across bins and is
/// cleared by a state reset.
#[derive(Debug, Clone)]
pub struct TimeSurface {
    width: usize,
    height: usize,
    /// `[2, H, W]`, channel 0 = ON; `None` = never fired.
    last: Vec<Option<i64>>,
}

impl TimeSurface {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            last: vec![None; 2 * width * height],
        }
    }

    pub fn reset(&mut self) {
        self.last.iter_mut().for_each(|v| *v = None);
    }

    /// Updates the memory with a bin's events, then evaluates
    /// `exp(-(t_ref - last) / tau)` (f64, stored f32; never fired = 0).
    pub fn update_and_render(&mut self, events: &[Event], t_ref: i64, tau_us: f64) -> Array3<f32> {
        let plane = self.width * self.height;
        for e in events {
            let (x, y) = (e.x as usize, e.y as usize);
            if x >= self.width || y >= self.height {
                continue;
            }
            let c = if e.p == 1 { 0 } else { 1 };
            self.last[c * plane + y * self.width + x] = Some(e.t);
        }
        let data: Vec<f32> = self
            .last
            .iter()
            .map(|l| match l {
                Some(t) => (-(t_ref.saturating_sub(*t) as f64) / tau_us).exp() as f32,
                None => 0.0,
            })
            .collect();
        Array3::from_shape_vec((2, self.height, self.width), data)
            .unwrap_or_else(|_| Array3::zeros((2, self.height, self.width)))
    }
}
