//! `Recording::open`, the one entry point for a file: format detection from the content (and
//! the name for what matches nothing), the reader of that format behind the common event
//! stream (topic selection for message containers; sensor size stated, given or derived for
//! direct formats), DSEC's time-index seek, and every batch to the end. `Recording::open`
//! takes a path: the input is written to a scratch file in memory (`/dev/shm`).
//!
//! Input: one option byte (bits 0-2: file name extension; bit 3: lenient; bit 4: a sensor
//! size given; bit 5: seek from the first event; bits 6-7: the seek offset), then the file.
#![no_main]

use std::sync::OnceLock;

use ereformer_core::events::{ReaderOptions, Recording};
use ereformer_fuzz::{error_text, verbose, Scratch};

static SCRATCH: OnceLock<Scratch> = OnceLock::new();

const EXTENSIONS: [&str; 8] = ["mcap", "bag", "db3", "raw", "dat", "aedat4", "h5", "bin"];

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let Some((&opt, data)) = input.split_first() else {
        return;
    };
    let scratch = SCRATCH.get_or_init(|| Scratch::new("recording"));
    let name = format!("recording.{}", EXTENSIONS[(opt & 7) as usize]);
    // One file name per execution: a file of another extension left behind is harmless.
    let path = scratch.write(&name, data);
    let opts = ReaderOptions {
        topic: None,
        lenient: opt & 8 != 0,
        sensor_size: (opt & 16 != 0).then_some((64, 48)),
    };
    let mut rec = match Recording::open(&path, opts) {
        Ok(r) => r,
        Err(e) => {
            if verbose() {
                eprintln!("open: {}", error_text(&e));
            }
            return;
        }
    };
    let _ = (
        rec.format(),
        rec.topic_name(),
        rec.topic(),
        rec.description(),
    );
    let _ = rec.sensor_size();
    let _ = rec.frame_id();
    if opt & 32 != 0 {
        let offset = [0i64, 1_000, 50_000, i64::MAX][(opt >> 6) as usize];
        if rec.seek_from_first(offset).is_err() {
            return;
        }
    }
    let (mut batches, mut events) = (0u64, 0u64);
    for b in rec.by_ref() {
        let b = match b {
            Ok(b) => b,
            Err(e) => {
                if verbose() {
                    eprintln!("batch {batches}: {}", error_text(&e));
                }
                break;
            }
        };
        batches += 1;
        events += b.events.len() as u64;
        // Every event lies inside the size its batch carries (the message's, or the stated,
        // given or derived sensor size of a direct format).
        for e in &b.events {
            assert!(
                u32::from(e.x) < b.width && u32::from(e.y) < b.height,
                "{e:?} outside {}x{}",
                b.width,
                b.height
            );
        }
    }
    let warnings = rec.warnings();
    if verbose() {
        eprintln!(
            "{} {:?}: {batches} batches, {events} events, {} warnings",
            rec.format().name(),
            rec.encoding_name(),
            warnings.len()
        );
    }
    let _ = (rec.stats(), rec.sensor_time());
});
