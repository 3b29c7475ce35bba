//! The deprecated `trigger` encoding (formats §8.4): triggers only.

use super::carry::Carry;
use super::{PacketContext, PayloadDecoder};
use crate::events::error::DecodeError;
use crate::events::event::{EventSink, Trigger};

/// One u64 per trigger: edge bit 63 (1 rising), id bits 62..48, dt ns bits 31..0.
#[derive(Debug, Clone, Default)]
pub struct TriggerDecoder {
    time_base_ns: u64,
    carry: Carry<8>,
}

impl TriggerDecoder {
    #[inline(always)]
    fn record(&mut self, v: u64, sink: &mut EventSink) {
        let t_ns = self.time_base_ns as u128 + (v & 0xFFFF_FFFF) as u128;
        sink.triggers.push(Trigger {
            t: (t_ns / 1000) as i64,
            id: ((v >> 48) & 0x7FFF) as u16,
            rising: v >> 63 != 0,
        });
    }
}

impl PayloadDecoder for TriggerDecoder {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.time_base_ns = ctx.time_base_ns;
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
