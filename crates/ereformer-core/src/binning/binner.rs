//! The streaming binner (representations §2.1: the common rules 1–5; representations §2.2: the
//! three modes).

use super::bin::Bin;
use super::config::{BinningConfig, BinningMode};
use super::error::BinningError;
use crate::events::{Event, EventBatch, EventsError};

/// Totals over the whole stream (the per-bin counters only cover their bin).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BinnerStats {
    pub bins: u64,
    pub accepted: u64,
    pub resets: u64,
    pub dropped_out_of_bounds: u64,
    pub dropped_backwards: u64,
    pub dropped_before_start: u64,
    pub dropped_after_end: u64,
    pub unbinned_after_last_stamp: u64,
    pub dropped_over_capacity: u64,
}

/// The most events one bin holds ([`Bin::events`], 16 bytes each: 256 MiB). No camera fills a
/// bin that far (16.8 M events in 50 ms is 335 Mev/s, sustained), but a few kilobytes of
/// compressed EVT3 vectors can claim hundreds of millions of events at one instant: beyond
/// this the bin's events are counted in [`Bin::dropped_over_capacity`], not stored.
pub const MAX_BIN_EVENTS: usize = 1 << 24;

#[derive(Debug, Default)]
struct Counters {
    oob: u64,
    backwards: u64,
    before_start: u64,
    after_end: u64,
    unbinned: u64,
    over_capacity: u64,
}

#[derive(Debug)]
struct OpenBin {
    /// Grid index (duration) or stamp index (stamps).
    k: u64,
    start: i64,
    end: i64,
    reset: bool,
    events: Vec<Event>,
}

/// What offering one event to the state machine did.
enum Step {
    /// The event was used (accepted or counted).
    Consumed,
    /// The event was used and completed a bin.
    ConsumedEmit(Bin),
    /// A bin was closed first; offer the same event again.
    Emit(Bin),
}

/// Cuts a stream of event batches into [`Bin`]s.
///
/// ```
/// use ereformer_core::binning::{Binner, BinningConfig, BinningMode};
/// use ereformer_core::events::Event;
/// let events = (0..10).map(|i| Event { t: i * 20_000, x: 1, y: 1, p: 1 }).collect();
/// let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, (4, 4));
/// let bins: Vec<_> = Binner::from_events(events, cfg)?.collect::<Result<_, _>>()?;
/// assert_eq!(bins.len(), 4);
/// assert!(bins[0].reset && !bins[1].reset);
/// assert_eq!(bins[0].events.len(), 3);
/// # Ok::<(), ereformer_core::binning::BinningError>(())
/// ```
pub struct Binner<I> {
    src: I,
    cfg: BinningConfig,
    stamps: Vec<i64>,
    batch: Vec<Event>,
    idx: usize,
    src_done: bool,
    finished: bool,
    origin: Option<i64>,
    start_used: bool,
    open: Option<OpenBin>,
    /// Stamps mode: every stamp has had its bin.
    stamps_exhausted: bool,
    t_max: Option<i64>,
    t_prev: Option<i64>,
    pending_reset: bool,
    /// Stamps mode: a gap asks for a reset before the bin containing this time.
    reset_for_t: Option<i64>,
    counters: Counters,
    stats: BinnerStats,
    next_index: u64,
}

type BatchResult = Result<EventBatch, EventsError>;

impl Binner<std::vec::IntoIter<BatchResult>> {
    /// A binner over events already in memory (tests, bindings).
    pub fn from_events(events: Vec<Event>, cfg: BinningConfig) -> Result<Self, BinningError> {
        let batch = EventBatch {
            events,
            ..Default::default()
        };
        Binner::new(vec![Ok(batch)].into_iter(), cfg)
    }
}

impl Binner<std::iter::Empty<BatchResult>> {
    /// A binner without a source, fed by [`Binner::push_events`] and closed by [`Binner::finish`]
    /// (live streams, bindings). It cuts the same bins as the iterator over the same events,
    /// however they are split into pushes.
    pub fn push_mode(cfg: BinningConfig) -> Result<Self, BinningError> {
        Binner::new(std::iter::empty(), cfg)
    }
}

impl<I> Binner<I> {
    /// Checks the configuration (durations and counts > 0, stamps strictly increasing).
    pub fn new(src: I, cfg: BinningConfig) -> Result<Self, BinningError> {
        let mut stamps = Vec::new();
        match &cfg.mode {
            BinningMode::Duration { us } if *us <= 0 => {
                return Err(BinningError::Config(format!(
                    "duration must be > 0 µs, got {us}"
                )))
            }
            BinningMode::Count { n } if *n == 0 => {
                return Err(BinningError::Config("event count must be > 0".into()))
            }
            BinningMode::Count { n } if *n > MAX_BIN_EVENTS => {
                return Err(BinningError::Config(format!(
                    "event count {n} is more than a bin holds ({MAX_BIN_EVENTS})"
                )))
            }
            BinningMode::Stamps(s) => {
                for (i, w) in s.windows(2).enumerate() {
                    if w[1] <= w[0] {
                        return Err(BinningError::StampsNotIncreasing {
                            index: i + 1,
                            value: w[1],
                            previous: w[0],
                        });
                    }
                }
                stamps = s.clone();
            }
            _ => {}
        }
        if cfg.backward_reset_us < 0 || cfg.reset_gap_us < 0 {
            return Err(BinningError::Config(
                "backward_reset_us and reset_gap_us must be >= 0".into(),
            ));
        }
        Ok(Self {
            src,
            stamps_exhausted: matches!(cfg.mode, BinningMode::Stamps(ref s) if s.is_empty()),
            cfg,
            stamps,
            batch: Vec::new(),
            idx: 0,
            src_done: false,
            finished: false,
            origin: None,
            start_used: false,
            open: None,
            t_max: None,
            t_prev: None,
            pending_reset: true,
            reset_for_t: None,
            counters: Counters::default(),
            stats: BinnerStats::default(),
            next_index: 0,
        })
    }

    pub fn config(&self) -> &BinningConfig {
        &self.cfg
    }

    /// Totals so far.
    pub fn stats(&self) -> BinnerStats {
        self.stats
    }

    /// The event source (to read its own statistics during or after a run).
    pub fn source(&self) -> &I {
        &self.src
    }

    pub fn source_mut(&mut self) -> &mut I {
        &mut self.src
    }

    fn open_bin(&mut self, k: u64, start: i64, end: i64) -> OpenBin {
        let gap_reset = self.reset_for_t.is_some_and(|t| start <= t && t < end);
        if gap_reset {
            self.reset_for_t = None;
        }
        let reset = std::mem::take(&mut self.pending_reset) || gap_reset;
        OpenBin {
            k,
            start,
            end,
            reset,
            events: Vec::new(),
        }
    }

    fn close(&mut self, b: OpenBin) -> Bin {
        let c = std::mem::take(&mut self.counters);
        let t_ref_us = match self.cfg.mode {
            BinningMode::Count { .. } => b.events.last().map(|e| e.t).unwrap_or(b.start),
            _ => b.end,
        };
        let (start_us, end_us) = match self.cfg.mode {
            BinningMode::Count { .. } => match (b.events.first(), b.events.last()) {
                (Some(f), Some(l)) => (f.t, l.t.saturating_add(1)),
                _ => (b.start, b.end),
            },
            _ => (b.start, b.end),
        };
        let bin = Bin {
            index: self.next_index,
            start_us,
            end_us,
            t_ref_us,
            events: b.events,
            reset: b.reset,
            dropped_out_of_bounds: c.oob,
            dropped_backwards: c.backwards,
            dropped_before_start: c.before_start,
            dropped_after_end: c.after_end,
            unbinned_after_last_stamp: c.unbinned,
            dropped_over_capacity: c.over_capacity,
        };
        self.next_index += 1;
        self.stats.bins += 1;
        if bin.reset {
            self.stats.resets += 1;
        }
        bin
    }

    fn restart_grid(&mut self) {
        self.origin = None;
        self.t_max = None;
        self.t_prev = None;
        self.pending_reset = true;
    }

    /// Rules 1–3, then the mode's placement.
    fn offer(&mut self, ev: Event) -> Step {
        let (w, h) = self.cfg.sensor;
        if ev.x as u32 >= w || ev.y as u32 >= h {
            self.counters.oob += 1;
            self.stats.dropped_out_of_bounds += 1;
            return Step::Consumed;
        }
        if self.cfg.start_us.is_some_and(|s| ev.t < s) {
            self.counters.before_start += 1;
            self.stats.dropped_before_start += 1;
            return Step::Consumed;
        }
        if self.cfg.end_us.is_some_and(|e| ev.t >= e) {
            self.counters.after_end += 1;
            self.stats.dropped_after_end += 1;
            return Step::Consumed;
        }
        let stamps_mode = matches!(self.cfg.mode, BinningMode::Stamps(_));
        if let Some(tm) = self.t_max {
            if ev.t < tm {
                let back = tm.saturating_sub(ev.t);
                if back <= self.cfg.backward_reset_us || stamps_mode {
                    // Stamps mode keeps its fixed grid: a clock restart cannot move it, so the
                    // event is dropped like a small backward step, and a reset is flagged.
                    if back > self.cfg.backward_reset_us {
                        self.pending_reset = true;
                    }
                    self.counters.backwards += 1;
                    self.stats.dropped_backwards += 1;
                    return Step::Consumed;
                }
                // Clock restart: close the open bin, reset, new origin at this event.
                let open = self.open.take();
                self.restart_grid();
                return match open {
                    Some(b) if !b.events.is_empty() || !self.is_count() => {
                        Step::Emit(self.close(b))
                    }
                    _ => self.accept(ev),
                };
            }
        }
        if let Some(tp) = self.t_prev {
            if ev.t.saturating_sub(tp) > self.cfg.reset_gap_us {
                if stamps_mode {
                    // The grid is fixed: only the reset, before the bin that contains t.
                    self.t_prev = None;
                    match &mut self.open {
                        Some(b) if ev.t < b.end => b.reset = true,
                        _ => self.reset_for_t = Some(ev.t),
                    }
                    return self.accept(ev);
                }
                // Emit the open bin (nominal end), skip the gap's empty bins, reset, re-origin.
                let open = self.open.take();
                self.restart_grid();
                return match open {
                    Some(b) if !b.events.is_empty() || !self.is_count() => {
                        Step::Emit(self.close(b))
                    }
                    _ => self.accept(ev),
                };
            }
        }
        self.accept(ev)
    }

    fn is_count(&self) -> bool {
        matches!(self.cfg.mode, BinningMode::Count { .. })
    }

    fn take_origin(&mut self, t: i64) -> i64 {
        // A given start is the origin of the first grid only; a restart re-origins at `t`.
        let o = if self.start_used {
            t
        } else {
            self.cfg.start_us.unwrap_or(t)
        };
        self.start_used = true;
        self.origin = Some(o);
        o
    }

    fn push(&mut self, ev: Event) {
        self.t_max = Some(self.t_max.map_or(ev.t, |m| m.max(ev.t)));
        self.t_prev = Some(ev.t);
        if let Some(b) = self.open.as_mut() {
            if b.events.len() >= MAX_BIN_EVENTS {
                self.counters.over_capacity += 1;
                self.stats.dropped_over_capacity += 1;
                return;
            }
            b.events.push(ev);
        }
        self.stats.accepted += 1;
    }

    fn accept(&mut self, ev: Event) -> Step {
        match self.cfg.mode.clone() {
            BinningMode::Duration { us: d } => {
                if self.origin.is_none() || self.open.is_none() {
                    let o = match self.origin {
                        Some(o) => o,
                        None => self.take_origin(ev.t),
                    };
                    let b = self.open_bin(0, o, o.saturating_add(d));
                    self.open = Some(b);
                }
                let (o, k) = match (self.origin, self.open.as_ref()) {
                    (Some(o), Some(b)) => (o, b.k),
                    _ => return Step::Consumed,
                };
                let kk = ev.t.saturating_sub(o).div_euclid(d) as u64;
                if kk <= k {
                    self.push(ev);
                    return Step::Consumed;
                }
                // Close this bin and open the next (possibly empty) one; the event waits.
                let start = o.saturating_add(((k + 1) as i64).saturating_mul(d));
                let next = self.open_bin(k + 1, start, start.saturating_add(d));
                let done = self.open.replace(next);
                match done {
                    Some(b) => Step::Emit(self.close(b)),
                    None => Step::Consumed,
                }
            }
            BinningMode::Count { n } => {
                if self.open.is_none() {
                    let b = self.open_bin(0, ev.t, ev.t.saturating_add(1));
                    self.open = Some(b);
                }
                self.push(ev);
                if self.open.as_ref().is_some_and(|b| b.events.len() >= n) {
                    if let Some(b) = self.open.take() {
                        return Step::ConsumedEmit(self.close(b));
                    }
                }
                Step::Consumed
            }
            BinningMode::Stamps(_) => {
                if self.stamps_exhausted {
                    self.counters.unbinned += 1;
                    self.stats.unbinned_after_last_stamp += 1;
                    return Step::Consumed;
                }
                if self.open.is_none() {
                    let o = self.take_origin(ev.t);
                    let s0 = self.stamps[0];
                    let b = self.open_bin(0, o.min(s0), s0);
                    self.open = Some(b);
                }
                let Some(k) = self.open.as_ref().map(|b| b.k as usize) else {
                    return Step::Consumed;
                };
                if ev.t < self.stamps[k] {
                    self.push(ev);
                    return Step::Consumed;
                }
                self.advance_stamp(k)
            }
        }
    }

    /// Stamps mode: closes bin `k` and opens `k + 1` (if there is a stamp for it).
    fn advance_stamp(&mut self, k: usize) -> Step {
        let done = self.open.take();
        if k + 1 < self.stamps.len() {
            let b = self.open_bin((k + 1) as u64, self.stamps[k], self.stamps[k + 1]);
            self.open = Some(b);
        } else {
            self.stamps_exhausted = true;
        }
        match done {
            Some(b) => Step::Emit(self.close(b)),
            None => Step::Consumed,
        }
    }

    /// Offers `events` (in arrival order) and appends the bins they complete to `out`. The bin
    /// still open stays open until later events or [`Binner::finish`] close it.
    pub fn push_events(&mut self, events: &[Event], out: &mut Vec<Bin>) {
        if self.finished {
            return;
        }
        for &ev in events {
            loop {
                match self.offer(ev) {
                    Step::Consumed => break,
                    Step::ConsumedEmit(b) => {
                        out.push(b);
                        break;
                    }
                    Step::Emit(b) => out.push(b),
                }
            }
        }
    }

    /// End of a pushed stream: appends the last bins (those the iterator gives at the end of
    /// its source) to `out`. Later pushes are ignored.
    pub fn finish(&mut self, out: &mut Vec<Bin>) {
        if self.finished {
            return;
        }
        while let Some(b) = self.finish_step() {
            out.push(b);
        }
        self.finished = true;
    }

    /// End of stream: the open bin (duration: with its nominal end; count: if not empty), and
    /// in stamps mode the remaining (empty) stamp windows.
    fn finish_step(&mut self) -> Option<Bin> {
        if let BinningMode::Stamps(_) = self.cfg.mode {
            if let Some(k) = self.open.as_ref().map(|b| b.k as usize) {
                if let Step::Emit(b) = self.advance_stamp(k) {
                    return Some(b);
                }
            }
            return None;
        }
        let b = self.open.take()?;
        if self.is_count() && b.events.is_empty() {
            return None;
        }
        Some(self.close(b))
    }
}

impl<I: Iterator<Item = BatchResult>> Iterator for Binner<I> {
    type Item = Result<Bin, BinningError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.finished {
                return None;
            }
            if self.idx >= self.batch.len() {
                if self.src_done {
                    let out = self.finish_step();
                    if out.is_none() {
                        self.finished = true;
                    }
                    return out.map(Ok);
                }
                match self.src.next() {
                    Some(Ok(b)) => {
                        // Events the decoder dropped as out of the message's sensor size.
                        self.counters.oob += b.dropped;
                        self.stats.dropped_out_of_bounds += b.dropped;
                        self.batch = b.events;
                        self.idx = 0;
                    }
                    Some(Err(e)) => {
                        self.finished = true;
                        return Some(Err(e.into()));
                    }
                    None => self.src_done = true,
                }
                continue;
            }
            let ev = self.batch[self.idx];
            match self.offer(ev) {
                Step::Consumed => self.idx += 1,
                Step::ConsumedEmit(b) => {
                    self.idx += 1;
                    return Some(Ok(b));
                }
                Step::Emit(b) => return Some(Ok(b)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(t: i64) -> Event {
        Event {
            t,
            x: 0,
            y: 0,
            p: 1,
        }
    }

    fn run(events: Vec<Event>, mode: BinningMode) -> Vec<Bin> {
        let cfg = BinningConfig::new(mode, (2, 2));
        Binner::from_events(events, cfg)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap()
    }

    #[test]
    fn duration_emits_empty_windows_and_partial_last() {
        let bins = run(
            vec![ev(0), ev(10), ev(160)],
            BinningMode::Duration { us: 50 },
        );
        let spans: Vec<_> = bins
            .iter()
            .map(|b| (b.start_us, b.end_us, b.events.len()))
            .collect();
        assert_eq!(
            spans,
            vec![(0, 50, 2), (50, 100, 0), (100, 150, 0), (150, 200, 1)]
        );
        assert!(bins[0].reset);
        assert!(bins[1..].iter().all(|b| !b.reset));
        assert_eq!(
            bins.iter().map(|b| b.index).collect::<Vec<_>>(),
            vec![0, 1, 2, 3]
        );
    }

    #[test]
    fn out_of_bounds_and_small_backward_steps_are_dropped_and_counted() {
        let mut e = vec![
            ev(0),
            Event {
                t: 1,
                x: 5,
                y: 0,
                p: 0,
            },
            ev(30),
            ev(20),
        ];
        e.push(ev(40));
        let bins = run(e, BinningMode::Duration { us: 50 });
        assert_eq!(bins.len(), 1);
        assert_eq!(bins[0].events.len(), 3);
        assert_eq!(bins[0].dropped_out_of_bounds, 1);
        assert_eq!(bins[0].dropped_backwards, 1);
    }

    #[test]
    fn long_gap_resets_without_empty_bins() {
        let bins = run(
            vec![ev(0), ev(3_000_000), ev(3_000_001)],
            BinningMode::Duration { us: 50_000 },
        );
        assert_eq!(bins.len(), 2);
        assert_eq!((bins[0].start_us, bins[0].end_us), (0, 50_000));
        assert!(bins[1].reset);
        assert_eq!((bins[1].start_us, bins[1].events.len()), (3_000_000, 2));
        // A gap of exactly reset_gap_us does not reset.
        let bins = run(
            vec![ev(0), ev(1_000_000)],
            BinningMode::Duration { us: 500_000 },
        );
        assert_eq!(bins.len(), 3);
        assert!(!bins[2].reset);
    }

    #[test]
    fn clock_restart_resets_and_reorigins() {
        let bins = run(
            vec![ev(5_000_000), ev(5_000_010), ev(10)],
            BinningMode::Duration { us: 50 },
        );
        assert_eq!(bins.len(), 2);
        assert!(bins[1].reset);
        assert_eq!(bins[1].start_us, 10);
    }

    #[test]
    fn count_mode() {
        let bins = run((0..7).map(ev).collect(), BinningMode::Count { n: 3 });
        let spans: Vec<_> = bins
            .iter()
            .map(|b| (b.start_us, b.end_us, b.t_ref_us, b.events.len()))
            .collect();
        assert_eq!(spans, vec![(0, 3, 2, 3), (3, 6, 5, 3), (6, 7, 6, 1)]);
    }

    #[test]
    fn stamps_mode_emits_every_window_and_counts_after_last() {
        let bins = run(
            vec![ev(5), ev(25), ev(26), ev(100)],
            BinningMode::Stamps(vec![10, 20, 30, 40]),
        );
        let spans: Vec<_> = bins
            .iter()
            .map(|b| (b.start_us, b.end_us, b.events.len()))
            .collect();
        assert_eq!(
            spans,
            vec![(5, 10, 1), (10, 20, 0), (20, 30, 2), (30, 40, 0)]
        );
        assert_eq!(bins[3].unbinned_after_last_stamp, 0);
        let cfg = BinningConfig::new(BinningMode::Stamps(vec![10, 10]), (2, 2));
        assert!(Binner::from_events(vec![], cfg).is_err());
    }

    #[test]
    fn push_mode_cuts_the_iterator_bins_whatever_the_split() {
        let events: Vec<Event> = [0, 10, 160, 170, 5_000_000, 5_000_010, 20, 30, 2_000_000, 3]
            .iter()
            .map(|&t| ev(t))
            .collect();
        for mode in [
            BinningMode::Duration { us: 50 },
            BinningMode::Count { n: 3 },
            BinningMode::Stamps(vec![15, 165, 200]),
        ] {
            let want = run(events.clone(), mode.clone());
            for split in 0..=events.len() {
                let cfg = BinningConfig::new(mode.clone(), (2, 2));
                let mut b = Binner::push_mode(cfg).unwrap();
                let mut got = Vec::new();
                b.push_events(&events[..split], &mut got);
                b.push_events(&[], &mut got);
                b.push_events(&events[split..], &mut got);
                b.finish(&mut got);
                assert_eq!(got, want, "{mode:?} split at {split}");
            }
        }
    }

    #[test]
    fn start_and_end_window() {
        let mut cfg = BinningConfig::new(BinningMode::Duration { us: 50 }, (2, 2));
        cfg.start_us = Some(100);
        cfg.end_us = Some(200);
        let bins: Vec<_> = Binner::from_events(vec![ev(50), ev(120), ev(199), ev(200)], cfg)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let spans: Vec<_> = bins
            .iter()
            .map(|b| (b.start_us, b.end_us, b.events.len()))
            .collect();
        assert_eq!(spans, vec![(100, 150, 1), (150, 200, 1)]);
        assert_eq!(bins[0].dropped_before_start, 1);
        assert_eq!(bins[1].dropped_after_end, 1);
    }
}
