//! The paper's training loss (spec `architecture.md` §15, *Loss per step t*): the scale-invariant
//! log loss on the valid targets plus the multi-scale gradient loss, each summed over a
//! sequence's steps and divided by its length.
//!
//! Both take `pred`, `target` `[B, 1, H, W]` in normalised log depth; targets that are NaN (no
//! ground truth) are outside every mask, as in the reference, where NaN comparisons are false
//! and kornia's NaN gradients are skipped.

use burn::tensor::module::{avg_pool2d, conv2d};
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};
use burn::tensor::{Tensor, TensorData};

/// Weights of the loss (the reference's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossConfig {
    /// Factor in front of the scale-invariant term's square root (10).
    pub si_weight: f64,
    /// λ of `mean(δ²) − λ·mean(δ)²` (0.85).
    pub lambda: f64,
    /// Weight of the multi-scale gradient loss (0.25).
    pub gradient_weight: f64,
    /// Average-pooling factors of the gradient loss (1, 2, 4, 8).
    pub gradient_scales: [usize; 4],
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            si_weight: 10.0,
            lambda: 0.85,
            gradient_weight: 0.25,
            gradient_scales: [1, 2, 4, 8],
        }
    }
}

/// `SI_t = w·sqrt(mean(δ²) − λ·mean(δ)²)` with `δ = p − y` over the pixels where `0 < y < 1`
/// (strict), pooled over the whole batch. A scalar `[1]`.
pub fn scale_invariant(pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) -> Tensor<1> {
    let valid = target
        .clone()
        .greater_elem(0.0)
        .bool_and(target.clone().lower_elem(1.0));
    let weight = valid.clone().float();
    let count = weight.clone().sum().clamp_min(1.0);
    let delta = (pred - target.mask_fill(valid.bool_not(), 0.0)) * weight;
    let mean_sq = delta.clone().square().sum() / count.clone();
    let mean = delta.sum() / count;
    // The floor keeps the square root differentiable when every δ is equal (the value is
    // then 0 either way); the reference has none and would give NaN gradients there.
    (mean_sq - mean.square().mul_scalar(config.lambda))
        .clamp_min(1e-12)
        .sqrt()
        .mul_scalar(config.si_weight)
}

/// `G_t`: for each pooling factor k, `AvgPool(k)(δ)` with `δ = p − y` (no mask), its Sobel
/// gradients in x and y (kernel normalised by 1/8, replicate padding, as kornia's
/// `spatial_gradient`), then `Σ|g| / count · B · 2` over the entries that are not NaN; the mean
/// over the factors. Factors that pool the map to nothing are left out. A scalar `[1]`.
pub fn multi_scale_gradient(pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) -> Tensor<1> {
    let device = pred.device();
    let [batch, _, height, width] = pred.dims();
    let known = target.clone().is_nan().bool_not();
    let delta = (pred - target.mask_fill(known.clone().bool_not(), 0.0)) * known.clone().float();
    let known = known.float();
    let sobel = sobel_kernels(&device);
    let mut total: Option<Tensor<1>> = None;
    let mut used = 0usize;
    for &k in &config.gradient_scales {
        if height / k == 0 || width / k == 0 {
            continue;
        }
        let (d, v) = if k == 1 {
            (delta.clone(), known.clone())
        } else {
            let pool = |t: Tensor<4>| avg_pool2d(t, AvgPoolOptions::new([k, k]));
            // A pooled pixel is NaN in the reference as soon as one input is.
            (
                pool(delta.clone()),
                pool(known.clone()).greater_elem(1.0 - 1e-4).float(),
            )
        };
        let grad = conv2d(
            replicate_pad(d),
            sobel.clone(),
            None,
            ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
        );
        // Every gradient entry reads a 3×3 neighbourhood: it is NaN if any of it is.
        let ok = avg_pool2d(
            replicate_pad(v),
            AvgPoolOptions::new([3, 3]).with_stride([1, 1]),
        )
        .greater_elem(1.0 - 1e-4)
        .float();
        let ok = Tensor::cat(vec![ok.clone(), ok], 1);
        let count = ok.clone().sum().clamp_min(1.0);
        let term = (grad.abs() * ok).sum() / count;
        let term = term.mul_scalar((batch * 2) as f64);
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
        used += 1;
    }
    match total {
        Some(t) => t.div_scalar(used as f64),
        None => Tensor::zeros([1], &device),
    }
}

/// Sobel x and y as a `[2, 1, 3, 3]` correlation kernel, each divided by 8 (kornia's
/// `normalized=True`).
fn sobel_kernels(device: &burn::tensor::Device) -> Tensor<4> {
    let x = [-1.0, 0.0, 1.0, -2.0, 0.0, 2.0, -1.0, 0.0, 1.0];
    let y = [-1.0, -2.0, -1.0, 0.0, 0.0, 0.0, 1.0, 2.0, 1.0];
    let values: Vec<f32> = x.iter().chain(y.iter()).map(|v| v / 8.0).collect();
    Tensor::from_data(TensorData::new(values, [2, 1, 3, 3]), device)
}

/// One pixel of edge replication on every side of `[B, C, H, W]`.
fn replicate_pad(t: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = t.dims();
    let t = Tensor::cat(
        vec![t.clone().narrow(2, 0, 1), t.clone(), t.narrow(2, h - 1, 1)],
        2,
    );
    Tensor::cat(
        vec![t.clone().narrow(3, 0, 1), t.clone(), t.narrow(3, w - 1, 1)],
        3,
    )
}

/// A sequence's loss, its two terms kept apart for the log.
#[derive(Debug, Clone)]
pub struct SequenceLoss {
    /// `Σ_t SI_t / L + g·Σ_t G_t / L`, the value to differentiate.
    pub total: Tensor<1>,
    pub scale_invariant: Tensor<1>,
    pub gradient: Tensor<1>,
}

/// Accumulates the per-step terms of one sequence.
#[derive(Debug, Default)]
pub struct SequenceLossBuilder {
    si: Option<Tensor<1>>,
    grad: Option<Tensor<1>>,
    steps: usize,
}

impl SequenceLossBuilder {
    pub fn add(&mut self, pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) {
        let si = scale_invariant(pred.clone(), target.clone(), config);
        let grad = multi_scale_gradient(pred, target, config);
        self.si = Some(match self.si.take() {
            Some(s) => s + si,
            None => si,
        });
        self.grad = Some(match self.grad.take() {
            Some(g) => g + grad,
            None => grad,
        });
        self.steps += 1;
    }

    /// `None` when no step was added.
    pub fn finish(self, config: &LossConfig) -> Option<SequenceLoss> {
        let n = self.steps as f64;
        let si = self.si?.div_scalar(n);
        let grad = self.grad?.div_scalar(n);
        Some(SequenceLoss {
            total: si.clone() + grad.clone().mul_scalar(config.gradient_weight),
            scale_invariant: si,
            gradient: grad,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn map(values: &[f32], h: usize, w: usize) -> Tensor<4> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [1, 1, h, w]),
            &Device::flex(),
        )
    }

    fn scalar(t: Tensor<1>) -> f64 {
        t.into_data().try_to_vec::<f32>().unwrap()[0] as f64
    }

    #[test]
    fn scale_invariant_by_hand() {
        // Valid: pixels 0 and 2 (0 and 1 are outside the open interval, NaN is no target).
        // δ = 0.2, 0.3: mean δ² = 0.065, mean δ = 0.25, 0.065 − 0.85·0.0625 = 0.011875,
        // 10·sqrt(0.011875) = 1.0897247…
        let pred = map(&[0.5, 0.2, 0.9, 0.4, 0.7, 0.1], 2, 3);
        let target = map(&[0.3, 0.0, 0.6, f32::NAN, 1.0, 0.0], 2, 3);
        let v = scalar(scale_invariant(pred, target, &LossConfig::default()));
        assert!((v - 1.089_724_7).abs() < 1e-5, "{v}");
    }

    #[test]
    fn gradient_loss_of_a_ramp_by_hand() {
        // δ = 0.1·x on 8×8 (target 0). Sobel/8 of a ramp with step s is (1+2+1)·2s/8 = s inside
        // and s/2 at the replicated borders; gy = 0, so each scale's mean runs over 2·n entries,
        // then ×2 (B = 1):
        // k=1: rows of 6·0.1+2·0.05 = 0.7 → Σ 5.6 over 128 → 0.04375, ×2 = 0.0875
        // k=2: step 0.2 on 4×4: rows 2·0.2+2·0.1 = 0.6 → Σ 2.4 over 32 → 0.075, ×2 = 0.15
        // k=4: step 0.4 on 2×2: every gx is 0.2 → Σ 0.8 over 8 → 0.1, ×2 = 0.2
        // k=8: 1×1, no gradient → 0. Mean: 0.4375 / 4 = 0.109375.
        let values: Vec<f32> = (0..64).map(|i| 0.1 * (i % 8) as f32).collect();
        let pred = map(&values, 8, 8);
        let target = map(&[0.0; 64], 8, 8);
        let v = scalar(multi_scale_gradient(pred, target, &LossConfig::default()));
        assert!((v - 0.109_375).abs() < 1e-6, "{v}");
    }

    #[test]
    fn gradient_loss_skips_what_touches_a_missing_target() {
        // A NaN target in the corner of a 4×4 map of constant δ: the gradient there is
        // skipped, not NaN, and the rest is flat, so the loss is exactly 0. Without the
        // skipping the 1.0 jump would be seen.
        let mut target = vec![0.5f32; 16];
        target[0] = f32::NAN;
        let mut pred = vec![0.6f32; 16];
        pred[0] = 1.6;
        let config = LossConfig {
            gradient_scales: [1, 1, 1, 1],
            ..LossConfig::default()
        };
        let v = scalar(multi_scale_gradient(
            map(&pred, 4, 4),
            map(&target, 4, 4),
            &config,
        ));
        assert!(v.abs() < 1e-7, "{v}");
    }

    #[test]
    fn sequence_loss_averages_the_steps() {
        let config = LossConfig::default();
        let mut builder = SequenceLossBuilder::default();
        let t = map(&[0.5; 16], 4, 4);
        // Step 1: δ = 0.1 and 0.3 in halves; step 2: perfect prediction (SI floor ≈ 1e-5).
        let mut p = vec![0.6f32; 8];
        p.extend([0.8f32; 8]);
        builder.add(map(&p, 4, 4), t.clone(), &config);
        builder.add(t.clone(), t.clone(), &config);
        let loss = builder.finish(&config).unwrap();
        // SI_1 = 10·sqrt(0.05 − 0.85·0.04) = 10·sqrt(0.016) = 1.2649111; SI_2 = 10·1e-6.
        let si = scalar(loss.scale_invariant.clone());
        assert!((si - (1.264_911_1 + 1e-5) / 2.0).abs() < 1e-5, "{si}");
        let total = scalar(loss.total);
        let grad = scalar(loss.gradient);
        assert!((total - (si + 0.25 * grad)).abs() < 1e-6);
        assert!(grad > 0.0);
    }
}
