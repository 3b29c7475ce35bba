//! Events in: MCAP recordings to decoded event batches (spec `shared/specs/event-formats.md`).
//!
//! Layers, bytes first: [`mcap_reader`] (container, §1) → [`cdr`] / [`ros1`] (serialization,
//! §2) → [`message`] (EventPacket / EventArray fields, §2.3–2.4) → [`codecs`] (payloads, §3)
//! → [`topic`] (per-topic decoder state and topic selection) → [`reader::EventReader`]
//! (what the rest of the engine uses) and [`info`] (what `ereformer info` reports).
//!
//! The input side end to end (recording → batches → 50 ms bins → cropped frames):
//!
//! ```
//! use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
//! use ereformer_core::events::{EventReader, ReaderOptions};
//! use ereformer_core::tensors::{Crop, TensorBuilder, TensorOptions};
//! # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"),
//! #     "/../../../shared/fixtures/davis346_dvs_ros1.mcap"));
//! # if !path.exists() { return Ok(()); }
//! let mut reader = EventReader::open(path, ReaderOptions::default())?;
//! let sensor = reader.sensor_size()?.expect("a message with a sensor size");
//! let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, sensor);
//! let opts = TensorOptions { crop: Some(Crop::MVSEC), ..Default::default() };
//! let mut frames = TensorBuilder::new("frame".parse()?, sensor, opts)?;
//! for bin in Binner::new(reader, cfg)? {
//!     let bin = bin?;
//!     if bin.reset { /* clear the recurrent state */ }
//!     let input = frames.build(&bin); // ndarray::Array3<f32>, [3, 224, 224]
//!     assert_eq!(input.shape(), &[3, 224, 224]);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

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
