//! [`EventReader`]: the events of one topic of an MCAP recording, message by message
//! (formats §6–§9).

use std::collections::HashMap;
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};

use super::codecs::PayloadEncoding;
use super::containers::MessageContainer;
use super::error::EventsError;
use super::event::EventBatch;
use super::mcap_reader::{
    read_summary, ChannelRecord, FileEnd, McapItem, McapOptions, McapReader, SchemaRecord, Warning,
};
use super::message::MessageKind;
use super::topic::{select_topic, TopicCandidate, TopicDecoder, TopicMeta};

/// Options of [`EventReader`].
#[derive(Debug, Clone, Default)]
pub struct ReaderOptions {
    /// Topic to read; `None` picks the only event topic of the file.
    pub topic: Option<String>,
    /// Skip (and count) damaged chunks instead of failing.
    pub lenient: bool,
    /// Sensor `(width, height)` for formats whose files do not state it (old Prophesee RAW
    /// headers, DSEC and MVSEC HDF5); a stated size always wins. Without either the size is
    /// derived from the largest coordinates in the file, with a warning.
    pub sensor_size: Option<(u32, u32)>,
}

/// Counters of what the reader has seen so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReaderStats {
    pub messages: u64,
    pub events: u64,
    pub triggers: u64,
    /// CD events outside the sensor size declared by their message.
    pub dropped: u64,
    /// Time words not believed ([`crate::events::EventBatch::time_jumps`]).
    pub time_jumps: u64,
    pub skipped_chunks: u64,
}

/// Tracks schemas and channels as they appear (data section, chunks, or summary).
#[derive(Debug, Default, Clone)]
pub(crate) struct Registry {
    pub schemas: HashMap<u16, SchemaRecord>,
    pub channels: HashMap<u16, ChannelRecord>,
}

impl Registry {
    pub fn from_summary(summary: &mcap::Summary) -> Self {
        let mut r = Registry::default();
        for (id, s) in &summary.schemas {
            r.schemas.insert(
                *id,
                SchemaRecord {
                    id: *id,
                    name: s.name.clone(),
                    encoding: s.encoding.clone(),
                },
            );
        }
        for (id, c) in &summary.channels {
            r.channels.insert(
                *id,
                ChannelRecord {
                    id: *id,
                    schema_id: c.schema.as_ref().map(|s| s.id).unwrap_or(0),
                    topic: c.topic.clone(),
                    message_encoding: c.message_encoding.clone(),
                },
            );
        }
        r
    }

    /// Records a schema or channel; returns the item back if it is a message.
    pub fn note(&mut self, item: McapItem) -> Option<super::mcap_reader::MessageRecord> {
        match item {
            McapItem::Schema(s) => {
                self.schemas.insert(s.id, s);
                None
            }
            McapItem::Channel(c) => {
                self.channels.insert(c.id, c);
                None
            }
            McapItem::Message(m) => Some(m),
        }
    }

    pub fn meta(&self, channel_id: u16) -> Option<TopicMeta> {
        let c = self.channels.get(&channel_id)?;
        let s = self.schemas.get(&c.schema_id);
        Some(TopicMeta {
            topic: c.topic.clone(),
            schema: s.map(|s| s.name.clone()).unwrap_or_default(),
            schema_encoding: s.map(|s| s.encoding.clone()).unwrap_or_default(),
            message_encoding: c.message_encoding.clone(),
        })
    }

    /// One candidate per topic name, in channel id order.
    pub fn candidates(&self, counts: &HashMap<u16, u64>) -> Vec<TopicCandidate> {
        let mut ids: Vec<u16> = self.channels.keys().copied().collect();
        ids.sort_unstable();
        let mut out: Vec<TopicCandidate> = Vec::new();
        for id in ids {
            let Some(meta) = self.meta(id) else { continue };
            let n = counts.get(&id).copied();
            if let Some(existing) = out.iter_mut().find(|c| c.meta.topic == meta.topic) {
                if let (Some(a), Some(b)) = (existing.messages, n) {
                    existing.messages = Some(a + b);
                }
                continue;
            }
            out.push(TopicCandidate { meta, messages: n });
        }
        out
    }
}

/// Per-channel message counts from the summary's Statistics record.
pub(crate) fn summary_counts(summary: &mcap::Summary) -> HashMap<u16, u64> {
    summary
        .stats
        .as_ref()
        .map(|st| {
            st.channel_message_counts
                .iter()
                .map(|(k, v)| (*k, *v))
                .collect()
        })
        .unwrap_or_default()
}

/// Scans a file for its channels and message counts (no payload decoding). On damage it keeps
/// what was read before it, and returns the error beside it.
fn scan_topics<R: Read>(
    mut mcap: McapReader<R>,
) -> (Registry, HashMap<u16, u64>, Option<EventsError>) {
    let mut reg = Registry::default();
    let mut counts: HashMap<u16, u64> = HashMap::new();
    loop {
        match mcap.next_item() {
            Ok(Some(item)) => {
                if let Some(m) = reg.note(item) {
                    *counts.entry(m.channel_id).or_default() += 1;
                }
            }
            Ok(None) => return (reg, counts, None),
            Err(e) => return (reg, counts, Some(e)),
        }
    }
}

/// Where an [`EventReader`]'s records come from: one MCAP file, or another message container
/// (a ROS 1 bag, a rosbag2 folder) yielding the same records.
enum MessageSource<R> {
    Mcap(McapReader<R>),
    Container(Box<dyn MessageContainer>),
}

impl<R: Read> MessageSource<R> {
    fn next_item(&mut self) -> Result<Option<McapItem>, EventsError> {
        match self {
            MessageSource::Mcap(m) => m.next_item(),
            MessageSource::Container(c) => c.next_item(),
        }
    }

    fn file(&self) -> &Path {
        match self {
            MessageSource::Mcap(m) => m.file(),
            MessageSource::Container(c) => c.file(),
        }
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        match self {
            MessageSource::Mcap(m) => m.take_warnings(),
            MessageSource::Container(c) => c.take_warnings(),
        }
    }

    fn skipped_chunks(&self) -> u64 {
        match self {
            MessageSource::Mcap(m) => m.skipped_chunks(),
            MessageSource::Container(c) => c.skipped_chunks(),
        }
    }

    fn buffered_bytes(&self) -> usize {
        match self {
            MessageSource::Mcap(m) => m.buffered_bytes(),
            MessageSource::Container(c) => c.buffered_bytes(),
        }
    }

    fn peak_buffered_bytes(&self) -> usize {
        match self {
            MessageSource::Mcap(m) => m.peak_buffered_bytes(),
            MessageSource::Container(c) => c.peak_buffered_bytes(),
        }
    }
}

/// The decoded events of one topic, one [`EventBatch`] per message, in stream order.
///
/// Memory stays bounded by the largest chunk whatever the file length. Errors carry the file,
/// offset and topic; after an error the iterator ends.
///
/// ```
/// use ereformer_core::events::{EventReader, ReaderOptions};
/// # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/fixtures/evt3_vga_cdr.mcap"));
/// # if !path.exists() { return Ok(()); }
/// let mut reader = EventReader::open(path, ReaderOptions::default())?;
/// assert_eq!(reader.sensor_size()?, Some((640, 480)));
/// let mut n = 0;
/// for batch in &mut reader {
///     n += batch?.events.len();
/// }
/// assert_eq!(n, 65_998);
/// assert_eq!(reader.topic().topic, "/event_camera/events");
/// # Ok::<(), ereformer_core::events::EventsError>(())
/// ```
pub struct EventReader<R> {
    source: MessageSource<R>,
    registry: Registry,
    decoder: TopicDecoder,
    /// `None` until the topic is known (a stream without `topic` picks the first event topic).
    chosen: Option<String>,
    peeked: Option<EventBatch>,
    stats: ReaderStats,
    warnings: Vec<Warning>,
    first_stamp_minus_first_t: Option<i64>,
    channel_is_chosen: HashMap<u16, bool>,
    done: bool,
}

impl EventReader<std::io::BufReader<std::fs::File>> {
    /// Opens a recording on disk.
    pub fn open(path: &Path, opts: ReaderOptions) -> Result<Self, EventsError> {
        let io = |source| EventsError::Io {
            file: path.to_path_buf(),
            source,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        Self::from_seekable(std::io::BufReader::with_capacity(1 << 16, f), path, opts)
    }
}

impl<R: Read + Seek> EventReader<R> {
    /// Reads from any seekable source (`name` is used in messages). Topic selection uses the
    /// summary when present, else one scan of the file.
    pub fn from_seekable(
        mut src: R,
        name: &Path,
        opts: ReaderOptions,
    ) -> Result<Self, EventsError> {
        let io = |source| EventsError::Io {
            file: name.to_path_buf(),
            source,
        };
        let mcap_opts = McapOptions {
            lenient: opts.lenient,
            ..Default::default()
        };
        let end = FileEnd::probe(&mut src).map_err(io)?;
        let summary = if end.ends_with_magic && end.summary_start > 0 {
            read_summary(&mut src, &end)
        } else {
            None
        };
        let (registry, counts, scan_err) = match &summary {
            Some(s) if !s.channels.is_empty() => {
                (Registry::from_summary(s), summary_counts(s), None)
            }
            _ => {
                // A damaged file: choose from what could be read; streaming then reports the
                // damage where it is.
                let scan =
                    scan_topics(McapReader::with_end(&mut src, name, end, mcap_opts.clone()));
                src.seek(std::io::SeekFrom::Start(0)).map_err(io)?;
                scan
            }
        };
        let candidates = registry.candidates(&counts);
        let meta = match (
            select_topic(name, &candidates, opts.topic.as_deref()),
            scan_err,
        ) {
            (Ok(meta), _) => meta,
            // Nothing readable before the damage: report the damage, not a missing topic.
            (Err(_), Some(damage)) => return Err(damage),
            (Err(e), None) => return Err(e),
        };
        let decoder = TopicDecoder::new(name, meta.clone())?;
        let mcap = McapReader::with_end(src, name, end, mcap_opts);
        Ok(Self::with_parts(
            MessageSource::Mcap(mcap),
            registry,
            decoder,
            Some(meta.topic),
        ))
    }
}

impl<R: Read> EventReader<R> {
    /// Reads from a non-seekable byte stream. Without `opts.topic`, the first channel with an
    /// event type is chosen (a stream cannot be scanned ahead); a later, different event
    /// topic is reported as a warning. A record that runs past the end of the stream is taken
    /// as a truncation point.
    pub fn from_stream(src: R, name: &Path, opts: ReaderOptions) -> Result<Self, EventsError> {
        let mcap_opts = McapOptions {
            lenient: opts.lenient,
            ..Default::default()
        };
        let mut mcap = McapReader::with_end(src, name, FileEnd::default(), mcap_opts);
        let mut registry = Registry::default();
        // Read up to the first message of the wanted topic to learn its type.
        loop {
            let Some(item) = mcap.next_item()? else {
                let cands = registry.candidates(&HashMap::new());
                select_topic(name, &cands, opts.topic.as_deref())?;
                return Err(EventsError::NoEventTopic {
                    file: name.to_path_buf(),
                    topics: "none with messages".to_string(),
                });
            };
            let Some(msg) = registry.note(item) else {
                continue;
            };
            let Some(meta) = registry.meta(msg.channel_id) else {
                continue;
            };
            let wanted = match &opts.topic {
                Some(t) => *t == meta.topic,
                None => MessageKind::from_schema_name(&meta.schema).is_some(),
            };
            if !wanted {
                continue;
            }
            let mut decoder = TopicDecoder::new(name, meta.clone())?;
            let first = decoder.decode(&msg)?;
            let mut reader = Self::with_parts(
                MessageSource::Mcap(mcap),
                registry,
                decoder,
                Some(meta.topic),
            );
            reader.account(&first);
            reader.peeked = Some(first);
            return Ok(reader);
        }
    }

    /// Reads the chosen event topic of a ROS 1 bag or rosbag2 folder: the topic is selected
    /// from the container's index as for an MCAP summary.
    pub fn from_container(
        mut container: Box<dyn MessageContainer>,
        opts: ReaderOptions,
    ) -> Result<Self, EventsError> {
        let candidates = container.topics()?;
        let name = container.file().to_path_buf();
        let meta = select_topic(&name, &candidates, opts.topic.as_deref())?;
        let decoder = TopicDecoder::new(&name, meta.clone())?;
        Ok(Self::with_parts(
            MessageSource::Container(container),
            Registry::default(),
            decoder,
            Some(meta.topic),
        ))
    }

    fn with_parts(
        source: MessageSource<R>,
        registry: Registry,
        decoder: TopicDecoder,
        chosen: Option<String>,
    ) -> Self {
        Self {
            source,
            registry,
            decoder,
            chosen,
            peeked: None,
            stats: ReaderStats::default(),
            warnings: Vec::new(),
            first_stamp_minus_first_t: None,
            channel_is_chosen: HashMap::new(),
            done: false,
        }
    }

    /// The chosen topic, its schema name and encodings as stored in the file.
    pub fn topic(&self) -> &TopicMeta {
        self.decoder.meta()
    }

    /// Payload encoding of EventPackets (`None` for event arrays, or before the first message).
    pub fn encoding(&self) -> Option<PayloadEncoding> {
        self.decoder.encoding()
    }

    /// Sensor `(width, height)` from the messages. Reads ahead to the first message if needed.
    pub fn sensor_size(&mut self) -> Result<Option<(u32, u32)>, EventsError> {
        self.prime()?;
        Ok(self.decoder.sensor_size())
    }

    /// `header.frame_id` of the latest message (reads ahead to the first message if needed).
    pub fn frame_id(&mut self) -> Result<Option<String>, EventsError> {
        self.prime()?;
        Ok(self.decoder.frame_id().map(str::to_string))
    }

    /// Offset to add to an event time (µs) to get ROS time (µs). For EVT3, whose times are
    /// sensor time, it is the first message's header stamp minus its first event's time
    /// (metavision_driver's mapping; known once a message with an event was read); for the
    /// other encodings event times already are ROS time and it is 0.
    pub fn sensor_to_ros_offset_us(&self) -> Option<i64> {
        match self.decoder.encoding() {
            Some(PayloadEncoding::Evt3) => self.first_stamp_minus_first_t,
            _ if self.stats.messages > 0 => Some(0),
            _ => None,
        }
    }

    pub fn stats(&self) -> ReaderStats {
        ReaderStats {
            skipped_chunks: self.source.skipped_chunks(),
            ..self.stats
        }
    }

    /// Truncation, skipped chunks and other recoveries, so far.
    pub fn warnings(&mut self) -> &[Warning] {
        let new = self.source.take_warnings();
        self.warnings.extend(new);
        &self.warnings
    }

    /// Bytes held by the container reader (bounded by the largest chunk).
    pub fn buffered_bytes(&self) -> usize {
        self.source.buffered_bytes()
    }

    /// The largest [`Self::buffered_bytes`] so far.
    pub fn peak_buffered_bytes(&self) -> usize {
        self.source.peak_buffered_bytes()
    }

    fn prime(&mut self) -> Result<(), EventsError> {
        if self.peeked.is_none() && !self.done && self.decoder.sensor_size().is_none() {
            match self.next_batch() {
                Some(Ok(b)) => self.peeked = Some(b),
                Some(Err(e)) => return Err(e),
                None => {}
            }
        }
        Ok(())
    }

    /// Counts a batch; a message's later batches ([`TopicDecoder::next_part`]) count no message.
    fn account(&mut self, b: &EventBatch) {
        self.stats.messages = self.decoder.messages();
        self.stats.events += b.events.len() as u64;
        self.stats.triggers += b.triggers.len() as u64;
        self.stats.dropped += b.dropped;
        self.stats.time_jumps += b.time_jumps;
        if self.first_stamp_minus_first_t.is_none() {
            if let Some(e) = b.events.first() {
                self.first_stamp_minus_first_t =
                    Some(b.header_stamp_ns.div_euclid(1000).saturating_sub(e.t));
            }
        }
    }

    /// Whether a channel carries the chosen topic (cached per channel id); notes other event
    /// topics as a warning once.
    fn is_chosen(&mut self, channel_id: u16) -> bool {
        if let Some(&chosen) = self.channel_is_chosen.get(&channel_id) {
            return chosen;
        }
        let Some(meta) = self.registry.meta(channel_id) else {
            return false;
        };
        let chosen = Some(&meta.topic) == self.chosen.as_ref();
        if !chosen && MessageKind::from_schema_name(&meta.schema).is_some() {
            let w = format!(
                "another event topic {} ({}) is not read",
                meta.topic, meta.schema
            );
            if !self
                .warnings
                .iter()
                .any(|x| matches!(x, Warning::Other(s) if *s == w))
            {
                self.warnings.push(Warning::Other(w));
            }
        }
        self.channel_is_chosen.insert(channel_id, chosen);
        chosen
    }

    fn next_batch(&mut self) -> Option<Result<EventBatch, EventsError>> {
        if let Some(b) = self.peeked.take() {
            return Some(Ok(b));
        }
        if let Some(part) = self.decoder.next_part() {
            return Some(match part {
                Ok(b) => {
                    self.account(&b);
                    Ok(b)
                }
                Err(e) => {
                    self.done = true;
                    Err(e)
                }
            });
        }
        if self.done {
            return None;
        }
        loop {
            let item = match self.source.next_item() {
                Ok(Some(item)) => item,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            let Some(msg) = self.registry.note(item) else {
                // A new schema or channel may change what a channel id means.
                self.channel_is_chosen.clear();
                continue;
            };
            if !self.is_chosen(msg.channel_id) {
                continue;
            }
            match self.decoder.decode(&msg) {
                Ok(b) => {
                    self.account(&b);
                    return Some(Ok(b));
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
    }

    /// The file name used in messages.
    pub fn file(&self) -> PathBuf {
        self.source.file().to_path_buf()
    }
}

impl<R: Read> Iterator for EventReader<R> {
    type Item = Result<EventBatch, EventsError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_batch()
    }
}
