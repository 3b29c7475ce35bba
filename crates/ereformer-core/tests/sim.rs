//! The simulator end to end: its files are deterministic, their events look like a sensor's,
//! and the project's own readers take them (EventReader, `info`, the evaluator's depth scan).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::AtomicBool;

use ereformer_core::eval::inputs::{evaluate_mcaps, scan_depth_topic, McapPairing};
use ereformer_core::eval::{EvalConfig, Metric};
use ereformer_core::events::{file_info, Event, EventReader, InfoOptions, ReaderOptions};
use ereformer_core::sim::{
    simulate, simulate_sequences, RosProfile, SceneKind, SimConfig, SimError, SimSummary,
};

fn tiny(seed: u64) -> SimConfig {
    let mut c = SimConfig {
        seed,
        duration_s: 0.3,
        ..SimConfig::default()
    };
    c.camera.width = 48;
    c.camera.height = 36;
    c.sensor.refractory_us = 200;
    c
}

fn run(config: &SimConfig, path: &Path) -> SimSummary {
    simulate(config, path, false, &mut |_| {}, &AtomicBool::new(false)).unwrap()
}

fn run_set(config: &SimConfig, dir: &Path, count: usize) -> Vec<SimSummary> {
    simulate_sequences(
        config,
        dir,
        count,
        false,
        &mut |_| {},
        &AtomicBool::new(false),
    )
    .unwrap()
}

fn read_events(path: &Path) -> (Vec<Event>, (u32, u32)) {
    let mut reader = EventReader::open(path, ReaderOptions::default()).unwrap();
    let size = reader.sensor_size().unwrap().unwrap();
    let mut events = Vec::new();
    for batch in &mut reader {
        events.extend(batch.unwrap().events);
    }
    (events, size)
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.mcap"),
        dir.path().join("b.mcap"),
        dir.path().join("c.mcap"),
    );
    run(&tiny(5), &a);
    run(&tiny(5), &b);
    run(&tiny(6), &c);
    let (a, b, c) = (
        std::fs::read(a).unwrap(),
        std::fs::read(b).unwrap(),
        std::fs::read(c).unwrap(),
    );
    assert!(a == b, "same seed, different bytes");
    assert!(a != c, "different seeds, same bytes");
}

#[test]
fn events_look_like_a_sensor_and_readers_accept_them() {
    for profile in [RosProfile::Ros1, RosProfile::Ros2] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("seq.mcap");
        let mut config = tiny(3);
        config.recording.profile = profile;
        let summary = run(&config, &path);
        assert_eq!(summary.depth_frames, 7, "0, 50, ..., 300 ms");
        assert!(!summary.interrupted);

        let (events, size) = read_events(&path);
        assert_eq!(size, (48, 36));
        assert_eq!(events.len() as u64, summary.events);
        assert!(
            summary.events > 1000,
            "{profile:?}: only {} events",
            summary.events
        );
        let on = events.iter().filter(|e| e.p == 1).count();
        assert!(
            on > events.len() / 10 && on < events.len() * 9 / 10,
            "{on} of {} ON",
            events.len()
        );
        assert!(
            events.windows(2).all(|w| w[0].t <= w[1].t),
            "times must not go back"
        );
        assert!(events.iter().all(|e| e.x < 48 && e.y < 36));
        let t0 = config.recording.start_time_ns as i64 / 1000;
        assert!(events[0].t > t0 && events.last().unwrap().t <= t0 + 300_000);
        // The refractory period holds for every pixel.
        let mut last: HashMap<(u16, u16), i64> = HashMap::new();
        for e in &events {
            if let Some(prev) = last.insert((e.x, e.y), e.t) {
                assert!(
                    e.t - prev >= 200,
                    "pixel ({}, {}) fired {} µs apart",
                    e.x,
                    e.y,
                    e.t - prev
                );
            }
        }

        // `ereformer info`'s report.
        let info = file_info(&path, &InfoOptions::default());
        assert!(info.error.is_none(), "{:?}", info.error);
        let topic = info
            .info
            .topics
            .iter()
            .find(|t| t.topic.as_deref() == Some("/davis/left/events"))
            .unwrap();
        let counts = topic.events.as_ref().unwrap();
        assert_eq!(counts.events, summary.events);
        assert_eq!((counts.width, counts.height), (Some(48), Some(36)));
        let names: Vec<_> = info
            .info
            .topics
            .iter()
            .filter_map(|t| t.topic.as_deref())
            .collect();
        for t in ["/davis/left/depth_image_raw", "/davis/left/pose"] {
            assert!(names.contains(&t), "{names:?}");
        }

        // The evaluator's depth scan finds MVSEC's topic at the 50 ms stamps; the ground
        // truth scores perfectly against itself (up to the f32 round trip through the
        // normalised log depth the evaluator works in).
        let depth = scan_depth_topic(&path, None).unwrap();
        assert_eq!(depth.topic, "/davis/left/depth_image_raw");
        let base = config.recording.start_time_ns;
        let want: Vec<u64> = (0..7).map(|k| base + k * 50_000_000).collect();
        assert_eq!(depth.stamps_ns, want);
        let e =
            evaluate_mcaps(&path, &path, &McapPairing::default(), EvalConfig::default()).unwrap();
        assert_eq!(e.paired, 7);
        let abs_rel = e.metrics.all.get(Metric::AbsRelDiff);
        assert!(abs_rel < 1e-4, "{:?}", e.metrics);
    }
}

#[test]
fn depth_is_metres_or_nan_and_noise_adds_events() {
    let dir = tempfile::tempdir().unwrap();
    let clean = dir.path().join("clean.mcap");
    let noisy = dir.path().join("noisy.mcap");
    let config = tiny(8);
    let a = run(&config, &clean);
    let mut with_noise = config.clone();
    with_noise.sensor.noise_hz = 20.0;
    with_noise.sensor.hot_pixels = 3;
    let b = run(&with_noise, &noisy);
    // 48·36 pixels at 20 Hz for 0.3 s ≈ 10 000 background events; the hot pixels add ~90.
    let extra = b.events as f64 - a.events as f64;
    assert!((7_000.0..13_000.0).contains(&extra), "{extra} extra events");

    // Depth values: finite z-depths of the street (ground 2 m below and beyond), or NaN sky.
    let bytes = std::fs::read(&clean).unwrap();
    let mut seen = 0;
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        if msg.channel.topic != "/davis/left/depth_image_raw" {
            continue;
        }
        let img = ereformer_core::depth::image_msg::decode_ros1(&msg.data).unwrap();
        let d = img.depth_metres().unwrap();
        assert_eq!(d.dim(), (36, 48));
        let finite: Vec<f32> = d.iter().copied().filter(|v| v.is_finite()).collect();
        assert!(finite.len() > d.len() / 3, "most of the view is geometry");
        assert!(finite.iter().all(|&v| v > 1.0), "nothing nearer than 1 m");
        assert!(d.iter().all(|v| v.is_nan() || v.is_finite()));
        seen += 1;
    }
    assert_eq!(seen, 7);
}

#[test]
fn sets_of_sequences_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("set");
    let mut config = tiny(10);
    config.duration_s = 0.1;
    let s = run_set(&config, &out, 2);
    assert_eq!(s.len(), 2);
    assert_eq!((s[0].seed, s[1].seed), (10, 11));
    assert!(out.join("seq_0000.mcap").is_file() && out.join("seq_0001.mcap").is_file());
    // Sequence 1 of the set is seed 11 alone.
    let alone = dir.path().join("alone.mcap");
    let mut eleven = config.clone();
    eleven.seed = 11;
    run(&eleven, &alone);
    assert_eq!(
        std::fs::read(&alone).unwrap(),
        std::fs::read(out.join("seq_0001.mcap")).unwrap()
    );
    // Existing outputs are kept without force; bad options are errors, not panics.
    let again = simulate(&config, &alone, false, &mut |_| {}, &AtomicBool::new(false));
    assert!(matches!(again, Err(SimError::Output(_))), "{again:?}");
    let mut bad = config.clone();
    bad.duration_s = -1.0;
    assert!(matches!(
        simulate(
            &bad,
            &dir.path().join("x.mcap"),
            false,
            &mut |_| {},
            &AtomicBool::new(false)
        ),
        Err(SimError::Config(_))
    ));
    assert!(!dir.path().join("x.mcap").exists());
}

/// FNV-1a over every message's topic, log time and payload: the data of a file, without its
/// metadata record.
fn messages_fingerprint(path: &Path) -> u64 {
    let bytes = std::fs::read(path).unwrap();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |b: &[u8]| {
        for &x in b {
            h = (h ^ x as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        eat(msg.channel.topic.as_bytes());
        eat(&msg.log_time.to_le_bytes());
        eat(&msg.data);
    }
    h
}

#[test]
fn street_data_is_what_it_was_before_rooms() {
    // The street's code path and its draws from the seed's stream are unchanged by the
    // indoor scenes: these are the counts and the message fingerprint of `tiny(5)` made by
    // the simulator before rooms existed (the metadata record gained a `scene` key).
    let dir = tempfile::tempdir().unwrap();
    let (default, street) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    let s = run(&tiny(5), &default);
    assert_eq!(
        (s.events, s.on, s.off, s.rendered_frames, s.event_messages),
        (6276, 2846, 3430, 61, 300)
    );
    assert_eq!(messages_fingerprint(&default), 0x96f5_18e8_c2b3_228b);
    assert_eq!(s.scene, SceneKind::Street);
    let mut explicit = tiny(5);
    explicit.scene_kind = SceneKind::Street;
    run(&explicit, &street);
    assert!(std::fs::read(&default).unwrap() == std::fs::read(&street).unwrap());
    // Options of the room do not touch a street.
    explicit.room.width_m = (5.0, 5.0);
    explicit.room.trajectory.speed = 1.1;
    run(&explicit, &dir.path().join("c.mcap"));
    assert_eq!(
        messages_fingerprint(&dir.path().join("c.mcap")),
        0x96f5_18e8_c2b3_228b
    );
}

fn tiny_room(seed: u64) -> SimConfig {
    SimConfig {
        scene_kind: SceneKind::Room,
        ..tiny(seed)
    }
}

fn metadata(path: &Path) -> BTreeMap<String, String> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == "ereformer_sim")
        .unwrap();
    mcap::read::metadata(&bytes, index).unwrap().metadata
}

#[test]
fn rooms_are_deterministic_and_recorded_as_rooms() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.mcap"),
        dir.path().join("b.mcap"),
        dir.path().join("c.mcap"),
    );
    let s = run(&tiny_room(5), &a);
    run(&tiny_room(5), &b);
    run(&tiny_room(6), &c);
    assert_eq!(s.scene, SceneKind::Room);
    assert!(s.events > 1000, "{} events", s.events);
    let (a_bytes, b_bytes, c_bytes) = (
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        std::fs::read(&c).unwrap(),
    );
    assert!(a_bytes == b_bytes, "same seed, different bytes");
    assert!(a_bytes != c_bytes, "different seeds, same bytes");
    // Not the street of the same seed.
    let street = dir.path().join("street.mcap");
    run(&tiny(5), &street);
    assert_ne!(messages_fingerprint(&a), messages_fingerprint(&street));

    let m = metadata(&a);
    assert_eq!(m["scene"], "room");
    let config: serde_json::Value = serde_json::from_str(&m["config"]).unwrap();
    assert_eq!(config["scene_kind"], "room");
    assert_eq!(config["room"]["trajectory"]["speed"], 0.8);
    assert_eq!(metadata(&street)["scene"], "street");
}

#[test]
fn mixed_sets_alternate_by_seed() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("set");
    let mut config = tiny(10);
    config.duration_s = 0.1;
    config.scene_kind = SceneKind::Mixed;
    let s = run_set(&config, &out, 3);
    let kinds: Vec<_> = s.iter().map(|s| s.scene).collect();
    assert_eq!(
        kinds,
        [SceneKind::Street, SceneKind::Room, SceneKind::Street]
    );
    for (i, kind) in ["street", "room", "street"].into_iter().enumerate() {
        let m = metadata(&out.join(format!("seq_{i:04}.mcap")));
        assert_eq!(m["scene"], kind);
        let c: serde_json::Value = serde_json::from_str(&m["config"]).unwrap();
        assert_eq!(
            c["scene_kind"], kind,
            "the file records its world, not `mixed`"
        );
    }
    // Sequence 1 made alone, as a room or as a mixed sequence of seed 11, is the same file.
    for kind in [SceneKind::Room, SceneKind::Mixed] {
        let alone = dir.path().join(format!("alone_{}.mcap", kind.as_str()));
        let mut eleven = config.clone();
        eleven.seed = 11;
        eleven.scene_kind = kind;
        run(&eleven, &alone);
        assert_eq!(
            messages_fingerprint(&alone),
            messages_fingerprint(&out.join("seq_0001.mcap"))
        );
    }
}

#[test]
fn bad_room_options_are_refused_only_where_a_room_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = tiny(2);
    config.room.ceiling_m = (1.5, 2.0);
    // A street does not build the room.
    run(&config, &dir.path().join("street.mcap"));
    for kind in [SceneKind::Room, SceneKind::Mixed] {
        config.scene_kind = kind;
        let path = dir.path().join("room.mcap");
        let r = simulate(&config, &path, false, &mut |_| {}, &AtomicBool::new(false));
        match r {
            Err(SimError::Config(m)) => assert!(m.contains("ceiling"), "{m}"),
            other => panic!("{other:?}"),
        }
        assert!(!path.exists());
    }
}
