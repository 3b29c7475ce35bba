//! Every fixture of `shared/fixtures/` against `EXPECTED.json` (formats §10), driven by the JSON:
//! counts, sums, sha256, first/last times, triggers, and the outcomes of damaged files. Each file
//! is read twice: seekable (summary / scan) and as a pure stream.

mod common;

use std::io::Read;
use std::path::Path;

use ereformer_core::events::{EventReader, EventsError, ReaderOptions, Warning};
use serde_json::Value;
use sha2::{Digest, Sha256};

#[derive(Default, Debug)]
struct Stats {
    messages: u64,
    events: u64,
    on: u64,
    off: u64,
    dropped: u64,
    first_t: Option<i64>,
    last_t: Option<i64>,
    sum_x: u64,
    sum_y: u64,
    sum_t: i128,
    sum_dt: u64,
    sha: Sha256,
    triggers: u64,
    trig_first: Option<i64>,
    trig_last: Option<i64>,
    trig_sum_t: i128,
    trig_rising: u64,
    trig_sum_id: u64,
    width: Option<u32>,
    height: Option<u32>,
}

struct Run {
    stats: Stats,
    error: Option<EventsError>,
    warnings: Vec<Warning>,
    topic: Option<ereformer_core::events::TopicMeta>,
    encoding: Option<String>,
}

fn read_all<R: Read>(opened: Result<EventReader<R>, EventsError>) -> Run {
    let mut s = Stats::default();
    let mut reader = match opened {
        Ok(r) => r,
        Err(e) => {
            return Run {
                stats: s,
                error: Some(e),
                warnings: vec![],
                topic: None,
                encoding: None,
            }
        }
    };
    let mut error = None;
    for b in &mut reader {
        let b = match b {
            Ok(b) => b,
            Err(e) => {
                error = Some(e);
                break;
            }
        };
        s.messages += 1;
        s.dropped += b.dropped;
        s.width = Some(b.width);
        s.height = Some(b.height);
        for e in &b.events {
            let first = *s.first_t.get_or_insert(e.t);
            s.last_t = Some(e.t);
            s.events += 1;
            if e.p == 1 {
                s.on += 1
            } else {
                s.off += 1
            }
            s.sum_x += e.x as u64;
            s.sum_y += e.y as u64;
            s.sum_t += e.t as i128;
            s.sum_dt += (e.t - first) as u64;
            let mut rec = [0u8; 13];
            rec[..8].copy_from_slice(&e.t.to_le_bytes());
            rec[8..10].copy_from_slice(&e.x.to_le_bytes());
            rec[10..12].copy_from_slice(&e.y.to_le_bytes());
            rec[12] = e.p;
            s.sha.update(rec);
        }
        for t in &b.triggers {
            s.trig_first.get_or_insert(t.t);
            s.trig_last = Some(t.t);
            s.triggers += 1;
            s.trig_sum_t += t.t as i128;
            s.trig_rising += t.rising as u64;
            s.trig_sum_id += t.id as u64;
        }
    }
    let warnings = reader.warnings().to_vec();
    Run {
        stats: s,
        error,
        warnings,
        topic: Some(reader.topic().clone()),
        encoding: reader.encoding().map(|e| e.name().to_string()),
    }
}

fn check_topic(file: &str, how: &str, run: Run, t: &Value) -> Result<(), String> {
    let s = run.stats;
    let mut errs = Vec::new();
    let mut eq = |key: &str, got: Value| {
        if t.get(key) != Some(&got) {
            errs.push(format!("{key}: got {got}, expected {:?}", t.get(key)));
        }
    };
    if let Some(meta) = &run.topic {
        eq("topic", meta.topic.clone().into());
        eq("schema", meta.schema.clone().into());
        eq("schema_encoding", meta.schema_encoding.clone().into());
        eq("message_encoding", meta.message_encoding.clone().into());
    }
    eq(
        "encoding",
        run.encoding.clone().map(Value::from).unwrap_or(Value::Null),
    );
    eq("messages", s.messages.into());
    eq("width", s.width.into());
    eq("height", s.height.into());
    eq("dropped", s.dropped.into());
    eq("events", s.events.into());
    eq("on", s.on.into());
    eq("off", s.off.into());
    eq("first_t_us", s.first_t.into());
    eq("last_t_us", s.last_t.into());
    eq("sum_x", s.sum_x.into());
    eq("sum_y", s.sum_y.into());
    eq("sum_p", s.on.into());
    eq("sum_t_us", s.sum_t.to_string().into());
    eq("sum_dt_us", s.sum_dt.into());
    let sha: String = s
        .sha
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    eq("sha256", sha.into());
    eq("triggers", s.triggers.into());
    if s.triggers > 0 || t.get("trigger_first_t_us").is_some() {
        eq("trigger_first_t_us", s.trig_first.into());
        eq("trigger_last_t_us", s.trig_last.into());
        eq("trigger_sum_t_us", (s.trig_sum_t as i64).into());
        eq("trigger_rising", s.trig_rising.into());
        eq("trigger_sum_id", s.trig_sum_id.into());
    }
    if errs.is_empty() {
        Ok(())
    } else {
        Err(format!("{file} ({how}): {}", errs.join("; ")))
    }
}

fn check_file(name: &str, exp: &Value, how: &str, run: Run) -> Result<(), String> {
    let outcome = exp["outcome"].as_str().unwrap_or("");
    match outcome {
        "ok" | "truncated" => {
            if let Some(e) = &run.error {
                return Err(format!("{name} ({how}): unexpected error: {e}"));
            }
            let truncated = run
                .warnings
                .iter()
                .any(|w| matches!(w, Warning::Truncated { .. }));
            if truncated != (outcome == "truncated") {
                return Err(format!(
                    "{name} ({how}): truncation warning {truncated}, outcome {outcome}"
                ));
            }
            if let Some(n) = exp.get("complete_messages") {
                if Some(run.stats.messages) != n.as_u64() {
                    return Err(format!(
                        "{name} ({how}): {} messages, expected {n}",
                        run.stats.messages
                    ));
                }
            }
            let topics = exp["topics"].as_array().cloned().unwrap_or_default();
            assert_eq!(topics.len(), 1, "{name}: the test reads one topic per file");
            check_topic(name, how, run, &topics[0])
        }
        "error" => {
            let Some(e) = &run.error else {
                return Err(format!(
                    "{name} ({how}): no error, expected {}",
                    exp["error"]
                ));
            };
            let kind = exp["error"].as_str().unwrap_or("");
            if e.kind() != kind {
                return Err(format!(
                    "{name} ({how}): error kind {} ({e}), expected {kind}",
                    e.kind()
                ));
            }
            if let Some(off) = exp.get("offset").and_then(Value::as_u64) {
                if e.offset() != Some(off) {
                    return Err(format!(
                        "{name} ({how}): offset {:?} ({e}), expected {off}",
                        e.offset()
                    ));
                }
                if !e.to_string().contains(&off.to_string()) {
                    return Err(format!(
                        "{name} ({how}): message does not name the offset: {e}"
                    ));
                }
            }
            if let Some(n) = exp.get("messages_before_error").and_then(Value::as_u64) {
                if run.stats.messages != n {
                    return Err(format!(
                        "{name} ({how}): {} messages before the error, expected {n}",
                        run.stats.messages
                    ));
                }
            }
            Ok(())
        }
        other => Err(format!("{name}: unknown outcome {other}")),
    }
}

fn expected() -> Value {
    let text = std::fs::read_to_string(common::fixture("EXPECTED.json")).expect("EXPECTED.json");
    serde_json::from_str(&text).expect("EXPECTED.json parses")
}

#[test]
fn every_fixture_matches_expected_json() {
    let exp = expected();
    let files = exp["files"].as_object().expect("files");
    assert!(files.len() >= 30);
    let mut failures = Vec::new();
    for (name, e) in files {
        let path = common::fixture(name);
        let run = read_all(EventReader::open(&path, ReaderOptions::default()));
        if let Err(f) = check_file(name, e, "seekable", run) {
            failures.push(f);
        }
        let bytes = std::fs::read(&path).expect("fixture");
        let run = read_all(EventReader::from_stream(
            &bytes[..],
            Path::new(name),
            ReaderOptions::default(),
        ));
        if let Err(f) = check_file(name, e, "stream", run) {
            failures.push(f);
        }
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn error_messages_list_what_is_supported() {
    let e = EventReader::open(
        &common::fixture("error_unknown_encoding.mcap"),
        ReaderOptions::default(),
    )
    .and_then(|mut r| r.find(|b| b.is_err()).transpose().map(|_| ()))
    .err();
    let e = e.expect("unknown encoding is an error").to_string();
    assert!(
        e.contains("evt2") && e.contains("evt3, libcaer_cmp, libcaer, mono, trigger"),
        "{e}"
    );
    let e = EventReader::open(
        &common::fixture("error_unknown_schema.mcap"),
        ReaderOptions::default(),
    )
    .err()
    .expect("unknown schema is an error")
    .to_string();
    assert!(
        e.contains("sensor_msgs/msg/Image") && e.contains("dvs_msgs/EventArray"),
        "{e}"
    );
    let mut r = EventReader::open(
        &common::fixture("error_bigendian.mcap"),
        ReaderOptions::default(),
    )
    .unwrap();
    let e = r
        .find_map(|b| b.err())
        .expect("big-endian is an error")
        .to_string();
    assert!(e.contains("big-endian"), "{e}");
}

#[test]
fn topic_selection_by_name_and_errors() {
    let path = common::fixture("evt3_vga_cdr.mcap");
    let opts = ReaderOptions {
        topic: Some("/event_camera/events".into()),
        ..Default::default()
    };
    let mut r = EventReader::open(&path, opts).unwrap();
    assert_eq!(r.sensor_size().unwrap(), Some((640, 480)));
    assert_eq!(r.frame_id().unwrap().as_deref(), Some("0293"));
    let first = r.next().unwrap().unwrap();
    assert_eq!(first.message_index, 0);
    // EVT3 times are sensor time; the offset maps them to ROS time via the first header stamp.
    let off = r.sensor_to_ros_offset_us().unwrap();
    assert_eq!(
        off,
        first.header_stamp_ns.div_euclid(1000) - first.events[0].t
    );
    let opts = ReaderOptions {
        topic: Some("/nope".into()),
        ..Default::default()
    };
    let e = EventReader::open(&path, opts).err().unwrap();
    assert_eq!(e.kind(), "topic_not_found");
    assert!(
        e.to_string()
            .contains("/event_camera/events (event_camera_msgs/msg/EventPacket, 200 messages)"),
        "{e}"
    );
}

#[test]
fn lenient_mode_skips_and_counts_damaged_chunks() {
    for name in ["damaged_bad_chunk_crc.mcap", "damaged_corrupt_chunk.mcap"] {
        let opts = ReaderOptions {
            lenient: true,
            ..Default::default()
        };
        let mut r = EventReader::open(&common::fixture(name), opts).unwrap();
        let mut messages = 0;
        for b in &mut r {
            b.unwrap_or_else(|e| panic!("{name}: {e}"));
            messages += 1;
        }
        assert_eq!(r.stats().skipped_chunks, 1, "{name}");
        assert!(messages > 6 && messages < 40, "{name}: {messages}");
        assert!(r
            .warnings()
            .iter()
            .any(|w| matches!(w, Warning::SkippedChunk { .. })));
    }
}

#[test]
fn summaries_are_read_where_files_have_them() {
    use ereformer_core::events::mcap_reader::{read_summary, FileEnd};
    let exp = expected();
    for (name, e) in exp["files"].as_object().unwrap() {
        if e["outcome"] != "ok" {
            continue;
        }
        let mut f = std::fs::File::open(common::fixture(name)).unwrap();
        let end = FileEnd::probe(&mut f).unwrap();
        let summary = read_summary(&mut f, &end);
        let has = !name.contains("no_summary");
        assert_eq!(summary.is_some(), has, "{name}");
        if let Some(s) = summary {
            let total: u64 = s
                .stats
                .expect("statistics")
                .channel_message_counts
                .values()
                .sum();
            let want: u64 = e["topics"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["messages"].as_u64().unwrap())
                .sum();
            assert_eq!(total, want, "{name}");
        }
    }
}

/// The sans-io container decoder fed in odd-sized slices gives the same records and warnings
/// as the pull reader (here on a chunked, an unchunked and a truncated file).
#[test]
fn fed_decoder_matches_the_pull_reader() {
    use ereformer_core::events::mcap_reader::{FileEnd, McapItem};
    use ereformer_core::events::{McapDecoder, McapEvent, McapReader};
    for name in [
        "variant_chunked_lz4.mcap",
        "variant_unchunked.mcap",
        "damaged_truncated_chunked.mcap",
    ] {
        let bytes = std::fs::read(common::fixture(name)).unwrap();
        let mut pull = McapReader::with_end(
            &bytes[..],
            Path::new(name),
            FileEnd::default(),
            Default::default(),
        );
        let mut want: Vec<McapItem> = Vec::new();
        while let Some(i) = pull.next_item().unwrap() {
            want.push(i);
        }
        let mut dec = McapDecoder::new(Path::new(name), FileEnd::default(), Default::default());
        let mut got = Vec::new();
        let mut pieces = bytes.chunks(777);
        loop {
            match dec.next_event().unwrap() {
                McapEvent::Item(i) => got.push(i),
                McapEvent::End => break,
                McapEvent::NeedData(_) => match pieces.next() {
                    Some(p) => dec.feed(p),
                    None => dec.finish_input(),
                },
            }
        }
        assert_eq!(got.len(), want.len(), "{name}");
        assert!(got == want, "{name}: records differ");
        assert_eq!(dec.warnings(), pull.warnings(), "{name}");
    }
}
