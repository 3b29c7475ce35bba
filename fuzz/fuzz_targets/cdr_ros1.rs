//! The CDR and ROS 1 field readers, driven by a field list taken from the input, and their
//! writers: what the readers accept, written back and read again, must give the same values.
//!
//! Input: one byte `n`, then `n % 64` field-kind bytes, then the message bytes (read both as
//! CDR, header included, and as ROS 1).
#![no_main]

use ereformer_core::events::cdr::{CdrReader, CdrWriter};
use ereformer_core::events::ros1::{Ros1Reader, Ros1Writer};

#[derive(Debug, Clone, PartialEq)]
enum V<'a> {
    U8(u8),
    Bool(bool),
    U16(u16),
    U32(u32),
    I32(i32),
    U64(u64),
    Str(&'a str),
    Bytes(&'a [u8]),
    Len(usize),
}

fn read_cdr<'a>(data: &'a [u8], ops: &[u8]) -> Vec<V<'a>> {
    let Ok(mut r) = CdrReader::new(data) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for &op in ops {
        let before = r.position();
        let v = match op % 9 {
            0 => r.u8("f").map(V::U8),
            1 => r.bool("f").map(V::Bool),
            2 => r.u16("f").map(V::U16),
            3 => r.u32("f").map(V::U32),
            4 => r.i32("f").map(V::I32),
            5 => r.u64("f").map(V::U64),
            6 => r.string("f").map(V::Str),
            7 => r.byte_sequence("f").map(V::Bytes),
            _ => r.sequence_len("f").map(V::Len),
        };
        assert!(r.position() >= before);
        assert_eq!(r.remaining(), (data.len() - 4).saturating_sub(r.position()));
        match v {
            Ok(v) => out.push(v),
            Err(e) => {
                let _ = e.to_string();
                break;
            }
        }
    }
    out
}

fn write_cdr(values: &[V<'_>]) -> Vec<u8> {
    let mut w = CdrWriter::default();
    for v in values {
        match v {
            V::U8(x) => w.u8(*x),
            V::Bool(x) => w.bool(*x),
            V::U16(x) => w.u16(*x),
            V::U32(x) => w.u32(*x),
            V::I32(x) => w.i32(*x),
            V::U64(x) => w.f64(f64::from_bits(*x)),
            V::Str(s) => w.string(s),
            V::Bytes(b) => w.byte_sequence(b),
            V::Len(n) => w.u32(*n as u32),
        }
    }
    w.finish()
}

fn read_ros1<'a>(data: &'a [u8], ops: &[u8]) -> Vec<V<'a>> {
    let mut r = Ros1Reader::new(data);
    let mut out = Vec::new();
    for &op in ops {
        let before = r.position();
        let v = match op % 7 {
            0 => r.u8("f").map(V::U8),
            1 => r.bool("f").map(V::Bool),
            2 => r.u32("f").map(V::U32),
            3 => r.u64("f").map(V::U64),
            4 => r.string("f").map(V::Str),
            5 => r.byte_array("f").map(V::Bytes),
            _ => r.bytes((op >> 3) as usize, "f").map(V::Bytes),
        };
        assert!(r.position() >= before && r.position() <= data.len());
        match v {
            Ok(v) => out.push(v),
            Err(e) => {
                let _ = e.to_string();
                break;
            }
        }
    }
    out
}

fn write_ros1(values: &[V<'_>], ops: &[u8]) -> Vec<u8> {
    let mut w = Ros1Writer::with_capacity(64);
    for (v, op) in values.iter().zip(ops) {
        match v {
            V::U8(x) => w.u8(*x),
            V::Bool(x) => w.bool(*x),
            V::U32(x) => w.u32(*x),
            V::U64(x) => w.f64(f64::from_bits(*x)),
            V::Str(s) => w.string(s),
            // Raw bytes (`bytes(n)`) have no length prefix; arrays do.
            V::Bytes(b) if op % 7 == 6 => b.iter().for_each(|&x| w.u8(x)),
            V::Bytes(b) => w.byte_array(b),
            other => unreachable!("the ROS 1 reader gave {other:?}"),
        }
    }
    w.finish()
}

libfuzzer_sys::fuzz_target!(|input: &[u8]| {
    let Some((&n, rest)) = input.split_first() else {
        return;
    };
    let n = ((n % 64) as usize).min(rest.len());
    let (ops, data) = rest.split_at(n);

    let cdr = read_cdr(data, ops);
    let again = write_cdr(&cdr);
    assert_eq!(read_cdr(&again, &ops[..cdr.len()]), cdr, "CDR round trip");

    let ros1 = read_ros1(data, ops);
    let again = write_ros1(&ros1, ops);
    assert_eq!(
        read_ros1(&again, &ops[..ros1.len()]),
        ros1,
        "ROS 1 round trip"
    );
});
