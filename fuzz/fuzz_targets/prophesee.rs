//! Prophesee RAW (EVT 2.0, 2.1, 3.0) and DAT: the `%` header, the layout it states, and the
//! word decoders, read from memory as a whole and through a reader that returns short pieces
//! (with `Interrupted` errors among them): both must give the same events, triggers, drops,
//! warnings and error.
//!
//! Input: 8 control bytes (piece sizes), then the file.
#![no_main]

use std::path::Path;

use ereformer_core::events::formats::prophesee::PropheseeStream;
use ereformer_fuzz::{drain_stream, error_text, split_ctrl, PieceReader};

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let (ctrl, data) = split_ctrl(input);
    let name = Path::new("fuzz.raw");
    let whole = PropheseeStream::new(data, name).map(|mut s| drain_stream(&mut s, u64::MAX));
    let pieces = PropheseeStream::new(PieceReader::new(data, ctrl, true), name)
        .map(|mut s| drain_stream(&mut s, u64::MAX));
    match (whole, pieces) {
        (Ok(a), Ok(b)) => assert_eq!(a, b, "read in pieces, the file decodes differently"),
        (Err(a), Err(b)) => assert_eq!(error_text(&a), error_text(&b)),
        (a, b) => panic!(
            "whole: {:?}\npieces: {:?}",
            a.map(|d| d.batches),
            b.map(|d| d.batches)
        ),
    }
});
