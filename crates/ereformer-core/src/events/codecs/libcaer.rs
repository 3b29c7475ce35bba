//! Uncompressed libcaer polarity events (formats §8.2).

use super::carry::Carry;
use super::{base_us, PacketContext, PayloadDecoder};
use crate::events::error::DecodeError;
use crate::events::event::EventSink;

/// 8 bytes per event; the 31-bit rollover is tracked within one message only.
#[derive(Debug, Clone, Default)]
pub struct LibcaerDecoder {
    base_us: i64,
    prev_ts: Option<i32>,
    rollovers: i64,
    width: u32,
    height: u32,
    carry: Carry<8>,
}

impl LibcaerDecoder {
    #[inline(always)]
    fn record(&mut self, r: [u8; 8], sink: &mut EventSink) {
        let data = u32::from_le_bytes([r[0], r[1], r[2], r[3]]);
        let ts = i32::from_le_bytes([r[4], r[5], r[6], r[7]]);
        if self.prev_ts.is_some_and(|p| ts < p) {
            self.rollovers += 1;
        }
        self.prev_ts = Some(ts);
        // t_ns = time_base + ts*1000 + rollovers*2^31*1000, floored to µs.
        let t = self
            .base_us
            .wrapping_add(ts as i64)
            .wrapping_add(self.rollovers.wrapping_mul(1 << 31));
        // Bit 0 (valid mark) is ignored: every record is decoded.
        sink.push_checked(
            t,
            (data >> 17) & 0x7FFF,
            (data >> 2) & 0x7FFF,
            data & 2 != 0,
            self.width,
            self.height,
        );
    }
}

impl PayloadDecoder for LibcaerDecoder {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.base_us = base_us(ctx.time_base_ns);
        self.prev_ts = None;
        self.rollovers = 0;
        self.width = ctx.width;
        self.height = ctx.height;
        self.carry.clear();
    }

    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError> {
        let mut carry = self.carry;
        let res = carry.words(bytes, |r, _| {
            self.record(r, sink);
            Ok(())
        });
        self.carry = carry;
        res
    }

    fn end_message(&mut self) {
        self.carry.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rollover_within_a_message() {
        let rec = |x: u32, y: u32, p: u32, ts: i32| {
            let data = (x << 17) | (y << 2) | (p << 1) | 1;
            let mut v = data.to_le_bytes().to_vec();
            v.extend(ts.to_le_bytes());
            v
        };
        let mut b = rec(3, 4, 1, i32::MAX - 5);
        b.extend(rec(5, 6, 0, 10));
        let mut d = LibcaerDecoder::default();
        let mut s = EventSink::default();
        d.begin_message(&PacketContext {
            time_base_ns: 5_500,
            width: 640,
            height: 480,
        });
        d.feed(&b, &mut s).unwrap();
        assert_eq!(s.events[0].t, 5 + (i32::MAX - 5) as i64);
        assert_eq!(s.events[1].t, 5 + 10 + (1i64 << 31));
        assert_eq!((s.events[0].x, s.events[0].y, s.events[0].p), (3, 4, 1));
    }
}
