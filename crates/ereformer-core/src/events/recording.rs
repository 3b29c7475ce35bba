//! The one way in: [`Recording::open`] takes any recording a user holds — a file or a rosbag2
//! folder — detects its format from its content, and yields one event stream in the same
//! [`EventBatch`]es whatever the container.
//!
//! Two families sit behind it. Message containers (MCAP, ROS 1 bags, rosbag2 folders) carry
//! serialized ROS event messages: they go through [`EventReader`], which selects the topic and
//! decodes payloads the same way for all of them. Direct formats (Prophesee RAW and DAT, AEDAT
//! 4, HDF5) store events themselves: their decoders are [`EventStream`]s, wrapped here with the
//! same counters, warnings and sensor-size rules.
//!
//! Detection reads the first bytes (magic numbers, the `%` header of Prophesee files, the
//! HDF5 signature) or, for a folder, its `metadata.yaml`; the extension is used only to give a
//! file that matches nothing the error of the format its name claims.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use super::codecs::PayloadEncoding;
use super::containers::{ros1_bag::Ros1Bag, rosbag2::Rosbag2, MessageContainer};
use super::error::EventsError;
use super::event::EventBatch;
use super::formats::{aedat4, hdf5, prophesee, EventStream, StreamDescription};
use super::mcap_reader::Warning;
use super::reader::{EventReader, ReaderOptions, ReaderStats};
use super::topic::TopicMeta;

/// The formats [`Recording::open`] reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordingFormat {
    Mcap,
    /// A rosbag2 folder (`metadata.yaml` with sqlite3 `.db3` or MCAP files), or a lone `.db3`.
    Rosbag2,
    /// ROS 1 bag 2.0.
    Ros1Bag,
    /// Prophesee RAW (EVT 2.0, 2.1, 3.0).
    PropheseeRaw,
    /// Prophesee DAT (CD events).
    PropheseeDat,
    /// iniVation AEDAT 4.0.
    Aedat4,
    /// HDF5 in the DSEC or MVSEC layout.
    Hdf5,
}

impl RecordingFormat {
    /// The name `info` reports.
    pub fn name(self) -> &'static str {
        match self {
            RecordingFormat::Mcap => "mcap",
            RecordingFormat::Rosbag2 => "rosbag2",
            RecordingFormat::Ros1Bag => "ros1_bag",
            RecordingFormat::PropheseeRaw => "prophesee_raw",
            RecordingFormat::PropheseeDat => "prophesee_dat",
            RecordingFormat::Aedat4 => "aedat4",
            RecordingFormat::Hdf5 => "hdf5",
        }
    }

    /// Whether the format carries ROS messages (and so topics) rather than events directly.
    pub fn has_topics(self) -> bool {
        matches!(
            self,
            RecordingFormat::Mcap | RecordingFormat::Rosbag2 | RecordingFormat::Ros1Bag
        )
    }
}

/// How many leading bytes detection looks at (a Prophesee header is a few hundred bytes; the
/// HDF5 signature may sit after a 512-byte user block).
const SNIFF_BYTES: usize = 4096;

/// Tells the format of `path` from its content.
pub fn detect_format(path: &Path) -> Result<RecordingFormat, EventsError> {
    let io = |source| EventsError::Io {
        file: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if meta.is_dir() {
        if path.join("metadata.yaml").is_file() {
            return Ok(RecordingFormat::Rosbag2);
        }
        return Err(EventsError::UnknownFormat {
            file: path.to_path_buf(),
            reason: "a folder without the metadata.yaml of a rosbag2 recording".into(),
        });
    }
    let mut head = Vec::with_capacity(SNIFF_BYTES);
    File::open(path)
        .map_err(io)?
        .take(SNIFF_BYTES as u64)
        .read_to_end(&mut head)
        .map_err(io)?;
    if let Some(format) = sniff(&head) {
        return Ok(format);
    }
    // Nothing matched: a file named like a known format gets that reader's own error (a
    // damaged MCAP's bad magic, with its offset), anything else a list of what is read.
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("mcap") => Ok(RecordingFormat::Mcap),
        _ if head.is_empty() => Err(EventsError::UnknownFormat {
            file: path.to_path_buf(),
            reason: "the file is empty".into(),
        }),
        _ => Err(EventsError::UnknownFormat {
            file: path.to_path_buf(),
            reason: format!(
                "it starts with the bytes {}",
                head.iter()
                    .take(8)
                    .map(|b| format!("{b:02x}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            ),
        }),
    }
}

/// The format whose signature `head` (a file's first bytes) carries, if any.
pub fn sniff(head: &[u8]) -> Option<RecordingFormat> {
    if head.starts_with(super::mcap_reader::MAGIC) {
        Some(RecordingFormat::Mcap)
    } else if Ros1Bag::sniff(head) {
        Some(RecordingFormat::Ros1Bag)
    } else if Rosbag2::sniff_db3(head) {
        Some(RecordingFormat::Rosbag2)
    } else if aedat4::sniff(head) {
        Some(RecordingFormat::Aedat4)
    } else if hdf5::sniff(head) {
        Some(RecordingFormat::Hdf5)
    } else {
        match prophesee::sniff(head)? {
            prophesee::PropheseeFile::Raw => Some(RecordingFormat::PropheseeRaw),
            prophesee::PropheseeFile::Dat => Some(RecordingFormat::PropheseeDat),
        }
    }
}

/// Opens the message container of a ROS 1 bag or rosbag2 recording.
pub fn open_container(
    path: &Path,
    format: RecordingFormat,
    lenient: bool,
) -> Result<Box<dyn MessageContainer>, EventsError> {
    match format {
        RecordingFormat::Ros1Bag => Ok(Box::new(Ros1Bag::open(path, lenient)?)),
        RecordingFormat::Rosbag2 => Ok(Box::new(Rosbag2::open(path, lenient)?)),
        other => Err(EventsError::UnknownFormat {
            file: path.to_path_buf(),
            reason: format!("{} is not a message container", other.name()),
        }),
    }
}

/// Opens the event stream of a direct-event file. `stream` names the stream where a file has
/// several (an AEDAT4 stream, an MVSEC camera `davis/right`).
pub fn open_stream(
    path: &Path,
    format: RecordingFormat,
    stream: Option<&str>,
) -> Result<Box<dyn EventStream>, EventsError> {
    match format {
        RecordingFormat::PropheseeRaw => Ok(Box::new(prophesee::open_raw(path)?)),
        RecordingFormat::PropheseeDat => Ok(Box::new(prophesee::open_dat(path)?)),
        RecordingFormat::Aedat4 => Ok(Box::new(aedat4::Aedat4Stream::open(path, stream)?)),
        RecordingFormat::Hdf5 => hdf5::open_events(path, stream),
        other => Err(EventsError::UnknownFormat {
            file: path.to_path_buf(),
            reason: format!("{} stores ROS messages, not events", other.name()),
        }),
    }
}

type FileReader = EventReader<BufReader<File>>;

/// One event stream of a recording in any supported format.
///
/// ```
/// use ereformer_core::events::{ReaderOptions, Recording, RecordingFormat};
/// # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"),
/// #     "/../../../shared/fixtures/formats/cd_vga.dat"));
/// # if !path.exists() { return Ok(()); }
/// let mut rec = Recording::open(path, ReaderOptions::default())?;
/// assert_eq!(rec.format(), RecordingFormat::PropheseeDat);
/// assert_eq!(rec.sensor_size()?, Some((640, 480)));
/// let events: usize = rec.by_ref().map(|b| b.map(|b| b.events.len())).sum::<Result<_, _>>()?;
/// assert_eq!(events, 65_998);
/// # Ok::<(), ereformer_core::events::EventsError>(())
/// ```
pub struct Recording {
    format: RecordingFormat,
    source: Source,
}

enum Source {
    Messages(Box<FileReader>),
    Direct(Box<DirectReader>),
}

impl Recording {
    /// Opens `path` (a file, or a rosbag2 folder), detecting its format.
    pub fn open(path: &Path, opts: ReaderOptions) -> Result<Self, EventsError> {
        let format = detect_format(path)?;
        Self::open_as(path, format, opts)
    }

    /// Opens `path` as the given format.
    pub fn open_as(
        path: &Path,
        format: RecordingFormat,
        opts: ReaderOptions,
    ) -> Result<Self, EventsError> {
        let source = match format {
            RecordingFormat::Mcap => Source::Messages(Box::new(EventReader::open(path, opts)?)),
            RecordingFormat::Ros1Bag | RecordingFormat::Rosbag2 => {
                let container = open_container(path, format, opts.lenient)?;
                Source::Messages(Box::new(EventReader::from_container(container, opts)?))
            }
            _ => Source::Direct(Box::new(DirectReader::open(path, format, &opts)?)),
        };
        Ok(Self { format, source })
    }

    pub fn format(&self) -> RecordingFormat {
        self.format
    }

    /// The topic read, for message containers; `None` for single-stream files.
    pub fn topic_name(&self) -> Option<&str> {
        match &self.source {
            Source::Messages(r) => Some(&r.topic().topic),
            Source::Direct(_) => None,
        }
    }

    /// The topic's metadata; for direct formats the file format stands in for the schema and
    /// the topic is empty.
    pub fn topic(&self) -> TopicMeta {
        match &self.source {
            Source::Messages(r) => r.topic().clone(),
            Source::Direct(d) => TopicMeta {
                topic: String::new(),
                schema: d.description.format.to_string(),
                schema_encoding: String::new(),
                message_encoding: d.description.encoding.unwrap_or_default().to_string(),
            },
        }
    }

    /// What a direct-event file states about its stream (`None` for message containers).
    pub fn description(&self) -> Option<&StreamDescription> {
        match &self.source {
            Source::Messages(_) => None,
            Source::Direct(d) => Some(&d.description),
        }
    }

    /// The payload encoding's name (`evt3`, `libcaer_cmp`, `evt2`...), once known.
    pub fn encoding_name(&self) -> Option<&'static str> {
        match &self.source {
            Source::Messages(r) => r.encoding().map(PayloadEncoding::name),
            Source::Direct(d) => d.description.encoding,
        }
    }

    /// Whether event times are a sensor clock that the messages' header stamps map to ROS
    /// time (EVT3 in ROS messages). Direct formats keep their times as stored.
    pub fn sensor_time(&self) -> bool {
        match &self.source {
            Source::Messages(r) => r.encoding() == Some(PayloadEncoding::Evt3),
            Source::Direct(_) => false,
        }
    }

    /// Sensor `(width, height)`: from the messages or the file's header, else
    /// [`ReaderOptions::sensor_size`], else derived from the events (see there).
    pub fn sensor_size(&mut self) -> Result<Option<(u32, u32)>, EventsError> {
        match &mut self.source {
            Source::Messages(r) => r.sensor_size(),
            Source::Direct(d) => Ok(Some(d.sensor)),
        }
    }

    /// `header.frame_id` of the messages (`None` for direct formats).
    pub fn frame_id(&mut self) -> Result<Option<String>, EventsError> {
        match &mut self.source {
            Source::Messages(r) => r.frame_id(),
            Source::Direct(_) => Ok(None),
        }
    }

    /// Skips to `offset_us` after the first event where the format has a time index (DSEC's
    /// `ms_to_idx`), so that `--start` does not decode what it drops. Returns the first
    /// event's time when it seeked; `None` when the format has no index (nothing changes; the
    /// caller drops the early events by time either way, as it must after a seek too).
    pub fn seek_from_first(&mut self, offset_us: i64) -> Result<Option<i64>, EventsError> {
        match &mut self.source {
            Source::Messages(_) => Ok(None),
            Source::Direct(d) => d.seek_from_first(offset_us),
        }
    }

    pub fn stats(&self) -> ReaderStats {
        match &self.source {
            Source::Messages(r) => r.stats(),
            Source::Direct(d) => d.stats,
        }
    }

    /// Recoveries so far: truncation, skipped chunks, a derived sensor size.
    pub fn warnings(&mut self) -> Vec<Warning> {
        let mut warnings = match &mut self.source {
            Source::Messages(r) => r.warnings().to_vec(),
            Source::Direct(d) => {
                let new = d.stream.take_warnings();
                d.warnings.extend(new);
                d.warnings.clone()
            }
        };
        let jumps = self.stats().time_jumps;
        if jumps > 0 {
            warnings.push(Warning::Other(format!(
                "{}: {jumps} time word(s) jumped by more than a camera's clock can (corrupt \
                 TIME_HIGH words?); they were not taken as time wraps, and events stamped \
                 out of order are dropped",
                self.file().display()
            )));
        }
        warnings
    }

    /// The path used in messages.
    pub fn file(&self) -> PathBuf {
        match &self.source {
            Source::Messages(r) => r.file(),
            Source::Direct(d) => d.file.clone(),
        }
    }
}

impl Iterator for Recording {
    type Item = Result<EventBatch, EventsError>;

    fn next(&mut self) -> Option<Self::Item> {
        match &mut self.source {
            Source::Messages(r) => r.next(),
            Source::Direct(d) => d.next_batch().transpose(),
        }
    }
}

/// An [`EventStream`] with the counters and sensor-size rules of [`EventReader`].
struct DirectReader {
    stream: Box<dyn EventStream>,
    description: StreamDescription,
    file: PathBuf,
    sensor: (u32, u32),
    /// Set when the file states no size: events outside `sensor` (a size the user gave that is
    /// smaller than the data) are dropped and counted here, as a decoder does for a stated one.
    bound: bool,
    stats: ReaderStats,
    warnings: Vec<Warning>,
    peeked: Option<EventBatch>,
    done: bool,
}

impl DirectReader {
    fn open(
        path: &Path,
        format: RecordingFormat,
        opts: &ReaderOptions,
    ) -> Result<Self, EventsError> {
        let stream = open_stream(path, format, opts.topic.as_deref())?;
        let description = stream.description().clone();
        let mut warnings = Vec::new();
        let (sensor, bound) = match (description.width, description.height, opts.sensor_size) {
            (Some(w), Some(h), _) => ((w, h), false),
            (_, _, Some(size)) => (size, true),
            _ => {
                let size = derive_sensor_size(open_stream(path, format, opts.topic.as_deref())?)?;
                warnings.push(Warning::Other(format!(
                    "{} states no sensor size: using {}x{} from the largest event coordinates \
                     (give the size with --sensor-size WxH)",
                    path.display(),
                    size.0,
                    size.1
                )));
                (size, false)
            }
        };
        crate::events::topic::check_sensor_size(
            path,
            description.stream.as_deref().unwrap_or(""),
            0,
            sensor.0,
            sensor.1,
        )?;
        Ok(Self {
            stream,
            description,
            file: path.to_path_buf(),
            sensor,
            bound,
            stats: ReaderStats::default(),
            warnings,
            peeked: None,
            done: false,
        })
    }

    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError> {
        if let Some(b) = self.peeked.take() {
            return Ok(Some(b));
        }
        if self.done {
            return Ok(None);
        }
        let batch = match self.stream.next_batch() {
            Ok(Some(b)) => b,
            Ok(None) => {
                self.done = true;
                return Ok(None);
            }
            Err(e) => {
                self.done = true;
                return Err(e);
            }
        };
        let mut batch = batch;
        batch.width = self.sensor.0;
        batch.height = self.sensor.1;
        if self.bound {
            let (w, h) = (self.sensor.0, self.sensor.1);
            let before = batch.events.len();
            batch
                .events
                .retain(|e| u32::from(e.x) < w && u32::from(e.y) < h);
            batch.dropped += (before - batch.events.len()) as u64;
        }
        self.stats.messages += 1;
        self.stats.events += batch.events.len() as u64;
        self.stats.triggers += batch.triggers.len() as u64;
        self.stats.dropped += batch.dropped;
        self.stats.time_jumps += batch.time_jumps;
        Ok(Some(batch))
    }

    fn seek_from_first(&mut self, offset_us: i64) -> Result<Option<i64>, EventsError> {
        let Some(first) = self.next_batch()? else {
            return Ok(None);
        };
        let Some(t0) = first.events.first().map(|e| e.t) else {
            self.peeked = Some(first);
            return Ok(None);
        };
        let target = t0
            .checked_add(offset_us)
            .ok_or_else(|| EventsError::Format {
                file: self.file.clone(),
                format: self.description.format,
                kind: "time_overflow",
                offset: first.offset,
                message: format!("start {offset_us} µs after the first event at {t0} µs overflows"),
            })?;
        if self.stream.seek_to_time(target)? {
            // The first batch is left behind: its events were never passed on.
            self.stats.messages -= 1;
            self.stats.events -= first.events.len() as u64;
            self.stats.triggers -= first.triggers.len() as u64;
            self.stats.dropped -= first.dropped;
            Ok(Some(t0))
        } else {
            self.peeked = Some(first);
            Ok(None)
        }
    }
}

/// The sensor size that holds every event of a stream: one more than its largest coordinates.
fn derive_sensor_size(mut stream: Box<dyn EventStream>) -> Result<(u32, u32), EventsError> {
    let (mut max_x, mut max_y) = (0u16, 0u16);
    while let Some(b) = stream.next_batch()? {
        for e in &b.events {
            max_x = max_x.max(e.x);
            max_y = max_y.max(e.y);
        }
    }
    Ok((u32::from(max_x) + 1, u32::from(max_y) + 1))
}
