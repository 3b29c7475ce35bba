//! The hardened MCAP reader fed in arbitrary splits.
//!
//! The same bytes go through [`McapReader`] three ways: from a plain slice, from a reader that
//! returns pieces of input-chosen sizes (with `Interrupted` errors among them), and through the
//! sans-io [`McapDecoder`] fed those pieces whether or not it asked for more. How the bytes
//! arrive must not change what comes out: the items, the error (message and offset) and the
//! warnings must be equal. Then the whole event pipeline reads the same bytes as a stream
//! (topic selection, message fields, payload codecs).
//!
//! Input: 8 control bytes (piece sizes; bit 3: probe the file end as a seekable file does,
//! else read as a stream; bit 4: lenient), then the MCAP bytes.
#![no_main]

use std::io::Cursor;
use std::path::Path;

use ereformer_core::events::mcap_reader::FileEnd;
use ereformer_core::events::{
    EventReader, McapDecoder, McapEvent, McapOptions, McapReader, ReaderOptions, Warning,
};
use ereformer_fuzz::{split_ctrl, PieceReader, Pieces};

type Outcome = (
    Vec<ereformer_core::events::mcap_reader::McapItem>,
    Option<String>,
    Vec<Warning>,
);

fn drain<R: std::io::Read>(mut r: McapReader<R>) -> Outcome {
    let mut items = Vec::new();
    let err = loop {
        match r.next_item() {
            Ok(Some(i)) => items.push(i),
            Ok(None) => break None,
            Err(e) => break Some(format!("{} @ {:?}", e, e.offset())),
        }
    };
    // After the end (or an error) the reader stays done.
    assert!(
        matches!(r.next_item(), Ok(None)),
        "reader not done after the end"
    );
    (items, err, r.take_warnings())
}

fn drain_decoder(data: &[u8], end: FileEnd, opts: McapOptions, ctrl: u64) -> Outcome {
    let name = Path::new("fuzz.mcap");
    let mut dec = McapDecoder::new(name, end, opts);
    let mut pieces = Pieces::new(ctrl.rotate_left(17));
    let mut rest = data;
    let mut items = Vec::new();
    let mut finished = false;
    let err = loop {
        // Feed ahead of demand now and then: the decoder must cope with more than it asked.
        if !rest.is_empty() && pieces.coin() && pieces.coin() {
            let n = pieces.next_len(rest.len());
            dec.feed(&rest[..n]);
            rest = &rest[n..];
        }
        match dec.next_event() {
            Ok(McapEvent::Item(i)) => items.push(i),
            Ok(McapEvent::End) => break None,
            Ok(McapEvent::NeedData(n)) => {
                assert!(n > 0, "NeedData(0)");
                if rest.is_empty() {
                    assert!(!finished, "NeedData after finish_input");
                    dec.finish_input();
                    finished = true;
                } else {
                    let n = pieces.next_len(rest.len());
                    dec.feed(&rest[..n]);
                    rest = &rest[n..];
                }
            }
            Err(e) => break Some(format!("{} @ {:?}", e, e.offset())),
        }
    };
    (items, err, dec.take_warnings())
}

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let (ctrl, data) = split_ctrl(input);
    let name = Path::new("fuzz.mcap");
    let end = if ctrl & 8 != 0 {
        FileEnd::probe(&mut Cursor::new(data)).expect("probing memory cannot fail")
    } else {
        FileEnd::default()
    };
    let lenient = ctrl & 16 != 0;
    let opts = McapOptions {
        lenient,
        ..Default::default()
    };

    let whole = drain(McapReader::with_end(data, name, end, opts.clone()));
    let pieces = drain(McapReader::with_end(
        PieceReader::new(data, ctrl, true),
        name,
        end,
        opts.clone(),
    ));
    assert_eq!(
        whole, pieces,
        "read in pieces, the reader gave something else"
    );
    let fed = drain_decoder(data, end, opts, ctrl);
    assert_eq!(whole, fed, "fed in pieces, the decoder gave something else");

    // The whole pipeline over the same bytes as a stream.
    let ropts = ReaderOptions {
        lenient,
        ..Default::default()
    };
    if let Ok(mut reader) =
        EventReader::from_stream(PieceReader::new(data, ctrl, false), name, ropts)
    {
        let _ = reader.sensor_size();
        let _ = reader.frame_id();
        for batch in reader.by_ref() {
            if batch.is_err() {
                break;
            }
        }
        let _ = reader.warnings();
        let _ = reader.stats();
    }
});
