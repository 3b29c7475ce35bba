//! Decoded events and triggers (formats §9, representations §1).

/// The most CD events (and, apart, the most triggers) one batch of any reader holds: batches
/// are cut at this size even inside one message, AEDAT4 packet or HDF5 chunk, so a unit that
/// packs millions of events (a few KB of EVT3 vectors compress to megabytes of words) still
/// decodes in bounded memory. A payload decoder may overshoot by what one feed of
/// `PAYLOAD_FEED_BYTES` makes (at most 6 events a byte, EVT3's 12-event vectors).
pub const MAX_BATCH_EVENTS: usize = 1 << 16;

/// One change-detection (CD) event.
///
/// `t` is in microseconds in the convention of formats §9 (EVT3: sensor time with wraps; libcaer,
/// libcaer_cmp, mono: ROS time from `time_base`; dvs/prophesee arrays: `ts`). `x` is the column
/// and `y` the row, 0-based from the top-left; `p` is 1 for ON (brighter) and 0 for OFF.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Event {
    pub t: i64,
    pub x: u16,
    pub y: u16,
    pub p: u8,
}

/// An external trigger edge (EVT3 `EXT_TRIGGER`, or the `trigger` encoding). Kept apart from CD
/// events: triggers never reach the binner or the tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Trigger {
    pub t: i64,
    pub id: u16,
    pub rising: bool,
}

/// What a payload decoder writes into: the CD events and triggers of one message, and the CD
/// events it discarded for lying outside the sensor (formats §8.1, *Bounds*).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EventSink {
    pub events: Vec<Event>,
    pub triggers: Vec<Trigger>,
    pub dropped: u64,
    /// Time words the decoder did not believe (see [`EventBatch::time_jumps`]).
    pub time_jumps: u64,
}

impl EventSink {
    pub fn clear(&mut self) {
        self.events.clear();
        self.triggers.clear();
        self.dropped = 0;
        self.time_jumps = 0;
    }

    /// Pushes a CD event, or counts it as dropped if it lies outside `width` x `height`.
    #[inline(always)]
    pub fn push_checked(&mut self, t: i64, x: u32, y: u32, p: bool, width: u32, height: u32) {
        if x < width && y < height && x <= u16::MAX as u32 && y <= u16::MAX as u32 {
            self.events.push(Event {
                t,
                x: x as u16,
                y: y as u16,
                p: p as u8,
            });
        } else {
            self.dropped += 1;
        }
    }
}

/// The decoded content of one message of the selected topic, in stream order.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EventBatch {
    /// 0-based index of the message within its topic.
    pub message_index: u64,
    /// File offset of the Message record (inside a chunk: the Chunk record's offset).
    pub offset: u64,
    /// MCAP log time, ns.
    pub log_time_ns: u64,
    /// `header.stamp` in ns (ROS time the driver published the packet; never an event time).
    pub header_stamp_ns: i64,
    /// Sensor size declared by the message.
    pub width: u32,
    pub height: u32,
    pub events: Vec<Event>,
    pub triggers: Vec<Trigger>,
    /// CD events discarded by the decoder for being outside `width` x `height`.
    pub dropped: u64,
    /// Time words that jump where no camera's clock goes (an EVT3 TIME_HIGH far from the one
    /// before it): a single corrupt word must not shift every later time, so it is counted and
    /// reported rather than believed.
    pub time_jumps: u64,
}
