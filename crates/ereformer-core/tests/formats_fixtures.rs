//! Every real recording of `shared/fixtures/formats/` (ROS 1 bag, rosbag2 sqlite3 and split
//! MCAP folders, Prophesee RAW and DAT, AEDAT4, DSEC and MVSEC HDF5, damaged files) against its
//! `EXPECTED.json`, through the one entry point the engine uses ([`Recording::open`]) and
//! through `info`: counts, sums, sha256 of the decoded events, first/last times, triggers,
//! sensor sizes, dropped events, and the outcomes of damaged files.

mod common;

use std::path::{Path, PathBuf};

use ereformer_core::eval::inputs::{scan_depth_topic, DepthTopicReader};
use ereformer_core::events::{
    file_info, EventsError, InfoOptions, ReaderOptions, Recording, RecordingFormat, Warning,
};
use serde_json::Value;
use sha2::{Digest, Sha256};

fn formats_dir() -> PathBuf {
    common::fixture("formats")
}

fn expected() -> Option<Value> {
    let path = formats_dir().join("EXPECTED.json");
    let text = std::fs::read_to_string(path).ok()?;
    Some(serde_json::from_str(&text).expect("EXPECTED.json parses"))
}

#[derive(Default)]
struct Stats {
    batches: u64,
    events: u64,
    on: u64,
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
}

struct Run {
    stats: Stats,
    error: Option<EventsError>,
    warnings: Vec<Warning>,
    /// The size the file states (the messages' size for message containers).
    stated: Option<(Option<u32>, Option<u32>)>,
    messages: u64,
    topic: Option<String>,
}

fn read_all(path: &Path, opts: ReaderOptions) -> Run {
    let mut s = Stats::default();
    let mut rec = match Recording::open(path, opts) {
        Ok(r) => r,
        Err(e) => {
            return Run {
                stats: s,
                error: Some(e),
                warnings: vec![],
                stated: None,
                messages: 0,
                topic: None,
            }
        }
    };
    let mut error = None;
    let mut message_size = None;
    for b in rec.by_ref() {
        let b = match b {
            Ok(b) => b,
            Err(e) => {
                error = Some(e);
                break;
            }
        };
        s.batches += 1;
        s.dropped += b.dropped;
        message_size = Some((Some(b.width), Some(b.height)));
        for e in &b.events {
            let first = *s.first_t.get_or_insert(e.t);
            s.last_t = Some(e.t);
            s.events += 1;
            s.on += u64::from(e.p == 1);
            s.sum_x += u64::from(e.x);
            s.sum_y += u64::from(e.y);
            s.sum_t += i128::from(e.t);
            s.sum_dt += (e.t - first) as u64;
            let mut r = [0u8; 13];
            r[..8].copy_from_slice(&e.t.to_le_bytes());
            r[8..10].copy_from_slice(&e.x.to_le_bytes());
            r[10..12].copy_from_slice(&e.y.to_le_bytes());
            r[12] = e.p;
            s.sha.update(r);
        }
        for t in &b.triggers {
            s.trig_first.get_or_insert(t.t);
            s.trig_last = Some(t.t);
            s.triggers += 1;
            s.trig_sum_t += i128::from(t.t);
            s.trig_rising += u64::from(t.rising);
            s.trig_sum_id += u64::from(t.id);
        }
    }
    let stated = match rec.description() {
        Some(d) => Some((d.width, d.height)),
        None => message_size,
    };
    Run {
        messages: rec.stats().messages,
        topic: rec.topic_name().map(str::to_owned),
        warnings: rec.warnings(),
        stats: s,
        error,
        stated,
    }
}

fn check_stream(name: &str, run: &Run, t: &Value, errs: &mut Vec<String>) {
    let s = &run.stats;
    let mut eq = |key: &str, got: Value| {
        if let Some(want) = t.get(key) {
            if *want != got {
                errs.push(format!("{name}: {key}: got {got}, expected {want}"));
            }
        }
    };
    eq("events", s.events.into());
    eq("on", s.on.into());
    eq("off", (s.events - s.on).into());
    eq("dropped", s.dropped.into());
    eq("first_t_us", s.first_t.into());
    eq("last_t_us", s.last_t.into());
    eq("sum_x", s.sum_x.into());
    eq("sum_y", s.sum_y.into());
    eq("sum_p", s.on.into());
    eq("sum_t_us", s.sum_t.to_string().into());
    eq("sum_dt_us", s.sum_dt.into());
    let sha: String = s
        .sha
        .clone()
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    eq("sha256", sha.into());
    eq("triggers", s.triggers.into());
    if s.triggers > 0 {
        eq("trigger_first_t_us", s.trig_first.into());
        eq("trigger_last_t_us", s.trig_last.into());
        eq("trigger_sum_t_us", (s.trig_sum_t as i64).into());
        eq("trigger_rising", s.trig_rising.into());
        eq("trigger_sum_id", s.trig_sum_id.into());
    }
    if let Some((w, h)) = run.stated {
        eq("width", w.into());
        eq("height", h.into());
    }
    if t.get("topic").is_some_and(Value::is_string) {
        eq("topic", run.topic.clone().into());
        eq("messages", run.messages.into());
    }
}

#[test]
fn every_format_fixture_matches_expected_json() {
    let Some(exp) = expected() else {
        eprintln!("skipped: no shared/fixtures/formats");
        return;
    };
    let files = exp["files"].as_object().expect("files");
    assert!(files.len() >= 15, "{} fixtures", files.len());
    let mut errs = Vec::new();
    let mut checked = 0;
    for (name, e) in files {
        let path = formats_dir().join(name);
        let topics: Vec<Value> = e["topics"].as_array().cloned().unwrap_or_default();
        if topics.is_empty() && e.get("topics_before_error").is_none() {
            // Depth-only files (MVSEC ground truth) have their own test.
            continue;
        }
        checked += 1;
        let run = read_all(&path, ReaderOptions::default());
        match e["outcome"].as_str() {
            Some(outcome @ ("ok" | "truncated")) => {
                if let Some(err) = &run.error {
                    errs.push(format!("{name}: unexpected error: {err}"));
                    continue;
                }
                let truncated = run
                    .warnings
                    .iter()
                    .any(|w| matches!(w, Warning::Truncated { .. }));
                if truncated != (outcome == "truncated") {
                    errs.push(format!(
                        "{name}: truncation warning {truncated}, outcome {outcome}"
                    ));
                }
                assert_eq!(topics.len(), 1, "{name}: one event stream per fixture");
                check_stream(name, &run, &topics[0], &mut errs);
            }
            Some("error") => {
                let Some(err) = &run.error else {
                    errs.push(format!("{name}: no error, expected {}", e["error"]));
                    continue;
                };
                if Some(err.kind()) != e["error"].as_str() {
                    errs.push(format!(
                        "{name}: error kind {} ({err}), expected {}",
                        err.kind(),
                        e["error"]
                    ));
                }
                if let Some(off) = e["offset"].as_u64() {
                    if err.offset() != Some(off) || !err.to_string().contains(&off.to_string()) {
                        errs.push(format!("{name}: error {err} does not name offset {off}"));
                    }
                }
                if !err.to_string().contains(name.as_str()) {
                    errs.push(format!("{name}: error {err} does not name the file"));
                }
                if let Some(before) = e["topics_before_error"].as_array().and_then(|t| t.first()) {
                    check_stream(name, &run, before, &mut errs);
                }
            }
            other => errs.push(format!("{name}: unknown outcome {other:?}")),
        }
    }
    assert!(checked >= 14, "{checked} fixtures checked");
    assert!(errs.is_empty(), "{}", errs.join("\n"));
}

#[test]
fn formats_are_told_by_content_not_name() {
    let Some(_) = expected() else { return };
    let cases = [
        ("prophesee_evt3_ros1.bag", RecordingFormat::Ros1Bag),
        ("prophesee_evt3_db3", RecordingFormat::Rosbag2),
        (
            "prophesee_evt3_db3/test_events_1.db3",
            RecordingFormat::Rosbag2,
        ),
        ("davis346_mcap_split", RecordingFormat::Rosbag2),
        ("evt3_vga.raw", RecordingFormat::PropheseeRaw),
        ("evt2_gen3.raw", RecordingFormat::PropheseeRaw),
        ("cd_vga.dat", RecordingFormat::PropheseeDat),
        ("davis346.aedat4", RecordingFormat::Aedat4),
        ("dsec_events.h5", RecordingFormat::Hdf5),
        ("mvsec_style.hdf5", RecordingFormat::Hdf5),
    ];
    let tmp = tempfile::tempdir().unwrap();
    for (name, format) in cases {
        let path = formats_dir().join(name);
        assert_eq!(
            ereformer_core::events::detect_format(&path).unwrap(),
            format,
            "{name}"
        );
        if path.is_file() {
            // A misleading name changes nothing.
            let renamed = tmp.path().join(format!("{}.mcap", name.replace('/', "_")));
            std::fs::copy(&path, &renamed).unwrap();
            assert_eq!(
                ereformer_core::events::detect_format(&renamed).unwrap(),
                format,
                "{name}"
            );
        }
    }
    let junk = tmp.path().join("junk.bin");
    std::fs::write(&junk, b"not a recording at all").unwrap();
    let err = Recording::open(&junk, ReaderOptions::default())
        .err()
        .unwrap();
    assert_eq!(err.kind(), "unknown_format");
    assert!(
        err.to_string().contains("junk.bin") && err.to_string().contains("AEDAT"),
        "{err}"
    );
    let folder = tmp.path().join("not_a_bag");
    std::fs::create_dir(&folder).unwrap();
    let err = Recording::open(&folder, ReaderOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("metadata.yaml"), "{err}");
}

/// A lone `.db3` reads as its folder does.
#[test]
fn lone_db3_equals_its_folder() {
    let Some(_) = expected() else { return };
    for (folder, db3) in [
        ("prophesee_evt3_db3", "test_events_1.db3"),
        ("libcaer_rollover_db3", "libcaer_rollover_0.db3"),
    ] {
        let a = read_all(&formats_dir().join(folder), ReaderOptions::default());
        let b = read_all(
            &formats_dir().join(folder).join(db3),
            ReaderOptions::default(),
        );
        assert!(a.error.is_none() && b.error.is_none(), "{folder}");
        assert_eq!(a.stats.events, b.stats.events, "{folder}");
        assert_eq!(a.stats.sha.finalize(), b.stats.sha.finalize(), "{folder}");
    }
}

/// Files without a stated size get one from the events (with a warning), or the one given.
#[test]
fn sensor_size_of_files_that_state_none() {
    let Some(_) = expected() else { return };
    let path = formats_dir().join("evt2_gen3.raw");
    let mut rec = Recording::open(&path, ReaderOptions::default()).unwrap();
    let (w, h) = rec.sensor_size().unwrap().unwrap();
    assert!(w <= 640 && h <= 480 && w > 300 && h > 200, "{w}x{h}");
    assert!(rec
        .warnings()
        .iter()
        .any(|w| w.to_string().contains("states no sensor size")));
    let max_x = rec
        .by_ref()
        .map(|b| b.unwrap().events.iter().map(|e| e.x).max().unwrap_or(0))
        .max()
        .unwrap();
    assert_eq!(u32::from(max_x) + 1, w);

    // A smaller size given by the user drops (and counts) the events outside it.
    let opts = ReaderOptions {
        sensor_size: Some((100, 100)),
        ..Default::default()
    };
    let run = read_all(&path, opts);
    assert!(run.error.is_none());
    assert_eq!(run.stats.events + run.stats.dropped, 521_252);
    assert!(run.stats.dropped > 0 && run.stats.events > 0);

    // A stated size wins over the option.
    let mut dat = Recording::open(
        &formats_dir().join("cd_vga.dat"),
        ReaderOptions {
            sensor_size: Some((10, 10)),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(dat.sensor_size().unwrap(), Some((640, 480)));
}

/// `info` reports each format with the keys it has for MCAP: `topic` null for single-stream
/// files, `messages` only where there are messages.
#[test]
fn info_reports_every_format() {
    let Some(exp) = expected() else { return };
    for (name, e) in exp["files"].as_object().unwrap() {
        let Some(t) = e["topics"].as_array().and_then(|t| t.first()) else {
            continue;
        };
        let out = file_info(&formats_dir().join(name), &InfoOptions::default());
        let json = serde_json::to_value(&out.info).unwrap();
        let topic = &json["topics"][0];
        for key in [
            "events",
            "on",
            "off",
            "triggers",
            "first_t_us",
            "last_t_us",
            "dropped",
            "width",
            "height",
        ] {
            if let Some(want) = t.get(key) {
                assert_eq!(topic[key], *want, "{name}: {key}");
            }
        }
        match t.get("topic").and_then(Value::as_str) {
            Some(name_) => {
                assert_eq!(topic["topic"], name_, "{name}");
                assert_eq!(topic["messages"], t["messages"], "{name}");
            }
            None => {
                assert!(topic["topic"].is_null(), "{name}: {topic}");
                assert!(topic.get("messages").is_none(), "{name}: {topic}");
            }
        }
        assert!(json["format"].is_string(), "{name}");
        assert_eq!(out.error.is_some(), e["outcome"] == "error", "{name}");
    }
}

/// MVSEC's ground truth: the `_gt.hdf5` depth maps and stamps, found from the `_data.hdf5`.
#[test]
fn mvsec_ground_truth_depth() {
    let Some(exp) = expected() else { return };
    let d = &exp["files"]["mvsec_sim_gt.hdf5"]["depth"];
    for given in ["mvsec_sim_gt.hdf5", "mvsec_sim_data.hdf5"] {
        let path = formats_dir().join(given);
        let topic = scan_depth_topic(&path, None).unwrap();
        assert_eq!(topic.topic, "/davis/left/depth_image_raw");
        assert_eq!(topic.stamps_ns.len() as u64, d["maps"].as_u64().unwrap());
        assert_eq!(
            topic.stamps_ns[0] / 1000,
            d["first_stamp_us"].as_u64().unwrap()
        );
        assert_eq!(
            *topic.stamps_ns.last().unwrap() / 1000,
            d["last_stamp_us"].as_u64().unwrap()
        );
        let mut maps = DepthTopicReader::open(&path, &topic.topic).unwrap();
        let (mut nan, mut sum) = (0u64, 0f64);
        for j in 0..topic.stamps_ns.len() {
            let m = maps.get(j).unwrap();
            assert_eq!(
                m.dim(),
                (
                    d["height"].as_u64().unwrap() as usize,
                    d["width"].as_u64().unwrap() as usize
                )
            );
            for &v in m.iter() {
                if v.is_nan() {
                    nan += 1;
                } else {
                    sum += f64::from(v);
                }
            }
        }
        assert_eq!(nan, d["nan_pixels"].as_u64().unwrap(), "{given}");
        let want = d["sum_finite_depth_m"].as_f64().unwrap();
        assert!(
            (sum - want).abs() <= 1e-6 * want,
            "{given}: {sum} vs {want}"
        );
    }
    // Files with events only have no depth.
    let err = scan_depth_topic(&formats_dir().join("evt3_vga.raw"), None).unwrap_err();
    assert!(err.to_string().contains("no depth"), "{err}");
}

/// DSEC's `ms_to_idx` lets a start time skip ahead; the events from there on are those a
/// full read keeps.
#[test]
fn dsec_seek_gives_the_events_a_full_read_keeps() {
    let Some(_) = expected() else { return };
    let path = formats_dir().join("dsec_events.h5");
    let all: Vec<_> = Recording::open(&path, ReaderOptions::default())
        .unwrap()
        .flat_map(|b| b.unwrap().events)
        .collect();
    let t0 = all[0].t;
    let offset = 400_000;
    let mut rec = Recording::open(&path, ReaderOptions::default()).unwrap();
    assert_eq!(rec.seek_from_first(offset).unwrap(), Some(t0));
    let after: Vec<_> = rec
        .flat_map(|b| b.unwrap().events)
        .filter(|e| e.t >= t0 + offset)
        .collect();
    let want: Vec<_> = all.into_iter().filter(|e| e.t >= t0 + offset).collect();
    assert!(!want.is_empty());
    assert_eq!(after, want);
}
