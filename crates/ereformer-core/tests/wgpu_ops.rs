//! Tensor operations the network relies on give the same values on burn's wgpu backend as on
//! the CPU (in CI on Mesa's lavapipe), each checked on its own so a backend bug points at one op.
#![cfg(feature = "wgpu")]

use burn::tensor::{Device, Tensor, TensorData};

fn wgpu() -> Device {
    Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
}

fn values(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
        .collect()
}

fn on<const D: usize>(v: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
}

fn same<const D: usize>(what: &str, cpu: Tensor<D>, gpu: Tensor<D>) {
    assert_eq!(cpu.dims(), gpu.dims(), "{what}: shape");
    let a: Vec<f32> = cpu.into_data().try_to_vec::<f32>().expect("f32");
    let b: Vec<f32> = gpu.into_data().try_to_vec::<f32>().expect("f32");
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-5, "{what}: max diff {diff}");
}

#[test]
fn patch_split_scatter_matches_cpu() {
    use ereformer_core::model::grid::{Grid, SplitLayout};
    // The tiny golden model's first split at 48×80: a 2×3 grid to an odd 3×5 one, and an even
    // case.
    for (input, output, c) in [
        (Grid { h: 2, w: 3 }, Grid { h: 3, w: 5 }, 16),
        (Grid { h: 3, w: 5 }, Grid { h: 6, w: 10 }, 8),
    ] {
        let b = 1;
        let v = values(b * input.tokens() * 4 * c);
        let f = |d: &Device| {
            let layout = SplitLayout::new(input, output, d);
            layout.scatter(on(&v, [b, input.tokens(), 4 * c], d))
        };
        same("split scatter", f(&Device::flex()), f(&wgpu()));
        let g = |d: &Device| {
            let layout = SplitLayout::new(input, output, d);
            let w = values(c * 4 * c);
            let x = on(&v[..b * input.tokens() * c], [b, input.tokens(), c], d);
            layout.scatter(x.matmul(on(&w, [1, c, 4 * c], d)))
        };
        same("linear + split scatter", g(&Device::flex()), g(&wgpu()));
    }
}

/// A block's input read for a trace while the block then consumes it (and may reuse its buffer
/// in place): the reading must give the values before the block ran.
#[test]
fn snapshot_is_not_overwritten_by_later_in_place_ops() {
    use ereformer_core::model::snapshot;
    let n = 4096;
    let v = values(n);
    let run = |d: &Device| -> (Vec<f32>, Vec<f32>) {
        let x = on(&v, [1, 64, 64], d).exp() + 1.0;
        let seen = snapshot(&x);
        let y = ((x * 2.0).sqrt() - 3.0).tanh();
        (
            seen.try_to_vec::<f32>().expect("f32"),
            y.into_data().try_to_vec::<f32>().expect("f32"),
        )
    };
    let (cpu_seen, cpu_y) = run(&Device::flex());
    let (gpu_seen, gpu_y) = run(&wgpu());
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    };
    assert!(diff(&cpu_seen, &gpu_seen) < 1e-5, "snapshot");
    assert!(diff(&cpu_y, &gpu_y) < 1e-5, "result");
}
