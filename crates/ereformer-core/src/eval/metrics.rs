//! Metric names and per-frame formulas (evaluation §3, §4).

use std::fmt;

use serde::ser::{Serialize, SerializeMap, Serializer};

/// The cut-off groups of evaluation §3, metres (strict `target < c`).
pub const CUTOFFS_M: [f32; 3] = [10.0, 20.0, 30.0];

/// `eps` of `add_to_metrics` (not the loader's 1e-6).
const EPS: f64 = 1e-5;

/// The 14 metrics of one group, in the reference's `metrics_keywords` order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Metric {
    AbsRelDiff,
    SquRelDiff,
    RmsLinear,
    RmsLog,
    SiLog,
    MeanTargetDepth,
    MedianTargetDepth,
    MeanPredictionDepth,
    MedianPredictionDepth,
    MeanDepthError,
    MedianDiff,
    ThresholdDelta1,
    ThresholdDelta2,
    ThresholdDelta3,
}

impl Metric {
    pub const ALL: [Metric; 14] = [
        Metric::AbsRelDiff,
        Metric::SquRelDiff,
        Metric::RmsLinear,
        Metric::RmsLog,
        Metric::SiLog,
        Metric::MeanTargetDepth,
        Metric::MedianTargetDepth,
        Metric::MeanPredictionDepth,
        Metric::MedianPredictionDepth,
        Metric::MeanDepthError,
        Metric::MedianDiff,
        Metric::ThresholdDelta1,
        Metric::ThresholdDelta2,
        Metric::ThresholdDelta3,
    ];

    /// The reference's name without its leading underscore.
    pub fn name(self) -> &'static str {
        match self {
            Metric::AbsRelDiff => "abs_rel_diff",
            Metric::SquRelDiff => "squ_rel_diff",
            Metric::RmsLinear => "RMS_linear",
            Metric::RmsLog => "RMS_log",
            Metric::SiLog => "SILog",
            Metric::MeanTargetDepth => "mean_target_depth",
            Metric::MedianTargetDepth => "median_target_depth",
            Metric::MeanPredictionDepth => "mean_prediction_depth",
            Metric::MedianPredictionDepth => "median_prediction_depth",
            Metric::MeanDepthError => "mean_depth_error",
            Metric::MedianDiff => "median_diff",
            Metric::ThresholdDelta1 => "threshold_delta_1.25",
            Metric::ThresholdDelta2 => "threshold_delta_1.25^2",
            Metric::ThresholdDelta3 => "threshold_delta_1.25^3",
        }
    }
}

/// One group's 14 values, indexed by [`Metric`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupMetrics(pub [f64; 14]);

impl GroupMetrics {
    pub const NAN: GroupMetrics = GroupMetrics([f64::NAN; 14]);
    pub const ZERO: GroupMetrics = GroupMetrics([0.0; 14]);

    pub fn get(&self, m: Metric) -> f64 {
        self.0[m as usize]
    }

    /// Evaluation §3 on the valid pixels of one mask: `t`, `p` in metres. Empty input gives NaN
    /// everywhere, as numpy's mean of an empty array does.
    pub fn of_pixels(t: &[f32], p: &[f32]) -> GroupMetrics {
        debug_assert_eq!(t.len(), p.len());
        if t.is_empty() {
            return GroupMetrics::NAN;
        }
        let n = t.len() as f64;
        let mut s = [0.0f64; 10];
        let mut below = [0usize; 3];
        for (&t, &p) in t.iter().zip(p) {
            let (t, p) = (t as f64, p as f64);
            let diff = (t - p).abs();
            let log = (p + EPS).ln() - (t + EPS).ln();
            s[0] += diff / (t + EPS);
            s[1] += diff * diff / (t * t + EPS);
            s[2] += diff * diff;
            s[3] += log * log;
            s[4] += log;
            s[5] += t;
            s[6] += p;
            s[7] += diff;
            let r = (t / (p + EPS)).max(p / (t + EPS));
            for (k, thr) in [1.25, 1.25 * 1.25, 1.25 * 1.25 * 1.25].iter().enumerate() {
                below[k] += (r <= *thr) as usize;
            }
        }
        let mean_log2 = s[3] / n;
        let mean_log = s[4] / n;
        let (median_t, median_p) = (median(t), median(p));
        GroupMetrics([
            s[0] / n,
            s[1] / n,
            (s[2] / n).sqrt(),
            mean_log2.sqrt(),
            mean_log2 - mean_log * mean_log,
            s[5] / n,
            median_t as f64,
            s[6] / n,
            median_p as f64,
            s[7] / n,
            // In f32 like numpy: both medians are f32 and their difference is the only
            // rounding that matters for this small value (see `median`).
            (median_t - median_p).abs() as f64,
            below[0] as f64 / n,
            below[1] as f64 / n,
            below[2] as f64 / n,
        ])
    }
}

/// numpy's median of f32 values: the middle value, or the mean of the two middle values
/// computed in f32 (`np.mean` of an f32 pair). Kept in f32 because `median_diff` is a small
/// difference of two such medians: f64 medians put it 9e-8 away from the reference on the
/// golden, at the edge of the 1e-7 floor.
fn median(v: &[f32]) -> f32 {
    let mut v = v.to_vec();
    let mid = v.len() / 2;
    let odd = v.len() % 2 == 1;
    let (lower, &mut upper, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    if odd {
        upper
    } else {
        let below = lower.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (below + upper) / 2.0
    }
}

/// The averaged metrics of a whole evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Metrics {
    /// Frames evaluated (`num_it`).
    pub frames: usize,
    /// All valid pixels.
    pub all: GroupMetrics,
    /// Valid pixels with target below 10, 20 and 30 m ([`CUTOFFS_M`]).
    pub cutoff: [GroupMetrics; 3],
    /// The constant prediction's metrics on the same frames, when one was asked for
    /// ([`super::EvalConfig::constant_baseline`]).
    pub baseline: Option<Box<Baseline>>,
}

/// A constant prediction scored beside the real one.
#[derive(Debug, Clone, PartialEq)]
pub struct Baseline {
    /// The constant, normalised log depth.
    pub normalized: f32,
    /// The same, metres.
    pub metres: f32,
    pub metrics: Metrics,
}

impl Baseline {
    /// `1 − metric / baseline metric`: how much lower (better) the prediction's value is, as a
    /// fraction of the constant's (0.3 = 30 % lower).
    pub fn improvement(&self, prediction: &Metrics, name: &str) -> Option<f64> {
        Some(1.0 - prediction.get(name)? / self.metrics.get(name)?)
    }
}

impl Metrics {
    /// The 56 `(name, value)` pairs in the reference's order, names without the leading
    /// underscore (`abs_rel_diff`, …, `10_abs_rel_diff`, …).
    pub fn entries(&self) -> Vec<(String, f64)> {
        let mut out = Vec::with_capacity(56);
        for (prefix, g) in self.groups() {
            for m in Metric::ALL {
                out.push((format!("{prefix}{}", m.name()), g.get(m)));
            }
        }
        out
    }

    /// A metric by name, with or without the reference's leading underscore.
    pub fn get(&self, name: &str) -> Option<f64> {
        let name = name.strip_prefix('_').unwrap_or(name);
        self.groups().into_iter().find_map(|(prefix, g)| {
            let base = name.strip_prefix(prefix)?;
            Metric::ALL
                .iter()
                .find(|m| m.name() == base)
                .map(|&m| g.get(m))
        })
    }

    fn groups(&self) -> [(&'static str, &GroupMetrics); 4] {
        [
            ("", &self.all),
            ("10_", &self.cutoff[0]),
            ("20_", &self.cutoff[1]),
            ("30_", &self.cutoff[2]),
        ]
    }
}

/// `{"frames": n, "abs_rel_diff": …, …}` in the reference's order; NaN becomes `null`.
impl Serialize for Metrics {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let entries = self.entries();
        let mut map = serializer.serialize_map(Some(entries.len() + 1))?;
        map.serialize_entry("frames", &self.frames)?;
        for (k, v) in &entries {
            map.serialize_entry(k, &(v.is_finite().then_some(*v)))?;
        }
        if let Some(b) = &self.baseline {
            map.serialize_entry(
                "baseline",
                &serde_json::json!({
                    "constant_normalized": b.normalized,
                    "constant_m": b.metres,
                    "metrics": serde_json::to_value(&b.metrics).map_err(serde::ser::Error::custom)?,
                }),
            )?;
        }
        map.end()
    }
}

/// A readable table: one row per metric, one column per group.
impl fmt::Display for Metrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<26}{:>12}{:>12}{:>12}{:>12}",
            format!("metric ({} frames)", self.frames),
            "all",
            "< 10 m",
            "< 20 m",
            "< 30 m"
        )?;
        for m in Metric::ALL {
            write!(f, "{:<26}", m.name())?;
            for (_, g) in self.groups() {
                write!(f, "{:>12.6}", g.get(m))?;
            }
            writeln!(f)?;
        }
        if let Some(b) = &self.baseline {
            writeln!(
                f,
                "\nconstant baseline: {:.6} normalised ({:.3} m) at every pixel",
                b.normalized, b.metres
            )?;
            write!(f, "{}", b.metrics)?;
            let abs_rel = b.improvement(self, "abs_rel_diff").unwrap_or(f64::NAN);
            writeln!(
                f,
                "\nagainst the constant: abs_rel_diff {:.1} % lower, δ<1.25 {:.4} against {:.4}",
                100.0 * abs_rel,
                self.all.get(Metric::ThresholdDelta1),
                b.metrics.all.get(Metric::ThresholdDelta1)
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_even_and_odd() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[5.0]), 5.0);
    }

    #[test]
    fn hand_computed_group() {
        let t = [2.0f32, 4.0];
        let p = [2.0f32, 5.0];
        let g = GroupMetrics::of_pixels(&t, &p);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
        assert!(close(g.get(Metric::AbsRelDiff), 0.5 * (1.0 / (4.0 + 1e-5))));
        assert!(close(
            g.get(Metric::SquRelDiff),
            0.5 * (1.0 / (16.0 + 1e-5))
        ));
        assert!(close(g.get(Metric::RmsLinear), (0.5f64).sqrt()));
        assert!(close(g.get(Metric::MeanDepthError), 0.5));
        assert!(close(g.get(Metric::MedianDiff), 0.5));
        assert_eq!(g.get(Metric::ThresholdDelta1), 1.0);
        let l = (5.0f64 + 1e-5).ln() - (4.0f64 + 1e-5).ln();
        assert!(close(
            g.get(Metric::SiLog),
            l * l / 2.0 - (l / 2.0) * (l / 2.0)
        ));
        assert!(GroupMetrics::of_pixels(&[], &[])
            .get(Metric::SiLog)
            .is_nan());
    }

    #[test]
    fn names_and_lookup() {
        let m = Metrics {
            frames: 1,
            all: GroupMetrics::ZERO,
            cutoff: [
                GroupMetrics::ZERO,
                GroupMetrics([1.0; 14]),
                GroupMetrics::NAN,
            ],
            baseline: None,
        };
        let e = m.entries();
        assert_eq!(e.len(), 56);
        assert_eq!(e[0].0, "abs_rel_diff");
        assert_eq!(e[14].0, "10_abs_rel_diff");
        assert_eq!(m.get("_20_threshold_delta_1.25^2"), Some(1.0));
        assert_eq!(m.get("RMS_log"), Some(0.0));
        assert!(m.get("nope").is_none());
        let json = serde_json::to_value(&m).unwrap();
        assert_eq!(json["frames"], 1);
        assert!(json["30_SILog"].is_null());
    }
}
