//! Binning invariants on random streams (representations §2): every event is accounted for exactly
//! once, bins are consecutive, duration and stamp bins hold only events inside `[start, end)`, and
//! no input makes the binner panic.

use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
use ereformer_core::events::Event;
use proptest::prelude::*;

fn stream() -> impl Strategy<Value = Vec<Event>> {
    // Mostly small forward steps, some backward steps and long gaps.
    let step = prop_oneof![
        8 => 0i64..20_000,
        1 => -2_000_000i64..0,
        1 => 0i64..3_000_000,
    ];
    proptest::collection::vec((step, 0u16..12, 0u16..10, 0u8..2), 0..400).prop_map(|v| {
        let mut t = 1_000_000_000i64;
        v.into_iter()
            .map(|(dt, x, y, p)| {
                t += dt;
                Event { t, x, y, p }
            })
            .collect()
    })
}

fn mode() -> impl Strategy<Value = BinningMode> {
    prop_oneof![
        (1i64..200_000).prop_map(|us| BinningMode::Duration { us }),
        (1usize..50).prop_map(|n| BinningMode::Count { n }),
        proptest::collection::vec(1i64..300_000, 0..30).prop_map(|d| {
            let mut s = 1_000_000_000i64;
            BinningMode::Stamps(
                d.into_iter()
                    .map(|x| {
                        s += x;
                        s
                    })
                    .collect(),
            )
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn every_event_is_accounted_for(events in stream(), mode in mode(),
                                    start in proptest::option::of(999_000_000i64..1_001_000_000)) {
        let n = events.len() as u64;
        let mut cfg = BinningConfig::new(mode.clone(), (10, 8));
        cfg.start_us = start;
        let mut binner = Binner::from_events(events, cfg).unwrap();

        let mut binned = 0u64;
        let mut first = true;
        for (index, bin) in binner.by_ref().enumerate() {
            let bin = bin.unwrap();
            prop_assert_eq!(bin.index, index as u64);
            if first {
                prop_assert!(bin.reset, "a reset comes before the first bin");
                first = false;
            }
            binned += bin.events.len() as u64;
            if !matches!(mode, BinningMode::Count { .. }) {
                for e in &bin.events {
                    prop_assert!(bin.start_us <= e.t && e.t < bin.end_us.max(bin.start_us + 1) || bin.start_us == bin.end_us,
                        "event {} outside [{}, {})", e.t, bin.start_us, bin.end_us);
                }
            } else if let BinningMode::Count { n } = mode {
                prop_assert!(bin.events.len() <= n && !bin.events.is_empty());
            }
            prop_assert!(bin.events.iter().all(|e| e.x < 10 && e.y < 8));
        }
        let s = binner.stats();
        prop_assert_eq!(s.accepted, binned);
        prop_assert_eq!(s.accepted + s.dropped_out_of_bounds + s.dropped_backwards
            + s.dropped_before_start + s.dropped_after_end + s.unbinned_after_last_stamp
            + s.dropped_over_capacity, n);
    }
}
