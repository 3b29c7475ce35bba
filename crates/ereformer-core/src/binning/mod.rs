//! Events to time windows (`docs/representations.md` §2, an engine rule: the reference has no
//! streaming binner).
//!
//! [`Binner`] is an iterator over [`Bin`]s fed by an iterator of event batches, so a recording of
//! any length streams through in constant memory. Bounds, backward time and long gaps follow the
//! rules of representations §2.1; a state reset (clock restart, long gap, start of stream) is
//! signalled by [`Bin::reset`] on the first bin after it.

mod bin;
mod binner;
mod config;
mod error;

pub use bin::Bin;
pub use binner::{Binner, BinnerStats, MAX_BIN_EVENTS};
pub use config::{BinningConfig, BinningMode};
pub use error::BinningError;
