//! HDF5 event recordings in the two layouts event-camera datasets publish, and MVSEC's
//! ground-truth depth.
//!
//! - **DSEC** (`events.h5`): `events/x`, `events/y` (u16), `events/p` (u8, 1 = ON),
//!   `events/t` (u32 µs relative to `t_offset`), the scalar `t_offset` (i64 µs), and
//!   `ms_to_idx` (u64: entry `k` is the index of the first event with `t ≥ k` ms). Every dataset
//!   is compressed with the Blosc filter (HDF5 filter 32001; zstd codec, bit shuffle), which
//!   [`blosc`] decodes. Event time = `t + t_offset`.
//! - **MVSEC** (`*_data.hdf5`): `davis/left/events` (or `davis/right/events`), N × 4 float64 rows
//!   `[x, y, t, p]`, `t` in seconds since the Unix epoch, `p` = ±1. Event time =
//!   `round(t · 10⁶)` µs (ties to even, as numpy rounds), ON where `p > 0`.
//! - **MVSEC ground truth** (`*_gt.hdf5`): `davis/left/depth_image_raw`, N × H × W float32 metres
//!   (NaN where the lidar saw nothing), stamped by `davis/left/depth_image_raw_ts` (N float64 s).
//!
//! Neither layout states the sensor size, so batches carry width/height 0 and nothing is
//! dropped as out of sensor; the caller supplies the size (`--sensor-size`).
//!
//! The HDF5 container itself is read by `hdf5-reader`, a pure-Rust, read-only decoder built to
//! take hostile input (bounds-checked cursors, cycle and depth limits on every traversal,
//! allocation limits): a C libhdf5 can abort the process on a corrupt file, and its static
//! build needs CMake. It finds the datasets and parses their object headers and chunk
//! B-trees. The event data are then read as follows:
//!
//! - chunked datasets with a version-1 B-tree chunk index (what h5py writes by default, so
//!   every DSEC and MVSEC file): the index is walked once at open (`ChunkIndex`, 32 bytes a
//!   chunk) and each chunk is read and decoded once, when the batches reach it, through the
//!   reader's filter pipeline (deflate, shuffle, ..., and Blosc). The reader's own hyperslab
//!   reads walk the whole B-tree on every call, which for a DSEC file of 400 k chunks would
//!   cost far more than the decoding;
//! - contiguous MVSEC rows: read straight from the file into a reused buffer;
//! - anything else (HDF5 1.10 chunk indexes, compact datasets): hyperslab reads
//!   (`read_slice`), decoding only the chunks under the batch, kept by the reader's chunk
//!   cache ([`CHUNK_CACHE_BYTES`]).
//!
//! Memory is bounded by the batch, one decoded chunk per dataset (at most [`MAX_CHUNK_BYTES`]),
//! the chunk index and, on the hyperslab path, the chunk cache. Depth maps are read one at a
//! time as hyperslabs.
//!
//! Unallocated chunks of an HDF5 dataset read as its fill value, so a corrupt extent could
//! make a small file stream billions of zero events. A dataset whose decoded size exceeds
//! [`MAX_EXPANSION`] times the file's size is therefore refused
//! (`dataset_extent_out_of_bounds`); real recordings compress 2–10×.
//!
//! Errors are [`EventsError::Format`] with `format` = `"hdf5"`, a stable `kind`, the dataset's
//! path in the message and, as offset, the file address of the object concerned (its object
//! header) or of the failing structure where the HDF5 reader names one.

pub mod blosc;

use std::path::{Path, PathBuf};

use hdf5_reader::messages::filter_pipeline::FilterDescription;
use hdf5_reader::{
    Dataset, Datatype, FilterRegistry, Hdf5File, OpenOptions, SliceInfo, SliceInfoElem,
};
use ndarray::Array2;

use crate::events::error::EventsError;
use crate::events::event::{Event, EventBatch};
use crate::events::formats::{EventStream, StreamDescription, MAX_BATCH_EVENTS};
use crate::events::mcap_reader::Warning;

/// `format` of every error this module returns.
const FORMAT: &str = "hdf5";
/// HDF5's registered id of the Blosc filter.
const BLOSC_FILTER_ID: u16 = 32001;
/// Largest decoded chunk accepted. Writers keep chunks far smaller (h5py aims at ≤ 1 MiB), so
/// this only stops a corrupt chunk shape from allocating.
pub const MAX_CHUNK_BYTES: usize = 64 << 20;
/// Decoded chunks the HDF5 reader keeps between hyperslab reads (shared by the datasets of a
/// file; the direct chunk path keeps one chunk a dataset itself). Chunks larger than a quarter
/// of this are decoded again by each batch that touches them: time, never correctness.
pub const CHUNK_CACHE_BYTES: usize = 64 << 20;
/// Largest single read (one batch of one dataset, one depth map, the depth stamps).
const MAX_READ_BYTES: usize = 256 << 20;
/// A dataset may decode to at most this many times the file's size (see the module docs).
pub const MAX_EXPANSION: u64 = 1024;
/// The MVSEC camera read when none is named.
pub const DEFAULT_CAMERA: &str = "davis/left";

/// The HDF5 signature, at offset 0 or, behind a user block, at 512, 1024, 2048, ...
const SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// Whether `head` (a file's first bytes) carries the HDF5 signature at offset 0, or at one of
/// the offsets a user block may push it to (512, 1024, 2048, ... as far as `head` reaches).
pub fn sniff(head: &[u8]) -> bool {
    if head.starts_with(SIGNATURE) {
        return true;
    }
    let mut at = 512usize;
    while let Some(window) = head.get(at..at + SIGNATURE.len()) {
        if window == SIGNATURE {
            return true;
        }
        at *= 2;
    }
    false
}

/// Which layout an HDF5 file holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Hdf5Layout {
    /// DSEC `events.h5`: `events/{x,y,p,t}`, `t_offset`, `ms_to_idx`.
    DsecEvents,
    /// MVSEC `*_data.hdf5`: `<camera>/events` (camera e.g. `davis/left`).
    MvsecEvents { camera: String },
    /// MVSEC `*_gt.hdf5`: `<camera>/depth_image_raw` and `_ts`.
    MvsecDepth { camera: String },
}

impl Hdf5Layout {
    /// Stable name: `dsec_events`, `mvsec_events`, `mvsec_depth`.
    pub fn name(&self) -> &'static str {
        match self {
            Hdf5Layout::DsecEvents => "dsec_events",
            Hdf5Layout::MvsecEvents { .. } => "mvsec_events",
            Hdf5Layout::MvsecDepth { .. } => "mvsec_depth",
        }
    }
}

/// Which layout the file at `path` has. `stream` picks the MVSEC camera (`davis/right`,
/// `/davis/right/events` and `davis/right/depth_image_raw` all name it); the left one by
/// default. A file with neither layout is an `unknown_hdf5_layout` error listing its datasets.
pub fn probe(path: &Path, stream: Option<&str>) -> Result<Hdf5Layout, EventsError> {
    H5::open(path)?.probe(stream)
}

/// Opens the event stream of a DSEC or MVSEC file (see [`probe`] for `stream`).
pub fn open_events(path: &Path, stream: Option<&str>) -> Result<Box<dyn EventStream>, EventsError> {
    H5::open(path)?.into_stream(stream)
}

/// Decodes a whole in-memory HDF5 file: every event of its stream, or every depth map. For
/// fuzzing; returns what was read.
pub fn decode_bytes(data: &[u8]) -> Result<DecodeSummary, EventsError> {
    let h5 = H5::from_bytes(data)?;
    match h5.probe(None)? {
        Hdf5Layout::MvsecDepth { camera } => {
            let depth = MvsecDepth::from_h5(h5, &camera)?;
            for i in 0..depth.len() {
                depth.read(i)?;
            }
            Ok(DecodeSummary {
                events: 0,
                dropped: 0,
                maps: depth.len(),
            })
        }
        _ => {
            let mut stream = h5.into_stream(None)?;
            let mut summary = DecodeSummary::default();
            while let Some(batch) = stream.next_batch()? {
                summary.events += batch.events.len() as u64;
                summary.dropped += batch.dropped;
            }
            Ok(summary)
        }
    }
}

/// What [`decode_bytes`] read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeSummary {
    pub events: u64,
    pub dropped: u64,
    pub maps: usize,
}

/// An open file: the HDF5 reader plus what errors need to name.
struct H5 {
    file: Hdf5File,
    path: PathBuf,
    len: u64,
    /// The file again, for reading contiguous rows straight into a reused buffer (the HDF5
    /// reader allocates and zeroes a fresh buffer for every read). `None` in memory.
    #[cfg_attr(not(unix), allow(dead_code))]
    raw: Option<std::fs::File>,
}

/// Reader options: the Blosc filter registered, and the limits of the module docs.
fn open_options() -> OpenOptions {
    OpenOptions::default()
        .with_filter_registry(filter_registry())
        .with_chunk_cache_bytes(CHUNK_CACHE_BYTES)
        .with_max_chunk_bytes(MAX_CHUNK_BYTES)
        .with_max_read_bytes(MAX_READ_BYTES)
}

/// hdf5-reader's built-in filters (deflate, shuffle, Fletcher-32, ...) plus Blosc.
fn filter_registry() -> FilterRegistry {
    let mut registry = FilterRegistry::new();
    registry.register(BLOSC_FILTER_ID, Box::new(blosc_filter));
    registry
}

/// HDF5 filter 32001. Its client data are (filter revision, Blosc format version, type size,
/// chunk size in bytes, level, shuffle, codec); the chunk size bounds what the buffer may
/// decode to.
fn blosc_filter(
    desc: &FilterDescription,
    data: &[u8],
    _element_size: usize,
) -> hdf5_reader::error::Result<Vec<u8>> {
    let limit = match desc.client_data.get(3) {
        Some(&n) if n > 0 => (n as usize).min(MAX_CHUNK_BYTES),
        _ => MAX_CHUNK_BYTES,
    };
    blosc::decompress(data, limit).map_err(|e| match e {
        blosc::BloscError::Unsupported(_) => {
            hdf5_reader::error::Error::UnsupportedFilter(e.to_string())
        }
        blosc::BloscError::Corrupt(_) => {
            hdf5_reader::error::Error::DecompressionError(e.to_string())
        }
    })
}

/// Maps an HDF5 reader error about `object` (a dataset path, or what was being read) at file
/// address `address` to the engine's error.
fn h5_error(
    file: &Path,
    object: &str,
    address: u64,
    err: hdf5_reader::error::Error,
) -> EventsError {
    use hdf5_reader::error::Error as E;
    let mut inner = &err;
    while let E::Context { source, .. } = inner {
        inner = source;
    }
    let (kind, offset) = match inner {
        E::Io(_) => {
            let source = match err {
                E::Io(io) => io,
                other => std::io::Error::other(other.to_string()),
            };
            return EventsError::Io {
                file: file.to_path_buf(),
                source,
            };
        }
        E::InvalidMagic => ("not_hdf5", 0),
        E::UnexpectedEof { offset, .. } => ("truncated", *offset),
        E::OffsetOutOfBounds(offset) => ("address_out_of_bounds", *offset),
        E::ChecksumMismatch { .. } => ("checksum_mismatch", address),
        E::UnsupportedFilter(_) => ("unsupported_filter", address),
        E::DecompressionError(_) | E::FilterError(_) => ("chunk_decompression_failed", address),
        E::ResourceLimit(_) => ("resource_limit", address),
        E::TypeMismatch { .. } => ("unsupported_dtype", address),
        E::DatasetNotFound(_) | E::GroupNotFound(_) => ("dataset_not_found", address),
        E::UnsupportedSuperblockVersion(_)
        | E::UnsupportedObjectHeaderVersion(_)
        | E::UnsupportedBTreeVersion(_)
        | E::UnsupportedDatatypeClass(_)
        | E::UnsupportedLayoutClass(_)
        | E::UnsupportedLayoutVersion(_)
        | E::UnsupportedChunkIndexType(_)
        | E::UnsupportedEncoding(_) => ("unsupported_hdf5_feature", address),
        _ => ("corrupt_hdf5", address),
    };
    EventsError::Format {
        file: file.to_path_buf(),
        format: FORMAT,
        kind,
        offset,
        message: format!("{object}: {err}"),
    }
}

fn is_not_found(err: &hdf5_reader::error::Error) -> bool {
    match err {
        hdf5_reader::error::Error::DatasetNotFound(_)
        | hdf5_reader::error::Error::GroupNotFound(_) => true,
        hdf5_reader::error::Error::Context { source, .. } => is_not_found(source),
        _ => false,
    }
}

/// The camera an MVSEC `stream` option names (`/davis/right/events` → `davis/right`).
fn camera_of(stream: Option<&str>) -> String {
    let s = stream.unwrap_or("").trim_matches('/');
    let s = s
        .strip_suffix("/events")
        .or_else(|| s.strip_suffix("/depth_image_raw"))
        .unwrap_or(s);
    if s.is_empty() {
        DEFAULT_CAMERA.to_string()
    } else {
        s.to_string()
    }
}

impl H5 {
    fn open(path: &Path) -> Result<Self, EventsError> {
        let len = std::fs::metadata(path)
            .map_err(|source| EventsError::Io {
                file: path.to_path_buf(),
                source,
            })?
            .len();
        let file = Hdf5File::open_with_options(path, open_options())
            .map_err(|e| h5_error(path, "superblock", 0, e))?;
        let raw = std::fs::File::open(path).map_err(|source| EventsError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            len,
            raw: Some(raw),
        })
    }

    fn from_bytes(data: &[u8]) -> Result<Self, EventsError> {
        let path = PathBuf::from("<memory>");
        let file = Hdf5File::from_bytes_with_options(data, open_options())
            .map_err(|e| h5_error(&path, "superblock", 0, e))?;
        Ok(Self {
            file,
            path,
            len: data.len() as u64,
            raw: None,
        })
    }

    /// Fills `buf` from HDF5 address `address` (relative to the superblock, as every address
    /// in the file is).
    fn read_exact_at(&self, address: u64, buf: &mut [u8]) -> hdf5_reader::error::Result<()> {
        #[cfg(unix)]
        if let Some(raw) = &self.raw {
            use std::os::unix::fs::FileExt;
            let base = self.file.superblock().base_address;
            let needed = buf.len() as u64;
            let pos = address.checked_add(base);
            match pos.and_then(|p| p.checked_add(needed)) {
                Some(end) if end <= self.len => {}
                _ => {
                    return Err(hdf5_reader::error::Error::UnexpectedEof {
                        offset: address,
                        needed,
                        available: self.len.saturating_sub(address),
                    })
                }
            }
            return Ok(raw.read_exact_at(buf, pos.unwrap_or(0))?);
        }
        let bytes = self.file.storage().read_range(address, buf.len())?;
        if bytes.len() != buf.len() {
            return Err(hdf5_reader::error::Error::UnexpectedEof {
                offset: address,
                needed: buf.len() as u64,
                available: bytes.len() as u64,
            });
        }
        buf.copy_from_slice(bytes.as_ref());
        Ok(())
    }

    fn format_error(&self, kind: &'static str, offset: u64, message: String) -> EventsError {
        EventsError::Format {
            file: self.path.clone(),
            format: FORMAT,
            kind,
            offset,
            message,
        }
    }

    /// The dataset at `path`, `None` where the file has no such object.
    fn lookup(&self, path: &str) -> Result<Option<Dataset>, EventsError> {
        match self.file.dataset(path) {
            Ok(ds) => Ok(Some(ds)),
            Err(e) if is_not_found(&e) => Ok(None),
            Err(e) => Err(h5_error(&self.path, path, 0, e)),
        }
    }

    fn dataset(&self, path: &str) -> Result<Dataset, EventsError> {
        self.file
            .dataset(path)
            .map_err(|e| h5_error(&self.path, path, 0, e))
    }

    /// Names of the groups under `path`, empty where there is no such group.
    fn subgroups(&self, path: &str) -> Result<Vec<String>, EventsError> {
        match self.file.group(path).and_then(|g| g.member_names()) {
            Ok((groups, _)) => Ok(groups),
            Err(e) if is_not_found(&e) => Ok(Vec::new()),
            Err(e) => Err(h5_error(&self.path, path, 0, e)),
        }
    }

    /// Up to 64 dataset paths, four groups deep and from at most 256 groups, for the message
    /// of an unknown layout.
    fn list_datasets(&self) -> Vec<String> {
        const MAX_NAMES: usize = 64;
        const MAX_DEPTH: usize = 4;
        const MAX_GROUPS: usize = 256;
        let mut found = Vec::new();
        let mut pending = vec![(String::new(), 0usize)];
        let mut visited = 0;
        while let Some((prefix, depth)) = pending.pop() {
            if found.len() >= MAX_NAMES || visited >= MAX_GROUPS {
                break;
            }
            visited += 1;
            let group = if prefix.is_empty() {
                self.file.root_group()
            } else {
                self.file.group(&prefix)
            };
            let Ok((groups, datasets)) = group.and_then(|g| g.member_names()) else {
                continue;
            };
            let join = |name: &str| {
                if prefix.is_empty() {
                    name.to_string()
                } else {
                    format!("{prefix}/{name}")
                }
            };
            found.extend(datasets.iter().map(|d| join(d)));
            if depth < MAX_DEPTH {
                let room = MAX_GROUPS.saturating_sub(pending.len());
                pending.extend(groups.iter().take(room).rev().map(|g| (join(g), depth + 1)));
            }
        }
        found.truncate(MAX_NAMES);
        found
    }

    fn probe(&self, stream: Option<&str>) -> Result<Hdf5Layout, EventsError> {
        let dsec = ["events/x", "events/y", "events/p", "events/t"];
        let mut dsec_found = 0;
        for name in dsec {
            if self.lookup(name)?.is_some() {
                dsec_found += 1;
            }
        }
        if dsec_found == dsec.len() {
            let named = stream.map(|s| s.trim_matches('/')).unwrap_or("events");
            if !named.is_empty() && named != "events" {
                return Err(EventsError::TopicNotFound {
                    file: self.path.clone(),
                    topic: named.to_string(),
                    candidates: "events (DSEC layout)".into(),
                });
            }
            return Ok(Hdf5Layout::DsecEvents);
        }
        let camera = camera_of(stream);
        if self.lookup(&format!("{camera}/events"))?.is_some() {
            return Ok(Hdf5Layout::MvsecEvents { camera });
        }
        if self.lookup(&format!("{camera}/depth_image_raw"))?.is_some() {
            return Ok(Hdf5Layout::MvsecDepth { camera });
        }
        if stream.is_some() {
            let mut cameras = Vec::new();
            for group in self.subgroups("davis")? {
                let cam = format!("davis/{group}");
                if self.lookup(&format!("{cam}/events"))?.is_some()
                    || self.lookup(&format!("{cam}/depth_image_raw"))?.is_some()
                {
                    cameras.push(cam);
                }
            }
            if !cameras.is_empty() {
                return Err(EventsError::TopicNotFound {
                    file: self.path.clone(),
                    topic: camera,
                    candidates: cameras.join(", "),
                });
            }
        }
        let names = self.list_datasets();
        Err(self.format_error(
            "unknown_hdf5_layout",
            0,
            format!(
                "neither the DSEC layout (events/x, events/y, events/p, events/t) nor MVSEC's \
                 ({camera}/events or {camera}/depth_image_raw); datasets found: {}",
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            ),
        ))
    }

    fn into_stream(self, stream: Option<&str>) -> Result<Box<dyn EventStream>, EventsError> {
        match self.probe(stream)? {
            Hdf5Layout::DsecEvents => Ok(Box::new(DsecStream::from_h5(self)?)),
            Hdf5Layout::MvsecEvents { camera } => {
                Ok(Box::new(MvsecStream::from_h5(self, &camera)?))
            }
            Hdf5Layout::MvsecDepth { camera } => Err(self.format_error(
                "no_event_stream",
                0,
                format!(
                    "{camera}/depth_image_raw is MVSEC ground-truth depth (a *_gt.hdf5 file); \
                     its events are in the *_data.hdf5 file beside it"
                ),
            )),
        }
    }

    /// Refuses a dataset whose decoded size (`elements` × `bytes_per_element`) is more than
    /// [`MAX_EXPANSION`] times the file.
    fn check_extent(
        &self,
        name: &str,
        ds: &Dataset,
        elements: u64,
        bytes_per_element: u64,
    ) -> Result<(), EventsError> {
        let decoded = elements.saturating_mul(bytes_per_element);
        if decoded > self.len.saturating_mul(MAX_EXPANSION) {
            return Err(self.format_error(
                "dataset_extent_out_of_bounds",
                ds.address(),
                format!(
                    "{name}: {elements} elements decode to {decoded} bytes, over {MAX_EXPANSION} \
                     times the file's {} bytes (a corrupt extent)",
                    self.len
                ),
            ));
        }
        Ok(())
    }
}

/// A 1-D selection `start..start + n`.
fn range(start: u64, n: usize) -> SliceInfoElem {
    SliceInfoElem::Slice {
        start,
        end: start + n as u64,
        step: 1,
    }
}

/// Reads a hyperslab as a flat row-major vector.
fn read_flat<T: hdf5_reader::H5Type>(
    ds: &Dataset,
    sel: Vec<SliceInfoElem>,
) -> hdf5_reader::error::Result<Vec<T>> {
    let array = ds.read_slice::<T>(&SliceInfo { selections: sel })?;
    if array.is_standard_layout() {
        let (v, offset) = array.into_raw_vec_and_offset();
        if offset.unwrap_or(0) == 0 {
            return Ok(v);
        }
        return Ok(v.into_iter().skip(offset.unwrap_or(0)).collect());
    }
    Ok(array.iter().cloned().collect())
}

/// An integer dataset's element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum IntType {
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
}

fn int_type(dtype: &Datatype) -> Option<IntType> {
    match dtype {
        Datatype::FixedPoint { size, signed, .. } => Some(match (size, signed) {
            (1, false) => IntType::U8,
            (2, false) => IntType::U16,
            (4, false) => IntType::U32,
            (8, false) => IntType::U64,
            (1, true) => IntType::I8,
            (2, true) => IntType::I16,
            (4, true) => IntType::I32,
            (8, true) => IntType::I64,
            _ => return None,
        }),
        // h5py stores numpy bools as an enum over int8.
        Datatype::Enum { base, .. } => int_type(base),
        _ => None,
    }
}

/// Whether integers of `dtype` are stored little-endian (the HDF5 default).
fn is_little_endian(dtype: &Datatype) -> bool {
    match dtype {
        Datatype::FixedPoint { byte_order, .. } => {
            matches!(byte_order, hdf5_reader::ByteOrder::LittleEndian)
        }
        Datatype::Enum { base, .. } => is_little_endian(base),
        _ => true,
    }
}

/// An integer element type, decoded straight from chunk bytes.
trait Elem: hdf5_reader::H5Type + Copy {
    const SIZE: usize;
    /// `bytes` holds exactly `SIZE` bytes.
    fn decode(bytes: &[u8], little_endian: bool) -> Self;
    /// As i64; u64 values past i64 saturate, which the callers' range checks then reject.
    fn to_i64(self) -> i64;
}

macro_rules! elem {
    ($($t:ty),*) => {$(
        impl Elem for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            #[inline(always)]
            fn decode(bytes: &[u8], little_endian: bool) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(bytes);
                if little_endian {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                }
            }
            #[inline(always)]
            fn to_i64(self) -> i64 {
                i64::try_from(self).unwrap_or(i64::MAX)
            }
        }
    )*};
}
elem!(u8, u16, u32, u64, i8, i16, i32, i64);

/// Reads `n` integers from `start` as i64 through hyperslab reads.
fn read_ints(
    ds: &Dataset,
    ty: IntType,
    start: u64,
    n: usize,
) -> hdf5_reader::error::Result<Vec<i64>> {
    fn widen<T: Elem>(ds: &Dataset, start: u64, n: usize) -> hdf5_reader::error::Result<Vec<i64>> {
        Ok(read_flat::<T>(ds, vec![range(start, n)])?
            .into_iter()
            .map(Elem::to_i64)
            .collect())
    }
    match ty {
        IntType::U8 => widen::<u8>(ds, start, n),
        IntType::U16 => widen::<u16>(ds, start, n),
        IntType::U32 => widen::<u32>(ds, start, n),
        IntType::U64 => widen::<u64>(ds, start, n),
        IntType::I8 => widen::<i8>(ds, start, n),
        IntType::I16 => widen::<i16>(ds, start, n),
        IntType::I32 => widen::<i32>(ds, start, n),
        IntType::I64 => widen::<i64>(ds, start, n),
    }
}

use hdf5_reader::messages::layout::DataLayout;

/// How `ds` is stored (its layout message, `None` where the header has none) and the filters
/// its chunks went through, from its object header.
fn storage_layout(
    file: &Hdf5File,
    ds: &Dataset,
) -> hdf5_reader::error::Result<(Option<DataLayout>, Vec<FilterDescription>)> {
    use hdf5_reader::messages::HdfMessage;
    let sb = file.superblock();
    let header = hdf5_reader::object_header::ObjectHeader::parse_at_storage_with_limit(
        file.storage(),
        ds.address(),
        sb.offset_size,
        sb.length_size,
        1 << 20,
    )?;
    let mut layout = None;
    let mut filters = Vec::new();
    for message in &header.messages {
        match message {
            HdfMessage::DataLayout(l) => layout = Some(l.layout.clone()),
            HdfMessage::FilterPipeline(p) => filters = p.filters.clone(),
            _ => {}
        }
    }
    Ok((layout, filters))
}

/// Where one chunk of a 1-D or 2-D dataset lies.
#[derive(Debug, Clone, Copy)]
struct ChunkRef {
    /// Coordinates of its first element (the second 0 for 1-D datasets).
    first: [u64; 2],
    address: u64,
    /// Stored (filtered) size.
    size: u64,
    filter_mask: u32,
}

/// The chunks of a 1-D or 2-D chunked dataset indexed by a version-1 B-tree (what h5py writes
/// unless asked for the newest format), located once so that each batch decodes only its own
/// chunks. hdf5-reader's hyperslab reads walk the whole B-tree on every call, which on a DSEC
/// or MVSEC file of hundreds of thousands of chunks would cost far more than the decoding; the
/// index here costs 32 bytes a chunk.
struct ChunkIndex {
    chunks: Vec<ChunkRef>,
    /// Chunk shape (the second 1 for 1-D datasets).
    shape: [u64; 2],
    elem_size: usize,
    filters: Vec<FilterDescription>,
    registry: FilterRegistry,
}

impl ChunkIndex {
    /// The index of `ds` (of extent `extent`, the second 1 for 1-D), `None` where its storage
    /// is another kind (contiguous, compact, a newer chunk index, more dimensions), which
    /// hyperslab reads then serve.
    fn locate(
        file: &Hdf5File,
        ds: &Dataset,
        extent: [u64; 2],
    ) -> hdf5_reader::error::Result<Option<Self>> {
        use hdf5_reader::btree_v1::{collect_btree_v1_leaves_storage, BTreeV1Key};
        use hdf5_reader::error::Error as E;
        let ndim = ds.ndim();
        if ndim != 1 && ndim != 2 {
            return Ok(None);
        }
        let sb = file.superblock();
        let (layout, filters) = storage_layout(file, ds)?;
        let Some(DataLayout::Chunked {
            address,
            dims,
            chunk_indexing: None,
            ..
        }) = layout
        else {
            return Ok(None);
        };
        let shape = match dims[..] {
            [a] if ndim == 1 => [u64::from(a), 1],
            [a, b] if ndim == 2 => [u64::from(a), u64::from(b)],
            _ => return Ok(None),
        };
        let elem_size = ds.raw_element_size()?;
        if shape.contains(&0) {
            return Err(E::InvalidData(format!("chunk shape {dims:?}")));
        }
        let decoded = usize::try_from(shape[0] * shape[1])
            .ok()
            .and_then(|n| n.checked_mul(elem_size))
            .filter(|&b| b <= MAX_CHUNK_BYTES);
        if decoded.is_none() {
            return Err(E::ResourceLimit(format!(
                "chunks of {dims:?} elements exceed the {MAX_CHUNK_BYTES} byte chunk limit"
            )));
        }
        // The undefined address: all ones in the file's offset size.
        let undefined = 1u64
            .checked_shl(8 * u32::from(sb.offset_size))
            .map_or(u64::MAX, |v| v - 1);
        let mut chunks = Vec::new();
        if address != undefined {
            let leaves = collect_btree_v1_leaves_storage(
                file.storage(),
                address,
                sb.offset_size,
                sb.length_size,
                Some(ndim as u32),
                &dims,
                None,
            )?;
            for (key, child) in leaves {
                let BTreeV1Key::RawData {
                    chunk_size,
                    filter_mask,
                    offsets,
                } = key
                else {
                    return Err(E::InvalidData("group key in a chunk B-tree".into()));
                };
                let first = [
                    offsets.first().copied().unwrap_or(u64::MAX),
                    if ndim == 2 {
                        offsets.get(1).copied().unwrap_or(u64::MAX)
                    } else {
                        0
                    },
                ];
                if first[0] % shape[0] != 0 || first[1] % shape[1] != 0 {
                    return Err(E::InvalidData(format!(
                        "chunk at {first:?} is not on the {dims:?} chunk grid"
                    )));
                }
                // Chunks past the extent are left over from a shrink; they hold no elements.
                if first[0] < extent[0] && first[1] < extent[1] {
                    chunks.push(ChunkRef {
                        first,
                        address: child,
                        size: u64::from(chunk_size),
                        filter_mask,
                    });
                }
            }
            chunks.sort_unstable_by_key(|c| c.first);
            if chunks.windows(2).any(|w| w[0].first == w[1].first) {
                return Err(E::InvalidData("two chunks index the same elements".into()));
            }
        }
        Ok(Some(Self {
            chunks,
            shape,
            elem_size,
            filters,
            registry: filter_registry(),
        }))
    }

    /// Reads and decodes the chunk whose first element is at `first`.
    fn decode(&self, file: &Hdf5File, first: [u64; 2]) -> hdf5_reader::error::Result<Vec<u8>> {
        use hdf5_reader::error::Error as E;
        let k = self
            .chunks
            .binary_search_by_key(&first, |c| c.first)
            .map_err(|_| E::InvalidData(format!("no chunk holds the element at {first:?}")))?;
        let c = self.chunks[k];
        let expected = (self.shape[0] * self.shape[1]) as usize * self.elem_size;
        // A stored chunk is at most its decoded size plus a filter's framing; more is corrupt.
        let size = usize::try_from(c.size)
            .ok()
            .filter(|&s| s <= expected.saturating_mul(2).saturating_add(1 << 16))
            .ok_or_else(|| E::InvalidData(format!("chunk at {first:?}: stored size {}", c.size)))?;
        let raw = file.storage().read_range(c.address, size)?;
        let data = if self.filters.is_empty() {
            raw.as_ref().to_vec()
        } else {
            hdf5_reader::filters::apply_pipeline_with_limit(
                raw.as_ref(),
                &self.filters,
                c.filter_mask,
                self.elem_size,
                Some(&self.registry),
                Some(expected),
            )?
        };
        if data.len() != expected {
            return Err(E::InvalidData(format!(
                "chunk at {first:?} decodes to {} bytes, expected {expected}",
                data.len()
            )));
        }
        Ok(data)
    }
}

/// One DSEC column: its dataset, path, type, and the chunk it is in.
struct Column {
    ds: Dataset,
    name: &'static str,
    ty: IntType,
    little_endian: bool,
    index: Option<ChunkIndex>,
    /// The decoded chunk last read (its first element, its bytes).
    current: Option<(u64, Vec<u8>)>,
}

impl Column {
    /// Elements `start..start + n`, decoding each chunk once however many batches share it.
    fn read<T: Elem>(
        &mut self,
        file: &Hdf5File,
        start: u64,
        n: usize,
    ) -> hdf5_reader::error::Result<Vec<T>> {
        let Some(index) = &self.index else {
            return read_flat::<T>(&self.ds, vec![range(start, n)]);
        };
        if index.elem_size != T::SIZE {
            return Err(hdf5_reader::error::Error::InvalidData(format!(
                "{}-byte elements read as {} bytes",
                index.elem_size,
                T::SIZE
            )));
        }
        let mut out = Vec::with_capacity(n);
        let end = start + n as u64;
        let mut pos = start;
        let chunk_len = index.shape[0];
        while pos < end {
            let first = pos - pos % chunk_len;
            let bytes = match &self.current {
                Some((f, bytes)) if *f == first => bytes,
                _ => {
                    &self
                        .current
                        .insert((first, index.decode(file, [first, 0])?))
                        .1
                }
            };
            let from = (pos - first) as usize;
            let to = (end.min(first + chunk_len) - first) as usize;
            let le = self.little_endian;
            out.extend(
                bytes[from * T::SIZE..to * T::SIZE]
                    .chunks_exact(T::SIZE)
                    .map(|b| T::decode(b, le)),
            );
            pos = first + to as u64;
        }
        Ok(out)
    }

    /// Elements `start..start + n` as i64, whatever the integer type.
    fn read_i64(
        &mut self,
        file: &Hdf5File,
        start: u64,
        n: usize,
    ) -> hdf5_reader::error::Result<Vec<i64>> {
        fn widen<T: Elem>(v: Vec<T>) -> Vec<i64> {
            v.into_iter().map(Elem::to_i64).collect()
        }
        Ok(match self.ty {
            IntType::U8 => widen(self.read::<u8>(file, start, n)?),
            IntType::U16 => widen(self.read::<u16>(file, start, n)?),
            IntType::U32 => widen(self.read::<u32>(file, start, n)?),
            IntType::U64 => widen(self.read::<u64>(file, start, n)?),
            IntType::I8 => widen(self.read::<i8>(file, start, n)?),
            IntType::I16 => widen(self.read::<i16>(file, start, n)?),
            IntType::I32 => widen(self.read::<i32>(file, start, n)?),
            IntType::I64 => self.read::<i64>(file, start, n)?,
        })
    }
}

/// The events of a DSEC `events.h5`, read in lock-step from the four datasets, one batch of
/// at most [`MAX_BATCH_EVENTS`] at a time.
pub struct DsecStream {
    h5: H5,
    desc: StreamDescription,
    x: Column,
    y: Column,
    p: Column,
    t: Column,
    ms_to_idx: Option<(Dataset, u64)>,
    t_offset: i64,
    len: u64,
    pos: u64,
    batch_index: u64,
    done: bool,
    warnings: Vec<Warning>,
}

impl DsecStream {
    pub fn open(path: &Path) -> Result<Self, EventsError> {
        Self::from_h5(H5::open(path)?)
    }

    fn from_h5(h5: H5) -> Result<Self, EventsError> {
        let column = |name: &'static str| -> Result<Column, EventsError> {
            let ds = h5.dataset(name)?;
            let ty = int_type(ds.dtype()).ok_or_else(|| {
                h5.format_error(
                    "unsupported_dtype",
                    ds.address(),
                    format!(
                        "{name}: element type {:?} is not an integer type",
                        ds.dtype()
                    ),
                )
            })?;
            if ds.ndim() != 1 {
                return Err(h5.format_error(
                    "unexpected_shape",
                    ds.address(),
                    format!("{name}: shape {:?}, expected one dimension", ds.shape()),
                ));
            }
            Ok(Column {
                little_endian: is_little_endian(ds.dtype()),
                ds,
                name,
                ty,
                index: None,
                current: None,
            })
        };
        let (mut x, mut y, mut p, mut t) = (
            column("events/x")?,
            column("events/y")?,
            column("events/p")?,
            column("events/t")?,
        );
        let len = t.ds.shape()[0];
        for c in [&x, &y, &p] {
            let n = c.ds.shape()[0];
            if n != len {
                return Err(h5.format_error(
                    "dataset_length_mismatch",
                    c.ds.address(),
                    format!(
                        "{} holds {n} events but events/t holds {len}; the four event datasets \
                         must have one length",
                        c.name
                    ),
                ));
            }
        }
        // x, y, p and t together: 2 + 2 + 1 + 4 bytes an event in DSEC's own types.
        h5.check_extent("events", &t.ds, len, 9)?;
        for c in [&mut x, &mut y, &mut p, &mut t] {
            c.index = ChunkIndex::locate(&h5.file, &c.ds, [len, 1])
                .map_err(|e| h5_error(&h5.path, c.name, c.ds.address(), e))?;
        }

        let mut warnings = Vec::new();
        let t_offset = match h5.lookup("t_offset")? {
            Some(ds) => {
                let ty = int_type(ds.dtype()).filter(|_| ds.shape().iter().product::<u64>() == 1);
                let value = match ty {
                    Some(ty) => read_scalar_int(&ds, ty)
                        .map_err(|e| h5_error(&h5.path, "t_offset", ds.address(), e))?,
                    None => {
                        return Err(h5.format_error(
                            "unsupported_dtype",
                            ds.address(),
                            format!(
                                "t_offset: {:?} of shape {:?}, expected one integer",
                                ds.dtype(),
                                ds.shape()
                            ),
                        ))
                    }
                };
                if value == i64::MAX && ty == Some(IntType::U64) {
                    return Err(h5.format_error(
                        "time_out_of_range",
                        ds.address(),
                        "t_offset: over the largest signed 64-bit time".into(),
                    ));
                }
                value
            }
            None => {
                warnings.push(Warning::Other(
                    "DSEC file without t_offset: event times are events/t as stored".into(),
                ));
                0
            }
        };
        let ms_to_idx = match h5.lookup("ms_to_idx")? {
            Some(ds) if ds.ndim() == 1 && int_type(ds.dtype()).is_some() => {
                let n = ds.shape()[0];
                Some((ds, n))
            }
            Some(ds) => {
                warnings.push(Warning::Other(format!(
                    "ms_to_idx has type {:?} and shape {:?}; seeking by time is off",
                    ds.dtype(),
                    ds.shape()
                )));
                None
            }
            None => None,
        };
        Ok(Self {
            h5,
            desc: StreamDescription {
                format: "hdf5_dsec",
                encoding: None,
                width: None,
                height: None,
                stream: Some("events".into()),
            },
            x,
            y,
            p,
            t,
            ms_to_idx,
            t_offset,
            len,
            pos: 0,
            batch_index: 0,
            done: false,
            warnings,
        })
    }

    /// Events in the file.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `t_offset` added to every `events/t`, µs.
    pub fn t_offset(&self) -> i64 {
        self.t_offset
    }

    fn read_err(&self, c: &Column, e: hdf5_reader::error::Error) -> EventsError {
        h5_error(&self.h5.path, c.name, c.ds.address(), e)
    }

    fn time_error(&self, index: u64, t: i64) -> EventsError {
        self.h5.format_error(
            "time_out_of_range",
            self.t.ds.address(),
            format!(
                "events/t[{index}] = {t} plus t_offset {} is outside signed 64-bit µs",
                self.t_offset
            ),
        )
    }

    fn read_batch(&mut self, n: usize) -> Result<EventBatch, EventsError> {
        let start = self.pos;
        let mut events = Vec::with_capacity(n);
        let mut dropped = 0u64;
        let native = (self.x.ty, self.y.ty, self.p.ty, self.t.ty)
            == (IntType::U16, IntType::U16, IntType::U8, IntType::U32);
        if native {
            // DSEC's own types: every value is in range, and `t_offset + u32` cannot overflow
            // once checked for the largest u32.
            let file = &self.h5.file;
            let xs = self.x.read::<u16>(file, start, n);
            let xs = xs.map_err(|e| self.read_err(&self.x, e))?;
            let ys = self.y.read::<u16>(file, start, n);
            let ys = ys.map_err(|e| self.read_err(&self.y, e))?;
            let ps = self.p.read::<u8>(file, start, n);
            let ps = ps.map_err(|e| self.read_err(&self.p, e))?;
            let ts = self.t.read::<u32>(file, start, n);
            let ts = ts.map_err(|e| self.read_err(&self.t, e))?;
            if [xs.len(), ys.len(), ps.len()]
                .iter()
                .any(|&l| l != ts.len())
                || ts.len() != n
            {
                return Err(self.h5.format_error(
                    "dataset_length_mismatch",
                    self.t.ds.address(),
                    format!("events {start}..: the four datasets returned different lengths"),
                ));
            }
            if self.t_offset.checked_add(i64::from(u32::MAX)).is_some() {
                let off = self.t_offset;
                events.extend(
                    xs.iter()
                        .zip(&ys)
                        .zip(&ps)
                        .zip(&ts)
                        .map(|(((&x, &y), &p), &t)| Event {
                            t: off + i64::from(t),
                            x,
                            y,
                            p: u8::from(p > 0),
                        }),
                );
            } else {
                for (i, (((&x, &y), &p), &t)) in xs.iter().zip(&ys).zip(&ps).zip(&ts).enumerate() {
                    let t = self
                        .t_offset
                        .checked_add(i64::from(t))
                        .ok_or_else(|| self.time_error(start + i as u64, i64::from(t)))?;
                    events.push(Event {
                        t,
                        x,
                        y,
                        p: u8::from(p > 0),
                    });
                }
            }
        } else {
            let file = &self.h5.file;
            let xs = self.x.read_i64(file, start, n);
            let xs = xs.map_err(|e| self.read_err(&self.x, e))?;
            let ys = self.y.read_i64(file, start, n);
            let ys = ys.map_err(|e| self.read_err(&self.y, e))?;
            let ps = self.p.read_i64(file, start, n);
            let ps = ps.map_err(|e| self.read_err(&self.p, e))?;
            let ts = self.t.read_i64(file, start, n);
            let ts = ts.map_err(|e| self.read_err(&self.t, e))?;
            if [xs.len(), ys.len(), ps.len()]
                .iter()
                .any(|&l| l != ts.len())
                || ts.len() != n
            {
                return Err(self.h5.format_error(
                    "dataset_length_mismatch",
                    self.t.ds.address(),
                    format!("events {start}..: the four datasets returned different lengths"),
                ));
            }
            for (i, (((&x, &y), &p), &t)) in xs.iter().zip(&ys).zip(&ps).zip(&ts).enumerate() {
                let t_us = self
                    .t_offset
                    .checked_add(t)
                    .ok_or_else(|| self.time_error(start + i as u64, t))?;
                // Coordinates a u16 cannot hold are no pixel of any sensor: counted, not kept.
                match (u16::try_from(x), u16::try_from(y)) {
                    (Ok(x), Ok(y)) => events.push(Event {
                        t: t_us,
                        x,
                        y,
                        p: u8::from(p > 0),
                    }),
                    _ => dropped += 1,
                }
            }
        }
        Ok(EventBatch {
            message_index: self.batch_index,
            offset: self.t.ds.address(),
            log_time_ns: 0,
            header_stamp_ns: 0,
            width: 0,
            height: 0,
            events,
            triggers: Vec::new(),
            dropped,
            time_jumps: 0,
        })
    }

    /// `ms_to_idx[k]`, checked against the event count.
    fn ms_index(&self, ds: &Dataset, k: u64) -> Result<u64, EventsError> {
        let ty = int_type(ds.dtype()).unwrap_or(IntType::U64);
        let v = read_ints(ds, ty, k, 1)
            .map_err(|e| h5_error(&self.h5.path, "ms_to_idx", ds.address(), e))?;
        let idx = v.first().copied().unwrap_or(-1);
        u64::try_from(idx)
            .ok()
            .filter(|&i| i <= self.len)
            .ok_or_else(|| {
                self.h5.format_error(
                    "ms_to_idx_out_of_bounds",
                    ds.address(),
                    format!("ms_to_idx[{k}] = {idx}, outside the {} events", self.len),
                )
            })
    }
}

fn read_scalar_int(ds: &Dataset, ty: IntType) -> hdf5_reader::error::Result<i64> {
    let v: Vec<i64> = match ty {
        IntType::U8 => ds
            .read_array::<u8>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::U16 => ds
            .read_array::<u16>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::U32 => ds
            .read_array::<u32>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::U64 => ds
            .read_array::<u64>()?
            .iter()
            .map(|&v| i64::try_from(v).unwrap_or(i64::MAX))
            .collect(),
        IntType::I8 => ds
            .read_array::<i8>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::I16 => ds
            .read_array::<i16>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::I32 => ds
            .read_array::<i32>()?
            .iter()
            .map(|&v| i64::from(v))
            .collect(),
        IntType::I64 => ds.read_array::<i64>()?.iter().copied().collect(),
    };
    v.first()
        .copied()
        .ok_or_else(|| hdf5_reader::error::Error::InvalidData("empty scalar".into()))
}

impl EventStream for DsecStream {
    fn description(&self) -> &StreamDescription {
        &self.desc
    }

    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError> {
        if self.done || self.pos >= self.len {
            self.done = true;
            return Ok(None);
        }
        let n = (self.len - self.pos).min(MAX_BATCH_EVENTS as u64) as usize;
        match self.read_batch(n) {
            Ok(batch) => {
                self.pos += n as u64;
                self.batch_index += 1;
                Ok(Some(batch))
            }
            Err(e) => {
                self.done = true;
                Err(e)
            }
        }
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        std::mem::take(&mut self.warnings)
    }

    /// Jumps to the first event at or after `t_us`: `ms_to_idx[⌊(t_us − t_offset) / 1000⌋]` is
    /// the first event of that millisecond, and the events before `t_us` within it (at most
    /// one millisecond of them) are skipped by reading `events/t` alone.
    fn seek_to_time(&mut self, t_us: i64) -> Result<bool, EventsError> {
        let Some((ds, entries)) = self.ms_to_idx.clone() else {
            return Ok(false);
        };
        self.done = false;
        let rel = t_us.saturating_sub(self.t_offset);
        if rel <= 0 {
            self.pos = 0;
            return Ok(true);
        }
        if entries == 0 {
            return Ok(false);
        }
        let k = ((rel / 1000) as u64).min(entries - 1);
        let mut pos = self.ms_index(&ds, k)?;
        // The events before `rel` from there on; `t` is non-decreasing in DSEC files, so the
        // first one at or after `rel` ends the scan.
        while pos < self.len {
            let n = (self.len - pos).min(MAX_BATCH_EVENTS as u64) as usize;
            let ts = self.t.read_i64(&self.h5.file, pos, n);
            let ts = ts.map_err(|e| self.read_err(&self.t, e))?;
            match ts.iter().position(|&t| t >= rel) {
                Some(i) => {
                    pos += i as u64;
                    break;
                }
                None => pos += ts.len().max(1) as u64,
            }
        }
        self.pos = pos.min(self.len);
        Ok(true)
    }
}

/// The events of an MVSEC `*_data.hdf5`: `<camera>/events`, N × 4 float rows `[x, y, t, p]`,
/// read in blocks of at most [`MAX_BATCH_EVENTS`] rows.
///
/// A row whose x or y is not a whole number in 0..=65535 (NaN, negative, fractional) is no
/// pixel: it is counted in `dropped` and skipped, as out-of-sensor events are. A time that is
/// not finite, or outside signed 64-bit µs, cannot be ordered against anything and stops the
/// stream with a `non_finite_time` / `time_out_of_range` error naming the row.
pub struct MvsecStream {
    h5: H5,
    desc: StreamDescription,
    ds: Dataset,
    name: String,
    double: bool,
    little_endian: bool,
    /// Values a row (4 or more; the first four are read).
    columns: usize,
    /// Where the rows lie when the dataset is contiguous: they are then read straight into
    /// `buf`, without the HDF5 reader's per-read buffers.
    contiguous: Option<u64>,
    buf: Vec<u8>,
    /// The chunks when the dataset is chunked with a v1 B-tree index, and the decoded chunks
    /// of the current row block (its first row, one chunk per column block).
    index: Option<ChunkIndex>,
    current: Option<(u64, Vec<Vec<u8>>)>,
    len: u64,
    pos: u64,
    batch_index: u64,
    done: bool,
}

impl MvsecStream {
    /// Opens `<camera>/events` (`stream` as for [`probe`]).
    pub fn open(path: &Path, stream: Option<&str>) -> Result<Self, EventsError> {
        Self::from_h5(H5::open(path)?, &camera_of(stream))
    }

    fn from_h5(h5: H5, camera: &str) -> Result<Self, EventsError> {
        let name = format!("{camera}/events");
        let ds = h5.dataset(&name)?;
        let double = match ds.dtype() {
            Datatype::FloatingPoint { size: 8, .. } => true,
            Datatype::FloatingPoint { size: 4, .. } => false,
            other => {
                return Err(h5.format_error(
                    "unsupported_dtype",
                    ds.address(),
                    format!("{name}: element type {other:?}, expected float64 (or float32)"),
                ))
            }
        };
        let shape = ds.shape().to_vec();
        if shape.len() != 2 || shape[1] < 4 {
            return Err(h5.format_error(
                "unexpected_shape",
                ds.address(),
                format!("{name}: shape {shape:?}, expected N x 4 rows [x, y, t, p]"),
            ));
        }
        let len = shape[0];
        let elem = if double { 8 } else { 4 };
        h5.check_extent(&name, &ds, len, shape[1].saturating_mul(elem))?;
        let columns = usize::try_from(shape[1]).map_err(|_| {
            h5.format_error(
                "unexpected_shape",
                ds.address(),
                format!("{name}: {shape:?}"),
            )
        })?;
        let (layout, _) = storage_layout(&h5.file, &ds)
            .map_err(|e| h5_error(&h5.path, &name, ds.address(), e))?;
        let contiguous = match layout {
            Some(DataLayout::Contiguous { address, size })
                if size >= len.saturating_mul(shape[1]).saturating_mul(elem)
                    && address.saturating_add(size) <= h5.len =>
            {
                Some(address)
            }
            _ => None,
        };
        let index = match contiguous {
            Some(_) => None,
            None => ChunkIndex::locate(&h5.file, &ds, [len, shape[1]])
                .map_err(|e| h5_error(&h5.path, &name, ds.address(), e))?,
        };
        let little_endian = match ds.dtype() {
            Datatype::FloatingPoint { byte_order, .. } => {
                matches!(byte_order, hdf5_reader::ByteOrder::LittleEndian)
            }
            _ => true,
        };
        Ok(Self {
            h5,
            desc: StreamDescription {
                format: "hdf5_mvsec",
                encoding: None,
                width: None,
                height: None,
                stream: Some(name.clone()),
            },
            ds,
            name,
            double,
            little_endian,
            columns,
            contiguous,
            buf: Vec::new(),
            index,
            current: None,
            len,
            pos: 0,
            batch_index: 0,
            done: false,
        })
    }

    /// Rows (events) in the dataset.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Decodes rows `start..start + m` into `events`, counting the rows that are no pixel.
    fn decode_rows(
        &mut self,
        start: u64,
        m: usize,
        events: &mut Vec<Event>,
        dropped: &mut u64,
    ) -> Result<(), EventsError> {
        let bad = if let Some(address) = self.contiguous {
            let elem = if self.double { 8 } else { 4 };
            let row = self.columns * elem;
            let mut buf = std::mem::take(&mut self.buf);
            buf.resize(m * row, 0);
            let read = self
                .h5
                .read_exact_at(address + start * row as u64, &mut buf);
            let bad = read.map(|()| match (self.double, self.little_endian) {
                (true, true) => decode_rows::<true, true>(&buf, row, events, dropped),
                (true, false) => decode_rows::<true, false>(&buf, row, events, dropped),
                (false, true) => decode_rows::<false, true>(&buf, row, events, dropped),
                (false, false) => decode_rows::<false, false>(&buf, row, events, dropped),
            });
            self.buf = buf;
            bad.map_err(|e| h5_error(&self.h5.path, &self.name, self.ds.address(), e))?
        } else if self.index.is_some() {
            self.decode_chunked_rows(start, m, events, dropped)
                .map_err(|e| h5_error(&self.h5.path, &self.name, self.ds.address(), e))?
        } else {
            let sel = vec![range(start, m), range(0, 4)];
            let rows: Vec<f64> = if self.double {
                read_flat::<f64>(&self.ds, sel)
            } else {
                read_flat::<f32>(&self.ds, sel).map(|v| v.into_iter().map(f64::from).collect())
            }
            .map_err(|e| h5_error(&self.h5.path, &self.name, self.ds.address(), e))?;
            if rows.len() != m * 4 {
                return Err(self.h5.format_error(
                    "corrupt_hdf5",
                    self.ds.address(),
                    format!(
                        "{}: rows {start}..: read {} values, expected {}",
                        self.name,
                        rows.len(),
                        m * 4
                    ),
                ));
            }
            rows.chunks_exact(4).enumerate().find_map(|(i, r)| {
                push_row([r[0], r[1], r[2], r[3]], events, dropped)
                    .err()
                    .map(|t| (i, t))
            })
        };
        match bad {
            None => Ok(()),
            Some((i, t)) => Err(self.h5.format_error(
                if t.is_finite() {
                    "time_out_of_range"
                } else {
                    "non_finite_time"
                },
                self.ds.address(),
                format!("{}: row {} has time {t} s", self.name, start + i as u64),
            )),
        }
    }

    /// [`Self::decode_rows`] for a chunked dataset: the chunks of each row block are decoded
    /// once (one per column block of the first four columns) and kept until the rows move on.
    fn decode_chunked_rows(
        &mut self,
        start: u64,
        m: usize,
        events: &mut Vec<Event>,
        dropped: &mut u64,
    ) -> hdf5_reader::error::Result<Option<(usize, f64)>> {
        let Some(index) = &self.index else {
            return Ok(None);
        };
        let [rows, cols] = index.shape;
        let elem = if self.double { 8 } else { 4 };
        if index.elem_size != elem {
            return Err(hdf5_reader::error::Error::InvalidData(format!(
                "{}-byte elements in a float{} dataset",
                index.elem_size,
                elem * 8
            )));
        }
        let end = start + m as u64;
        let mut pos = start;
        while pos < end {
            let first = pos - pos % rows;
            let chunks = match &self.current {
                Some((f, chunks)) if *f == first => chunks,
                _ => {
                    let mut chunks = Vec::new();
                    let mut c = 0;
                    while c < 4 {
                        chunks.push(index.decode(&self.h5.file, [first, c])?);
                        c += cols;
                    }
                    &self.current.insert((first, chunks)).1
                }
            };
            let to = end.min(first + rows);
            let (from_row, to_row) = ((pos - first) as usize, (to - first) as usize);
            let layout = ChunkRows {
                chunks,
                cols: cols as usize,
                elem,
            };
            let bad = match (self.double, self.little_endian) {
                (true, true) => layout.decode::<true, true>(from_row, to_row, events, dropped),
                (true, false) => layout.decode::<true, false>(from_row, to_row, events, dropped),
                (false, true) => layout.decode::<false, true>(from_row, to_row, events, dropped),
                (false, false) => layout.decode::<false, false>(from_row, to_row, events, dropped),
            };
            if let Some((i, t)) = bad {
                return Ok(Some(((pos - start) as usize + i, t)));
            }
            pos = to;
        }
        Ok(None)
    }

    fn read_batch(&mut self, n: usize) -> Result<EventBatch, EventsError> {
        let mut events = Vec::with_capacity(n);
        let mut dropped = 0u64;
        // Rows are read a sub-block at a time, into a buffer kept across reads.
        const READ_ROWS: usize = 1 << 14;
        let mut start = self.pos;
        let end = self.pos + n as u64;
        while start < end {
            let m = (end - start).min(READ_ROWS as u64) as usize;
            self.decode_rows(start, m, &mut events, &mut dropped)?;
            start += m as u64;
        }
        Ok(EventBatch {
            message_index: self.batch_index,
            offset: self.ds.address(),
            log_time_ns: 0,
            header_stamp_ns: 0,
            width: 0,
            height: 0,
            events,
            triggers: Vec::new(),
            dropped,
            time_jumps: 0,
        })
    }
}

/// One value of a stored row: column `c`, float64 or float32, either byte order.
#[inline(always)]
fn row_value<const DOUBLE: bool, const LE: bool>(row: &[u8], c: usize) -> f64 {
    if DOUBLE {
        let b: [u8; 8] = row
            .get(c * 8..c * 8 + 8)
            .and_then(|b| b.try_into().ok())
            .unwrap_or([0; 8]);
        if LE {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        }
    } else {
        let b: [u8; 4] = row
            .get(c * 4..c * 4 + 4)
            .and_then(|b| b.try_into().ok())
            .unwrap_or([0; 4]);
        f64::from(if LE {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        })
    }
}

/// Decodes stored rows of `row` bytes; on a time that cannot be one, the row's index and time.
fn decode_rows<const DOUBLE: bool, const LE: bool>(
    buf: &[u8],
    row: usize,
    events: &mut Vec<Event>,
    dropped: &mut u64,
) -> Option<(usize, f64)> {
    for (i, r) in buf.chunks_exact(row).enumerate() {
        let v = |c| row_value::<DOUBLE, LE>(r, c);
        if let Err(t) = push_row([v(0), v(1), v(2), v(3)], events, dropped) {
            return Some((i, t));
        }
    }
    None
}

/// The decoded chunks of one row block of an MVSEC dataset, one per block of `cols` columns.
struct ChunkRows<'a> {
    chunks: &'a [Vec<u8>],
    cols: usize,
    elem: usize,
}

impl ChunkRows<'_> {
    /// Rows `from..to` of the block (chunk-local); on a bad time, the row (from `from`) and it.
    fn decode<const DOUBLE: bool, const LE: bool>(
        &self,
        from: usize,
        to: usize,
        events: &mut Vec<Event>,
        dropped: &mut u64,
    ) -> Option<(usize, f64)> {
        for r in from..to {
            let v = |c: usize| {
                let chunk = self
                    .chunks
                    .get(c / self.cols)
                    .map(Vec::as_slice)
                    .unwrap_or(&[]);
                let at = (r * self.cols + c % self.cols) * self.elem;
                row_value::<DOUBLE, LE>(chunk.get(at..).unwrap_or(&[]), 0)
            };
            if let Err(t) = push_row([v(0), v(1), v(2), v(3)], events, dropped) {
                return Some((r - from, t));
            }
        }
        None
    }
}

/// One MVSEC row `[x, y, t, p]` as an event, or counted in `dropped` when x or y is no pixel;
/// `Err(t)` when the time cannot be one.
#[inline(always)]
fn push_row([x, y, t, p]: [f64; 4], events: &mut Vec<Event>, dropped: &mut u64) -> Result<(), f64> {
    let t_us = seconds_to_us(t).ok_or(t)?;
    match (coordinate(x), coordinate(y)) {
        (Some(x), Some(y)) => events.push(Event {
            t: t_us,
            x,
            y,
            p: u8::from(p > 0.0),
        }),
        _ => *dropped += 1,
    }
    Ok(())
}

/// `v` as a pixel coordinate: a whole number a u16 holds (`None` for NaN, fractions,
/// negatives and the rest).
#[inline(always)]
fn coordinate(v: f64) -> Option<u16> {
    // The cast saturates (NaN to 0); the round trip then tells whether it was exact.
    let c = v as u16;
    (f64::from(c) == v).then_some(c)
}

/// Float seconds to µs, `round(t · 10⁶)` with ties to even as numpy rounds; `None` when not
/// finite or outside i64.
#[inline(always)]
fn seconds_to_us(t: f64) -> Option<i64> {
    // Below 2^51 adding and subtracting 1.5 · 2^52 rounds to an integer, ties to even, without
    // a call into libm (x86-64's baseline has no rounding instruction).
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let v = t * 1e6;
    if v.abs() < 2_251_799_813_685_248.0 {
        Some(((v + MAGIC) - MAGIC) as i64)
    } else if (-9.223_372_036_854_776e18..9.223_372_036_854_776e18).contains(&v) {
        Some(v.round_ties_even() as i64)
    } else {
        None
    }
}

impl EventStream for MvsecStream {
    fn description(&self) -> &StreamDescription {
        &self.desc
    }

    fn next_batch(&mut self) -> Result<Option<EventBatch>, EventsError> {
        if self.done || self.pos >= self.len {
            self.done = true;
            return Ok(None);
        }
        let n = (self.len - self.pos).min(MAX_BATCH_EVENTS as u64) as usize;
        match self.read_batch(n) {
            Ok(batch) => {
                self.pos += n as u64;
                self.batch_index += 1;
                Ok(Some(batch))
            }
            Err(e) => {
                self.done = true;
                Err(e)
            }
        }
    }

    fn take_warnings(&mut self) -> Vec<Warning> {
        Vec::new()
    }
}

/// MVSEC ground-truth depth: `<camera>/depth_image_raw` (N × H × W metres, NaN where none) and
/// its stamps `<camera>/depth_image_raw_ts` (N seconds). The stamps are read at open; each map
/// is read on demand from its own hyperslab.
pub struct MvsecDepth {
    h5: H5,
    camera: String,
    name: String,
    ds: Dataset,
    double: bool,
    stamps_ns: Vec<i64>,
    dims: (usize, usize),
}

impl MvsecDepth {
    /// Opens the depth of `camera` (`davis/left` when `None`; `stream` forms as for [`probe`]).
    pub fn open(path: &Path, camera: Option<&str>) -> Result<Self, EventsError> {
        Self::from_h5(H5::open(path)?, &camera_of(camera))
    }

    fn from_h5(h5: H5, camera: &str) -> Result<Self, EventsError> {
        let name = format!("{camera}/depth_image_raw");
        let ts_name = format!("{camera}/depth_image_raw_ts");
        let Some(ds) = h5.lookup(&name)? else {
            let names = h5.list_datasets();
            return Err(h5.format_error(
                "unknown_hdf5_layout",
                0,
                format!(
                    "no {name} (MVSEC ground-truth depth); datasets found: {}",
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    }
                ),
            ));
        };
        let double = match ds.dtype() {
            Datatype::FloatingPoint { size: 4, .. } => false,
            Datatype::FloatingPoint { size: 8, .. } => true,
            other => {
                return Err(h5.format_error(
                    "unsupported_dtype",
                    ds.address(),
                    format!("{name}: element type {other:?}, expected float32"),
                ))
            }
        };
        let shape = ds.shape().to_vec();
        if shape.len() != 3 {
            return Err(h5.format_error(
                "unexpected_shape",
                ds.address(),
                format!("{name}: shape {shape:?}, expected N x H x W"),
            ));
        }
        let (n, h, w) = (shape[0], shape[1], shape[2]);
        let elem = if double { 8 } else { 4 };
        h5.check_extent(&name, &ds, n.saturating_mul(h).saturating_mul(w), elem)?;
        let map_bytes = h.saturating_mul(w).saturating_mul(elem);
        let (Ok(hu), Ok(wu)) = (usize::try_from(h), usize::try_from(w)) else {
            return Err(h5.format_error(
                "resource_limit",
                ds.address(),
                format!("{name}: map of {h} x {w}"),
            ));
        };
        if map_bytes > MAX_READ_BYTES as u64 {
            return Err(h5.format_error(
                "resource_limit",
                ds.address(),
                format!("{name}: one {h} x {w} map is {map_bytes} bytes, over {MAX_READ_BYTES}"),
            ));
        }

        let ts = h5.dataset(&ts_name)?;
        let ts_shape = ts.shape().to_vec();
        if ts_shape != [n] {
            return Err(h5.format_error(
                "dataset_length_mismatch",
                ts.address(),
                format!(
                    "{ts_name}: shape {ts_shape:?}, expected [{n}] (one stamp per map of {name})"
                ),
            ));
        }
        h5.check_extent(&ts_name, &ts, n, 8)?;
        let seconds: Vec<f64> = match ts.dtype() {
            Datatype::FloatingPoint { size: 8, .. } => {
                read_flat::<f64>(&ts, vec![range(0, n as usize)])
            }
            Datatype::FloatingPoint { size: 4, .. } => {
                read_flat::<f32>(&ts, vec![range(0, n as usize)])
                    .map(|v| v.into_iter().map(f64::from).collect())
            }
            other => {
                return Err(h5.format_error(
                    "unsupported_dtype",
                    ts.address(),
                    format!("{ts_name}: element type {other:?}, expected float64 seconds"),
                ))
            }
        }
        .map_err(|e| h5_error(&h5.path, &ts_name, ts.address(), e))?;
        let mut stamps_ns = Vec::with_capacity(seconds.len());
        for (i, &s) in seconds.iter().enumerate() {
            // The events' convention, round(t · 10⁶) µs: a float64 of Unix seconds resolves only
            // ~240 ns, so nanoseconds would put a 20 Hz stamp at …049999952 ns, not the µs the
            // events and the bag's stamps share.
            let ns = seconds_to_us(s)
                .and_then(|us| us.checked_mul(1000))
                .ok_or_else(|| {
                    h5.format_error(
                        if s.is_finite() {
                            "time_out_of_range"
                        } else {
                            "non_finite_time"
                        },
                        ts.address(),
                        format!("{ts_name}[{i}] = {s} s"),
                    )
                })?;
            stamps_ns.push(ns);
        }
        Ok(Self {
            h5,
            camera: camera.to_string(),
            name,
            ds,
            double,
            stamps_ns,
            dims: (hu, wu),
        })
    }

    /// Number of depth maps.
    pub fn len(&self) -> usize {
        self.stamps_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps_ns.is_empty()
    }

    /// (height, width) of every map.
    pub fn dims(&self) -> (usize, usize) {
        self.dims
    }

    /// The camera read, e.g. `davis/left`.
    pub fn camera(&self) -> &str {
        &self.camera
    }

    pub fn path(&self) -> &Path {
        &self.h5.path
    }

    /// Each map's stamp, ns since the epoch: the float64 seconds to the nearest nanosecond,
    /// computed from the whole seconds and the fraction apart so that `t · 10⁹` does not lose
    /// the 8 low bits a float64 product of that size would. (A float64 in the 1.6e9 s range
    /// resolves about 240 ns: that is the precision of the file.)
    pub fn stamps_ns(&self) -> Vec<i64> {
        self.stamps_ns.clone()
    }

    /// Map `i` in metres, NaN where there is no depth; only its hyperslab is decoded.
    pub fn read(&self, i: usize) -> Result<Array2<f32>, EventsError> {
        if i >= self.len() {
            return Err(self.h5.format_error(
                "depth_index_out_of_range",
                self.ds.address(),
                format!(
                    "{}: map {i} asked for, the file holds {}",
                    self.name,
                    self.len()
                ),
            ));
        }
        let (h, w) = self.dims;
        let sel = vec![SliceInfoElem::Index(i as u64), range(0, h), range(0, w)];
        let data: Vec<f32> = if self.double {
            // Depth in metres fits f32 to well under a millimetre.
            read_flat::<f64>(&self.ds, sel).map(|v| v.into_iter().map(|d| d as f32).collect())
        } else {
            read_flat::<f32>(&self.ds, sel)
        }
        .map_err(|e| h5_error(&self.h5.path, &self.name, self.ds.address(), e))?;
        Array2::from_shape_vec((h, w), data).map_err(|e| {
            self.h5.format_error(
                "corrupt_hdf5",
                self.ds.address(),
                format!("{}: map {i}: {e}", self.name),
            )
        })
    }
}

#[cfg(test)]
mod tests;
