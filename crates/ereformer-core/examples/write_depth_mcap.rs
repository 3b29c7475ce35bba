//! Writes a deterministic depth sequence with the output writers, for checks by other tools
//! (`tests/python/test_output_mcap.py` decodes it with the Python `mcap-ros2-support`):
//!
//! * `OUTDIR/depth.mcap`: `32FC1` metres on `/cam/depth`, `rgb8` previews on `/cam/depth/preview`;
//! * `OUTDIR/depth_mm.mcap`: `16UC1` millimetres on `/cam/depth`;
//! * `OUTDIR/expected/`: the same frames as `.npy` metres plus `timestamps.txt`.
//!
//! `cargo run -p ereformer-core --example write_depth_mcap -- OUTDIR`

use std::path::PathBuf;
use std::process::ExitCode;

use ereformer_core::depth::DepthFrame;
use ereformer_core::output::{
    create, DepthUnits, DepthWriter, OutputConfig, OutputError, OutputFormat,
};
use ndarray::Array2;

const FRAMES: u64 = 4;
const T0: u64 = 1_700_000_000_250_000_000;

fn frame(k: u64) -> DepthFrame {
    let depth = Array2::from_shape_fn((12, 16), |(y, x)| {
        if (x + 2 * y + k as usize).rem_euclid(13) == 0 {
            f32::NAN // no depth
        } else if x == 15 && y == 0 {
            90.0 // beyond 65.535 m: saturates in millimetres
        } else {
            1.5 + 0.37 * x as f32 + 2.1 * y as f32 + 0.25 * k as f32
        }
    });
    // 48 ms apart, crossing a second boundary.
    DepthFrame::new(k, T0 + k * 248_000_000, depth)
}

fn run(out: PathBuf) -> Result<(), OutputError> {
    std::fs::create_dir_all(&out).map_err(|source| OutputError::Io {
        path: out.clone(),
        source,
    })?;
    let mut configs = Vec::new();
    let mut metres = OutputConfig::new(out.join("depth.mcap"), OutputFormat::Mcap);
    metres.topic = "/cam/depth".into();
    metres.frame_id = "cam_optical".into();
    metres.preview = true;
    configs.push(metres.clone());
    let mut mm = metres.clone();
    mm.path = out.join("depth_mm.mcap");
    mm.units = Some(DepthUnits::Millimetres);
    mm.preview = false;
    configs.push(mm);
    configs.push(OutputConfig::new(out.join("expected"), OutputFormat::Npy));
    for mut config in configs {
        config.force = true;
        let mut w = create(&config)?;
        for k in 0..FRAMES {
            w.write(&frame(k))?;
        }
        let s = w.finish()?;
        println!("{}: {} frames", s.path.display(), s.frames);
    }
    Ok(())
}

fn main() -> ExitCode {
    let Some(out) = std::env::args_os().nth(1) else {
        eprintln!("usage: write_depth_mcap OUTDIR");
        return ExitCode::FAILURE;
    };
    match run(PathBuf::from(out)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
