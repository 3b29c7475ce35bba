//! Events in: MCAP recordings to decoded event batches (spec `shared/specs/event-formats.md`).
//!
//! Layers, bytes first: [`mcap_reader`] (container, §1) → [`cdr`] / [`ros1`] (serialization,
//! §2) → [`message`] (EventPacket / EventArray fields, §2.3–2.4) → [`codecs`] (payloads, §3)
//! → [`topic`] (per-topic decoder state and topic selection) → [`reader::EventReader`]
//! (what the rest of the engine uses) and [`info`] (what `ereformer info` reports).

pub mod cdr;
pub mod codecs;
mod error;
mod event;
pub mod info;
pub mod mcap_reader;
pub mod message;
mod reader;
pub mod ros1;
pub mod topic;

pub use codecs::{PacketContext, PayloadCodec, PayloadDecoder, PayloadEncoding};
pub use error::{
    DecodeError, EventsError, SUPPORTED_ENCODINGS, SUPPORTED_MESSAGE_ENCODINGS, SUPPORTED_TYPES,
};
pub use event::{Event, EventBatch, EventSink, Trigger};
pub use info::{file_info, FileInfo, InfoOptions, InfoOutcome, TopicInfo};
pub use mcap_reader::{McapDecoder, McapEvent, McapOptions, McapReader, Warning};
pub use reader::{EventReader, ReaderOptions, ReaderStats};
pub use topic::{TopicDecoder, TopicMeta};
