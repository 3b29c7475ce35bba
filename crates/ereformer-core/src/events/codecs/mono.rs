//! The deprecated `mono` encoding (formats §8.4).

use super::carry::Carry;
use super::{PacketContext, PayloadDecoder};
use crate::events::error::DecodeError;
use crate::events::event::EventSink;

/// One u64 per event: polarity bit 63, y bits 62..48, x bits 47..32, dt ns bits 31..0.
#[derive(Debug, Clone, Default)]
pub struct MonoDecoder {
    time_base_ns: u64,
    width: u32,
    height: u32,
    carry: Carry<8>,
}

impl MonoDecoder {
    #[inline(always)]
    fn record(&mut self, v: u64, sink: &mut EventSink) {
        let t_ns = self.time_base_ns as u128 + (v & 0xFFFF_FFFF) as u128;
        sink.push_checked(
            (t_ns / 1000) as i64,
            ((v >> 32) & 0xFFFF) as u32,
            ((v >> 48) & 0x7FFF) as u32,
            v >> 63 != 0,
            self.width,
            self.height,
        );
    }
}

impl PayloadDecoder for MonoDecoder {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.time_base_ns = ctx.time_base_ns;
        self.width = ctx.width;
        self.height = ctx.height;
        self.carry.clear();
    }

    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError> {
        let mut carry = self.carry;
        let res = carry.words(bytes, |r, _| {
            self.record(u64::from_le_bytes(r), sink);
            Ok(())
        });
        self.carry = carry;
        res
    }

    fn end_message(&mut self) {
        self.carry.clear();
    }
}
