//! A fixed-size read buffer over any `Read`, shared by the header parser and the word decoders.
//!
//! The decoders work on byte slices of whole words; the buffer hands them the bytes it holds
//! and keeps a partial word at its front when it refills, so a word that straddles two reads
//! is decoded once it is complete. The buffer never grows: a file of any size decodes in the
//! same memory.

use std::io::{ErrorKind, Read};
use std::path::{Path, PathBuf};

use crate::events::error::EventsError;

/// The most bytes the buffer holds. Large enough that the per-read cost vanishes against
/// decoding; it also bounds one header line.
pub(crate) const READ_BUFFER_BYTES: usize = 1 << 20;

/// The buffer starts this small and doubles while reads fill it, so a tiny input (a fuzz case,
/// a header-only file) costs little.
const INITIAL_BUFFER_BYTES: usize = 64 << 10;

pub(crate) struct ByteSource<R> {
    reader: R,
    file: PathBuf,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    /// File offset of `buf[start]`.
    pos: u64,
    eof: bool,
}

impl<R: Read> ByteSource<R> {
    pub fn new(reader: R, file: &Path) -> Self {
        Self {
            reader,
            file: file.to_path_buf(),
            buf: vec![0u8; INITIAL_BUFFER_BYTES],
            start: 0,
            end: 0,
            pos: 0,
            eof: false,
        }
    }

    /// The bytes read and not yet consumed.
    #[inline]
    pub fn available(&self) -> &[u8] {
        self.buf.get(self.start..self.end).unwrap_or(&[])
    }

    /// File offset of the first available byte.
    #[inline]
    pub fn pos(&self) -> u64 {
        self.pos
    }

    /// Whether the reader has reported the end of the file.
    #[inline]
    pub fn at_eof(&self) -> bool {
        self.eof
    }

    /// Whether the buffer holds as many bytes as it can (a refill cannot add any).
    #[inline]
    pub fn is_full(&self) -> bool {
        self.start == 0 && self.end == self.buf.len() && self.buf.len() >= READ_BUFFER_BYTES
    }

    /// Marks `n` available bytes as used.
    #[inline]
    pub fn consume(&mut self, n: usize) {
        let n = n.min(self.end - self.start);
        self.start += n;
        self.pos += n as u64;
    }

    /// Moves the unconsumed bytes to the front and reads until the buffer is full or the file
    /// ends. Returns the number of bytes added.
    pub fn fill(&mut self) -> Result<usize, EventsError> {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        if self.end == self.buf.len() && self.buf.len() < READ_BUFFER_BYTES {
            let grown = (self.buf.len() * 2).clamp(INITIAL_BUFFER_BYTES, READ_BUFFER_BYTES);
            self.buf.resize(grown, 0);
        }
        let before = self.end;
        while !self.eof && self.end < self.buf.len() {
            let dst = match self.buf.get_mut(self.end..) {
                Some(d) => d,
                None => break,
            };
            match self.reader.read(dst) {
                Ok(0) => self.eof = true,
                Ok(n) => {
                    self.end += n.min(dst.len());
                    // Grow while the reads keep the buffer full (a large file), up to the cap.
                    if self.end == self.buf.len() && self.buf.len() < READ_BUFFER_BYTES {
                        let grown = (self.buf.len() * 2).min(READ_BUFFER_BYTES);
                        self.buf.resize(grown, 0);
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(EventsError::Io {
                        file: self.file.clone(),
                        source: e,
                    })
                }
            }
        }
        Ok(self.end - before)
    }
}
