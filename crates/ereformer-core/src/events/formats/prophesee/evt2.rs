//! Prophesee EVT 2.0 and EVT 2.1 word decoders.
//!
//! EVT 2.0 is a stream of 32-bit little-endian words; bits 31..28 are the type:
//!
//! | type | name | fields |
//! |------|------|--------|
//! | 0x0 / 0x1 | CD_OFF / CD_ON | time_low 27..22, x 21..11, y 10..0 |
//! | 0x8 | EVT_TIME_HIGH | time_high 27..0 |
//! | 0xA | EXT_TRIGGER | time_low 27..22, channel id 12..8, edge (1 = rising) 0 |
//! | 0xD | IMU_EVT (followed by 5 CONTINUED words) | skipped |
//! | 0xE | OTHERS (monitoring) | skipped |
//! | 0xF | CONTINUED | skipped |
//!
//! Other types are reserved: they are skipped and counted (Metavision's decoder skips them).
//!
//! EVT 2.1 is a stream of 64-bit words whose upper 32 bits are an EVT 2.0 word (same types, same
//! fields), except that a CD word (0x0 EVT_NEG, 0x1 EVT_POS) is a vector: its lower 32 bits are
//! a validity mask, bit i set meaning one event at (x + i, y), x being a multiple of 32 on the
//! sensors that emit it. In the file the 64-bit word is little-endian (lower half, the mask,
//! first), or, with `endianness=legacy` in `% format`, as two little-endian 32-bit halves with
//! the upper one first (what IMX636 and Gen4.1 sensors send).
//!
//! Time: `t = wraps << 34 | time_high << 6 | time_low` µs, time_high being that of the last
//! EVT_TIME_HIGH; a TIME_HIGH smaller than the previous one counts a wrap of the 34-bit counter
//! (it wraps every 2^34 µs, about 4.8 hours). Words before the first TIME_HIGH carry no usable
//! time and are skipped. Nothing is subtracted: times are the sensor's clock.

use crate::events::event::{EventSink, Trigger};

/// The wrap count is capped so that `wraps << 34 | (2^34 - 1)` stays within `i64`: a hostile
/// stream alternating TIME_HIGH values would otherwise overflow the time after 2^29 wraps.
const MAX_WRAPS: u64 = (i64::MAX as u64) >> 34;

/// Time state shared by EVT 2.0 and 2.1.
#[derive(Debug, Clone, Default)]
struct Clock {
    /// `(wraps << 34) | (time_high << 6)`.
    high: u64,
    last_time_high: u32,
    synced: bool,
    wraps: u64,
}

impl Clock {
    #[inline(always)]
    fn time_high(&mut self, w: u32) {
        let th = w & 0x0FFF_FFFF;
        if self.synced && th < self.last_time_high {
            self.wraps = (self.wraps + 1).min(MAX_WRAPS);
        }
        self.synced = true;
        self.last_time_high = th;
        self.high = (self.wraps << 34) | (u64::from(th) << 6);
    }

    /// The time of a word carrying time_low in bits 27..22.
    #[inline(always)]
    fn t(&self, w: u32) -> i64 {
        // high < 2^63 by MAX_WRAPS, so the cast is exact.
        (self.high | u64::from((w >> 22) & 0x3F)) as i64
    }
}

#[inline(always)]
fn trigger(clock: &Clock, w: u32) -> Trigger {
    Trigger {
        t: clock.t(w),
        id: ((w >> 8) & 0x1F) as u16,
        rising: w & 1 != 0,
    }
}

/// The little-endian u32 at the start of `b`. Only called on `chunks_exact` words of 4 or 8
/// bytes, whose length the compiler knows, so the slice checks vanish.
#[inline(always)]
fn le32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    u32::from_le_bytes(a)
}

/// EVT 2.0 decoder state (persists across [`Evt2Decoder::decode`] calls).
#[derive(Debug, Clone, Default)]
pub struct Evt2Decoder {
    clock: Clock,
    reserved_words: u64,
}

impl Evt2Decoder {
    pub const WORD_BYTES: usize = 4;
    /// A word yields at most one CD event.
    pub const MAX_EVENTS_PER_WORD: usize = 1;

    /// Number of 34-bit time wraps counted so far.
    pub fn wraps(&self) -> u64 {
        self.clock.wraps
    }

    /// Words of reserved types skipped so far.
    pub fn reserved_words(&self) -> u64 {
        self.reserved_words
    }

    /// Decodes the whole words of `bytes` (a trailing partial word is ignored: the caller keeps
    /// it for the next call) into `sink`; events outside `width` x `height` are dropped.
    pub fn decode(&mut self, bytes: &[u8], width: u32, height: u32, sink: &mut EventSink) {
        let mut words = bytes.chunks_exact(Self::WORD_BYTES);
        if !self.clock.synced {
            for b in words.by_ref() {
                let w = le32(b);
                if w >> 28 == 0x8 {
                    self.clock.time_high(w);
                    break;
                }
            }
        }
        sink.events.reserve(words.len() * Self::MAX_EVENTS_PER_WORD);
        let clock = &mut self.clock;
        for b in words {
            let w = le32(b);
            match w >> 28 {
                ty @ (0x0 | 0x1) => sink.push_checked(
                    clock.t(w),
                    (w >> 11) & 0x7FF,
                    w & 0x7FF,
                    ty == 1,
                    width,
                    height,
                ),
                0x8 => clock.time_high(w),
                0xA => sink.triggers.push(trigger(clock, w)),
                0xD..=0xF => {}
                _ => self.reserved_words += 1,
            }
        }
    }
}

/// EVT 2.1 decoder state (persists across [`Evt21Decoder::decode`] calls).
#[derive(Debug, Clone, Default)]
pub struct Evt21Decoder {
    clock: Clock,
    /// The halves of each 64-bit word are swapped (`endianness=legacy`).
    legacy: bool,
    reserved_words: u64,
}

impl Evt21Decoder {
    pub const WORD_BYTES: usize = 8;
    /// A vector word yields up to 32 CD events.
    pub const MAX_EVENTS_PER_WORD: usize = 32;

    pub fn new(legacy: bool) -> Self {
        Self {
            legacy,
            ..Self::default()
        }
    }

    /// Number of 34-bit time wraps counted so far.
    pub fn wraps(&self) -> u64 {
        self.clock.wraps
    }

    /// Words of reserved types skipped so far.
    pub fn reserved_words(&self) -> u64 {
        self.reserved_words
    }

    /// (upper half: the EVT 2.0-like word, lower half: the mask) of one 8-byte word.
    #[inline(always)]
    fn halves(&self, b: &[u8]) -> (u32, u32) {
        let first = le32(b);
        let second = le32(&b[4..]);
        if self.legacy {
            (first, second)
        } else {
            (second, first)
        }
    }

    /// Decodes the whole words of `bytes` into `sink` (as [`Evt2Decoder::decode`]).
    pub fn decode(&mut self, bytes: &[u8], width: u32, height: u32, sink: &mut EventSink) {
        let mut words = bytes.chunks_exact(Self::WORD_BYTES);
        if !self.clock.synced {
            for b in words.by_ref() {
                let (w, _) = self.halves(b);
                if w >> 28 == 0x8 {
                    self.clock.time_high(w);
                    break;
                }
            }
        }
        let legacy = self.legacy;
        let clock = &mut self.clock;
        for b in words {
            let (first, second) = (le32(b), le32(&b[4..]));
            let (w, mut mask) = if legacy {
                (first, second)
            } else {
                (second, first)
            };
            match w >> 28 {
                ty @ (0x0 | 0x1) => {
                    let t = clock.t(w);
                    let x = (w >> 11) & 0x7FF;
                    let y = w & 0x7FF;
                    let p = ty == 1;
                    // Bit 0 is x itself, LSB first.
                    while mask != 0 {
                        let i = mask.trailing_zeros();
                        sink.push_checked(t, x + i, y, p, width, height);
                        mask &= mask - 1;
                    }
                }
                0x8 => clock.time_high(w),
                0xA => sink.triggers.push(trigger(clock, w)),
                0xE | 0xF => {}
                _ => self.reserved_words += 1,
            }
        }
    }
}

/// Test encoders: the documented layouts written by hand, so that decoding can be checked
/// against known event lists.
#[cfg(test)]
pub(crate) mod encode {
    use crate::events::event::{Event, Trigger};

    enum Item {
        Cd(Event),
        Trig(Trigger),
    }

    fn items(events: &[Event], triggers: &[Trigger]) -> Vec<(i64, Item)> {
        let mut v: Vec<(i64, Item)> = events.iter().map(|e| (e.t, Item::Cd(*e))).collect();
        v.extend(triggers.iter().map(|t| (t.t, Item::Trig(*t))));
        // Stable: events keep their order at equal times, triggers follow them.
        v.sort_by_key(|(t, _)| *t);
        v
    }

    fn time_high(t: i64) -> u32 {
        0x8000_0000 | (((t >> 6) as u32) & 0x0FFF_FFFF)
    }

    fn low(t: i64) -> u32 {
        ((t & 0x3F) as u32) << 22
    }

    fn trigger_word(t: &Trigger) -> u32 {
        0xA000_0000 | low(t.t) | (u32::from(t.id & 0x1F) << 8) | u32::from(t.rising)
    }

    /// EVT 2.0 words (with a TIME_HIGH whenever `t >> 6` changes), time-sorted.
    pub fn evt2(events: &[Event], triggers: &[Trigger]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut last_high = None;
        for (t, item) in items(events, triggers) {
            if last_high != Some(t >> 6) {
                out.extend_from_slice(&time_high(t).to_le_bytes());
                last_high = Some(t >> 6);
            }
            let w = match item {
                Item::Cd(e) => {
                    (u32::from(e.p) << 28) | low(t) | (u32::from(e.x) << 11) | u32::from(e.y)
                }
                Item::Trig(tr) => trigger_word(&tr),
            };
            out.extend_from_slice(&w.to_le_bytes());
        }
        out
    }

    /// EVT 2.1 words: consecutive events with the same t, y, p in one 32-aligned column group,
    /// with x increasing, share one vector word.
    pub fn evt21(events: &[Event], triggers: &[Trigger], legacy: bool) -> Vec<u8> {
        let mut out = Vec::new();
        let mut push = |hi: u32, lo: u32| {
            let (a, b) = if legacy { (hi, lo) } else { (lo, hi) };
            out.extend_from_slice(&a.to_le_bytes());
            out.extend_from_slice(&b.to_le_bytes());
        };
        let mut last_high = None;
        let mut group: Option<(Event, u32)> = None;
        let flush = |g: &mut Option<(Event, u32)>, push: &mut dyn FnMut(u32, u32)| {
            if let Some((e, mask)) = g.take() {
                let base = u32::from(e.x) & !31;
                let hi = (u32::from(e.p) << 28) | low(e.t) | (base << 11) | u32::from(e.y);
                push(hi, mask);
            }
        };
        for (t, item) in items(events, triggers) {
            if last_high != Some(t >> 6) {
                flush(&mut group, &mut push);
                push(time_high(t), 0);
                last_high = Some(t >> 6);
            }
            match item {
                Item::Cd(e) => {
                    let bit = u32::from(e.x) & 31;
                    let joins = group.as_ref().is_some_and(|(g, mask)| {
                        g.t == e.t
                            && g.y == e.y
                            && g.p == e.p
                            && (g.x & !31) == (e.x & !31)
                            && (*mask >> bit) == 0
                    });
                    if joins {
                        if let Some((_, mask)) = group.as_mut() {
                            *mask |= 1 << bit;
                        }
                    } else {
                        flush(&mut group, &mut push);
                        group = Some((e, 1 << bit));
                    }
                }
                Item::Trig(tr) => {
                    flush(&mut group, &mut push);
                    push(trigger_word(&tr), 0);
                }
            }
        }
        flush(&mut group, &mut push);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::event::Event;
    use proptest::prelude::*;

    fn ev(t: i64, x: u16, y: u16, p: u8) -> Event {
        Event { t, x, y, p }
    }

    fn decode2(bytes: &[u8], split: usize) -> EventSink {
        let mut d = Evt2Decoder::default();
        let mut sink = EventSink::default();
        // Feed whole words in slices, as the stream does.
        for c in bytes.chunks((split.max(1)) * 4) {
            d.decode(c, u32::MAX, u32::MAX, &mut sink);
        }
        sink
    }

    fn decode21(bytes: &[u8], legacy: bool) -> EventSink {
        let mut d = Evt21Decoder::new(legacy);
        let mut sink = EventSink::default();
        d.decode(bytes, u32::MAX, u32::MAX, &mut sink);
        sink
    }

    #[test]
    fn evt2_known_words() {
        // TIME_HIGH 2 → 128 µs; CD_ON t_low 5 at (3, 7); trigger id 4 rising at t_low 6.
        let words: [u32; 4] = [
            0x1000_0000 | (1 << 11), // before the first TIME_HIGH: skipped
            0x8000_0002,
            0x1000_0000 | (5 << 22) | (3 << 11) | 7,
            0xA000_0000 | (6 << 22) | (4 << 8) | 1,
        ];
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let s = decode2(&bytes, 100);
        assert_eq!(s.events, vec![ev(133, 3, 7, 1)]);
        assert_eq!(
            s.triggers,
            vec![Trigger {
                t: 134,
                id: 4,
                rising: true
            }]
        );
    }

    #[test]
    fn evt2_smaller_time_high_counts_a_wrap() {
        let words: [u32; 4] = [0x8FFF_FFFF, 0x8000_0001, 2 << 22, 0x3000_0000];
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let mut d = Evt2Decoder::default();
        let mut s = EventSink::default();
        d.decode(&bytes, 640, 480, &mut s);
        assert_eq!(d.wraps(), 1);
        assert_eq!(d.reserved_words(), 1);
        assert_eq!(s.events, vec![ev((1 << 34) | 64 | 2, 0, 0, 0)]);
    }

    #[test]
    fn evt21_known_words_both_layouts() {
        // TIME_HIGH 1 (64 µs), then EVT_POS t_low 3, x 32, y 9, mask bits 0, 2, 31.
        let hi = [0x8000_0001u32, 0x1000_0000 | (3 << 22) | (32 << 11) | 9];
        let lo = [0u32, 0x8000_0005];
        for legacy in [false, true] {
            let mut bytes = Vec::new();
            for (h, l) in hi.iter().zip(&lo) {
                let (a, b) = if legacy { (h, l) } else { (l, h) };
                bytes.extend_from_slice(&a.to_le_bytes());
                bytes.extend_from_slice(&b.to_le_bytes());
            }
            let s = decode21(&bytes, legacy);
            assert_eq!(
                s.events,
                vec![ev(67, 32, 9, 1), ev(67, 34, 9, 1), ev(67, 63, 9, 1)],
                "legacy {legacy}"
            );
        }
    }

    fn arb_stream() -> impl Strategy<Value = (Vec<Event>, Vec<Trigger>)> {
        let events = prop::collection::vec((0i64..5_000, 0u16..1280, 0u16..720, 0u8..2), 0..400);
        let triggers = prop::collection::vec((0i64..5_000, 0u16..32, any::<bool>()), 0..20);
        (events, triggers).prop_map(|(e, tr)| {
            let mut e: Vec<Event> = e.into_iter().map(|(t, x, y, p)| ev(t, x, y, p)).collect();
            e.sort_by_key(|e| e.t);
            let mut tr: Vec<Trigger> = tr
                .into_iter()
                .map(|(t, id, rising)| Trigger { t, id, rising })
                .collect();
            tr.sort_by_key(|t| t.t);
            (e, tr)
        })
    }

    /// Time offset so that encoded times start after a TIME_HIGH well above 0.
    const T0: i64 = 913_716_224;

    proptest! {
        #[test]
        fn evt2_round_trip((events, triggers) in arb_stream(), split in 1usize..64) {
            let events: Vec<Event> = events.into_iter().map(|e| Event { t: e.t + T0, ..e }).collect();
            let triggers: Vec<Trigger> = triggers.into_iter().map(|t| Trigger { t: t.t + T0, ..t }).collect();
            let s = decode2(&encode::evt2(&events, &triggers), split);
            prop_assert_eq!(s.events, events);
            prop_assert_eq!(s.triggers, triggers);
        }

        #[test]
        fn evt21_round_trip((events, triggers) in arb_stream(), legacy in any::<bool>()) {
            let events: Vec<Event> = events.into_iter().map(|e| Event { t: e.t + T0, ..e }).collect();
            let triggers: Vec<Trigger> = triggers.into_iter().map(|t| Trigger { t: t.t + T0, ..t }).collect();
            // The encoder joins only x-increasing runs, so the decoder gives back the same order.
            let s = decode21(&encode::evt21(&events, &triggers, legacy), legacy);
            prop_assert_eq!(s.events, events);
            prop_assert_eq!(s.triggers, triggers);
        }

        #[test]
        fn arbitrary_words_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..4096)) {
            let mut s = EventSink::default();
            let mut d2 = Evt2Decoder::default();
            d2.decode(&bytes, 640, 480, &mut s);
            prop_assert!(s.events.len() <= bytes.len() / 4);
            let mut d21 = Evt21Decoder::new(bytes.first().is_some_and(|b| b & 1 == 1));
            s.clear();
            d21.decode(&bytes, 640, 480, &mut s);
            prop_assert!(s.events.len() <= bytes.len() / 8 * 32);
        }
    }
}
