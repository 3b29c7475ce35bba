//! Prophesee RAW (EVT 2.0, EVT 2.1, EVT 3.0) and DAT files.
//!
//! Both formats start with a `%` text header ([`header`]): `% key value` lines, ending at a
//! `% end` line (new style) or at the first byte that does not begin a `%` line (old style).
//! A RAW header names its encoding in `% format ENC;height=H;width=W` or `% evt X.Y` and its
//! size in `% format` or `% geometry WxH`; a DAT header states `% Width` / `% Height` and, after
//! it, two bytes give the record type and size. A file that states no size yields
//! `StreamDescription.width/height = None` and no bounds are applied; where one is stated,
//! events outside it are dropped and counted.
//!
//! The data that follow are a stream of words decoded by a state machine:
//! - EVT 3.0 (16-bit words): exactly the `evt3` payload of ROS `EventPacket`s, so the one
//!   [`Evt3Decoder`](crate::events::codecs::Evt3Decoder) of the ROS path decodes it, fed the
//!   file in blocks with its state (time high, wraps, y, vector base) kept across them: a RAW
//!   file and a recording of the same sensor stream give identical events.
//! - EVT 2.0 (32-bit) and EVT 2.1 (64-bit vector) words: [`evt2`].
//! - DAT: fixed 8-byte records, each carrying its own time: [`dat`].
//!
//! Time conventions: EVT 3.0 as the ROS payload (sensor µs with 24-bit wraps counted);
//! EVT 2.x `wraps << 34 | time_high << 6 | time_low`; DAT the stored u32 µs. Nothing is
//! subtracted. Words before the first time-high word carry no usable time and are skipped.
//!
//! Design: one [`PropheseeStream`] reads either format through a fixed read buffer (at most
//! 1 MiB) and hands whole words to the decoder in slices sized so that a batch never exceeds
//! [`MAX_BATCH_EVENTS`](super::MAX_BATCH_EVENTS) events (a word yields at most 1, 12 or 32);
//! a word cut by the end of a read waits at the front of the buffer for the next one. A file cut
//! mid-word keeps every complete word and reports `Warning::Truncated`. Memory does not depend
//! on the file's size, and the hot loops run over byte slices with no per-word calls.

pub mod dat;
pub mod evt2;
pub mod header;
mod reader;
mod source;

pub use header::{
    sniff, DatVersion, Header, PropheseeFile, RawEncoding, RawLayout, MAX_HEADER_BYTES,
    SUPPORTED_RAW_ENCODINGS,
};
pub use reader::{open, open_dat, open_raw, PropheseeStream};

use std::path::Path;

use super::EventStream;
use crate::events::error::EventsError;

/// What decoding a whole in-memory file gave.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DecodeSummary {
    pub batches: u64,
    pub events: u64,
    pub triggers: u64,
    pub dropped: u64,
    pub warnings: usize,
}

/// Decodes a whole in-memory RAW or DAT file (the fuzz entry point): never panics, allocates
/// at most one read buffer and one batch whatever the bytes say.
pub fn decode_bytes(bytes: &[u8]) -> Result<DecodeSummary, EventsError> {
    let mut s = PropheseeStream::new(bytes, Path::new("<memory>"))?;
    let mut out = DecodeSummary::default();
    while let Some(b) = s.next_batch()? {
        out.batches += 1;
        out.events += b.events.len() as u64;
        out.triggers += b.triggers.len() as u64;
        out.dropped += b.dropped;
    }
    out.warnings = s.take_warnings().len();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::evt2::encode;
    use super::*;
    use crate::events::event::{Event, Trigger};
    use crate::events::formats::MAX_BATCH_EVENTS;
    use crate::events::mcap_reader::Warning;
    use proptest::prelude::*;
    use sha2::{Digest, Sha256};
    use std::path::PathBuf;

    fn fixture(name: &str) -> Option<PathBuf> {
        [
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/formats"),
            PathBuf::from(std::env::var_os("EREFORMER_SHARED").unwrap_or_default())
                .join("fixtures/formats"),
        ]
        .into_iter()
        .map(|d| d.join(name))
        .find(|p| p.exists())
    }

    fn expected(name: &str) -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(fixture("EXPECTED.json")?).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v["files"].get(name).cloned()
    }

    #[derive(Default)]
    struct Decoded {
        events: Vec<Event>,
        triggers: Vec<Trigger>,
        dropped: u64,
        warnings: Vec<Warning>,
    }

    /// Decodes a stream, checking the batch invariants on the way.
    fn drain<R: std::io::Read + Send>(s: &mut PropheseeStream<R>) -> Result<Decoded, EventsError> {
        let mut d = Decoded::default();
        let mut index = 0;
        let mut last_offset = None;
        while let Some(b) = s.next_batch()? {
            assert_eq!(b.message_index, index);
            assert!(b.events.len() <= MAX_BATCH_EVENTS);
            assert!(b.triggers.len() <= MAX_BATCH_EVENTS);
            assert!(b.offset >= s.data_offset());
            assert!(last_offset.is_none_or(|o| b.offset > o));
            last_offset = Some(b.offset);
            index += 1;
            d.events.extend_from_slice(&b.events);
            d.triggers.extend_from_slice(&b.triggers);
            d.dropped += b.dropped;
        }
        d.warnings = s.take_warnings();
        Ok(d)
    }

    fn check_against_expected(name: &str) {
        let (Some(path), Some(exp)) = (fixture(name), expected(name)) else {
            eprintln!("skipping {name}: fixture not found");
            return;
        };
        let mut s = open(&path).unwrap();
        let d = drain(&mut s).unwrap();
        let topic = &exp["topics"][0];
        let desc = s.description().clone();
        assert_eq!(desc.format, exp["format"].as_str().unwrap());
        if desc.format == "prophesee_raw" {
            assert_eq!(desc.encoding, topic["encoding"].as_str());
            assert_eq!(
                s.header().has_end_line,
                exp["header_has_end_line"].as_bool().unwrap()
            );
            let want: Vec<(String, String)> = exp["header"]
                .as_object()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.as_str().unwrap().to_string()))
                .collect();
            let mut got = s.header().entries.clone();
            got.sort();
            let mut want = want;
            want.sort();
            assert_eq!(got, want);
            assert_eq!(s.wraps(), topic["wraps"].as_u64().unwrap());
        } else {
            assert_eq!(desc.encoding, None);
        }
        assert_eq!(
            s.data_offset() - u64::from(desc.format == "prophesee_dat") * 2,
            exp["header_bytes"].as_u64().unwrap()
        );
        assert_eq!(desc.width.map(u64::from), topic["width"].as_u64());
        assert_eq!(desc.height.map(u64::from), topic["height"].as_u64());
        assert_eq!(desc.stream, None);

        let e = &d.events;
        assert_eq!(e.len() as u64, topic["events"].as_u64().unwrap());
        assert_eq!(d.dropped, topic["dropped"].as_u64().unwrap());
        let on = e.iter().filter(|e| e.p == 1).count() as u64;
        assert_eq!(on, topic["on"].as_u64().unwrap());
        assert_eq!(e.len() as u64 - on, topic["off"].as_u64().unwrap());
        assert_eq!(e.first().map(|e| e.t), topic["first_t_us"].as_i64());
        assert_eq!(e.last().map(|e| e.t), topic["last_t_us"].as_i64());
        let sum_x: u64 = e.iter().map(|e| u64::from(e.x)).sum();
        let sum_y: u64 = e.iter().map(|e| u64::from(e.y)).sum();
        let sum_t: i128 = e.iter().map(|e| i128::from(e.t)).sum();
        let t0 = e.first().map_or(0, |e| e.t);
        let sum_dt: i64 = e.iter().map(|e| e.t - t0).sum();
        assert_eq!(sum_x, topic["sum_x"].as_u64().unwrap());
        assert_eq!(sum_y, topic["sum_y"].as_u64().unwrap());
        assert_eq!(sum_t.to_string(), topic["sum_t_us"].as_str().unwrap());
        assert_eq!(sum_dt, topic["sum_dt_us"].as_i64().unwrap());
        assert_eq!(
            e.iter().map(|e| u64::from(e.x)).max(),
            topic["max_x"].as_u64()
        );
        assert_eq!(
            e.iter().map(|e| u64::from(e.y)).max(),
            topic["max_y"].as_u64()
        );
        let mut h = Sha256::new();
        for ev in e {
            h.update(ev.t.to_le_bytes());
            h.update(ev.x.to_le_bytes());
            h.update(ev.y.to_le_bytes());
            h.update([ev.p]);
        }
        let sha: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(sha, topic["sha256"].as_str().unwrap());

        let tr = &d.triggers;
        assert_eq!(tr.len() as u64, topic["triggers"].as_u64().unwrap());
        if !tr.is_empty() {
            assert_eq!(
                tr.first().map(|t| t.t),
                topic["trigger_first_t_us"].as_i64()
            );
            assert_eq!(tr.last().map(|t| t.t), topic["trigger_last_t_us"].as_i64());
            let sum: i64 = tr.iter().map(|t| t.t).sum();
            assert_eq!(sum, topic["trigger_sum_t_us"].as_i64().unwrap());
            let rising = tr.iter().filter(|t| t.rising).count() as u64;
            assert_eq!(rising, topic["trigger_rising"].as_u64().unwrap());
            let ids: u64 = tr.iter().map(|t| u64::from(t.id)).sum();
            assert_eq!(ids, topic["trigger_sum_id"].as_u64().unwrap());
        }

        match exp["outcome"].as_str().unwrap() {
            "ok" => assert!(d.warnings.is_empty(), "{:?}", d.warnings),
            "truncated" => {
                let len = std::fs::metadata(&path).unwrap().len();
                let trailing = exp["trailing_bytes"].as_u64().unwrap();
                assert_eq!(
                    d.warnings,
                    vec![Warning::Truncated {
                        offset: len - trailing,
                        file_len: len
                    }]
                );
            }
            other => panic!("unexpected outcome {other}"),
        }
    }

    #[test]
    fn evt3_vga_raw_matches_expected() {
        check_against_expected("evt3_vga.raw");
    }

    #[test]
    fn evt2_gen3_raw_matches_expected() {
        check_against_expected("evt2_gen3.raw");
    }

    #[test]
    fn cd_vga_dat_matches_expected() {
        check_against_expected("cd_vga.dat");
    }

    #[test]
    fn truncated_evt2_keeps_complete_words() {
        check_against_expected("damaged_truncated_evt2.raw");
    }

    #[test]
    fn bad_geometry_evt3_drops_and_counts() {
        check_against_expected("damaged_bad_geometry_evt3.raw");
    }

    #[test]
    fn sniff_fixtures() {
        for (name, kind) in [
            ("evt3_vga.raw", PropheseeFile::Raw),
            ("evt2_gen3.raw", PropheseeFile::Raw),
            ("cd_vga.dat", PropheseeFile::Dat),
        ] {
            let Some(p) = fixture(name) else { return };
            let bytes = std::fs::read(p).unwrap();
            assert_eq!(sniff(&bytes[..4096]), Some(kind), "{name}");
        }
        for other in [
            "davis346.aedat4",
            "dsec_events.h5",
            "prophesee_evt3_ros1.bag",
        ] {
            let Some(p) = fixture(other) else { return };
            let bytes = std::fs::read(p).unwrap();
            assert_eq!(sniff(&bytes[..4096]), None, "{other}");
        }
    }

    /// The EVT3 stream decoded in reads of 3, 7 and 4097 bytes (odd, so words straddle reads)
    /// equals the file decoded at once.
    #[test]
    fn evt3_reads_of_any_size_agree() {
        let Some(p) = fixture("evt3_vga.raw") else {
            return;
        };
        let bytes = std::fs::read(p).unwrap();
        let whole = drain(&mut PropheseeStream::new(&bytes[..], Path::new("m")).unwrap()).unwrap();
        for step in [3, 7, 4097] {
            let mut s = PropheseeStream::new(Trickle(&bytes, step), Path::new("m")).unwrap();
            let d = drain(&mut s).unwrap();
            assert_eq!(d.events, whole.events, "step {step}");
            assert_eq!(d.triggers, whole.triggers, "step {step}");
        }
    }

    #[test]
    fn large_stream_is_cut_into_full_batches() {
        // 200k events of one EVT 2.1 vector word each (32 events a word).
        let mut events = Vec::new();
        for i in 0..200_000i64 {
            events.push(Event {
                t: 1_000_000 + i / 32,
                x: (i % 32) as u16,
                y: 5,
                p: 1,
            });
        }
        let mut file = b"% format EVT21;height=720;width=1280\n% end\n".to_vec();
        file.extend(encode::evt21(&events, &[], false));
        let mut s = PropheseeStream::new(&file[..], Path::new("m")).unwrap();
        let mut sizes = Vec::new();
        let mut all = Vec::new();
        while let Some(b) = s.next_batch().unwrap() {
            sizes.push(b.events.len());
            all.extend(b.events);
        }
        assert_eq!(all, events);
        assert!(sizes.iter().all(|&n| n <= MAX_BATCH_EVENTS));
        assert!(sizes[0] > MAX_BATCH_EVENTS - 32);
    }

    #[test]
    fn dat_with_other_type_is_an_error_naming_it() {
        let mut file = b"% Data file containing Trigger events.\n% Version 2\n".to_vec();
        let off = file.len() as u64;
        file.extend_from_slice(&[0x0E, 8, 0, 0, 0, 0, 0, 0, 0, 0]);
        let e = match PropheseeStream::new(&file[..], Path::new("m")) {
            Err(e) => e,
            Ok(_) => panic!("type 0x0e accepted"),
        };
        assert_eq!(e.kind(), "unsupported_event_type");
        assert_eq!(e.offset(), Some(off));
        assert!(e.to_string().contains("0x0e"), "{e}");
        file[off as usize] = 0x0C;
        file[off as usize + 1] = 16;
        let e = PropheseeStream::new(&file[..], Path::new("m"))
            .err()
            .unwrap();
        assert!(e.to_string().contains("size 16"), "{e}");
    }

    #[test]
    fn evt3_reserved_word_keeps_events_before_it() {
        // TIME_HIGH, TIME_LOW, ADDR_Y, ADDR_X, then a reserved 0x9 word.
        let words: [u16; 5] = [0x8001, 0x6002, 0x0003, 0x2004, 0x9000];
        let mut file = b"% evt 3.0\n% end\n".to_vec();
        let data = file.len() as u64;
        file.extend(words.iter().flat_map(|w| w.to_le_bytes()));
        let mut s = PropheseeStream::new(&file[..], Path::new("m")).unwrap();
        let b = s.next_batch().unwrap().unwrap();
        assert_eq!(b.events.len(), 1);
        let e = s.next_batch().unwrap_err();
        assert_eq!(e.kind(), "corrupt_word");
        assert_eq!(e.offset(), Some(data + 8));
        assert!(s.next_batch().unwrap().is_none());
    }

    #[test]
    fn headers_alone_and_empty_inputs() {
        for f in [
            &b"% evt 2.0\n"[..],
            b"% evt 3.0\n% end\n",
            b"% Data file containing CD events.\n% Version 2\n",
            b"% Data file containing CD events.\n% Version 2\n\x00",
        ] {
            let s = decode_bytes(f).unwrap();
            assert_eq!(s.events, 0);
        }
        assert_eq!(decode_bytes(b"").unwrap_err().kind(), "unknown_format");
    }

    /// EVT 3.0 words for a time-sorted event list, written by hand from the documented layout:
    /// TIME_HIGH (stepping at most 256 × 4096 µs at a time, as a camera's clock does, so long gaps and wraps decode) and
    /// TIME_LOW when they change, ADDR_Y when y changes; a run of events with the same t, y, p
    /// and increasing x within 44 columns of its first becomes VECT_BASE_X + VECT_12 words (+ a
    /// final VECT_8), a lone event ADDR_X. Triggers (id < 16) become EXT_TRIGGER words.
    fn evt3_words(events: &[Event], triggers: &[Trigger]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut put = |w: u16| out.extend_from_slice(&w.to_le_bytes());
        let (mut high, mut low, mut y): (Option<i64>, Option<i64>, Option<u16>) =
            (None, None, None);
        let mut set_time = |t: i64, put: &mut dyn FnMut(u16)| {
            let h = t >> 12;
            match high {
                Some(mut cur) if cur != h => {
                    while h - cur > 256 {
                        cur += 256;
                        put(0x8000 | (cur & 0xFFF) as u16);
                    }
                    put(0x8000 | (h & 0xFFF) as u16);
                }
                // The stream's time starts at 0: a first word past 2^24 µs is reached through
                // the time-high steps of the wraps before it, as a camera would have written them.
                None => {
                    let mut cur = 0;
                    put(0x8000);
                    while h - cur > 256 {
                        cur += 256;
                        put(0x8000 | (cur & 0xFFF) as u16);
                    }
                    put(0x8000 | (h & 0xFFF) as u16);
                }
                _ => {}
            }
            if high != Some(h) || low != Some(t & 0xFFF) {
                put(0x6000 | (t & 0xFFF) as u16);
            }
            high = Some(h);
            low = Some(t & 0xFFF);
        };
        let mut trig = triggers.iter().peekable();
        let mut i = 0;
        while i < events.len() {
            let e = events[i];
            while let Some(tr) = trig.next_if(|tr| tr.t <= e.t) {
                set_time(tr.t, &mut put);
                put(0xA000 | ((tr.id & 0xF) << 8) | u16::from(tr.rising));
            }
            let mut j = i + 1;
            while j < events.len() {
                let (a, b) = (events[j - 1], events[j]);
                if b.t != e.t || b.y != e.y || b.p != e.p || b.x <= a.x || b.x - e.x >= 44 {
                    break;
                }
                j += 1;
            }
            set_time(e.t, &mut put);
            if y != Some(e.y) {
                put(e.y & 0x7FF);
                y = Some(e.y);
            }
            let p = u16::from(e.p) << 11;
            if j == i + 1 {
                put(0x2000 | p | e.x);
            } else {
                put(0x3000 | p | e.x);
                let span = events[j - 1].x - e.x + 1;
                let mut base = 0;
                while base < span {
                    let mask = events[i..j]
                        .iter()
                        .map(|v| v.x - e.x)
                        .filter(|d| (base..base + 12).contains(d))
                        .fold(0u16, |m, d| m | (1 << (d - base)));
                    if span - base <= 8 {
                        put(0x5000 | mask);
                        base += 8;
                    } else {
                        put(0x4000 | mask);
                        base += 12;
                    }
                }
            }
            i = j;
        }
        for tr in trig {
            set_time(tr.t, &mut put);
            put(0xA000 | ((tr.id & 0xF) << 8) | u16::from(tr.rising));
        }
        out
    }

    fn arb_events() -> impl Strategy<Value = (Vec<Event>, Vec<Trigger>)> {
        // Runs of neighbouring pixels firing together, as the sensor vectorises them.
        let run = (
            0i64..40_000_000,
            0u16..1200,
            0u16..720,
            0u8..2,
            1usize..40,
            1u16..3,
        );
        let triggers = prop::collection::vec((0i64..40_000_000, 0u16..16, any::<bool>()), 0..20);
        (prop::collection::vec(run, 0..200), triggers).prop_map(|(runs, tr)| {
            let mut runs = runs;
            runs.sort_by_key(|r| r.0);
            let mut events = Vec::new();
            for (t, x, y, p, n, step) in runs {
                for k in 0..n {
                    let x = x + step * k as u16;
                    if x < 1280 {
                        events.push(Event { t, x, y, p });
                    }
                }
            }
            let mut tr: Vec<Trigger> = tr
                .into_iter()
                .map(|(t, id, rising)| Trigger { t, id, rising })
                .collect();
            tr.sort_by_key(|t| t.t);
            (events, tr)
        })
    }

    /// Reads in slices of `step` bytes, so words straddle reads.
    struct Trickle<'a>(&'a [u8], usize);
    impl std::io::Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.1.min(buf.len()).min(self.0.len());
            buf[..n].copy_from_slice(&self.0[..n]);
            self.0 = &self.0[n..];
            Ok(n)
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Hand-encoded EVT 3.0 with vectors, read through the stream in odd-sized reads, gives
        /// the events back, with the state carried across reads and batches.
        #[test]
        fn evt3_stream_round_trip((events, triggers) in arb_events(), step in 1usize..5000) {
            let mut file = b"% evt 3.0\n% format EVT3;height=720;width=1280\n% end\n".to_vec();
            file.extend(evt3_words(&events, &triggers));
            let mut s = PropheseeStream::new(Trickle(&file, step), Path::new("m")).unwrap();
            let d = drain(&mut s).unwrap();
            prop_assert_eq!(d.events, events);
            prop_assert_eq!(d.triggers, triggers);
            prop_assert_eq!(d.dropped, 0);
        }

        #[test]
        fn evt2_and_evt21_stream_round_trip(
            (events, triggers) in arb_events(),
            step in 1usize..5000,
            which in 0usize..3,
        ) {
            let (header, data): (&[u8], Vec<u8>) = match which {
                0 => (b"% evt 2.0\n", encode::evt2(&events, &triggers)),
                1 => (b"% format EVT21;height=720;width=1280\n% end\n", encode::evt21(&events, &triggers, false)),
                _ => (b"% format EVT21;endianness=legacy;height=720;width=1280\n% end\n", encode::evt21(&events, &triggers, true)),
            };
            let mut file = header.to_vec();
            file.extend(data);
            let mut s = PropheseeStream::new(Trickle(&file, step), Path::new("m")).unwrap();
            let d = drain(&mut s).unwrap();
            prop_assert_eq!(d.events, events);
            prop_assert_eq!(d.triggers, triggers);
        }
    }

    /// A dense EVT 3.0 stream for the speed measurement: the real events of evt2_gen3.raw
    /// re-encoded with vectors (times moved into the first 24-bit period). `PROPHESEE_DENSE_EVT3=/tmp/x.raw cargo test --release -- --ignored`
    #[test]
    #[ignore]
    fn write_dense_evt3_for_bench() {
        let (Some(out), Some(p)) = (
            std::env::var_os("PROPHESEE_DENSE_EVT3"),
            fixture("evt2_gen3.raw"),
        ) else {
            return;
        };
        let mut d = drain(&mut open(&p).unwrap()).unwrap();
        // EVT 3.0 counts time from its own 24-bit wraps: start in the first wrap period.
        let base = d.events.first().map_or(0, |e| e.t >> 24 << 24);
        for e in &mut d.events {
            e.t -= base;
        }
        let mut file = b"% evt 3.0\n% format EVT3;height=480;width=640\n% end\n".to_vec();
        file.extend(evt3_words(&d.events, &d.triggers));
        std::fs::write(&out, &file).unwrap();
        let back = drain(&mut PropheseeStream::new(&file[..], Path::new("m")).unwrap()).unwrap();
        assert_eq!(back.events, d.events);
    }

    fn headers() -> Vec<&'static [u8]> {
        vec![
            b"% evt 2.0\n",
            b"% format EVT2;height=480;width=640\n% end\n",
            b"% format EVT21;height=720;width=1280\n% end\n",
            b"% format EVT21;endianness=legacy;height=720;width=1280\n% end\n",
            b"% evt 3.0\n% format EVT3;height=480;width=640\n% end\n",
            b"% evt 3.0\n",
            b"% Data file containing CD events.\n% Version 2\n% Width 640\n% Height 480\n\x00\x08",
            b"% Data file containing CD events.\n% Version 1\n\x0c\x08",
        ]
    }

    /// Events decoded from `bytes` never exceed what its words can hold.
    fn events_bound(data_len: usize) -> u64 {
        (data_len as u64 / 2) * 12
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn arbitrary_bytes_after_a_valid_header_never_panic(
            which in 0usize..8,
            data in prop::collection::vec(any::<u8>(), 0..20_000),
        ) {
            let mut file = headers()[which].to_vec();
            file.extend_from_slice(&data);
            // Errors (reserved EVT3 words) are fine; panics and runaway output are not.
            let s = decode_bytes(&file);
            if let Ok(s) = s {
                prop_assert!(s.events + s.dropped <= events_bound(data.len()));
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..4096)) {
            let _ = decode_bytes(&data);
            let mut pct = b"%".to_vec();
            pct.extend_from_slice(&data);
            let _ = decode_bytes(&pct);
        }

        #[test]
        fn mutated_fixtures_never_panic(
            which in 0usize..4,
            flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..16),
        ) {
            let names = ["evt3_vga.raw", "evt2_gen3.raw", "cd_vga.dat", "damaged_bad_geometry_evt3.raw"];
            let Some(p) = fixture(names[which]) else { return Ok(()) };
            let mut bytes = std::fs::read(p).unwrap();
            // Half the flips land in the header, where they change the parse the most.
            for (i, (at, v)) in flips.iter().enumerate() {
                let span = if i % 2 == 0 { 256.min(bytes.len()) } else { bytes.len() };
                let k = at.index(span);
                bytes[k] = *v;
            }
            if let Ok(s) = decode_bytes(&bytes) {
                prop_assert!(s.events + s.dropped <= events_bound(bytes.len()));
            }
        }
    }

    /// Every prefix of a fixture decodes without panic; past the header, the events of a
    /// prefix are a prefix of the file's events, and a cut inside a word warns.
    fn prefixes_of(name: &str, lens: impl Iterator<Item = usize>) {
        let Some(p) = fixture(name) else { return };
        let bytes = std::fs::read(p).unwrap();
        let mut full = PropheseeStream::new(&bytes[..], Path::new("m")).unwrap();
        let data_offset = full.data_offset() as usize;
        let wb = match full.description().encoding {
            Some("evt3") => 2,
            Some("evt2") => 4,
            _ => 8,
        };
        let whole = drain(&mut full).unwrap();
        for len in lens {
            let cut = &bytes[..len.min(bytes.len())];
            let Ok(mut s) = PropheseeStream::new(cut, Path::new("m")) else {
                continue;
            };
            let Ok(d) = drain(&mut s) else { continue };
            if cut.len() >= data_offset {
                assert!(whole.events.starts_with(&d.events), "{name} cut at {len}");
                assert!(
                    whole.triggers.starts_with(&d.triggers),
                    "{name} cut at {len}"
                );
                let partial = !(cut.len() - data_offset).is_multiple_of(wb);
                assert_eq!(
                    d.warnings
                        .iter()
                        .any(|w| matches!(w, Warning::Truncated { .. })),
                    partial,
                    "{name} cut at {len}"
                );
            }
        }
    }

    #[test]
    fn every_prefix_of_the_headers_and_first_words() {
        for name in ["evt3_vga.raw", "evt2_gen3.raw", "cd_vga.dat"] {
            prefixes_of(name, 0..1200);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn random_prefixes_of_fixtures(which in 0usize..3, at in any::<prop::sample::Index>()) {
            let names = ["evt3_vga.raw", "evt2_gen3.raw", "cd_vga.dat"];
            let Some(p) = fixture(names[which]) else { return Ok(()) };
            let len = std::fs::metadata(p).unwrap().len() as usize;
            prefixes_of(names[which], std::iter::once(at.index(len + 1)));
        }
    }
}
