//! The Blosc 1 decoder behind HDF5 filter 32001 (DSEC's chunks): header, block table, split
//! streams (BloscLZ, LZ4, zlib, zstd), byte and bit unshuffle.
//!
//! Input: a little-endian u32 size limit (the chunk size an HDF5 layout states, at most
//! 16 MiB here), then the Blosc buffer.
#![no_main]

use ereformer_core::events::formats::hdf5::blosc::decompress;

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    if input.len() < 4 {
        return;
    }
    let limit =
        (u32::from_le_bytes([input[0], input[1], input[2], input[3]]) as usize) % (16 << 20);
    let buf = &input[4..];
    if let Ok(out) = decompress(buf, limit) {
        assert!(
            out.len() <= limit,
            "decoded {} bytes over the limit {limit}",
            out.len()
        );
        // The header's nbytes is what comes out.
        let nbytes = u32::from_le_bytes([buf[4], buf[5], buf[6], buf[7]]) as usize;
        assert_eq!(out.len(), nbytes);
    }
});
