//! The paper's training loss (architecture §15.5): the scale-invariant log loss on the valid
//! targets plus the multi-scale gradient loss, each summed over a sequence's steps and divided by
//! its length.
//!
//! Both take `pred`, `target` `[B, 1, H, W]` in normalised log depth; targets that are NaN (no
//! ground truth) are outside every mask, as in the reference, where NaN comparisons are false
//! and kornia's NaN gradients are skipped.

use burn::tensor::module::{avg_pool2d, conv2d};
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};
use burn::tensor::{Tensor, TensorData};

use super::TrainError;

/// Weights of the loss (the reference's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossConfig {
    /// Factor in front of the scale-invariant term's square root (10).
    pub si_weight: f64,
    /// λ of `mean(δ²) − λ·mean(δ)²` (0.85): the share of a prediction's error in its overall
    /// log scale (the mean of δ) that the loss leaves unpunished. 0 makes the term an RMS of δ
    /// in log depth, 1 a purely scale-invariant one.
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

impl LossConfig {
    /// Refuses a λ outside [0, 1]: above 1 the scale-invariant term's variance can go negative
    /// (and is floored, with no gradient), below 0 it rewards a wrong scale.
    pub fn check(&self) -> Result<(), TrainError> {
        if (0.0..=1.0).contains(&self.lambda) {
            Ok(())
        } else {
            Err(TrainError::Config(format!(
                "the scale-invariant loss's λ must be in [0, 1], not {}",
                self.lambda
            )))
        }
    }
}

/// `SI_t = w·sqrt(mean(δ²) − λ·mean(δ)²)` with `δ = p − y` over the pixels where `0 < y < 1`
/// (strict), pooled over the whole batch. A scalar `[1]`.
pub fn scale_invariant(pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) -> Tensor<1> {
    let sums = SiSums::new(pred, target);
    let count = sums.count.clamp_min(1.0);
    let mean_sq = sums.delta_sq / count.clone();
    let mean = sums.delta / count;
    // The floor keeps the square root differentiable when every δ is equal (the value is
    // then 0 either way); the reference has none and would give NaN gradients there.
    (mean_sq - mean.square().mul_scalar(config.lambda))
        .clamp_min(SI_FLOOR)
        .sqrt()
        .mul_scalar(config.si_weight)
}

/// Floor of `mean(δ²) − λ·mean(δ)²` under the square root.
const SI_FLOOR: f64 = 1e-12;

/// The sums the scale-invariant term pools: `Σδ` and `Σδ²` over the valid pixels, and their
/// number (not differentiable).
struct SiSums {
    delta: Tensor<1>,
    delta_sq: Tensor<1>,
    count: Tensor<1>,
}

impl SiSums {
    fn new(pred: Tensor<4>, target: Tensor<4>) -> Self {
        let valid = target
            .clone()
            .greater_elem(0.0)
            .bool_and(target.clone().lower_elem(1.0));
        let weight = valid.clone().float();
        let delta = (pred - target.mask_fill(valid.bool_not(), 0.0)) * weight.clone();
        Self {
            delta_sq: delta.clone().square().sum(),
            delta: delta.sum(),
            count: weight.sum(),
        }
    }
}

/// `G_t`: for each pooling factor k, `AvgPool(k)(δ)` with `δ = p − y` (no mask), its Sobel
/// gradients in x and y (kernel normalised by 1/8, replicate padding, as kornia's
/// `spatial_gradient`), then `Σ|g| / count · B · 2` over the entries that are not NaN; the mean
/// over the factors. Factors that pool the map to nothing are left out. A scalar `[1]`.
pub fn multi_scale_gradient(pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) -> Tensor<1> {
    let device = pred.device();
    let batch = pred.dims()[0];
    let scales = gradient_sums(pred, target, config);
    let used = scales.len();
    let mut total: Option<Tensor<1>> = None;
    for s in scales {
        let term = (s.abs / s.count.clamp_min(1.0)).mul_scalar((batch * 2) as f64);
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    match total {
        Some(t) => t.div_scalar(used as f64),
        None => Tensor::zeros([1], &device),
    }
}

/// One pooling factor's share of the gradient loss: `Σ|g|` over the gradient entries that
/// are not NaN, and their number (not differentiable).
struct GradientSums {
    abs: Tensor<1>,
    count: Tensor<1>,
}

/// The sums of [`multi_scale_gradient`], one per pooling factor that leaves a map.
fn gradient_sums(pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) -> Vec<GradientSums> {
    let device = pred.device();
    let [_, _, height, width] = pred.dims();
    let known = target.clone().is_nan().bool_not();
    let delta = (pred - target.mask_fill(known.clone().bool_not(), 0.0)) * known.clone().float();
    let known = known.float();
    let sobel = sobel_kernels(&device);
    let mut scales = Vec::new();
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
        scales.push(GradientSums {
            abs: (grad.abs() * ok.clone()).sum(),
            count: ok.sum(),
        });
    }
    scales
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

/// The value of a one-element tensor (NaN when it cannot be read back).
pub(super) fn scalar(t: &Tensor<1>) -> f64 {
    t.clone()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .ok()
        .and_then(|v| v.first().copied())
        .map_or(f64::NAN, f64::from)
}

/// One shard's loss sums (a shard: some of a batch's sequences), step by step, still
/// attached to the shard's graph.
///
/// Both terms pool over the whole batch (`mean(δ)` under a square root; the gradient entries'
/// count), so a shard has no loss of its own to differentiate. Its sums' values
/// ([`ShardLoss::values`]) are added up over the shards into a [`PooledLoss`], whose
/// [`PooledLoss::surrogate`] is a linear function of the shard's sums with exactly the gradient
/// the whole batch's loss has with respect to the shard's predictions. Shards can then run
/// forward and backward on threads of their own and their parameter gradients add up to those
/// of one pass over the whole batch.
#[derive(Default)]
pub struct ShardLoss {
    steps: Vec<(SiSums, Vec<GradientSums>)>,
}

impl ShardLoss {
    pub fn add(&mut self, pred: Tensor<4>, target: Tensor<4>, config: &LossConfig) {
        let si = SiSums::new(pred.clone(), target.clone());
        self.steps.push((si, gradient_sums(pred, target, config)));
    }

    /// The sums as numbers, to be pooled with the other shards'.
    pub fn values(&self) -> ShardValues {
        let read = scalar;
        ShardValues {
            steps: self
                .steps
                .iter()
                .map(|(si, grad)| StepValues {
                    delta: read(&si.delta),
                    delta_sq: read(&si.delta_sq),
                    count: read(&si.count),
                    gradient: grad
                        .iter()
                        .map(|g| [read(&g.abs), read(&g.count)])
                        .collect(),
                })
                .collect(),
        }
    }
}

/// The values of a [`ShardLoss`].
#[derive(Debug, Clone, PartialEq)]
pub struct ShardValues {
    steps: Vec<StepValues>,
}

#[derive(Debug, Clone, PartialEq)]
struct StepValues {
    delta: f64,
    delta_sq: f64,
    count: f64,
    /// `[Σ|g|, count]` per pooling factor used.
    gradient: Vec<[f64; 2]>,
}

/// A sequence loss's value, its two terms kept apart for the log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossValues {
    pub total: f64,
    pub scale_invariant: f64,
    pub gradient: f64,
}

/// The whole batch's loss sums: every shard's added up.
#[derive(Debug, Clone)]
pub struct PooledLoss {
    /// Sequences in the whole batch (the gradient term's `B`).
    batch: usize,
    steps: Vec<StepValues>,
}

impl PooledLoss {
    /// `None` without steps, or when the shards disagree on the steps or the pooling factors.
    pub fn new(batch: usize, shards: &[ShardValues]) -> Option<Self> {
        let (first, rest) = shards.split_first()?;
        if first.steps.is_empty() {
            return None;
        }
        let mut steps = first.steps.clone();
        for shard in rest {
            if shard.steps.len() != steps.len() {
                return None;
            }
            for (sum, s) in steps.iter_mut().zip(&shard.steps) {
                if s.gradient.len() != sum.gradient.len() {
                    return None;
                }
                sum.delta += s.delta;
                sum.delta_sq += s.delta_sq;
                sum.count += s.count;
                for (g, h) in sum.gradient.iter_mut().zip(&s.gradient) {
                    g[0] += h[0];
                    g[1] += h[1];
                }
            }
        }
        Some(Self { batch, steps })
    }

    /// `mean(δ)` and `mean(δ²) − λ·mean(δ)²` of a step, and the count they divide by.
    fn si_moments(step: &StepValues, config: &LossConfig) -> (f64, f64, f64) {
        let count = step.count.max(1.0);
        let mean = step.delta / count;
        (
            mean,
            step.delta_sq / count - config.lambda * mean * mean,
            count,
        )
    }

    /// `Σ_t SI_t / L + g·Σ_t G_t / L` of the whole batch, as [`scale_invariant`] and
    /// [`multi_scale_gradient`] compute it on one pass.
    pub fn value(&self, config: &LossConfig) -> LossValues {
        let n = self.steps.len() as f64;
        let (mut si, mut grad) = (0.0, 0.0);
        for step in &self.steps {
            let (_, var, _) = Self::si_moments(step, config);
            si += config.si_weight * var.max(SI_FLOOR).sqrt();
            grad += self.gradient_term(step);
        }
        let (si, grad) = (si / n, grad / n);
        LossValues {
            total: si + config.gradient_weight * grad,
            scale_invariant: si,
            gradient: grad,
        }
    }

    fn gradient_term(&self, step: &StepValues) -> f64 {
        if step.gradient.is_empty() {
            return 0.0;
        }
        let b2 = (self.batch * 2) as f64;
        let sum: f64 = step
            .gradient
            .iter()
            .map(|[abs, count]| abs / count.max(1.0) * b2)
            .sum();
        sum / step.gradient.len() as f64
    }

    /// A scalar whose gradient with respect to `shard`'s predictions is the whole batch's
    /// loss's: each pooled quantity's derivative taken at the batch's values, times the
    /// shard's sums. Its value means nothing.
    pub fn surrogate(&self, shard: ShardLoss, config: &LossConfig) -> Option<Tensor<1>> {
        if shard.steps.len() != self.steps.len() {
            return None;
        }
        let n = self.steps.len() as f64;
        let b2 = (self.batch * 2) as f64;
        let mut total: Option<Tensor<1>> = None;
        for ((si, grads), step) in shard.steps.into_iter().zip(&self.steps) {
            // d(w·sqrt(v))/dv = w / (2·sqrt(v)); v = S2/N − λ(S1/N)²; 0 below the floor,
            // where the clamp stops the gradient.
            let (mean, var, count) = Self::si_moments(step, config);
            let dv = if var > SI_FLOOR {
                config.si_weight / (2.0 * var.sqrt()) / n
            } else {
                0.0
            };
            let mut term = si.delta_sq.mul_scalar(dv / count)
                + si.delta
                    .mul_scalar(-dv * 2.0 * config.lambda * mean / count);
            let used = step.gradient.len() as f64;
            for (g, [_, count]) in grads.into_iter().zip(&step.gradient) {
                let w = config.gradient_weight * b2 / count.max(1.0) / used / n;
                term = term + g.abs.mul_scalar(w);
            }
            total = Some(match total {
                Some(t) => t + term,
                None => term,
            });
        }
        total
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
        super::scalar(&t)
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
    fn lambda_sets_how_much_a_wrong_scale_costs() {
        // A prediction off by a constant 0.2 in log depth everywhere: δ = 0.2, so mean δ² =
        // mean(δ)² = 0.04 and the term is 10·sqrt((1 − λ)·0.04) = 2·sqrt(1 − λ).
        let pred = map(&[0.5, 0.6, 0.7, 0.8], 2, 2);
        let target = map(&[0.3, 0.4, 0.5, 0.6], 2, 2);
        for (lambda, want) in [
            (0.0, 2.0),
            (0.85, 2.0 * 0.15f64.sqrt()),
            (0.5, 2.0 * 0.5f64.sqrt()),
        ] {
            let config = LossConfig {
                lambda,
                ..LossConfig::default()
            };
            let v = scalar(scale_invariant(pred.clone(), target.clone(), &config));
            assert!((v - want).abs() < 1e-4, "λ {lambda}: {v} against {want}");
        }
        // At λ = 1 only the floor is left: a constant offset costs nothing.
        let config = LossConfig {
            lambda: 1.0,
            ..LossConfig::default()
        };
        assert!(scalar(scale_invariant(pred, target, &config)) < 1e-4);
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

    /// Pseudo-random values in [-0.2, 1.2) with some NaN, fixed by `seed`.
    fn values(n: usize, seed: u32, nan_every: usize) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let h = (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(seed.wrapping_mul(40_503));
                if nan_every > 0 && i % nan_every == 3 {
                    f32::NAN
                } else {
                    (h >> 8) as f32 / (1u32 << 24) as f32 * 1.4 - 0.2
                }
            })
            .collect()
    }

    #[test]
    fn shards_get_the_whole_batchs_gradient() {
        // A batch of 3 maps of 16×16 over 2 steps, with targets outside (0, 1) and NaN:
        // the loss of one pass over the batch against the same batch cut into shards of 2 and 1.
        let device = Device::flex().autodiff();
        let config = LossConfig::default();
        let (b, h, w) = (3, 16, 16);
        let n = h * w;
        let tensor = |v: Vec<f32>, b: usize| {
            Tensor::<4>::from_data(TensorData::new(v, [b, 1, h, w]), &device)
        };
        let preds: Vec<Vec<f32>> = (0..2).map(|t| values(b * n, 10 + t, 0)).collect();
        let targets: Vec<Vec<f32>> = (0..2).map(|t| values(b * n, 20 + t, 37)).collect();

        let whole: Vec<Tensor<4>> = preds
            .iter()
            .map(|p| tensor(p.clone(), b).require_grad())
            .collect();
        let mut builder = SequenceLossBuilder::default();
        for (p, y) in whole.iter().zip(&targets) {
            builder.add(p.clone(), tensor(y.clone(), b), &config);
        }
        let loss = builder.finish(&config).unwrap();
        let expected_total = scalar(loss.total.clone());
        let grads = loss.total.backward();
        let expected: Vec<Vec<f32>> = whole
            .iter()
            .map(|p| {
                p.grad(&grads)
                    .unwrap()
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap()
            })
            .collect();

        let cuts = [(0, 2), (2, 3)];
        let mut shard_preds = Vec::new();
        let mut shards = Vec::new();
        for &(lo, hi) in &cuts {
            let mut shard = ShardLoss::default();
            let ps: Vec<Tensor<4>> = (0..2)
                .map(|t| tensor(preds[t][lo * n..hi * n].to_vec(), hi - lo).require_grad())
                .collect();
            for (t, p) in ps.iter().enumerate() {
                shard.add(
                    p.clone(),
                    tensor(targets[t][lo * n..hi * n].to_vec(), hi - lo),
                    &config,
                );
            }
            shard_preds.push(ps);
            shards.push(shard);
        }
        let values: Vec<ShardValues> = shards.iter().map(ShardLoss::values).collect();
        let pooled = PooledLoss::new(b, &values).unwrap();
        let v = pooled.value(&config);
        assert!(
            (v.total - expected_total).abs() < 1e-5 * expected_total,
            "{} vs {expected_total}",
            v.total
        );
        assert!((v.total - (v.scale_invariant + 0.25 * v.gradient)).abs() < 1e-9);

        for ((&(lo, hi), shard), ps) in cuts.iter().zip(shards).zip(&shard_preds) {
            let grads = pooled.surrogate(shard, &config).unwrap().backward();
            for (t, p) in ps.iter().enumerate() {
                let got = p
                    .grad(&grads)
                    .unwrap()
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap();
                let want = &expected[t][lo * n..hi * n];
                let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
                assert!(scale > 0.0);
                for (g, e) in got.iter().zip(want) {
                    assert!((g - e).abs() <= 1e-4 * scale, "step {t}: {g} vs {e}");
                }
            }
        }
    }

    #[test]
    fn pooling_refuses_shards_that_disagree() {
        let config = LossConfig::default();
        let t = map(&[0.5; 16], 4, 4);
        let mut one = ShardLoss::default();
        one.add(t.clone(), t.clone(), &config);
        let mut two = ShardLoss::default();
        two.add(t.clone(), t.clone(), &config);
        two.add(t.clone(), t.clone(), &config);
        assert!(PooledLoss::new(2, &[one.values(), two.values()]).is_none());
        assert!(PooledLoss::new(1, &[]).is_none());
        assert!(PooledLoss::new(1, &[ShardLoss::default().values()]).is_none());
    }
}
