//! Bins to network input tensors (`docs/representations.md` §3–§4).
//!
//! Tensors are `ndarray::Array3<f32>` laid out `[C, H, W]`. [`TensorBuilder`] is stateful (the
//! time surface remembers across bins until a reset) and applies the optional crop, then the
//! optional resize, after building at full sensor size.

mod builder;
mod crop;
mod error;
mod frame;
mod histogram;
mod options;
mod representation;
mod time_surface;
mod voxel;

pub use builder::TensorBuilder;
pub use crop::{crop, resize_nearest, Crop};
pub use error::TensorsError;
pub use frame::build_frame;
pub use histogram::build_histogram;
pub use options::TensorOptions;
pub use representation::Representation;
pub use time_surface::TimeSurface;
pub use voxel::{build_voxel, normalize_voxel};
