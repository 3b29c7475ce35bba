//! Binning configuration (representations §2.2).

/// How windows are cut.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BinningMode {
    /// Fixed duration windows `[t0 + k·d, t0 + (k+1)·d)` (default 50 000 µs, the paper's Δt).
    Duration { us: i64 },
    /// The next `n` accepted events.
    Count { n: usize },
    /// Given end stamps `s_0 < s_1 < …` (e.g. depth ground-truth stamps), µs.
    Stamps(Vec<i64>),
}

impl Default for BinningMode {
    fn default() -> Self {
        BinningMode::Duration { us: 50_000 }
    }
}

/// Binning options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BinningConfig {
    pub mode: BinningMode,
    /// Sensor `(width, height)`: events outside are dropped and counted.
    pub sensor: (u32, u32),
    /// Grid origin / window start (µs); events before it are dropped (`dropped_before_start`).
    pub start_us: Option<i64>,
    /// Window end (µs, exclusive); events at or after it are dropped (`dropped_after_end`).
    pub end_us: Option<i64>,
    /// A backward step larger than this is a clock restart (default 1 s).
    pub backward_reset_us: i64,
    /// A gap larger than this resets the state (default 1 s = 20 bins of 50 ms).
    pub reset_gap_us: i64,
}

impl BinningConfig {
    /// Defaults of representations §2.1 for a sensor size.
    pub fn new(mode: BinningMode, sensor: (u32, u32)) -> Self {
        Self {
            mode,
            sensor,
            start_us: None,
            end_us: None,
            backward_reset_us: 1_000_000,
            reset_gap_us: 1_000_000,
        }
    }
}
