//! The native path's hot kernels on Swin-T shapes at 256×336: the GEMM libraries on the
//! network's real products, window attention, GRViT, patch merge/split, the head.

use burn::tensor::Device;
use criterion::{criterion_group, criterion_main, Criterion};
use ereformer_core::model::cpu::attention::window_attention;
use ereformer_core::model::cpu::gemm::{gemm, packed_gemm, PackedB};
use ereformer_core::model::cpu::view::{Accumulate, Mat};
use ereformer_core::model::cpu::{CpuNetwork, Workspace};
use ereformer_core::model::plan::{decoder_scale, BlockId, Op, Value};
use ereformer_core::model::{Ereformer, Preset, RecurrentState};

fn data(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
        .collect()
}

/// `C = A·B` by one library call on the calling thread (the libraries' own kernels, to set
/// beside the pre-packed kernel and the pooled `gemm` the engine uses).
fn library_serial(
    name: &str,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    (m, k, n): (usize, usize, usize),
) {
    // SAFETY: `a` is m×k, `b` k×n and `c` m×n, row-major and contiguous (the callers size
    // them so).
    unsafe {
        match name {
            "matrixmultiply" => matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            ),
            _ => ::gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                ::gemm::Parallelism::None,
            ),
        }
    }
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
        let whole = Accumulate::Overwrite;
        group.bench_function(format!("packed_{m}x{k}x{n}"), |bench| {
            bench.iter(|| packed_gemm(&a, k, m, &pb, &mut out, n, whole))
        });
        group.bench_function(format!("library_pool_{m}x{k}x{n}"), |bench| {
            bench.iter(|| {
                gemm(
                    Mat::rm(&a, m, k, k),
                    Mat::rm(&b, k, n, n),
                    &mut out,
                    n,
                    whole,
                )
            })
        });
        for name in ["matrixmultiply", "gemm"] {
            group.bench_function(format!("{name}_serial_{m}x{k}x{n}"), |bench| {
                bench.iter(|| library_serial(name, &a, &b, &mut out, (m, k, n)))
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

/// One part of the network at 256×336, as the ops of the step's plan that run it, and the
/// value it reads (filled with fixed data first).
fn parts(c: &mut Criterion) {
    let config = Preset::SwinT.config();
    let (model, _) = Ereformer::initialize(&config, 0, &Device::flex()).expect("init");
    let net = CpuNetwork::new(&model);
    drop(model);
    let (h, w) = (256, 336);
    let res = net.resolution(h, w);
    let widths = net.widths();
    let dims = [1, net.in_chans(), h, w];
    let input = data(dims.iter().product());
    let mut state = RecurrentState::<Vec<f32>>::zeros(net.state_shapes(1, h, w));
    let mut ws = Workspace::default();
    let tokens = |scale: usize| res.grids[scale].tokens() * widths[scale];
    // Each part is one op of the network's own plan.
    let op = |wanted: &dyn Fn(&Op) -> bool| {
        net.plan()
            .ops
            .iter()
            .find(|op| wanted(op))
            .cloned()
            .expect("the plan has this op")
    };
    let grvit = |i: usize| op(&|o| matches!(o, Op::Grvit { unit, .. } if *unit == i));
    let head = op(&|o| matches!(o, Op::Head { .. }));
    let block = |j: usize| {
        let id = BlockId::Encoder { stage: 0, index: j };
        op(&|o| matches!(o, Op::Swin { block, .. } if *block == id))
    };
    let mut parts: Vec<(String, Op, Value, usize)> = vec![
        ("block0".into(), block(0), Value::Running, 0),
        ("block1".into(), block(1), Value::Running, 0),
    ];
    for i in 0..4 {
        parts.push((format!("grvit{i}"), grvit(i), Value::Feature(i), i));
    }
    for stage in 0..3 {
        parts.push((
            format!("merge{stage}"),
            Op::Merge { stage },
            Value::Running,
            stage,
        ));
    }
    for decoder in 0..3 {
        let from = decoder_scale(decoder) + 1;
        parts.push((
            format!("split{decoder}"),
            Op::Split { decoder },
            Value::Running,
            from,
        ));
    }
    parts.push(("head".into(), head, Value::Running, 0));
    let mut group = c.benchmark_group("native_parts_256x336");
    group.sample_size(10);
    for (name, op, source, scale) in &parts {
        let values = data(tokens(*scale));
        let ops = std::slice::from_ref(op);
        group.bench_function(name.as_str(), |b| {
            b.iter(|| {
                ws.set(*source, &values);
                net.run(ops, &input, dims, &mut state, &res, &mut ws, None)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, gemms, attention, parts);
criterion_main!(benches);
