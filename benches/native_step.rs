//! One Swin-T step on the native CPU path (random weights, state carried), at 224×224 and
//! 256×336. Sample sizes are small: a step takes a few hundred milliseconds.

use burn::tensor::Device;
use criterion::{criterion_group, criterion_main, Criterion};
use ereformer_core::model::cpu::{CpuNetwork, Workspace};
use ereformer_core::model::{Ereformer, Preset, RecurrentState};

fn step(c: &mut Criterion) {
    let config = Preset::SwinT.config();
    let (model, _) = Ereformer::initialize(&config, 0, &Device::flex()).expect("init");
    let net = CpuNetwork::new(&model);
    drop(model);
    let mut group = c.benchmark_group("native_step");
    group.sample_size(10);
    for (h, w) in [(224, 224), (256, 336)] {
        let res = net.resolution(h, w);
        let mut state = RecurrentState::<Vec<f32>>::zeros(net.state_shapes(1, h, w));
        let mut ws = Workspace::default();
        let input: Vec<f32> = (0..3 * h * w).map(|i| (i % 255) as f32 / 255.0).collect();
        group.bench_function(format!("swin_t_{h}x{w}"), |b| {
            b.iter(|| net.forward(&input, [1, 3, h, w], &mut state, &res, &mut ws, None))
        });
    }
    group.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);
