//! MCAP output, ROS 2 profile: `sensor_msgs/msg/Image` depth (REP 118: `32FC1` metres,
//! little-endian, `step = 4·width`; or `16UC1` millimetres with 0 = no depth), CDR-encoded
//! ([`crate::depth::image_msg`]), optionally with an `rgb8` colour-mapped preview topic.
//! The mcap crate's writer does the chunking (zstd), message indexes and summary, so viewers
//! can seek.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use ::mcap::records::{MessageHeader, Metadata};
use ::mcap::{Compression, WriteOptions, Writer};

use super::preview::{compose, PreviewStyle};
use super::{
    check_shapes, check_units, metres_to_millimetres, Completion, DepthFrame, DepthUnits,
    DepthWriter, OutputConfig, OutputError, OutputFormat, Progress, Summary,
};
use crate::atomic::PartialFile;
use crate::depth::image_msg::{encode_cdr, ImageMsg, IMAGE_ROS2MSG, IMAGE_SCHEMA_NAME};

/// Writes depth frames as ROS 2 image messages into one MCAP file.
pub struct McapDepthWriter {
    // Field order matters on drop: the mcap writer (which finalises into the temporary on
    // drop) goes before the temporary's path, which deletes it.
    writer: Writer<BufWriter<File>>,
    partial: PartialFile,
    config: OutputConfig,
    units: DepthUnits,
    depth_channel: u16,
    preview_channel: Option<u16>,
    progress: Progress,
    /// The `ereformer_depth` metadata, completed on close.
    metadata: BTreeMap<String, String>,
}

impl McapDepthWriter {
    pub fn create(config: &OutputConfig) -> Result<Self, OutputError> {
        let units = check_units(config, &[DepthUnits::Metres, DepthUnits::Millimetres])?;
        let (mut writer, partial) = create_mcap(&config.path, config.force, "ros2")?;
        let err = |source| OutputError::Mcap {
            path: config.path.clone(),
            source,
        };
        // The `ereformer_depth` metadata record is written on close, after the messages, so it
        // can say whether they are the whole job.
        let n = config.normalization;
        let metadata: BTreeMap<String, String> = [
            ("topic", config.topic.clone()),
            (
                "encoding",
                match units {
                    DepthUnits::Millimetres => "16UC1",
                    _ => "32FC1",
                }
                .to_owned(),
            ),
            ("clip_distance", n.clip_distance.to_string()),
            ("reg_factor", n.reg_factor.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect();
        let schema = writer
            .add_schema(IMAGE_SCHEMA_NAME, "ros2msg", IMAGE_ROS2MSG.as_bytes())
            .map_err(err)?;
        let depth_channel = writer
            .add_channel(schema, &config.topic, "cdr", &BTreeMap::new())
            .map_err(err)?;
        let preview_channel = if config.preview {
            Some(
                writer
                    .add_channel(schema, &config.preview_topic(), "cdr", &BTreeMap::new())
                    .map_err(err)?,
            )
        } else {
            None
        };
        Ok(Self {
            writer,
            partial,
            config: config.clone(),
            units,
            depth_channel,
            preview_channel,
            progress: Progress::default(),
            metadata,
        })
    }

    fn err(&self, source: ::mcap::McapError) -> OutputError {
        OutputError::Mcap {
            path: self.config.path.clone(),
            source,
        }
    }

    fn put(
        &mut self,
        channel: u16,
        frame: &DepthFrame,
        msg: &ImageMsg<'_>,
    ) -> Result<(), OutputError> {
        let header = MessageHeader {
            channel_id: channel,
            // Wraps after 2^32 frames, which the MCAP spec allows for sequence numbers.
            sequence: frame.index as u32,
            log_time: frame.stamp_ns,
            publish_time: frame.stamp_ns,
        };
        let data = encode_cdr(msg);
        self.writer
            .write_to_known_channel(&header, &data)
            .map_err(|e| self.err(e))
    }
}

/// The depth payload of a frame: `32FC1` little-endian metres or `16UC1` millimetres.
pub fn depth_image<'a>(frame: &DepthFrame, units: DepthUnits, frame_id: &str) -> ImageMsg<'a> {
    let (h, w) = frame.dims();
    let (encoding, bpp, data): (&str, usize, Vec<u8>) = match units {
        DepthUnits::Millimetres => (
            "16UC1",
            2,
            frame
                .depth_m
                .iter()
                .flat_map(|&d| metres_to_millimetres(d).to_le_bytes())
                .collect(),
        ),
        _ => (
            "32FC1",
            4,
            frame.depth_m.iter().flat_map(|d| d.to_le_bytes()).collect(),
        ),
    };
    ImageMsg {
        stamp_ns: frame.stamp_ns,
        frame_id: frame_id.to_owned(),
        height: h as u32,
        width: w as u32,
        encoding: encoding.to_owned(),
        is_bigendian: false,
        step: (w * bpp) as u32,
        data: Cow::Owned(data),
    }
}

impl DepthWriter for McapDepthWriter {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError> {
        check_shapes(frame)?;
        let msg = depth_image(frame, self.units, &self.config.frame_id);
        self.put(self.depth_channel, frame, &msg)?;
        if let Some(channel) = self.preview_channel {
            let style: PreviewStyle = self.config.preview_style;
            let img = compose(frame, &style, self.config.side_by_side);
            let msg = ImageMsg {
                stamp_ns: frame.stamp_ns,
                frame_id: self.config.frame_id.clone(),
                height: img.height as u32,
                width: img.width as u32,
                encoding: "rgb8".to_owned(),
                is_bigendian: false,
                step: (img.width * 3) as u32,
                data: Cow::Owned(img.data),
            };
            self.put(channel, frame, &msg)?;
        }
        self.progress.record(frame);
        Ok(())
    }

    fn close(self, completion: &Completion) -> Result<Summary, OutputError> {
        let McapDepthWriter {
            mut writer,
            partial,
            progress,
            config,
            mut metadata,
            ..
        } = self;
        let complete = *completion == Completion::Complete;
        metadata.insert("complete".to_owned(), complete.to_string());
        metadata.insert("frames".to_owned(), progress.frames().to_string());
        if let Completion::Incomplete { error } = completion {
            metadata.insert("error".to_owned(), error.clone());
        }
        writer
            .write_metadata(&Metadata {
                name: "ereformer_depth".to_owned(),
                metadata,
            })
            .map_err(|source| OutputError::Mcap {
                path: config.path.clone(),
                source,
            })?;
        let path = commit_mcap(writer, partial, &config.path)?;
        Ok(progress.summary(path, OutputFormat::Mcap, completion))
    }
}

/// Opens `path` for an MCAP file written atomically (see [`crate::atomic`]): zstd chunks,
/// message indexes and a summary, so viewers can seek.
pub(crate) fn create_mcap(
    path: &Path,
    force: bool,
    profile: &str,
) -> Result<(Writer<BufWriter<File>>, PartialFile), OutputError> {
    let (file, partial) = PartialFile::create(path, force)?;
    let options = WriteOptions::new()
        .profile(profile)
        .library(format!("ereformer {}", env!("CARGO_PKG_VERSION")))
        .compression(Some(Compression::Zstd))
        // Single-threaded zstd: one code path, and the output cannot depend on the machine.
        .compression_threads(0);
    let writer = options
        .create(BufWriter::new(file))
        .map_err(|source| OutputError::Mcap {
            path: path.to_owned(),
            source,
        })?;
    Ok((writer, partial))
}

/// Writes the summary, flushes and syncs the file, and renames it onto `path`.
pub(crate) fn commit_mcap(
    mut writer: Writer<BufWriter<File>>,
    partial: PartialFile,
    path: &Path,
) -> Result<std::path::PathBuf, OutputError> {
    writer.finish().map_err(|source| OutputError::Mcap {
        path: path.to_owned(),
        source,
    })?;
    let io = |source| OutputError::Io {
        path: path.to_owned(),
        source,
    };
    let mut buffered = writer.into_inner();
    buffered.flush().map_err(io)?;
    let file = buffered.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)?;
    drop(file);
    Ok(partial.commit()?)
}
