//! A rosbag2 folder: `metadata.yaml` (storage, compression, file list, topics) and its data
//! files, sqlite3 `.db3` or MCAP (split recordings read as one stream, ids mapped across
//! files, per-message and per-file zstd), then the events of every event topic.
//!
//! Input: `metadata.yaml`, then the data files, separated by [`SEP`]. Data file `i` is written
//! as `i.db3`, `i.mcap` and `i.mcap.zstd`, so a metadata file listing any of those names finds
//! it. A folder that fails strictly is read again leniently.
#![no_main]

use std::sync::OnceLock;

use ereformer_core::events::containers::ros1_bag::decode_all;
use ereformer_core::events::containers::rosbag2::{fuzz_metadata, Rosbag2};
use ereformer_core::events::containers::MessageContainer;
use ereformer_fuzz::{error_text, split_on, verbose, Scratch};

/// What the seed script writes between the files of one input.
pub const SEP: &[u8] = b"\n--ereformer-fuzz-file--\n";

static SCRATCH: OnceLock<Scratch> = OnceLock::new();

fn read(folder: &std::path::Path, lenient: bool) -> bool {
    let mut bag = match Rosbag2::open(folder, lenient) {
        Ok(b) => b,
        Err(e) => {
            if verbose() {
                eprintln!("open: {}", error_text(&e));
            }
            return false;
        }
    };
    let res = bag.topics().and_then(|_| decode_all(&mut bag));
    if verbose() {
        eprintln!("lenient {lenient}: {:?}", res.as_ref().map_err(error_text));
    }
    let ok = res.is_ok();
    let _ = (
        bag.take_warnings(),
        bag.skipped_chunks(),
        bag.peak_buffered_bytes(),
    );
    ok
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let scratch = SCRATCH.get_or_init(|| Scratch::new("rosbag2_folder"));
    let parts = split_on(data, SEP);
    let _ = fuzz_metadata(parts[0]);
    // Files of the previous execution must not be found by this one's metadata.
    scratch.clear();
    scratch.write("metadata.yaml", parts[0]);
    for (i, part) in parts[1..].iter().take(8).enumerate() {
        for ext in ["db3", "mcap", "mcap.zstd"] {
            scratch.write(&format!("{i}.{ext}"), part);
        }
    }
    if !read(scratch.dir(), false) {
        read(scratch.dir(), true);
    }
});
