//! Helpers shared by the fuzz targets: input splitting, a reader that hands out its bytes in
//! pieces chosen by the input, and scratch files for the APIs that only take a path.

use std::io::{ErrorKind, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Bytes of split control at the front of the inputs of the targets that split their data.
pub const CTRL_LEN: usize = 8;

/// Splits an input into its control word (the first 8 bytes, zero-padded) and the data.
pub fn split_ctrl(input: &[u8]) -> (u64, &[u8]) {
    let n = input.len().min(CTRL_LEN);
    let mut ctrl = [0u8; CTRL_LEN];
    ctrl[..n].copy_from_slice(&input[..n]);
    (u64::from_le_bytes(ctrl), &input[n..])
}

/// Piece sizes from a control word: a small PRNG seeded by it, with the largest piece also
/// chosen by it (1 byte up to 64 KiB), so both byte-by-byte feeding and large reads occur.
#[derive(Debug, Clone)]
pub struct Pieces {
    state: u64,
    max: usize,
}

impl Pieces {
    pub fn new(ctrl: u64) -> Self {
        let max = match ctrl & 7 {
            0 => 1,
            1 => 3,
            2 => 16,
            3 => 100,
            4 => 1024,
            5 => 4099,
            6 => 32 * 1024,
            _ => 64 * 1024,
        };
        Self {
            state: ctrl | 1,
            max,
        }
    }

    fn next_u64(&mut self) -> u64 {
        // xorshift64*
        let mut x = self.state;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.state = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// The next piece length, 1..=min(max, left) (0 only when nothing is left).
    pub fn next_len(&mut self, left: usize) -> usize {
        if left == 0 {
            return 0;
        }
        let len = 1 + (self.next_u64() % self.max as u64) as usize;
        len.min(left)
    }

    /// A bit from the generator (for interleaving decisions).
    pub fn coin(&mut self) -> bool {
        self.next_u64() & 1 == 1
    }
}

/// A `Read + Seek` over bytes (borrowed or owned) whose reads return pieces of the sizes
/// [`Pieces`] gives, and, when `interrupts` is set, an `Interrupted` error before some of them
/// (which a reader must retry).
pub struct PieceReader<D> {
    data: D,
    pos: usize,
    pieces: Pieces,
    interrupts: bool,
}

impl<D: AsRef<[u8]>> PieceReader<D> {
    pub fn new(data: D, ctrl: u64, interrupts: bool) -> Self {
        Self {
            data,
            pos: 0,
            pieces: Pieces::new(ctrl),
            interrupts,
        }
    }
}

impl<D: AsRef<[u8]>> Read for PieceReader<D> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.interrupts && self.pieces.next_u64() % 7 == 0 {
            return Err(std::io::Error::new(
                ErrorKind::Interrupted,
                "fuzz interrupt",
            ));
        }
        let data = self.data.as_ref();
        let left = data.len().saturating_sub(self.pos);
        let n = self.pieces.next_len(left).min(buf.len());
        if n == 0 {
            return Ok(0);
        }
        buf[..n].copy_from_slice(&data[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

impl<D: AsRef<[u8]>> Seek for PieceReader<D> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        let len = self.data.as_ref().len() as i128;
        let target = match to {
            SeekFrom::Start(n) => n as i128,
            SeekFrom::End(d) => len + d as i128,
            SeekFrom::Current(d) => self.pos as i128 + d as i128,
        };
        if target < 0 {
            return Err(std::io::Error::new(
                ErrorKind::InvalidInput,
                "seek before the start",
            ));
        }
        // Past the end reads as EOF, as for a file.
        self.pos = usize::try_from(target)
            .map_err(|_| std::io::Error::new(ErrorKind::InvalidInput, "seek past usize"))?;
        Ok(target as u64)
    }
}

/// Scratch files for the APIs that only take a path: one folder per process under
/// `/dev/shm` (memory, so a write per execution costs no disk I/O), else the temp folder.
pub struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    pub fn new(target: &str) -> Self {
        let base = if Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            std::env::temp_dir()
        };
        let dir = base.join(format!("ereformer-fuzz-{target}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create the scratch folder");
        Self { dir }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `bytes` to `name` in the scratch folder and returns its path.
    pub fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let path = self.dir.join(name);
        std::fs::write(&path, bytes).expect("write a scratch file");
        path
    }

    /// Removes everything in the scratch folder (between executions that write different
    /// file sets).
    pub fn clear(&self) {
        if let Ok(entries) = std::fs::read_dir(&self.dir) {
            for e in entries.flatten() {
                let p = e.path();
                if p.is_dir() {
                    let _ = std::fs::remove_dir_all(&p);
                } else {
                    let _ = std::fs::remove_file(&p);
                }
            }
        }
    }
}

/// Splits `data` at every occurrence of `sep` (the separator the seed script writes between
/// the files of a multi-file input).
pub fn split_on<'a>(data: &'a [u8], sep: &[u8]) -> Vec<&'a [u8]> {
    let mut parts = Vec::new();
    let mut rest = data;
    while let Some(i) = rest.windows(sep.len()).position(|w| w == sep) {
        parts.push(&rest[..i]);
        rest = &rest[i + sep.len()..];
    }
    parts.push(rest);
    parts
}

use ereformer_core::events::{
    EventSink, PacketContext, PayloadCodec, PayloadDecoder, PayloadEncoding,
};

/// One payload codec, two ways: each message whole ([`PayloadCodec::decode_message`]) and the
/// same messages fed in pieces to a second decoder. A word may straddle two `feed` calls, so
/// both must give the same events, triggers, drop counts and errors, message by message.
///
/// Input: the control word, then messages of `time_base_ns: u64, width: u32, height: u32,
/// len: u16` (little-endian) and `len` payload bytes; a short last message takes what is left.
pub fn fuzz_codec(encoding: PayloadEncoding, input: &[u8]) {
    let (ctrl, mut data) = split_ctrl(input);
    let mut pieces = Pieces::new(ctrl);
    let mut whole = PayloadCodec::new(encoding);
    let mut split = PayloadCodec::new(encoding);
    let mut sink_whole = EventSink::default();
    let mut sink_split = EventSink::default();
    while data.len() >= 18 {
        let u64_at = |i: usize| u64::from_le_bytes(data[i..i + 8].try_into().unwrap());
        let u32_at = |i: usize| u32::from_le_bytes(data[i..i + 4].try_into().unwrap());
        let ctx = PacketContext {
            time_base_ns: u64_at(0),
            width: u32_at(8),
            height: u32_at(12),
        };
        let len = (u16::from_le_bytes([data[16], data[17]]) as usize).min(data.len() - 18);
        let payload = &data[18..18 + len];
        data = &data[18 + len..];

        sink_whole.clear();
        let res_whole = whole.decode_message(&ctx, payload, &mut sink_whole);

        sink_split.clear();
        split.begin_message(&ctx);
        let mut rest = payload;
        let mut res_split = Ok(());
        while !rest.is_empty() {
            // Empty feeds are legal too.
            let n = if pieces.coin() && pieces.coin() {
                0
            } else {
                pieces.next_len(rest.len())
            };
            res_split = split.feed(&rest[..n], &mut sink_split);
            rest = &rest[n..];
            if res_split.is_err() {
                break;
            }
        }
        split.end_message();

        assert_eq!(
            sink_whole, sink_split,
            "{encoding}: split feeding changed the output"
        );
        assert_eq!(
            res_whole.map_err(|e| e.to_string()),
            res_split.map_err(|e| e.to_string()),
            "{encoding}: split feeding changed the result"
        );
        for e in &sink_whole.events {
            assert!(
                u32::from(e.x) < ctx.width && u32::from(e.y) < ctx.height,
                "{encoding}: event {e:?} outside {}x{}",
                ctx.width,
                ctx.height
            );
            assert!(e.p <= 1);
        }
    }
}

use ereformer_core::events::formats::{EventStream, MAX_BATCH_EVENTS};
use ereformer_core::events::{Event, EventsError, Trigger, Warning};

/// Everything an [`EventStream`] gives, drained to the end, checking the batch invariants of
/// its documentation on the way.
#[derive(Debug, Default, PartialEq)]
pub struct Drained {
    pub events: Vec<Event>,
    pub triggers: Vec<Trigger>,
    pub dropped: u64,
    pub batches: u64,
    pub error: Option<String>,
    pub warnings: Vec<Warning>,
}

/// Reads a stream to its end or first error (at most `max_batches` batches).
pub fn drain_stream(s: &mut dyn EventStream, max_batches: u64) -> Drained {
    let desc = s.description().clone();
    let mut d = Drained::default();
    loop {
        if d.batches == max_batches {
            break;
        }
        match s.next_batch() {
            Ok(Some(b)) => {
                assert_eq!(b.message_index, d.batches, "batch index");
                assert!(b.events.len() <= MAX_BATCH_EVENTS, "batch over its bound");
                assert!(
                    b.triggers.len() <= MAX_BATCH_EVENTS,
                    "triggers over the bound"
                );
                if let (Some(w), Some(h)) = (desc.width, desc.height) {
                    for e in &b.events {
                        assert!(
                            u32::from(e.x) < w && u32::from(e.y) < h,
                            "event {e:?} outside the stated {w}x{h}"
                        );
                    }
                }
                d.events.extend_from_slice(&b.events);
                d.triggers.extend_from_slice(&b.triggers);
                d.dropped += b.dropped;
                d.batches += 1;
            }
            Ok(None) => break,
            Err(e) => {
                d.error = Some(error_text(&e));
                break;
            }
        }
    }
    if d.error.is_some() || d.batches < max_batches {
        // After the end or an error the stream stays finished.
        assert!(matches!(s.next_batch(), Ok(None)), "stream not finished");
    }
    d.warnings = s.take_warnings();
    d
}

/// An error's message with its stable kind and offset.
pub fn error_text(e: &EventsError) -> String {
    format!("{} [{}] @ {:?}", e, e.kind(), e.offset())
}

/// Panics unless two reads of one file — whole, and through a [`PieceReader`] — gave the same
/// events, triggers, drops and warnings, or the same error.
pub fn assert_same_read(whole: Result<Drained, EventsError>, pieces: Result<Drained, EventsError>) {
    match (whole, pieces) {
        (Ok(a), Ok(b)) => assert_eq!(a, b, "read in pieces, the file decodes differently"),
        (Err(a), Err(b)) => assert_eq!(error_text(&a), error_text(&b)),
        (a, b) => panic!(
            "whole: {:?}\npieces: {:?}",
            a.map(|d| d.batches),
            b.map(|d| d.batches)
        ),
    }
}

/// Whether `EREFORMER_FUZZ_VERBOSE` is set: targets then print what each input decoded to
/// (for checking that seeds reach the decoders; `fuzz_target input_file` runs one input).
pub fn verbose() -> bool {
    static V: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *V.get_or_init(|| std::env::var_os("EREFORMER_FUZZ_VERBOSE").is_some())
}
