//! HDF5 in the DSEC and MVSEC layouts (pure-Rust HDF5 reader, Blosc/zlib/zstd/lz4 chunks,
//! DSEC's `ms_to_idx` seek, MVSEC float64 rows and depth maps), from memory: every event of
//! the stream, or every depth map.
#![no_main]

use ereformer_core::events::formats::hdf5::decode_bytes;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(summary) = decode_bytes(data) {
        let _ = summary;
    }
});
