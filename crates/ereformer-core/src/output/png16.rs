//! 16-bit PNG folder output: `NNNNNNNNNN.png`, grayscale, millimetres (0 = no depth,
//! saturating at 65535 = 65.535 m), the KITTI/REP 118 convention most depth tools read,
//! plus `timestamps.txt` (`index stamp_ns` per line).

use super::preview::write_png;
use super::{
    check_shapes, check_units, frame_file_name, metres_to_millimetres, Completion, DepthFrame,
    DepthUnits, DepthWriter, OutputConfig, OutputError, OutputFormat, Progress, Summary,
};
use crate::atomic::PartialDir;

/// A folder of 16-bit millimetre PNG.
pub struct Png16Writer {
    dir: PartialDir,
    path: std::path::PathBuf,
    progress: Progress,
}

impl Png16Writer {
    pub fn create(config: &OutputConfig) -> Result<Self, OutputError> {
        check_units(config, &[DepthUnits::Millimetres])?;
        Ok(Self {
            dir: PartialDir::create(&config.path, config.force)?,
            path: config.path.clone(),
            progress: Progress::default(),
        })
    }
}

impl DepthWriter for Png16Writer {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError> {
        check_shapes(frame)?;
        self.progress.claim_index(frame, &self.path)?;
        let (h, w) = frame.dims();
        // PNG stores 16-bit samples big-endian.
        let data: Vec<u8> = frame
            .depth_m
            .iter()
            .flat_map(|&d| metres_to_millimetres(d).to_be_bytes())
            .collect();
        let path = self.dir.path().join(frame_file_name(frame.index, "png"));
        write_png(
            &path,
            w,
            h,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &data,
        )?;
        self.progress.record(frame);
        Ok(())
    }

    fn close(self, completion: &Completion) -> Result<Summary, OutputError> {
        self.progress
            .commit_folder(self.dir, OutputFormat::Png16, completion)
    }
}
