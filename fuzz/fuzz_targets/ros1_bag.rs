//! ROS 1 bag 2.0: bag header, index section, connections, chunks (none, bz2, lz4), and the
//! events of every event topic through the topic decoders.
//!
//! The bag is read from memory as a whole and again through a reader that returns short
//! pieces: both must agree. A bag that fails strictly is read again leniently (damaged chunks
//! skipped).
//!
//! Input: 8 control bytes (piece sizes), then the bag.
#![no_main]

use std::path::Path;

use ereformer_core::events::containers::ros1_bag::{decode_all, fuzz_bag, Ros1Bag};
use ereformer_core::events::containers::MessageContainer;
use ereformer_fuzz::{split_ctrl, PieceReader};

fn in_pieces(data: &[u8], ctrl: u64, lenient: bool) -> Result<u64, String> {
    let reader = PieceReader::new(data.to_vec(), ctrl, true);
    let mut bag =
        Ros1Bag::from_reader(reader, Path::new("fuzz.bag"), lenient).map_err(|e| e.to_string())?;
    bag.topics().map_err(|e| e.to_string())?;
    let n = decode_all(&mut bag).map_err(|e| e.to_string())?;
    let _ = (
        bag.take_warnings(),
        bag.skipped_chunks(),
        bag.peak_buffered_bytes(),
    );
    Ok(n)
}

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let (ctrl, data) = split_ctrl(input);
    for lenient in [false, true] {
        let whole = fuzz_bag(data, lenient).map_err(|e| e.to_string());
        let pieces = in_pieces(data, ctrl, lenient);
        assert_eq!(whole, pieces, "read in pieces, the bag reads differently");
        if whole.is_ok() {
            break;
        }
    }
});
