#![cfg(unix)]
//! Hostile and damaged input through every command that takes a recording, each run under a
//! 4 GiB address-space limit (`RLIMIT_AS`): every one ends in a clear error (exit 1) or a
//! bounded run, never a panic or an abort; and an error midway keeps the bins finished before
//! it, committed and marked incomplete.

#[path = "../../ereformer-core/tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::shared_dir;

/// `ereformer ARGS` under a 4 GiB address-space limit. Panics are made loud
/// (`RUST_BACKTRACE`) so [`assert_clean`] can tell them from errors.
fn ereformer_limited(args: &[&std::ffi::OsStr]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_ereformer"));
    cmd.args(args).env("RUST_BACKTRACE", "1");
    common::limit_address_space(&mut cmd, common::FOUR_GIB);
    cmd.output().expect("run ereformer")
}

fn os(args: &[&str]) -> Vec<std::ffi::OsString> {
    args.iter().map(|a| a.into()).collect()
}

/// Exit 0 or 1, never a signal (abort) or a panic; an error says `error:`.
fn assert_clean(out: &Output, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("panicked") && !stderr.contains("memory allocation of"),
        "{what}: {stderr}"
    );
    match out.status.code() {
        Some(0) => {}
        Some(1) => assert!(
            stderr.contains("error:"),
            "{what}: exit 1 without an error: {stderr}"
        ),
        other => panic!("{what}: exit {other:?} (signal?): {stderr}"),
    }
}

fn run(what: &str, args: Vec<std::ffi::OsString>) -> Output {
    let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
    let out = ereformer_limited(&refs);
    assert_clean(&out, what);
    out
}

/// Untrained tiny weights (fast enough for tests).
fn weights(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.safetensors");
    if !path.exists() {
        let mut a = os(&["init", "--preset", "tiny", "-o"]);
        a.push(path.clone().into());
        let out = run("init", a);
        assert!(out.status.success());
    }
    path
}

/// The DAVIS346 recording the README runs, bundled in the repository.
fn demo_recording() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/recordings/davis346_dvs_ros1.mcap")
}

fn damaged_recordings() -> Vec<PathBuf> {
    let mut found = Vec::new();
    for dir in [
        shared_dir().join("fixtures"),
        shared_dir().join("fixtures/formats"),
    ] {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("damaged_") || name.starts_with("error_") {
                found.push(e.path());
            }
        }
    }
    found.sort();
    found
}

/// Every damaged fixture through `info`, `infer` (MCAP with side-by-side previews, and a
/// folder), `eval --target` and `train`.
#[test]
fn every_damaged_fixture_through_every_command_is_an_error_or_a_recovery() {
    let files = damaged_recordings();
    if files.is_empty() {
        eprintln!("no shared fixtures found; set EREFORMER_SHARED");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path());
    // A prediction to evaluate against each damaged target.
    let pred = dir.path().join("pred.mcap");
    let demo = shared_dir().join("fixtures/davis346_dvs_ros1.mcap");
    let mut a = os(&["infer"]);
    a.extend([
        demo.clone().into(),
        "-o".into(),
        pred.clone().into(),
        "--weights".into(),
    ]);
    a.push(w.clone().into());
    a.extend(os(&["--crop", "0..64,0..96", "--max-bins", "2", "--quiet"]));
    assert!(run("infer demo", a).status.success());
    for (k, f) in files.iter().enumerate() {
        let name = f.display().to_string();
        let mut a = os(&["info", "--json"]);
        a.push(f.clone().into());
        run(&format!("info {name}"), a);

        let out_mcap = dir.path().join(format!("out{k}.mcap"));
        let mut a = os(&["infer"]);
        a.extend([
            f.clone().into(),
            "-o".into(),
            out_mcap.into(),
            "--weights".into(),
        ]);
        a.push(w.clone().into());
        a.extend(os(&[
            "--preview",
            "--side-by-side",
            "--max-bins",
            "3",
            "--sensor-size",
            "640x480",
            "--quiet",
        ]));
        run(&format!("infer --side-by-side {name}"), a);

        let out_dir = dir.path().join(format!("out{k}"));
        let mut a = os(&["infer"]);
        a.extend([
            f.clone().into(),
            "-o".into(),
            out_dir.into(),
            "--weights".into(),
        ]);
        a.push(w.clone().into());
        a.extend(os(&[
            "--format",
            "npy",
            "--max-bins",
            "3",
            "--lenient",
            "--quiet",
        ]));
        run(&format!("infer --lenient {name}"), a);

        let mut a = os(&["eval", "--pred"]);
        a.extend([pred.clone().into(), "--target".into(), f.clone().into()]);
        run(&format!("eval --target {name}"), a);

        let run_dir = dir.path().join(format!("train{k}"));
        let mut a = os(&["train"]);
        a.extend([f.clone().into(), "-o".into(), run_dir.into()]);
        a.extend(os(&[
            "--steps",
            "1",
            "--sequence-length",
            "2",
            "--batch-size",
            "1",
            "--crop-size",
            "32x32",
            "--quiet",
        ]));
        run(&format!("train {name}"), a);
    }
}

// ---- hostile files made here ----

/// A CDR `event_camera_msgs/msg/EventPacket` with EVT3 words.
fn evt3_packet(stamp_s: i32, width: u32, height: u32, words: &[u16]) -> Vec<u8> {
    let mut d = vec![0u8, 1, 0, 0];
    d.extend(stamp_s.to_le_bytes());
    d.extend(0u32.to_le_bytes());
    d.extend(4u32.to_le_bytes());
    d.extend(b"cam\0");
    d.extend(height.to_le_bytes());
    d.extend(width.to_le_bytes());
    d.extend(0u64.to_le_bytes());
    d.extend(0u64.to_le_bytes());
    d.extend(5u32.to_le_bytes());
    d.extend(b"evt3\0");
    d.push(0);
    d.extend([0, 0]);
    d.extend(((words.len() * 2) as u32).to_le_bytes());
    for w in words {
        d.extend(w.to_le_bytes());
    }
    d
}

/// An MCAP file (zstd chunks) of the given EventPackets on `/events`.
fn write_mcap(path: &Path, packets: &[Vec<u8>]) {
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(1 << 20))
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let schema = w
        .add_schema("event_camera_msgs/msg/EventPacket", "ros2msg", b"")
        .unwrap();
    let ch = w
        .add_channel(schema, "/events", "cdr", &BTreeMap::new())
        .unwrap();
    for (m, p) in packets.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: m as u32,
            log_time: m as u64 * 50_000_000,
            publish_time: m as u64 * 50_000_000,
        };
        w.write_to_known_channel(&header, p).unwrap();
    }
    w.finish().unwrap();
    std::fs::write(path, w.into_inner().into_inner()).unwrap();
}

/// Ordinary EVT3 events: a time, a row, then pixels of it, `n` times 1 ms apart.
fn plain_words(n: u16) -> Vec<u16> {
    let mut words = vec![0x8000, 0x6000];
    for i in 0..n {
        words.extend([0x6000 | i, 0x0000 | (i % 40), 0x2000 | (i % 60)]);
    }
    words
}

#[test]
fn a_header_claiming_a_huge_sensor_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path());
    let file = dir.path().join("huge_sensor.mcap");
    let packets: Vec<_> = (0..3)
        .map(|s| evt3_packet(s, 100_000, 100_000, &plain_words(100)))
        .collect();
    write_mcap(&file, &packets);
    for fmt in ["mcap", "npy"] {
        let out = dir.path().join(format!("depth-{fmt}"));
        let mut a = os(&["infer"]);
        a.extend([
            file.clone().into(),
            "-o".into(),
            out.clone().into(),
            "--weights".into(),
        ]);
        a.push(w.clone().into());
        a.extend(os(&["--format", fmt, "--quiet"]));
        let o = run("infer huge sensor", a);
        assert_eq!(o.status.code(), Some(1));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("100000x100000") && err.contains("limit"),
            "{err}"
        );
        assert!(!out.exists(), "no output for a job that never started");
    }
    // The same claim in the headers of a Prophesee RAW and a DAT file.
    let raw = dir.path().join("huge.raw");
    let mut bytes = b"% evt 3.0\n% format EVT3;height=100000;width=100000\n% end\n".to_vec();
    bytes.extend(plain_words(100).iter().flat_map(|w| w.to_le_bytes()));
    std::fs::write(&raw, bytes).unwrap();
    let dat = dir.path().join("huge.dat");
    let mut bytes =
        b"% Data file containing CD events.\n% Version 2\n% Height 100000\n% Width 100000\n"
            .to_vec();
    bytes.extend([0u8, 8]); // event type CD, 8-byte records
    for i in 0..100u32 {
        bytes.extend((i * 1000).to_le_bytes());
        bytes.extend(((1u32 << 28) | (i << 14) | i).to_le_bytes());
    }
    std::fs::write(&dat, bytes).unwrap();
    for f in [&raw, &dat] {
        let out = dir.path().join("depth-direct");
        let mut a = os(&["infer"]);
        a.extend([
            f.clone().into(),
            "-o".into(),
            out.clone().into(),
            "--weights".into(),
        ]);
        a.push(w.clone().into());
        a.push("--quiet".into());
        let o = run("infer huge sensor header", a);
        assert_eq!(o.status.code(), Some(1), "{}", f.display());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("100000x100000") && err.contains("limit"),
            "{err}"
        );
        assert!(!out.exists());
    }
    let mut a = os(&["info", "--json"]);
    a.push(file.into());
    let o = run("info huge sensor", a);
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(said.contains("100000x100000"), "{said}");
}

/// One message of 32 MiB of EVT3 vector words (a few KB compressed): some 100 M events at one
/// instant. It decodes batch by batch and the bin keeps at most `MAX_BIN_EVENTS`, counting the
/// rest, so the run stays far inside the limit.
#[test]
fn a_packet_of_hundreds_of_millions_of_events_runs_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path());
    let file = dir.path().join("vector_bomb.mcap");
    // VECT_BASE_X 0, VECT_12 with all bits: 12 events in 4 bytes, all inside a 64x48 sensor.
    let pairs = (32usize << 20) / 4;
    let mut words = Vec::with_capacity(3 + 2 * pairs);
    words.extend([0x8000u16, 0x6000, 0x0005]);
    for _ in 0..pairs {
        words.extend([0x3000u16, 0x4FFF]);
    }
    let mut tail = plain_words(200);
    tail[0] = 0x8001;
    let packets = vec![
        evt3_packet(1, 64, 48, &words),
        evt3_packet(2, 64, 48, &tail),
    ];
    write_mcap(&file, &packets);
    assert!(
        std::fs::metadata(&file).unwrap().len() < 1 << 20,
        "the bomb compresses"
    );
    let out = dir.path().join("depth.mcap");
    let mut a = os(&["infer"]);
    a.extend([
        file.clone().into(),
        "-o".into(),
        out.clone().into(),
        "--weights".into(),
    ]);
    a.push(w.into());
    a.extend(os(&["--json", "--quiet"]));
    let o = run("infer vector bomb", a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["complete"], true);
    let events = summary["events"].as_u64().unwrap();
    let dropped = summary["dropped_other"].as_u64().unwrap();
    assert_eq!(events + dropped, pairs as u64 * 12 + 200, "{summary}");
    assert!(dropped > 0 && events >= 1 << 24, "{summary}");
    assert!(out.exists());
}

/// Offsets of the Chunk records of an MCAP file (a walk of its top-level records).
fn chunk_offsets(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut at = 8;
    let mut chunks = Vec::new();
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            chunks.push((at, len));
        }
        if op == 0x02 {
            break; // footer
        }
        at += 9 + len;
    }
    chunks
}

/// The README's DAVIS346 recording with the chunk two thirds of the way in corrupted.
fn damaged_demo(dir: &Path) -> PathBuf {
    let mut bytes = std::fs::read(demo_recording()).unwrap();
    let chunks = chunk_offsets(&bytes);
    assert!(chunks.len() >= 3, "{} chunks", chunks.len());
    let (at, len) = chunks[chunks.len() * 2 / 3];
    let middle = at + 9 + len / 2;
    for b in &mut bytes[middle..middle + 64] {
        *b ^= 0xA5;
    }
    let path = dir.join("davis346_damaged.mcap");
    std::fs::write(&path, bytes).unwrap();
    path
}

fn ereformer_depth_metadata(path: &Path) -> BTreeMap<String, String> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == "ereformer_depth")
        .expect("ereformer_depth metadata");
    mcap::read::metadata(&bytes, index).unwrap().metadata
}

#[test]
fn an_error_midway_keeps_the_finished_bins_marked_incomplete() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights(dir.path());
    let damaged = damaged_demo(dir.path());
    let crop = ["--crop", "0..64,0..96", "--quiet"];

    // MCAP: the bins before the damage, `complete` false and the error in the metadata.
    let out = dir.path().join("depth.mcap");
    let mut a = os(&["infer"]);
    a.extend([
        damaged.clone().into(),
        "-o".into(),
        out.clone().into(),
        "--weights".into(),
    ]);
    a.push(w.clone().into());
    a.extend(os(&crop));
    a.push("--json".into());
    let o = run("infer damaged demo", a);
    assert_eq!(o.status.code(), Some(1));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["complete"], false, "{summary}");
    let error = summary["error"].as_str().unwrap().to_owned();
    let bins = summary["bins"].as_u64().unwrap();
    assert!(bins >= 5 && bins < 20, "{bins} bins kept of 20");
    assert!(String::from_utf8_lossy(&o.stderr).contains("marked incomplete"));
    let meta = ereformer_depth_metadata(&out);
    assert_eq!(meta["complete"], "false");
    assert_eq!(meta["error"], error);
    assert_eq!(meta["frames"], bins.to_string());

    // The whole recording gives `complete` true.
    let whole = dir.path().join("whole.mcap");
    let mut a = os(&["infer"]);
    a.push(demo_recording().into());
    a.extend([
        "-o".into(),
        whole.clone().into(),
        "--weights".into(),
        w.clone().into(),
    ]);
    a.extend(os(&crop));
    assert!(run("infer demo", a).status.success());
    assert_eq!(ereformer_depth_metadata(&whole)["complete"], "true");
    assert!(!ereformer_depth_metadata(&whole).contains_key("error"));

    // A folder: the maps, timestamps and an INCOMPLETE marker holding the error.
    let folder = dir.path().join("depth-npy");
    let mut a = os(&["infer"]);
    a.extend([
        damaged.clone().into(),
        "-o".into(),
        folder.clone().into(),
        "--weights".into(),
    ]);
    a.push(w.clone().into());
    a.extend(os(&crop));
    a.extend(os(&["--format", "npy"]));
    assert_eq!(run("infer damaged demo npy", a).status.code(), Some(1));
    let marker = std::fs::read_to_string(folder.join("INCOMPLETE")).unwrap();
    assert!(marker.contains(&error), "{marker}");
    let maps = std::fs::read_dir(&folder)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "npy")
        })
        .count();
    assert_eq!(maps as u64, bins);

    // A batch: the damaged stream fails alone, the other completes.
    let batch = dir.path().join("batch");
    let mut a = os(&["infer"]);
    a.push(damaged.clone().into());
    a.push(demo_recording().into());
    a.extend([
        "-o".into(),
        batch.clone().into(),
        "--weights".into(),
        w.into(),
    ]);
    a.extend(os(&crop));
    a.extend(os(&["--format", "mcap"]));
    a.push("--json".into());
    let o = run("infer batch with a damaged stream", a);
    assert_eq!(o.status.code(), Some(1));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["complete"], false);
    let streams = summary["streams"].as_array().unwrap();
    assert_eq!(streams[0]["complete"], false);
    assert_eq!(streams[0]["bins"].as_u64().unwrap(), bins);
    assert_eq!(streams[1]["complete"], true);
    assert_eq!(streams[1]["bins"], 20);
    let good = ereformer_depth_metadata(&batch.join("davis346_dvs_ros1.mcap"));
    assert_eq!(good["complete"], "true");
    assert_eq!(
        ereformer_depth_metadata(&batch.join("davis346_damaged.mcap"))["complete"],
        "false"
    );
}
