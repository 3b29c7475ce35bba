//! [`PropheseeStream`]: a RAW or DAT file decoded in bounded batches.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::dat::{DatDecoder, DAT_CD_SIZE, DAT_CD_TYPES};
use super::evt2::{Evt21Decoder, Evt2Decoder};
use super::header::{
    dat_layout, raw_layout, read_header, sniff, Header, PropheseeFile, RawEncoding,
};
use super::source::ByteSource;
use crate::events::codecs::{Evt3Decoder, PacketContext, PayloadDecoder};
use crate::events::error::{DecodeError, EventsError};
use crate::events::event::{EventBatch, EventSink};
use crate::events::formats::{EventStream, StreamDescription, MAX_BATCH_EVENTS};
use crate::events::mcap_reader::Warning;

/// EVT3 vectors: a VECT_12 word yields up to 12 events.
const EVT3_MAX_EVENTS_PER_WORD: usize = 12;

/// The word decoder of one file.
enum Words {
    Evt2(Evt2Decoder),
    Evt21(Evt21Decoder),
    /// The ROS `evt3` payload decoder: a RAW EVT 3.0 file's data are the same word stream, and
    /// its state (time high, wraps, y, vector base) carries across the blocks fed to it.
    Evt3(Evt3Decoder),
    Dat(DatDecoder),
}

impl Words {
    fn word_bytes(&self) -> usize {
        match self {
            Words::Evt2(_) => Evt2Decoder::WORD_BYTES,
            Words::Evt21(_) => Evt21Decoder::WORD_BYTES,
            Words::Evt3(_) => 2,
            Words::Dat(_) => DatDecoder::WORD_BYTES,
        }
    }

    fn max_events_per_word(&self) -> usize {
        match self {
            Words::Evt2(_) => Evt2Decoder::MAX_EVENTS_PER_WORD,
            Words::Evt21(_) => Evt21Decoder::MAX_EVENTS_PER_WORD,
            Words::Evt3(_) => EVT3_MAX_EVENTS_PER_WORD,
            Words::Dat(_) => DatDecoder::MAX_EVENTS_PER_WORD,
        }
    }

    /// `bytes` holds whole words only, so the EVT3 decoder never carries a partial word and
    /// its byte positions are data offsets.
    #[inline]
    fn decode(
        &mut self,
        bytes: &[u8],
        width: u32,
        height: u32,
        sink: &mut EventSink,
    ) -> Result<(), DecodeError> {
        match self {
            Words::Evt2(d) => d.decode(bytes, width, height, sink),
            Words::Evt21(d) => d.decode(bytes, width, height, sink),
            Words::Evt3(d) => return d.feed(bytes, sink),
            Words::Dat(d) => d.decode(bytes, width, height, sink),
        }
        Ok(())
    }

    fn reserved_words(&self) -> u64 {
        match self {
            Words::Evt2(d) => d.reserved_words(),
            Words::Evt21(d) => d.reserved_words(),
            Words::Evt3(_) | Words::Dat(_) => 0,
        }
    }

    fn wraps(&self) -> u64 {
        match self {
            Words::Evt2(d) => d.wraps(),
            Words::Evt21(d) => d.wraps(),
            Words::Evt3(d) => d.wraps(),
            Words::Dat(_) => 0,
        }
    }
}

/// The CD events (and triggers) of a Prophesee RAW (EVT 2.0, 2.1, 3.0) or DAT file, in file
/// order, in batches of at most [`MAX_BATCH_EVENTS`] events.
///
/// Generic over the byte source: a `File` for [`open`], any `Read + Send` (a `&[u8]`, a
/// `Cursor`) for in-memory data. It holds a read buffer of at most 1 MiB and one batch.
pub struct PropheseeStream<R> {
    src: ByteSource<R>,
    file: PathBuf,
    kind: PropheseeFile,
    header: Header,
    desc: StreamDescription,
    words: Words,
    /// Bounds handed to the decoders (`u32::MAX` where the file states no size).
    width: u32,
    height: u32,
    /// File offset of the first event word (after a DAT's type and size bytes).
    data_offset: u64,
    batch_index: u64,
    warnings: Vec<Warning>,
    pending_error: Option<EventsError>,
    finished: bool,
}

/// Opens a RAW or DAT file, telling them apart by their header ([`sniff`]).
pub fn open(path: &Path) -> Result<PropheseeStream<File>, EventsError> {
    PropheseeStream::new(open_file(path)?, path)
}

/// Opens a Prophesee RAW file.
pub fn open_raw(path: &Path) -> Result<PropheseeStream<File>, EventsError> {
    PropheseeStream::with_kind(open_file(path)?, path, PropheseeFile::Raw)
}

/// Opens a Prophesee DAT file.
pub fn open_dat(path: &Path) -> Result<PropheseeStream<File>, EventsError> {
    PropheseeStream::with_kind(open_file(path)?, path, PropheseeFile::Dat)
}

fn open_file(path: &Path) -> Result<File, EventsError> {
    File::open(path).map_err(|source| EventsError::Io {
        file: path.to_path_buf(),
        source,
    })
}

fn format_name(kind: PropheseeFile) -> &'static str {
    match kind {
        PropheseeFile::Raw => "prophesee_raw",
        PropheseeFile::Dat => "prophesee_dat",
    }
}

impl<R: Read + Send> PropheseeStream<R> {
    /// Reads the header of a RAW or DAT file from `reader` (`file` names it in errors).
    pub fn new(reader: R, file: &Path) -> Result<Self, EventsError> {
        let mut src = ByteSource::new(reader, file);
        src.fill()?;
        match sniff(src.available()) {
            Some(kind) => Self::from_source(src, file, kind),
            None => Err(EventsError::UnknownFormat {
                file: file.to_path_buf(),
                reason: "no Prophesee RAW or DAT `%` header".to_string(),
            }),
        }
    }

    /// Reads the header of a file known to be RAW or DAT.
    pub fn with_kind(reader: R, file: &Path, kind: PropheseeFile) -> Result<Self, EventsError> {
        Self::from_source(ByteSource::new(reader, file), file, kind)
    }

    fn from_source(
        mut src: ByteSource<R>,
        file: &Path,
        kind: PropheseeFile,
    ) -> Result<Self, EventsError> {
        let format = format_name(kind);
        let header = read_header(&mut src, file, format)?;
        let mut warnings = Vec::new();
        let mut finished = false;
        let (words, encoding, size) = match kind {
            PropheseeFile::Raw => {
                let layout = raw_layout(&header, file)?;
                let size = layout.width.zip(layout.height);
                let words = match layout.encoding {
                    RawEncoding::Evt2 => Words::Evt2(Evt2Decoder::default()),
                    RawEncoding::Evt21 { legacy } => Words::Evt21(Evt21Decoder::new(legacy)),
                    RawEncoding::Evt3 => {
                        let mut d = Evt3Decoder::default();
                        let (width, height) = size.unwrap_or((u32::MAX, u32::MAX));
                        // Begun once for the whole file: the decoder's state, and its byte
                        // count (used for error offsets), run from the first data byte.
                        d.begin_message(&PacketContext {
                            time_base_ns: 0,
                            width,
                            height,
                        });
                        Words::Evt3(d)
                    }
                };
                (words, Some(layout.encoding.name()), size)
            }
            PropheseeFile::Dat => {
                let (version, size) = dat_layout(&header, file)?;
                while src.available().len() < 2 && !src.at_eof() {
                    src.fill()?;
                }
                match *src.available() {
                    [ty, sz, ..] => {
                        if !DAT_CD_TYPES.contains(&ty) || sz != DAT_CD_SIZE {
                            let offset = src.pos();
                            return Err(EventsError::Format {
                                file: file.to_path_buf(),
                                format,
                                kind: "unsupported_event_type",
                                offset,
                                message: format!(
                                    "DAT event type {ty:#04x} with event size {sz} (the two \
                                     bytes at offset {offset}) is not supported; supported: CD \
                                     records, type 0x00 or 0x0c, size 8"
                                ),
                            });
                        }
                        src.consume(2);
                    }
                    ref rest => {
                        let offset = src.pos();
                        warnings.push(Warning::Truncated {
                            offset,
                            file_len: offset + rest.len() as u64,
                        });
                        finished = true;
                    }
                }
                (Words::Dat(DatDecoder::new(version)), None, size)
            }
        };
        let (width, height) = size.unwrap_or((u32::MAX, u32::MAX));
        Ok(Self {
            data_offset: src.pos(),
            src,
            file: file.to_path_buf(),
            kind,
            desc: StreamDescription {
                format,
                encoding,
                width: size.map(|s| s.0),
                height: size.map(|s| s.1),
                stream: None,
            },
            header,
            words,
            width,
            height,
            batch_index: 0,
            warnings,
            pending_error: None,
            finished,
        })
    }

    /// The parsed `%` header (key/value lines in file order), for `info`.
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// RAW or DAT.
    pub fn kind(&self) -> PropheseeFile {
        self.kind
    }

    /// File offset of the first event word.
    pub fn data_offset(&self) -> u64 {
        self.data_offset
    }

    /// Time wraps counted so far (EVT 2.x: 34-bit, EVT 3.0: 24-bit counter; DAT: 0).
    pub fn wraps(&self) -> u64 {
        self.words.wraps()
    }

    fn word_error(&self, e: DecodeError) -> EventsError {
        let at = match &e {
            DecodeError::ReservedWord { at, .. }
            | DecodeError::Truncated { at, .. }
            | DecodeError::Invalid { at, .. } => *at,
            DecodeError::CdrEncapsulation { .. } => 0,
        };
        let offset = self.data_offset + at as u64;
        EventsError::Format {
            file: self.file.clone(),
            format: self.desc.format,
            kind: "corrupt_word",
            offset,
            message: format!("word at offset {offset}: {e}"),
        }
    }

    fn finish(&mut self) {
        self.finished = true;
        let reserved = self.words.reserved_words();
        if reserved > 0 {
            self.warnings.push(Warning::Other(format!(
                "{}: skipped {reserved} {} words of reserved types",
                self.file.display(),
                self.desc.encoding.unwrap_or("data")
            )));
        }
    }
}

impl<R: Read + Send> EventStream for PropheseeStream<R> {
    fn description(&self) -> &StreamDescription {
        &self.desc
    }

    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError> {
        if let Some(e) = self.pending_error.take() {
            self.finished = true;
            return Err(e);
        }
        if self.finished {
            return Ok(None);
        }
        let wb = self.words.word_bytes();
        let per_word = self.words.max_events_per_word();
        let offset = self.src.pos();
        let capacity = (self.src.available().len() / wb)
            .saturating_mul(per_word)
            .min(MAX_BATCH_EVENTS);
        let mut sink = EventSink {
            events: Vec::with_capacity(capacity),
            triggers: Vec::new(),
            dropped: 0,
            time_jumps: 0,
        };
        loop {
            let avail = self.src.available().len();
            let whole = avail / wb;
            if whole == 0 {
                if self.src.at_eof() {
                    if avail > 0 {
                        let at = self.src.pos();
                        self.warnings.push(Warning::Truncated {
                            offset: at,
                            file_len: at + avail as u64,
                        });
                        self.src.consume(avail);
                    }
                    self.finish();
                    break;
                }
                if let Err(e) = self.src.fill() {
                    self.pending_error = Some(e);
                    break;
                }
                continue;
            }
            // Feed no more words than can fill the batch: every word yields at most
            // `per_word` events and one trigger, so the batch never exceeds its bound.
            let room = MAX_BATCH_EVENTS - sink.events.len().min(MAX_BATCH_EVENTS);
            let trigger_room = MAX_BATCH_EVENTS - sink.triggers.len().min(MAX_BATCH_EVENTS);
            let n = whole.min(room / per_word).min(trigger_room);
            if n == 0 {
                break;
            }
            let len = n * wb;
            sink.events.reserve(n * per_word);
            let bytes = self.src.available().get(..len).unwrap_or(&[]);
            let res = self.words.decode(bytes, self.width, self.height, &mut sink);
            self.src.consume(len);
            if let Err(e) = res {
                self.pending_error = Some(self.word_error(e));
                break;
            }
        }
        if sink.events.is_empty() && sink.triggers.is_empty() && sink.dropped == 0 {
            return match self.pending_error.take() {
                Some(e) => {
                    self.finished = true;
                    Err(e)
                }
                None => Ok(None),
            };
        }
        let batch = EventBatch {
            message_index: self.batch_index,
            offset,
            log_time_ns: 0,
            header_stamp_ns: 0,
            width: self.desc.width.unwrap_or(0),
            height: self.desc.height.unwrap_or(0),
            events: sink.events,
            triggers: sink.triggers,
            dropped: sink.dropped,
            time_jumps: sink.time_jumps,
        };
        self.batch_index += 1;
        Ok(Some(batch))
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }
}
