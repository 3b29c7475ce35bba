//! Compressed libcaer decoder, libcaer_driver's default (formats §8.3).

use super::carry::Carry;
use super::{base_us, PacketContext, PayloadDecoder};
use crate::events::error::DecodeError;
use crate::events::event::EventSink;

/// libcaer_cmp state. Time is reset at every message (it is an offset from the message's
/// `time_base`); the current x, base_y and vector polarity persist across messages.
#[derive(Debug, Clone, Default)]
pub struct LibcaerCmpDecoder {
    time_high: u64,
    time_low: u64,
    x: u32,
    base_y: u32,
    vector_pol: bool,
    base_us: i64,
    width: u32,
    height: u32,
    carry: Carry<2>,
}

impl LibcaerCmpDecoder {
    #[inline(always)]
    fn t(&self) -> i64 {
        // floor((time_base + offset_us * 1000) / 1000) = floor(time_base / 1000) + offset_us.
        // (Not the C++ decoder's multiplied sum: see the trap in formats §8.3.)
        self.base_us
            .wrapping_add((self.time_high | self.time_low) as i64)
    }

    #[inline(always)]
    fn word(&mut self, w: u16, at: usize, sink: &mut EventSink) -> Result<(), DecodeError> {
        match w >> 12 {
            0 => self.time_high = ((w & 0xFFF) as u64) << 12,
            1 => self.time_low = (w & 0xFFF) as u64,
            2 => self.x = (w & 0x7FF) as u32,
            3 => sink.push_checked(
                self.t(),
                self.x,
                (w & 0x7FF) as u32,
                w & 0x800 != 0,
                self.width,
                self.height,
            ),
            4 => {
                self.base_y = (w & 0x7FF) as u32;
                self.vector_pol = w & 0x800 != 0;
            }
            5 => {
                let t = self.t();
                let mut mask = (w & 0xFF) as u32;
                while mask != 0 {
                    let i = mask.trailing_zeros();
                    sink.push_checked(
                        t,
                        self.x,
                        self.base_y.wrapping_add(i),
                        self.vector_pol,
                        self.width,
                        self.height,
                    );
                    mask &= mask - 1;
                }
                self.base_y = self.base_y.wrapping_add(8);
            }
            code => {
                return Err(DecodeError::ReservedWord {
                    encoding: "libcaer_cmp",
                    word_type: code,
                    at,
                })
            }
        }
        Ok(())
    }
}

impl PayloadDecoder for LibcaerCmpDecoder {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.time_high = 0;
        self.time_low = 0;
        self.base_us = base_us(ctx.time_base_ns);
        self.width = ctx.width;
        self.height = ctx.height;
        self.carry.clear();
    }

    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError> {
        let mut carry = self.carry;
        let res = carry.words(bytes, |w, at| self.word(u16::from_le_bytes(w), at, sink));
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
    fn decodes_addresses_vectors_and_time() {
        let words: [u16; 6] = [0x0001, 0x1002, 0x2005, 0x3803, 0x4008, 0x5003];
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let mut d = LibcaerCmpDecoder::default();
        let mut s = EventSink::default();
        let ctx = PacketContext {
            time_base_ns: 1_000_999,
            width: 100,
            height: 100,
        };
        d.begin_message(&ctx);
        d.feed(&bytes, &mut s).unwrap();
        let t = 1000 + ((1 << 12) | 2);
        assert_eq!(s.events.len(), 3);
        assert_eq!(
            (s.events[0].t, s.events[0].x, s.events[0].y, s.events[0].p),
            (t, 5, 3, 1)
        );
        assert_eq!((s.events[1].y, s.events[2].y, s.events[1].p), (8, 9, 0));
        // A new message resets time but keeps x.
        d.begin_message(&ctx);
        d.feed(&0x3001u16.to_le_bytes(), &mut s).unwrap();
        assert_eq!((s.events[3].t, s.events[3].x), (1000, 5));
        assert!(d.feed(&0x7000u16.to_le_bytes(), &mut s).is_err());
    }
}
