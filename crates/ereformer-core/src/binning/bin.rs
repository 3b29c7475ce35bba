//! One time window of events (representations §2.1, rule 5).

use crate::events::Event;

/// A window `[start_us, end_us)` and its accepted events in arrival order, with the counters
/// accumulated since the previous bin.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Bin {
    /// 0-based index among the bins emitted by this binner.
    pub index: u64,
    pub start_us: i64,
    pub end_us: i64,
    /// Reference time of the time surface: `end_us`, or the last event's `t` in count mode.
    pub t_ref_us: i64,
    pub events: Vec<Event>,
    /// Clear the recurrent state (and time-surface memory) before this bin.
    pub reset: bool,
    pub dropped_out_of_bounds: u64,
    pub dropped_backwards: u64,
    pub dropped_before_start: u64,
    pub dropped_after_end: u64,
    pub unbinned_after_last_stamp: u64,
    /// Events past [`super::binner::MAX_BIN_EVENTS`] in this bin, counted and not stored.
    pub dropped_over_capacity: u64,
}

impl Bin {
    pub fn is_empty(&self) -> bool {
        self.events.is_empty()
    }
}
