//! Fixture tests: the values of `fixtures/formats/EXPECTED.json`, seeking, probing, and damaged
//! input.

use super::*;
use proptest::prelude::*;
use sha2::{Digest, Sha256};

/// A fixture of `shared/fixtures/formats`, or `None` (the test is skipped) where it is absent.
fn fixture(name: &str) -> Option<PathBuf> {
    let candidates = [
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/fixtures/formats"
        ))
        .join(name),
        PathBuf::from(std::env::var_os("EREFORMER_SHARED").unwrap_or_default())
            .join("fixtures/formats")
            .join(name),
    ];
    candidates.into_iter().find(|p| p.exists())
}

/// The statistics EXPECTED.json gives per stream.
#[derive(Debug, Default, PartialEq, Eq)]
struct Stats {
    events: u64,
    on: u64,
    first_t: i64,
    last_t: i64,
    sum_x: u64,
    sum_y: u64,
    sum_t: i128,
    sum_dt: i128,
    dropped: u64,
    sha256: String,
}

fn stats(stream: &mut dyn EventStream) -> Stats {
    let mut s = Stats::default();
    let mut sha = Sha256::new();
    let mut expected_index = 0;
    while let Some(b) = stream.next_batch().unwrap() {
        assert_eq!(b.message_index, expected_index);
        expected_index += 1;
        assert!(b.events.len() <= MAX_BATCH_EVENTS);
        assert!(b.triggers.is_empty());
        s.dropped += b.dropped;
        for e in &b.events {
            if s.events == 0 {
                s.first_t = e.t;
            }
            s.last_t = e.t;
            s.events += 1;
            s.on += u64::from(e.p);
            s.sum_x += u64::from(e.x);
            s.sum_y += u64::from(e.y);
            s.sum_t += i128::from(e.t);
            sha.update(e.t.to_le_bytes());
            sha.update(e.x.to_le_bytes());
            sha.update(e.y.to_le_bytes());
            sha.update([e.p]);
        }
    }
    s.sum_dt = s.sum_t - i128::from(s.first_t) * i128::from(s.events);
    s.sha256 = format!("{:x}", sha.finalize());
    s
}

fn all_events(stream: &mut dyn EventStream) -> Vec<Event> {
    let mut v = Vec::new();
    while let Some(b) = stream.next_batch().unwrap() {
        v.extend(b.events);
    }
    v
}

#[test]
fn dsec_events_match_expected() {
    let Some(path) = fixture("dsec_events.h5") else {
        return;
    };
    assert_eq!(probe(&path, None).unwrap(), Hdf5Layout::DsecEvents);
    let mut stream = open_events(&path, None).unwrap();
    let d = stream.description().clone();
    assert_eq!(d.format, "hdf5_dsec");
    assert_eq!((d.width, d.height), (None, None));
    assert_eq!(d.stream.as_deref(), Some("events"));
    let s = stats(stream.as_mut());
    assert_eq!(s.events, 82_469);
    assert_eq!(s.on, 41_439);
    assert_eq!(s.events - s.on, 41_030);
    assert_eq!(s.first_t, 14_224_870);
    assert_eq!(s.last_t, 15_476_187);
    assert_eq!(s.sum_x, 42_078_718);
    assert_eq!(s.sum_y, 31_656_267);
    assert_eq!(s.sum_t, 1_222_326_831_810);
    assert_eq!(s.sum_dt, 49_216_027_780);
    assert_eq!(s.dropped, 0);
    assert_eq!(
        s.sha256,
        "8721ec1753c3cb9aadb3db1287486f9c2dd97d3bb74d949ae83becce9b208c93"
    );
    assert!(stream.take_warnings().is_empty());
    let dsec = DsecStream::open(&path).unwrap();
    assert_eq!(dsec.t_offset(), 14_224_870);
    assert_eq!(dsec.len(), 82_469);
}

#[test]
fn dsec_seek_lands_on_the_first_event_at_or_after_the_time() {
    let Some(path) = fixture("dsec_events.h5") else {
        return;
    };
    let events = all_events(&mut DsecStream::open(&path).unwrap());
    let first = events[0].t;
    let last = events[events.len() - 1].t;
    let mid = events[events.len() / 2].t;
    let targets = [
        i64::MIN,
        first - 5_000,
        first,
        first + 1,
        first + 999,
        first + 1_000,
        mid,
        mid + 1,
        mid + 437,
        last - 1,
        last,
        last + 1,
        last + 10_000_000,
        i64::MAX,
    ];
    let mut stream = DsecStream::open(&path).unwrap();
    for &target in &targets {
        assert!(stream.seek_to_time(target).unwrap());
        let expected = events.iter().position(|e| e.t >= target);
        let got = stream.next_batch().unwrap();
        match expected {
            Some(i) => {
                let b = got.unwrap_or_else(|| panic!("seek to {target}: no batch"));
                assert_eq!(b.events[0], events[i], "seek to {target}");
                let n = b.events.len().min(events.len() - i);
                assert_eq!(&b.events[..n], &events[i..i + n], "seek to {target}");
            }
            None => assert!(got.is_none(), "seek to {target} past the end"),
        }
    }
}

#[test]
fn mvsec_style_matches_expected() {
    let Some(path) = fixture("mvsec_style.hdf5") else {
        return;
    };
    assert_eq!(
        probe(&path, None).unwrap(),
        Hdf5Layout::MvsecEvents {
            camera: "davis/left".into()
        }
    );
    let mut stream = open_events(&path, None).unwrap();
    let d = stream.description().clone();
    assert_eq!(d.format, "hdf5_mvsec");
    assert_eq!((d.width, d.height), (None, None));
    assert_eq!(d.stream.as_deref(), Some("davis/left/events"));
    // No time index: seeking is declined and changes nothing.
    assert!(!stream.seek_to_time(0).unwrap());
    let s = stats(stream.as_mut());
    assert_eq!(s.events, 6_571);
    assert_eq!(s.on, 2_534);
    assert_eq!(s.first_t, 1_744_227_144_732_712);
    assert_eq!(s.last_t, 1_744_227_144_742_707);
    assert_eq!(s.sum_x, 1_364_391);
    assert_eq!(s.sum_y, 1_078_241);
    assert_eq!(s.sum_t, 11_461_316_568_071_421_219);
    assert_eq!(s.sum_dt, 32_770_667);
    assert_eq!(s.dropped, 0);
    assert_eq!(
        s.sha256,
        "0c39daed5325dd7d13643b8f5969142afde2999353818c8c64a7e353ced1a11a"
    );
}

#[test]
fn mvsec_sim_data_matches_expected() {
    let Some(path) = fixture("mvsec_sim_data.hdf5") else {
        return;
    };
    let mut stream = MvsecStream::open(&path, Some("/davis/left/events")).unwrap();
    assert_eq!(stream.len(), 152_932);
    let s = stats(&mut stream);
    assert_eq!(s.events, 152_932);
    assert_eq!(s.on, 67_962);
    assert_eq!(s.first_t, 1_600_000_000_000_378);
    assert_eq!(s.last_t, 1_600_000_000_999_994);
    assert_eq!(s.sum_x, 11_704_079);
    assert_eq!(s.sum_y, 7_932_840);
    assert_eq!(s.sum_t, 244_691_200_058_874_908_734);
    assert_eq!(s.sum_dt, 58_817_100_438);
    assert_eq!(
        s.sha256,
        "b7353771f6a936705c33f88e6241670db1dd14fd6d6bb2e910157c89700df4c6"
    );
}

#[test]
fn mvsec_depth_matches_expected() {
    let Some(path) = fixture("mvsec_sim_gt.hdf5") else {
        return;
    };
    assert_eq!(
        probe(&path, None).unwrap(),
        Hdf5Layout::MvsecDepth {
            camera: "davis/left".into()
        }
    );
    let depth = MvsecDepth::open(&path, None).unwrap();
    assert_eq!(depth.len(), 21);
    assert_eq!(depth.dims(), (96, 128));
    assert_eq!(depth.camera(), "davis/left");
    let stamps = depth.stamps_ns();
    assert_eq!(stamps.len(), 21);
    // EXPECTED.json gives the stamps in µs.
    assert_eq!((stamps[0] + 500) / 1000, 1_600_000_000_000_000);
    assert_eq!((stamps[20] + 500) / 1000, 1_600_000_001_000_000);
    assert!(stamps.windows(2).all(|w| w[0] < w[1]));
    let mut nan = 0u64;
    let mut sum = 0f64;
    for i in 0..depth.len() {
        let map = depth.read(i).unwrap();
        assert_eq!(map.dim(), (96, 128));
        for &d in map.iter() {
            if d.is_nan() {
                nan += 1;
            } else {
                sum += f64::from(d);
            }
        }
    }
    assert_eq!(nan, 45_881);
    assert!((sum - 3_010_519.495_697_736_7).abs() < 1e-3, "sum {sum}");
    let err = depth.read(21).unwrap_err();
    assert_eq!(err.kind(), "depth_index_out_of_range");
    // The events are in the _data file, not here.
    let err = open_events(&path, None).err().unwrap();
    assert_eq!(err.kind(), "no_event_stream");
}

#[test]
fn a_missing_camera_lists_the_ones_there() {
    let Some(path) = fixture("mvsec_style.hdf5") else {
        return;
    };
    let err = probe(&path, Some("davis/right")).unwrap_err();
    assert_eq!(err.kind(), "topic_not_found");
    assert!(err.to_string().contains("davis/left"), "{err}");
    let Some(gt) = fixture("mvsec_sim_gt.hdf5") else {
        return;
    };
    let err = MvsecDepth::open(&gt, Some("davis/right")).err().unwrap();
    assert_eq!(err.kind(), "unknown_hdf5_layout");
    assert!(
        err.to_string().contains("davis/left/depth_image_raw"),
        "{err}"
    );
}

#[test]
fn an_unknown_layout_lists_the_datasets() {
    let Some(path) = fixture("mvsec_style.hdf5") else {
        return;
    };
    // Rename the group `davis` to `xavis` in the name heap: the file stays valid HDF5.
    let mut bytes = std::fs::read(&path).unwrap();
    let mut renamed = 0;
    for i in 0..bytes.len().saturating_sub(6) {
        if &bytes[i..i + 6] == b"davis\0" {
            bytes[i] = b'x';
            renamed += 1;
        }
    }
    assert!(renamed > 0);
    let h5 = H5::from_bytes(&bytes).unwrap();
    let err = h5.probe(None).unwrap_err();
    assert_eq!(err.kind(), "unknown_hdf5_layout", "{err}");
    assert!(err.to_string().contains("xavis/left/events"), "{err}");
}

#[test]
fn dsec_stream_option_must_name_events() {
    let Some(path) = fixture("dsec_events.h5") else {
        return;
    };
    assert!(open_events(&path, Some("/events")).is_ok());
    let err = open_events(&path, Some("davis/left")).err().unwrap();
    assert_eq!(err.kind(), "topic_not_found");
}

#[test]
fn not_hdf5_is_a_format_error() {
    let err = decode_bytes(b"not an hdf5 file at all, just text").unwrap_err();
    assert_eq!(err.kind(), "not_hdf5", "{err}");
    let Some(path) = fixture("evt3_vga.raw") else {
        return;
    };
    assert_eq!(probe(&path, None).unwrap_err().kind(), "not_hdf5");
}

#[test]
fn sniff_finds_the_signature_at_0_and_behind_a_user_block() {
    assert!(sniff(SIGNATURE));
    let mut head = vec![0u8; 4096];
    assert!(!sniff(&head));
    head[512..520].copy_from_slice(SIGNATURE);
    assert!(sniff(&head));
    head[512] = 0;
    head[2048..2056].copy_from_slice(SIGNATURE);
    assert!(sniff(&head));
    // Only at 0 and the powers of two from 512.
    let mut odd = vec![0u8; 4096];
    odd[700..708].copy_from_slice(SIGNATURE);
    assert!(!sniff(&odd));
    assert!(!sniff(&SIGNATURE[..7]));
    let Some(path) = fixture("dsec_events.h5") else {
        return;
    };
    assert!(sniff(&std::fs::read(path).unwrap()[..16]));
}

#[test]
fn in_memory_decoding_agrees_with_the_files() {
    for (name, events, maps) in [
        ("dsec_events.h5", 82_469, 0),
        ("mvsec_style.hdf5", 6_571, 0),
        ("mvsec_sim_data.hdf5", 152_932, 0),
        ("mvsec_sim_gt.hdf5", 0, 21),
    ] {
        let Some(path) = fixture(name) else { return };
        let s = decode_bytes(&std::fs::read(path).unwrap()).unwrap();
        assert_eq!((s.events, s.maps, s.dropped), (events, maps, 0), "{name}");
    }
}

/// Files with other chunk indexes (HDF5 1.10's fixed and extensible arrays, version-2
/// B-trees) and contiguous DSEC datasets are read through hyperslabs: the same events.
#[test]
fn the_hyperslab_paths_agree_with_the_direct_ones() {
    if let Some(path) = fixture("dsec_events.h5") {
        let direct = all_events(&mut DsecStream::open(&path).unwrap());
        let mut s = DsecStream::open(&path).unwrap();
        for c in [&mut s.x, &mut s.y, &mut s.p, &mut s.t] {
            assert!(c.index.is_some(), "{}: h5py's v1 B-tree index", c.name);
            c.index = None;
        }
        assert_eq!(all_events(&mut s), direct);
    }
    for name in ["mvsec_sim_data.hdf5", "mvsec_style.hdf5"] {
        let Some(path) = fixture(name) else { continue };
        let direct = all_events(&mut MvsecStream::open(&path, None).unwrap());
        let mut s = MvsecStream::open(&path, None).unwrap();
        assert!(s.index.is_some() || s.contiguous.is_some(), "{name}");
        s.index = None;
        s.contiguous = None;
        assert_eq!(all_events(&mut s), direct, "{name}");
    }
}

#[test]
fn seconds_to_us_rounds_ties_to_even() {
    assert_eq!(seconds_to_us(1.5e-6), Some(2));
    assert_eq!(seconds_to_us(2.5e-6), Some(2));
    assert_eq!(seconds_to_us(-2.5e-6), Some(-2));
    assert_eq!(
        seconds_to_us(1_744_227_144.732_712),
        Some(1_744_227_144_732_712)
    );
    // Past 2^51 µs the slow path rounds.
    assert_eq!(seconds_to_us(4e9), Some(4_000_000_000_000_000));
    assert_eq!(seconds_to_us(f64::NAN), None);
    assert_eq!(seconds_to_us(f64::INFINITY), None);
    assert_eq!(seconds_to_us(1e13), None);
    assert_eq!(coordinate(3.0), Some(3));
    assert_eq!(coordinate(65_535.0), Some(65_535));
    for bad in [-1.0, 0.5, 65_536.0, f64::NAN, f64::INFINITY] {
        assert_eq!(coordinate(bad), None, "{bad}");
    }
}

fn fixture_bytes(name: &str) -> Option<Vec<u8>> {
    fixture(name).map(|p| std::fs::read(p).unwrap())
}

const FIXTURES: [&str; 4] = [
    "dsec_events.h5",
    "mvsec_style.hdf5",
    "mvsec_sim_data.hdf5",
    "mvsec_sim_gt.hdf5",
];

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn mutated_fixtures_never_panic(
        which in 0usize..4,
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..12),
    ) {
        let Some(mut bytes) = fixture_bytes(FIXTURES[which]) else { return Ok(()) };
        for (at, value) in edits {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        let _ = decode_bytes(&bytes);
    }

    #[test]
    fn mutated_metadata_never_panics(
        which in 0usize..4,
        edits in proptest::collection::vec((0usize..4096, any::<u8>()), 1..8),
    ) {
        // The superblock, root group and object headers sit in the first few KiB.
        let Some(mut bytes) = fixture_bytes(FIXTURES[which]) else { return Ok(()) };
        for (at, value) in edits {
            let i = at % bytes.len();
            bytes[i] = value;
        }
        let _ = decode_bytes(&bytes);
    }

    #[test]
    fn truncated_fixtures_never_panic(which in 0usize..4, cut in any::<prop::sample::Index>()) {
        let Some(bytes) = fixture_bytes(FIXTURES[which]) else { return Ok(()) };
        let n = cut.index(bytes.len());
        let _ = decode_bytes(&bytes[..n]);
    }

    #[test]
    fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut with_signature = SIGNATURE.to_vec();
        with_signature.extend_from_slice(&data);
        let _ = decode_bytes(&with_signature);
        let _ = decode_bytes(&data);
    }
}
