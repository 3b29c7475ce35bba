//! [`TensorBuilder`]: one tensor per bin, with crop and resize (representations §3, §4).

use ndarray::Array3;

use super::crop::{crop, resize_nearest};
use super::error::TensorsError;
use super::frame::build_frame;
use super::histogram::build_histogram;
use super::options::TensorOptions;
use super::representation::Representation;
use super::time_surface::TimeSurface;
use super::voxel::{build_voxel, normalize_voxel};
use crate::binning::Bin;

/// Builds the chosen representation for each bin. Stateful: the time surface keeps its memory
/// across bins until a bin with `reset` arrives (or [`TensorBuilder::reset`]).
///
/// ```
/// use ereformer_core::binning::Bin;
/// use ereformer_core::tensors::{TensorBuilder, TensorOptions};
/// let mut b = TensorBuilder::new("voxel:5".parse()?, (346, 260), TensorOptions {
///     crop: Some(ereformer_core::tensors::Crop::MVSEC), ..Default::default() })?;
/// assert_eq!(b.output_shape(), [5, 224, 224]);
/// let t = b.build(&Bin::default());
/// assert_eq!(t.shape(), &[5, 224, 224]);
/// # Ok::<(), ereformer_core::tensors::TensorsError>(())
/// ```
#[derive(Debug, Clone)]
pub struct TensorBuilder {
    repr: Representation,
    width: usize,
    height: usize,
    opts: TensorOptions,
    surface: Option<TimeSurface>,
}

impl TensorBuilder {
    /// `sensor` is `(width, height)`. The crop must fit the sensor.
    pub fn new(
        repr: Representation,
        sensor: (u32, u32),
        opts: TensorOptions,
    ) -> Result<Self, TensorsError> {
        let (width, height) = (sensor.0 as usize, sensor.1 as usize);
        if let Some(c) = &opts.crop {
            if c.row0 + c.height > height
                || c.col0 + c.width > width
                || c.height == 0
                || c.width == 0
            {
                return Err(TensorsError::CropOutOfSensor {
                    row0: c.row0,
                    row_end: c.row0 + c.height,
                    col0: c.col0,
                    col_end: c.col0 + c.width,
                    width,
                    height,
                });
            }
        }
        if let Some((h, w)) = opts.resize {
            if h == 0 || w == 0 {
                return Err(TensorsError::Option(format!("resize to {h}x{w}")));
            }
        }
        if opts.time_surface_tau_us.is_nan() || opts.time_surface_tau_us <= 0.0 {
            return Err(TensorsError::Option(format!(
                "time surface tau must be > 0 µs, got {}",
                opts.time_surface_tau_us
            )));
        }
        let surface =
            (repr == Representation::TimeSurface).then(|| TimeSurface::new(width, height));
        Ok(Self {
            repr,
            width,
            height,
            opts,
            surface,
        })
    }

    pub fn representation(&self) -> Representation {
        self.repr
    }

    /// `[C, H, W]` of the tensors [`Self::build`] returns (after crop and resize).
    pub fn output_shape(&self) -> [usize; 3] {
        let (mut h, mut w) = (self.height, self.width);
        if let Some(c) = &self.opts.crop {
            (h, w) = (c.height, c.width);
        }
        if let Some((rh, rw)) = self.opts.resize {
            (h, w) = (rh, rw);
        }
        [self.repr.channels(), h, w]
    }

    /// Clears the time-surface memory (a state reset).
    pub fn reset(&mut self) {
        if let Some(s) = self.surface.as_mut() {
            s.reset();
        }
    }

    /// The tensor of one bin (an empty bin gives the empty step of representations §2.2: zero
    /// voxel, zero histogram, white frame, decayed time surface).
    pub fn build(&mut self, bin: &Bin) -> Array3<f32> {
        let (w, h) = (self.width, self.height);
        let full = match self.repr {
            Representation::Frame => build_frame(&bin.events, w, h, self.opts.swap_colors),
            Representation::Histogram => build_histogram(
                &bin.events,
                w,
                h,
                self.opts.histogram_clip,
                self.opts.histogram_normalize,
            ),
            Representation::Voxel { bins } => {
                // Normalised at full sensor size, then cropped: the reference normalises the
                // loaded full-size grid before its crop (representations §3.3, §4).
                let mut v = build_voxel(&bin.events, bins, w, h);
                if self.opts.normalize_voxel {
                    normalize_voxel(&mut v);
                }
                v
            }
            Representation::TimeSurface => {
                let tau = self.opts.time_surface_tau_us;
                let s = self.surface.get_or_insert_with(|| TimeSurface::new(w, h));
                if bin.reset {
                    s.reset();
                }
                s.update_and_render(&bin.events, bin.t_ref_us, tau)
            }
        };
        let cropped = match &self.opts.crop {
            Some(c) => crop(&full, c),
            None => full,
        };
        match self.opts.resize {
            Some((rh, rw)) if (rh, rw) != (cropped.dim().1, cropped.dim().2) => {
                resize_nearest(&cropped, rh, rw)
            }
            _ => cropped,
        }
    }
}
