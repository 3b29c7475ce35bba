//! ROS 2 plain CDR reader and writer (formats §7.2).
//!
//! Little-endian XCDR1 only: the 4-byte encapsulation header must be `00 01`. Every primitive
//! of size n is aligned to n bytes measured from the first byte after that header (the origin).
//! The writer exists for the messages ereformer itself produces (depth images, simulated
//! events and poses), so it covers just the primitives those need.

use super::error::DecodeError;

/// A cursor over one CDR-serialised message.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    /// The bytes after the encapsulation header.
    buf: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions the cursor at the origin.
    pub fn new(data: &'a [u8]) -> Result<Self, DecodeError> {
        if data.len() < 4 {
            return Err(DecodeError::Truncated {
                field: "CDR encapsulation header",
                at: 0,
                need: 4,
                len: data.len(),
            });
        }
        let kind = u16::from_be_bytes([data[0], data[1]]);
        match kind {
            0x0001 => Ok(Self {
                buf: &data[4..],
                pos: 0,
            }),
            0x0000 => Err(DecodeError::CdrEncapsulation {
                kind,
                hint: " (big-endian CDR is not supported)",
            }),
            0x0002 | 0x0003 => Err(DecodeError::CdrEncapsulation {
                kind,
                hint: " (parameter-list CDR is not supported)",
            }),
            _ => Err(DecodeError::CdrEncapsulation { kind, hint: "" }),
        }
    }

    /// Byte position from the origin.
    pub fn position(&self) -> usize {
        self.pos
    }

    #[inline(always)]
    fn take(
        &mut self,
        n: usize,
        align: usize,
        field: &'static str,
    ) -> Result<&'a [u8], DecodeError> {
        // Alignment padding is measured from the origin (formats §7.2).
        let start = self.pos.next_multiple_of(align);
        let end = start.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(end) => {
                self.pos = end;
                Ok(&self.buf[start..end])
            }
            None => Err(DecodeError::Truncated {
                field,
                at: start + 4,
                need: n,
                len: self.buf.len() + 4,
            }),
        }
    }

    #[inline(always)]
    pub fn u8(&mut self, field: &'static str) -> Result<u8, DecodeError> {
        Ok(self.take(1, 1, field)?[0])
    }

    /// A `bool`: 0 or 1, anything else is an error.
    #[inline(always)]
    pub fn bool(&mut self, field: &'static str) -> Result<bool, DecodeError> {
        let at = self.pos + 4;
        match self.u8(field)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(DecodeError::Invalid {
                field,
                at,
                reason: format!("bool byte is {v}, not 0 or 1"),
            }),
        }
    }

    #[inline(always)]
    pub fn u16(&mut self, field: &'static str) -> Result<u16, DecodeError> {
        let b = self.take(2, 2, field)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    #[inline(always)]
    pub fn u32(&mut self, field: &'static str) -> Result<u32, DecodeError> {
        let b = self.take(4, 4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    #[inline(always)]
    pub fn i32(&mut self, field: &'static str) -> Result<i32, DecodeError> {
        Ok(self.u32(field)? as i32)
    }

    #[inline(always)]
    pub fn u64(&mut self, field: &'static str) -> Result<u64, DecodeError> {
        let b = self.take(8, 8, field)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A `string`: u32 length counting the terminating NUL, then the bytes.
    pub fn string(&mut self, field: &'static str) -> Result<&'a str, DecodeError> {
        let len = self.u32(field)? as usize;
        let at = self.pos + 4;
        let bytes = self.take(len, 1, field)?;
        let text = match bytes.split_last() {
            Some((0, text)) => text,
            // Tolerate a writer that forgot the NUL (len 0 or no trailing 0).
            _ => bytes,
        };
        std::str::from_utf8(text).map_err(|e| DecodeError::Invalid {
            field,
            at,
            reason: format!("not UTF-8: {e}"),
        })
    }

    /// A `sequence<uint8>`: u32 count, then the bytes.
    pub fn byte_sequence(&mut self, field: &'static str) -> Result<&'a [u8], DecodeError> {
        let len = self.u32(field)? as usize;
        self.take(len, 1, field)
    }

    /// The element count of a sequence (u32, aligned 4). The caller reads the elements.
    pub fn sequence_len(&mut self, field: &'static str) -> Result<usize, DecodeError> {
        Ok(self.u32(field)? as usize)
    }

    /// Bytes left after the cursor.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }
}

/// Builds one CDR little-endian message: the encapsulation header, then fields aligned from
/// the origin exactly as [`CdrReader`] expects them.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    out: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::with_capacity(64)
    }
}

impl CdrWriter {
    /// A message with room for `capacity` bytes after the header.
    pub fn with_capacity(capacity: usize) -> Self {
        let mut out = Vec::with_capacity(4 + capacity);
        out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        Self { out }
    }

    #[inline(always)]
    fn align(&mut self, n: usize) {
        // n is 1, 2, 4 or 8; offsets count from the end of the encapsulation header.
        while (self.out.len() - 4) & (n - 1) != 0 {
            self.out.push(0);
        }
    }

    #[inline(always)]
    pub fn u8(&mut self, v: u8) {
        self.out.push(v);
    }

    #[inline(always)]
    pub fn bool(&mut self, v: bool) {
        self.out.push(v as u8);
    }

    #[inline(always)]
    pub fn u16(&mut self, v: u16) {
        self.align(2);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    #[inline(always)]
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    #[inline(always)]
    pub fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }

    #[inline(always)]
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    /// A `string`: the length counts the terminating NUL.
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(0);
    }

    /// A `sequence<uint8>`: u32 count, then the bytes unaligned.
    pub fn byte_sequence(&mut self, bytes: &[u8]) {
        self.u32(bytes.len() as u32);
        self.out.extend_from_slice(bytes);
    }

    /// `builtin_interfaces/Time` from ns since the epoch. `sec` is int32: stamps past 2038 do
    /// not fit, so they saturate rather than wrap into the past.
    pub fn time_ns(&mut self, ns: u64) {
        self.i32((ns / 1_000_000_000).min(i32::MAX as u64) as i32);
        self.u32((ns % 1_000_000_000) as u32);
    }

    /// The finished message, header included.
    pub fn finish(self) -> Vec<u8> {
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_is_relative_to_the_origin() {
        // header, u8 at 0, pad to 4, u32 at 4, u16 at 8, pad to 16, u64 at 16
        let mut d = vec![0u8, 1, 0, 0];
        d.push(7);
        d.extend([0, 0, 0]);
        d.extend(5u32.to_le_bytes());
        d.extend(9u16.to_le_bytes());
        d.extend([0; 6]);
        d.extend(11u64.to_le_bytes());
        let mut r = CdrReader::new(&d).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.u32("b").unwrap(), 5);
        assert_eq!(r.u16("c").unwrap(), 9);
        assert_eq!(r.u64("d").unwrap(), 11);
        assert!(r.u8("e").is_err());
    }

    #[test]
    fn rejects_big_endian_and_parameter_lists() {
        assert!(matches!(
            CdrReader::new(&[0, 0, 0, 0]),
            Err(DecodeError::CdrEncapsulation { kind: 0, .. })
        ));
        assert!(CdrReader::new(&[0, 3, 0, 0]).is_err());
        assert!(CdrReader::new(&[0, 1]).is_err());
    }

    #[test]
    fn writer_output_reads_back() {
        let mut w = CdrWriter::default();
        w.u8(7);
        w.u32(5);
        w.u16(9);
        w.f64(1.25);
        w.string("camera");
        w.bool(true);
        w.u16(3);
        let d = w.finish();
        // u8@0, u32@4, u16@8, f64@16, string len@24 + 7 bytes, bool@35, u16@36.
        assert_eq!(d.len(), 4 + 38);
        let mut r = CdrReader::new(&d).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.u32("b").unwrap(), 5);
        assert_eq!(r.u16("c").unwrap(), 9);
        assert_eq!(f64::from_bits(r.u64("d").unwrap()), 1.25);
        assert_eq!(r.string("e").unwrap(), "camera");
        assert!(r.bool("f").unwrap());
        assert_eq!(r.u16("g").unwrap(), 3);
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn strings_drop_the_nul() {
        let mut d = vec![0u8, 1, 0, 0];
        d.extend(7u32.to_le_bytes());
        d.extend(b"camera\0");
        let mut r = CdrReader::new(&d).unwrap();
        assert_eq!(r.string("s").unwrap(), "camera");
    }
}
