//! The simulator end to end: its files are deterministic, their events look like a sensor's,
//! and the project's own readers take them (EventReader, `info`, the evaluator's depth scan).

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::AtomicBool;

use ereformer_core::eval::inputs::{evaluate_mcaps, scan_depth_topic, McapPairing};
use ereformer_core::eval::{EvalConfig, Metric};
use ereformer_core::events::{file_info, Event, EventReader, InfoOptions, ReaderOptions};
use ereformer_core::sim::{simulate, simulate_sequences, RosProfile, SimConfig, SimError};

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

fn run(config: &SimConfig, path: &Path) -> ereformer_core::sim::SimSummary {
    simulate(config, path, false, &mut |_| {}, &AtomicBool::new(false)).unwrap()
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
    let s = simulate_sequences(
        &config,
        &out,
        2,
        false,
        &mut |_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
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
