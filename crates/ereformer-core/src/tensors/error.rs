//! Errors of the tensors layer.

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorsError {
    #[error("unknown representation {given:?}; expected frame, histogram, voxel, voxel:B (B >= 1) or time_surface")]
    UnknownRepresentation { given: String },
    #[error(
        "crop rows {row0}..{row_end}, cols {col0}..{col_end} does not fit the {width}x{height} sensor"
    )]
    CropOutOfSensor {
        row0: usize,
        row_end: usize,
        col0: usize,
        col_end: usize,
        width: usize,
        height: usize,
    },
    #[error("tensor option: {0}")]
    Option(String),
}
