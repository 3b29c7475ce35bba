//! The training loop: one [`Trainer::step`] is one optimiser step over a batch of sequences.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use std::sync::{mpsc, Arc};

use super::dataset::{mix, Augmentation, Batch, Recording, SequenceRef, TrainingSet};
use super::loss::{
    scalar, LossConfig, LossValues, PooledLoss, SequenceLossBuilder, ShardLoss, ShardValues,
};
use super::schedule::OneCycle;
use super::{Budget, TrainConfig, TrainError};
use crate::eval::{EmptyMask, EvalConfig, Evaluator, Metrics, Units};
use crate::model::head::PixelWindow;
use crate::model::{Ereformer, EreformerConfig, RecurrentState};
use crate::weights::param_id_for;

/// One sequence of a step's batch, how it is transformed and, with a loss window, where
/// the window is at each of its steps.
struct Pick {
    seq: SequenceRef,
    augmentation: Augmentation,
    windows: Option<Vec<PixelWindow>>,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepStats {
    /// The step just taken (0-based).
    pub step: u64,
    pub epoch: u64,
    pub lr: f64,
    pub loss: f64,
    pub scale_invariant: f64,
    pub gradient: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

/// Validation metrics and the loss on the validation recordings.
#[derive(Debug, Clone)]
pub struct Validation {
    pub metrics: Metrics,
    pub loss: f64,
}

/// A network being trained, its optimiser and where it is in the schedule.
pub struct Trainer {
    pub(super) model: Ereformer,
    pub(super) model_config: EreformerConfig,
    pub(super) optim: ModuleOptimizer,
    pub(super) config: TrainConfig,
    pub(super) data: TrainingSet,
    pub(super) device: Device,
    pub(super) step: u64,
    schedule: OneCycle,
    /// Batches in an epoch: counted once, since the data and the batch size are fixed here and
    /// counting walks a whole epoch's batching.
    steps_per_epoch: u64,
    /// The training set's mean normalised log depth: the constant validation compares against.
    mean_depth: Option<f32>,
}

impl Trainer {
    /// `model` must live on an autodiff device (`Device::flex().autodiff()`, …).
    pub fn new(
        model: Ereformer,
        model_config: EreformerConfig,
        config: TrainConfig,
        data: TrainingSet,
    ) -> Result<Self, TrainError> {
        let device = model.head.norm.gamma.val().device();
        if !device.is_autodiff() {
            return Err(TrainError::Config(
                "the network must be on an autodiff device to train".into(),
            ));
        }
        if config.batch_size == 0 {
            return Err(TrainError::Config("the batch size must be ≥ 1".into()));
        }
        config.loss.check()?;
        if let Some((h, w)) = config.loss_window {
            if h == 0 || w == 0 {
                return Err(TrainError::Config(format!(
                    "the loss window {h}x{w} is empty; each side must be ≥ 1"
                )));
            }
        }
        let channels = config.data.representation.channels();
        if channels != model_config.in_chans {
            return Err(TrainError::Config(format!(
                "representation `{}` has {channels} channels but the network takes {}",
                config.data.representation, model_config.in_chans
            )));
        }
        let per_epoch = data.batches_per_epoch(config.batch_size);
        if per_epoch == 0 {
            let of_a_size = if config.data.crop.is_none() {
                " of one size"
            } else {
                ""
            };
            return Err(TrainError::Config(format!(
                "the training set has {} sequence(s) of {} items; a batch needs {}{of_a_size}",
                data.sequences.len(),
                config.data.sequence_length,
                config.batch_size
            )));
        }
        let total = match config.budget {
            Budget::Steps(n) => n,
            Budget::Epochs(e) => e * per_epoch as u64,
        };
        if total == 0 {
            return Err(TrainError::Config("nothing to train: 0 steps".into()));
        }
        let model = freeze(model, &config.frozen)?;
        let optim = AdamWConfig::new()
            .with_beta_1(config.beta1 as f32)
            .with_beta_2(config.beta2 as f32)
            .with_epsilon(config.epsilon as f32)
            .with_weight_decay(config.weight_decay as f32)
            .with_amsgrad(config.amsgrad)
            .init();
        let mean_depth = data.mean_normalized_depth();
        Ok(Self {
            mean_depth,
            model,
            model_config,
            optim,
            schedule: OneCycle::new(config.lr, total),
            steps_per_epoch: per_epoch as u64,
            config,
            data,
            device,
            step: 0,
        })
    }

    pub fn model(&self) -> &Ereformer {
        &self.model
    }

    /// The training set's mean normalised log depth over valid pixels (`None` without any),
    /// scored as a constant prediction beside every validation.
    pub fn mean_normalized_depth(&self) -> Option<f32> {
        self.mean_depth
    }

    pub fn model_config(&self) -> &EreformerConfig {
        &self.model_config
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Steps taken so far.
    pub fn steps_done(&self) -> u64 {
        self.step
    }

    pub fn total_steps(&self) -> u64 {
        self.schedule.total_steps
    }

    pub fn steps_per_epoch(&self) -> u64 {
        self.steps_per_epoch
    }

    pub fn is_done(&self) -> bool {
        self.step >= self.total_steps()
    }

    /// The sequences and augmentations of step `step`: a function of the seed and the step
    /// alone, which is the whole random state a resumed run needs.
    fn picks(&self, step: u64) -> Vec<Pick> {
        let per_epoch = self.steps_per_epoch();
        let (epoch, k) = (step / per_epoch, (step % per_epoch) as usize);
        let batches = self
            .data
            .epoch_batches(self.config.batch_size, self.config.seed, epoch);
        batches[k]
            .iter()
            .enumerate()
            .map(|(j, &i)| {
                let seq = self.data.sequences[i];
                let mut rng = ChaCha8Rng::seed_from_u64(mix(self.config.seed, step, j as u64));
                let augmentation = self.data.augmentation(seq, &mut rng);
                // Drawn after the augmentation, which is therefore the same with and
                // without a loss window.
                let windows = self.config.loss_window.map(|size| {
                    let frame = self.data.train_size(seq);
                    (0..self.config.data.sequence_length)
                        .map(|_| random_window(frame, size, &mut rng))
                        .collect()
                });
                Pick {
                    seq,
                    augmentation,
                    windows,
                }
            })
            .collect()
    }

    /// Threads a step's batch is split over.
    fn threads(&self) -> usize {
        let wanted = match self.config.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        wanted.clamp(1, self.config.batch_size.max(1))
    }

    /// One optimiser step: forward through the L steps of a batch with the state reset before
    /// the first and carried through the rest, one backward, clipping, AdamW.
    ///
    /// The batch's sequences are split over [`TrainConfig::threads`] threads; each runs its
    /// share forward and backward on a graph of its own, differentiating the share's part of
    /// the whole batch's loss ([`PooledLoss::surrogate`]), and the gradients are added up.
    pub fn step(&mut self) -> Result<StepStats, TrainError> {
        let step = self.step;
        let (values, mut grads) = self.gradients()?;
        if !values.total.is_finite() {
            return Err(TrainError::NonFinite {
                step,
                value: values.total,
            });
        }
        let grad_norm = clip_global_norm(&self.model, &mut grads, self.config.grad_clip);
        let lr = self.schedule.lr(step);
        self.model = self.optim.step(lr, self.model.clone(), grads);
        self.step += 1;
        Ok(StepStats {
            step,
            epoch: step / self.steps_per_epoch(),
            lr,
            loss: values.total,
            scale_invariant: values.scale_invariant,
            gradient: values.gradient,
            grad_norm,
        })
    }

    /// The loss of the next step's batch and its gradient with respect to every parameter,
    /// before clipping; nothing is updated.
    pub fn gradients(&self) -> Result<(LossValues, GradientsParams), TrainError> {
        let picks = self.picks(self.step);
        let per_thread = picks.len().div_ceil(self.threads());
        let shards: Vec<(Batch, Option<Vec<Vec<PixelWindow>>>)> = picks
            .chunks(per_thread)
            .map(|c| {
                let items: Vec<_> = c.iter().map(|p| (p.seq, p.augmentation)).collect();
                let windows = c.iter().map(|p| p.windows.clone()).collect();
                Ok((self.data.batch(&items)?, windows))
            })
            .collect::<Result<_, TrainError>>()?;
        let no_steps = || TrainError::Config("a sequence needs at least one step".into());
        std::thread::scope(|scope| {
            let mut workers = Vec::new();
            for (shard, windows) in shards {
                let (values_tx, values_rx) = mpsc::channel();
                let (pooled_tx, pooled_rx) = mpsc::channel::<Arc<PooledLoss>>();
                // Fresh leaves: every parameter of `self.model` is the root of a graph of its
                // own, which the shards' graphs would otherwise be merged into (and their
                // backward passes serialised on its lock). The ids stay, so the gradients
                // still name `self.model`'s parameters.
                let model = self.model.clone().fork(&self.device);
                let (device, loss_config) = (self.device.clone(), self.config.loss);
                let work = move || -> Result<GradientsParams, TrainError> {
                    let windows = windows.as_deref();
                    let loss = shard_forward(&model, shard, windows, &device, &loss_config);
                    // The main thread hangs up when another shard failed.
                    let _ = values_tx.send(loss.values());
                    let Ok(pooled) = pooled_rx.recv() else {
                        return Err(TrainError::Config("another shard failed".into()));
                    };
                    let surrogate = pooled.surrogate(loss, &loss_config).ok_or_else(no_steps)?;
                    Ok(GradientsParams::from_grads(surrogate.backward(), &model))
                };
                let handle = std::thread::Builder::new()
                    .name("ereformer-train".into())
                    .stack_size(WORKER_STACK)
                    .spawn_scoped(scope, work)
                    .map_err(|e| TrainError::Config(format!("starting a training thread: {e}")))?;
                workers.push((handle, values_rx, pooled_tx));
            }
            let values: Vec<ShardValues> = workers
                .iter()
                .filter_map(|(_, rx, _)| rx.recv().ok())
                .collect();
            let pooled = (values.len() == workers.len())
                .then(|| PooledLoss::new(picks.len(), &values))
                .flatten()
                .map(Arc::new);
            if let Some(pooled) = &pooled {
                for (_, _, tx) in &workers {
                    let _ = tx.send(pooled.clone());
                }
            }
            let mut total: Option<GradientsParams> = None;
            let mut failure = None;
            for (handle, rx, tx) in workers {
                drop((rx, tx));
                match handle.join() {
                    Ok(Ok(g)) => {
                        total = Some(match total {
                            Some(sum) => add_gradients(&self.model, sum, g),
                            None => g,
                        })
                    }
                    Ok(Err(e)) => failure = failure.or(Some(e)),
                    Err(_) => {
                        failure = failure.or(Some(TrainError::Config(
                            "a training thread panicked".into(),
                        )))
                    }
                }
            }
            if let Some(e) = failure {
                return Err(e);
            }
            let pooled = pooled.ok_or_else(no_steps)?;
            Ok((pooled.value(&self.config.loss), total.ok_or_else(no_steps)?))
        })
    }

    /// Runs the network over each recording from start to end with the state carried (as at
    /// test time), on the centre crop of the training size (whole frames when training on
    /// whole frames), and scores it with the reference's metrics (frames without pixels in a
    /// group are left out of that group).
    pub fn validate(&self, recordings: &[Recording]) -> Result<Validation, TrainError> {
        let model = self.model.valid();
        let channels = self.config.data.representation.channels();
        let norm = self.config.data.normalization;
        let mut evaluator = Evaluator::new(EvalConfig {
            clip_distance: norm.clip_distance,
            reg_factor: norm.reg_factor,
            units: Units::Normalized,
            empty_mask: EmptyMask::Skip,
            constant_baseline: self.mean_depth,
            ..EvalConfig::default()
        });
        let mut loss_sum = 0.0;
        let mut frames = 0usize;
        for rec in recordings {
            let (h, w) = rec.size;
            let (ch, cw) = self.config.data.crop.unwrap_or(rec.size);
            if h < ch || w < cw {
                return Err(TrainError::Data {
                    path: rec.path.clone(),
                    reason: format!("the {ch}x{cw} crop does not fit the {h}x{w} sensor"),
                });
            }
            let (r0, c0) = ((h - ch) / 2, (w - cw) / 2);
            let res = model.resolution(ch, cw);
            let device = model.head.norm.gamma.val().device();
            let mut state = RecurrentState::default();
            for item in &rec.items {
                let input: Vec<f32> = item
                    .input
                    .slice(ndarray::s![.., r0..r0 + ch, c0..c0 + cw])
                    .iter()
                    .copied()
                    .collect();
                let target = Array2::from_shape_fn((ch, cw), |(i, j)| {
                    norm.to_normalized(item.depth_m[[r0 + i, c0 + j]])
                });
                let x =
                    Tensor::<4>::from_data(TensorData::new(input, [1, channels, ch, cw]), &device);
                let (pred, next) = model.forward(x, &state, &res, None);
                state = next;
                let y = Tensor::<4>::from_data(
                    TensorData::new(target.iter().copied().collect::<Vec<_>>(), [1, 1, ch, cw]),
                    &device,
                );
                let mut step_loss = SequenceLossBuilder::default();
                step_loss.add(pred.clone(), y, &self.config.loss);
                if let Some(l) = step_loss.finish(&self.config.loss) {
                    loss_sum += scalar(&l.total);
                    frames += 1;
                }
                let values = pred
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| {
                        TrainError::Config(format!("reading the prediction back: {e:?}"))
                    })?;
                let pred = Array2::from_shape_vec((ch, cw), values)
                    .map_err(|e| TrainError::Config(e.to_string()))?;
                evaluator.add_frame(pred.view(), target.view())?;
            }
        }
        Ok(Validation {
            metrics: evaluator.finish(),
            loss: loss_sum / frames.max(1) as f64,
        })
    }
}

/// `model` with the parameters under `prefixes` (checkpoint keys) no longer requiring a
/// gradient; a prefix that names no parameter is an error.
fn freeze(model: Ereformer, prefixes: &[String]) -> Result<Ereformer, TrainError> {
    if prefixes.is_empty() {
        return Ok(model);
    }
    let keys: Vec<&str> = model.keys.iter().map(|e| e.key.as_str()).collect();
    if let Some(p) = prefixes
        .iter()
        .find(|p| !keys.iter().any(|k| k.starts_with(p.as_str())))
    {
        return Err(TrainError::Config(format!(
            "no parameter of the network is named `{p}…` to freeze"
        )));
    }
    let ids: std::collections::HashSet<ParamId> = keys
        .iter()
        .filter(|k| prefixes.iter().any(|p| k.starts_with(p.as_str())))
        .map(|k| param_id_for(k))
        .collect();
    struct Freeze(std::collections::HashSet<ParamId>);
    impl ModuleMapper for Freeze {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if self.0.contains(&param.id) {
                param.set_require_grad(false)
            } else {
                param
            }
        }
    }
    Ok(model.map(&mut Freeze(ids)))
}

/// Stack of a training thread: burn's backward walks the graph of L steps.
const WORKER_STACK: usize = 64 << 20;

/// A shard's L steps forward, the state reset before the first and carried through the rest.
/// The windows of a shard's items are `windows[item][step]`; without them the loss is on
/// whole frames.
fn shard_forward(
    model: &Ereformer,
    batch: Batch,
    windows: Option<&[Vec<PixelWindow>]>,
    device: &Device,
    config: &LossConfig,
) -> ShardLoss {
    let shape4 = |c: usize| [batch.batch, c, batch.height, batch.width];
    // The resized position embeddings depend on the parameters: rebuilt on every graph so
    // that their gradients reach `pos_embed_i`.
    let res = model.resolution(batch.height, batch.width);
    let mut state = RecurrentState::default();
    let mut loss = ShardLoss::default();
    for (t, s) in batch.steps.into_iter().enumerate() {
        let x = Tensor::<4>::from_data(TensorData::new(s.input, shape4(batch.channels)), device);
        let y = Tensor::<4>::from_data(TensorData::new(s.target, shape4(1)), device);
        let (pred, y, next) = match windows {
            Some(windows) => {
                let at_t: Vec<PixelWindow> = windows.iter().map(|w| w[t]).collect();
                let (pred, next) = model.forward_windows(x, &state, &res, &at_t);
                (pred, crop_windows(y, &at_t), next)
            }
            None => {
                let (pred, next) = model.forward(x, &state, &res, None);
                (pred, y, next)
            }
        };
        state = next;
        loss.add(pred, y, config);
    }
    loss
}

/// A window of `size` (each side at most the frame's) at a uniformly drawn place in `frame`.
fn random_window(frame: (usize, usize), size: (usize, usize), rng: &mut ChaCha8Rng) -> PixelWindow {
    let (height, width) = (size.0.min(frame.0), size.1.min(frame.1));
    PixelWindow {
        row0: rng.random_range(0..=frame.0 - height),
        col0: rng.random_range(0..=frame.1 - width),
        height,
        width,
    }
}

/// `[B, C, H, W]` → the window of each item, `[B, C, h, w]`.
fn crop_windows(maps: Tensor<4>, windows: &[PixelWindow]) -> Tensor<4> {
    let [_, c, _, _] = maps.dims();
    let crops = windows
        .iter()
        .enumerate()
        .map(|(i, w)| {
            maps.clone().slice([
                i..i + 1,
                0..c,
                w.row0..w.row0 + w.height,
                w.col0..w.col0 + w.width,
            ])
        })
        .collect();
    Tensor::cat(crops, 0)
}

/// `a + b`, parameter by parameter.
fn add_gradients(
    model: &Ereformer,
    mut a: GradientsParams,
    mut b: GradientsParams,
) -> GradientsParams {
    struct Add<'a> {
        a: &'a mut GradientsParams,
        b: &'a mut GradientsParams,
    }
    impl ModuleMapper for Add<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let sum = match (self.a.remove::<D>(param.id), self.b.remove::<D>(param.id)) {
                (Some(x), Some(y)) => Some(x + y),
                (x, y) => x.or(y),
            };
            if let Some(g) = sum {
                self.a.register(param.id, g);
            }
            param
        }
    }
    // Only the gradients change; the mapped copy of the network is dropped.
    let _ = model.clone().map(&mut Add {
        a: &mut a,
        b: &mut b,
    });
    a
}

/// PyTorch's `clip_grad_norm_(params, max_norm)`: one norm over every gradient, and every
/// gradient scaled by `max_norm / (norm + 1e-6)` when that is below 1 (burn's own clipping
/// works per parameter). Returns the norm before clipping.
fn clip_global_norm(model: &Ereformer, grads: &mut GradientsParams, max_norm: Option<f64>) -> f64 {
    // Summed on the device and read back once, not once per parameter.
    struct SumSquares<'a> {
        grads: &'a GradientsParams,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for SumSquares<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let s = g.square().sum();
                self.total = Some(match self.total.take() {
                    Some(t) => t + s,
                    None => s,
                });
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f64,
    }
    impl ModuleMapper for Scale<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g.mul_scalar(self.factor));
            }
            param
        }
    }
    let mut sum = SumSquares { grads, total: None };
    model.visit(&mut sum);
    let norm = sum.total.as_ref().map_or(0.0, scalar).sqrt();
    if let Some(max) = max_norm {
        let factor = max / (norm + 1e-6);
        if factor < 1.0 {
            // Only the gradients change; the mapped copy of the network is dropped.
            let _ = model.clone().map(&mut Scale { grads, factor });
        }
    }
    norm
}
