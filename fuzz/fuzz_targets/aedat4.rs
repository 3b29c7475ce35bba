//! iniVation AEDAT 4.0: IOHeader, infoNode XML, packets (LZ4 and zstd, FlatBuffers event,
//! trigger and frame packets), and the FileDataTable, read three ways: seekable from memory
//! (the data table used), seekable through a reader that returns short pieces, and as a
//! non-seekable stream (no data table). The two seekable reads must agree.
//!
//! Input: 8 control bytes (piece sizes), then the file.
#![no_main]

use ereformer_core::events::formats::aedat4::Aedat4Stream;
use ereformer_core::events::formats::EventStream;
use ereformer_fuzz::{assert_same_read, drain_stream, split_ctrl, PieceReader};

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let (ctrl, data) = split_ctrl(input);
    let whole = Aedat4Stream::from_seekable(std::io::Cursor::new(data), "fuzz.aedat4", None)
        .map(|mut s| drain_stream(&mut s, u64::MAX));
    let pieces =
        Aedat4Stream::from_seekable(PieceReader::new(data, ctrl, true), "fuzz.aedat4", None)
            .map(|mut s| drain_stream(&mut s, u64::MAX));
    assert_same_read(whole, pieces);
    // As a stream (no seeking, so no data table), with and without the file length.
    let len = if ctrl & 8 != 0 {
        Some(data.len() as u64)
    } else {
        None
    };
    if let Ok(mut s) = Aedat4Stream::from_reader(
        PieceReader::new(data, ctrl.rotate_left(9), false),
        "fuzz.aedat4",
        len,
        None,
    ) {
        let _ = drain_stream(&mut s, u64::MAX);
        let _ = (s.streams().len(), s.event_packets(), s.skipped());
    }
});
