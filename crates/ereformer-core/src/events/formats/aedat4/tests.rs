//! Tests over the real DAVIS346 fixture, files rebuilt from its packets (zstd, uncompressed,
//! with frames, triggers and a second event stream inserted), every truncation point, and
//! arbitrary or mutated bytes.

use super::*;
use proptest::prelude::*;
use sha2::{Digest, Sha256};
use std::io::Write;

fn fixture(name: &str) -> Option<PathBuf> {
    let candidates = [
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/fixtures/formats")
            .join(name),
        PathBuf::from(std::env::var_os("EREFORMER_SHARED").unwrap_or_default())
            .join("fixtures/formats")
            .join(name),
    ];
    candidates.into_iter().find(|p| p.exists())
}

/// Everything a stream yields until its end or its first error.
#[derive(Debug, Default)]
struct Decoded {
    batches: Vec<(u64, u64, usize)>,
    events: Vec<Event>,
    triggers: Vec<Trigger>,
    dropped: u64,
    warnings: Vec<Warning>,
    error: Option<EventsError>,
}

fn drain<R: Read + Send>(s: &mut Aedat4Stream<R>) -> Decoded {
    let mut d = Decoded::default();
    loop {
        match s.next_batch() {
            Ok(Some(b)) => {
                assert!(b.events.len() <= MAX_BATCH_EVENTS);
                d.batches.push((b.message_index, b.offset, b.events.len()));
                d.events.extend(b.events);
                d.triggers.extend(b.triggers);
                d.dropped += b.dropped;
            }
            Ok(None) => break,
            Err(e) => {
                d.error = Some(e);
                break;
            }
        }
    }
    d.warnings = s.take_warnings();
    d
}

fn decode_mem(data: &[u8], stream: Option<&str>) -> Result<Decoded, EventsError> {
    let mut s = Aedat4Stream::from_seekable(std::io::Cursor::new(data), "mem.aedat4", stream)?;
    Ok(drain(&mut s))
}

fn sha256(events: &[Event]) -> String {
    let mut h = Sha256::new();
    for e in events {
        h.update(e.t.to_le_bytes());
        h.update(e.x.to_le_bytes());
        h.update(e.y.to_le_bytes());
        h.update([e.p]);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The EXPECTED.json statistics of one event stream.
struct Stats {
    events: usize,
    on: usize,
    first_t: i64,
    last_t: i64,
    sum_x: u64,
    sum_y: u64,
    sum_t: &'static str,
    sum_dt: i64,
    sha: &'static str,
}

fn check_stats(ev: &[Event], s: &Stats) {
    assert_eq!(ev.len(), s.events);
    assert_eq!(ev.iter().filter(|e| e.p == 1).count(), s.on);
    assert_eq!(ev.first().map(|e| e.t), Some(s.first_t));
    assert_eq!(ev.last().map(|e| e.t), Some(s.last_t));
    assert_eq!(ev.iter().map(|e| u64::from(e.x)).sum::<u64>(), s.sum_x);
    assert_eq!(ev.iter().map(|e| u64::from(e.y)).sum::<u64>(), s.sum_y);
    let sum_t: i128 = ev.iter().map(|e| i128::from(e.t)).sum();
    assert_eq!(sum_t.to_string(), s.sum_t);
    assert_eq!(ev.iter().map(|e| e.t - s.first_t).sum::<i64>(), s.sum_dt);
    assert_eq!(sha256(ev), s.sha);
}

const DAVIS346: Stats = Stats {
    events: 56_365,
    on: 21_393,
    first_t: 1_744_227_144_732_712,
    last_t: 1_744_227_144_832_709,
    sum_x: 11_936_227,
    sum_y: 9_258_732,
    sum_t: "98313363015534849861",
    sum_dt: 2_675_537_981,
    sha: "4eb4cbbcd6e1f45f5c1a4c11ba3fd34da0554dc160a236cd26d6b988546d3736",
};

// ---------------------------------------------------------------------------------------------
// A small AEDAT 4.0 writer for the rebuilt files: hand-laid FlatBuffers, every offset forward.

fn put_u16(b: &mut Vec<u8>, v: u16) {
    b.extend(v.to_le_bytes());
}
fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend(v.to_le_bytes());
}
fn pad_to(b: &mut Vec<u8>, align: usize) {
    while b.len() % align != 0 {
        b.push(0);
    }
}
fn size_prefixed(inner: Vec<u8>) -> Vec<u8> {
    let mut b = (inner.len() as u32).to_le_bytes().to_vec();
    b.extend(inner);
    b
}

fn fb_ioheader(compression: i32, data_table_position: i64, xml: &str) -> Vec<u8> {
    let mut b = Vec::new();
    put_u32(&mut b, 24);
    b.extend(b"IOHE");
    for v in [10u16, 20, 4, 8, 16] {
        put_u16(&mut b, v);
    }
    pad_to(&mut b, 8);
    b.extend(16i32.to_le_bytes());
    b.extend(compression.to_le_bytes());
    b.extend(data_table_position.to_le_bytes());
    put_u32(&mut b, 4);
    put_u32(&mut b, xml.len() as u32);
    b.extend(xml.as_bytes());
    b.push(0);
    pad_to(&mut b, 4);
    b
}

/// A root table with one vector field at vtable slot 0, the vector's count at `count_at`.
fn fb_root_with_vector(ident: &[u8; 4], count_at: usize) -> Vec<u8> {
    let mut b = Vec::new();
    put_u32(&mut b, 16);
    b.extend(ident);
    for v in [6u16, 8, 4, 0] {
        put_u16(&mut b, v);
    }
    b.extend(8i32.to_le_bytes());
    put_u32(&mut b, (count_at - 20) as u32);
    b.resize(count_at, 0);
    b
}

fn fb_events(events: &[(i64, i16, i16, bool)]) -> Vec<u8> {
    let mut b = fb_root_with_vector(b"EVTS", 28);
    put_u32(&mut b, events.len() as u32);
    for &(t, x, y, on) in events {
        b.extend(t.to_le_bytes());
        b.extend(x.to_le_bytes());
        b.extend(y.to_le_bytes());
        b.extend([u8::from(on), 0, 0, 0]);
    }
    size_prefixed(b)
}

/// Triggers as dv-processing writes them: tables, the type left out when it is 0.
fn fb_triggers(triggers: &[(i64, i8)]) -> Vec<u8> {
    let mut b = fb_root_with_vector(b"TRIG", 24);
    put_u32(&mut b, triggers.len() as u32);
    let slots = b.len();
    b.resize(slots + 4 * triggers.len(), 0);
    let vt_full = b.len();
    for v in [8u16, 16, 8, 7] {
        put_u16(&mut b, v);
    }
    let vt_short = b.len();
    for v in [6u16, 16, 8] {
        put_u16(&mut b, v);
    }
    for (i, &(t, kind)) in triggers.iter().enumerate() {
        pad_to(&mut b, 8);
        let pos = b.len();
        let vt = if kind == 0 { vt_short } else { vt_full };
        b.extend(((pos - vt) as i32).to_le_bytes());
        b.extend([0, 0, 0, kind as u8]);
        b.extend(t.to_le_bytes());
        let slot = slots + 4 * i;
        b[slot..slot + 4].copy_from_slice(&((pos - slot) as u32).to_le_bytes());
    }
    size_prefixed(b)
}

/// A frame packet: skipped unread, so only its identifier matters.
fn fb_frame(pixels: usize) -> Vec<u8> {
    let mut b = fb_root_with_vector(b"FRME", 24);
    put_u32(&mut b, pixels as u32);
    b.extend((0..pixels).map(|i| i as u8));
    size_prefixed(b)
}

/// `(ByteOffset, stream id, size)` per packet.
fn fb_data_table(entries: &[(i64, i32, i32)]) -> Vec<u8> {
    let mut b = fb_root_with_vector(b"FTAB", 24);
    put_u32(&mut b, entries.len() as u32);
    let slots = b.len();
    b.resize(slots + 4 * entries.len(), 0);
    let vt = b.len();
    for v in [14u16, 48, 8, 16, 24, 32, 40] {
        put_u16(&mut b, v);
    }
    for (i, &(off, id, size)) in entries.iter().enumerate() {
        pad_to(&mut b, 8);
        let pos = b.len();
        b.extend(((pos - vt) as i32).to_le_bytes());
        b.extend([0; 4]);
        b.extend(off.to_le_bytes());
        b.extend(id.to_le_bytes());
        b.extend(size.to_le_bytes());
        b.extend([1u8; 24]);
        let slot = slots + 4 * i;
        b[slot..slot + 4].copy_from_slice(&((pos - slot) as u32).to_le_bytes());
    }
    size_prefixed(b)
}

fn compress(compression: i32, data: &[u8]) -> Vec<u8> {
    match compression {
        0 => data.to_vec(),
        1 | 2 => {
            let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
            e.write_all(data).unwrap();
            let (out, res) = e.finish();
            res.unwrap();
            out
        }
        _ => zstd::encode_all(data, 3).unwrap(),
    }
}

/// A whole file: header, the packets (uncompressed FlatBuffers, compressed here), and the data
/// table where `with_table`.
fn build_file(
    compression: i32,
    xml: &str,
    packets: &[(i32, Vec<u8>)],
    with_table: bool,
) -> Vec<u8> {
    let header_len = fb_ioheader(compression, -1, xml).len();
    let data_start = 18 + header_len;
    let mut body = Vec::new();
    let mut entries = Vec::new();
    for (id, fb) in packets {
        let c = compress(compression, fb);
        let at = data_start + body.len();
        entries.push(((at + 8) as i64, *id, c.len() as i32));
        body.extend(id.to_le_bytes());
        body.extend((c.len() as i32).to_le_bytes());
        body.extend(c);
    }
    let table_pos = if with_table {
        (data_start + body.len()) as i64
    } else {
        -1
    };
    let mut f = MAGIC.to_vec();
    f.extend((header_len as i32).to_le_bytes());
    f.extend(fb_ioheader(compression, table_pos, xml));
    f.extend(body);
    if with_table {
        f.extend(compress(compression, &fb_data_table(&entries)));
    }
    f
}

/// The fixture's XML and its packets, decompressed.
fn fixture_parts(bytes: &[u8]) -> (String, Vec<(i32, Vec<u8>)>) {
    let header = read_header(&mut &bytes[..], Path::new("f"), Some(bytes.len() as u64)).unwrap();
    let end = header.data_table_position.unwrap() as usize;
    let mut pos = header.data_start as usize;
    let mut packets = Vec::new();
    while pos < end {
        let id = i32::from_le_bytes(bytes[pos..pos + 4].try_into().unwrap());
        let size = i32::from_le_bytes(bytes[pos + 4..pos + 8].try_into().unwrap()) as usize;
        let mut out = Vec::new();
        lz4::Decoder::new(&bytes[pos + 8..pos + 8 + size])
            .unwrap()
            .read_to_end(&mut out)
            .unwrap();
        packets.push((id, out));
        pos += 8 + size;
    }
    (header.info_node, packets)
}

/// The fixture's XML with more streams declared after stream 0.
fn xml_with(xml: &str, extra: &[(i32, &str, &str, &str)]) -> String {
    let mut nodes = String::new();
    for &(id, name, ty, info) in extra {
        nodes.push_str(&format!(
            "<node name=\"{id}\" path=\"/outInfo/{id}/\"><attr key=\"originalOutputName\" \
             type=\"string\">{name}</attr><attr key=\"typeIdentifier\" type=\"string\">{ty}\
             </attr><node name=\"info\" path=\"/outInfo/{id}/info/\">{info}</node></node>"
        ));
    }
    let at = xml.rfind("</node>").unwrap();
    format!("{}{}{}", &xml[..at], nodes, &xml[at..])
}

const SOURCE: &str = "<attr key=\"source\" type=\"string\">DAVIS346_event_camera_py</attr>";

/// A small file from the fixture's first events: 3 LZ4 event packets of 30 events, a trigger
/// packet and a data table.
fn small_file(bytes: &[u8]) -> (Vec<u8>, Vec<Event>) {
    let reference = decode_mem(bytes, None).unwrap().events;
    let (xml, _) = fixture_parts(bytes);
    let xml = xml_with(&xml, &[(3, "triggers", "TRIG", SOURCE)]);
    let mut packets = Vec::new();
    for chunk in reference[..90].chunks(30) {
        let ev: Vec<_> = chunk
            .iter()
            .map(|e| (e.t, e.x as i16, e.y as i16, e.p == 1))
            .collect();
        packets.push((0, fb_events(&ev)));
    }
    packets.insert(
        2,
        (
            3,
            fb_triggers(&[(reference[40].t, 1), (reference[41].t, 2)]),
        ),
    );
    (
        build_file(1, &xml, &packets, true),
        reference[..90].to_vec(),
    )
}

// ---------------------------------------------------------------------------------------------

#[test]
fn sniffs_the_magic() {
    assert!(sniff(b"#!AER-DAT4.0\r\n\x10\0\0\0"));
    assert!(!sniff(b"#!AER-DAT3.1\r\n"));
    assert!(!sniff(b"#!AER-DAT4.0"));
    assert!(!sniff(b"\x89MCAP0\r\n"));
}

#[test]
fn davis346_fixture() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let mut s = Aedat4Stream::open(&path, None).unwrap();
    assert!(s.has_data_table());
    assert_eq!(s.header().compression, Compression::Lz4);
    assert_eq!(s.header().data_table_position, Some(470_016));
    assert_eq!(
        s.description(),
        &StreamDescription {
            format: "aedat4",
            encoding: None,
            width: Some(346),
            height: Some(260),
            stream: Some("events".into()),
        }
    );
    assert_eq!(s.streams().len(), 1);
    assert_eq!(s.selected_stream().id, 0);
    assert_eq!(
        s.selected_stream().source.as_deref(),
        Some("DAVIS346_event_camera_py")
    );
    let d = drain(&mut s);
    assert!(d.error.is_none(), "{:?}", d.error);
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
    assert_eq!(s.event_packets(), 10);
    assert_eq!(d.batches.len(), 10);
    assert_eq!(d.batches[0], (0, 838, 6571));
    assert_eq!(d.batches[2].1, 107_451);
    assert!(d.batches.iter().all(|b| b.2 > 0));
    assert_eq!(d.dropped, 0);
    assert!(d.triggers.is_empty());
    assert!(s.skipped().is_empty());
    check_stats(&d.events, &DAVIS346);
    assert_eq!(d.events.iter().map(|e| e.x).max(), Some(345));
    assert_eq!(d.events.iter().map(|e| e.y).max(), Some(259));
    assert!(s.next_batch().unwrap().is_none());

    let streams = read_streams(&path).unwrap();
    assert_eq!(streams, s.streams());
    assert_eq!(
        (streams[0].width, streams[0].height),
        (Some(346), Some(260))
    );
    assert_eq!(streams[0].type_identifier, "EVTS");

    // The same through a plain reader (no data table), by name and by id.
    for name in ["events", "0"] {
        let f = File::open(&path).unwrap();
        let mut s = Aedat4Stream::from_reader(f, &path, None, Some(name)).unwrap();
        assert!(!s.has_data_table());
        let d = drain(&mut s);
        assert!(d.error.is_none() && d.warnings.is_empty());
        assert_eq!(sha256(&d.events), DAVIS346.sha);
    }
    let bytes = std::fs::read(&path).unwrap();
    let totals = decode_bytes(&bytes).unwrap();
    assert_eq!(
        (totals.events, totals.batches, totals.warnings),
        (56_365, 10, 0)
    );
}

#[test]
fn damaged_packet_size_stops_at_the_packet_header() {
    let Some(path) = fixture("damaged_packet_size.aedat4") else {
        return;
    };
    let before = Stats {
        events: 12_876,
        on: 4_848,
        first_t: 1_744_227_144_732_712,
        last_t: 1_744_227_144_752_707,
        sum_x: 2_680_830,
        sum_y: 2_118_572,
        sum_t: "22458668715706484319",
        sum_dt: 128_084_607,
        sha: "14457bf0e9eaa2af19aff48dba9adaf9a3ebd02a55445250bef89c464a203f8d",
    };
    let mut s = Aedat4Stream::open(&path, None).unwrap();
    let d = drain(&mut s);
    let e = d.error.expect("an error");
    assert_eq!(e.kind(), "packet_size_out_of_bounds");
    assert_eq!(e.offset(), Some(107_451));
    assert!(e.to_string().contains("2147483647"), "{e}");
    assert!(e.to_string().contains("50302"), "{e}");
    assert_eq!(s.event_packets(), 2);
    check_stats(&d.events, &before);
    assert!(
        s.next_batch().unwrap().is_none(),
        "finished after the error"
    );

    // Without the table the header's dataTablePosition still bounds the packets.
    let f = File::open(&path).unwrap();
    let len = f.metadata().unwrap().len();
    for file_len in [Some(len), None] {
        let f = File::open(&path).unwrap();
        let mut s = Aedat4Stream::from_reader(f, &path, file_len, None).unwrap();
        let d = drain(&mut s);
        let e = d.error.expect("an error");
        assert_eq!(
            (e.kind(), e.offset()),
            ("packet_size_out_of_bounds", Some(107_451))
        );
        assert_eq!(d.events.len(), 12_876);
    }
}

#[test]
fn zstd_and_uncompressed_rebuilds_give_the_same_events() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (xml, packets) = fixture_parts(&bytes);
    assert_eq!(packets.len(), 10);
    for compression in [0, 2, 3, 4] {
        for with_table in [true, false] {
            let file = build_file(compression, &xml, &packets, with_table);
            let mut s =
                Aedat4Stream::from_seekable(std::io::Cursor::new(&file[..]), "z", None).unwrap();
            assert_eq!(s.has_data_table(), with_table);
            let d = drain(&mut s);
            assert!(d.error.is_none(), "{compression}: {:?}", d.error);
            assert!(d.warnings.is_empty(), "{compression}: {:?}", d.warnings);
            check_stats(&d.events, &DAVIS346);
        }
    }
}

#[test]
fn frames_imu_and_other_streams_are_skipped_and_counted() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (xml, mut packets) = fixture_parts(&bytes);
    let size =
        "<attr key=\"sizeX\" type=\"int\">346</attr><attr key=\"sizeY\" type=\"int\">260</attr>";
    let xml = xml_with(
        &xml,
        &[
            (1, "frames", "FRME", size),
            (2, "imu", "IMUS", SOURCE),
            (7, "right", "EVTS", size),
        ],
    );
    packets.insert(1, (1, fb_frame(346 * 260)));
    packets.insert(4, (1, fb_frame(10)));
    packets.insert(5, (2, b"\x08\0\0\0\x04\0\0\0IMUS".to_vec()));
    packets.insert(6, (7, fb_events(&[(5, 1, 1, true)])));
    let file = build_file(1, &xml, &packets, true);
    let mut s = Aedat4Stream::from_seekable(std::io::Cursor::new(&file[..]), "f", None).unwrap();
    let d = drain(&mut s);
    assert!(
        d.error.is_none() && d.warnings.is_empty(),
        "{:?} {:?}",
        d.error,
        d.warnings
    );
    check_stats(&d.events, &DAVIS346);
    assert_eq!(
        s.skipped(),
        vec![
            ("FRME packets".to_string(), 2),
            ("IMUS packets".to_string(), 1),
            ("EVTS packets".to_string(), 1),
        ]
    );

    // The other event stream, by name and by id.
    for name in ["right", "7"] {
        let d = decode_mem(&file, Some(name)).unwrap();
        assert_eq!(
            d.events,
            vec![Event {
                t: 5,
                x: 1,
                y: 1,
                p: 1
            }]
        );
    }
    let e = decode_mem(&file, Some("frames")).unwrap_err();
    assert_eq!(e.kind(), "not_an_event_stream");
    let e = decode_mem(&file, Some("left")).unwrap_err();
    assert_eq!(e.kind(), "stream_not_found");
    assert!(e.to_string().contains("7 \"right\" EVTS 346x260"), "{e}");
    assert!(e.to_string().contains("1 \"frames\" FRME 346x260"), "{e}");
}

#[test]
fn triggers_map_to_edges_and_resets_are_counted() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (xml, mut packets) = fixture_parts(&bytes);
    let other = "<attr key=\"source\" type=\"string\">another camera</attr>";
    let xml = xml_with(
        &xml,
        &[(3, "triggers", "TRIG", SOURCE), (4, "t2", "TRIG", other)],
    );
    let kinds: Vec<(i64, i8)> = (0..12).map(|k| (100 + i64::from(k), k as i8)).collect();
    packets.insert(3, (3, fb_triggers(&kinds)));
    packets.insert(4, (4, fb_triggers(&[(1, 1)])));
    let file = build_file(3, &xml, &packets, true);
    let d = decode_mem(&file, None).unwrap();
    assert!(d.error.is_none() && d.warnings.is_empty());
    check_stats(&d.events, &DAVIS346);
    let got: Vec<(i64, u16, bool)> = d.triggers.iter().map(|t| (t.t, t.id, t.rising)).collect();
    assert_eq!(
        got,
        vec![
            (101, 0, true),
            (102, 0, false),
            (103, 0, true),
            (104, 1, true),
            (105, 1, false),
            (106, 2, true),
            (107, 2, false),
            (108, 3, true),
            (109, 3, false),
        ]
    );
    // The trigger packet is its own batch, after the third event packet.
    let t_batch = d.batches.iter().position(|b| b.2 == 0).unwrap();
    assert_eq!(t_batch, 3);
    let mut s = Aedat4Stream::from_seekable(std::io::Cursor::new(&file[..]), "t", None).unwrap();
    drain(&mut s);
    assert_eq!(
        s.skipped(),
        vec![
            ("TRIG timestamp resets".to_string(), 1),
            ("TRIG unknown trigger types".to_string(), 2),
            ("TRIG packets".to_string(), 1),
        ]
    );
}

#[test]
fn large_trigger_packets_are_split() {
    let xml =
        "<dv><node name=\"outInfo\"><node name=\"0\"><attr key=\"typeIdentifier\">EVTS</attr>\
               </node><node name=\"1\"><attr key=\"typeIdentifier\">TRIG</attr></node></node></dv>";
    let n = MAX_BATCH_EVENTS + 3;
    let triggers: Vec<(i64, i8)> = (0..n).map(|i| (i as i64, 1 + (i % 2) as i8)).collect();
    let file = build_file(
        3,
        xml,
        &[
            (1, fb_triggers(&triggers)),
            (0, fb_events(&[(7, 1, 2, false)])),
        ],
        true,
    );
    let d = decode_mem(&file, None).unwrap();
    assert!(d.error.is_none() && d.warnings.is_empty());
    let sizes: Vec<(u64, usize)> = d.batches.iter().map(|b| (b.0, b.2)).collect();
    assert_eq!(sizes, vec![(0, 0), (1, 0), (2, 1)]);
    assert_eq!(d.triggers.len(), n);
    assert!(d
        .triggers
        .iter()
        .enumerate()
        .all(|(i, t)| t.t == i as i64 && t.rising == (i % 2 == 0)));
    assert_eq!(
        d.events,
        vec![Event {
            t: 7,
            x: 1,
            y: 2,
            p: 0
        }]
    );
}

#[test]
fn out_of_sensor_events_are_dropped_and_large_packets_split() {
    let xml =
        "<dv><node name=\"outInfo\"><node name=\"0\"><attr key=\"typeIdentifier\">EVTS</attr>\
               <node name=\"info\"><attr key=\"sizeX\">10</attr><attr key=\"sizeY\">5</attr>\
               </node></node></node></dv>";
    let n = 2 * MAX_BATCH_EVENTS + 5;
    let mut ev: Vec<(i64, i16, i16, bool)> = (0..n)
        .map(|i| (i as i64, (i % 10) as i16, (i % 5) as i16, i % 2 == 0))
        .collect();
    ev[3].1 = 10;
    ev[4].2 = 5;
    ev[5].1 = -1;
    ev[6].2 = i16::MIN;
    let file = build_file(1, xml, &[(0, fb_events(&ev))], true);
    let mut s = Aedat4Stream::from_seekable(std::io::Cursor::new(&file[..]), "s", None).unwrap();
    assert_eq!(s.description().stream.as_deref(), Some("0"));
    let d = drain(&mut s);
    assert!(d.error.is_none());
    assert_eq!(d.dropped, 4);
    assert_eq!(d.events.len(), n - 4);
    let sizes: Vec<usize> = d.batches.iter().map(|b| b.2).collect();
    assert_eq!(sizes, vec![MAX_BATCH_EVENTS - 4, MAX_BATCH_EVENTS, 5]);
    assert!(d
        .batches
        .iter()
        .all(|b| b.1 == 18 + fb_ioheader(1, 0, xml).len() as u64));
    assert_eq!(
        d.batches.iter().map(|b| b.0).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    assert_eq!(
        d.events[0],
        Event {
            t: 0,
            x: 0,
            y: 0,
            p: 1
        }
    );
}

#[test]
fn header_sizes_that_disagree_with_the_table_are_errors() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (xml, packets) = fixture_parts(&bytes);
    let good = build_file(1, &xml, &packets[..3], true);
    let data_start = 18 + fb_ioheader(1, 0, &xml).len();
    let second = data_start
        + 8
        + u32::from_le_bytes(good[data_start + 4..data_start + 8].try_into().unwrap()) as usize;
    // Packet 2's size made smaller (still in bounds): the table disagrees.
    let mut bad = good.clone();
    let size = u32::from_le_bytes(bad[second + 4..second + 8].try_into().unwrap());
    bad[second + 4..second + 8].copy_from_slice(&(size - 1).to_le_bytes());
    let d = decode_mem(&bad, None).unwrap();
    let e = d.error.unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("packet_size_out_of_bounds", Some(second as u64))
    );
    // A negative size.
    bad[second + 4..second + 8].copy_from_slice(&(-5i32).to_le_bytes());
    let e = decode_mem(&bad, None).unwrap().error.unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("packet_size_out_of_bounds", Some(second as u64))
    );
    // Its stream id changed: the table disagrees.
    let mut bad = good.clone();
    bad[second..second + 4].copy_from_slice(&9i32.to_le_bytes());
    let e = decode_mem(&bad, None).unwrap().error.unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("packet_stream_mismatch", Some(second as u64))
    );
    // Without the table, an undeclared stream id.
    let mut s = Aedat4Stream::from_reader(&bad[..], "b", Some(bad.len() as u64), None).unwrap();
    let e = drain(&mut s).error.unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("unknown_stream_id", Some(second as u64))
    );
    // A corrupt data table is reported and the packets are still read.
    let mut bad = good.clone();
    let n = bad.len();
    bad[n - 20..].fill(0x55);
    let d = decode_mem(&bad, None).unwrap();
    assert!(d.error.is_none());
    assert_eq!(d.events, decode_mem(&good, None).unwrap().events);
    assert_eq!(d.events.len(), 12_876 + 6_073);
    assert!(
        matches!(&d.warnings[..], [Warning::Other(w)] if w.contains("data table")),
        "{:?}",
        d.warnings
    );
}

#[test]
fn corrupt_packets_are_errors_at_their_offset() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (xml, mut packets) = fixture_parts(&bytes);
    packets.truncate(2);
    let data_start = 18 + fb_ioheader(0, 0, &xml).len();
    let second = data_start + 8 + packets[0].1.len();
    // The vector count of packet 2 made huge (DV puts it at byte 28 of the size-prefixed
    // buffer, the events 8-aligned after it).
    let mut p = packets.clone();
    assert_eq!(p[1].1[28..32], 6_305u32.to_le_bytes());
    p[1].1[28..32].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = decode_mem(&build_file(0, &xml, &p, true), None)
        .unwrap()
        .error
        .unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("corrupt_packet", Some(second as u64))
    );
    // A wrong identifier.
    let mut p = packets.clone();
    p[1].1[8..12].copy_from_slice(b"FRME");
    let e = decode_mem(&build_file(0, &xml, &p, true), None)
        .unwrap()
        .error
        .unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("corrupt_packet", Some(second as u64))
    );
    // Bytes that are no LZ4 frame.
    let mut file = build_file(1, &xml, &packets, true);
    let second = data_start
        + 8
        + u32::from_le_bytes(file[data_start + 4..data_start + 8].try_into().unwrap()) as usize;
    file[second + 8..second + 12].fill(0);
    let e = decode_mem(&file, None).unwrap().error.unwrap();
    assert_eq!(
        (e.kind(), e.offset()),
        ("packet_decompression_failed", Some(second as u64))
    );
}

#[test]
fn hostile_sizes_allocate_only_what_arrives() {
    let xml =
        "<dv><node name=\"outInfo\"><node name=\"0\"><attr key=\"typeIdentifier\">EVTS</attr>\
               </node></node></dv>";
    let mut file = build_file(1, xml, &[], false);
    file.extend(0i32.to_le_bytes());
    file.extend((200i32 << 20).to_le_bytes());
    file.extend([0x5a; 1000]);
    // A stream of unknown length: the 200 MiB are read as they come, and only 1000 do.
    let mut s = Aedat4Stream::from_reader(&file[..], "h", None, None).unwrap();
    let d = drain(&mut s);
    assert!(d.error.is_none());
    let at = file.len() as u64 - 1008;
    assert_eq!(
        d.warnings,
        vec![Warning::Truncated {
            offset: at,
            file_len: file.len() as u64
        }]
    );
    assert!(
        s.compressed.buf.len() <= PacketBuffer::FIRST,
        "{}",
        s.compressed.buf.len()
    );
    assert!(s.body.buf.is_empty());
    // Past the packet cap it is refused before reading.
    let n = file.len();
    file[n - 1004..n - 1000].copy_from_slice(&i32::MAX.to_le_bytes());
    let mut s = Aedat4Stream::from_reader(&file[..], "h", None, None).unwrap();
    let e = drain(&mut s).error.unwrap();
    assert_eq!((e.kind(), e.offset()), ("packet_too_large", Some(at)));
    // With the length known it is a cut-off file.
    let d = decode_mem(&file, None).unwrap();
    assert_eq!(
        d.warnings,
        vec![Warning::Truncated {
            offset: at,
            file_len: n as u64
        }]
    );
}

#[test]
fn decompression_is_capped() {
    let bomb = zstd::encode_all(&vec![0u8; 1 << 20][..], 19).unwrap();
    let mut out = PacketBuffer::default();
    let mut zstd = Decompressor::new(Compression::Zstd);
    let e = zstd.run(&bomb, &mut out, 1000).unwrap_err();
    assert!(e.contains("more than 1000"), "{e}");
    assert!(out.buf.len() <= 1000);
    // Exactly at the cap is fine.
    let exact = zstd::encode_all(&[7u8; 1000][..], 3).unwrap();
    zstd.run(&exact, &mut out, 1000).unwrap();
    assert_eq!(out.bytes(), &[7u8; 1000][..]);
    let mut lz4 = Decompressor::new(Compression::Lz4);
    let five = compress(1, &[3; 5000]);
    let e = lz4.run(&five, &mut out, 4999).unwrap_err();
    assert!(e.contains("more than 4999"), "{e}");
    // The context recovers from the failed frame; a cut frame is an error.
    lz4.run(&five, &mut out, 5000).unwrap();
    assert_eq!(out.bytes(), &[3u8; 5000][..]);
    let e = lz4
        .run(&five[..five.len() - 3], &mut out, 1 << 20)
        .unwrap_err();
    assert!(e.contains("cut off"), "{e}");
    lz4.run(&five, &mut out, 5000).unwrap();
}

#[test]
fn header_errors() {
    let e = decode_bytes(b"#!AER-DAT4.0\r").unwrap_err();
    assert_eq!((e.kind(), e.offset()), ("header_truncated", Some(0)));
    let e = decode_bytes(b"#!AER-DAT3.1\r\nxxxxxx").unwrap_err();
    assert_eq!(e.kind(), "bad_magic");
    let mut f = MAGIC.to_vec();
    f.extend(0x7fff_ffffi32.to_le_bytes());
    let e = decode_bytes(&f).unwrap_err();
    assert_eq!(
        (e.kind(), e.offset()),
        ("header_size_out_of_bounds", Some(14))
    );
    let xml = "<dv><node name=\"outInfo\"><node name=\"0\"><attr key=\"typeIdentifier\">FRME</attr></node></node></dv>";
    let e = decode_bytes(&build_file(0, xml, &[], false)).unwrap_err();
    assert_eq!(e.kind(), "no_event_stream");
    assert!(e.to_string().contains("0 \"0\" FRME"), "{e}");
    let e = decode_bytes(&build_file(7, xml, &[], false)).unwrap_err();
    assert_eq!(e.kind(), "unsupported_compression");
    let e = decode_bytes(&build_file(
        0,
        "<!DOCTYPE dv [<!ENTITY a \"aaaa\">]><dv/>",
        &[],
        false,
    ))
    .unwrap_err();
    assert_eq!(e.kind(), "bad_info_node");
}

#[test]
fn every_truncation_point_keeps_the_complete_packets() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let (file, reference) = small_file(&bytes);
    let full = decode_mem(&file, None).unwrap();
    assert!(
        full.error.is_none() && full.warnings.is_empty(),
        "{:?}",
        full.warnings
    );
    assert_eq!(full.events, reference);
    assert_eq!(full.triggers.len(), 2);
    let header = read_header(&mut &file[..], Path::new("s"), None).unwrap();
    let table = header.data_table_position.unwrap() as usize;
    // Packet ends, so the expected events of each cut are known.
    let mut ends = Vec::new();
    let mut pos = header.data_start as usize;
    let mut events = 0;
    while pos < table {
        let id = i32::from_le_bytes(file[pos..pos + 4].try_into().unwrap());
        pos += 8 + u32::from_le_bytes(file[pos + 4..pos + 8].try_into().unwrap()) as usize;
        events += if id == 0 { 30 } else { 0 };
        ends.push((pos, events));
    }
    for cut in 0..file.len() {
        let data = &file[..cut];
        let complete = ends
            .iter()
            .filter(|(e, _)| *e <= cut)
            .map(|(_, n)| *n)
            .next_back()
            .unwrap_or(0);
        for seekable in [true, false] {
            let r = if seekable {
                decode_mem(data, None)
            } else {
                Aedat4Stream::from_reader(data, "cut", None, None).map(|mut s| drain(&mut s))
            };
            if (cut as u64) < header.data_start {
                assert!(r.is_err(), "cut {cut}");
                continue;
            }
            let d = r.unwrap();
            assert!(d.error.is_none(), "cut {cut}: {:?}", d.error);
            assert_eq!(d.events[..], reference[..complete], "cut {cut}");
            if cut < table {
                assert!(
                    d.warnings.iter().any(|w| matches!(w, Warning::Truncated { file_len, .. } if *file_len == cut as u64)),
                    "cut {cut}: {:?}",
                    d.warnings
                );
            } else {
                assert!(!d
                    .warnings
                    .iter()
                    .any(|w| matches!(w, Warning::Truncated { .. })));
            }
        }
    }
}

#[test]
fn fixture_cut_mid_packet_warns_truncated() {
    let Some(path) = fixture("davis346.aedat4") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let d = decode_mem(&bytes[..300_000], None).unwrap();
    assert!(d.error.is_none());
    assert_eq!(d.batches.len(), 6);
    assert_eq!(
        d.warnings,
        vec![Warning::Truncated {
            offset: 297_414,
            file_len: 300_000
        }]
    );
}

fn small_fixture_file() -> Option<Vec<u8>> {
    let path = fixture("davis346.aedat4")?;
    Some(small_file(&std::fs::read(path).ok()?).0)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..4096)) {
        let _ = decode_bytes(&data);
        let mut with_magic = MAGIC.to_vec();
        with_magic.extend(&data);
        let _ = decode_bytes(&with_magic);
    }

    #[test]
    fn mutated_files_never_panic(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..16),
        cut in any::<prop::sample::Index>(),
    ) {
        let Some(mut file) = small_fixture_file() else { return Ok(()) };
        for (i, b) in &edits {
            let i = i.index(file.len());
            file[i] = *b;
        }
        let _ = decode_bytes(&file);
        let cut = cut.index(file.len() + 1);
        let _ = decode_bytes(&file[..cut]);
        if let Ok(mut s) = Aedat4Stream::from_reader(&file[..], "m", None, None) {
            let _ = drain(&mut s);
        }
    }
}
