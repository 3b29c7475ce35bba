//! Errors of the binning layer.

use crate::events::EventsError;

#[derive(Debug, thiserror::Error)]
pub enum BinningError {
    #[error("binning config: {0}")]
    Config(String),
    #[error("end stamps must be strictly increasing: stamp {index} ({value} µs) is not after {previous} µs")]
    StampsNotIncreasing {
        index: usize,
        value: i64,
        previous: i64,
    },
    #[error(transparent)]
    Events(#[from] EventsError),
}
