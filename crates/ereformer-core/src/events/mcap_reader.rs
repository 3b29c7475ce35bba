//! Streaming MCAP container reader (`docs/formats.md` §6, cited as "formats §N").
//!
//! Records are parsed by the `mcap` crate (`mcap::parse_record`, the sans-io `SummaryReader`); only
//! the 9-byte record framing is walked here (top level and inside chunks), because the crate's
//! linear readers cannot do three things formats §6.4 asks for: report the file offset of the
//! record that failed, tell a cut-off file (warning, keep what was read) from a corrupt record
//! length in a complete file (error), and check a hostile length against the bytes actually left
//! before reading. Chunks are decompressed here with the same `zstd`/`lz4` crates the `mcap` crate
//! uses, into a buffer that grows with the data actually produced and never past the declared (and
//! capped) `uncompressed_size`: the crate's chunk reader would reserve whatever an inner record
//! length claims, which a hostile file controls, and it parses every opcode (its Attachment parser
//! panics on a crafted body). The CRC is checked before any record of the chunk is yielded (a
//! stored CRC of 0 means none).
//!
//! Memory: one record body (the largest record read so far) plus one decompressed chunk and its
//! records, whatever the file length. [`McapReader::buffered_bytes`] reports it.

use std::collections::VecDeque;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::{op, Record};

use super::error::EventsError;

pub(crate) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const PREFIX_LEN: u64 = 9;
/// Footer record: opcode + length + 8 + 8 + 4.
const FOOTER_RECORD_LEN: u64 = 9 + 20;

/// Options of the container reader.
#[derive(Debug, Clone)]
pub struct McapOptions {
    /// Skip (and count) chunks that fail their CRC or cannot be decompressed instead of failing.
    pub lenient: bool,
    /// Largest `uncompressed_size` a chunk may declare (formats §6.2: never allocate it blindly).
    pub max_chunk_bytes: u64,
    /// Largest record accepted when the file length is unknown (a stream).
    pub max_record_bytes: u64,
}

impl Default for McapOptions {
    fn default() -> Self {
        Self {
            lenient: false,
            max_chunk_bytes: 1 << 30,
            max_record_bytes: 1 << 32,
        }
    }
}

/// A Schema record (top level, inside a chunk, or in the summary).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaRecord {
    pub id: u16,
    pub name: String,
    pub encoding: String,
}

/// A Channel record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelRecord {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
}

/// A Message record with its payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MessageRecord {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
    /// File offset of the Message record, or of the Chunk record that holds it.
    pub offset: u64,
}

/// What the container reader yields, in file order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum McapItem {
    Schema(SchemaRecord),
    Channel(ChannelRecord),
    Message(MessageRecord),
}

/// Something the reader recovered from instead of failing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Warning {
    /// The file ends inside the record at `offset` (a recorder that crashed): every complete
    /// message before it was yielded.
    Truncated { offset: u64, file_len: u64 },
    /// Lenient mode skipped a damaged chunk.
    SkippedChunk { offset: u64, reason: String },
    /// A non-event message of the selected topic, or a second event topic in a stream.
    Other(String),
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::Truncated { offset, file_len } => write!(
                f,
                "file is truncated: the record at offset {offset} runs past the end of the file \
                 ({file_len} bytes); every complete message before it was read"
            ),
            Warning::SkippedChunk { offset, reason } => {
                write!(f, "skipped damaged chunk at offset {offset}: {reason}")
            }
            Warning::Other(s) => f.write_str(s),
        }
    }
}

/// What is known about the end of the file before streaming it (from seeking).
#[derive(Debug, Clone, Copy, Default)]
pub struct FileEnd {
    pub file_len: Option<u64>,
    /// Whether the file ends with the magic (complete file, formats §6.4).
    pub ends_with_magic: bool,
    /// `Footer.summary_start` (0 = no summary).
    pub summary_start: u64,
}

impl FileEnd {
    /// Looks at the end of a seekable source, then rewinds it to the start.
    pub fn probe<R: Read + Seek>(src: &mut R) -> std::io::Result<Self> {
        let file_len = src.seek(SeekFrom::End(0))?;
        let mut end = FileEnd {
            file_len: Some(file_len),
            ..Default::default()
        };
        if file_len >= 8 + 8 {
            src.seek(SeekFrom::Start(file_len - 8))?;
            let mut tail = [0u8; 8];
            src.read_exact(&mut tail)?;
            end.ends_with_magic = &tail == MAGIC;
        }
        if end.ends_with_magic && file_len >= 8 + FOOTER_RECORD_LEN + 8 {
            src.seek(SeekFrom::Start(file_len - 8 - FOOTER_RECORD_LEN))?;
            let mut footer = [0u8; FOOTER_RECORD_LEN as usize];
            src.read_exact(&mut footer)?;
            if footer[0] == op::FOOTER {
                if let Ok(Record::Footer(f)) = mcap::parse_record(op::FOOTER, &footer[9..]) {
                    if f.summary_start < file_len {
                        end.summary_start = f.summary_start;
                    }
                }
            }
        }
        src.seek(SeekFrom::Start(0))?;
        Ok(end)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Magic,
    Records,
    Done,
}

/// What [`McapDecoder::next_event`] asks for or gives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum McapEvent {
    /// The next Schema, Channel or Message record.
    Item(McapItem),
    /// Feed at least this many more bytes (or call [`McapDecoder::finish_input`]).
    NeedData(usize),
    /// The end of the data section, or a truncation point (with a [`Warning::Truncated`]).
    End,
}

/// The sans-io core of the container reader: fed byte slices in file order, it yields the
/// Schema, Channel and Message records of the data section, through chunks. Files, streams and
/// bindings share it; [`McapReader`] drives it from any `Read`.
///
/// It holds at most one top-level record (plus what was fed past it) and one decompressed
/// chunk with its records.
pub struct McapDecoder {
    file: PathBuf,
    opts: McapOptions,
    end: FileEnd,
    state: State,
    /// File offset of `buf[start]`.
    pos: u64,
    buf: Vec<u8>,
    start: usize,
    input_done: bool,
    chunk_buf: Vec<u8>,
    pending: VecDeque<McapItem>,
    pending_bytes: usize,
    warnings: Vec<Warning>,
    skipped_chunks: u64,
    peak_buffered: usize,
}

impl McapDecoder {
    /// A decoder for the file called `name` (used in messages). `end` tells what is known about
    /// the end of the file; for a pure stream pass `FileEnd::default()`, and a record that runs
    /// past the end of the input is then the truncation point unless the input ends with the
    /// magic.
    pub fn new(name: &Path, end: FileEnd, opts: McapOptions) -> Self {
        Self {
            file: name.to_path_buf(),
            opts,
            end,
            state: State::Magic,
            pos: 0,
            buf: Vec::new(),
            start: 0,
            input_done: false,
            chunk_buf: Vec::new(),
            pending: VecDeque::new(),
            pending_bytes: 0,
            warnings: Vec::new(),
            skipped_chunks: 0,
            peak_buffered: 0,
        }
    }

    /// A decoder that starts at the record at file offset `offset` of a file whose magic and
    /// earlier records were read before (a reader going back to a chunk it has passed): feed
    /// it the file's bytes from `offset` on.
    pub fn resume_at(name: &Path, end: FileEnd, opts: McapOptions, offset: u64) -> Self {
        Self {
            state: State::Records,
            pos: offset,
            ..Self::new(name, end, opts)
        }
    }

    /// Appends the next bytes of the file.
    pub fn feed(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start >= self.buf.len() / 2 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// No more bytes will come: an incomplete record is then a truncation point.
    pub fn finish_input(&mut self) {
        self.input_done = true;
    }

    pub fn file(&self) -> &Path {
        &self.file
    }

    pub fn file_end(&self) -> FileEnd {
        self.end
    }

    pub fn warnings(&self) -> &[Warning] {
        &self.warnings
    }

    pub fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }

    pub fn skipped_chunks(&self) -> u64 {
        self.skipped_chunks
    }

    /// Bytes held now: input buffer, decompressed chunk and the queued records of that chunk.
    pub fn buffered_bytes(&self) -> usize {
        self.buf.capacity() + self.chunk_buf.capacity() + self.pending_bytes
    }

    /// The largest [`Self::buffered_bytes`] seen so far.
    pub fn peak_buffered_bytes(&self) -> usize {
        self.peak_buffered.max(self.buffered_bytes())
    }

    /// File offset of the next record.
    pub fn position(&self) -> u64 {
        self.pos
    }

    fn available(&self) -> &[u8] {
        &self.buf[self.start..]
    }

    fn consume(&mut self, n: usize) {
        self.start += n;
        self.pos += n as u64;
    }

    fn truncated(&mut self, offset: u64) {
        let file_len = self
            .end
            .file_len
            .unwrap_or(self.pos + self.available().len() as u64);
        log::warn!(
            "{}: truncated at record offset {offset} ({file_len} bytes)",
            self.file.display()
        );
        self.warnings.push(Warning::Truncated { offset, file_len });
        self.state = State::Done;
    }

    fn bad_record(&self, offset: u64, opcode: u8, err: impl std::fmt::Display) -> EventsError {
        EventsError::BadRecord {
            file: self.file.clone(),
            offset,
            opcode,
            reason: err.to_string(),
        }
    }

    /// The next step. After an error the decoder is done.
    pub fn next_event(&mut self) -> Result<McapEvent, EventsError> {
        let result = self.next_event_inner();
        self.peak_buffered = self.peak_buffered.max(self.buffered_bytes());
        if result.is_err() {
            self.state = State::Done;
            self.pending.clear();
            self.pending_bytes = 0;
        }
        result
    }

    fn next_event_inner(&mut self) -> Result<McapEvent, EventsError> {
        loop {
            if let Some(item) = self.pending.pop_front() {
                if let McapItem::Message(m) = &item {
                    self.pending_bytes = self.pending_bytes.saturating_sub(m.data.len());
                }
                return Ok(McapEvent::Item(item));
            }
            match self.state {
                State::Done => return Ok(McapEvent::End),
                State::Magic => {
                    let have = self.available().len();
                    if have < MAGIC.len() && !self.input_done {
                        return Ok(McapEvent::NeedData(MAGIC.len() - have));
                    }
                    if have < MAGIC.len() || &self.available()[..MAGIC.len()] != MAGIC {
                        return Err(EventsError::BadMagic {
                            file: self.file.clone(),
                            offset: 0,
                        });
                    }
                    self.consume(MAGIC.len());
                    self.state = State::Records;
                }
                State::Records => match self.next_record()? {
                    Step::Item(item) => return Ok(McapEvent::Item(item)),
                    Step::Need(n) => return Ok(McapEvent::NeedData(n)),
                    Step::Continue => {}
                },
            }
        }
    }

    /// Handles one top-level record if it is all there.
    fn next_record(&mut self) -> Result<Step, EventsError> {
        let offset = self.pos;
        let have = self.available().len();
        if have < PREFIX_LEN as usize {
            if !self.input_done {
                return Ok(Step::Need(PREFIX_LEN as usize - have));
            }
            // No Footer and no end magic were reached: the recording was cut off here.
            self.truncated(offset);
            return Ok(Step::Continue);
        }
        let prefix = &self.available()[..PREFIX_LEN as usize];
        let opcode = prefix[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..9]);
        let length = u64::from_le_bytes(len_bytes);
        let body_start = offset + PREFIX_LEN;

        // Formats §6.4: check the length against what is left before buffering or allocating.
        if let Some(file_len) = self.end.file_len {
            let left_in_file = file_len.saturating_sub(body_start);
            if self.end.ends_with_magic {
                let (limit_at, limit) = if self.end.summary_start > body_start
                    && opcode != op::FOOTER
                    && opcode != op::DATA_END
                {
                    (self.end.summary_start, "the summary section")
                } else {
                    (file_len.saturating_sub(8), "the end magic")
                };
                let available = limit_at.saturating_sub(body_start);
                if length > available {
                    return Err(EventsError::RecordLengthOutOfBounds {
                        file: self.file.clone(),
                        offset,
                        opcode,
                        length,
                        available,
                        limit,
                    });
                }
            } else if length > left_in_file {
                self.truncated(offset);
                return Ok(Step::Continue);
            }
        } else if length > self.opts.max_record_bytes {
            return Err(EventsError::RecordLengthOutOfBounds {
                file: self.file.clone(),
                offset,
                opcode,
                length,
                available: self.opts.max_record_bytes,
                limit: "the record size limit",
            });
        }

        // Fits in usize: bounded by the file length or by max_record_bytes above.
        let need = PREFIX_LEN as usize + length as usize;
        if have < need {
            if !self.input_done {
                return Ok(Step::Need(need - have));
            }
            // An input whose last bytes are the magic was complete: the length is corrupt.
            if self.end.file_len.is_none() && self.available().ends_with(MAGIC) {
                return Err(EventsError::RecordLengthOutOfBounds {
                    file: self.file.clone(),
                    offset,
                    opcode,
                    length,
                    available: (have - PREFIX_LEN as usize) as u64,
                    limit: "the end of the stream",
                });
            }
            self.truncated(offset);
            return Ok(Step::Continue);
        }

        let buf = std::mem::take(&mut self.buf);
        let body = &buf[self.start + PREFIX_LEN as usize..self.start + need];
        let result = self.handle_record(opcode, offset, body);
        self.buf = buf;
        self.consume(need);
        result
    }

    fn handle_record(&mut self, opcode: u8, offset: u64, body: &[u8]) -> Result<Step, EventsError> {
        match opcode {
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                match parse_data_record(opcode, body, offset)
                    .map_err(|e| self.bad_record(offset, opcode, e))?
                {
                    Some(item) => Ok(Step::Item(item)),
                    None => Ok(Step::Continue),
                }
            }
            op::CHUNK => {
                match self.read_chunk_body(offset, body) {
                    Ok(()) => {}
                    Err(e) if self.opts.lenient && e.is_skippable_chunk_error() => {
                        log::warn!("{e}");
                        self.skipped_chunks += 1;
                        self.warnings.push(Warning::SkippedChunk {
                            offset,
                            reason: e.to_string(),
                        });
                        self.pending.clear();
                        self.pending_bytes = 0;
                    }
                    Err(e) => return Err(e),
                }
                Ok(Step::Continue)
            }
            // The data section ends here; the summary repeats what was streamed.
            op::DATA_END | op::FOOTER => {
                self.state = State::Done;
                Ok(Step::Continue)
            }
            // Header, MessageIndex, Attachment, Metadata, indexes, unknown opcodes: skipped.
            _ => Ok(Step::Continue),
        }
    }

    fn read_chunk_body(&mut self, offset: u64, body: &[u8]) -> Result<(), EventsError> {
        let (header, data) = match mcap::parse_record(op::CHUNK, body) {
            Ok(Record::Chunk { header, data }) => (header, data),
            Ok(other) => {
                let reason = format!("parsed as opcode {:#04x}", other.opcode());
                return Err(self.bad_record(offset, op::CHUNK, reason));
            }
            Err(e) => return Err(self.bad_record(offset, op::CHUNK, e)),
        };
        let declared = header.uncompressed_size;
        if declared > self.opts.max_chunk_bytes {
            return Err(EventsError::ChunkTooLarge {
                file: self.file.clone(),
                offset,
                declared,
                limit: self.opts.max_chunk_bytes,
            });
        }
        let decompression_err = |reason: String| EventsError::ChunkDecompression {
            file: self.file.clone(),
            offset,
            compression: header.compression.clone(),
            reason,
        };
        let mut out = std::mem::take(&mut self.chunk_buf);
        out.clear();
        let records: &[u8] = match header.compression.as_str() {
            "" => {
                if data.len() as u64 != declared {
                    self.chunk_buf = out;
                    return Err(decompression_err(format!(
                        "uncompressed chunk holds {} bytes but declares {declared}",
                        data.len()
                    )));
                }
                &data
            }
            "zstd" | "lz4" => {
                let res = decompress(&header.compression, &data, declared, &mut out);
                if let Err(reason) = res {
                    self.chunk_buf = out;
                    return Err(decompression_err(reason));
                }
                if out.len() as u64 != declared {
                    let reason = format!(
                        "decompressed to {}{} bytes but declares {declared}",
                        out.len(),
                        if out.len() as u64 > declared { "+" } else { "" }
                    );
                    self.chunk_buf = out;
                    return Err(decompression_err(reason));
                }
                &out
            }
            other => {
                self.chunk_buf = out;
                return Err(EventsError::UnsupportedCompression {
                    file: self.file.clone(),
                    offset,
                    compression: other.to_string(),
                });
            }
        };
        if header.uncompressed_crc != 0 {
            let computed = crc32fast::hash(records);
            if computed != header.uncompressed_crc {
                let err = EventsError::ChunkCrc {
                    file: self.file.clone(),
                    offset,
                    stored: header.uncompressed_crc,
                    computed,
                };
                self.chunk_buf = out;
                return Err(err);
            }
        }
        let res = queue_chunk_records(records, offset, &mut self.pending, &mut self.pending_bytes);
        self.chunk_buf = out;
        res.map_err(|reason| EventsError::ChunkRecords {
            file: self.file.clone(),
            offset,
            reason,
        })
    }
}

enum Step {
    Item(McapItem),
    Need(usize),
    Continue,
}

/// Streams the Schema, Channel and Message records of an MCAP file front to back, through
/// chunks, using only the data section (the summary is an optimisation, formats §6.3): a
/// [`McapDecoder`] fed from any `Read`.
pub struct McapReader<R> {
    src: R,
    dec: McapDecoder,
    scratch: Vec<u8>,
}

/// Bytes read from the source at a time.
const READ_SIZE: usize = 64 * 1024;

impl McapReader<std::io::BufReader<std::fs::File>> {
    /// Opens a file on disk.
    pub fn open(path: &Path, opts: McapOptions) -> Result<Self, EventsError> {
        let io = |source| EventsError::Io {
            file: path.to_path_buf(),
            source,
        };
        let mut f =
            std::io::BufReader::with_capacity(READ_SIZE, std::fs::File::open(path).map_err(io)?);
        let end = FileEnd::probe(&mut f).map_err(io)?;
        Ok(Self::with_end(f, path, end, opts))
    }

    /// Opens a file on disk at the record at `offset` (a record offset an earlier reader of
    /// the same file reported, e.g. [`MessageRecord::offset`]): going back costs one chunk,
    /// not the whole file before it.
    pub fn open_at(path: &Path, opts: McapOptions, offset: u64) -> Result<Self, EventsError> {
        let io = |source| EventsError::Io {
            file: path.to_path_buf(),
            source,
        };
        let mut f =
            std::io::BufReader::with_capacity(READ_SIZE, std::fs::File::open(path).map_err(io)?);
        let end = FileEnd::probe(&mut f).map_err(io)?;
        f.seek(std::io::SeekFrom::Start(offset)).map_err(io)?;
        Ok(Self {
            src: f,
            dec: McapDecoder::resume_at(path, end, opts, offset),
            scratch: Vec::new(),
        })
    }
}

impl<R: Read> McapReader<R> {
    /// A reader over any byte source positioned at the file's start (see [`McapDecoder::new`]
    /// for `end`).
    pub fn with_end(src: R, name: &Path, end: FileEnd, opts: McapOptions) -> Self {
        Self {
            src,
            dec: McapDecoder::new(name, end, opts),
            scratch: Vec::new(),
        }
    }

    pub fn file(&self) -> &Path {
        self.dec.file()
    }

    pub fn file_end(&self) -> FileEnd {
        self.dec.file_end()
    }

    pub fn warnings(&self) -> &[Warning] {
        self.dec.warnings()
    }

    pub fn take_warnings(&mut self) -> Vec<Warning> {
        self.dec.take_warnings()
    }

    pub fn skipped_chunks(&self) -> u64 {
        self.dec.skipped_chunks()
    }

    /// Bytes the reader holds now (decoder buffers and the read buffer).
    pub fn buffered_bytes(&self) -> usize {
        self.dec.buffered_bytes() + self.scratch.capacity()
    }

    /// The largest [`Self::buffered_bytes`] seen so far.
    pub fn peak_buffered_bytes(&self) -> usize {
        self.dec.peak_buffered_bytes() + self.scratch.capacity()
    }

    /// File offset of the next record.
    pub fn position(&self) -> u64 {
        self.dec.position()
    }

    /// The next Schema, Channel or Message record in file order; `None` at the end of the data
    /// section (or at a truncation point, with a [`Warning::Truncated`]).
    pub fn next_item(&mut self) -> Result<Option<McapItem>, EventsError> {
        loop {
            match self.dec.next_event()? {
                McapEvent::Item(item) => return Ok(Some(item)),
                McapEvent::End => return Ok(None),
                McapEvent::NeedData(_) => {
                    if self.scratch.is_empty() {
                        self.scratch = vec![0; READ_SIZE];
                    }
                    let n = loop {
                        match self.src.read(&mut self.scratch) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(source) => {
                                return Err(EventsError::Io {
                                    file: self.dec.file().to_path_buf(),
                                    source,
                                })
                            }
                        }
                    };
                    if n == 0 {
                        self.dec.finish_input();
                    } else {
                        self.dec.feed(&self.scratch[..n]);
                    }
                }
            }
        }
    }
}

/// Decompresses a zstd or lz4 (frame) chunk into `out`, reading at most `declared + 1` bytes of
/// output so a lying header shows as a size mismatch instead of unbounded growth.
fn decompress(
    compression: &str,
    data: &[u8],
    declared: u64,
    out: &mut Vec<u8>,
) -> Result<(), String> {
    let cap = declared.saturating_add(1);
    let res = match compression {
        "zstd" => zstd::stream::read::Decoder::with_buffer(data)
            .and_then(|d| d.take(cap).read_to_end(out)),
        _ => lz4::Decoder::new(data).and_then(|d| d.take(cap).read_to_end(out)),
    };
    res.map(|_| ()).map_err(|e| e.to_string())
}

fn parse_data_record(opcode: u8, body: &[u8], offset: u64) -> Result<Option<McapItem>, String> {
    match mcap::parse_record(opcode, body).map_err(|e| e.to_string())? {
        Record::Schema { header, .. } => Ok(Some(McapItem::Schema(SchemaRecord {
            id: header.id,
            name: header.name,
            encoding: header.encoding,
        }))),
        Record::Channel(c) => Ok(Some(McapItem::Channel(ChannelRecord {
            id: c.id,
            schema_id: c.schema_id,
            topic: c.topic,
            message_encoding: c.message_encoding,
        }))),
        Record::Message { header, data } => Ok(Some(McapItem::Message(MessageRecord {
            channel_id: header.channel_id,
            sequence: header.sequence,
            log_time: header.log_time,
            publish_time: header.publish_time,
            data: data.into_owned(),
            offset,
        }))),
        _ => Ok(None),
    }
}

/// Walks the records of a verified, decompressed chunk and queues its Schema, Channel and
/// Message records. The framing is walked here rather than with the crate's `ChunkReader`,
/// which parses every opcode it meets: its Attachment parser panics on a crafted body (see the
/// test below), and a chunk may only hold Schema, Channel and Message records (formats §6.2), so
/// only those reach `mcap::parse_record`.
fn queue_chunk_records(
    records: &[u8],
    offset: u64,
    out: &mut VecDeque<McapItem>,
    out_bytes: &mut usize,
) -> Result<(), String> {
    let mut pos = 0usize;
    while pos < records.len() {
        let rest = &records[pos..];
        let Some((prefix, after)) = rest.split_first_chunk::<9>() else {
            return Err(format!(
                "{} trailing bytes at chunk byte {pos}, fewer than a record prefix",
                rest.len()
            ));
        };
        let opcode = prefix[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..]);
        let len = u64::from_le_bytes(len_bytes);
        if len > after.len() as u64 {
            return Err(format!(
                "record (opcode {opcode:#04x}) at chunk byte {pos} declares length {len}, but \
                 only {} bytes remain",
                after.len()
            ));
        }
        let body = &after[..len as usize];
        if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            let item = parse_data_record(opcode, body, offset)
                .map_err(|e| format!("record (opcode {opcode:#04x}) at chunk byte {pos}: {e}"))?;
            if let Some(item) = item {
                if let McapItem::Message(m) = &item {
                    *out_bytes += m.data.len();
                }
                out.push_back(item);
            }
        }
        pos += 9 + len as usize;
    }
    Ok(())
}

/// Whether the summary section (from `summary_start` to the Footer) is well framed and holds no
/// record the crate's `SummaryReader` could choke on: it parses every record it meets, and its
/// Attachment parser panics on a crafted body. Attachments never belong in a summary.
fn summary_is_safe<R: Read + Seek>(src: &mut R, end: &FileEnd) -> Option<bool> {
    let file_len = end.file_len?;
    let footer_at = file_len.checked_sub(8 + FOOTER_RECORD_LEN)?;
    let mut pos = end.summary_start;
    src.seek(SeekFrom::Start(pos)).ok()?;
    while pos < footer_at {
        let mut prefix = [0u8; 9];
        src.read_exact(&mut prefix).ok()?;
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..]);
        let len = u64::from_le_bytes(len_bytes);
        if prefix[0] == op::ATTACHMENT || len > footer_at.saturating_sub(pos + 9) {
            return Some(false);
        }
        pos += 9 + len;
        src.seek(SeekFrom::Start(pos)).ok()?;
    }
    Some(pos == footer_at)
}

/// Schemas, channels and per-channel message counts from the summary section, read with the
/// crate's sans-io `SummaryReader`. `None` when the file has no (readable) summary.
pub fn read_summary<R: Read + Seek>(src: &mut R, end: &FileEnd) -> Option<mcap::Summary> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    if !end.ends_with_magic || end.summary_start == 0 {
        return None;
    }
    let safe = summary_is_safe(src, end);
    src.seek(SeekFrom::Start(0)).ok()?;
    if safe != Some(true) {
        return None;
    }
    let file_len = src.seek(SeekFrom::End(0)).ok()?;
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(file_len)
            .with_record_length_limit(64 << 20),
    );
    while let Some(event) = reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(n) => {
                let n = n.min(1 << 20);
                let read = src.read(reader.insert(n)).ok()?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = src.seek(to).ok()?;
                reader.notify_seeked(pos);
            }
        }
    }
    src.seek(SeekFrom::Start(0)).ok()?;
    reader.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Magic, one Schema record, then whatever `tail` is.
    fn file_with(tail: &[u8]) -> Vec<u8> {
        let mut body = Vec::new();
        body.extend(1u16.to_le_bytes());
        for s in ["dvs_msgs/EventArray", "ros1msg"] {
            body.extend((s.len() as u32).to_le_bytes());
            body.extend(s.as_bytes());
        }
        body.extend(0u32.to_le_bytes());
        let mut f = MAGIC.to_vec();
        f.push(op::SCHEMA);
        f.extend((body.len() as u64).to_le_bytes());
        f.extend(body);
        f.extend(tail);
        f
    }

    fn drain(bytes: &[u8], end: FileEnd) -> (Vec<McapItem>, Result<(), EventsError>, Vec<Warning>) {
        let mut r = McapReader::with_end(bytes, Path::new("t.mcap"), end, McapOptions::default());
        let mut items = Vec::new();
        loop {
            match r.next_item() {
                Ok(Some(i)) => items.push(i),
                Ok(None) => return (items, Ok(()), r.take_warnings()),
                Err(e) => return (items, Err(e), r.take_warnings()),
            }
        }
    }

    #[test]
    fn cut_record_is_a_truncation_but_a_long_length_before_the_magic_is_corrupt() {
        // A Message record declaring 100 bytes with 10 present, no end magic: truncated.
        let mut tail = vec![op::MESSAGE];
        tail.extend(100u64.to_le_bytes());
        tail.extend([0u8; 10]);
        let f = file_with(&tail);
        let (items, res, warnings) = drain(&f, FileEnd::default());
        assert!(res.is_ok());
        assert_eq!(items.len(), 1);
        assert!(
            matches!(warnings[..], [Warning::Truncated { offset, .. }] if offset == f.len() as u64 - 19)
        );
        // The same with the magic after it: a corrupt length, in a stream and in a file.
        let mut tail2 = tail.clone();
        tail2.extend(MAGIC);
        let f = file_with(&tail2);
        let (_, res, _) = drain(&f, FileEnd::default());
        assert_eq!(res.unwrap_err().kind(), "record_length_out_of_bounds");
        let end = FileEnd::probe(&mut std::io::Cursor::new(&f)).unwrap();
        assert!(end.ends_with_magic);
        let (_, res, _) = drain(&f, end);
        let e = res.unwrap_err();
        assert_eq!(e.offset(), Some(f.len() as u64 - 27));
        // Fewer than 9 bytes left: truncated too.
        let f = file_with(&[op::MESSAGE, 1, 2]);
        let (_, res, warnings) = drain(&f, FileEnd::default());
        assert!(res.is_ok() && matches!(warnings[..], [Warning::Truncated { .. }]));
    }

    #[test]
    fn hostile_chunk_sizes_are_rejected_before_allocating() {
        let mut chunk = Vec::new();
        chunk.extend(0u64.to_le_bytes());
        chunk.extend(0u64.to_le_bytes());
        chunk.extend((1u64 << 62).to_le_bytes());
        chunk.extend(0u32.to_le_bytes());
        chunk.extend(4u32.to_le_bytes());
        chunk.extend(b"zstd");
        chunk.extend(4u64.to_le_bytes());
        chunk.extend([1, 2, 3, 4]);
        let mut tail = vec![op::CHUNK];
        tail.extend((chunk.len() as u64).to_le_bytes());
        tail.extend(chunk);
        let f = file_with(&tail);
        let (_, res, _) = drain(&f, FileEnd::default());
        assert_eq!(
            res.unwrap_err().kind(),
            "chunk_uncompressed_size_out_of_bounds"
        );
    }

    #[test]
    fn records_other_than_schema_channel_message_inside_a_chunk_are_not_parsed() {
        // A 32-byte Attachment body whose header fills it: the crate's attachment parser would
        // slice past its CRC field. Chunks hold only Schema/Channel/Message (formats §6.2).
        let mut att = Vec::new();
        att.extend(0u64.to_le_bytes());
        att.extend(0u64.to_le_bytes());
        att.extend(0u32.to_le_bytes());
        att.extend(0u32.to_le_bytes());
        att.extend(0u64.to_le_bytes());
        let mut records = vec![op::ATTACHMENT];
        records.extend((att.len() as u64).to_le_bytes());
        records.extend(att);
        let mut q = VecDeque::new();
        let mut n = 0;
        let res =
            std::panic::catch_unwind(move || queue_chunk_records(&records, 0, &mut q, &mut n));
        assert!(res.is_ok(), "panicked");
    }
}
