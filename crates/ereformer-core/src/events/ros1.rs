//! ROS 1 serialization reader and writer (formats §7.1): little-endian, no alignment.

use super::error::DecodeError;

/// A cursor over one ROS 1-serialised message.
#[derive(Debug, Clone)]
pub struct Ros1Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Ros1Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    #[inline(always)]
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], DecodeError> {
        match self.pos.checked_add(n).filter(|&e| e <= self.buf.len()) {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(DecodeError::Truncated {
                field,
                at: self.pos,
                need: n,
                len: self.buf.len(),
            }),
        }
    }

    #[inline(always)]
    pub fn u8(&mut self, field: &'static str) -> Result<u8, DecodeError> {
        Ok(self.take(1, field)?[0])
    }

    /// A `bool`: 0 or 1, anything else is an error.
    pub fn bool(&mut self, field: &'static str) -> Result<bool, DecodeError> {
        let at = self.pos;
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
    pub fn u32(&mut self, field: &'static str) -> Result<u32, DecodeError> {
        let b = self.take(4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    #[inline(always)]
    pub fn u64(&mut self, field: &'static str) -> Result<u64, DecodeError> {
        let b = self.take(8, field)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A `string`: u32 length, then the bytes (no NUL).
    pub fn string(&mut self, field: &'static str) -> Result<&'a str, DecodeError> {
        let len = self.u32(field)? as usize;
        let at = self.pos;
        let bytes = self.take(len, field)?;
        std::str::from_utf8(bytes).map_err(|e| DecodeError::Invalid {
            field,
            at,
            reason: format!("not UTF-8: {e}"),
        })
    }

    /// A `uint8[]`: u32 count, then the bytes.
    pub fn byte_array(&mut self, field: &'static str) -> Result<&'a [u8], DecodeError> {
        let len = self.u32(field)? as usize;
        self.take(len, field)
    }

    /// `n` raw bytes (fixed-size records of an array).
    pub fn bytes(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], DecodeError> {
        self.take(n, field)
    }
}

/// Builds one ROS 1-serialised message (the writer's side of [`Ros1Reader`]).
#[derive(Debug, Clone, Default)]
pub struct Ros1Writer {
    out: Vec<u8>,
}

impl Ros1Writer {
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            out: Vec::with_capacity(capacity),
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
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    #[inline(always)]
    pub fn u32(&mut self, v: u32) {
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    #[inline(always)]
    pub fn f64(&mut self, v: f64) {
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    /// A `string`: u32 length, then the bytes (no NUL).
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.out.extend_from_slice(s.as_bytes());
    }

    /// A `uint8[]`: u32 count, then the bytes.
    pub fn byte_array(&mut self, bytes: &[u8]) {
        self.u32(bytes.len() as u32);
        self.out.extend_from_slice(bytes);
    }

    /// A `time` from ns since the epoch (`u32 secs`, saturating after 2106, `u32 nsecs`).
    pub fn time_ns(&mut self, ns: u64) {
        self.u32((ns / 1_000_000_000).min(u32::MAX as u64) as u32);
        self.u32((ns % 1_000_000_000) as u32);
    }

    /// `std_msgs/Header`: `seq`, `stamp`, `frame_id`.
    pub fn header(&mut self, seq: u32, stamp_ns: u64, frame_id: &str) {
        self.u32(seq);
        self.time_ns(stamp_ns);
        self.string(frame_id);
    }

    pub fn finish(self) -> Vec<u8> {
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_without_padding() {
        let mut d = vec![3u8];
        d.extend(5u32.to_le_bytes());
        d.extend(2u32.to_le_bytes());
        d.extend(b"ab");
        let mut r = Ros1Reader::new(&d);
        assert_eq!(r.u8("a").unwrap(), 3);
        assert_eq!(r.u32("b").unwrap(), 5);
        assert_eq!(r.string("c").unwrap(), "ab");
        assert!(r.u8("d").is_err());
    }

    #[test]
    fn writer_output_reads_back() {
        let mut w = Ros1Writer::default();
        w.header(3, 5_000_000_007, "cam");
        w.bool(true);
        w.byte_array(&[1, 2]);
        let d = w.finish();
        assert_eq!(d.len(), 4 + 8 + 4 + 3 + 1 + 4 + 2);
        let mut r = Ros1Reader::new(&d);
        assert_eq!(r.u32("seq").unwrap(), 3);
        assert_eq!(r.u32("secs").unwrap(), 5);
        assert_eq!(r.u32("nsecs").unwrap(), 7);
        assert_eq!(r.string("frame_id").unwrap(), "cam");
        assert!(r.bool("b").unwrap());
        assert_eq!(r.byte_array("a").unwrap(), &[1, 2]);
    }

    #[test]
    fn hostile_lengths_are_errors() {
        let d = u32::MAX.to_le_bytes();
        assert!(Ros1Reader::new(&d).byte_array("x").is_err());
    }
}
