//! What `ereformer info` reports about a recording (formats §10).
//!
//! The computation lives here so the CLI and the Python binding share it; they only format the
//! serde-serialisable [`FileInfo`].

use std::collections::HashMap;
use std::io::{Read, Seek};
use std::path::Path;

use super::containers::MessageContainer;
use super::error::EventsError;
use super::event::EventBatch;
use super::mcap_reader::{read_summary, FileEnd, McapItem, McapOptions, McapReader};
use super::message::MessageKind;
use super::reader::{summary_counts, Registry};
use super::recording::{detect_format, open_container, open_stream, RecordingFormat};
use super::topic::{TopicCandidate, TopicDecoder};

/// Options of [`file_info`].
#[derive(Debug, Clone, Default)]
pub struct InfoOptions {
    /// Report only this topic.
    pub topic: Option<String>,
    /// Skip damaged chunks instead of stopping.
    pub lenient: bool,
}

/// Event facts of one event topic (times in EXPECTED.json's `time_convention`, µs).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct EventCounts {
    /// Payload encoding (`null` for dvs_msgs / prophesee_event_msgs arrays).
    pub encoding: Option<String>,
    pub events: u64,
    pub on: u64,
    pub off: u64,
    pub triggers: u64,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub first_t_us: Option<i64>,
    pub last_t_us: Option<i64>,
    /// CD events discarded for lying outside the sensor.
    pub dropped: u64,
    /// Time words not believed (a corrupt EVT3 TIME_HIGH): see `EventBatch::time_jumps`.
    pub time_jumps: u64,
    pub frame_id: Option<String>,
    /// `(last - first)` in seconds.
    pub duration_s: Option<f64>,
    /// Mean CD event rate over the time span, events per second.
    pub mean_rate_ev_per_s: Option<f64>,
}

/// One topic (or the one stream) of the file. Non-event topics carry message facts only.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    /// The topic; `None` (null) for files that hold one stream and no topics (RAW, DAT,
    /// AEDAT4, HDF5).
    pub topic: Option<String>,
    /// The message type; for direct-event files the file format (`prophesee_raw`, ...).
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// Messages of the topic; absent for files without messages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub messages: Option<u64>,
    /// The stream's name inside the file where it has one (an AEDAT4 stream, an HDF5
    /// dataset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stream: Option<String>,
    /// Units of the file skipped for holding no events (AEDAT4 frames, IMU), by kind.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<SkippedUnits>,
    #[serde(flatten)]
    pub events: Option<EventCounts>,
}

/// Packets or records of one kind that a direct-event file holds besides events.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SkippedUnits {
    pub kind: String,
    pub count: u64,
}

/// The report of [`file_info`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FileInfo {
    pub file: String,
    /// The detected format ([`RecordingFormat::name`]); null when it could not be told.
    pub format: Option<&'static str>,
    pub topics: Vec<TopicInfo>,
    pub warnings: Vec<String>,
    /// Set when reading stopped on an error (`topics` then holds what was read before it).
    pub error: Option<InfoError>,
}

/// A failure, as reported in [`FileInfo::error`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct InfoError {
    pub kind: String,
    pub offset: Option<u64>,
    pub message: String,
}

/// [`FileInfo`] plus the error that stopped the reading, if any.
#[derive(Debug)]
pub struct InfoOutcome {
    pub info: FileInfo,
    pub error: Option<EventsError>,
}

#[derive(Default)]
struct Acc {
    counts: EventCounts,
    decoder: Option<TopicDecoder>,
}

/// Reads a whole recording and reports its topics. Message counts come from the summary when
/// there is one; event facts come from decoding every message of every event topic (each with
/// its own decoder state). Never fails outright: a damaged file gives what could be read and
/// the error.
pub fn file_info(path: &Path, opts: &InfoOptions) -> InfoOutcome {
    let empty = |format: Option<RecordingFormat>, e: EventsError| InfoOutcome {
        info: FileInfo {
            file: path.display().to_string(),
            format: format.map(RecordingFormat::name),
            topics: Vec::new(),
            warnings: Vec::new(),
            error: Some(info_error(&e)),
        },
        error: Some(e),
    };
    let format = match detect_format(path) {
        Ok(f) => f,
        Err(e) => return empty(None, e),
    };
    match format {
        RecordingFormat::Mcap => {
            let f = match std::fs::File::open(path) {
                Ok(f) => f,
                Err(source) => {
                    return empty(
                        Some(format),
                        EventsError::Io {
                            file: path.to_path_buf(),
                            source,
                        },
                    )
                }
            };
            info_from_seekable(std::io::BufReader::with_capacity(1 << 16, f), path, opts)
        }
        RecordingFormat::Ros1Bag | RecordingFormat::Rosbag2 => {
            match open_container(path, format, opts.lenient) {
                Ok(c) => info_from_container(c, format, opts),
                Err(e) => empty(Some(format), e),
            }
        }
        _ => info_from_stream(path, format, opts),
    }
}

/// [`file_info`] of a ROS 1 bag or rosbag2 recording: message counts from its index.
fn info_from_container(
    mut container: Box<dyn MessageContainer>,
    format: RecordingFormat,
    opts: &InfoOptions,
) -> InfoOutcome {
    let name = container.file().to_path_buf();
    let (listed, mut error) = match container.topics() {
        Ok(t) => (t, None),
        Err(e) => (Vec::new(), Some(e)),
    };
    let mut walk = TopicWalk::default();
    if error.is_none() {
        error = walk.run(&name, opts, || container.next_item());
    }
    let mut warnings: Vec<String> = container
        .take_warnings()
        .iter()
        .map(|w| w.to_string())
        .collect();
    warnings.extend(walk.warnings.drain(..));
    // Counts from the index when the walk completed; else what was counted before the damage.
    let counts: HashMap<String, u64> = if error.is_none() {
        listed
            .iter()
            .filter_map(|c| Some((c.meta.topic.clone(), c.messages?)))
            .collect()
    } else {
        HashMap::new()
    };
    let mut candidates = listed;
    for c in walk.registry.candidates(&walk.counted) {
        if !candidates.iter().any(|l| l.meta.topic == c.meta.topic) {
            candidates.push(c);
        }
    }
    for c in &mut candidates {
        let counted = walk.counted_by_topic(&c.meta.topic);
        c.messages = Some(counts.get(&c.meta.topic).copied().unwrap_or(counted));
    }
    walk.finish(&name, Some(format), candidates, warnings, error, opts)
}

/// [`file_info`] of a direct-event file: its one stream.
fn info_from_stream(path: &Path, format: RecordingFormat, opts: &InfoOptions) -> InfoOutcome {
    let mut stream = match open_stream(path, format, opts.topic.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            return InfoOutcome {
                info: FileInfo {
                    file: path.display().to_string(),
                    format: Some(format.name()),
                    topics: Vec::new(),
                    warnings: Vec::new(),
                    error: Some(info_error(&e)),
                },
                error: Some(e),
            }
        }
    };
    let description = stream.description().clone();
    let mut c = EventCounts {
        encoding: description.encoding.map(str::to_string),
        width: description.width,
        height: description.height,
        ..Default::default()
    };
    let mut error = None;
    loop {
        match stream.next_batch() {
            Ok(Some(b)) => c.add(&b),
            Ok(None) => break,
            Err(e) => {
                error = Some(e);
                break;
            }
        }
    }
    // `add` copies each batch's size; a file that states none keeps null.
    c.width = description.width;
    c.height = description.height;
    c.finish();
    let warnings = stream
        .take_warnings()
        .iter()
        .map(|w| w.to_string())
        .collect();
    let skipped = stream
        .skipped()
        .into_iter()
        .map(|(kind, count)| SkippedUnits { kind, count })
        .collect();
    InfoOutcome {
        info: FileInfo {
            file: path.display().to_string(),
            format: Some(format.name()),
            topics: vec![TopicInfo {
                topic: None,
                schema: description.format.to_string(),
                schema_encoding: String::new(),
                message_encoding: String::new(),
                messages: None,
                stream: description.stream.clone(),
                skipped,
                events: Some(c),
            }],
            warnings,
            error: error.as_ref().map(info_error),
        },
        error,
    }
}

impl EventCounts {
    /// Adds one decoded batch.
    fn add(&mut self, b: &EventBatch) {
        self.events += b.events.len() as u64;
        let on = b.events.iter().filter(|e| e.p == 1).count() as u64;
        self.on += on;
        self.off += b.events.len() as u64 - on;
        self.triggers += b.triggers.len() as u64;
        self.dropped += b.dropped;
        self.time_jumps += b.time_jumps;
        self.width = Some(b.width);
        self.height = Some(b.height);
        if let Some(first) = b.events.first() {
            self.first_t_us.get_or_insert(first.t);
        }
        if let Some(last) = b.events.last() {
            self.last_t_us = Some(last.t);
        }
    }

    /// Derives the span and mean rate.
    fn finish(&mut self) {
        if let (Some(a), Some(b)) = (self.first_t_us, self.last_t_us) {
            let span = b.saturating_sub(a) as f64 / 1e6;
            self.duration_s = Some(span);
            if span > 0.0 {
                self.mean_rate_ev_per_s = Some(self.events as f64 / span);
            }
        }
    }
}

fn info_error(e: &EventsError) -> InfoError {
    InfoError {
        kind: e.kind().to_string(),
        offset: e.offset(),
        message: e.to_string(),
    }
}

/// [`file_info`] of an MCAP file over any seekable source.
pub fn info_from_seekable<R: Read + Seek>(
    mut src: R,
    name: &Path,
    opts: &InfoOptions,
) -> InfoOutcome {
    let mut error: Option<EventsError> = None;
    let end = match FileEnd::probe(&mut src) {
        Ok(e) => e,
        Err(source) => {
            error = Some(EventsError::Io {
                file: name.to_path_buf(),
                source,
            });
            FileEnd::default()
        }
    };
    let summary = if error.is_none() && end.ends_with_magic && end.summary_start > 0 {
        read_summary(&mut src, &end)
    } else {
        None
    };
    let from_summary: Option<HashMap<u16, u64>> = summary
        .as_ref()
        .filter(|s| s.stats.is_some())
        .map(summary_counts);
    let mut walk = TopicWalk {
        registry: summary
            .as_ref()
            .map(Registry::from_summary)
            .unwrap_or_default(),
        ..Default::default()
    };
    let mut mcap = McapReader::with_end(
        &mut src,
        name,
        end,
        McapOptions {
            lenient: opts.lenient,
            ..Default::default()
        },
    );
    if error.is_none() {
        error = walk.run(name, opts, || mcap.next_item());
    }
    let warnings: Vec<String> = mcap.warnings().iter().map(|w| w.to_string()).collect();

    // Message counts: the summary's when present, else those counted while streaming.
    let counts = match (&from_summary, &error) {
        (Some(s), None) => s.clone(),
        _ => walk.counted.clone(),
    };
    let candidates = walk.registry.candidates(&counts);
    walk.finish(
        name,
        Some(RecordingFormat::Mcap),
        candidates,
        warnings,
        error,
        opts,
    )
}

/// Decodes every message of every event topic (each with its own decoder state), counting
/// messages per channel as it goes.
#[derive(Default)]
struct TopicWalk {
    registry: Registry,
    counted: HashMap<u16, u64>,
    accs: HashMap<String, Acc>,
    warnings: Vec<String>,
}

impl TopicWalk {
    /// Walks the items `next` yields to the end; returns the error that stopped it, if any.
    fn run(
        &mut self,
        name: &Path,
        opts: &InfoOptions,
        mut next: impl FnMut() -> Result<Option<McapItem>, EventsError>,
    ) -> Option<EventsError> {
        loop {
            let item = match next() {
                Ok(Some(item)) => item,
                Ok(None) => return None,
                Err(e) => return Some(e),
            };
            let Some(msg) = self.registry.note(item) else {
                continue;
            };
            *self.counted.entry(msg.channel_id).or_default() += 1;
            let Some(meta) = self.registry.meta(msg.channel_id) else {
                continue;
            };
            if opts.topic.as_ref().is_some_and(|t| *t != meta.topic) {
                continue;
            }
            if MessageKind::from_schema_name(&meta.schema).is_none() {
                continue;
            }
            let acc = self.accs.entry(meta.topic.clone()).or_default();
            if acc.decoder.is_none() {
                match TopicDecoder::new(name, meta.clone()) {
                    Ok(d) => acc.decoder = Some(d),
                    Err(e) => return Some(e),
                }
            }
            let Some(decoder) = acc.decoder.as_mut() else {
                continue;
            };
            let mut part = Some(decoder.decode(&msg));
            while let Some(batch) = part {
                match batch {
                    Ok(b) => acc.counts.add(&b),
                    Err(e) => return Some(e),
                }
                part = decoder.next_part();
            }
        }
    }

    /// Messages counted for a topic over all its channels.
    fn counted_by_topic(&self, topic: &str) -> u64 {
        self.counted
            .iter()
            .filter(|(id, _)| {
                self.registry
                    .channels
                    .get(id)
                    .is_some_and(|c| c.topic == topic)
            })
            .map(|(_, n)| n)
            .sum()
    }

    /// The report: one entry per candidate topic, event facts for the event topics.
    fn finish(
        mut self,
        name: &Path,
        format: Option<RecordingFormat>,
        candidates: Vec<TopicCandidate>,
        warnings: Vec<String>,
        mut error: Option<EventsError>,
        opts: &InfoOptions,
    ) -> InfoOutcome {
        let mut topics = Vec::new();
        for cand in &candidates {
            if opts.topic.as_ref().is_some_and(|t| *t != cand.meta.topic) {
                continue;
            }
            let is_event = MessageKind::from_schema_name(&cand.meta.schema).is_some();
            let events = if is_event {
                let acc = self.accs.remove(&cand.meta.topic).unwrap_or_default();
                let mut c = acc.counts;
                if let Some(d) = &acc.decoder {
                    c.encoding = d.encoding().map(|e| e.name().to_string());
                    c.frame_id = d.frame_id().map(str::to_string);
                }
                c.finish();
                Some(c)
            } else {
                None
            };
            topics.push(TopicInfo {
                topic: Some(cand.meta.topic.clone()),
                schema: cand.meta.schema.clone(),
                schema_encoding: cand.meta.schema_encoding.clone(),
                message_encoding: cand.meta.message_encoding.clone(),
                messages: Some(cand.messages.unwrap_or(0)),
                stream: None,
                skipped: Vec::new(),
                events,
            });
        }
        if error.is_none() {
            if let Some(t) = &opts.topic {
                if topics.is_empty() {
                    error = Some(EventsError::TopicNotFound {
                        file: name.to_path_buf(),
                        topic: t.clone(),
                        candidates: candidates
                            .iter()
                            .map(|c| c.meta.topic.clone())
                            .collect::<Vec<_>>()
                            .join(", "),
                    });
                }
            }
        }
        if error.is_none() && !topics.iter().any(|t| t.events.is_some()) && opts.topic.is_none() {
            error = Some(EventsError::NoEventTopic {
                file: name.to_path_buf(),
                topics: topics
                    .iter()
                    .map(|t| {
                        format!(
                            "{} ({}, {} messages)",
                            t.topic.as_deref().unwrap_or(""),
                            t.schema,
                            t.messages.unwrap_or(0)
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        }
        InfoOutcome {
            info: FileInfo {
                file: name.display().to_string(),
                format: format.map(RecordingFormat::name),
                topics,
                warnings,
                error: error.as_ref().map(info_error),
            },
            error,
        }
    }
}
