//! The accumulator: per-frame conversion and masks (evaluation §2), equal-weight average over
//! frames (evaluation §4).

use ndarray::{s, Array2, ArrayView2};

use super::metrics::{Baseline, GroupMetrics, Metrics, CUTOFFS_M};
use super::{EmptyMask, EvalConfig, EvalError, Units};
use crate::depth::DepthNormalization;

/// Sums per-frame metrics; [`Evaluator::finish`] divides by the frame count.
#[derive(Debug, Clone)]
pub struct Evaluator {
    config: EvalConfig,
    norm: DepthNormalization,
    frames: usize,
    /// Per group: sum of per-frame values and frames that contributed (for [`EmptyMask::Skip`]).
    sums: [GroupMetrics; 4],
    counts: [usize; 4],
    /// Scores the constant of [`EvalConfig::constant_baseline`] on the same frames.
    baseline: Option<Box<ConstantBaseline>>,
}

/// The constant prediction scored beside the real one: its value, a map of it (kept while the
/// frame size stays), and its own accumulator.
#[derive(Debug, Clone)]
struct ConstantBaseline {
    normalized: f32,
    value: f32,
    map: Array2<f32>,
    evaluator: Evaluator,
}

impl Evaluator {
    pub fn new(config: EvalConfig) -> Self {
        let norm = config.normalization();
        let baseline = config.constant_baseline.map(|normalized| {
            Box::new(ConstantBaseline {
                normalized,
                // In the units the maps come in.
                value: match config.units {
                    Units::Normalized => normalized,
                    Units::Metres => norm.to_metres(normalized),
                },
                map: Array2::zeros((0, 0)),
                evaluator: Evaluator::new(EvalConfig {
                    constant_baseline: None,
                    // The targets it gets are cropped already.
                    target_crop: None,
                    ..config.clone()
                }),
            })
        });
        Self {
            config,
            norm,
            frames: 0,
            sums: [GroupMetrics::ZERO; 4],
            counts: [0; 4],
            baseline,
        }
    }

    pub fn config(&self) -> &EvalConfig {
        &self.config
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Scores one `[H, W]` prediction against its target (units per [`EvalConfig::units`]).
    pub fn add_frame(
        &mut self,
        pred: ArrayView2<f32>,
        target: ArrayView2<f32>,
    ) -> Result<(), EvalError> {
        let cropped;
        let target = match &self.config.target_crop {
            Some(c) => {
                let (h, w) = target.dim();
                if c.row0 + c.height > h || c.col0 + c.width > w {
                    return Err(EvalError::CropOutside {
                        frame: self.frames,
                        crop: (c.row0, c.row0 + c.height, c.col0, c.col0 + c.width),
                        target: (h, w),
                    });
                }
                cropped = target.slice(s![c.row0..c.row0 + c.height, c.col0..c.col0 + c.width]);
                cropped
            }
            None => target,
        };
        let groups = self.frame_metrics(pred, target)?;
        if let Some(b) = &mut self.baseline {
            if b.map.dim() != pred.dim() {
                b.map = Array2::from_elem(pred.dim(), b.value);
            }
            b.evaluator.add_frame(b.map.view(), target)?;
        }
        for (k, g) in groups.iter().enumerate() {
            let empty = g.0.iter().all(|v| v.is_nan());
            if empty && self.config.empty_mask == EmptyMask::Skip {
                continue;
            }
            for (sum, v) in self.sums[k].0.iter_mut().zip(g.0) {
                *sum += v;
            }
            self.counts[k] += 1;
        }
        self.frames += 1;
        Ok(())
    }

    /// One frame's metrics, groups in the order all, < 10 m, < 20 m, < 30 m.
    pub fn frame_metrics(
        &self,
        pred: ArrayView2<f32>,
        target: ArrayView2<f32>,
    ) -> Result<[GroupMetrics; 4], EvalError> {
        if pred.dim() != target.dim() {
            return Err(EvalError::ShapeMismatch {
                frame: self.frames,
                pred: pred.dim(),
                target: target.dim(),
            });
        }
        let rows = self
            .config
            .crop_ymax
            .unwrap_or(usize::MAX)
            .min(pred.nrows());
        let (pred, target) = (pred.slice(s![..rows, ..]), target.slice(s![..rows, ..]));

        let max_depth = self.config.clip_distance;
        let min_threshold = self.norm.min_depth_threshold_m();
        let mut t_all = Vec::with_capacity(pred.len());
        let mut p_all = Vec::with_capacity(pred.len());
        for (&p, &t) in pred.iter().zip(target.iter()) {
            let (p_m, t_m) = match self.config.units {
                Units::Normalized => (self.norm.to_metres(p), self.norm.to_metres(t)),
                // What the reference would see had its loader normalised this metric target.
                Units::Metres => (p, self.norm.to_metres(self.norm.to_normalized(t))),
            };
            let p_m = if p_m.is_infinite() {
                max_depth
            } else if p_m.is_nan() {
                self.norm.min_depth_m()
            } else {
                p_m
            };
            // Strict on both sides; NaN fails both comparisons and so drops out (evaluation §2).
            if (t_m as f64) > min_threshold && t_m < max_depth {
                t_all.push(t_m);
                p_all.push(p_m);
            }
        }
        let mut out = [GroupMetrics::of_pixels(&t_all, &p_all); 4];
        for (k, c) in CUTOFFS_M.iter().enumerate() {
            let (t, p): (Vec<f32>, Vec<f32>) = t_all
                .iter()
                .zip(&p_all)
                .filter(|(t, _)| **t < *c)
                .map(|(t, p)| (*t, *p))
                .unzip();
            out[k + 1] = GroupMetrics::of_pixels(&t, &p);
        }
        Ok(out)
    }

    /// The averages. Under [`EmptyMask::Nan`] every group is divided by the frame count, as
    /// the reference does; with no frames every value is NaN.
    pub fn finish(self) -> Metrics {
        let avg = |k: usize| {
            let n = match self.config.empty_mask {
                EmptyMask::Nan => self.frames,
                EmptyMask::Skip => self.counts[k],
            } as f64;
            GroupMetrics(self.sums[k].0.map(|v| v / n))
        };
        Metrics {
            frames: self.frames,
            all: avg(0),
            cutoff: [avg(1), avg(2), avg(3)],
            baseline: self.baseline.map(|b| {
                Box::new(Baseline {
                    normalized: b.normalized,
                    metres: self.norm.to_metres(b.normalized),
                    metrics: b.evaluator.finish(),
                })
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Metric;
    use ndarray::Array2;

    #[test]
    fn mask_follows_the_reference() {
        let ev = Evaluator::new(EvalConfig::default());
        // 0.0 is valid (quirk), 1.0 and NaN are not; the prediction is never masked.
        let target = Array2::from_shape_vec((1, 4), vec![0.0, 1.0, f32::NAN, 0.5]).unwrap();
        let pred = Array2::from_shape_vec((1, 4), vec![0.5, 0.5, 0.5, f32::NAN]).unwrap();
        let g = ev.frame_metrics(pred.view(), target.view()).unwrap();
        let norm = DepthNormalization::default();
        let mean_t = (norm.to_metres(0.0) as f64 + norm.to_metres(0.5) as f64) / 2.0;
        assert!((g[0].get(Metric::MeanTargetDepth) - mean_t).abs() < 1e-9);
        // NaN prediction becomes min_depth.
        let mean_p = (norm.to_metres(0.5) as f64 + norm.min_depth_m() as f64) / 2.0;
        assert!((g[0].get(Metric::MeanPredictionDepth) - mean_p).abs() < 1e-9);
    }

    #[test]
    fn empty_cutoff_group_is_nan_or_skipped() {
        // Every target at 50 m: nothing below 10/20/30 m.
        let norm = DepthNormalization::default();
        let target = Array2::from_elem((2, 2), norm.to_normalized(50.0));
        let mut ev = Evaluator::new(EvalConfig::default());
        ev.add_frame(target.view(), target.view()).unwrap();
        let m = ev.finish();
        assert!(m.get("10_abs_rel_diff").unwrap().is_nan());
        assert_eq!(m.get("abs_rel_diff"), Some(0.0));

        let near = Array2::from_elem((2, 2), norm.to_normalized(5.0));
        let cfg = EvalConfig {
            empty_mask: EmptyMask::Skip,
            ..EvalConfig::default()
        };
        let mut ev = Evaluator::new(cfg);
        ev.add_frame(target.view(), target.view()).unwrap();
        ev.add_frame(near.view(), near.view()).unwrap();
        let m = ev.finish();
        assert_eq!(m.get("10_abs_rel_diff"), Some(0.0));
        assert_eq!(m.frames, 2);
    }

    #[test]
    fn constant_baseline_scores_the_constant_on_the_same_frames() {
        let norm = DepthNormalization::default();
        let target = Array2::from_shape_vec(
            (2, 3),
            [4.0, 8.0, 30.0, f32::NAN, 90.0, 2.5]
                .map(|d| norm.to_normalized(d))
                .to_vec(),
        )
        .unwrap();
        let pred = Array2::from_elem((2, 3), norm.to_normalized(10.0));
        let c = 0.6f32;
        let mut with = Evaluator::new(EvalConfig {
            constant_baseline: Some(c),
            ..EvalConfig::default()
        });
        with.add_frame(pred.view(), target.view()).unwrap();
        with.add_frame(target.view(), target.view()).unwrap();
        let m = with.finish();
        // The prediction's own figures do not change.
        let mut plain = Evaluator::new(EvalConfig::default());
        plain.add_frame(pred.view(), target.view()).unwrap();
        plain.add_frame(target.view(), target.view()).unwrap();
        let plain = plain.finish();
        assert_eq!(m.all, plain.all);
        // The baseline is the constant map scored on the same two frames.
        let constant = Array2::from_elem((2, 3), c);
        let mut by_hand = Evaluator::new(EvalConfig::default());
        by_hand.add_frame(constant.view(), target.view()).unwrap();
        by_hand.add_frame(constant.view(), target.view()).unwrap();
        let b = m.baseline.as_ref().expect("baseline scored");
        assert_eq!(b.metrics, by_hand.finish());
        assert_eq!(b.normalized, c);
        assert_eq!(b.metres, norm.to_metres(c));
        let gain = b.improvement(&m, "abs_rel_diff").unwrap();
        let expect = 1.0 - m.get("abs_rel_diff").unwrap() / b.metrics.get("abs_rel_diff").unwrap();
        assert!((gain - expect).abs() < 1e-12 && gain > 0.0, "{gain}");
        // Metric maps take the constant in metres.
        let metres = target.mapv(|n| norm.to_metres(n));
        let mut ev = Evaluator::new(EvalConfig {
            units: Units::Metres,
            constant_baseline: Some(c),
            ..EvalConfig::default()
        });
        ev.add_frame(metres.view(), metres.view()).unwrap();
        ev.add_frame(metres.view(), metres.view()).unwrap();
        let bm = ev.finish().baseline.unwrap().metrics;
        assert!(
            (bm.get("abs_rel_diff").unwrap() - b.metrics.get("abs_rel_diff").unwrap()).abs() < 1e-4
        );
        // JSON carries it under `baseline`.
        let json = serde_json::to_value(&m).unwrap();
        assert_eq!(json["baseline"]["metrics"]["frames"], 2);
        assert!(json["baseline"]["constant_m"].as_f64().is_some());
    }

    #[test]
    fn target_crop_scores_the_window() {
        let norm = DepthNormalization::default();
        let target = Array2::from_shape_fn((6, 8), |(y, x)| {
            norm.to_normalized(2.0 + (y * 8 + x) as f32)
        });
        let window = target.slice(ndarray::s![1..4, 2..7]).to_owned();
        let pred = window.mapv(|v| (v * 1.01).min(0.99));
        let crop = crate::tensors::Crop {
            row0: 1,
            col0: 2,
            height: 3,
            width: 5,
        };
        let mut cropped = Evaluator::new(EvalConfig {
            target_crop: Some(crop),
            ..EvalConfig::default()
        });
        cropped.add_frame(pred.view(), target.view()).unwrap();
        let mut by_hand = Evaluator::new(EvalConfig::default());
        by_hand.add_frame(pred.view(), window.view()).unwrap();
        // (Debug text, as the empty < 10 m group is NaN in both.)
        assert_eq!(
            format!("{:?}", cropped.finish()),
            format!("{:?}", by_hand.finish())
        );
        // A window beyond the target is an error naming both.
        let far = crate::tensors::Crop {
            row0: 4,
            col0: 0,
            height: 3,
            width: 5,
        };
        let mut ev = Evaluator::new(EvalConfig {
            target_crop: Some(far),
            ..EvalConfig::default()
        });
        let err = ev
            .add_frame(pred.view(), target.view())
            .unwrap_err()
            .to_string();
        assert!(err.contains("rows 4..7") && err.contains("6x8"), "{err}");
    }

    #[test]
    fn shape_mismatch_names_both_shapes() {
        let mut ev = Evaluator::new(EvalConfig::default());
        let a = Array2::<f32>::zeros((2, 3));
        let b = Array2::<f32>::zeros((3, 2));
        let err = ev.add_frame(a.view(), b.view()).unwrap_err();
        assert!(err.to_string().contains("(2, 3)"), "{err}");
        assert!(err.to_string().contains("(3, 2)"), "{err}");
    }
}
