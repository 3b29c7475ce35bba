//! File formats that store events directly rather than as ROS messages: Prophesee RAW and DAT,
//! iniVation AEDAT 4 and HDF5 (the DSEC and MVSEC layouts). Each decoder is an [`EventStream`]:
//! it yields the one event stream of its file in bounded [`EventBatch`](super::EventBatch)es, in
//! file order, with the same [`Event`](super::Event) conventions as the ROS payload codecs.
//!
//! Memory: a decoder holds one batch of events plus the bytes it needs to make it (one AEDAT4
//! packet, one HDF5 chunk, a read buffer), never the whole file.

mod stream;

pub use stream::{EventStream, StreamDescription, MAX_BATCH_EVENTS};

pub mod aedat4;
pub mod hdf5;
pub mod prophesee;
