//! Training: pairing bins with depth stamps, a loss that falls on a fixed sequence, exact
//! resumption, the loss on a window, and the Microsoft Swin encoder round trip.

mod common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use common::{golden, write_raw_safetensors, TrainingMcap};
use ereformer_core::model::head::PixelWindow;
use ereformer_core::model::{Ereformer, Preset, RecurrentState};
use ereformer_core::train::{
    Budget, DatasetConfig, LossConfig, Recording, TrainConfig, TrainError, Trainer, TrainingSet,
};
use ereformer_core::weights::swin::to_microsoft;
use ereformer_core::weights::{init_encoder, Checkpoint, TensorValues};

fn small_mcap(dir: &std::path::Path, frames: usize) -> std::path::PathBuf {
    let path = dir.join("train.mcap");
    TrainingMcap::small(frames).write(&path);
    path
}

fn data_config(l: usize) -> DatasetConfig {
    DatasetConfig {
        sequence_length: l,
        crop: Some((32, 48)),
        scales: vec![1.0],
        flip: false,
        ..DatasetConfig::default()
    }
}

#[test]
fn each_bin_holds_the_events_since_the_previous_depth_stamp() {
    let dir = tempfile::tempdir().unwrap();
    let spec = TrainingMcap {
        frames: 6,
        height: 32,
        width: 48,
        t0_ns: 1_600_000_000_000_000_000,
        period_ns: 50_000_000,
    };
    let path = dir.path().join("pairs.mcap");
    spec.write(&path);
    let rec = Recording::load(&path, &data_config(2)).unwrap();
    assert_eq!(rec.size, (32, 48));
    // The first depth map opens the first interval and is not an item.
    assert_eq!(rec.items.len(), 5);
    for (j, item) in rec.items.iter().enumerate() {
        let k = j + 1;
        assert_eq!(item.stamp_ns, spec.stamp_ns(k));
        let expected = spec.depth(k);
        assert!(item
            .depth_m
            .iter()
            .zip(expected.iter())
            .all(|(a, b)| a == b || (a.is_nan() && b.is_nan())));
        // Interval k has k + 1 events, all in column k, rows 0..k+1: the frame is white
        // everywhere else.
        let (_, h, w) = item.input.dim();
        let marked: Vec<(usize, usize)> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (y, x)))
            .filter(|&(y, x)| (0..3).any(|c| item.input[[c, y, x]] < 1.0))
            .collect();
        assert_eq!(marked.len(), k + 1, "item {j}");
        assert!(marked.iter().all(|&(y, x)| x == k && y <= k));
    }
}

fn tiny_trainer(path: &std::path::Path, steps: u64, lr: f64, l: usize) -> Trainer {
    tiny_trainer_with(path, steps, lr, l, 1, 1)
}

fn tiny_trainer_with(
    path: &std::path::Path,
    steps: u64,
    lr: f64,
    l: usize,
    batch_size: usize,
    threads: usize,
) -> Trainer {
    let device = Device::flex().autodiff();
    let config = Preset::Tiny.config();
    let (_, checkpoint) = Ereformer::initialize(&config, 3, &Device::flex()).unwrap();
    let model = Ereformer::load(&checkpoint, &config, &device).unwrap();
    let data = TrainingSet::load(&[path.to_owned()], &data_config(l)).unwrap();
    let train = TrainConfig {
        data: data_config(l),
        batch_size,
        budget: Budget::Steps(steps),
        lr,
        weight_decay: 0.0,
        threads,
        ..TrainConfig::default()
    };
    Trainer::new(model, config, train, data).unwrap()
}

#[test]
fn twenty_steps_on_one_sequence_lower_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 4);
    // One sequence of 3 steps, seen 20 times.
    let mut trainer = tiny_trainer(&path, 20, 3e-3, 3);
    let losses: Vec<f64> = (0..20).map(|_| trainer.step().unwrap().loss).collect();
    let first = losses[0];
    let last = losses[17..].iter().sum::<f64>() / 3.0;
    assert!(last < 0.7 * first, "loss did not drop by 30 %: {losses:?}");
}

fn weights_of(trainer: &Trainer) -> std::collections::BTreeMap<String, Vec<f32>> {
    trainer
        .model()
        .export()
        .unwrap()
        .into_iter()
        .filter_map(|(k, t)| match t.values {
            TensorValues::F32(v) => Some((k, v)),
            TensorValues::I64(_) => None,
        })
        .collect()
}

/// Every parameter's gradient, by weight name order of the visit.
fn gradients_of(trainer: &Trainer, grads: &GradientsParams) -> Vec<Vec<f32>> {
    struct Collect<'a> {
        grads: &'a GradientsParams,
        out: Vec<Vec<f32>>,
    }
    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.out.push(g.into_data().try_into_vec::<f32>().unwrap());
            }
        }
    }
    let mut collect = Collect {
        grads,
        out: Vec::new(),
    };
    trainer.model().visit(&mut collect);
    collect.out
}

#[test]
fn a_batch_split_over_threads_has_the_whole_batchs_gradient() {
    // Batch 3 (3 sequences of 2 steps) on one thread, then on two (shards of 2 and 1) and
    // three: the same loss and the same gradient for every parameter.
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 7);
    let one = tiny_trainer_with(&path, 1, 1e-3, 2, 3, 1);
    let (loss, grads) = one.gradients().unwrap();
    let expected = gradients_of(&one, &grads);
    assert!(expected.len() > 100, "{} gradients", expected.len());
    for threads in [2, 3] {
        let split = tiny_trainer_with(&path, 1, 1e-3, 2, 3, threads);
        let (l, g) = split.gradients().unwrap();
        assert!(
            (l.total - loss.total).abs() <= 1e-5 * loss.total,
            "{l:?} vs {loss:?}"
        );
        assert!((l.gradient - loss.gradient).abs() <= 1e-5 * loss.gradient.max(1e-6));
        let got = gradients_of(&split, &g);
        assert_eq!(got.len(), expected.len());
        for (i, (a, b)) in expected.iter().zip(&got).enumerate() {
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
            let diff = common::max_abs_diff(a, b);
            assert!(
                diff <= 2e-4 * scale,
                "parameter {i}, {threads} threads: {diff} (max {scale})"
            );
        }
    }
}

#[test]
fn resuming_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 5);
    let mut straight = tiny_trainer(&path, 4, 1e-3, 2);
    for _ in 0..4 {
        straight.step().unwrap();
    }
    let mut first = tiny_trainer(&path, 4, 1e-3, 2);
    first.step().unwrap();
    first.step().unwrap();
    let ckpt = dir.path().join("step-000002.safetensors");
    first.save(&ckpt, false).unwrap();
    // Saving again without force is refused.
    assert!(first.save(&ckpt, false).is_err());

    let device = Device::flex().autodiff();
    let checkpoint = Checkpoint::open(&ckpt).unwrap();
    let config = ereformer_core::model::EreformerConfig::resolve(&checkpoint, None, None).unwrap();
    let model = Ereformer::load(&checkpoint, &config, &device).unwrap();
    let data = TrainingSet::load(&[path.clone()], &data_config(2)).unwrap();
    let mut resumed = Trainer::new(model, config, first.config().clone(), data).unwrap();
    resumed.restore(&ckpt).unwrap();
    assert_eq!(resumed.steps_done(), 2);
    resumed.step().unwrap();
    resumed.step().unwrap();
    let (a, b) = (weights_of(&straight), weights_of(&resumed));
    assert_eq!(a.len(), b.len());
    for (key, va) in &a {
        let diff = common::max_abs_diff(va, &b[key]);
        assert!(diff <= 1e-6, "{key}: {diff}");
    }
    // A different total is a different schedule: refused.
    let mut other = tiny_trainer(&path, 5, 1e-3, 2);
    assert!(other
        .restore(&ckpt)
        .unwrap_err()
        .to_string()
        .contains("total steps"));
}

#[test]
fn whole_frames_of_two_sensor_sizes_train_and_validate_at_their_own_size() {
    let dir = tempfile::tempdir().unwrap();
    let small = small_mcap(dir.path(), 5);
    let large = dir.path().join("large.mcap");
    TrainingMcap {
        frames: 5,
        height: 40,
        width: 56,
        t0_ns: 1_600_000_000_000_000_000,
        period_ns: 50_000_000,
    }
    .write(&large);
    let data_config = DatasetConfig {
        crop: None,
        scales: vec![1.0, 1.2],
        ..data_config(2)
    };
    let data = TrainingSet::load(&[small.clone(), large.clone()], &data_config).unwrap();
    // Two sequences of 2 at each size, batches of 2: one batch per size and epoch.
    assert_eq!(data.batches_per_epoch(2), 2);
    let device = Device::flex().autodiff();
    let config = Preset::Tiny.config();
    let (_, checkpoint) = Ereformer::initialize(&config, 3, &Device::flex()).unwrap();
    let model = Ereformer::load(&checkpoint, &config, &device).unwrap();
    let train = TrainConfig {
        data: data_config.clone(),
        batch_size: 2,
        budget: Budget::Epochs(2),
        lr: 1e-3,
        threads: 2,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(model, config, train, data).unwrap();
    assert_eq!(trainer.total_steps(), 4);
    while !trainer.is_done() {
        let stats = trainer.step().unwrap();
        assert!(stats.loss.is_finite() && stats.grad_norm > 0.0, "{stats:?}");
    }
    // Validation runs each recording whole: 4 frames of 32x48 and 4 of 40x56.
    let val: Vec<Recording> = [&small, &large]
        .iter()
        .map(|p| Recording::load(p, &data_config).unwrap())
        .collect();
    let v = trainer.validate(&val).unwrap();
    assert_eq!(v.metrics.frames, 8);
    assert!(v.loss.is_finite());
    // A checkpoint of whole-frame training does not resume a cropped run.
    let ckpt = dir.path().join("step-000004.safetensors");
    trainer.save(&ckpt, false).unwrap();
    let mut cropped = tiny_trainer_with(&small, 4, 1e-3, 2, 2, 2);
    let err = cropped.restore(&ckpt).unwrap_err().to_string();
    assert!(err.contains("whole frames"), "{err}");
}

/// A tiny-preset trainer from `checkpoint` on `path` (batch 1, 3 bins, one thread, lr 1e-3,
/// `steps` steps), with `settings` applied to its configuration.
fn trainer_from(
    checkpoint: &Checkpoint,
    path: &std::path::Path,
    steps: u64,
    settings: impl FnOnce(&mut TrainConfig),
) -> Result<Trainer, TrainError> {
    let config = Preset::Tiny.config();
    let model = Ereformer::load(checkpoint, &config, &Device::flex().autodiff()).unwrap();
    let data = TrainingSet::load(&[path.to_owned()], &data_config(3)).unwrap();
    let mut train = TrainConfig {
        data: data_config(3),
        batch_size: 1,
        budget: Budget::Steps(steps),
        lr: 1e-3,
        threads: 1,
        ..TrainConfig::default()
    };
    settings(&mut train);
    Trainer::new(model, config, train, data)
}

#[test]
fn frozen_parameters_stay_and_the_rest_train() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 4);
    let (_, checkpoint) =
        Ereformer::initialize(&Preset::Tiny.config(), 3, &Device::flex()).unwrap();
    let train = |frozen: Vec<String>| trainer_from(&checkpoint, &path, 2, |c| c.frozen = frozen);
    let err = train(vec!["nothing.".into()]).err().unwrap().to_string();
    assert!(err.contains("`nothing.…`"), "{err}");
    let mut trainer = train(vec!["head.".into(), "conv2d0.".into()]).unwrap();
    let before = weights_of(&trainer);
    trainer.step().unwrap();
    trainer.step().unwrap();
    let after = weights_of(&trainer);
    let frozen = |k: &str| k.starts_with("head.") || k.starts_with("conv2d0.");
    assert_eq!(before.keys().filter(|k| frozen(k)).count(), 6);
    for (key, b) in &before {
        let moved = common::max_abs_diff(b, &after[key]) > 0.0;
        if frozen(key) {
            assert!(!moved, "{key} changed");
        } else if key.starts_with("norm.") || key.contains("pos_embed") {
            assert!(moved, "{key} did not train");
        }
    }
    // The setting is part of the run: a resume without it is refused.
    let ckpt = dir.path().join("step-000002.safetensors");
    trainer.save(&ckpt, false).unwrap();
    let mut other = train(Vec::new()).unwrap();
    let err = other.restore(&ckpt).unwrap_err().to_string();
    assert!(err.contains("frozen parameters"), "{err}");
}

#[test]
fn the_scale_invariant_lambda_is_checked_and_part_of_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 4);
    let (_, checkpoint) =
        Ereformer::initialize(&Preset::Tiny.config(), 3, &Device::flex()).unwrap();
    let train = |lambda: f64| {
        trainer_from(&checkpoint, &path, 1, |c| {
            c.loss = LossConfig {
                lambda,
                ..LossConfig::default()
            }
        })
    };
    for bad in [-0.1, 1.5, f64::NAN] {
        let err = train(bad).err().unwrap().to_string();
        assert!(err.contains("λ must be in [0, 1]"), "{bad}: {err}");
    }
    let mut trainer = train(0.25).unwrap();
    let stats = trainer.step().unwrap();
    assert!(stats.loss.is_finite());
    let ckpt = dir.path().join("step-000001.safetensors");
    trainer.save(&ckpt, false).unwrap();
    let sidecar: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("step-000001.train.json")).unwrap())
            .unwrap();
    assert_eq!(sidecar["si_lambda"], 0.25);
    let err = train(0.85).unwrap().restore(&ckpt).unwrap_err().to_string();
    assert!(err.contains("λ 0.25"), "{err}");
    train(0.25).unwrap().restore(&ckpt).unwrap();
    // A sidecar from before the setting existed holds the reference's λ.
    let mut old = sidecar.clone();
    old.as_object_mut().unwrap().remove("si_lambda");
    std::fs::write(
        dir.path().join("step-000001.train.json"),
        serde_json::to_vec(&old).unwrap(),
    )
    .unwrap();
    train(0.85).unwrap().restore(&ckpt).unwrap();
}

#[test]
fn the_heads_windows_are_those_windows_of_the_whole_depth() {
    let device = Device::flex();
    let config = Preset::Tiny.config();
    let (model, _) = Ereformer::initialize(&config, 5, &device).unwrap();
    let (h, w) = (32, 48);
    let res = model.resolution(h, w);
    let window = |row0, col0, height, width| PixelWindow {
        row0,
        col0,
        height,
        width,
    };
    // Corners (where the border the 3×3 convolution reads is the map's zero padding), the
    // inside, and the whole frame; two items with different windows in one batch.
    let pairs = [
        [window(0, 0, 8, 12), window(24, 36, 8, 12)],
        [window(5, 7, 8, 12), window(0, 36, 8, 12)],
        [window(0, 0, h, w), window(0, 0, h, w)],
    ];
    device.seed(11);
    let input = Tensor::<4>::random([2, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
    let (whole, whole_state) = model.forward(input.clone(), &RecurrentState::default(), &res, None);
    for windows in pairs {
        let (part, state) =
            model.forward_windows(input.clone(), &RecurrentState::default(), &res, &windows);
        let (wh, ww) = (windows[0].height, windows[0].width);
        assert_eq!(part.dims(), [2, 1, wh, ww]);
        for (i, win) in windows.iter().enumerate() {
            let expected = whole.clone().slice([
                i..i + 1,
                0..1,
                win.row0..win.row0 + wh,
                win.col0..win.col0 + ww,
            ]);
            let got = part.clone().slice([i..i + 1, 0..1, 0..wh, 0..ww]);
            let (e, g) = (
                expected.into_data().try_into_vec::<f32>().unwrap(),
                got.into_data().try_into_vec::<f32>().unwrap(),
            );
            let diff = common::max_abs_diff(&e, &g);
            assert!(diff < 1e-5, "{win:?}: {diff}");
        }
        // The state does not depend on the head.
        let (a, b) = (state.states.unwrap(), whole_state.states.clone().unwrap());
        for (x, y) in a.into_iter().zip(b) {
            assert_eq!(x.into_data(), y.into_data());
        }
    }
}

#[test]
fn a_loss_window_is_checked_trains_and_is_part_of_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let path = small_mcap(dir.path(), 4);
    let (_, checkpoint) =
        Ereformer::initialize(&Preset::Tiny.config(), 3, &Device::flex()).unwrap();
    let train = |window: Option<(usize, usize)>| {
        trainer_from(&checkpoint, &path, 1, |c| c.loss_window = window)
    };
    let err = train(Some((0, 8))).err().unwrap().to_string();
    assert!(err.contains("loss window 0x8 is empty"), "{err}");
    // A window of the whole 32x48 frame is the whole-frame loss (rounding aside), with its
    // gradients; a larger one is cut to the frame.
    let whole = train(None).unwrap();
    let (loss, grads) = whole.gradients().unwrap();
    for size in [(32, 48), (40, 60)] {
        let framed = train(Some(size)).unwrap();
        let (framed_loss, framed_grads) = framed.gradients().unwrap();
        assert!(
            (framed_loss.total - loss.total).abs() < 1e-5 * loss.total.abs(),
            "{size:?}: {} against {}",
            framed_loss.total,
            loss.total
        );
        let (a, b) = (
            gradients_of(&whole, &grads),
            gradients_of(&framed, &framed_grads),
        );
        assert_eq!(a.len(), b.len());
        for (a, b) in a.iter().zip(&b) {
            let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
            assert!(common::max_abs_diff(a, b) < 1e-3 * scale);
        }
    }
    // A smaller window is another loss, the same on every run of the same seed.
    let (small, again) = (
        train(Some((16, 24))).unwrap().gradients().unwrap().0,
        train(Some((16, 24))).unwrap().gradients().unwrap().0,
    );
    assert!(small.total.is_finite());
    assert_ne!(small.total, loss.total);
    assert_eq!(small.total, again.total);
    let mut trainer = train(Some((16, 24))).unwrap();
    trainer.step().unwrap();
    let ckpt = dir.path().join("step-000001.safetensors");
    trainer.save(&ckpt, false).unwrap();
    let sidecar: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("step-000001.train.json")).unwrap())
            .unwrap();
    assert_eq!(sidecar["loss_window"], serde_json::json!([16, 24]));
    let err = train(None).unwrap().restore(&ckpt).unwrap_err().to_string();
    assert!(err.contains("a 16x24 window"), "{err}");
    train(Some((16, 24))).unwrap().restore(&ckpt).unwrap();
}

#[test]
fn microsoft_swin_layout_round_trip() {
    let golden = Checkpoint::open(golden("tiny.pth.tar")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ms_path = dir.path().join("swin_tiny_ms.safetensors");
    // Microsoft nests its weights under `model`.
    let golden = golden.read_all().unwrap();
    let ms: std::collections::BTreeMap<_, _> = to_microsoft(&golden)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (format!("model.{k}"), v))
        .collect();
    assert!(ms.contains_key("model.layers.0.downsample.reduction.weight"));
    assert!(ms.contains_key("model.patch_embed.proj.weight"));
    write_raw_safetensors(&ms_path, &ms);

    let config = Preset::Tiny.config();
    let (_, mut fresh) = Ereformer::initialize(&config, 11, &Device::flex()).unwrap();
    let swin = Checkpoint::open(&ms_path).unwrap();
    let report = init_encoder(&mut fresh, &swin).unwrap();
    assert!(!report.loaded.is_empty());
    let fresh_tensors = fresh.read_all().unwrap();
    for (key, t) in &golden {
        let is_stage_norm = key.starts_with("SwinTransformer.norm");
        if key.starts_with("SwinTransformer.") && !is_stage_norm {
            assert_eq!(&fresh_tensors[key], t, "{key}");
        } else if key.starts_with("GRViT_0.qkv_input") {
            // Nothing outside the encoder comes from the Swin checkpoint.
            assert_ne!(&fresh_tensors[key], t, "{key}");
        }
    }
    // The initialised network still loads.
    Ereformer::load(&fresh, &config, &Device::flex()).unwrap();
}
