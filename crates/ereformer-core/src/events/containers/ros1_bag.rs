//! ROS 1 bag (format 2.0) reader, as a [`MessageContainer`].
//!
//! # The format
//! A bag starts with the line `#ROSBAG V2.0\n`, then records, each
//! `header_len: u32 LE, header, data_len: u32 LE, data`. A header is a sequence of fields
//! `len: u32 LE, name=value` (`len` counts name, `=` and value); every header has an `op` byte:
//!
//! | op | record | header fields | data |
//! |----|--------|---------------|------|
//! | 0x03 | bag header (first record) | `index_pos` u64, `conn_count` u32, `chunk_count` u32 | padding to 4 KiB |
//! | 0x05 | chunk | `compression` (`none`, `bz2`, `lz4`), `size` u32 (uncompressed) | connection and message records |
//! | 0x04 | index data (after each chunk) | `ver` = 1, `conn` u32, `count` u32 | `count` x (time u64, offset u32) |
//! | 0x07 | connection | `conn` u32, `topic` | a header: `type`, `md5sum`, `message_definition`, ... |
//! | 0x02 | message data | `conn` u32, `time` (u32 sec, u32 nsec) | the ROS 1 serialized message |
//! | 0x06 | chunk info | `ver` = 1, `chunk_pos` u64, `start_time`, `end_time`, `count` u32 | `count` x (conn u32, count u32) |
//!
//! Chunks and their index data records form the data section; the index section at
//! `index_pos` repeats every connection and has one chunk-info record per chunk. `rosbag`
//! writes `index_pos` = 0 when it opens a bag and the real position when it closes it, so a
//! recorder that crashed leaves a bag without an index whose connections live only in the
//! chunks. `lz4` chunks are LZ4 *frames* (`roslz4`).
//!
//! # Why a hand-written walker
//! The `rosbag` crate maps the whole file into memory, takes only a path, decompresses a chunk
//! into a buffer of the size its header claims, and has no notion of a cut-off file. This
//! walker instead
//! - streams through a `BufReader` (any `Read + Seek`, so fuzzing runs in memory),
//! - checks every length against the bytes left before reading or allocating: a record that
//!   runs past the index section of a complete bag is an error with its offset; one that runs
//!   past the end of a bag without a valid index is the truncation point (a
//!   [`Warning::Truncated`], every complete message before it kept),
//! - decompresses a chunk into a reused buffer that grows with the data actually produced and
//!   stops one byte past the declared (and capped) size, so a lying header shows as a size
//!   mismatch instead of unbounded growth,
//! - walks a chunk's records once before yielding any (so lenient mode skips a damaged chunk
//!   whole, as the MCAP reader does) and keeps only their positions.
//!
//! Memory: one chunk as stored, one decompressed, and the positions of its messages.
//!
//! # What it yields
//! Messages in file order (in a chunk, record order). Each connection becomes a schema and a
//! channel whose ids are the connection id (schema name = the connection's `type`, encoding
//! `ros1msg`; message encoding `ros1`), yielded before its first message. `log_time` and
//! `publish_time` are the record's `time` in ns; `offset` is the file offset of the chunk
//! record holding the message; `sequence` is 0 (a bag records none).

use std::collections::hash_map::Entry;
use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::ops::Range;
use std::path::{Path, PathBuf};

use super::MessageContainer;
use crate::events::error::EventsError;
use crate::events::mcap_reader::{ChannelRecord, McapItem, MessageRecord, SchemaRecord, Warning};
use crate::events::message::MessageKind;
use crate::events::reader::Registry;
use crate::events::topic::{TopicCandidate, TopicDecoder, TopicMeta};

/// The first line of a bag of format 2.0.
pub const MAGIC: &[u8; 13] = b"#ROSBAG V2.0\n";
/// Schema encoding of a connection's `type` (the message definition language of ROS 1).
pub const SCHEMA_ENCODING: &str = "ros1msg";
/// Message encoding of every bag message.
pub const MESSAGE_ENCODING: &str = "ros1";
/// Largest chunk (stored or uncompressed) accepted; `rosbag` writes 768 KiB chunks by default.
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// Name of the format in errors.
const FORMAT: &str = "ROS 1 bag";
/// Record headers hold a handful of short fields; anything longer is corruption.
const MAX_HEADER_BYTES: u64 = 1 << 20;
/// Skips shorter than this read through the buffer instead of seeking (which would drop it).
const SKIP_BY_READING: u64 = 64 * 1024;
const READ_BUFFER: usize = 1 << 16;

mod op {
    pub const MESSAGE_DATA: u8 = 0x02;
    pub const BAG_HEADER: u8 = 0x03;
    pub const INDEX_DATA: u8 = 0x04;
    pub const CHUNK: u8 = 0x05;
    pub const CHUNK_INFO: u8 = 0x06;
    pub const CONNECTION: u8 = 0x07;
}

/// A connection: one publisher's topic and type.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Connection {
    id: u32,
    topic: String,
    msg_type: String,
}

impl Connection {
    fn meta(&self) -> TopicMeta {
        TopicMeta {
            topic: self.topic.clone(),
            schema: self.msg_type.clone(),
            schema_encoding: SCHEMA_ENCODING.to_string(),
            message_encoding: MESSAGE_ENCODING.to_string(),
        }
    }
}

/// The fields of a record header. Built by [`Fields::parse`], which checks the framing, so
/// the lookups below never meet a malformed field.
struct Fields<'a>(&'a [u8]);

impl<'a> Fields<'a> {
    fn parse(header: &'a [u8]) -> Result<Self, String> {
        let mut pos = 0usize;
        while pos < header.len() {
            let Some(len_bytes) = header.get(pos..pos + 4) else {
                return Err(format!(
                    "header byte {pos}: {} trailing bytes, fewer than a field length",
                    header.len() - pos
                ));
            };
            let len = le_u32(len_bytes) as usize;
            let start = pos + 4;
            let Some(field) = header.get(start..).and_then(|r| r.get(..len)) else {
                return Err(format!(
                    "header byte {pos}: field length {len} runs past the header ({} bytes)",
                    header.len()
                ));
            };
            if !field.contains(&b'=') {
                return Err(format!("header byte {pos}: field without '='"));
            }
            pos = start + len;
        }
        Ok(Fields(header))
    }

    /// The value of the first field called `name`.
    fn get(&self, name: &[u8]) -> Option<&'a [u8]> {
        let mut rest = self.0;
        while let Some((len_bytes, after)) = rest.split_first_chunk::<4>() {
            let len = u32::from_le_bytes(*len_bytes) as usize;
            let (field, next) = after.split_at(len.min(after.len()));
            if let Some(eq) = field.iter().position(|&b| b == b'=') {
                if &field[..eq] == name {
                    return Some(&field[eq + 1..]);
                }
            }
            rest = next;
        }
        None
    }

    fn required(&self, name: &'static str) -> Result<&'a [u8], String> {
        self.get(name.as_bytes())
            .ok_or_else(|| format!("header has no field {name:?}"))
    }

    fn op(&self) -> Result<u8, String> {
        match self.required("op")? {
            [op] => Ok(*op),
            v => Err(format!("field \"op\" holds {} bytes, not 1", v.len())),
        }
    }

    fn u32(&self, name: &'static str) -> Result<u32, String> {
        let v = self.required(name)?;
        let bytes: [u8; 4] = v
            .try_into()
            .map_err(|_| format!("field {name:?} holds {} bytes, not 4", v.len()))?;
        Ok(u32::from_le_bytes(bytes))
    }

    fn u64(&self, name: &'static str) -> Result<u64, String> {
        let v = self.required(name)?;
        let bytes: [u8; 8] = v
            .try_into()
            .map_err(|_| format!("field {name:?} holds {} bytes, not 8", v.len()))?;
        Ok(u64::from_le_bytes(bytes))
    }

    /// A ROS time (u32 seconds, u32 nanoseconds) as ns.
    fn time_ns(&self, name: &'static str) -> Result<u64, String> {
        let v = self.u64(name)?;
        let (sec, nsec) = (v & 0xffff_ffff, v >> 32);
        if nsec >= 1_000_000_000 {
            return Err(format!("field {name:?} holds {nsec} ns, not below 10^9"));
        }
        // Cannot overflow: (2^32 - 1) * 10^9 + 10^9 < 2^64.
        Ok(sec * 1_000_000_000 + nsec)
    }

    fn string(&self, name: &'static str) -> Result<String, String> {
        let v = self.required(name)?;
        std::str::from_utf8(v)
            .map(str::to_string)
            .map_err(|_| format!("field {name:?} is not UTF-8"))
    }
}

fn le_u32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    u32::from_le_bytes(a)
}

/// A connection record: `conn` and `topic` in the header, the type in the data.
fn parse_connection(header: &Fields<'_>, data: &[u8]) -> Result<Connection, String> {
    let id = header.u32("conn")?;
    let topic = header.string("topic")?;
    let body = Fields::parse(data).map_err(|e| format!("connection data: {e}"))?;
    let msg_type = body
        .string("type")
        .map_err(|e| format!("connection data: {e}"))?;
    Ok(Connection {
        id,
        topic,
        msg_type,
    })
}

/// The byte source with its position, so the walker can skip without seeking where a read
/// through the buffer is cheaper, and a topic scan can move it and the walker still resume.
struct Source {
    inner: Box<dyn ReadSeek>,
    pos: u64,
}

trait ReadSeek: Read + Seek + Send {}
impl<T: Read + Seek + Send> ReadSeek for T {}

impl Source {
    fn seek_to(&mut self, at: u64) -> std::io::Result<()> {
        if at == self.pos {
            return Ok(());
        }
        if at > self.pos && at - self.pos <= SKIP_BY_READING {
            let n = at - self.pos;
            let copied = std::io::copy(&mut (&mut self.inner).take(n), &mut std::io::sink())?;
            if copied != n {
                return Err(std::io::ErrorKind::UnexpectedEof.into());
            }
        } else {
            self.inner.seek(SeekFrom::Start(at))?;
        }
        self.pos = at;
        Ok(())
    }

    fn read_exact_at(&mut self, at: u64, buf: &mut [u8]) -> std::io::Result<()> {
        self.seek_to(at)?;
        self.inner.read_exact(buf)?;
        self.pos = at + buf.len() as u64;
        Ok(())
    }

    /// Reads `len` bytes into `buf`. Callers check `len` against the bytes left in the file
    /// (and a cap) first, so the reservation is bounded by what the file really holds.
    fn read_vec_at(&mut self, at: u64, len: u64, buf: &mut Vec<u8>) -> std::io::Result<()> {
        self.seek_to(at)?;
        buf.clear();
        buf.reserve(usize::try_from(len).unwrap_or(0));
        let got = (&mut self.inner).take(len).read_to_end(buf)?;
        self.pos = at + got as u64;
        if got as u64 != len {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        Ok(())
    }

    fn u32_at(&mut self, at: u64) -> std::io::Result<u32> {
        let mut b = [0u8; 4];
        self.read_exact_at(at, &mut b)?;
        Ok(u32::from_le_bytes(b))
    }
}

/// Where a message's bytes sit in the walker's current buffer.
#[derive(Debug, Clone)]
struct Slot {
    conn: u32,
    time_ns: u64,
    data: Range<usize>,
}

/// A message handed from the walker to the container, its bytes copied out.
struct RawMessage {
    conn: u32,
    time_ns: u64,
    data: Vec<u8>,
    offset: u64,
}

/// What the index section told (read once at open).
#[derive(Debug, Default, Clone)]
struct Index {
    connections: Vec<Connection>,
    /// Per-connection message counts summed over the chunk-info records; `None` unless every
    /// chunk's record was read.
    counts: Option<HashMap<u32, u64>>,
}

/// Layout facts from the bag header and the file length.
#[derive(Debug, Clone, Copy)]
struct Layout {
    file_len: u64,
    /// First record after the bag header.
    data_start: u64,
    /// Where the data section ends: the index section, or the end of the file.
    data_end: u64,
    /// `data_end` is a verified index section: a record running past it is corruption.
    /// Otherwise it is the end of a file without an index: such a record is the cut.
    end_is_index: bool,
}

/// Walks the data section record by record, through chunks. The container holds one for
/// streaming; a topic scan of a bag without an index runs a second one.
struct Walker {
    file: PathBuf,
    lenient: bool,
    layout: Layout,
    pos: u64,
    done: bool,
    header_buf: Vec<u8>,
    /// The current chunk (or top-level message record) data as stored.
    raw: Vec<u8>,
    /// The current chunk decompressed.
    out: Vec<u8>,
    /// Whether `entries` point into `out` (else into `raw`).
    in_out: bool,
    entries: Vec<Slot>,
    next_entry: usize,
    /// File offset of the record holding `entries`.
    holder_offset: u64,
    connections: HashMap<u32, Connection>,
    warnings: Vec<Warning>,
    skipped_chunks: u64,
    peak: usize,
}

enum Step {
    /// On to the next record (`entries` hold the messages of the record just read, if any).
    Continue,
    /// The end of the data section (or the cut).
    End,
}

impl Walker {
    fn new(
        file: &Path,
        lenient: bool,
        layout: Layout,
        connections: HashMap<u32, Connection>,
    ) -> Self {
        Self {
            file: file.to_path_buf(),
            lenient,
            layout,
            pos: layout.data_start,
            done: false,
            header_buf: Vec::new(),
            raw: Vec::new(),
            out: Vec::new(),
            in_out: false,
            entries: Vec::new(),
            next_entry: 0,
            holder_offset: 0,
            connections,
            warnings: Vec::new(),
            skipped_chunks: 0,
            peak: 0,
        }
    }

    fn err(&self, kind: &'static str, offset: u64, message: String) -> EventsError {
        format_err(&self.file, kind, offset, message)
    }

    fn io(&self, source: std::io::Error) -> EventsError {
        EventsError::Io {
            file: self.file.clone(),
            source,
        }
    }

    fn buffered_bytes(&self) -> usize {
        self.header_buf.capacity()
            + self.raw.capacity()
            + self.out.capacity()
            + self.entries.capacity() * std::mem::size_of::<Slot>()
    }

    /// The next message in file order, or `None` at the end of the data section.
    fn next_message(&mut self, src: &mut Source) -> Result<Option<RawMessage>, EventsError> {
        loop {
            if let Some(e) = self.entries.get(self.next_entry) {
                self.next_entry += 1;
                let buf = if self.in_out { &self.out } else { &self.raw };
                let data = buf.get(e.data.clone()).unwrap_or_default().to_vec();
                return Ok(Some(RawMessage {
                    conn: e.conn,
                    time_ns: e.time_ns,
                    data,
                    offset: self.holder_offset,
                }));
            }
            if self.done {
                return Ok(None);
            }
            self.entries.clear();
            self.next_entry = 0;
            let step = self.next_record(src);
            self.peak = self.peak.max(self.buffered_bytes());
            match step {
                Ok(Step::Continue) => {}
                Ok(Step::End) => self.done = true,
                Err(e) => {
                    self.done = true;
                    self.entries.clear();
                    return Err(e);
                }
            }
        }
    }

    /// Marks the cut at `offset` (a bag without index: a record that runs past the end).
    fn truncated(&mut self, offset: u64) -> Step {
        log::warn!(
            "{}: truncated at record offset {offset} ({} bytes)",
            self.file.display(),
            self.layout.file_len
        );
        self.warnings.push(Warning::Truncated {
            offset,
            file_len: self.layout.file_len,
        });
        Step::End
    }

    /// A length that runs past `data_end`: corruption before a verified index, else the cut.
    fn overrun(
        &mut self,
        offset: u64,
        what: &str,
        length: u64,
        left: u64,
    ) -> Result<Step, EventsError> {
        if self.layout.end_is_index {
            return Err(self.err(
                "record_length_out_of_bounds",
                offset,
                format!(
                    "record at offset {offset} declares {what} {length}, but only {left} bytes \
                     remain before the index section at {}",
                    self.layout.data_end
                ),
            ));
        }
        Ok(self.truncated(offset))
    }

    fn next_record(&mut self, src: &mut Source) -> Result<Step, EventsError> {
        let offset = self.pos;
        let end = self.layout.data_end;
        if offset >= end {
            if !self.layout.end_is_index {
                // A bag whose header never got its index position (or lost its index): the
                // recorder stopped here without closing the bag.
                return Ok(self.truncated(offset));
            }
            return Ok(Step::End);
        }
        let left = end - offset;
        if left < 4 {
            return self.overrun(offset, "a header length in", 4, left);
        }
        let header_len = u64::from(src.u32_at(offset).map_err(|e| self.io(e))?);
        if header_len > left - 4 {
            return self.overrun(offset, "header length", header_len, left - 4);
        }
        if header_len > MAX_HEADER_BYTES {
            return Err(self.err(
                "bad_record",
                offset,
                format!("record header length {header_len} is over the limit of {MAX_HEADER_BYTES} bytes"),
            ));
        }
        let after_header = left - 4 - header_len;
        if after_header < 4 {
            return self.overrun(offset, "a data length in", 4, after_header);
        }
        let mut header = std::mem::take(&mut self.header_buf);
        let read = src.read_vec_at(offset + 4, header_len, &mut header);
        if let Err(e) = read {
            self.header_buf = header;
            return Err(self.io(e));
        }
        let data_at = offset + 8 + header_len;
        let result = src
            .u32_at(data_at - 4)
            .map_err(|e| self.io(e))
            .and_then(|data_len| {
                let data_len = u64::from(data_len);
                if data_len > after_header - 4 {
                    return self.overrun(offset, "data length", data_len, after_header - 4);
                }
                self.pos = data_at + data_len;
                self.handle_record(src, offset, &header, data_at, data_len)
            });
        self.header_buf = header;
        result
    }

    fn handle_record(
        &mut self,
        src: &mut Source,
        offset: u64,
        header: &[u8],
        data_at: u64,
        data_len: u64,
    ) -> Result<Step, EventsError> {
        let bad = |e: String| {
            format_err(
                &self.file,
                "bad_record",
                offset,
                format!("record at offset {offset}: {e}"),
            )
        };
        let fields = Fields::parse(header).map_err(bad)?;
        match fields.op().map_err(bad)? {
            op::CHUNK => {
                let compression = fields.string("compression").map_err(bad)?;
                let size = fields.u32("size").map_err(bad)?;
                match self.load_chunk(
                    src,
                    offset,
                    &compression,
                    u64::from(size),
                    data_at,
                    data_len,
                ) {
                    Ok(()) => Ok(Step::Continue),
                    Err(e) if self.lenient && !matches!(e, EventsError::Io { .. }) => {
                        log::warn!("{e}");
                        self.skipped_chunks += 1;
                        self.warnings.push(Warning::SkippedChunk {
                            offset,
                            reason: e.to_string(),
                        });
                        self.entries.clear();
                        Ok(Step::Continue)
                    }
                    Err(e) => Err(e),
                }
            }
            op::MESSAGE_DATA => {
                // Bag 2.0 writers put every message in a chunk; a top-level one is read alike.
                let conn = fields.u32("conn").map_err(bad)?;
                let time_ns = fields.time_ns("time").map_err(bad)?;
                self.known_connection(conn, offset)?;
                if data_len > MAX_CHUNK_BYTES {
                    return Err(bad(format!("message data length {data_len} is over the limit of {MAX_CHUNK_BYTES} bytes")));
                }
                src.read_vec_at(data_at, data_len, &mut self.raw)
                    .map_err(|e| self.io(e))?;
                self.in_out = false;
                self.holder_offset = offset;
                self.entries.push(Slot {
                    conn,
                    time_ns,
                    data: 0..self.raw.len(),
                });
                Ok(Step::Continue)
            }
            op::CONNECTION => {
                if data_len > MAX_HEADER_BYTES {
                    return Err(bad(format!("connection data length {data_len} is over the limit of {MAX_HEADER_BYTES} bytes")));
                }
                let mut data = Vec::new();
                src.read_vec_at(data_at, data_len, &mut data)
                    .map_err(|e| self.io(e))?;
                let c = parse_connection(&fields, &data).map_err(bad)?;
                self.register(c, offset)?;
                Ok(Step::Continue)
            }
            // The per-chunk index, chunk infos (where an index section is walked as data), a
            // repeated bag header: nothing to yield.
            op::INDEX_DATA | op::CHUNK_INFO | op::BAG_HEADER => Ok(Step::Continue),
            // Unknown ops: skipped, as `rosbag` does.
            _ => Ok(Step::Continue),
        }
    }

    fn known_connection(&self, conn: u32, offset: u64) -> Result<(), EventsError> {
        if self.connections.contains_key(&conn) {
            Ok(())
        } else {
            Err(self.err(
                "unknown_connection",
                offset,
                format!("message record at offset {offset} names connection {conn}, which no connection record defines"),
            ))
        }
    }

    /// Adds a connection unless it is known (the index's copy wins over a chunk's).
    fn register(&mut self, c: Connection, offset: u64) -> Result<(), EventsError> {
        check_connection_id(&self.file, c.id, offset)?;
        self.connections.entry(c.id).or_insert(c);
        Ok(())
    }

    /// Reads, decompresses and walks one chunk; on success `entries` hold its messages.
    fn load_chunk(
        &mut self,
        src: &mut Source,
        offset: u64,
        compression: &str,
        size: u64,
        data_at: u64,
        data_len: u64,
    ) -> Result<(), EventsError> {
        let limit = MAX_CHUNK_BYTES;
        if size > limit || data_len > limit {
            return Err(self.err(
                "chunk_uncompressed_size_out_of_bounds",
                offset,
                format!(
                    "chunk at offset {offset} declares {size} bytes uncompressed ({data_len} \
                     stored), over the limit of {limit} bytes"
                ),
            ));
        }
        let decompression_failed = |reason: String| {
            format_err(
                &self.file,
                "chunk_decompression_failed",
                offset,
                format!(
                    "chunk at offset {offset} cannot be decompressed ({compression}): {reason}"
                ),
            )
        };
        match compression {
            "none" | "bz2" | "lz4" => {}
            other => {
                return Err(self.err(
                    "unsupported_compression",
                    offset,
                    format!(
                        "chunk at offset {offset} uses compression {other:?} (supported: none, \
                         bz2, lz4)"
                    ),
                ))
            }
        }
        src.read_vec_at(data_at, data_len, &mut self.raw)
            .map_err(|e| self.io(e))?;
        self.in_out = compression != "none";
        if self.in_out {
            let res = decompress(compression, &self.raw, size, &mut self.out);
            res.map_err(|e| decompression_failed(e.to_string()))?;
        }
        let records: &[u8] = if self.in_out { &self.out } else { &self.raw };
        if records.len() as u64 != size {
            return Err(decompression_failed(format!(
                "holds {}{} bytes but declares size {size}",
                records.len(),
                if records.len() as u64 > size { "+" } else { "" }
            )));
        }
        let mut conns = Vec::new();
        let walk = walk_chunk(records, &self.connections, &mut conns, &mut self.entries);
        walk.map_err(|reason| {
            format_err(
                &self.file,
                "chunk_corrupt_records",
                offset,
                format!("chunk at offset {offset} holds a corrupt record: {reason}"),
            )
        })?;
        for c in conns {
            self.register(c, offset)?;
        }
        self.holder_offset = offset;
        Ok(())
    }
}

fn format_err(file: &Path, kind: &'static str, offset: u64, message: String) -> EventsError {
    EventsError::Format {
        file: file.to_path_buf(),
        format: FORMAT,
        kind,
        offset,
        message,
    }
}

/// Channel ids are 16 bits wide; `rosbag` numbers connections from 0, so a larger id is a
/// hostile or broken file.
fn check_connection_id(file: &Path, id: u32, offset: u64) -> Result<u16, EventsError> {
    u16::try_from(id).map_err(|_| {
        format_err(
            file,
            "connection_id_out_of_range",
            offset,
            format!("connection id {id} at offset {offset} is over {}", u16::MAX),
        )
    })
}

/// Decompresses a `bz2` or `lz4` (frame) chunk into `out`, reading at most `declared + 1`
/// bytes so that a lying `size` shows as a mismatch rather than unbounded growth.
fn decompress(
    compression: &str,
    data: &[u8],
    declared: u64,
    out: &mut Vec<u8>,
) -> std::io::Result<()> {
    out.clear();
    let cap = declared.saturating_add(1);
    // The stored size bounds the first reservation: a chunk rarely expands more than 16x.
    let guess = (data.len() as u64).saturating_mul(16).min(declared);
    out.reserve(usize::try_from(guess).unwrap_or(0));
    match compression {
        "bz2" => bzip2::read::BzDecoder::new(data)
            .take(cap)
            .read_to_end(out)?,
        _ => lz4::Decoder::new(data)?.take(cap).read_to_end(out)?,
    };
    Ok(())
}

/// Walks the records of a decompressed chunk: connection records go to `conns`, message
/// records to `entries` (positions only). Every message must name a connection defined
/// before it, in the index, an earlier chunk or this one.
fn walk_chunk(
    records: &[u8],
    known: &HashMap<u32, Connection>,
    conns: &mut Vec<Connection>,
    entries: &mut Vec<Slot>,
) -> Result<(), String> {
    entries.clear();
    let mut pos = 0usize;
    while pos < records.len() {
        let rest = &records[pos..];
        let Some((hl, after)) = rest.split_first_chunk::<4>() else {
            return Err(format!("{} trailing bytes at chunk byte {pos}", rest.len()));
        };
        let header_len = u32::from_le_bytes(*hl) as usize;
        let Some(header) = after.get(..header_len) else {
            return Err(format!(
                "record at chunk byte {pos} declares header length {header_len}, but only {} \
                 bytes remain",
                after.len()
            ));
        };
        let after = &after[header_len..];
        let Some((dl, after)) = after.split_first_chunk::<4>() else {
            return Err(format!(
                "record at chunk byte {pos} ends before its data length"
            ));
        };
        let data_len = u32::from_le_bytes(*dl) as usize;
        let Some(data) = after.get(..data_len) else {
            return Err(format!(
                "record at chunk byte {pos} declares data length {data_len}, but only {} bytes \
                 remain",
                after.len()
            ));
        };
        let data_start = pos + 8 + header_len;
        let at = |e: String| format!("record at chunk byte {pos}: {e}");
        let fields = Fields::parse(header).map_err(at)?;
        match fields.op().map_err(at)? {
            op::MESSAGE_DATA => {
                let conn = fields.u32("conn").map_err(at)?;
                let time_ns = fields.time_ns("time").map_err(at)?;
                if !known.contains_key(&conn) && !conns.iter().any(|c| c.id == conn) {
                    return Err(at(format!(
                        "message names connection {conn}, which no connection record defines"
                    )));
                }
                entries.push(Slot {
                    conn,
                    time_ns,
                    data: data_start..data_start + data_len,
                });
            }
            op::CONNECTION => conns.push(parse_connection(&fields, data).map_err(at)?),
            _ => {}
        }
        pos = data_start + data_len;
    }
    Ok(())
}

/// Reads the index section (connection and chunk-info records up to the end of the file).
/// `Err` holds the offset of the record that runs past the end (the file was cut inside its
/// index) together with what was read before it, or the reason the section is unreadable.
enum IndexOutcome {
    Complete(Index),
    Cut { index: Index, offset: u64 },
    Unreadable(String),
}

fn read_index(
    src: &mut Source,
    index_pos: u64,
    file_len: u64,
    header: &BagHeader,
) -> std::io::Result<IndexOutcome> {
    let (conn_count, chunk_count) = (header.conn_count, header.chunk_count);
    let mut index = Index::default();
    let mut counts: HashMap<u32, u64> = HashMap::new();
    let mut chunk_infos = 0u64;
    let mut pos = index_pos;
    let mut header = Vec::new();
    let mut data = Vec::new();
    while pos < file_len {
        let left = file_len - pos;
        let cut = |index: Index| Ok(IndexOutcome::Cut { index, offset: pos });
        if left < 4 {
            return cut(index);
        }
        let header_len = u64::from(src.u32_at(pos)?);
        if header_len > left - 4 || left - 4 - header_len < 4 {
            return cut(index);
        }
        if header_len > MAX_HEADER_BYTES {
            return Ok(IndexOutcome::Unreadable(format!(
                "record at offset {pos} declares header length {header_len}"
            )));
        }
        src.read_vec_at(pos + 4, header_len, &mut header)?;
        let data_len = u64::from(src.u32_at(pos + 4 + header_len)?);
        if data_len > left - 8 - header_len {
            return cut(index);
        }
        let data_at = pos + 8 + header_len;
        let unreadable =
            |e: String| IndexOutcome::Unreadable(format!("record at offset {pos}: {e}"));
        let fields = match Fields::parse(&header) {
            Ok(f) => f,
            Err(e) => return Ok(unreadable(e)),
        };
        match fields.op() {
            Ok(op::CONNECTION) => {
                if data_len > MAX_HEADER_BYTES {
                    return Ok(unreadable(format!("connection data length {data_len}")));
                }
                src.read_vec_at(data_at, data_len, &mut data)?;
                match parse_connection(&fields, &data) {
                    Ok(c) => index.connections.push(c),
                    Err(e) => return Ok(unreadable(e)),
                }
            }
            Ok(op::CHUNK_INFO) => {
                let n = match fields.u32("count") {
                    Ok(n) => u64::from(n),
                    Err(e) => return Ok(unreadable(e)),
                };
                if data_len != n * 8 {
                    return Ok(unreadable(format!(
                        "chunk info for {n} connections holds {data_len} bytes, not {}",
                        n * 8
                    )));
                }
                src.read_vec_at(data_at, data_len, &mut data)?;
                for pair in data.chunks_exact(8) {
                    let (conn, count) = (le_u32(&pair[..4]), le_u32(&pair[4..]));
                    *counts.entry(conn).or_default() += u64::from(count);
                }
                chunk_infos += 1;
            }
            Ok(_) => {}
            Err(e) => return Ok(unreadable(e)),
        }
        pos = data_at + data_len;
    }
    let distinct: HashSet<u32> = index.connections.iter().map(|c| c.id).collect();
    if distinct.len() < conn_count as usize || chunk_infos < u64::from(chunk_count) {
        // The header promises more than the section holds: the file ends early (a copy cut
        // right at the index, say).
        return Ok(IndexOutcome::Cut { index, offset: pos });
    }
    if chunk_infos == u64::from(chunk_count) {
        index.counts = Some(counts);
    }
    Ok(IndexOutcome::Complete(index))
}

/// A ROS 1 bag (format 2.0) read front to back as a [`MessageContainer`].
///
/// ```
/// use ereformer_core::events::containers::{ros1_bag::Ros1Bag, MessageContainer};
/// # let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/fixtures/formats/prophesee_evt3_ros1.bag"));
/// # if !path.exists() { return Ok(()); }
/// let mut bag = Ros1Bag::open(path, false)?;
/// let topics = bag.topics()?;
/// assert_eq!(topics[0].meta.schema, "event_camera_msgs/EventPacket");
/// assert_eq!(topics[0].messages, Some(517));
/// # Ok::<(), ereformer_core::events::EventsError>(())
/// ```
pub struct Ros1Bag {
    src: Source,
    walker: Walker,
    /// The index section's content when it was read whole.
    index: Option<Index>,
    emitted: HashSet<u32>,
    pending: VecDeque<McapItem>,
    topics: Option<Vec<TopicCandidate>>,
    peak: usize,
}

impl Ros1Bag {
    /// Whether `head` (a file's first bytes) starts a bag of format 2.0.
    pub fn sniff(head: &[u8]) -> bool {
        head.starts_with(MAGIC)
    }

    /// Opens a bag on disk. `lenient` skips (and counts) damaged chunks instead of failing.
    pub fn open(path: &Path, lenient: bool) -> Result<Self, EventsError> {
        let f = File::open(path).map_err(|source| EventsError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_reader(BufReader::with_capacity(READ_BUFFER, f), path, lenient)
    }

    /// Reads a bag from any seekable source positioned anywhere (`name` is used in messages):
    /// a file, or bytes in memory for fuzzing. Reads the bag header and the index section.
    pub fn from_reader<R: Read + Seek + Send + 'static>(
        mut reader: R,
        name: &Path,
        lenient: bool,
    ) -> Result<Self, EventsError> {
        let io = |source| EventsError::Io {
            file: name.to_path_buf(),
            source,
        };
        let file_len = reader.seek(SeekFrom::End(0)).map_err(io)?;
        reader.seek(SeekFrom::Start(0)).map_err(io)?;
        let mut src = Source {
            inner: Box::new(reader),
            pos: 0,
        };
        let mut magic = [0u8; MAGIC.len()];
        let have = file_len.min(MAGIC.len() as u64) as usize;
        src.read_exact_at(0, &mut magic[..have]).map_err(io)?;
        if &magic != MAGIC {
            let head = String::from_utf8_lossy(&magic[..have]);
            let message = if head.starts_with("#ROSBAG V") || head.starts_with("#ROSRECORD V") {
                format!(
                    "bag format {:?} is not supported (only 2.0)",
                    head.trim_end_matches('\n')
                )
            } else {
                "not a ROS 1 bag (no \"#ROSBAG V2.0\" line at offset 0)".to_string()
            };
            let kind = if head.starts_with('#') {
                "unsupported_version"
            } else {
                "bad_magic"
            };
            return Err(format_err(name, kind, 0, message));
        }
        let mut layout = Layout {
            file_len,
            data_start: MAGIC.len() as u64,
            data_end: file_len,
            end_is_index: false,
        };
        let mut walker_conns = HashMap::new();
        let mut index = None;
        let mut warnings = Vec::new();
        match read_bag_header(&mut src, name, file_len)? {
            None => {
                // Cut inside the bag header: nothing to read, the walker reports the cut.
                layout.data_start = file_len;
            }
            Some(h) => {
                layout.data_start = h.data_start;
                if h.index_pos >= h.data_start && h.index_pos <= file_len {
                    layout.data_end = h.index_pos;
                    layout.end_is_index = true;
                    match read_index(&mut src, h.index_pos, file_len, &h).map_err(io)? {
                        IndexOutcome::Complete(i) => index = Some(i),
                        IndexOutcome::Cut { index: i, offset } => {
                            warnings.push(Warning::Truncated { offset, file_len });
                            walker_conns = i.connections.into_iter().map(|c| (c.id, c)).collect();
                        }
                        IndexOutcome::Unreadable(reason) => warnings.push(Warning::Other(format!(
                            "{}: the index section at offset {} is unreadable ({reason}); \
                             connections are read from the chunks",
                            name.display(),
                            h.index_pos
                        ))),
                    }
                }
            }
        }
        if let Some(i) = &index {
            for c in &i.connections {
                check_connection_id(name, c.id, layout.data_end)?;
                walker_conns.entry(c.id).or_insert_with(|| c.clone());
            }
        }
        let mut walker = Walker::new(name, lenient, layout, walker_conns);
        walker.warnings = warnings;
        Ok(Self {
            src,
            walker,
            index,
            emitted: HashSet::new(),
            pending: VecDeque::new(),
            topics: None,
            peak: 0,
        })
    }

    /// Counts messages per connection by walking the whole data section (a bag without a
    /// usable index), with a second walker so the stream resumes where it was.
    fn scan_topics(&mut self) -> Result<Vec<TopicCandidate>, EventsError> {
        let w = &self.walker;
        let mut scan = Walker::new(&w.file, w.lenient, w.layout, w.connections.clone());
        let mut counts: HashMap<u32, u64> = HashMap::new();
        while let Some(m) = scan.next_message(&mut self.src)? {
            *counts.entry(m.conn).or_default() += 1;
        }
        self.peak = self.peak.max(scan.peak + self.walker.buffered_bytes());
        let mut conns: Vec<Connection> = scan.connections.into_values().collect();
        conns.sort_by_key(|c| c.id);
        Ok(candidates(&conns, |id| {
            Some(counts.get(&id).copied().unwrap_or(0))
        }))
    }

    fn channel_items(&mut self, conn: u32) -> Result<(), EventsError> {
        let Some(c) = self.walker.connections.get(&conn) else {
            return Err(format_err(
                &self.walker.file,
                "unknown_connection",
                self.walker.holder_offset,
                format!("connection {conn} is not defined"),
            ));
        };
        let id = check_connection_id(&self.walker.file, conn, self.walker.holder_offset)?;
        self.pending.push_back(McapItem::Schema(SchemaRecord {
            id,
            name: c.msg_type.clone(),
            encoding: SCHEMA_ENCODING.to_string(),
        }));
        self.pending.push_back(McapItem::Channel(ChannelRecord {
            id,
            schema_id: id,
            topic: c.topic.clone(),
            message_encoding: MESSAGE_ENCODING.to_string(),
        }));
        self.emitted.insert(conn);
        Ok(())
    }
}

/// One candidate per topic, in connection id order; connections of one topic (several
/// publishers) add up.
fn candidates(conns: &[Connection], count: impl Fn(u32) -> Option<u64>) -> Vec<TopicCandidate> {
    let mut out: Vec<TopicCandidate> = Vec::new();
    for c in conns {
        let n = count(c.id);
        if let Some(existing) = out.iter_mut().find(|t| t.meta.topic == c.topic) {
            existing.messages = existing.messages.zip(n).map(|(a, b)| a + b);
            continue;
        }
        out.push(TopicCandidate {
            meta: c.meta(),
            messages: n,
        });
    }
    out
}

struct BagHeader {
    index_pos: u64,
    conn_count: u32,
    chunk_count: u32,
    data_start: u64,
}

/// The bag header record right after the magic. `None` when the file ends inside it.
fn read_bag_header(
    src: &mut Source,
    name: &Path,
    file_len: u64,
) -> Result<Option<BagHeader>, EventsError> {
    let offset = MAGIC.len() as u64;
    let io = |source| EventsError::Io {
        file: name.to_path_buf(),
        source,
    };
    let left = file_len.saturating_sub(offset);
    if left < 4 {
        return Ok(None);
    }
    let header_len = u64::from(src.u32_at(offset).map_err(io)?);
    if header_len > left - 4 || left - 4 - header_len < 4 {
        return Ok(None);
    }
    if header_len > MAX_HEADER_BYTES {
        return Err(format_err(
            name,
            "bad_record",
            offset,
            format!("bag header length {header_len} is over the limit of {MAX_HEADER_BYTES} bytes"),
        ));
    }
    let mut header = Vec::new();
    src.read_vec_at(offset + 4, header_len, &mut header)
        .map_err(io)?;
    let data_len = u64::from(src.u32_at(offset + 4 + header_len).map_err(io)?);
    if data_len > left - 8 - header_len {
        return Ok(None);
    }
    let bad = |e: String| {
        format_err(
            name,
            "bad_record",
            offset,
            format!("bag header at offset {offset}: {e}"),
        )
    };
    let fields = Fields::parse(&header).map_err(bad)?;
    let op = fields.op().map_err(bad)?;
    if op != op::BAG_HEADER {
        return Err(bad(format!(
            "the first record has op {op:#04x}, not the bag header (0x03)"
        )));
    }
    Ok(Some(BagHeader {
        index_pos: fields.u64("index_pos").map_err(bad)?,
        conn_count: fields.u32("conn_count").map_err(bad)?,
        chunk_count: fields.u32("chunk_count").map_err(bad)?,
        data_start: offset + 8 + header_len + data_len,
    }))
}

impl MessageContainer for Ros1Bag {
    fn next_item(&mut self) -> Result<Option<McapItem>, EventsError> {
        if let Some(item) = self.pending.pop_front() {
            return Ok(Some(item));
        }
        let next = self.walker.next_message(&mut self.src);
        self.peak = self.peak.max(self.walker.peak);
        let Some(m) = next? else {
            return Ok(None);
        };
        if !self.emitted.contains(&m.conn) {
            self.channel_items(m.conn)?;
        }
        // Every registered connection id was checked to fit in 16 bits.
        let id = u16::try_from(m.conn).unwrap_or(u16::MAX);
        let msg = McapItem::Message(MessageRecord {
            channel_id: id,
            sequence: 0,
            log_time: m.time_ns,
            publish_time: m.time_ns,
            data: m.data,
            offset: m.offset,
        });
        if self.pending.is_empty() {
            return Ok(Some(msg));
        }
        self.pending.push_back(msg);
        Ok(self.pending.pop_front())
    }

    fn topics(&mut self) -> Result<Vec<TopicCandidate>, EventsError> {
        if let Some(t) = &self.topics {
            return Ok(t.clone());
        }
        let t = match &self.index {
            Some(index) => {
                let mut conns = index.connections.clone();
                conns.sort_by_key(|c| c.id);
                let counts = index.counts.as_ref();
                candidates(&conns, |id| {
                    counts.map(|c| c.get(&id).copied().unwrap_or(0))
                })
            }
            None => self.scan_topics()?,
        };
        self.topics = Some(t.clone());
        Ok(t)
    }

    fn file(&self) -> &Path {
        &self.walker.file
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.walker.warnings)
    }

    fn skipped_chunks(&self) -> u64 {
        self.walker.skipped_chunks
    }

    fn buffered_bytes(&self) -> usize {
        self.walker.buffered_bytes()
    }

    fn peak_buffered_bytes(&self) -> usize {
        self.peak.max(self.walker.peak).max(self.buffered_bytes())
    }
}

/// Fuzz entry point: reads a whole bag held in memory (index, every item, and the events of
/// every event topic through [`crate::events::topic::TopicDecoder`]); returns the number of
/// messages. Never panics; every failure is an `Err`.
pub fn fuzz_bag(data: &[u8], lenient: bool) -> Result<u64, EventsError> {
    let name = Path::new("fuzz.bag");
    let mut bag = Ros1Bag::from_reader(std::io::Cursor::new(data.to_vec()), name, lenient)?;
    bag.topics()?;
    decode_all(&mut bag)
}

/// Reads every item of a container and decodes the messages of each event topic with its own
/// [`TopicDecoder`] (as `ereformer info` does); returns the number of messages. The fuzz entry
/// points of both container readers share it.
pub fn decode_all(container: &mut dyn MessageContainer) -> Result<u64, EventsError> {
    let file = container.file().to_path_buf();
    let mut registry = Registry::default();
    let mut decoders: HashMap<String, TopicDecoder> = HashMap::new();
    let mut messages = 0u64;
    while let Some(item) = container.next_item()? {
        let Some(msg) = registry.note(item) else {
            continue;
        };
        messages += 1;
        let Some(meta) = registry.meta(msg.channel_id) else {
            continue;
        };
        if MessageKind::from_schema_name(&meta.schema).is_none() {
            continue;
        }
        let decoder = match decoders.entry(meta.topic.clone()) {
            Entry::Occupied(o) => o.into_mut(),
            Entry::Vacant(v) => v.insert(TopicDecoder::new(&file, meta)?),
        };
        decoder.decode(&msg)?;
        while let Some(part) = decoder.next_part() {
            part?;
        }
    }
    Ok(messages)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::events::event::EventBatch;
    use sha2::{Digest, Sha256};
    use std::io::Write;

    /// A fixture of `shared/fixtures/formats`, or `None` (the test then skips) where the
    /// checkout has none.
    pub(crate) fn fixture(name: &str) -> Option<PathBuf> {
        let candidates = [
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/formats"),
            PathBuf::from(std::env::var_os("EREFORMER_SHARED").unwrap_or_default())
                .join("fixtures/formats"),
        ];
        candidates.iter().map(|d| d.join(name)).find(|p| p.exists())
    }

    /// The EXPECTED.json record of a fixture (`formats/EXPECTED.json`, or `../EXPECTED.json`
    /// with `parent`).
    pub(crate) fn expected(name: &str, parent: bool) -> Option<serde_json::Value> {
        let path = fixture(if parent {
            "../EXPECTED.json"
        } else {
            "EXPECTED.json"
        })?;
        let all: serde_json::Value = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
        all["files"].get(name).cloned()
    }

    /// Event facts as EXPECTED.json records them.
    #[derive(Default)]
    pub(crate) struct Stats {
        pub messages: u64,
        pub events: u64,
        pub on: u64,
        pub first_t: Option<i64>,
        pub last_t: Option<i64>,
        pub sum_x: u64,
        pub sum_y: u64,
        pub sum_t: i128,
        pub dropped: u64,
        pub width: u32,
        pub height: u32,
        pub triggers: u64,
        pub trigger_first_t: Option<i64>,
        pub trigger_last_t: Option<i64>,
        pub trigger_sum_t: i128,
        pub trigger_rising: u64,
        pub trigger_sum_id: u64,
        pub encoding: Option<String>,
        sha: Sha256,
    }

    impl Stats {
        pub(crate) fn add(&mut self, b: &EventBatch) {
            self.messages += 1;
            self.dropped += b.dropped;
            self.width = b.width;
            self.height = b.height;
            for e in &b.events {
                self.events += 1;
                self.on += u64::from(e.p);
                self.first_t.get_or_insert(e.t);
                self.last_t = Some(e.t);
                self.sum_x += u64::from(e.x);
                self.sum_y += u64::from(e.y);
                self.sum_t += i128::from(e.t);
                self.sha.update(e.t.to_le_bytes());
                self.sha.update(e.x.to_le_bytes());
                self.sha.update(e.y.to_le_bytes());
                self.sha.update([e.p]);
            }
            for t in &b.triggers {
                self.triggers += 1;
                self.trigger_first_t.get_or_insert(t.t);
                self.trigger_last_t = Some(t.t);
                self.trigger_sum_t += i128::from(t.t);
                self.trigger_rising += u64::from(t.rising);
                self.trigger_sum_id += u64::from(t.id);
            }
        }

        /// Asserts every value of an EXPECTED.json topic record.
        pub(crate) fn check(&self, exp: &serde_json::Value) {
            let n = |k: &str| exp[k].as_u64().unwrap_or_else(|| panic!("{k} missing"));
            let i = |k: &str| exp[k].as_i64().unwrap_or_else(|| panic!("{k} missing"));
            assert_eq!(self.messages, n("messages"), "messages");
            assert_eq!(self.events, n("events"), "events");
            assert_eq!(self.on, n("on"), "on");
            assert_eq!(self.events - self.on, n("off"), "off");
            assert_eq!(self.on, n("sum_p"), "sum_p");
            assert_eq!(self.first_t, Some(i("first_t_us")), "first_t_us");
            assert_eq!(self.last_t, Some(i("last_t_us")), "last_t_us");
            assert_eq!(self.sum_x, n("sum_x"), "sum_x");
            assert_eq!(self.sum_y, n("sum_y"), "sum_y");
            assert_eq!(
                self.sum_t.to_string(),
                exp["sum_t_us"].as_str().unwrap_or(""),
                "sum_t_us"
            );
            let first = i128::from(self.first_t.unwrap_or(0));
            let sum_dt = self.sum_t - first * i128::from(self.events as i64);
            assert_eq!(sum_dt, i128::from(n("sum_dt_us")), "sum_dt_us");
            assert_eq!(self.dropped, n("dropped"), "dropped");
            assert_eq!(u64::from(self.width), n("width"), "width");
            assert_eq!(u64::from(self.height), n("height"), "height");
            assert_eq!(
                self.encoding.as_deref(),
                exp["encoding"].as_str(),
                "encoding"
            );
            let sha: String = self
                .sha
                .clone()
                .finalize()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect();
            assert_eq!(sha, exp["sha256"].as_str().unwrap_or(""), "sha256");
            assert_eq!(self.triggers, n("triggers"), "triggers");
            if self.triggers > 0 {
                assert_eq!(self.trigger_first_t, Some(i("trigger_first_t_us")));
                assert_eq!(self.trigger_last_t, Some(i("trigger_last_t_us")));
                assert_eq!(self.trigger_sum_t, i128::from(i("trigger_sum_t_us")));
                assert_eq!(self.trigger_rising, n("trigger_rising"));
                assert_eq!(self.trigger_sum_id, n("trigger_sum_id"));
            }
        }
    }

    /// Streams a container and decodes `topic` with a [`TopicDecoder`], as the event reader
    /// does; also returns the container's warnings.
    pub(crate) fn decode_topic(
        c: &mut dyn MessageContainer,
        topic: &str,
    ) -> Result<(Stats, Vec<Warning>), EventsError> {
        let file = c.file().to_path_buf();
        let mut registry = Registry::default();
        let mut decoder: Option<TopicDecoder> = None;
        let mut stats = Stats::default();
        while let Some(item) = c.next_item()? {
            let Some(msg) = registry.note(item) else {
                continue;
            };
            let Some(meta) = registry.meta(msg.channel_id) else {
                panic!("message of channel {} before its channel", msg.channel_id);
            };
            if meta.topic != topic {
                continue;
            }
            if decoder.is_none() {
                decoder = Some(TopicDecoder::new(&file, meta)?);
            }
            if let Some(d) = decoder.as_mut() {
                let mut part = Some(d.decode(&msg));
                while let Some(b) = part {
                    stats.add(&b?);
                    part = d.next_part();
                }
                stats.encoding = d.encoding().map(|e| e.name().to_string());
            }
        }
        Ok((stats, c.take_warnings()))
    }

    /// Events of every event topic, counted only (the benches: no hashing in the loop).
    pub(crate) fn count_events(c: &mut dyn MessageContainer) -> u64 {
        let file = c.file().to_path_buf();
        let mut registry = Registry::default();
        let mut decoders: HashMap<String, TopicDecoder> = HashMap::new();
        let mut events = 0u64;
        while let Some(item) = c.next_item().unwrap() {
            let Some(msg) = registry.note(item) else {
                continue;
            };
            let meta = registry.meta(msg.channel_id).unwrap();
            if MessageKind::from_schema_name(&meta.schema).is_none() {
                continue;
            }
            let d = decoders
                .entry(meta.topic.clone())
                .or_insert_with(|| TopicDecoder::new(&file, meta).unwrap());
            events += d.decode(&msg).unwrap().events.len() as u64;
            while let Some(part) = d.next_part() {
                events += part.unwrap().events.len() as u64;
            }
        }
        events
    }

    // ---- a small bag writer, after the format description above ----

    #[derive(Debug, Clone)]
    pub(crate) struct TestConn {
        pub id: u32,
        pub topic: String,
        pub msg_type: String,
    }

    #[derive(Debug, Clone)]
    pub(crate) struct TestMsg {
        pub conn: u32,
        pub time_ns: u64,
        pub data: Vec<u8>,
    }

    fn fields(fs: &[(&str, &[u8])]) -> Vec<u8> {
        let mut out = Vec::new();
        for (name, value) in fs {
            out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.push(b'=');
            out.extend_from_slice(value);
        }
        out
    }

    fn record(fs: &[(&str, &[u8])], data: &[u8]) -> Vec<u8> {
        let h = fields(fs);
        let mut out = Vec::new();
        out.extend_from_slice(&(h.len() as u32).to_le_bytes());
        out.extend_from_slice(&h);
        out.extend_from_slice(&(data.len() as u32).to_le_bytes());
        out.extend_from_slice(data);
        out
    }

    fn time(ns: u64) -> [u8; 8] {
        let sec = (ns / 1_000_000_000) as u32;
        let nsec = (ns % 1_000_000_000) as u32;
        (u64::from(sec) | u64::from(nsec) << 32).to_le_bytes()
    }

    fn conn_record(c: &TestConn) -> Vec<u8> {
        let data = fields(&[
            ("topic", c.topic.as_bytes()),
            ("type", c.msg_type.as_bytes()),
            ("md5sum", b"*"),
            ("message_definition", b""),
        ]);
        record(
            &[
                ("op", &[op::CONNECTION]),
                ("conn", &c.id.to_le_bytes()),
                ("topic", c.topic.as_bytes()),
            ],
            &data,
        )
    }

    fn bag_header(index_pos: u64, conns: u32, chunks: u32) -> Vec<u8> {
        let fs: [(&str, &[u8]); 4] = [
            ("op", &[op::BAG_HEADER]),
            ("index_pos", &index_pos.to_le_bytes()),
            ("conn_count", &conns.to_le_bytes()),
            ("chunk_count", &chunks.to_le_bytes()),
        ];
        let h = fields(&fs);
        // rosbag pads the header record so that the first chunk starts at 4096.
        let pad = 4096 - MAGIC.len() - 8 - h.len();
        record(&fs, &vec![b' '; pad])
    }

    pub(crate) fn compress(compression: &str, body: &[u8]) -> Vec<u8> {
        match compression {
            "bz2" => {
                let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
                e.write_all(body).unwrap();
                e.finish().unwrap()
            }
            "lz4" => {
                let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                e.write_all(body).unwrap();
                let (out, res) = e.finish();
                res.unwrap();
                out
            }
            _ => body.to_vec(),
        }
    }

    /// A complete bag: header, chunks of `per_chunk` messages (each with the connection
    /// records of connections it uses first, then index data records), the index section.
    pub(crate) fn write_bag(
        conns: &[TestConn],
        msgs: &[TestMsg],
        compression: &str,
        per_chunk: usize,
    ) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend(bag_header(0, 0, 0));
        let mut written = HashSet::new();
        let mut chunk_infos = Vec::new();
        for group in msgs.chunks(per_chunk.max(1)) {
            let mut body = Vec::new();
            let mut index: Vec<(u32, Vec<(u64, u32)>)> = Vec::new();
            for m in group {
                if written.insert(m.conn) {
                    let c = conns.iter().find(|c| c.id == m.conn).unwrap();
                    body.extend(conn_record(c));
                }
                let at = body.len() as u32;
                match index.iter_mut().find(|(c, _)| *c == m.conn) {
                    Some((_, v)) => v.push((m.time_ns, at)),
                    None => index.push((m.conn, vec![(m.time_ns, at)])),
                }
                body.extend(record(
                    &[
                        ("op", &[op::MESSAGE_DATA]),
                        ("conn", &m.conn.to_le_bytes()),
                        ("time", &time(m.time_ns)),
                    ],
                    &m.data,
                ));
            }
            let chunk_pos = out.len() as u64;
            let stored = compress(compression, &body);
            out.extend(record(
                &[
                    ("op", &[op::CHUNK]),
                    ("compression", compression.as_bytes()),
                    ("size", &(body.len() as u32).to_le_bytes()),
                ],
                &stored,
            ));
            for (conn, entries) in &index {
                let mut data = Vec::new();
                for (t, at) in entries {
                    data.extend_from_slice(&time(*t));
                    data.extend_from_slice(&at.to_le_bytes());
                }
                out.extend(record(
                    &[
                        ("op", &[op::INDEX_DATA]),
                        ("ver", &1u32.to_le_bytes()),
                        ("conn", &conn.to_le_bytes()),
                        ("count", &(entries.len() as u32).to_le_bytes()),
                    ],
                    &data,
                ));
            }
            let start = group.iter().map(|m| m.time_ns).min().unwrap_or(0);
            let end = group.iter().map(|m| m.time_ns).max().unwrap_or(0);
            chunk_infos.push((chunk_pos, start, end, index));
        }
        let index_pos = out.len() as u64;
        for c in conns {
            out.extend(conn_record(c));
        }
        for (chunk_pos, start, end, index) in &chunk_infos {
            let mut data = Vec::new();
            for (conn, entries) in index {
                data.extend_from_slice(&conn.to_le_bytes());
                data.extend_from_slice(&(entries.len() as u32).to_le_bytes());
            }
            out.extend(record(
                &[
                    ("op", &[op::CHUNK_INFO]),
                    ("ver", &1u32.to_le_bytes()),
                    ("chunk_pos", &chunk_pos.to_le_bytes()),
                    ("start_time", &time(*start)),
                    ("end_time", &time(*end)),
                    ("count", &(index.len() as u32).to_le_bytes()),
                ],
                &data,
            ));
        }
        let header = bag_header(index_pos, conns.len() as u32, chunk_infos.len() as u32);
        out[MAGIC.len()..MAGIC.len() + header.len()].copy_from_slice(&header);
        out
    }

    /// The connections and messages of a bag, read back with this reader.
    pub(crate) fn read_back(c: &mut dyn MessageContainer) -> (Vec<TestConn>, Vec<TestMsg>) {
        let mut schemas = HashMap::new();
        let mut conns = Vec::new();
        let mut msgs = Vec::new();
        while let Some(item) = c.next_item().unwrap() {
            match item {
                McapItem::Schema(s) => {
                    schemas.insert(s.id, s.name);
                }
                McapItem::Channel(ch) => conns.push(TestConn {
                    id: u32::from(ch.id),
                    topic: ch.topic,
                    msg_type: schemas[&ch.schema_id].clone(),
                }),
                McapItem::Message(m) => msgs.push(TestMsg {
                    conn: u32::from(m.channel_id),
                    time_ns: m.log_time,
                    data: m.data,
                }),
            }
        }
        (conns, msgs)
    }

    const TOPIC: &str = "/event_camera/events";

    fn open_bytes(bytes: Vec<u8>, lenient: bool) -> Result<Ros1Bag, EventsError> {
        Ros1Bag::from_reader(std::io::Cursor::new(bytes), Path::new("test.bag"), lenient)
    }

    fn fixture_bag() -> Option<(PathBuf, serde_json::Value)> {
        let path = fixture("prophesee_evt3_ros1.bag")?;
        let exp = expected("prophesee_evt3_ros1.bag", false)?;
        Some((path, exp["topics"][0].clone()))
    }

    fn fixture_parts() -> Option<(Vec<TestConn>, Vec<TestMsg>, serde_json::Value)> {
        let (path, exp) = fixture_bag()?;
        let mut bag = Ros1Bag::open(&path, false).unwrap();
        let (conns, msgs) = read_back(&mut bag);
        Some((conns, msgs, exp))
    }

    #[test]
    fn fixture_bag_matches_expected() {
        let Some((path, exp)) = fixture_bag() else {
            return;
        };
        let mut bag = Ros1Bag::open(&path, false).unwrap();
        let topics = bag.topics().unwrap();
        assert_eq!(topics.len(), 1);
        assert_eq!(topics[0].meta.topic, TOPIC);
        assert_eq!(topics[0].meta.schema, "event_camera_msgs/EventPacket");
        assert_eq!(topics[0].meta.schema_encoding, "ros1msg");
        assert_eq!(topics[0].meta.message_encoding, "ros1");
        assert_eq!(topics[0].messages, Some(517));
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(stats.events, 343_474);
        assert_eq!(stats.triggers, 4_157);
        stats.check(&exp);
        // One chunk (768 KiB as rosbag writes them) and its messages at a time.
        assert!(
            bag.peak_buffered_bytes() < 2 << 20,
            "{}",
            bag.peak_buffered_bytes()
        );
    }

    #[test]
    fn messages_carry_chunk_offsets_and_bag_times() {
        let Some((path, _)) = fixture_bag() else {
            return;
        };
        let mut bag = Ros1Bag::open(&path, false).unwrap();
        let mut offsets = Vec::new();
        let mut last_time = 0;
        let mut first = None;
        while let Some(item) = bag.next_item().unwrap() {
            match item {
                McapItem::Schema(s) => {
                    assert!(first.is_none());
                    first = Some(s);
                }
                McapItem::Channel(c) => {
                    assert_eq!((c.id, c.schema_id, c.topic.as_str()), (0, 0, TOPIC));
                    assert_eq!(c.message_encoding, "ros1");
                }
                McapItem::Message(m) => {
                    if offsets.last() != Some(&m.offset) {
                        offsets.push(m.offset);
                    }
                    assert_eq!(m.log_time, m.publish_time);
                    assert!(m.log_time >= last_time);
                    last_time = m.log_time;
                }
            }
        }
        let s = first.unwrap();
        assert_eq!(
            (s.id, s.name.as_str(), s.encoding.as_str()),
            (0, "event_camera_msgs/EventPacket", "ros1msg")
        );
        // The three chunk records of the file.
        assert_eq!(offsets, [4117, 797_605, 1_586_788]);
        // The last chunk info's end_time (1675956552 s, 394989293 ns), which is also the
        // newest timestamp of the same recording's rosbag2 copy.
        assert_eq!(last_time, 1_675_956_552_394_989_293);
    }

    #[test]
    fn compressed_chunks_give_the_same_events() {
        let Some((conns, msgs, exp)) = fixture_parts() else {
            return;
        };
        for compression in ["bz2", "lz4", "none"] {
            let bytes = write_bag(&conns, &msgs, compression, 100);
            let mut bag = open_bytes(bytes, false).unwrap();
            assert_eq!(
                bag.topics().unwrap()[0].messages,
                Some(517),
                "{compression}"
            );
            let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
            assert!(warnings.is_empty(), "{compression}: {warnings:?}");
            stats.check(&exp);
        }
    }

    #[test]
    fn truncated_bag_keeps_every_complete_message() {
        let Some((path, _)) = fixture_bag() else {
            return;
        };
        let full = std::fs::read(&path).unwrap();
        // Cut inside the second chunk: the first chunk's 240 messages remain.
        let mut bag = open_bytes(full[..1_000_000].to_vec(), false).unwrap();
        assert_eq!(bag.topics().unwrap()[0].messages, Some(240));
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages, 240);
        assert_eq!(
            warnings,
            [Warning::Truncated {
                offset: 797_605,
                file_len: 1_000_000
            }]
        );
        // Cut inside the index section: every message is there, the cut is reported.
        let cut = full.len() - 50;
        let mut bag = open_bytes(full[..cut].to_vec(), false).unwrap();
        assert_eq!(bag.topics().unwrap()[0].messages, Some(517));
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages, 517);
        assert_eq!(
            warnings,
            [Warning::Truncated {
                offset: 2_316_928,
                file_len: cut as u64
            }]
        );
        // A recorder that crashed: index_pos still 0, no index section.
        let index_pos = 2_315_444;
        let mut crashed = full[..index_pos].to_vec();
        let at = find(&crashed, b"index_pos=").unwrap() + 10;
        crashed[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
        let mut bag = open_bytes(crashed, false).unwrap();
        assert_eq!(bag.topics().unwrap()[0].messages, Some(517));
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages, 517);
        assert_eq!(
            warnings,
            [Warning::Truncated {
                offset: index_pos as u64,
                file_len: index_pos as u64
            }]
        );
        // A bz2 bag cut mid-chunk, and one cut inside the bag header.
        let (conns, msgs, _) = fixture_parts().unwrap();
        let bz2 = write_bag(&conns, &msgs, "bz2", 100);
        let mut bag = open_bytes(bz2[..bz2.len() / 2].to_vec(), false).unwrap();
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages % 100, 0);
        assert!(stats.messages > 0);
        assert!(matches!(warnings[..], [Warning::Truncated { .. }]));
        let mut bag = open_bytes(full[..100].to_vec(), false).unwrap();
        assert!(bag.next_item().unwrap().is_none());
        assert_eq!(bag.take_warnings().len(), 1);
    }

    fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
        hay.windows(needle.len()).position(|w| w == needle)
    }

    fn kind_and_offset(r: Result<(Stats, Vec<Warning>), EventsError>) -> (String, Option<u64>) {
        match r {
            Ok((s, w)) => panic!("expected an error, got {} messages, {w:?}", s.messages),
            Err(e) => {
                assert!(e.to_string().contains("test.bag"), "{e}");
                (e.kind().to_string(), e.offset())
            }
        }
    }

    #[test]
    fn hostile_lengths_are_errors_with_offsets() {
        let Some((path, _)) = fixture_bag() else {
            return;
        };
        let full = std::fs::read(&path).unwrap();
        let chunk2 = 797_605usize;
        // The second chunk's data length (after its 41-byte header) claims 4 GiB.
        let mut b = full.clone();
        b[chunk2 + 4 + 41..chunk2 + 8 + 41].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
        let mut bag = open_bytes(b, false).unwrap();
        let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
        assert_eq!(
            got,
            ("record_length_out_of_bounds".into(), Some(chunk2 as u64))
        );
        assert!(bag.peak_buffered_bytes() < 2 << 20);
        // Its header length claims 4 GiB.
        let mut b = full.clone();
        b[chunk2..chunk2 + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let mut bag = open_bytes(b, false).unwrap();
        let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
        assert_eq!(
            got,
            ("record_length_out_of_bounds".into(), Some(chunk2 as u64))
        );
        // Its `size` claims 4 GiB uncompressed; then one byte more than it holds.
        let size_at = chunk2 + find(&full[chunk2..], b"size=").unwrap() + 5;
        for (size, kind) in [
            (u32::MAX, "chunk_uncompressed_size_out_of_bounds"),
            (787_772, "chunk_decompression_failed"),
        ] {
            let mut b = full.clone();
            b[size_at..size_at + 4].copy_from_slice(&size.to_le_bytes());
            let mut bag = open_bytes(b, false).unwrap();
            let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
            assert_eq!(got, (kind.into(), Some(chunk2 as u64)));
        }
        // A message record inside the chunk claims a data length past the chunk's end.
        let inner = chunk2 + 8 + 41 + 4;
        let inner_hl = le_u32(&full[inner - 4..]) as usize;
        let mut b = full.clone();
        b[inner + inner_hl..inner + inner_hl + 4].copy_from_slice(&0x7fff_ffffu32.to_le_bytes());
        let mut bag = open_bytes(b.clone(), false).unwrap();
        let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
        assert_eq!(got, ("chunk_corrupt_records".into(), Some(chunk2 as u64)));
        // Lenient: that chunk (109 messages) is skipped, the others read.
        let mut bag = open_bytes(b, true).unwrap();
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages, 517 - 109);
        assert_eq!(bag.skipped_chunks(), 1);
        assert!(matches!(
            warnings[..],
            [Warning::SkippedChunk {
                offset: 797_605,
                ..
            }]
        ));
        // An unknown compression.
        let comp_at = chunk2 + find(&full[chunk2..], b"compression=").unwrap() + 12;
        let mut b = full.clone();
        b[comp_at..comp_at + 4].copy_from_slice(b"zstd");
        let mut bag = open_bytes(b, false).unwrap();
        let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
        assert_eq!(got, ("unsupported_compression".into(), Some(chunk2 as u64)));
        // A cut-off copy with the same hostile length: the length is the cut, not an error.
        let mut b = full[..2_000_000].to_vec();
        b[chunk2 + 4 + 41..chunk2 + 8 + 41].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
        let mut bag = open_bytes(b, false).unwrap();
        let (stats, warnings) = decode_topic(&mut bag, TOPIC).unwrap();
        assert_eq!(stats.messages, 240);
        assert_eq!(
            warnings,
            [Warning::Truncated {
                offset: chunk2 as u64,
                file_len: 2_000_000
            }]
        );
    }

    #[test]
    fn hostile_compressed_chunks_stay_bounded() {
        let Some((conns, msgs, _)) = fixture_parts() else {
            return;
        };
        for compression in ["bz2", "lz4"] {
            let b = write_bag(&conns, &msgs[..30], compression, 30);
            let size_at = 4096 + find(&b[4096..], b"size=").unwrap() + 5;
            let real = le_u32(&b[size_at..]);
            // A size smaller than the data: decompression stops one byte past it.
            let mut small = b.clone();
            small[size_at..size_at + 4].copy_from_slice(&100u32.to_le_bytes());
            let mut bag = open_bytes(small, false).unwrap();
            let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
            assert_eq!(got, ("chunk_decompression_failed".into(), Some(4096)));
            assert!(bag.peak_buffered_bytes() < b.len() + (1 << 20));
            // A size of 1 GiB: the buffer grows only with the real output.
            let mut big = b.clone();
            big[size_at..size_at + 4].copy_from_slice(&(1u32 << 30).to_le_bytes());
            let mut bag = open_bytes(big, false).unwrap();
            let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
            assert_eq!(got, ("chunk_decompression_failed".into(), Some(4096)));
            assert!(
                bag.peak_buffered_bytes() < 4 * real as usize + (1 << 20),
                "{compression}"
            );
            // Damaged compressed bytes.
            let mut bad = b.clone();
            let body = size_at + 4 + 4;
            for x in &mut bad[body + 10..body + 60] {
                *x ^= 0x5a;
            }
            let mut bag = open_bytes(bad, false).unwrap();
            let got = kind_and_offset(decode_topic(&mut bag, TOPIC));
            assert_eq!(got.1, Some(4096), "{compression}");
        }
    }

    #[test]
    fn not_a_bag_is_an_error_at_offset_zero() {
        for (bytes, kind) in [
            (&b""[..], "bad_magic"),
            (b"#ROSBAG V1.2\nxxxx", "unsupported_version"),
            (b"#ROSRECORD V1.2\n", "unsupported_version"),
            (b"\x89MCAP0\r\n and more bytes", "bad_magic"),
        ] {
            let e = open_bytes(bytes.to_vec(), false).err().unwrap();
            assert_eq!((e.kind(), e.offset()), (kind, Some(0)), "{e}");
        }
        assert!(Ros1Bag::sniff(b"#ROSBAG V2.0\n\x45\x00"));
        assert!(!Ros1Bag::sniff(b"#ROSBAG V1.2\n"));
        // A first record that is not the bag header.
        let mut b = MAGIC.to_vec();
        b.extend(record(&[("op", &[op::CHUNK])], b""));
        let e = open_bytes(b, false).err().unwrap();
        assert_eq!((e.kind(), e.offset()), ("bad_record", Some(13)));
    }

    #[test]
    fn connections_without_index_and_unknown_connections() {
        let conns = vec![
            TestConn {
                id: 0,
                topic: "/a".into(),
                msg_type: "std_msgs/String".into(),
            },
            TestConn {
                id: 1,
                topic: "/a".into(),
                msg_type: "std_msgs/String".into(),
            },
            TestConn {
                id: 2,
                topic: "/b".into(),
                msg_type: "std_msgs/Empty".into(),
            },
        ];
        let msgs: Vec<TestMsg> = (0..10)
            .map(|i| TestMsg {
                conn: i % 3,
                time_ns: 1_000_000_000 + u64::from(i),
                data: vec![i as u8; 3],
            })
            .collect();
        let b = write_bag(&conns, &msgs, "lz4", 4);
        let mut bag = open_bytes(b.clone(), false).unwrap();
        let t = bag.topics().unwrap();
        // Two connections of /a add up.
        assert_eq!(
            t.iter()
                .map(|c| (c.meta.topic.as_str(), c.messages))
                .collect::<Vec<_>>(),
            [("/a", Some(7)), ("/b", Some(3))]
        );
        let (c2, m2) = read_back(&mut bag);
        assert_eq!(c2.len(), 3);
        assert_eq!(
            m2.iter().map(|m| m.data[0]).collect::<Vec<_>>(),
            (0..10).collect::<Vec<u8>>()
        );
        // No index: the connections come from the chunks, the counts from a scan.
        let index_pos = le_u64_at(&b, find(&b, b"index_pos=").unwrap() + 10) as usize;
        let mut bag = open_bytes(b[..index_pos].to_vec(), false).unwrap();
        let t2 = bag.topics().unwrap();
        assert_eq!(t, t2);
        assert_eq!(read_back(&mut bag).1.len(), 10);
        let cut = Warning::Truncated {
            offset: index_pos as u64,
            file_len: index_pos as u64,
        };
        assert_eq!(bag.take_warnings(), [cut]);
        // A message naming a connection that nothing defines.
        let mut b = MAGIC.to_vec();
        b.extend(bag_header(0, 0, 0));
        let body = record(
            &[
                ("op", &[op::MESSAGE_DATA]),
                ("conn", &9u32.to_le_bytes()),
                ("time", &time(5)),
            ],
            b"x",
        );
        b.extend(record(
            &[
                ("op", &[op::CHUNK]),
                ("compression", b"none"),
                ("size", &(body.len() as u32).to_le_bytes()),
            ],
            &body,
        ));
        let mut bag = open_bytes(b, false).unwrap();
        let e = bag.next_item().err().unwrap();
        assert_eq!(
            (e.kind(), e.offset()),
            ("chunk_corrupt_records", Some(4096))
        );
        // A connection id over 16 bits.
        let big = TestConn {
            id: 70_000,
            topic: "/x".into(),
            msg_type: "std_msgs/Empty".into(),
        };
        let b = write_bag(
            &[big],
            &[TestMsg {
                conn: 70_000,
                time_ns: 1,
                data: vec![],
            }],
            "none",
            1,
        );
        let e = open_bytes(b, false).err().unwrap();
        assert_eq!(e.kind(), "connection_id_out_of_range");
    }

    fn le_u64_at(b: &[u8], at: usize) -> u64 {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[at..at + 8]);
        u64::from_le_bytes(a)
    }

    #[test]
    fn depth_images_are_yielded_as_stored() {
        use crate::depth::image_msg::{decode_ros1, encode_ros1, ImageMsg, IMAGE_SCHEMA_NAME_ROS1};
        let depth: Vec<f32> = vec![1.5, f32::NAN, 3.25, 0.5, 10.0, 7.75];
        let img = ImageMsg {
            stamp_ns: 1_504_000_000_123_456_789,
            frame_id: "davis_left".into(),
            height: 2,
            width: 3,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: 12,
            data: depth
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>()
                .into(),
        };
        let data = encode_ros1(&img, 7);
        let conns = [TestConn {
            id: 0,
            topic: "/davis/left/depth_image_raw".into(),
            msg_type: IMAGE_SCHEMA_NAME_ROS1.into(),
        }];
        let msgs = [TestMsg {
            conn: 0,
            time_ns: 1_504_000_000_200_000_000,
            data: data.clone(),
        }];
        for compression in ["none", "bz2", "lz4"] {
            let mut bag = open_bytes(write_bag(&conns, &msgs, compression, 1), false).unwrap();
            let t = bag.topics().unwrap();
            assert_eq!(t[0].meta.schema, "sensor_msgs/Image");
            assert_eq!(t[0].messages, Some(1));
            let items: Vec<McapItem> = std::iter::from_fn(|| bag.next_item().unwrap()).collect();
            let [McapItem::Schema(s), McapItem::Channel(c), McapItem::Message(m)] = &items[..]
            else {
                panic!("{items:?}");
            };
            assert_eq!(
                (s.name.as_str(), s.encoding.as_str()),
                ("sensor_msgs/Image", "ros1msg")
            );
            assert_eq!(
                (c.topic.as_str(), c.message_encoding.as_str()),
                ("/davis/left/depth_image_raw", "ros1")
            );
            assert_eq!(m.data, data);
            assert_eq!(m.log_time, 1_504_000_000_200_000_000);
            let back = decode_ros1(&m.data).unwrap();
            assert_eq!(back.stamp_ns, img.stamp_ns);
            let metres = back.depth_metres().unwrap();
            assert_eq!(metres.dim(), (2, 3));
            assert_eq!(metres[[1, 2]], 7.75);
            assert!(metres[[0, 1]].is_nan());
        }
    }

    #[test]
    fn fuzz_entry_reads_the_fixture() {
        let Some((path, _)) = fixture_bag() else {
            return;
        };
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(fuzz_bag(&bytes, false).unwrap(), 517);
        assert!(fuzz_bag(&bytes[..5000], false).is_ok());
        assert!(fuzz_bag(b"#ROSBAG V2.0\n\xff\xff\xff\xff", false).is_ok());
    }

    /// A small complete bag (30 messages of the fixture, 10 a chunk) for the mutation tests.
    fn small_bag(compression: &str) -> Option<Vec<u8>> {
        static PARTS: std::sync::OnceLock<Option<(Vec<TestConn>, Vec<TestMsg>)>> =
            std::sync::OnceLock::new();
        let parts = PARTS.get_or_init(|| fixture_parts().map(|(c, m, _)| (c, m[..30].to_vec())));
        let (conns, msgs) = parts.as_ref()?;
        Some(write_bag(conns, msgs, compression, 10))
    }

    /// Memory bound of a mutated bag: what it holds, a chunk's worth of decompression growth.
    fn check_bounded(bytes: &[u8], lenient: bool) {
        if let Ok(mut bag) = open_bytes(bytes.to_vec(), lenient) {
            let _ = bag.topics();
            while let Ok(Some(_)) = bag.next_item() {}
            assert!(
                bag.peak_buffered_bytes() <= 40 * bytes.len() + (1 << 20),
                "{}",
                bag.peak_buffered_bytes()
            );
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        #[test]
        fn arbitrary_bytes_never_panic(tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..4096), magic in proptest::prelude::any::<bool>()) {
            let mut bytes = if magic { MAGIC.to_vec() } else { Vec::new() };
            bytes.extend(tail);
            let _ = fuzz_bag(&bytes, false);
            let _ = fuzz_bag(&bytes, true);
            check_bounded(&bytes, false);
        }

        #[test]
        fn mutated_bags_never_panic(
            compression in proptest::sample::select(vec!["none", "bz2", "lz4"]),
            edits in proptest::collection::vec((proptest::prelude::any::<proptest::sample::Index>(), proptest::prelude::any::<u8>()), 1..8),
            cut in proptest::prelude::any::<proptest::sample::Index>(),
            do_cut in proptest::prelude::any::<bool>(),
        ) {
            let Some(mut bytes) = small_bag(compression) else { return Ok(()) };
            // Mostly in the framing: the first 4 KiB header and record headers.
            for (at, v) in edits {
                let i = at.index(bytes.len());
                bytes[i] = v;
            }
            if do_cut {
                bytes.truncate(cut.index(bytes.len()));
            }
            let _ = fuzz_bag(&bytes, false);
            let _ = fuzz_bag(&bytes, true);
            check_bounded(&bytes, true);
        }
    }

    /// `cargo test --release -- --ignored --nocapture bench_ros1_bag`: messages/s and events/s
    /// (best of 20 passes), reading only and reading + decoding every event.
    #[test]
    #[ignore]
    fn bench_ros1_bag() {
        let Some((path, exp)) = fixture_bag() else {
            return;
        };
        let (conns, msgs, _) = fixture_parts().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut files = vec![("prophesee_evt3_ros1.bag (none)".to_string(), path)];
        for c in ["bz2", "lz4"] {
            let p = dir.path().join(format!("evt3_{c}.bag"));
            std::fs::write(&p, write_bag(&conns, &msgs, c, 170)).unwrap();
            files.push((format!("same, {c} chunks"), p));
        }
        // Copies of the fixture written elsewhere (e.g. by `rosbags`' writer), colon-separated.
        for p in std::env::var("ROS1_BAG_BENCH_FILES")
            .unwrap_or_default()
            .split(':')
        {
            if !p.is_empty() {
                let p = PathBuf::from(p);
                let mut bag = Ros1Bag::open(&p, false).unwrap();
                decode_topic(&mut bag, TOPIC).unwrap().0.check(&exp);
                let name = p.file_name().unwrap().to_string_lossy().to_string();
                files.push((name, p));
            }
        }
        for (label, p) in files {
            for decode in [false, true] {
                let reps = 20;
                let mut best = f64::INFINITY;
                let mut events = 0;
                for _ in 0..reps {
                    let t0 = std::time::Instant::now();
                    let mut bag = Ros1Bag::open(&p, false).unwrap();
                    if decode {
                        events = count_events(&mut bag);
                    } else {
                        while let Some(i) = bag.next_item().unwrap() {
                            std::hint::black_box(i);
                        }
                    }
                    best = best.min(t0.elapsed().as_secs_f64());
                }
                let s = best;
                let n = exp["messages"].as_u64().unwrap() as f64;
                let ev = exp["events"].as_u64().unwrap() as f64;
                println!(
                    "{label:34} {:16} {:8.2} ms  {:10.0} msg/s  {:8.1} Mev/s{}",
                    if decode { "read+decode" } else { "read" },
                    s * 1e3,
                    n / s,
                    ev / s / 1e6,
                    if decode {
                        format!(" ({events} events)")
                    } else {
                        String::new()
                    },
                );
            }
        }
    }
}
