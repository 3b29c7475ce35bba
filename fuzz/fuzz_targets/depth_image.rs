//! `sensor_msgs/Image` depth messages: the CDR and ROS 1 decoders, depth extraction, and the
//! encoders (a decoded message, encoded again, must decode to the same message).
#![no_main]

use ereformer_core::depth::image_msg::{decode_cdr, decode_ros1, encode_cdr, encode_ros1};

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(msg) = decode_cdr(data) {
        if let Ok(d) = msg.depth_metres() {
            assert_eq!(d.dim(), (msg.height as usize, msg.width as usize));
        }
        // The writer saturates stamps whose seconds do not fit CDR's int32.
        if msg.stamp_ns / 1_000_000_000 <= i32::MAX as u64 {
            let again = encode_cdr(&msg);
            assert_eq!(decode_cdr(&again).expect("re-encoded CDR image"), msg);
        }
    }
    if let Ok(msg) = decode_ros1(data) {
        if let Ok(d) = msg.depth_metres() {
            assert_eq!(d.dim(), (msg.height as usize, msg.width as usize));
        }
        if msg.stamp_ns / 1_000_000_000 <= u32::MAX as u64 {
            let again = encode_ros1(&msg, 7);
            assert_eq!(decode_ros1(&again).expect("re-encoded ROS 1 image"), msg);
        }
    }
});
