//! Depth writers: MCAP (ROS 2 `sensor_msgs/msg/Image`), `.npy` folders, 16-bit PNG folders and
//! colour-mapped previews, one file per writer behind one [`DepthWriter`] trait, so the `infer`
//! command can pick one by `--format` ([`create`]).
//!
//! Every writer is atomic ([`atomic`]): it writes under a hidden temporary name beside the
//! target and renames on [`DepthWriter::finish`]; dropped unfinished, it removes the
//! temporary. Each `write` leaves the writer ready to finish, so an interrupted run (Ctrl-C)
//! stops feeding frames, calls `finish()`, and gets a valid output of the frames written so far.
//! Outputs hold no wall-clock time: identical frames give byte-identical files.
//!
//! ```
//! use ereformer_core::depth::DepthFrame;
//! use ereformer_core::output::{create, DepthWriter, OutputConfig, OutputFormat};
//! let dir = tempfile::tempdir().unwrap();
//! let config = OutputConfig::new(dir.path().join("depth.mcap"), OutputFormat::Mcap);
//! let mut writer = create(&config).unwrap();
//! let depth = ndarray::Array2::from_elem((4, 6), 12.5f32);
//! writer.write(&DepthFrame::new(0, 1_600_000_000_000_000_000, depth)).unwrap();
//! let summary = writer.finish().unwrap();
//! assert_eq!(summary.frames, 1);
//! ```

pub mod mcap;
pub mod npy;
pub mod png16;
pub mod preview;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub use self::mcap::McapDepthWriter;
pub use self::npy::NpyWriter;
pub use self::png16::Png16Writer;
pub use self::preview::{PreviewStyle, PreviewWriter};
use crate::atomic::PartialDir;
pub use crate::depth::DepthFrame;
use crate::depth::DepthNormalization;

/// Which writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// One MCAP file, ROS 2 profile.
    Mcap,
    /// A folder of `NNNNNNNNNN.npy` float32 maps plus `timestamps.txt`.
    Npy,
    /// A folder of 16-bit grayscale PNG in millimetres plus `timestamps.txt`.
    Png16,
    /// A folder of colour-mapped PNG plus `timestamps.txt`.
    Preview,
}

impl OutputFormat {
    /// Units a format writes when none are asked for.
    pub fn default_units(self) -> DepthUnits {
        match self {
            OutputFormat::Mcap | OutputFormat::Npy => DepthUnits::Metres,
            OutputFormat::Png16 | OutputFormat::Preview => DepthUnits::Millimetres,
        }
    }
}

/// What the stored values mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthUnits {
    /// float32 metres (MCAP `32FC1`, npy).
    Metres,
    /// uint16 millimetres, 0 = no depth, saturating at 65535 (MCAP `16UC1`, png16).
    Millimetres,
    /// float32 normalised log depth (npy only), as the reference's `test.py` saves it.
    Normalized,
}

/// Settings of every writer; fields a format does not use are ignored.
#[derive(Debug, Clone)]
pub struct OutputConfig {
    /// The output file (mcap) or folder (npy, png16, preview).
    pub path: PathBuf,
    pub format: OutputFormat,
    /// `None`: [`OutputFormat::default_units`].
    pub units: Option<DepthUnits>,
    /// Replace an existing output (otherwise that is an error, before any frame is written).
    pub force: bool,
    /// MCAP: also write a colour-mapped `rgb8` image on [`Self::preview_topic`].
    pub preview: bool,
    /// Previews: events | prediction | ground truth panels, for those the frame carries.
    pub side_by_side: bool,
    /// MCAP depth topic, e.g. the input topic's namespace + `/depth`.
    pub topic: String,
    /// MCAP preview topic; `None`: [`Self::topic`] + `/preview`.
    pub preview_topic: Option<String>,
    /// `header.frame_id` of every message.
    pub frame_id: String,
    /// Used to derive normalised depth when a frame carries metres only.
    pub normalization: DepthNormalization,
    pub preview_style: PreviewStyle,
}

impl OutputConfig {
    pub fn new(path: impl Into<PathBuf>, format: OutputFormat) -> Self {
        Self {
            path: path.into(),
            format,
            units: None,
            force: false,
            preview: false,
            side_by_side: false,
            topic: "/depth".to_owned(),
            preview_topic: None,
            frame_id: "camera".to_owned(),
            normalization: DepthNormalization::default(),
            preview_style: PreviewStyle::default(),
        }
    }

    pub fn units(&self) -> DepthUnits {
        self.units.unwrap_or(self.format.default_units())
    }

    /// Whether the output holds colour previews (a preview folder, or MCAP with
    /// [`Self::preview`]), where side-by-side panels appear.
    pub fn shows_previews(&self) -> bool {
        match self.format {
            OutputFormat::Preview => true,
            OutputFormat::Mcap => self.preview,
            OutputFormat::Npy | OutputFormat::Png16 => false,
        }
    }

    pub fn preview_topic(&self) -> String {
        self.preview_topic
            .clone()
            .unwrap_or_else(|| format!("{}/preview", self.topic.trim_end_matches('/')))
    }
}

/// What a finished writer produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Summary {
    pub path: PathBuf,
    pub format: OutputFormat,
    pub frames: u64,
    pub first_stamp_ns: Option<u64>,
    pub last_stamp_ns: Option<u64>,
    /// Whether the output holds its whole job (see [`Completion`]).
    pub complete: bool,
}

/// Whether an output holds every frame of its job. A job that fails midway still commits the
/// frames it finished, marked incomplete with the error: in MCAP the `ereformer_depth`
/// metadata record's `complete` = `false` and `error`; in a folder an [`INCOMPLETE_MARKER`]
/// file holding the error.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Completion {
    Complete,
    Incomplete { error: String },
}

/// The file a folder output holds when its job did not finish (its content: the error).
pub const INCOMPLETE_MARKER: &str = "INCOMPLETE";

/// Errors of the output layer.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path} exists (use force to replace it)")]
    Exists { path: PathBuf },
    #[error("{path}: not a file or folder name")]
    BadPath { path: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {format:?} output cannot store {units:?}")]
    Units {
        path: PathBuf,
        format: OutputFormat,
        units: DepthUnits,
    },
    #[error("frame {index}: {what} is {got:?} but depth is {want:?}")]
    Shape {
        index: u64,
        what: &'static str,
        got: Vec<usize>,
        want: Vec<usize>,
    },
    #[error("{path}: frame index {index} written twice")]
    DuplicateIndex { path: PathBuf, index: u64 },
    #[error("frame {index}: a {height}x{width} image does not fit the message or file format")]
    TooLarge {
        index: u64,
        height: usize,
        width: usize,
    },
    #[error("{path}: mcap: {source}")]
    Mcap {
        path: PathBuf,
        source: ::mcap::McapError,
    },
    #[error("{path}: png: {source}")]
    Png {
        path: PathBuf,
        source: ::png::EncodingError,
    },
    #[error("{path}: npy: {source}")]
    Npy {
        path: PathBuf,
        source: ndarray_npy::WriteNpyError,
    },
}

/// A depth sink. `finish` consumes the writer and makes the output visible.
impl From<crate::atomic::AtomicError> for OutputError {
    fn from(e: crate::atomic::AtomicError) -> Self {
        use crate::atomic::AtomicError;
        match e {
            AtomicError::Exists { path } => OutputError::Exists { path },
            AtomicError::BadPath { path } => OutputError::BadPath { path },
            AtomicError::Io { path, source } => OutputError::Io { path, source },
        }
    }
}

pub trait DepthWriter {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError>;
    /// Commits the output with the frames written so far, saying whether they are the whole
    /// job.
    fn close(self, completion: &Completion) -> Result<Summary, OutputError>;
    /// Commits a whole output.
    fn finish(self) -> Result<Summary, OutputError>
    where
        Self: Sized,
    {
        self.close(&Completion::Complete)
    }
}

/// Any of the writers, chosen at run time by [`create`].
pub enum AnyDepthWriter {
    // Boxed: the mcap writer's state is far larger than the folder writers'.
    Mcap(Box<McapDepthWriter>),
    Npy(NpyWriter),
    Png16(Png16Writer),
    Preview(PreviewWriter),
}

/// Opens the writer `config.format` names.
pub fn create(config: &OutputConfig) -> Result<AnyDepthWriter, OutputError> {
    Ok(match config.format {
        OutputFormat::Mcap => AnyDepthWriter::Mcap(Box::new(McapDepthWriter::create(config)?)),
        OutputFormat::Npy => AnyDepthWriter::Npy(NpyWriter::create(config)?),
        OutputFormat::Png16 => AnyDepthWriter::Png16(Png16Writer::create(config)?),
        OutputFormat::Preview => AnyDepthWriter::Preview(PreviewWriter::create(config)?),
    })
}

impl DepthWriter for AnyDepthWriter {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError> {
        match self {
            AnyDepthWriter::Mcap(w) => w.write(frame),
            AnyDepthWriter::Npy(w) => w.write(frame),
            AnyDepthWriter::Png16(w) => w.write(frame),
            AnyDepthWriter::Preview(w) => w.write(frame),
        }
    }
    fn close(self, completion: &Completion) -> Result<Summary, OutputError> {
        match self {
            AnyDepthWriter::Mcap(w) => (*w).close(completion),
            AnyDepthWriter::Npy(w) => w.close(completion),
            AnyDepthWriter::Png16(w) => w.close(completion),
            AnyDepthWriter::Preview(w) => w.close(completion),
        }
    }
}

/// Depth in millimetres for `16UC1`/png16: rounded, NaN and non-positive → 0 ("no depth"),
/// saturating at 65535 (so +inf is 65535).
pub fn metres_to_millimetres(d: f32) -> u16 {
    if d.is_nan() || d <= 0.0 {
        0
    } else {
        // `as` saturates; a depth under 0.5 mm still has depth, so keep it off 0.
        ((d * 1000.0).round() as u16).max(1)
    }
}

/// Frame bookkeeping shared by the writers: counts, stamp range, `timestamps.txt` lines.
#[derive(Debug, Default)]
pub(crate) struct Progress {
    frames: u64,
    /// Indexes written, for folder outputs where an index names a file.
    indexes: std::collections::BTreeSet<u64>,
    first_stamp_ns: Option<u64>,
    last_stamp_ns: Option<u64>,
    timestamps: String,
}

impl Progress {
    /// Folder outputs: a second frame with the same index would silently replace the first.
    pub(crate) fn claim_index(
        &mut self,
        frame: &DepthFrame,
        path: &Path,
    ) -> Result<(), OutputError> {
        if self.indexes.insert(frame.index) {
            Ok(())
        } else {
            Err(OutputError::DuplicateIndex {
                path: path.to_owned(),
                index: frame.index,
            })
        }
    }

    pub(crate) fn frames(&self) -> u64 {
        self.frames
    }

    pub(crate) fn record(&mut self, frame: &DepthFrame) {
        self.frames += 1;
        self.first_stamp_ns.get_or_insert(frame.stamp_ns);
        self.last_stamp_ns = Some(frame.stamp_ns);
        // `index stamp_ns`: integers, so the file round-trips the exact ROS time.
        let _ = writeln!(self.timestamps, "{:010} {}", frame.index, frame.stamp_ns);
    }

    pub(crate) fn summary(
        &self,
        path: PathBuf,
        format: OutputFormat,
        completion: &Completion,
    ) -> Summary {
        Summary {
            path,
            format,
            frames: self.frames,
            first_stamp_ns: self.first_stamp_ns,
            last_stamp_ns: self.last_stamp_ns,
            complete: *completion == Completion::Complete,
        }
    }

    /// Closes a folder output: `timestamps.txt`, the [`INCOMPLETE_MARKER`] if the job did not
    /// finish, then the synced folder is renamed onto its name.
    pub(crate) fn commit_folder(
        &self,
        dir: PartialDir,
        format: OutputFormat,
        completion: &Completion,
    ) -> Result<Summary, OutputError> {
        let io = |path: PathBuf| move |source| OutputError::Io { path, source };
        let path = dir.path().join("timestamps.txt");
        std::fs::write(&path, &self.timestamps).map_err(io(path.clone()))?;
        if let Completion::Incomplete { error } = completion {
            let path = dir.path().join(INCOMPLETE_MARKER);
            let text = format!(
                "This output holds the first {} frames of its job only: {error}\n",
                self.frames
            );
            std::fs::write(&path, text).map_err(io(path.clone()))?;
        }
        let path = dir.commit()?;
        Ok(self.summary(path, format, completion))
    }
}

/// The file name of a frame in folder outputs: the index in 10 digits, as `test.py` names them.
pub fn frame_file_name(index: u64, extension: &str) -> String {
    format!("{index:010}.{extension}")
}

pub(crate) fn check_units(
    config: &OutputConfig,
    allowed: &[DepthUnits],
) -> Result<DepthUnits, OutputError> {
    let units = config.units();
    if allowed.contains(&units) {
        Ok(units)
    } else {
        Err(OutputError::Units {
            path: config.path.clone(),
            format: config.format,
            units,
        })
    }
}

pub(crate) fn check_shapes(frame: &DepthFrame) -> Result<(), OutputError> {
    let (h, w) = frame.dims();
    if let Some(n) = &frame.normalized {
        if n.dim() != (h, w) {
            return Err(OutputError::Shape {
                index: frame.index,
                what: "normalized",
                got: n.shape().to_vec(),
                want: vec![h, w],
            });
        }
    }
    if let Some(g) = &frame.ground_truth_m {
        if g.dim() != (h, w) {
            return Err(OutputError::Shape {
                index: frame.index,
                what: "ground_truth_m",
                got: g.shape().to_vec(),
                want: vec![h, w],
            });
        }
    }
    if let Some(e) = &frame.events {
        if e.dim() != (2, h, w) {
            return Err(OutputError::Shape {
                index: frame.index,
                what: "events",
                got: e.shape().to_vec(),
                want: vec![2, h, w],
            });
        }
    }
    if h > u32::MAX as usize / 4
        || w > u32::MAX as usize / 4
        || (h * w).saturating_mul(4) > u32::MAX as usize
    {
        return Err(OutputError::TooLarge {
            index: frame.index,
            height: h,
            width: w,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn millimetres_round_saturate_and_mark_invalid() {
        assert_eq!(metres_to_millimetres(1.2344), 1234);
        assert_eq!(metres_to_millimetres(1.2346), 1235);
        assert_eq!(metres_to_millimetres(f32::NAN), 0);
        assert_eq!(metres_to_millimetres(-1.0), 0);
        assert_eq!(metres_to_millimetres(0.0), 0);
        assert_eq!(metres_to_millimetres(0.0001), 1);
        assert_eq!(metres_to_millimetres(70.0), 65535);
        assert_eq!(metres_to_millimetres(f32::INFINITY), 65535);
    }

    #[test]
    fn frame_names_have_ten_digits() {
        assert_eq!(frame_file_name(42, "npy"), "0000000042.npy");
    }
}
