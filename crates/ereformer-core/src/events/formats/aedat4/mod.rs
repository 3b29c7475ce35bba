//! iniVation AEDAT 4.0 (DV, dv-processing): events of one stream, streamed packet by packet.
//!
//! # The format
//!
//! ```text
//! "#!AER-DAT4.0\r\n"                     14 bytes
//! int32 size, IOHeader (FlatBuffer "IOHE") size bytes, never compressed:
//!     compression: int32   NONE 0, LZ4 1, LZ4_HIGH 2, ZSTD 3, ZSTD_HIGH 4
//!     dataTablePosition: int64 (-1: none)   infoNode: string (XML, see `streams`)
//! packets, back to back, up to dataTablePosition (or the end of the file):
//!     int32 stream id, int32 size        the 8-byte packet header
//!     size bytes: one LZ4 frame, one zstd frame or the raw bytes, per `compression`,
//!                 holding a size-prefixed FlatBuffer whose file identifier is the stream's
//!                 typeIdentifier
//! FileDataTable (FlatBuffer "FTAB", size-prefixed, compressed like the packets) from
//! dataTablePosition to the end of the file: per packet its ByteOffset (the packet *body*, 8
//! bytes after its header), stream id, size, element count and time range.
//! ```
//!
//! `EVTS` packets are `EventPacket { elements: [Event] }` with `Event` a 16-byte struct
//! `{ t: int64 (µs, Unix time as DV writes it), x: int16, y: int16, on: bool, 3 padding }`.
//! `TRIG` packets are `TriggerPacket { elements: [Trigger] }` where `Trigger` is a *table*
//! `{ timestamp: int64, type: TriggerType (int8) }` (dv-processing 2.1 writes tables, with the
//! type left out when it is the default 0). Frames (`FRME`), IMU samples (`IMUS`) and other
//! types are skipped unread and counted.
//!
//! # Why it is built this way
//!
//! - Packets are read front to back and the FileDataTable is never needed: a recorder that
//!   crashed leaves no table (and `dataTablePosition` = -1), yet every complete packet is
//!   there. Where the table exists (a seekable source), it is read once at open and each
//!   packet header is checked against it: a header size that disagrees with the table, or
//!   that runs past the table, is corruption (`packet_size_out_of_bounds` at the packet
//!   header), never a reason to allocate. Readers that follow the table blindly (dv-processing)
//!   or the header blindly (`aedat`, faery: they allocate the declared size) both miss this.
//! - Without a table, a packet that runs past the end of the file is a file cut off mid-packet:
//!   every packet before it is yielded, then [`Warning::Truncated`].
//! - Memory is one compressed and one decompressed packet: bodies are read into buffers that
//!   grow with the bytes that actually arrive, decompressed into a buffer capped at
//!   [`MAX_PACKET_BYTES`], and a packet with more than [`MAX_BATCH_EVENTS`] events is cut into
//!   several batches from the same buffer. Skipped packets are streamed past, not held.
//! - FlatBuffers are read with a small bounds-checked walker (`flatbuffer.rs`) instead of the
//!   `flatbuffers` crate: the crate reads through generated code and `unsafe` accessors that
//!   are only sound after its verifier has run on exactly the same schema, and there is no
//!   schema compiler in the build; four tables are read here, and the walker checks every
//!   offset it follows with the verifier's rules, then hands the event vector to the decode
//!   loop as one byte slice (16 bytes an event, no per-event offset checks).
//! - LZ4 frames are decoded by liblz4 (through the `lz4` crate's bindings, `lz4_frame.rs`) in
//!   one call over the whole packet, straight into the output buffer: the crate's `Read`
//!   adapter stages every byte through two extra copies, a quarter of the decode time. zstd
//!   goes through the `zstd` crate's reader. Both are the crates the MCAP reader already uses.
//!   The XML goes through `roxmltree` with DTDs refused.
//!
//! Events outside the stream's `sizeX` x `sizeY` (and negative coordinates) are dropped and
//! counted. Triggers of the selected camera's `TRIG` streams are returned as [`Trigger`]s
//! (see [`trigger_edge`] for the mapping).

mod flatbuffer;
mod lz4_frame;
mod streams;

#[cfg(test)]
mod tests;

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::events::error::EventsError;
use crate::events::event::{Event, EventBatch, EventSink, Trigger};
use crate::events::formats::{EventStream, StreamDescription, MAX_BATCH_EVENTS};
use crate::events::mcap_reader::Warning;

use flatbuffer::{Buffer, FlatError};
pub use streams::StreamInfo;

/// The 14 bytes every AEDAT 4.0 file starts with.
pub const MAGIC: &[u8; 14] = b"#!AER-DAT4.0\r\n";
/// Largest IOHeader accepted (DV's are a few KiB: the XML of a handful of streams).
pub const MAX_HEADER_BYTES: u64 = 16 << 20;
/// Largest packet decoded, compressed or decompressed (DV packets are tens of KiB).
pub const MAX_PACKET_BYTES: u64 = 256 << 20;
/// Largest FileDataTable accepted, compressed or decompressed (about 60 bytes a packet).
pub const MAX_DATA_TABLE_BYTES: u64 = 256 << 20;

const FORMAT: &str = "aedat4";
const EVENT_BYTES: usize = 16;
const PACKET_HEADER_BYTES: u64 = 8;

/// True if `head` (the first bytes of a file) starts with the AEDAT 4.0 magic.
pub fn sniff(head: &[u8]) -> bool {
    head.starts_with(MAGIC)
}

/// The `compression` of the IOHeader; every packet and the data table use it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Lz4,
    Lz4High,
    Zstd,
    ZstdHigh,
}

impl Compression {
    fn from_i32(v: i32) -> Option<Self> {
        Some(match v {
            0 => Self::None,
            1 => Self::Lz4,
            2 => Self::Lz4High,
            3 => Self::Zstd,
            4 => Self::ZstdHigh,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Lz4 => "lz4",
            Self::Lz4High => "lz4_high",
            Self::Zstd => "zstd",
            Self::ZstdHigh => "zstd_high",
        }
    }
}

/// What the IOHeader says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Aedat4Header {
    pub compression: Compression,
    /// `dataTablePosition`, `None` where the file has none (-1, or left out).
    pub data_table_position: Option<u64>,
    /// The `infoNode` XML.
    pub info_node: String,
    /// The streams it declares, in document order.
    pub streams: Vec<StreamInfo>,
    /// File offset of the first packet header.
    pub data_start: u64,
}

/// One packet of the FileDataTable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct TableEntry {
    /// File offset of the packet header (the table's ByteOffset less the 8-byte header).
    packet_offset: u64,
    stream_id: i32,
    size: i32,
}

/// Reads the magic and the IOHeader from the start of `src`.
pub fn read_header<R: Read>(
    src: &mut R,
    file: &Path,
    file_len: Option<u64>,
) -> Result<Aedat4Header, EventsError> {
    let ferr = |kind, offset, message: String| format_error(file, kind, offset, message);
    let mut magic = [0u8; 14];
    let n = read_full(src, &mut magic).map_err(|e| io_error(file, e))?;
    if &magic[..] != MAGIC {
        let (kind, what) = if n < MAGIC.len() && magic[..n] == MAGIC[..n] {
            (
                "header_truncated",
                "the file ends inside the AEDAT 4.0 magic",
            )
        } else {
            (
                "bad_magic",
                "not an AEDAT 4.0 file (no \"#!AER-DAT4.0\\r\\n\" magic)",
            )
        };
        return Err(ferr(kind, 0, what.to_string()));
    }
    let mut size = [0u8; 4];
    if read_full(src, &mut size).map_err(|e| io_error(file, e))? < 4 {
        return Err(ferr(
            "header_truncated",
            14,
            "the file ends before the IOHeader size".into(),
        ));
    }
    let size = i32::from_le_bytes(size);
    let left = file_len.map(|l| l.saturating_sub(18));
    let size_ok = u64::try_from(size)
        .ok()
        .filter(|&s| (8..=MAX_HEADER_BYTES).contains(&s) && left.is_none_or(|l| s <= l));
    let Some(size) = size_ok else {
        return Err(ferr(
            "header_size_out_of_bounds",
            14,
            format!(
                "IOHeader declares {size} bytes (allowed 8..={MAX_HEADER_BYTES}{})",
                left.map_or(String::new(), |l| format!(", {l} bytes left in the file"))
            ),
        ));
    };
    let mut body = Vec::new();
    src.take(size)
        .read_to_end(&mut body)
        .map_err(|e| io_error(file, e))?;
    if (body.len() as u64) < size {
        return Err(ferr(
            "header_truncated",
            14,
            format!(
                "IOHeader declares {size} bytes, the file ends after {}",
                body.len()
            ),
        ));
    }
    let bad = |e: FlatError| ferr("bad_header", 18, format!("IOHeader FlatBuffer: {e}"));
    let root = Buffer::new(&body).root().map_err(bad)?;
    let compression_code = root.i32(0, 0).map_err(bad)?;
    let position = root.i64(1, -1).map_err(bad)?;
    let info_node = root.string(2).map_err(bad)?.unwrap_or("").to_string();
    let Some(compression) = Compression::from_i32(compression_code) else {
        return Err(ferr(
            "unsupported_compression",
            18,
            format!("IOHeader compression {compression_code} (supported: 0 none, 1 lz4, 2 lz4_high, 3 zstd, 4 zstd_high)"),
        ));
    };
    let streams = streams::parse(&info_node)
        .map_err(|e| ferr("bad_info_node", 18, format!("IOHeader infoNode XML: {e}")))?;
    Ok(Aedat4Header {
        compression,
        data_table_position: u64::try_from(position).ok(),
        info_node,
        streams,
        data_start: 18 + size,
    })
}

/// The streams an AEDAT 4.0 file declares (reads the header only), for `info`.
pub fn read_streams(path: impl AsRef<Path>) -> Result<Vec<StreamInfo>, EventsError> {
    let path = path.as_ref();
    let f = File::open(path).map_err(|e| io_error(path, e))?;
    let len = f.metadata().map_err(|e| io_error(path, e))?.len();
    Ok(read_header(&mut BufReader::new(f), path, Some(len))?.streams)
}

/// Where the packets stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DataEnd {
    /// At the data table: a packet that runs past it is corrupt.
    Table(u64),
    /// At the end of the file (no usable table): a packet that runs past it was cut off.
    Eof,
}

/// The packet being cut into batches; its elements lie in `Aedat4Stream::body`.
#[derive(Debug, Clone, Copy)]
struct Pending {
    /// File offset of the packet header.
    offset: u64,
    /// Events: the 16-byte records from `start` (a position in `body`). Triggers: the
    /// packet's (verified) vector of Trigger tables, found again from the root.
    triggers: bool,
    start: usize,
    count: usize,
    next: usize,
}

enum Step {
    Continue,
    End,
}

/// Totals of [`decode_bytes`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeTotals {
    pub batches: u64,
    pub events: u64,
    pub triggers: u64,
    pub dropped: u64,
    pub warnings: u64,
}

/// Decodes a whole in-memory AEDAT 4.0 file (the data table included): the entry point for
/// fuzzing.
pub fn decode_bytes(data: &[u8]) -> Result<DecodeTotals, EventsError> {
    let mut s = Aedat4Stream::from_seekable(std::io::Cursor::new(data), "<memory>", None)?;
    let mut t = DecodeTotals::default();
    while let Some(b) = s.next_batch()? {
        t.batches += 1;
        t.events += b.events.len() as u64;
        t.triggers += b.triggers.len() as u64;
        t.dropped += b.dropped;
    }
    t.warnings = s.take_warnings().len() as u64;
    Ok(t)
}

/// One event stream of an AEDAT 4.0 file (and its camera's triggers), in bounded batches.
pub struct Aedat4Stream<R: Read + Send> {
    file: PathBuf,
    reader: R,
    header: Aedat4Header,
    desc: StreamDescription,
    /// Index into `header.streams` of the event stream read.
    selected: usize,
    /// Ids of the trigger streams whose triggers are returned.
    trigger_ids: Vec<i32>,
    file_len: Option<u64>,
    data_end: DataEnd,
    /// The header names a data table past the end of the file: the file was cut.
    table_beyond_eof: bool,
    /// The FileDataTable, sorted by packet offset, while it agrees with the packets walked.
    table: Option<Vec<TableEntry>>,
    /// File offset of the next byte to read.
    pos: u64,
    decompressor: Decompressor,
    compressed: PacketBuffer,
    /// The current packet's FlatBuffer (decompressed, or the raw body when uncompressed).
    body: PacketBuffer,
    pending: Option<Pending>,
    batch_index: u64,
    event_packets: u64,
    skipped: Vec<(String, u64)>,
    warnings: Vec<Warning>,
    done: bool,
}

impl Aedat4Stream<BufReader<File>> {
    /// Opens a file and selects the event stream named (or numbered) `stream`, by default the
    /// first `EVTS` stream. Reads the data table, when there is one, to check packet sizes.
    pub fn open(path: impl AsRef<Path>, stream: Option<&str>) -> Result<Self, EventsError> {
        let path = path.as_ref();
        let f = File::open(path).map_err(|e| io_error(path, e))?;
        Self::from_seekable(BufReader::with_capacity(1 << 16, f), path, stream)
    }
}

impl<R: Read + Seek + Send> Aedat4Stream<R> {
    /// Like [`Aedat4Stream::open`] over any seekable source (a file, an in-memory `Cursor`),
    /// read from its start.
    pub fn from_seekable(
        mut reader: R,
        file: impl Into<PathBuf>,
        stream: Option<&str>,
    ) -> Result<Self, EventsError> {
        let file = file.into();
        let file_len = reader
            .seek(SeekFrom::End(0))
            .and_then(|l| reader.seek(SeekFrom::Start(0)).map(|_| l))
            .map_err(|e| io_error(&file, e))?;
        let header = read_header(&mut reader, &file, Some(file_len))?;
        let mut s = Self::with_header(reader, file, header, Some(file_len), stream)?;
        if let DataEnd::Table(p) = s.data_end {
            match s.read_data_table(p, file_len) {
                Ok(t) => s.table = Some(t),
                Err(why) => s.warnings.push(Warning::Other(format!(
                    "{}: the data table at offset {p} is unreadable ({why}); packets are read \
                     without it",
                    s.file.display()
                ))),
            }
            let start = s.header.data_start;
            s.reader
                .seek(SeekFrom::Start(start))
                .map_err(|e| io_error(&s.file, e))?;
        }
        Ok(s)
    }

    fn read_data_table(&mut self, p: u64, file_len: u64) -> Result<Vec<TableEntry>, String> {
        self.reader
            .seek(SeekFrom::Start(p))
            .map_err(|e| e.to_string())?;
        let mut raw = PacketBuffer::default();
        let input = (&mut self.reader).take(file_len.saturating_sub(p));
        raw.fill_from(input, MAX_DATA_TABLE_BYTES)
            .map_err(|e| e.to_string())?;
        if self.header.compression == Compression::None {
            return parse_data_table(raw.bytes());
        }
        let mut out = PacketBuffer::default();
        self.decompressor
            .run(raw.bytes(), &mut out, MAX_DATA_TABLE_BYTES)?;
        parse_data_table(out.bytes())
    }
}

/// The FileDataTable's entries, sorted by packet offset.
fn parse_data_table(data: &[u8]) -> Result<Vec<TableEntry>, String> {
    let buf = Buffer::size_prefixed(data).map_err(|e| e.to_string())?;
    if buf.identifier() != Some(*b"FTAB") {
        return Err("no FTAB identifier".into());
    }
    let root = buf.root().map_err(|e| e.to_string())?;
    let Some(defs) = root.vector(0, 4).map_err(|e| e.to_string())? else {
        return Ok(Vec::new());
    };
    let mut entries = Vec::with_capacity(defs.len());
    for i in 0..defs.len() {
        let def = defs.table(i).map_err(|e| e.to_string())?;
        let byte_offset = def.i64(0, 0).map_err(|e| e.to_string())?;
        let info = def
            .inline_struct::<8>(1)
            .map_err(|e| e.to_string())?
            .unwrap_or([0; 8]);
        let packet_offset = u64::try_from(byte_offset)
            .ok()
            .and_then(|o| o.checked_sub(PACKET_HEADER_BYTES))
            .ok_or_else(|| format!("entry {i} has ByteOffset {byte_offset}"))?;
        entries.push(TableEntry {
            packet_offset,
            stream_id: i32::from_le_bytes([info[0], info[1], info[2], info[3]]),
            size: i32::from_le_bytes([info[4], info[5], info[6], info[7]]),
        });
    }
    entries.sort_by_key(|e| e.packet_offset);
    Ok(entries)
}

impl<R: Read + Send> Aedat4Stream<R> {
    /// Reads the header from `reader` (positioned at the start of the file) and streams from
    /// there; no data table is read. `file_len`, where known, tells a cut-off packet apart.
    pub fn from_reader(
        mut reader: R,
        file: impl Into<PathBuf>,
        file_len: Option<u64>,
        stream: Option<&str>,
    ) -> Result<Self, EventsError> {
        let file = file.into();
        let header = read_header(&mut reader, &file, file_len)?;
        Self::with_header(reader, file, header, file_len, stream)
    }

    fn with_header(
        reader: R,
        file: PathBuf,
        header: Aedat4Header,
        file_len: Option<u64>,
        stream: Option<&str>,
    ) -> Result<Self, EventsError> {
        let selected = select_stream(&header.streams, stream)
            .map_err(|(kind, msg)| format_error(&file, kind, 18, msg))?;
        let sel = &header.streams[selected];
        // Triggers belong to a camera: take the trigger streams of the selected stream's
        // source (all of them where sources are not stated).
        let trigger_ids = header
            .streams
            .iter()
            .filter(|s| {
                s.is_triggers()
                    && match (&s.source, &sel.source) {
                        (Some(a), Some(b)) => a == b,
                        _ => true,
                    }
            })
            .map(|s| s.id)
            .collect();
        let desc = StreamDescription {
            format: FORMAT,
            encoding: None,
            width: sel.width,
            height: sel.height,
            stream: Some(sel.name.clone()),
        };
        let mut warnings = Vec::new();
        let mut table_beyond_eof = false;
        let data_end = match header.data_table_position {
            Some(p) if p < header.data_start => {
                warnings.push(Warning::Other(format!(
                    "{}: dataTablePosition {p} points inside the header; ignored",
                    file.display()
                )));
                DataEnd::Eof
            }
            Some(p) if file_len.is_some_and(|l| p > l) => {
                table_beyond_eof = true;
                DataEnd::Eof
            }
            Some(p) => DataEnd::Table(p),
            None => DataEnd::Eof,
        };
        let pos = header.data_start;
        let decompressor = Decompressor::new(header.compression);
        Ok(Self {
            file,
            reader,
            header,
            desc,
            selected,
            trigger_ids,
            file_len,
            data_end,
            table_beyond_eof,
            table: None,
            pos,
            decompressor,
            compressed: PacketBuffer::default(),
            body: PacketBuffer::default(),
            pending: None,
            batch_index: 0,
            event_packets: 0,
            skipped: Vec::new(),
            warnings,
            done: false,
        })
    }

    pub fn header(&self) -> &Aedat4Header {
        &self.header
    }

    /// Every stream the file declares.
    pub fn streams(&self) -> &[StreamInfo] {
        &self.header.streams
    }

    /// The event stream being read.
    pub fn selected_stream(&self) -> &StreamInfo {
        &self.header.streams[self.selected]
    }

    /// Whether a data table was read and still agrees with the packets walked.
    pub fn has_data_table(&self) -> bool {
        self.table.is_some()
    }

    /// Packets of the selected event stream read so far.
    pub fn event_packets(&self) -> u64 {
        self.event_packets
    }

    fn err(&self, kind: &'static str, offset: u64, message: String) -> EventsError {
        format_error(&self.file, kind, offset, message)
    }

    fn count_skipped(&mut self, what: &str, n: u64) {
        if n == 0 {
            return;
        }
        match self.skipped.iter_mut().find(|(k, _)| k == what) {
            Some((_, c)) => *c += n,
            None => self.skipped.push((what.to_string(), n)),
        }
    }

    fn truncated(&mut self, offset: u64, read_to: u64) -> Step {
        let file_len = self.file_len.unwrap_or(read_to);
        self.warnings.push(Warning::Truncated { offset, file_len });
        Step::End
    }

    /// Reads one packet; events stay in `self.body` as `self.pending`.
    fn step(&mut self) -> Result<Step, EventsError> {
        let offset = self.pos;
        if let DataEnd::Table(p) = self.data_end {
            if offset == p {
                return Ok(Step::End);
            }
            if offset.saturating_add(PACKET_HEADER_BYTES) > p {
                return Err(self.err(
                    "packet_size_out_of_bounds",
                    offset,
                    format!("a packet header here would run into the data table at offset {p}"),
                ));
            }
        }
        let mut head = [0u8; 8];
        let n = read_full(&mut self.reader, &mut head).map_err(|e| io_error(&self.file, e))?;
        if n == 0 {
            // A clean end is only complete where no data table was promised after it.
            let cut = self.table_beyond_eof || matches!(self.data_end, DataEnd::Table(_));
            return Ok(if cut {
                self.truncated(offset, offset)
            } else {
                Step::End
            });
        }
        if n < head.len() {
            return Ok(self.truncated(offset, offset + n as u64));
        }
        self.pos += PACKET_HEADER_BYTES;
        let stream_id = i32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        let declared = i32::from_le_bytes([head[4], head[5], head[6], head[7]]);
        let body_start = offset + PACKET_HEADER_BYTES;
        self.check_against_table(offset, stream_id, declared)?;
        let Ok(size) = u64::try_from(declared) else {
            return Err(self.err(
                "packet_size_out_of_bounds",
                offset,
                format!("packet of stream {stream_id} declares a negative size {declared}"),
            ));
        };
        if let DataEnd::Table(p) = self.data_end {
            if size > p.saturating_sub(body_start) {
                return Err(self.err(
                    "packet_size_out_of_bounds",
                    offset,
                    format!(
                        "packet of stream {stream_id} declares {size} bytes, {} bytes left \
                         before the data table at offset {p}",
                        p.saturating_sub(body_start)
                    ),
                ));
            }
        } else if let Some(len) = self.file_len {
            if size > len.saturating_sub(body_start) {
                return Ok(self.truncated(offset, len));
            }
        }
        let Some(idx) = self.header.streams.iter().position(|s| s.id == stream_id) else {
            return Err(self.err(
                "unknown_stream_id",
                offset,
                format!(
                    "packet of undeclared stream {stream_id} (streams: {})",
                    streams::list(&self.header.streams)
                ),
            ));
        };
        let selected_events = idx == self.selected;
        let triggers = self.trigger_ids.contains(&stream_id);
        if !selected_events && !triggers {
            let kind = format!("{} packets", self.header.streams[idx].type_identifier);
            let copied = std::io::copy(&mut (&mut self.reader).take(size), &mut std::io::sink())
                .map_err(|e| io_error(&self.file, e))?;
            self.pos += copied;
            if copied < size {
                return Ok(self.truncated(offset, self.pos));
            }
            self.count_skipped(&kind, 1);
            return Ok(Step::Continue);
        }
        if size > MAX_PACKET_BYTES {
            return Err(self.err(
                "packet_too_large",
                offset,
                format!("packet of stream {stream_id} is {size} bytes (limit {MAX_PACKET_BYTES})"),
            ));
        }
        let compression = self.header.compression;
        let input = (&mut self.reader).take(size);
        let read = if compression == Compression::None {
            self.body.fill_from(input, MAX_PACKET_BYTES)
        } else {
            self.compressed.fill_from(input, MAX_PACKET_BYTES)
        };
        read.map_err(|e| io_error(&self.file, e))?;
        let got = if compression == Compression::None {
            self.body.len
        } else {
            self.compressed.len
        };
        self.pos += got as u64;
        if (got as u64) < size {
            return Ok(self.truncated(offset, self.pos));
        }
        if compression != Compression::None {
            let (data, out) = (self.compressed.bytes(), &mut self.body);
            if let Err(why) = self.decompressor.run(data, out, MAX_PACKET_BYTES) {
                return Err(self.err(
                    "packet_decompression_failed",
                    offset,
                    format!(
                        "packet of stream {stream_id} ({}): {why}",
                        compression.name()
                    ),
                ));
            }
        }
        let expected = if selected_events { *b"EVTS" } else { *b"TRIG" };
        let corrupt = |e: FlatError| {
            format_error(
                &self.file,
                "corrupt_packet",
                offset,
                format!("packet of stream {stream_id}: {e}"),
            )
        };
        let buf = Buffer::size_prefixed(self.body.bytes()).map_err(corrupt)?;
        if buf.identifier() != Some(expected) {
            let got = buf
                .identifier()
                .map(|i| String::from_utf8_lossy(&i).into_owned());
            return Err(self.err(
                "corrupt_packet",
                offset,
                format!(
                    "packet of stream {stream_id} should hold a {} buffer, holds {got:?}",
                    String::from_utf8_lossy(&expected)
                ),
            ));
        }
        let root = buf.root().map_err(corrupt)?;
        let (mut resets, mut unknown) = (0u64, 0u64);
        let elements = if selected_events {
            self.event_packets += 1;
            root.vector(0, EVENT_BYTES).map_err(corrupt)?
        } else {
            // Verify every Trigger table now, so the batches cut from the packet later cannot
            // fail halfway; the tables may share bytes, so their count is not bounded by the
            // packet size the way events are: they are decoded MAX_BATCH_EVENTS at a time.
            let v = root.vector(0, 4).map_err(corrupt)?;
            if let Some(v) = v {
                for i in 0..v.len() {
                    let t = v.table(i).map_err(corrupt)?;
                    t.i64(0, 0).map_err(corrupt)?;
                    match t.i8(1, 0).map_err(corrupt)? {
                        0 => resets += 1,
                        k if trigger_edge(k).is_none() => unknown += 1,
                        _ => {}
                    }
                }
            }
            v
        };
        // Positions are relative to the buffer after its 4-byte size prefix.
        let elements = elements.map(|v| (4 + v.start(), v.len()));
        self.count_skipped("TRIG timestamp resets", resets);
        self.count_skipped("TRIG unknown trigger types", unknown);
        if let Some((start, count)) = elements {
            self.pending = Some(Pending {
                offset,
                triggers: !selected_events,
                start,
                count,
                next: 0,
            });
        }
        Ok(Step::Continue)
    }

    /// A header that disagrees with the data table means the packet walk is about to go wrong.
    fn check_against_table(
        &mut self,
        offset: u64,
        stream_id: i32,
        size: i32,
    ) -> Result<(), EventsError> {
        let Some(table) = &self.table else {
            return Ok(());
        };
        match table.binary_search_by_key(&offset, |e| e.packet_offset) {
            Ok(i) => {
                let e = table[i];
                if e.size != size {
                    return Err(self.err(
                        "packet_size_out_of_bounds",
                        offset,
                        format!(
                            "packet of stream {stream_id} declares {size} bytes, the file's data \
                             table gives {} bytes",
                            e.size
                        ),
                    ));
                }
                if e.stream_id != stream_id {
                    return Err(self.err(
                        "packet_stream_mismatch",
                        offset,
                        format!(
                            "packet header names stream {stream_id}, the file's data table \
                             stream {}",
                            e.stream_id
                        ),
                    ));
                }
            }
            Err(_) => {
                self.warnings.push(Warning::Other(format!(
                    "{}: the packet at offset {offset} is not in the file's data table; packet \
                     sizes are no longer checked against it",
                    self.file.display()
                )));
                self.table = None;
            }
        }
        Ok(())
    }

    fn batch(
        &mut self,
        offset: u64,
        events: Vec<Event>,
        triggers: Vec<Trigger>,
        dropped: u64,
    ) -> EventBatch {
        let b = EventBatch {
            message_index: self.batch_index,
            offset,
            log_time_ns: 0,
            header_stamp_ns: 0,
            width: self.desc.width.unwrap_or(0),
            height: self.desc.height.unwrap_or(0),
            events,
            triggers,
            dropped,
            time_jumps: 0,
        };
        self.batch_index += 1;
        b
    }

    /// The next at most [`MAX_BATCH_EVENTS`] events (or triggers) of the pending packet.
    fn take_pending(&mut self) -> Option<EventBatch> {
        let mut p = self.pending?;
        let n = (p.count - p.next).min(MAX_BATCH_EVENTS);
        let (events, triggers, dropped) = if p.triggers {
            (Vec::new(), self.decode_triggers(p.next, n), 0)
        } else {
            let from = p.start + p.next * EVENT_BYTES;
            let records = self.body.bytes().get(from..from + n * EVENT_BYTES);
            let width = self.desc.width.unwrap_or(u32::MAX);
            let height = self.desc.height.unwrap_or(u32::MAX);
            let (events, dropped) = decode_events(records.unwrap_or(&[]), width, height);
            (events, Vec::new(), dropped)
        };
        p.next += n;
        self.pending = (p.next < p.count).then_some(p);
        Some(self.batch(p.offset, events, triggers, dropped))
    }

    /// Triggers `from..from + n` of the current (already verified) trigger packet.
    fn decode_triggers(&self, from: usize, n: usize) -> Vec<Trigger> {
        let mut out = Vec::with_capacity(n);
        let Some(root) = Buffer::size_prefixed(self.body.bytes())
            .ok()
            .and_then(|b| b.root().ok())
        else {
            return out;
        };
        let Ok(Some(v)) = root.vector(0, 4) else {
            return out;
        };
        for i in from..from + n {
            let Ok(t) = v.table(i) else { continue };
            let ts = t.i64(0, 0).unwrap_or(0);
            if let Some((id, rising)) = trigger_edge(t.i8(1, 0).unwrap_or(0)) {
                out.push(Trigger { t: ts, id, rising });
            }
        }
        out
    }

    fn next_inner(&mut self) -> Result<Option<EventBatch>, EventsError> {
        loop {
            if let Some(b) = self.take_pending() {
                return Ok(Some(b));
            }
            if self.done {
                return Ok(None);
            }
            match self.step()? {
                Step::Continue => {}
                Step::End => self.done = true,
            }
        }
    }
}

impl<R: Read + Send> EventStream for Aedat4Stream<R> {
    fn description(&self) -> &StreamDescription {
        &self.desc
    }

    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError> {
        let r = self.next_inner();
        if r.is_err() {
            self.done = true;
            self.pending = None;
        }
        r
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }

    fn skipped(&self) -> Vec<(String, u64)> {
        self.skipped.clone()
    }
}

/// Decodes DV `Event` records (16 bytes each); events outside `width` x `height` are counted,
/// not returned.
fn decode_events(records: &[u8], width: u32, height: u32) -> (Vec<Event>, u64) {
    let mut sink = EventSink {
        events: Vec::with_capacity(records.len() / EVENT_BYTES),
        ..EventSink::default()
    };
    for r in records.chunks_exact(EVENT_BYTES) {
        let (mut t, mut rest) = ([0u8; 8], [0u8; 8]);
        t.copy_from_slice(&r[..8]);
        rest.copy_from_slice(&r[8..]);
        let rest = u64::from_le_bytes(rest);
        // x: int16 at byte 8, y: int16 at byte 10, on: bool at byte 12 (the `as` casts cut
        // those bits out). A negative coordinate widens to a u32 above u16::MAX, which
        // `push_checked` drops like any other out-of-sensor event.
        let x = i32::from(rest as u16 as i16) as u32;
        let y = i32::from((rest >> 16) as u16 as i16) as u32;
        let on = (rest >> 32) as u8 != 0;
        sink.push_checked(i64::from_le_bytes(t), x, y, on, width, height);
    }
    (sink.events, sink.dropped)
}

/// How a DV `TriggerType` maps to a [`Trigger`]: `id` is the signal the edge belongs to and
/// `rising` its direction, so a rising and a falling edge of one signal pair up by id as the
/// EVT 3.0 trigger channels do.
///
/// | type | DV name | id | rising |
/// |---|---|---|---|
/// | 1, 2 | EXTERNAL_SIGNAL_RISING_EDGE, _FALLING_EDGE | 0 (external input) | 1 yes, 2 no |
/// | 3 | EXTERNAL_SIGNAL_PULSE (a whole pulse, reported once) | 0 | yes |
/// | 4, 5 | EXTERNAL_GENERATOR_RISING_EDGE, _FALLING_EDGE | 1 (generator output) | 4 yes |
/// | 6, 7 | APS_FRAME_START, APS_FRAME_END | 2 (frame readout) | 6 yes |
/// | 8, 9 | APS_EXPOSURE_START, APS_EXPOSURE_END | 3 (exposure) | 8 yes |
///
/// `TIMESTAMP_RESET` (0) is no signal edge and unknown types have no meaning: `None` (they are
/// counted in `skipped`).
pub fn trigger_edge(kind: i8) -> Option<(u16, bool)> {
    Some(match kind {
        1 | 3 => (0, true),
        2 => (0, false),
        4 => (1, true),
        5 => (1, false),
        6 => (2, true),
        7 => (2, false),
        8 => (3, true),
        9 => (3, false),
        _ => return None,
    })
}

/// The stream `wanted` names (its name or id), by default the first `EVTS` stream.
fn select_stream(
    streams: &[StreamInfo],
    wanted: Option<&str>,
) -> Result<usize, (&'static str, String)> {
    let Some(w) = wanted else {
        return streams
            .iter()
            .position(StreamInfo::is_events)
            .ok_or_else(|| {
                (
                    "no_event_stream",
                    format!(
                        "no EVTS (events) stream; streams: {}",
                        streams::list(streams)
                    ),
                )
            });
    };
    let found = streams
        .iter()
        .position(|s| s.name == w)
        .or_else(|| streams.iter().position(|s| s.id.to_string() == w.trim()));
    match found {
        Some(i) if streams[i].is_events() => Ok(i),
        Some(i) => Err((
            "not_an_event_stream",
            format!(
                "stream {w:?} holds {} packets, not events; streams: {}",
                streams[i].type_identifier,
                streams::list(streams)
            ),
        )),
        None => Err((
            "stream_not_found",
            format!("no stream {w:?}; streams: {}", streams::list(streams)),
        )),
    }
}

/// Decompresses packets (and the data table) of one file.
struct Decompressor {
    compression: Compression,
    /// Made on first use and kept: one liblz4 context for all packets.
    lz4: Option<lz4_frame::Lz4FrameDecoder>,
}

impl Decompressor {
    fn new(compression: Compression) -> Self {
        Self {
            compression,
            lz4: None,
        }
    }

    /// Replaces `out` with the decompressed `data`, up to `cap` bytes.
    fn run(&mut self, data: &[u8], out: &mut PacketBuffer, cap: u64) -> Result<(), String> {
        let cap_usize = usize::try_from(cap).unwrap_or(usize::MAX);
        match self.compression {
            Compression::None => out.fill_from(data, cap).map_err(|e| e.to_string()),
            Compression::Lz4 | Compression::Lz4High => {
                let lz4 = match &mut self.lz4 {
                    Some(d) => d,
                    None => self.lz4.insert(lz4_frame::Lz4FrameDecoder::new()?),
                };
                lz4.decompress(data, out, cap_usize)
            }
            Compression::Zstd | Compression::ZstdHigh => {
                zstd::stream::read::Decoder::with_buffer(data)
                    .and_then(|d| out.fill_from(d, cap))
                    .map_err(|e| e.to_string())
            }
        }
    }
}

/// A reusable byte buffer filled from a reader: it grows (doubling) only while bytes keep
/// arriving, so its size follows the data actually produced, never a length a file declares,
/// and it is refused past a cap. Reads go straight into its tail in large pieces, which lets
/// the LZ4 frame decoder write whole blocks in place instead of through its own buffer.
#[derive(Debug, Default)]
struct PacketBuffer {
    buf: Vec<u8>,
    len: usize,
}

impl PacketBuffer {
    const FIRST: usize = 1 << 16;

    fn bytes(&self) -> &[u8] {
        self.buf.get(..self.len).unwrap_or(&[])
    }

    /// Makes room past `len` (doubling, at most `cap` bytes in all); `false` at the cap.
    fn grow(&mut self, cap: usize) -> bool {
        if self.buf.len() >= cap {
            return false;
        }
        let want = self.buf.len().saturating_mul(2).max(Self::FIRST);
        self.buf.resize(want.min(cap), 0);
        true
    }

    /// Replaces the content with everything `src` yields; more than `cap` bytes is an error.
    fn fill_from<R: Read>(&mut self, mut src: R, cap: u64) -> std::io::Result<()> {
        let cap = usize::try_from(cap).unwrap_or(usize::MAX);
        self.len = 0;
        loop {
            if self.len == self.buf.len() && !self.grow(cap) {
                // Full at the cap: fine only if the source has nothing more.
                let mut probe = [0u8; 1];
                if read_full(&mut src, &mut probe)? == 0 {
                    return Ok(());
                }
                return Err(std::io::Error::other(format!("more than {cap} bytes")));
            }
            match src.read(&mut self.buf[self.len..]) {
                Ok(0) => return Ok(()),
                Ok(n) => self.len += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

/// Reads until `buf` is full or the source ends; returns the bytes read.
fn read_full<R: Read>(src: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match src.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn io_error(file: &Path, source: std::io::Error) -> EventsError {
    EventsError::Io {
        file: file.to_path_buf(),
        source,
    }
}

fn format_error(file: &Path, kind: &'static str, offset: u64, message: String) -> EventsError {
    EventsError::Format {
        file: file.to_path_buf(),
        format: FORMAT,
        kind,
        offset,
        message,
    }
}
