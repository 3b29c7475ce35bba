//! Prophesee DAT CD records.
//!
//! After the `%` header come two bytes, the event type and the event size, then fixed-size
//! records. The CD record types are 0x00 (`Event2d`) and 0x0C (`EventCd`), both 8 bytes: a u32
//! LE timestamp in µs, stored as is, and a u32 LE address. In `% Version 2` files (what
//! Metavision writes, and the default when the header has no version) the address holds x in
//! bits 0..13, y in bits 14..27 and the polarity in bits 28..31; in `% Version 1` files x in
//! bits 0..8, y in bits 9..16 and the polarity in bits 17..20. A non-zero polarity is ON.

use super::header::DatVersion;
use crate::events::event::EventSink;

/// DAT event types holding 8-byte CD records.
pub const DAT_CD_TYPES: [u8; 2] = [0x00, 0x0C];

/// The record size of CD events.
pub const DAT_CD_SIZE: u8 = 8;

/// Decoder of 8-byte DAT CD records (stateless: every record carries its full time).
#[derive(Debug, Clone, Copy)]
pub struct DatDecoder {
    version: DatVersion,
}

impl DatDecoder {
    pub const WORD_BYTES: usize = 8;
    pub const MAX_EVENTS_PER_WORD: usize = 1;

    pub fn new(version: DatVersion) -> Self {
        Self { version }
    }

    /// Decodes the whole records of `bytes` into `sink`; events outside `width` x `height`
    /// are dropped.
    pub fn decode(&self, bytes: &[u8], width: u32, height: u32, sink: &mut EventSink) {
        let records = bytes.chunks_exact(Self::WORD_BYTES);
        sink.events.reserve(records.len());
        let (x_mask, y_shift, y_mask, p_shift) = match self.version {
            DatVersion::V1 => (0x1FF, 9, 0xFF, 17),
            DatVersion::V2 => (0x3FFF, 14, 0x3FFF, 28),
        };
        for r in records {
            let mut a = [0u8; 8];
            a.copy_from_slice(r);
            let rec = u64::from_le_bytes(a);
            let t = (rec & 0xFFFF_FFFF) as i64;
            let addr = (rec >> 32) as u32;
            sink.push_checked(
                t,
                addr & x_mask,
                (addr >> y_shift) & y_mask,
                (addr >> p_shift) & 0xF != 0,
                width,
                height,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::event::Event;

    #[test]
    fn v2_and_v1_records() {
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&7u32.to_le_bytes());
        bytes.extend_from_slice(&(639u32 | (479 << 14) | (1 << 28)).to_le_bytes());
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        bytes.extend_from_slice(&(640u32).to_le_bytes());
        let mut s = EventSink::default();
        DatDecoder::new(DatVersion::V2).decode(&bytes, 640, 480, &mut s);
        assert_eq!(
            s.events,
            vec![Event {
                t: 7,
                x: 639,
                y: 479,
                p: 1
            }]
        );
        assert_eq!(s.dropped, 1);

        let mut s = EventSink::default();
        let v1 = (303u32 | (239 << 9) | (1 << 17)).to_le_bytes();
        let rec: Vec<u8> = 5u32.to_le_bytes().iter().chain(&v1).copied().collect();
        DatDecoder::new(DatVersion::V1).decode(&rec, 304, 240, &mut s);
        assert_eq!(
            s.events,
            vec![Event {
                t: 5,
                x: 303,
                y: 239,
                p: 1
            }]
        );
    }
}
