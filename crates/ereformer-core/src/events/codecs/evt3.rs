//! Prophesee EVT 3.0 decoder (formats §8.1).

use super::carry::Carry;
use super::{PacketContext, PayloadDecoder};
use crate::events::error::DecodeError;
use crate::events::event::{EventSink, Trigger};

/// Backward TIME_HIGH steps up to this many ticks (of 4096 µs) are jitter, not wraps.
const JITTER_TICKS: u64 = 10;

/// The longest forward step between TIME_HIGH words that is believed (256 ticks, 1.05 s). The
/// sensor writes a TIME_HIGH word every tick it has events for, and drivers pack them every few
/// milliseconds, so a wrap shows as 4095 → 0 or a few ticks across; a step past this is counted
/// in [`EventSink::time_jumps`] (and a backward one is not taken as a wrap).
const MAX_TICK_GAP: u64 = 256;

/// EVT3 state. Time base, wraps and addresses persist across the messages of a topic; the
/// message's `time_base` and header stamp are not used (formats §8.1, §9).
#[derive(Debug, Clone, Default)]
pub struct Evt3Decoder {
    /// `(wraps << 24) | (time_high << 12)`.
    high: u64,
    time_low: u64,
    seen_time_high: bool,
    /// A TIME_HIGH followed by a TIME_LOW has been seen; never re-synchronises after.
    synced: bool,
    y: u32,
    base_x: u32,
    vector_pol: bool,
    width: u32,
    height: u32,
    carry: Carry<2>,
    wraps: u64,
}

impl Evt3Decoder {
    /// Number of 24-bit time wraps counted so far.
    pub fn wraps(&self) -> u64 {
        self.wraps
    }

    #[inline(always)]
    fn t(&self) -> i64 {
        (self.high | self.time_low) as i64
    }

    #[inline(always)]
    fn word(&mut self, w: u16, at: usize, sink: &mut EventSink) -> Result<(), DecodeError> {
        let ty = w >> 12;
        match ty {
            0x8 => {
                let th = (w & 0xFFF) as u64;
                let last = (self.high >> 12) & 0xFFF;
                if self.seen_time_high {
                    // Ticks forward from `last` to `th` on the 12-bit wheel.
                    let ahead = th.wrapping_sub(last) & 0xFFF;
                    if th < last && last - th > JITTER_TICKS {
                        if ahead <= MAX_TICK_GAP {
                            self.high = self.high.wrapping_add(1 << 24);
                            self.wraps += 1;
                        } else {
                            // Far backwards is no wrap: a lone corrupt word counted as one would
                            // move every later event 16.8 s on. Time steps back, and the
                            // binner drops the events it stamps, so the damage stays local.
                            sink.time_jumps += 1;
                        }
                    } else if th > last && ahead > MAX_TICK_GAP {
                        sink.time_jumps += 1;
                    }
                }
                self.high = (self.high & !0xFF_FFFF) | (th << 12);
                self.seen_time_high = true;
            }
            0x6 => {
                self.time_low = (w & 0xFFF) as u64;
                if self.seen_time_high {
                    self.synced = true;
                }
            }
            0x1 | 0x9 | 0xB | 0xC | 0xD => {
                return Err(DecodeError::ReservedWord {
                    encoding: "evt3",
                    word_type: ty,
                    at,
                })
            }
            _ if !self.synced => {}
            0x0 => self.y = (w & 0x7FF) as u32,
            0x2 => {
                let t = self.t();
                sink.push_checked(
                    t,
                    (w & 0x7FF) as u32,
                    self.y,
                    w & 0x800 != 0,
                    self.width,
                    self.height,
                );
            }
            0x3 => {
                self.base_x = (w & 0x7FF) as u32;
                self.vector_pol = w & 0x800 != 0;
            }
            0x4 => self.vector((w & 0xFFF) as u32, 12, sink),
            0x5 => self.vector((w & 0xFF) as u32, 8, sink),
            0xA => sink.triggers.push(Trigger {
                t: self.t(),
                id: (w >> 8) & 0xF,
                rising: w & 1 != 0,
            }),
            // TIME_LOW/HIGH handled above; CONTINUED_4, OTHERS, CONTINUED_12: ignored.
            _ => {}
        }
        Ok(())
    }

    #[inline(always)]
    fn vector(&mut self, mut mask: u32, width: u32, sink: &mut EventSink) {
        let t = self.t();
        // LSB first: bit 0 is base_x.
        while mask != 0 {
            let i = mask.trailing_zeros();
            sink.push_checked(
                t,
                self.base_x.wrapping_add(i),
                self.y,
                self.vector_pol,
                self.width,
                self.height,
            );
            mask &= mask - 1;
        }
        // base_x advances whether or not bits are set.
        self.base_x = self.base_x.wrapping_add(width);
    }
}

impl PayloadDecoder for Evt3Decoder {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.width = ctx.width;
        self.height = ctx.height;
        self.carry.clear();
    }

    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError> {
        if let Some(base) = self.carry.take_whole(bytes) {
            // No partial word pending: a plain loop, into which the compiler inlines `word`
            // (through the carry's closure it did not, which cost a third of the speed).
            for (i, w) in bytes.chunks_exact(2).enumerate() {
                self.word(u16::from_le_bytes([w[0], w[1]]), base + 2 * i, sink)?;
            }
            return Ok(());
        }
        let mut carry = self.carry;
        let res = carry.words(bytes, |w, at| self.word(u16::from_le_bytes(w), at, sink));
        self.carry = carry;
        res
    }

    fn end_message(&mut self) {
        // An odd trailing byte is ignored (formats §8.1).
        self.carry.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(words: &[u16], w: u32, h: u32) -> (EventSink, Evt3Decoder) {
        let mut d = Evt3Decoder::default();
        let mut sink = EventSink::default();
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        d.begin_message(&PacketContext {
            time_base_ns: 0,
            width: w,
            height: h,
        });
        d.feed(&bytes, &mut sink).unwrap();
        d.end_message();
        (sink, d)
    }

    #[test]
    fn skips_until_time_high_then_time_low() {
        let (s, _) = decode(
            &[0x0005, 0x2003, 0x8001, 0x2004, 0x6002, 0x0007, 0x2803],
            640,
            480,
        );
        assert_eq!(s.events.len(), 1);
        assert_eq!(
            s.events[0],
            crate::events::Event {
                t: (1 << 12) | 2,
                x: 3,
                y: 7,
                p: 1
            }
        );
    }

    #[test]
    fn vectors_are_lsb_first_and_advance_base_x() {
        let (s, _) = decode(
            &[0x8000, 0x6000, 0x0001, 0x3010, 0x4000, 0x4005, 0x5081],
            640,
            480,
        );
        let xs: Vec<u16> = s.events.iter().map(|e| e.x).collect();
        assert_eq!(xs, vec![0x10 + 12, 0x10 + 14, 0x10 + 24, 0x10 + 31]);
    }

    #[test]
    fn counts_wraps_but_not_jitter() {
        let (s, d) = decode(
            &[0x8FFF, 0x6000, 0x8FF8, 0x8FFF, 0x8000, 0x6001, 0x2001],
            640,
            480,
        );
        assert_eq!(d.wraps(), 1);
        assert_eq!(s.events[0].t, (1 << 24) | 1);
    }

    #[test]
    fn a_lone_corrupt_time_high_is_counted_not_taken_as_a_wrap() {
        // 0x500 ticks, then one corrupt TIME_HIGH far back, then the stream goes on at 0x500.
        let (s, d) = decode(
            &[0x8500, 0x6000, 0x8100, 0x8500, 0x6001, 0x0001, 0x2001],
            640,
            480,
        );
        assert_eq!(d.wraps(), 0);
        assert_eq!(s.time_jumps, 2, "the step back and the step forward again");
        assert_eq!(s.events[0].t, (0x500 << 12) | 1);
        // A real wrap a few ticks across the end of the wheel is still a wrap, and no jump.
        let (s, d) = decode(&[0x8FFE, 0x6000, 0x8002, 0x6001, 0x2001], 640, 480);
        assert_eq!((d.wraps(), s.time_jumps), (1, 0));
        assert_eq!(s.events[0].t, (1 << 24) | (2 << 12) | 1);
    }

    #[test]
    fn words_may_straddle_feeds_and_out_of_sensor_is_dropped() {
        let words = [0x8000u16, 0x6000, 0x0001, 0x2005, 0x2300];
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let mut d = Evt3Decoder::default();
        let mut sink = EventSink::default();
        d.begin_message(&PacketContext {
            time_base_ns: 0,
            width: 10,
            height: 10,
        });
        for b in bytes.chunks(3) {
            d.feed(b, &mut sink).unwrap();
        }
        d.end_message();
        assert_eq!(sink.events.len(), 1);
        assert_eq!(sink.dropped, 1);
    }

    #[test]
    fn reserved_words_are_errors() {
        let mut d = Evt3Decoder::default();
        let mut sink = EventSink::default();
        d.begin_message(&PacketContext::default());
        assert!(matches!(
            d.feed(&0x9000u16.to_le_bytes(), &mut sink),
            Err(DecodeError::ReservedWord { word_type: 9, .. })
        ));
    }
}
