//! What `ereformer info` reports about a recording (spec `event-formats.md` §5).
//!
//! The computation lives here so the CLI and the Python binding share it; they only format the
//! serde-serialisable [`FileInfo`].

use std::collections::HashMap;
use std::io::{Read, Seek};
use std::path::Path;

use super::error::EventsError;
use super::mcap_reader::{read_summary, FileEnd, McapOptions, McapReader};
use super::message::MessageKind;
use super::reader::{summary_counts, Registry};
use super::topic::TopicDecoder;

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
    pub frame_id: Option<String>,
    /// `(last - first)` in seconds.
    pub duration_s: Option<f64>,
    /// Mean CD event rate over the time span, events per second.
    pub mean_rate_ev_per_s: Option<f64>,
}

/// One topic of the file. Non-event topics carry message facts only.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: u64,
    #[serde(flatten)]
    pub events: Option<EventCounts>,
}

/// The report of [`file_info`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FileInfo {
    pub file: String,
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
    let name = path.display().to_string();
    let empty = |e: EventsError| InfoOutcome {
        info: FileInfo {
            file: name.clone(),
            topics: Vec::new(),
            warnings: Vec::new(),
            error: Some(info_error(&e)),
        },
        error: Some(e),
    };
    let f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(source) => {
            return empty(EventsError::Io {
                file: path.to_path_buf(),
                source,
            })
        }
    };
    info_from_seekable(std::io::BufReader::with_capacity(1 << 16, f), path, opts)
}

fn info_error(e: &EventsError) -> InfoError {
    InfoError {
        kind: e.kind().to_string(),
        offset: e.offset(),
        message: e.to_string(),
    }
}

/// [`file_info`] over any seekable source.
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
    let mut registry = summary
        .as_ref()
        .map(Registry::from_summary)
        .unwrap_or_default();
    let mut counted: HashMap<u16, u64> = HashMap::new();
    let mut accs: HashMap<String, Acc> = HashMap::new();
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
        loop {
            let item = match mcap.next_item() {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(e) => {
                    error = Some(e);
                    break;
                }
            };
            let Some(msg) = registry.note(item) else {
                continue;
            };
            *counted.entry(msg.channel_id).or_default() += 1;
            let Some(meta) = registry.meta(msg.channel_id) else {
                continue;
            };
            if opts.topic.as_ref().is_some_and(|t| *t != meta.topic) {
                continue;
            }
            if MessageKind::from_schema_name(&meta.schema).is_none() {
                continue;
            }
            let acc = accs.entry(meta.topic.clone()).or_default();
            if acc.decoder.is_none() {
                match TopicDecoder::new(name, meta.clone()) {
                    Ok(d) => acc.decoder = Some(d),
                    Err(e) => {
                        error = Some(e);
                        break;
                    }
                }
            }
            let Some(decoder) = acc.decoder.as_mut() else {
                continue;
            };
            match decoder.decode(&msg) {
                Ok(b) => {
                    let c = &mut acc.counts;
                    c.events += b.events.len() as u64;
                    let on = b.events.iter().filter(|e| e.p == 1).count() as u64;
                    c.on += on;
                    c.off += b.events.len() as u64 - on;
                    c.triggers += b.triggers.len() as u64;
                    c.dropped += b.dropped;
                    c.width = Some(b.width);
                    c.height = Some(b.height);
                    if let Some(first) = b.events.first() {
                        c.first_t_us.get_or_insert(first.t);
                    }
                    if let Some(last) = b.events.last() {
                        c.last_t_us = Some(last.t);
                    }
                }
                Err(e) => {
                    error = Some(e);
                    break;
                }
            }
        }
    }
    let warnings: Vec<String> = mcap.warnings().iter().map(|w| w.to_string()).collect();

    // Message counts: the summary's when present, else those counted while streaming.
    let counts = match (&from_summary, &error) {
        (Some(s), None) => s.clone(),
        _ => counted,
    };
    let candidates = registry.candidates(&counts);
    let mut topics = Vec::new();
    for cand in candidates {
        if opts.topic.as_ref().is_some_and(|t| *t != cand.meta.topic) {
            continue;
        }
        let is_event = MessageKind::from_schema_name(&cand.meta.schema).is_some();
        let events = if is_event {
            let acc = accs.remove(&cand.meta.topic).unwrap_or_default();
            let mut c = acc.counts;
            if let Some(d) = &acc.decoder {
                c.encoding = d.encoding().map(|e| e.name().to_string());
                c.frame_id = d.frame_id().map(str::to_string);
            }
            if let (Some(a), Some(b)) = (c.first_t_us, c.last_t_us) {
                let span = b.saturating_sub(a) as f64 / 1e6;
                c.duration_s = Some(span);
                if span > 0.0 {
                    c.mean_rate_ev_per_s = Some(c.events as f64 / span);
                }
            }
            Some(c)
        } else {
            None
        };
        topics.push(TopicInfo {
            topic: cand.meta.topic.clone(),
            schema: cand.meta.schema.clone(),
            schema_encoding: cand.meta.schema_encoding.clone(),
            message_encoding: cand.meta.message_encoding.clone(),
            messages: cand.messages.unwrap_or(0),
            events,
        });
    }
    if error.is_none() {
        if let Some(t) = &opts.topic {
            if topics.is_empty() {
                error = Some(EventsError::TopicNotFound {
                    file: name.to_path_buf(),
                    topic: t.clone(),
                    candidates: registry
                        .candidates(&counts)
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
                .map(|t| format!("{} ({}, {} messages)", t.topic, t.schema, t.messages))
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    InfoOutcome {
        info: FileInfo {
            file: name.display().to_string(),
            topics,
            warnings,
            error: error.as_ref().map(info_error),
        },
        error,
    }
}
