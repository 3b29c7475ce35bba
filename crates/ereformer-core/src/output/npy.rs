//! `.npy` folder output: `NNNNNNNNNN.npy` (the frame index in 10 digits, as `test.py` names
//! them), little-endian float32, shape `[H, W]`, plus `timestamps.txt` (`index stamp_ns` per
//! line). Metres by default; with [`DepthUnits::Normalized`] the network's normalised log depth,
//! which `ereformer eval` (and the reference's `evaluation.py`, which squeezes) read directly.
//! `[H, W]` rather than `test.py`'s `[1, H, W]`: it is what numpy users expect, and every reader
//! here accepts both.

use std::fs::File;
use std::io::BufWriter;

use ndarray_npy::WriteNpyExt;

use super::{
    check_shapes, check_units, frame_file_name, Completion, DepthFrame, DepthUnits, DepthWriter,
    OutputConfig, OutputError, OutputFormat, Progress, Summary,
};
use crate::atomic::PartialDir;

/// A folder of float32 `.npy` maps.
pub struct NpyWriter {
    dir: PartialDir,
    config: OutputConfig,
    units: DepthUnits,
    progress: Progress,
}

impl NpyWriter {
    pub fn create(config: &OutputConfig) -> Result<Self, OutputError> {
        let units = check_units(config, &[DepthUnits::Metres, DepthUnits::Normalized])?;
        Ok(Self {
            dir: PartialDir::create(&config.path, config.force)?,
            config: config.clone(),
            units,
            progress: Progress::default(),
        })
    }
}

impl DepthWriter for NpyWriter {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError> {
        check_shapes(frame)?;
        self.progress.claim_index(frame, &self.config.path)?;
        let path = self.dir.path().join(frame_file_name(frame.index, "npy"));
        let file = File::create(&path).map_err(|source| OutputError::Io {
            path: path.clone(),
            source,
        })?;
        let npy_err = |source| OutputError::Npy {
            path: path.clone(),
            source,
        };
        let out = BufWriter::new(file);
        match self.units {
            DepthUnits::Normalized => frame
                .normalized_or_derived(&self.config.normalization)
                .write_npy(out)
                .map_err(npy_err)?,
            _ => frame.depth_m.write_npy(out).map_err(npy_err)?,
        }
        self.progress.record(frame);
        Ok(())
    }

    fn close(self, completion: &Completion) -> Result<Summary, OutputError> {
        self.progress
            .commit_folder(self.dir, OutputFormat::Npy, completion)
    }
}
