//! `ereformer bench`: step latency, throughput, achieved GFLOP/s against the machine's matrix
//! multiply, peak memory and a per-stage breakdown, on random inputs.

use std::time::Instant;

use anyhow::Context;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use ereformer_core::engine::{BackendPath, Engine, EngineConfig, LoadOptions};
use ereformer_core::model::cpu::gemm::{gemm as library_gemm, packed_gemm, PackedB};
use ereformer_core::model::cpu::view::{Accumulate, Mat};
use ereformer_core::model::flops::{count, GrvitForm};
use ereformer_core::model::{Ereformer, Preset, Stage, Trace};
use serde::Serialize;

use super::DeviceArg;

/// Benchmark one network step on random inputs.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Configuration preset (ignored with --weights, whose configuration is used).
    #[arg(long, default_value = "swin-t")]
    pub preset: Preset,
    /// Benchmark this checkpoint instead of random weights.
    #[arg(short, long)]
    pub weights: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 256)]
    pub height: usize,
    #[arg(long, default_value_t = 336)]
    pub width: usize,
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Timed steps (the recurrent state is carried across them).
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Untimed steps first.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, value_enum, default_value_t = DeviceArg::Cpu)]
    pub device: DeviceArg,
    /// Skip the reference matrix multiply.
    #[arg(long)]
    pub no_sgemm: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Which implementation runs the steps (auto: native kernels on the CPU device).
    #[arg(long, value_enum, default_value_t = PathArg::Auto)]
    pub path: PathArg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PathArg {
    Auto,
    Burn,
    Native,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub height: usize,
    pub width: usize,
    pub batch: usize,
    pub device: String,
    /// `burn` or `native`.
    pub path: String,
    /// Native path: the instruction-set level its kernels run at (`amx`, `avx512`, `avx2`,
    /// `portable`; detected, capped by `EREFORMER_CPU_ISA`).
    pub cpu_isa: Option<String>,
    pub steps: usize,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub mean_ms: f64,
    pub steps_per_s: f64,
    pub gflop_per_step: f64,
    pub gflops: f64,
    /// A 2048³ f32 matmul through the engine's own backend (burn's, or the native path's GEMM),
    /// in the same run.
    pub sgemm_gflops: Option<f64>,
    /// Native path: the pre-packed kernel's and the GEMM library's (matrixmultiply on the
    /// native pool) 2048³ figures; the larger is `sgemm_gflops`.
    pub sgemm_packed_gflops: Option<f64>,
    pub sgemm_library_gflops: Option<f64>,
    /// `gflops / sgemm_gflops`.
    pub sgemm_ratio: Option<f64>,
    pub peak_rss_mb: Option<f64>,
    pub weights_mb: f64,
    pub stages_ms: std::collections::BTreeMap<Stage, f64>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let idx = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

/// Peak resident set size of this process (Linux `VmHWM`), in MiB.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// GFLOP/s of a large square f32 matmul on `device` (best of three).
pub fn sgemm_gflops(device: &Device, n: usize) -> f64 {
    let a = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), device);
    let b = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), device);
    let mut best = f64::INFINITY;
    for _ in 0..4 {
        let start = Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.into_data();
        best = best.min(start.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

/// GFLOP/s of an `n`³ f32 matmul through the native path's two GEMMs (best of four each): its
/// pre-packed kernel (the linear layers') and the selected library (everything else).
pub fn native_sgemm_gflops(n: usize) -> (f64, f64) {
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i * 104729) % 1000) as f32 * 1e-3 - 0.5)
        .collect();
    let mut c = vec![0.0f32; n * n];
    let packed_b = PackedB::new(&b, n, n);
    let best = |f: &mut dyn FnMut()| {
        let mut best = f64::INFINITY;
        for _ in 0..4 {
            let start = Instant::now();
            f();
            best = best.min(start.elapsed().as_secs_f64());
        }
        2.0 * (n as f64).powi(3) / best / 1e9
    };
    let whole = Accumulate::Overwrite;
    let packed = best(&mut || packed_gemm(&a, n, n, &packed_b, &mut c, n, whole));
    let (a_view, b_view) = (Mat::rm(&a, n, n, n), Mat::rm(&b, n, n, n));
    let library = best(&mut || library_gemm(a_view, b_view, &mut c, n, whole));
    (packed, library)
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let backend_path = match args.path {
        PathArg::Auto => BackendPath::Auto,
        PathArg::Burn => BackendPath::Burn,
        PathArg::Native => BackendPath::Native,
    };
    let device = args.device.device()?;
    let (engine, label) = match &args.weights {
        Some(path) => (
            Engine::load(path, &LoadOptions::default(), &device)
                .with_context(|| format!("loading {}", path.display()))?,
            path.display().to_string(),
        ),
        None => {
            let config = args.preset.config();
            let (model, _) = Ereformer::initialize(&config, 0, &device)?;
            (
                Engine::new(model, config, device.clone()),
                args.preset.name().to_owned(),
            )
        }
    };
    let mut engine = engine.with_settings(EngineConfig {
        backend_path,
        ..EngineConfig::default()
    });
    let native = engine.uses_native_path();
    let config = engine.config().clone();
    let weights_mb = engine.num_params() as f64 * 4.0 / (1024.0 * 1024.0);
    let shape = [args.batch, config.in_chans, args.height, args.width];
    let mut latencies = Vec::with_capacity(args.steps);
    let mut stages = std::collections::BTreeMap::new();
    for i in 0..args.warmup + args.steps {
        let input = Tensor::<4>::random(shape, Distribution::Uniform(0.0, 1.0), &device);
        let _ = input.clone().into_data(); // materialise before timing
        let mut trace = Trace::timing();
        let start = Instant::now();
        let depth = engine.step_traced(input, &mut trace)?;
        let _ = depth.into_data();
        let seconds = start.elapsed().as_secs_f64();
        if i >= args.warmup {
            latencies.push(seconds * 1e3);
            for (stage, s) in trace.stage_seconds {
                *stages.entry(stage).or_insert(0.0) += s * 1e3 / args.steps as f64;
            }
        }
    }
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let median_ms = percentile(&sorted, 0.5);
    let mean_ms = latencies.iter().sum::<f64>() / latencies.len().max(1) as f64;
    let flop =
        count(&config, args.height, args.width, GrvitForm::Associative).total() * args.batch as f64;
    let gflops = flop / 1e9 / (median_ms / 1e3);
    // The steps' peak, before the reference GEMM's 2048² buffers are allocated.
    let peak_rss = peak_rss_mb();
    // On the native path the reference figure is the faster of its two GEMMs.
    let (sgemm, sgemm_parts) = if args.no_sgemm {
        (None, None)
    } else if native {
        let (packed, library) = native_sgemm_gflops(2048);
        (Some(packed.max(library)), Some((packed, library)))
    } else {
        (Some(sgemm_gflops(&device, 2048)), None)
    };
    let report = BenchReport {
        preset: label,
        height: args.height,
        width: args.width,
        batch: args.batch,
        device: args.device.name().to_owned(),
        path: if native { "native" } else { "burn" }.to_owned(),
        cpu_isa: native.then(|| ereformer_core::model::cpu::isa::isa().name().to_owned()),
        steps: args.steps,
        median_ms,
        p95_ms: percentile(&sorted, 0.95),
        mean_ms,
        steps_per_s: 1e3 / median_ms,
        gflop_per_step: flop / 1e9,
        gflops,
        sgemm_gflops: sgemm,
        sgemm_packed_gflops: sgemm_parts.map(|p| p.0),
        sgemm_library_gflops: sgemm_parts.map(|p| p.1),
        sgemm_ratio: sgemm.map(|s| gflops / s),
        peak_rss_mb: peak_rss,
        weights_mb,
        stages_ms: stages,
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&report)?)?;
    } else {
        print_table(&report)?;
    }
    Ok(())
}

fn print_table(r: &BenchReport) -> std::io::Result<()> {
    outln!(
        "ereformer bench: {} at {}x{} (batch {}) on {} ({} path{})",
        r.preset,
        r.height,
        r.width,
        r.batch,
        r.device,
        r.path,
        r.cpu_isa
            .as_deref()
            .map(|isa| format!(", {isa} kernels"))
            .unwrap_or_default()
    )?;
    outln!("  steps          {}", r.steps)?;
    outln!(
        "  median         {:.1} ms/step   (p95 {:.1}, mean {:.1})",
        r.median_ms,
        r.p95_ms,
        r.mean_ms
    )?;
    outln!("  throughput     {:.2} steps/s", r.steps_per_s)?;
    outln!(
        "  work           {:.2} GFLOP/step (associative GRViT)",
        r.gflop_per_step
    )?;
    outln!("  achieved       {:.1} GFLOP/s", r.gflops)?;
    if let (Some(s), Some(ratio)) = (r.sgemm_gflops, r.sgemm_ratio) {
        outln!(
            "  sgemm 2048³    {:.1} GFLOP/s on the same backend  → {:.0}% of it",
            s,
            ratio * 100.0
        )?;
    }
    if let (Some(p), Some(l)) = (r.sgemm_packed_gflops, r.sgemm_library_gflops) {
        outln!("                 (pre-packed kernel {p:.1}, matrixmultiply {l:.1})")?;
    }
    if let Some(m) = r.peak_rss_mb {
        outln!(
            "  peak RSS       {:.0} MiB (weights {:.0} MiB)",
            m,
            r.weights_mb
        )?;
    }
    for (stage, ms) in &r.stages_ms {
        outln!("  {:<14} {:.1} ms", format!("{stage:?}").to_lowercase(), ms)?;
    }
    Ok(())
}
