//! A bounds-checked reader of the few FlatBuffers tables an AEDAT 4.0 file holds.
//!
//! FlatBuffers is a zero-copy layout: a buffer starts with a `u32` offset to its root table;
//! a table starts with an `i32` that points (backwards when positive) to its vtable; the vtable
//! is `u16` vtable length, `u16` inline table length, then one `u16` per field giving the
//! field's offset inside the table (0 = absent, the schema's default applies). Vectors and
//! strings are reached through a `u32` offset relative to the field's own position and start
//! with a `u32` element count; strings end with a NUL byte. AEDAT 4 writes every buffer
//! size-prefixed (a `u32` length before the root offset) with a 4-byte file identifier after
//! the root offset (`IOHE`, `EVTS`, `TRIG`, `FRME`, `IMUS`, `FTAB`...).
//!
//! Every offset, length and count is checked against the buffer before it is used, with the
//! same structural rules as the `flatbuffers` crate's verifier (offsets in bounds, vtables
//! well formed, fields inside their table's inline size, vector and string bodies in bounds,
//! strings NUL-terminated UTF-8); alignment is not required, because every read here goes
//! through `from_le_bytes` and so is correct at any address. Only the fields the decoder reads
//! are visited, so nothing is ever walked twice and no recursion depth can grow with input.

use std::fmt;

/// A structural fault in a buffer: what was wrong and where, as a byte position inside the
/// buffer (after the size prefix).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlatError {
    pub at: usize,
    pub what: &'static str,
}

impl fmt::Display for FlatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} at buffer byte {}", self.what, self.at)
    }
}

type Result<T> = std::result::Result<T, FlatError>;

fn err<T>(at: usize, what: &'static str) -> Result<T> {
    Err(FlatError { at, what })
}

#[inline]
fn read_array<const N: usize>(buf: &[u8], at: usize) -> Result<[u8; N]> {
    match at.checked_add(N).and_then(|end| buf.get(at..end)) {
        Some(s) => {
            let mut a = [0u8; N];
            a.copy_from_slice(s);
            Ok(a)
        }
        None => err(at, "read past the end of the buffer"),
    }
}

#[inline]
fn read_u16(buf: &[u8], at: usize) -> Result<u16> {
    read_array::<2>(buf, at).map(u16::from_le_bytes)
}

#[inline]
fn read_u32(buf: &[u8], at: usize) -> Result<u32> {
    read_array::<4>(buf, at).map(u32::from_le_bytes)
}

/// Position `at + off`, or an error if it overflows.
#[inline]
fn add(at: usize, off: u32) -> Result<usize> {
    usize::try_from(off)
        .ok()
        .and_then(|o| at.checked_add(o))
        .map_or_else(|| err(at, "offset overflows"), Ok)
}

/// One FlatBuffers buffer: the bytes after the size prefix.
#[derive(Debug, Clone, Copy)]
pub struct Buffer<'a> {
    bytes: &'a [u8],
}

impl<'a> Buffer<'a> {
    /// A buffer without a size prefix (the IOHeader, whose size the file gives before it).
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes }
    }

    /// Unwraps a size-prefixed buffer. The prefix may not claim more bytes than `data` holds
    /// (a decompressor that stopped early shows up here); bytes after the prefixed length are
    /// ignored, as the verifier does.
    pub fn size_prefixed(data: &'a [u8]) -> Result<Self> {
        let len = read_u32(data, 0)?;
        let end = add(4, len)?;
        match data.get(4..end) {
            Some(bytes) => Ok(Self { bytes }),
            None => err(0, "size prefix larger than the data"),
        }
    }

    /// The 4-byte file identifier after the root offset, if the buffer is long enough.
    pub fn identifier(&self) -> Option<[u8; 4]> {
        read_array::<4>(self.bytes, 4).ok()
    }

    /// The root table.
    pub fn root(&self) -> Result<Table<'a>> {
        let off = read_u32(self.bytes, 0)?;
        Table::at(self.bytes, add(0, off)?)
    }
}

/// A verified table: its vtable and inline body lie inside the buffer.
#[derive(Debug, Clone, Copy)]
pub struct Table<'a> {
    buf: &'a [u8],
    pos: usize,
    vtable: usize,
    vtable_len: usize,
    inline_len: usize,
}

/// A verified vector: `count` elements of `elem_size` bytes from `start`, all in the buffer.
#[derive(Debug, Clone, Copy)]
pub struct Vector<'a> {
    buf: &'a [u8],
    start: usize,
    count: usize,
}

impl<'a> Vector<'a> {
    pub fn len(&self) -> usize {
        self.count
    }

    /// Buffer position of the first element.
    pub fn start(&self) -> usize {
        self.start
    }

    /// The element bytes (checked when the vector was made).
    pub fn bytes(&self, elem_size: usize) -> &'a [u8] {
        let end = self.start + self.count * elem_size;
        self.buf.get(self.start..end).unwrap_or(&[])
    }

    /// Element `i` of a vector of tables.
    pub fn table(&self, i: usize) -> Result<Table<'a>> {
        if i >= self.count {
            return err(self.start, "vector index out of range");
        }
        let slot = self.start + 4 * i;
        let off = read_u32(self.buf, slot)?;
        Table::at(self.buf, add(slot, off)?)
    }
}

impl<'a> Table<'a> {
    fn at(buf: &'a [u8], pos: usize) -> Result<Self> {
        let soff = read_array::<4>(buf, pos).map(i32::from_le_bytes)?;
        // The vtable lies at `pos - soffset` (usually before the table, so soffset > 0).
        let vtable = i64::try_from(pos)
            .ok()
            .and_then(|p| p.checked_sub(i64::from(soff)))
            .and_then(|v| usize::try_from(v).ok());
        let Some(vtable) = vtable else {
            return err(pos, "vtable offset points outside the buffer");
        };
        let vtable_len = usize::from(read_u16(buf, vtable)?);
        let inline_len = usize::from(read_u16(buf, vtable + 2)?);
        if vtable_len < 4 || vtable_len % 2 != 0 {
            return err(vtable, "malformed vtable length");
        }
        if vtable.checked_add(vtable_len).is_none_or(|e| e > buf.len()) {
            return err(vtable, "vtable runs past the end of the buffer");
        }
        if inline_len < 4 || pos.checked_add(inline_len).is_none_or(|e| e > buf.len()) {
            return err(pos, "table runs past the end of the buffer");
        }
        Ok(Self {
            buf,
            pos,
            vtable,
            vtable_len,
            inline_len,
        })
    }

    /// Buffer position of field `index` (`size` bytes inline), or `None` if absent.
    pub fn field_pos(&self, index: usize, size: usize) -> Result<Option<usize>> {
        let slot = 4 + 2 * index;
        if slot + 2 > self.vtable_len {
            return Ok(None);
        }
        let off = usize::from(read_u16(self.buf, self.vtable + slot)?);
        if off == 0 {
            return Ok(None);
        }
        if off < 4 || off + size > self.inline_len {
            return err(self.vtable + slot, "field lies outside its table");
        }
        Ok(Some(self.pos + off))
    }

    fn scalar<const N: usize>(&self, index: usize) -> Result<Option<[u8; N]>> {
        match self.field_pos(index, N)? {
            Some(p) => read_array::<N>(self.buf, p).map(Some),
            None => Ok(None),
        }
    }

    pub fn i64(&self, index: usize, default: i64) -> Result<i64> {
        Ok(self.scalar::<8>(index)?.map_or(default, i64::from_le_bytes))
    }

    pub fn i32(&self, index: usize, default: i32) -> Result<i32> {
        Ok(self.scalar::<4>(index)?.map_or(default, i32::from_le_bytes))
    }

    pub fn i8(&self, index: usize, default: i8) -> Result<i8> {
        Ok(self.scalar::<1>(index)?.map_or(default, i8::from_le_bytes))
    }

    /// An inline struct field of `N` bytes.
    pub fn inline_struct<const N: usize>(&self, index: usize) -> Result<Option<[u8; N]>> {
        self.scalar::<N>(index)
    }

    /// A vector field of elements of `elem_size` bytes (4 for vectors of tables).
    pub fn vector(&self, index: usize, elem_size: usize) -> Result<Option<Vector<'a>>> {
        let Some(p) = self.field_pos(index, 4)? else {
            return Ok(None);
        };
        let target = add(p, read_u32(self.buf, p)?)?;
        let count = read_u32(self.buf, target)?;
        let start = target + 4;
        let count = usize::try_from(count).map_or_else(|_| err(target, "vector too long"), Ok)?;
        let fits = count
            .checked_mul(elem_size)
            .and_then(|n| start.checked_add(n))
            .is_some_and(|end| end <= self.buf.len());
        if !fits {
            return err(target, "vector runs past the end of the buffer");
        }
        Ok(Some(Vector {
            buf: self.buf,
            start,
            count,
        }))
    }

    /// A string field: in bounds, NUL-terminated, UTF-8.
    pub fn string(&self, index: usize) -> Result<Option<&'a str>> {
        let Some(v) = self.vector(index, 1)? else {
            return Ok(None);
        };
        let bytes = v.bytes(1);
        if self.buf.get(v.start + v.count) != Some(&0) {
            return err(v.start, "string is not NUL-terminated");
        }
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Some(s)),
            Err(_) => err(v.start, "string is not UTF-8"),
        }
    }
}
