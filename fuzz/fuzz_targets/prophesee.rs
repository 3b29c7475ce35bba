//! Prophesee RAW (EVT 2.0, 2.1, 3.0) and DAT: the `%` header, the layout it states, and the
//! word decoders, read from memory as a whole and through a reader that returns short pieces
//! (with `Interrupted` errors among them): both must give the same events, triggers, drops,
//! warnings and error.
//!
//! Input: 8 control bytes (piece sizes), then the file.
#![no_main]

use std::path::Path;

use ereformer_core::events::formats::prophesee::PropheseeStream;
use ereformer_fuzz::{assert_same_read, drain_stream, split_ctrl, PieceReader};

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let (ctrl, data) = split_ctrl(input);
    let name = Path::new("fuzz.raw");
    let whole = PropheseeStream::new(data, name).map(|mut s| drain_stream(&mut s, u64::MAX));
    let pieces = PropheseeStream::new(PieceReader::new(data, ctrl, true), name)
        .map(|mut s| drain_stream(&mut s, u64::MAX));
    assert_same_read(whole, pieces);
});
