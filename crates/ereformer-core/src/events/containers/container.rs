//! The interface every message container implements.

use std::path::Path;

use crate::events::error::EventsError;
use crate::events::mcap_reader::{McapItem, Warning};
use crate::events::topic::TopicCandidate;

/// A recording of serialized ROS messages, read front to back in time order.
///
/// Before the first message of a channel it yields that channel's [`McapItem::Schema`] and
/// [`McapItem::Channel`] (ids are the container's own: a bag's connection id, a rosbag2 topic
/// id). A [`MessageRecord`](crate::events::mcap_reader::MessageRecord)'s `log_time` is the container's
/// receive time in ns, `publish_time` the same where the container has no other, `offset` the
/// file offset of the record that holds it (a bag's chunk record; a sqlite row id for
/// rosbag2 `.db3`), and `data` the message bytes as serialized (`ros1` or `cdr`).
pub trait MessageContainer: Send {
    /// The next schema, channel or message; `Ok(None)` at the end (after a [`Warning::Truncated`]
    /// where the file is cut off).
    fn next_item(&mut self) -> Result<Option<McapItem>, EventsError>;

    /// Every topic with its type, encodings and message count, from the container's index
    /// (a bag's connection and chunk-info records, rosbag2's metadata or tables) without
    /// decoding messages. The count is `None` where the container does not record it.
    fn topics(&mut self) -> Result<Vec<TopicCandidate>, EventsError>;

    /// The path used in messages (the bag file, the rosbag2 folder).
    fn file(&self) -> &Path;

    /// Recoveries since the last call.
    fn take_warnings(&mut self) -> Vec<Warning>;

    /// Damaged chunks skipped in lenient mode.
    fn skipped_chunks(&self) -> u64 {
        0
    }

    /// Bytes held now (a decompressed chunk, a row).
    fn buffered_bytes(&self) -> usize {
        0
    }

    /// The largest [`Self::buffered_bytes`] so far.
    fn peak_buffered_bytes(&self) -> usize {
        0
    }
}
