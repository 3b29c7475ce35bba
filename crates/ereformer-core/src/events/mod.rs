//! Events in: recordings of every supported format to decoded event batches
//! (`docs/formats.md` describes each format and its time convention).
//!
//! Layers, bytes first. ROS message containers: [`mcap_reader`] (MCAP) and [`containers`] (ROS
//! 1 bags, rosbag2 folders) → [`cdr`] / [`ros1`] (serialization) → [`message`] (EventPacket /
//! EventArray fields) → [`codecs`] (payloads) → [`topic`] (per-topic decoder state and topic
//! selection) → [`reader::EventReader`]. Direct-event files: [`formats`] (Prophesee RAW and DAT,
//! AEDAT 4, HDF5). Both meet in [`recording::Recording`], the one entry point the rest of the
//! engine uses, and in [`info`] (what `ereformer info` reports).
//!
//! The input side end to end (recording → batches → 50 ms bins → cropped frames):
//!
//! ```
//! use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
//! use ereformer_core::events::{ReaderOptions, Recording};
//! use ereformer_core::tensors::{Crop, TensorBuilder, TensorOptions};
//! # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"),
//! #     "/../../../shared/fixtures/davis346_dvs_ros1.mcap"));
//! # if !path.exists() { return Ok(()); }
//! let mut reader = Recording::open(path, ReaderOptions::default())?;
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
pub mod containers;
mod error;
mod event;
pub mod formats;
pub mod info;
pub mod mcap_reader;
pub mod message;
mod reader;
pub mod recording;
pub mod ros1;
pub mod topic;

pub use codecs::{PacketContext, PayloadCodec, PayloadDecoder, PayloadEncoding};
pub use error::{
    DecodeError, EventsError, SUPPORTED_ENCODINGS, SUPPORTED_FORMATS, SUPPORTED_MESSAGE_ENCODINGS,
    SUPPORTED_TYPES,
};
pub use event::{Event, EventBatch, EventSink, Trigger, MAX_BATCH_EVENTS};
pub use info::{file_info, FileInfo, InfoOptions, InfoOutcome, TopicInfo};
pub use mcap_reader::{McapDecoder, McapEvent, McapOptions, McapReader, Warning};
pub use reader::{EventReader, ReaderOptions, ReaderStats};
pub use recording::{detect_format, Recording, RecordingFormat};
pub use topic::{TopicDecoder, TopicMeta};
