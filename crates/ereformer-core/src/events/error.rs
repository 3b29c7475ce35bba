//! The one error type of the events layer (formats §6.4, §6.5, §7, §8).
//!
//! Every variant carries where it happened (file, offset, topic) and the numbers involved, so a
//! user can find the offending record with a hex dump. [`EventsError::kind`] gives a stable
//! machine-readable name; the names match the `error` field of `shared/fixtures/EXPECTED.json`.

use std::path::PathBuf;

/// Supported message types, as listed in errors (formats §6.5).
pub const SUPPORTED_TYPES: &str =
    "event_camera_msgs/EventPacket (event_camera_msgs/msg/EventPacket), \
event_array_msgs/EventArray (event_array_msgs/msg/EventArray), dvs_msgs/EventArray \
(dvs_msgs/msg/EventArray), prophesee_event_msgs/EventArray (prophesee_event_msgs/msg/EventArray)";

/// Supported payload encodings of `EventPacket.encoding` (formats §7.3).
pub const SUPPORTED_ENCODINGS: &str = "evt3, libcaer_cmp, libcaer, mono, trigger";

/// The recording formats [`crate::events::open_recording`] detects, as listed in errors.
pub const SUPPORTED_FORMATS: &str = "MCAP, rosbag2 folders (sqlite3 .db3 or split MCAP), ROS 1 \
bag 2.0, Prophesee RAW (EVT 2.0, 2.1, 3.0) and DAT, iniVation AEDAT 4, HDF5 (DSEC and MVSEC layouts)";

/// The widest sensor side the engine accepts. The largest event sensors built are 1280 x 960;
/// 8192 leaves room for any of them while refusing a corrupt or hostile size before anything
/// is allocated from it.
pub const MAX_SENSOR_SIDE: u32 = 8192;

/// The most pixels a sensor may have (4096 x 4096): a frame of f32 per channel is 64 MiB.
pub const MAX_SENSOR_PIXELS: u64 = 1 << 24;

/// Supported channel message encodings (formats §6.5).
pub const SUPPORTED_MESSAGE_ENCODINGS: &str = "cdr, ros1";

#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{file}: not an MCAP file (bad magic at offset {offset})")]
    BadMagic { file: PathBuf, offset: u64 },

    #[error(
        "{file}: record (opcode {opcode:#04x}) at offset {offset} declares length {length}, \
         but only {available} bytes remain before {limit}"
    )]
    RecordLengthOutOfBounds {
        file: PathBuf,
        offset: u64,
        opcode: u8,
        length: u64,
        available: u64,
        limit: &'static str,
    },

    #[error("{file}: record (opcode {opcode:#04x}) at offset {offset} is malformed: {reason}")]
    BadRecord {
        file: PathBuf,
        offset: u64,
        opcode: u8,
        reason: String,
    },

    #[error(
        "{file}: chunk at offset {offset} declares uncompressed_size {declared} bytes, over the \
         limit of {limit} bytes"
    )]
    ChunkTooLarge {
        file: PathBuf,
        offset: u64,
        declared: u64,
        limit: u64,
    },

    #[error("{file}: chunk at offset {offset} uses unsupported compression {compression:?} (supported: \"\", zstd, lz4)")]
    UnsupportedCompression {
        file: PathBuf,
        offset: u64,
        compression: String,
    },

    #[error("{file}: chunk at offset {offset} cannot be decompressed ({compression}): {reason}")]
    ChunkDecompression {
        file: PathBuf,
        offset: u64,
        compression: String,
        reason: String,
    },

    #[error(
        "{file}: chunk at offset {offset} failed its CRC check (stored {stored:#010x}, computed \
         {computed:#010x})"
    )]
    ChunkCrc {
        file: PathBuf,
        offset: u64,
        stored: u32,
        computed: u32,
    },

    #[error("{file}: chunk at offset {offset} holds a corrupt record: {reason}")]
    ChunkRecords {
        file: PathBuf,
        offset: u64,
        reason: String,
    },

    #[error("{file}: topic {topic:?} has schema {schema:?}, which is not an event type; supported: {SUPPORTED_TYPES}")]
    UnsupportedSchema {
        file: PathBuf,
        topic: String,
        schema: String,
    },

    #[error("{file}: no event topic found (topics: {topics}); supported types: {SUPPORTED_TYPES}")]
    NoEventTopic { file: PathBuf, topics: String },

    #[error("{file}: topic {topic:?} not found; event topics: {candidates}")]
    TopicNotFound {
        file: PathBuf,
        topic: String,
        candidates: String,
    },

    #[error("{file}: several event topics, choose one with --topic: {candidates}")]
    AmbiguousTopic { file: PathBuf, candidates: String },

    #[error(
        "{file}: topic {topic:?} uses message encoding {encoding:?}; supported: \
         {SUPPORTED_MESSAGE_ENCODINGS}"
    )]
    UnsupportedMessageEncoding {
        file: PathBuf,
        topic: String,
        encoding: String,
    },

    #[error(
        "{file}: topic {topic:?}, message at offset {offset}: payload encoding {encoding:?} is \
         not supported; supported: {SUPPORTED_ENCODINGS}"
    )]
    UnsupportedEncoding {
        file: PathBuf,
        topic: String,
        offset: u64,
        encoding: String,
    },

    #[error(
        "{file}: topic {topic:?}, message at offset {offset}: big-endian event payloads \
         (is_bigendian = true) are not supported"
    )]
    BigEndian {
        file: PathBuf,
        topic: String,
        offset: u64,
    },

    #[error("{file}: topic {topic:?}, message at offset {offset}: {source}")]
    Message {
        file: PathBuf,
        topic: String,
        offset: u64,
        #[source]
        source: DecodeError,
    },

    /// A stated sensor size beyond [`MAX_SENSOR_SIDE`] or [`MAX_SENSOR_PIXELS`].
    #[error(
        "{file}: topic {topic:?}, offset {offset}: a {width}x{height} sensor is beyond the engine's \
         limit ({MAX_SENSOR_SIDE} pixels a side, {MAX_SENSOR_PIXELS} in all): the size is corrupt"
    )]
    SensorTooLarge {
        file: PathBuf,
        topic: String,
        offset: u64,
        width: u32,
        height: u32,
    },

    /// The file's content matches none of the formats the engine reads.
    #[error(
        "{file}: not a recording this engine reads ({reason}); formats read: {SUPPORTED_FORMATS}"
    )]
    UnknownFormat { file: PathBuf, reason: String },

    /// Damage or an unsupported variant inside a non-MCAP format (a RAW header, an AEDAT4
    /// packet, a bag record, an HDF5 object...). `kind` is the stable name [`Self::kind`]
    /// returns; `offset` is the file offset of the offending structure.
    #[error("{file}: {format}, offset {offset}: {message}")]
    Format {
        file: PathBuf,
        format: &'static str,
        kind: &'static str,
        offset: u64,
        message: String,
    },
}

/// A message or payload that cannot be decoded. Carries byte positions inside the message;
/// [`EventsError::Message`] adds the file, topic and offset.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("message ends at byte {len} but field {field} needs {need} bytes at byte {at}")]
    Truncated {
        field: &'static str,
        at: usize,
        need: usize,
        len: usize,
    },
    #[error("CDR encapsulation {kind:#06x} is not plain little-endian CDR (0x0001){hint}")]
    CdrEncapsulation { kind: u16, hint: &'static str },
    #[error("field {field} at byte {at}: {reason}")]
    Invalid {
        field: &'static str,
        at: usize,
        reason: String,
    },
    #[error("{encoding} payload: reserved word type {word_type:#x} at payload byte {at} (corrupt payload)")]
    ReservedWord {
        encoding: &'static str,
        word_type: u16,
        at: usize,
    },
}

impl EventsError {
    /// Stable name of the failure, as in EXPECTED.json's `error` field.
    pub fn kind(&self) -> &'static str {
        match self {
            EventsError::Io { .. } => "io",
            EventsError::BadMagic { .. } => "bad_magic",
            EventsError::RecordLengthOutOfBounds { .. } => "record_length_out_of_bounds",
            EventsError::BadRecord { .. } => "bad_record",
            EventsError::ChunkTooLarge { .. } => "chunk_uncompressed_size_out_of_bounds",
            EventsError::UnsupportedCompression { .. } => "unsupported_compression",
            EventsError::ChunkDecompression { .. } => "chunk_decompression_failed",
            EventsError::ChunkCrc { .. } => "chunk_crc_mismatch",
            EventsError::ChunkRecords { .. } => "chunk_corrupt_records",
            EventsError::UnsupportedSchema { .. } | EventsError::NoEventTopic { .. } => {
                "unsupported_schema"
            }
            EventsError::TopicNotFound { .. } => "topic_not_found",
            EventsError::AmbiguousTopic { .. } => "ambiguous_topic",
            EventsError::UnsupportedMessageEncoding { .. } => "unsupported_message_encoding",
            EventsError::UnsupportedEncoding { .. } => "unsupported_encoding",
            EventsError::BigEndian { .. } => "big_endian",
            EventsError::Message { .. } => "corrupt_message",
            EventsError::UnknownFormat { .. } => "unknown_format",
            EventsError::SensorTooLarge { .. } => "sensor_too_large",
            EventsError::Format { kind, .. } => kind,
        }
    }

    /// File offset of the offending record (the Chunk record's opcode byte for chunk errors).
    pub fn offset(&self) -> Option<u64> {
        match self {
            EventsError::BadMagic { offset, .. }
            | EventsError::RecordLengthOutOfBounds { offset, .. }
            | EventsError::BadRecord { offset, .. }
            | EventsError::ChunkTooLarge { offset, .. }
            | EventsError::UnsupportedCompression { offset, .. }
            | EventsError::ChunkDecompression { offset, .. }
            | EventsError::ChunkCrc { offset, .. }
            | EventsError::ChunkRecords { offset, .. }
            | EventsError::UnsupportedEncoding { offset, .. }
            | EventsError::BigEndian { offset, .. }
            | EventsError::Message { offset, .. }
            | EventsError::SensorTooLarge { offset, .. }
            | EventsError::Format { offset, .. } => Some(*offset),
            _ => None,
        }
    }

    /// Whether a lenient reader may skip the chunk this error is about and go on.
    pub fn is_skippable_chunk_error(&self) -> bool {
        matches!(
            self,
            EventsError::ChunkDecompression { .. }
                | EventsError::ChunkCrc { .. }
                | EventsError::ChunkRecords { .. }
                | EventsError::ChunkTooLarge { .. }
                | EventsError::UnsupportedCompression { .. }
        )
    }
}
