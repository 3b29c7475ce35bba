//! The interface every direct-event file decoder implements.
//!
//! Memory: a decoder holds one batch of events plus the bytes it needs to make it (one AEDAT4
//! packet, one HDF5 chunk, a read buffer), never the whole file.

use crate::events::error::EventsError;
use crate::events::event::EventBatch;
use crate::events::mcap_reader::Warning;

pub use crate::events::event::MAX_BATCH_EVENTS;

/// What a file states about its event stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamDescription {
    /// Stable name of the file format: `prophesee_raw`, `prophesee_dat`, `aedat4`,
    /// `hdf5_dsec`, `hdf5_mvsec`.
    pub format: &'static str,
    /// Payload encoding where the format has several (`evt2`, `evt21`, `evt3`), else `None`.
    pub encoding: Option<&'static str>,
    /// Sensor size as the file states it; `None` where it does not (old RAW headers, DSEC,
    /// MVSEC): the caller then supplies one or derives it from the events.
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// The stream's name inside the file where it has one (an AEDAT4 stream's name, an HDF5
    /// dataset path); the `topic` of `info` stays null for these single-stream files.
    pub stream: Option<String>,
}

/// One event stream of a file, decoded in bounded batches.
///
/// Every [`EventBatch`] it returns has `message_index` = the batch's index from 0, `offset` = the
/// file offset of the first byte the batch was decoded from (a RAW word, an AEDAT4 packet
/// header, an HDF5 chunk), `log_time_ns` and `header_stamp_ns` = 0, `width`/`height` = the stated
/// sensor size (0 where none is stated), the CD events and triggers in file order, and `dropped`
/// = CD events outside the stated size (counted, not returned; see `EventSink::push_checked`).
pub trait EventStream: Send {
    fn description(&self) -> &StreamDescription;

    /// The next batch of at most [`MAX_BATCH_EVENTS`] CD events (and the triggers among them);
    /// `Ok(None)` at the end. After an error the stream is finished.
    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError>;

    /// What the decoder recovered from since the last call (a cut-off end, skipped packets).
    fn take_warnings(&mut self) -> Vec<Warning>;

    /// Moves to the first event at or after `t_us` where the file has a time index (DSEC's
    /// `ms_to_idx`), and returns whether it did; the caller still filters by time, so a
    /// decoder without an index returns `Ok(false)` and changes nothing.
    fn seek_to_time(&mut self, _t_us: i64) -> Result<bool, EventsError> {
        Ok(false)
    }

    /// Units of the file that hold no events and were skipped, counted by kind (AEDAT4 frames,
    /// IMU and other streams' packets), for `info`.
    fn skipped(&self) -> Vec<(String, u64)> {
        Vec::new()
    }
}
