//! A lone rosbag2 sqlite3 `.db3`: tables, topics, message counts, the paged (timestamp, id)
//! walk and the events of every event topic. sqlite reads files: the input is written to a
//! scratch file in memory (`/dev/shm`) once per execution.
#![no_main]

use std::sync::OnceLock;

use ereformer_core::events::containers::ros1_bag::decode_all;
use ereformer_core::events::containers::rosbag2::Rosbag2;
use ereformer_core::events::containers::MessageContainer;
use ereformer_fuzz::Scratch;

static SCRATCH: OnceLock<Scratch> = OnceLock::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let scratch = SCRATCH.get_or_init(|| Scratch::new("rosbag2_db3"));
    let path = scratch.write("bag.db3", data);
    let Ok(mut bag) = Rosbag2::open(&path, false) else {
        return;
    };
    let topics = bag.topics();
    if topics.is_ok() {
        let _ = decode_all(&mut bag);
    }
    let _ = (bag.take_warnings(), bag.peak_buffered_bytes());
});
