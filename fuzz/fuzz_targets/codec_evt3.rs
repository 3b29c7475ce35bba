//! The `evt3` payload codec, whole messages against the same messages fed in pieces.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    ereformer_fuzz::fuzz_codec(ereformer_core::events::PayloadEncoding::Evt3, data);
});
