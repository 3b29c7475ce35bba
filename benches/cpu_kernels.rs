//! The native path's hot kernels on Swin-T shapes at 256×336: the GEMM libraries on the
//! network's real products, window attention, GRViT, patch merge/split, the head.

use burn::tensor::Device;
use criterion::{criterion_group, criterion_main, Criterion};
use ereformer_core::model::cpu::attention::window_attention;
use ereformer_core::model::cpu::gemm::{gemm_with, packed_gemm, GemmBackend, PackedB};
use ereformer_core::model::cpu::view::Mat;
use ereformer_core::model::cpu::{CpuNetwork, Workspace};
use ereformer_core::model::{Ereformer, Preset};

fn data(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
        .collect()
}

fn gemms(c: &mut Criterion) {
    let mut group = c.benchmark_group("gemm");
    group.sample_size(10);
    // (m, k, n): stage-0 qkv, fc1, fc2, stage-2 qkv, head conv tap, 2048³.
    for (m, k, n) in [
        (5880, 96, 288),
        (5376, 96, 384),
        (5376, 384, 96),
        (441, 384, 1152),
        (2704, 96, 32),
        (2048, 2048, 2048),
    ] {
        let (a, b) = (data(m * k), data(k * n));
        let mut out = vec![0.0; m * n];
        let pb = PackedB::new(&b, k, n);
        group.bench_function(format!("packed_{m}x{k}x{n}"), |bench| {
            bench.iter(|| packed_gemm(&a, k, m, &pb, &mut out, n, false))
        });
        for (name, backend) in [
            ("matrixmultiply_pool", GemmBackend::MatrixMultiply),
            (
                "matrixmultiply_threaded",
                GemmBackend::MatrixMultiplyThreaded,
            ),
            ("gemm", GemmBackend::Gemm),
        ] {
            group.bench_function(format!("{name}_{m}x{k}x{n}"), |bench| {
                bench.iter(|| {
                    gemm_with(
                        backend,
                        Mat::rm(&a, m, k, k),
                        Mat::rm(&b, k, n, n),
                        &mut out,
                        n,
                        false,
                        true,
                    )
                })
            });
        }
    }
    group.finish();
}

fn attention(c: &mut Criterion) {
    let mut group = c.benchmark_group("window_attention");
    group.sample_size(10);
    // Stage 0 at 256×336: 64×84 tokens → 10×12 windows of 49, C = 96, 3 heads.
    let (windows, m, ch, heads) = (120, 49, 96, 3);
    let qkv = data(windows * m * 3 * ch);
    let bias = data(heads * m * m);
    let mask = vec![0.0; windows * m * m];
    let mut out = vec![0.0; windows * m * ch];
    group.bench_function("stage0_256x336_shifted", |b| {
        b.iter(|| {
            window_attention(
                &qkv,
                &mut out,
                windows,
                m,
                ch,
                heads,
                &bias,
                Some(&mask),
                windows,
            )
        })
    });
    group.finish();
}

fn parts(c: &mut Criterion) {
    let config = Preset::SwinT.config();
    let (model, _) = Ereformer::initialize(&config, 0, &Device::flex()).expect("init");
    let net = CpuNetwork::new(&model);
    drop(model);
    let res = net.resolution(256, 336);
    let mut ws = Workspace::default();
    let mut group = c.benchmark_group("native_parts_256x336");
    group.sample_size(10);
    for part in [
        "block0", "block1", "grvit0", "grvit1", "grvit2", "grvit3", "merge0", "merge1", "merge2",
        "split0", "split1", "split2", "head0",
    ] {
        group.bench_function(part, |b| b.iter(|| net.bench_part(part, &res, &mut ws)));
    }
    group.finish();
}

criterion_group!(benches, gemms, attention, parts);
criterion_main!(benches);
