//! `ereformer._ereformer`: the native half of the `ereformer` Python package.
//!
//! This layer only converts between numpy and the core's types, releases the GIL while the
//! core computes, and maps the core's errors onto the exception classes of
//! `ereformer._errors`. Everything meant for users (argument sugar, dataclasses, dtype
//! handling) lives in the Python package (`python/ereformer`).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};

use burn::tensor::{Device, Tensor, TensorData};
use ndarray::{Array1, Array3, Axis};
use numpy::{
    IntoPyArray, PyArray1, PyArray3, PyArray4, PyReadonlyArray1, PyReadonlyArray3, PyReadonlyArray4,
};
use pyo3::exceptions::{PyFileNotFoundError, PyIsADirectoryError, PyOSError, PyPermissionError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyType};

use ereformer_core::binning::{Bin, Binner, BinningConfig, BinningError, BinningMode};
use ereformer_core::depth::{self, DepthNormalization};
use ereformer_core::engine::{Engine, EngineError, LoadOptions};
use ereformer_core::eval::{EmptyMask, EvalConfig, EvalError, Evaluator, Units};
use ereformer_core::events::{
    file_info as core_file_info, Event, EventsError, InfoOptions, ReaderOptions, Recording,
};
use ereformer_core::model::RecurrentState;
use ereformer_core::output::{DepthUnits, OutputConfig, OutputError, OutputFormat};
use ereformer_core::pipeline::{self, InferConfig, Offset, PipelineError, Progress};
use ereformer_core::tensors::{Crop, Representation, TensorBuilder, TensorOptions, TensorsError};
use ereformer_core::weights::WeightsError;

// ---------------------------------------------------------------------------------------------
// Errors

/// An exception class of `ereformer._errors` (defined in Python so that classes can also derive
/// from the builtin ones, e.g. `EngineError(EreformerError, ValueError)`).
fn error_class<'py>(py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyType>> {
    static MODULE: PyOnceLock<Py<PyModule>> = PyOnceLock::new();
    let module =
        MODULE.get_or_try_init(py, || py.import("ereformer._errors").map(|m| m.unbind()))?;
    Ok(module.bind(py).getattr(name)?.cast_into::<PyType>()?)
}

/// The core's errors, carried out of `detach` (where no Python object may be touched) and
/// turned into exceptions once the GIL is held again.
enum CoreError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    Class {
        class: &'static str,
        message: String,
        kind: Option<&'static str>,
        offset: Option<u64>,
    },
    Panic(String),
    /// A job that failed midway: its summary, as JSON, rides on the exception.
    Incomplete {
        message: String,
        summary_json: String,
    },
}

impl CoreError {
    fn class(class: &'static str, e: impl std::fmt::Display) -> Self {
        CoreError::Class {
            class,
            message: e.to_string(),
            kind: None,
            offset: None,
        }
    }

    fn into_py(self, py: Python<'_>) -> PyErr {
        match self {
            CoreError::Io { path, source } => io_error(&path, &source),
            CoreError::Class {
                class,
                message,
                kind,
                offset,
            } => {
                let cls = match error_class(py, class) {
                    Ok(c) => c,
                    Err(e) => return e,
                };
                let err = PyErr::from_type(cls, message);
                let value = err.value(py);
                if let Some(k) = kind {
                    let _ = value.setattr("kind", k);
                }
                if let Some(o) = offset {
                    let _ = value.setattr("offset", o);
                }
                err
            }
            CoreError::Incomplete {
                message,
                summary_json,
            } => match error_class(py, "IncompleteError") {
                Ok(cls) => {
                    let err = PyErr::from_type(cls, message);
                    let _ = err.value(py).setattr("summary_json", summary_json);
                    err
                }
                Err(e) => e,
            },
            CoreError::Panic(message) => match error_class(py, "InternalError") {
                Ok(c) => PyErr::from_type(c, format!("internal error in ereformer: {message}")),
                Err(e) => e,
            },
        }
    }
}

fn io_error(path: &std::path::Path, source: &std::io::Error) -> PyErr {
    let args = (
        source.raw_os_error().unwrap_or(0),
        source.to_string(),
        path.display().to_string(),
    );
    match source.kind() {
        std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(args),
        std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(args),
        std::io::ErrorKind::IsADirectory => PyIsADirectoryError::new_err(args),
        _ => PyOSError::new_err(args),
    }
}

impl From<WeightsError> for CoreError {
    fn from(e: WeightsError) -> Self {
        match e {
            WeightsError::Io { path, source } => CoreError::Io { path, source },
            e => CoreError::class("WeightsError", e),
        }
    }
}

impl From<EventsError> for CoreError {
    fn from(e: EventsError) -> Self {
        match e {
            EventsError::Io { file, source } => CoreError::Io { path: file, source },
            e => CoreError::Class {
                class: "EventsError",
                message: e.to_string(),
                kind: Some(e.kind()),
                offset: e.offset(),
            },
        }
    }
}

impl From<EngineError> for CoreError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Weights(w) => w.into(),
            e => CoreError::class("EngineError", e),
        }
    }
}

impl From<BinningError> for CoreError {
    fn from(e: BinningError) -> Self {
        match e {
            BinningError::Events(e) => e.into(),
            e => CoreError::class("BinningError", e),
        }
    }
}

impl From<TensorsError> for CoreError {
    fn from(e: TensorsError) -> Self {
        CoreError::class("TensorsError", e)
    }
}

impl From<OutputError> for CoreError {
    fn from(e: OutputError) -> Self {
        match e {
            OutputError::Io { path, source } => CoreError::Io { path, source },
            e => CoreError::class("OutputError", e),
        }
    }
}

impl From<EvalError> for CoreError {
    fn from(e: EvalError) -> Self {
        match e {
            EvalError::Io { path, source } => CoreError::Io { path, source },
            e => CoreError::class("EvalError", e),
        }
    }
}

impl From<PipelineError> for CoreError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Events(e) => e.into(),
            PipelineError::Binning(e) => e.into(),
            PipelineError::Tensors(e) => e.into(),
            PipelineError::Engine(e) => e.into(),
            PipelineError::Output(e) => e.into(),
            e @ PipelineError::NoSensorSize { .. } => CoreError::class("EventsError", e),
            e @ PipelineError::Channels { .. } => CoreError::class("EngineError", e),
            PipelineError::Eval(e) => e.into(),
            e @ (PipelineError::Shapes { .. } | PipelineError::GroundTruthSize { .. }) => {
                CoreError::class("TensorsError", e)
            }
            e @ PipelineError::Batch(_) => CoreError::class("EngineError", e),
            PipelineError::Incomplete(summary) => CoreError::Incomplete {
                message: PipelineError::Incomplete(summary.clone()).to_string(),
                summary_json: serde_json::to_string(&summary).unwrap_or_default(),
            },
        }
    }
}

type CoreResult<T> = Result<T, CoreError>;

/// Runs `f` without the GIL, turning a panic into `InternalError` (nothing unwinds into Python).
fn compute<T: Send>(py: Python<'_>, f: impl FnOnce() -> CoreResult<T> + Send) -> PyResult<T> {
    let out = py.detach(move || {
        catch_unwind(AssertUnwindSafe(f))
            .unwrap_or_else(|p| Err(CoreError::Panic(panic_message(p))))
    });
    out.map_err(|e| e.into_py(py))
}

fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}

fn value_error(class: &'static str, message: impl Into<String>) -> CoreError {
    CoreError::Class {
        class,
        message: message.into(),
        kind: None,
        offset: None,
    }
}

/// A panic inside a call (reported then as `InternalError`) leaves the object's state unknown:
/// the mutex it poisoned makes every later call refuse, rather than go on from that state.
fn poisoned(what: &str) -> CoreError {
    value_error(
        "InternalError",
        format!(
            "an earlier call on this {what} failed inside ereformer (an InternalError); its \
             state is unknown, so it takes no more calls: make a new one"
        ),
    )
}

fn lock<'a, T>(m: &'a Mutex<T>, what: &str) -> CoreResult<MutexGuard<'a, T>> {
    m.lock().map_err(|_| poisoned(what))
}

fn parse_json(
    py: Python<'_>,
    text: Option<&str>,
    what: &str,
) -> PyResult<Option<serde_json::Value>> {
    text.map(|t| {
        serde_json::from_str(t)
            .map_err(|e| value_error("EreformerError", format!("{what}: {e}")).into_py(py))
    })
    .transpose()
}

fn device_for(py: Python<'_>, name: &str) -> PyResult<Device> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" | "gpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" | "gpu" => Err(value_error(
            "EreformerError",
            "this ereformer was built without wgpu support (rebuild the wheel with the `wgpu` feature)",
        )
        .into_py(py)),
        other => Err(pyo3::exceptions::PyValueError::new_err(format!(
            "unknown device {other:?}; expected \"cpu\" or \"wgpu\""
        ))),
    }
}

// ---------------------------------------------------------------------------------------------
// Events from numpy

fn events_from_arrays(
    t: &PyReadonlyArray1<'_, i64>,
    x: &PyReadonlyArray1<'_, u16>,
    y: &PyReadonlyArray1<'_, u16>,
    p: &PyReadonlyArray1<'_, u8>,
) -> CoreResult<Vec<Event>> {
    let (t, x, y, p) = (t.as_array(), x.as_array(), y.as_array(), p.as_array());
    let n = t.len();
    if x.len() != n || y.len() != n || p.len() != n {
        return Err(value_error(
            "EventsError",
            format!(
                "event arrays differ in length: t {n}, x {}, y {}, p {}",
                x.len(),
                y.len(),
                p.len()
            ),
        ));
    }
    Ok((0..n)
        .map(|i| Event {
            t: t[i],
            x: x[i],
            y: y[i],
            p: (p[i] != 0) as u8,
        })
        .collect())
}

fn parse_representation(s: &str) -> CoreResult<Representation> {
    Ok(s.parse::<Representation>()?)
}

#[allow(clippy::too_many_arguments)]
fn tensor_options(
    crop: Option<(usize, usize, usize, usize)>,
    resize: Option<(usize, usize)>,
    swap_colors: bool,
    normalize_voxel: bool,
    histogram_clip: Option<u32>,
    histogram_normalize: bool,
    tau_us: f64,
) -> TensorOptions {
    TensorOptions {
        crop: crop.map(|(row0, col0, height, width)| Crop {
            row0,
            col0,
            height,
            width,
        }),
        resize,
        swap_colors,
        normalize_voxel,
        histogram_clip,
        histogram_normalize,
        time_surface_tau_us: tau_us,
    }
}

// ---------------------------------------------------------------------------------------------
// Engine and State

/// A loaded network with its recurrent state (wraps the core `Engine`).
#[pyclass(frozen, module = "ereformer._ereformer")]
struct NativeEngine {
    // Boxed: burn's types are over-aligned (64 bytes), more than Python's allocator gives a
    // pyclass, so they must not live inline in the Python object.
    engine: Box<Mutex<Engine>>,
    device: Box<Device>,
    /// Set while `infer` runs the engine: its progress callback must not step it (the engine's
    /// lock is held; waiting for it would never end).
    in_job: AtomicBool,
    /// The configuration (fixed once loaded), read without the engine's lock.
    config: Box<ereformer_core::model::EreformerConfig>,
}

impl NativeEngine {
    fn engine(&self) -> CoreResult<MutexGuard<'_, Engine>> {
        if self.in_job.load(Ordering::Acquire) {
            return Err(value_error(
                "EngineError",
                "this model is running an infer() job; use another Model meanwhile",
            ));
        }
        lock(&self.engine, "Model")
    }
}

/// Marks a Model busy with an `infer` job for as long as it lives, even if the job panics.
struct InJob<'a>(&'a AtomicBool);

impl<'a> InJob<'a> {
    fn start(flag: &'a AtomicBool) -> Self {
        flag.store(true, Ordering::Release);
        Self(flag)
    }
}

impl Drop for InJob<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

/// A snapshot of the recurrent state: four `[B, N_i, C_i]` tensors and the `(batch, height,
/// width)` they belong to, or nothing (a fresh stream).
#[pyclass(frozen, module = "ereformer._ereformer")]
struct NativeState {
    state: Box<RecurrentState>,
    size: Option<(usize, usize, usize)>,
}

#[pymethods]
impl NativeEngine {
    #[staticmethod]
    #[pyo3(signature = (path, device="cpu", config_json=None, overrides_json=None))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        device: &str,
        config_json: Option<&str>,
        overrides_json: Option<&str>,
    ) -> PyResult<Self> {
        let dev = device_for(py, device)?;
        let options = LoadOptions {
            config_file: parse_json(py, config_json, "config")?,
            overrides: parse_json(py, overrides_json, "overrides")?,
        };
        let d = dev.clone();
        let engine = compute(py, move || Ok(Engine::load(&path, &options, &d)?))?;
        let config = engine.config().clone();
        Ok(Self {
            engine: Box::new(Mutex::new(engine)),
            device: Box::new(dev),
            in_job: AtomicBool::new(false),
            config: Box::new(config),
        })
    }

    /// The configuration as JSON (the reference's layout).
    fn config_json(&self) -> String {
        self.config.to_reference_json().to_string()
    }

    #[getter]
    fn in_chans(&self) -> usize {
        self.config.in_chans
    }

    #[getter]
    fn steps_since_reset(&self, py: Python<'_>) -> PyResult<u64> {
        self.engine()
            .map(|e| e.steps_since_reset())
            .map_err(|e| e.into_py(py))
    }

    /// `[B, C, H, W]` float32 → normalised log depth `[B, 1, H, W]`; the input is read in
    /// place (no copy on the Python side) with the GIL released.
    fn step<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray4<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray4<f32>>> {
        let view = x.as_array();
        let out = compute(py, || Ok(self.engine()?.step_array(view)?))?;
        Ok(out.into_pyarray(py))
    }

    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        compute(py, || {
            self.engine()?.reset();
            Ok(())
        })
    }

    fn get_state(&self, py: Python<'_>) -> PyResult<NativeState> {
        let engine = self.engine().map_err(|e| e.into_py(py))?;
        let state = engine.state().clone();
        let size = state.states.as_ref().and(engine.state_size());
        Ok(NativeState {
            state: Box::new(state),
            size,
        })
    }

    fn set_state(&self, py: Python<'_>, state: &NativeState) -> PyResult<()> {
        let s = (*state.state).clone();
        let size = state.size;
        compute(py, move || {
            let mut engine = self.engine()?;
            match size {
                Some(size) => engine.set_state(s, size)?,
                None => engine.reset(),
            }
            Ok(())
        })
    }

    /// A state made from four float32 arrays `[B, N_i, C_i]` at `(batch, height, width)`.
    fn state_from_arrays(
        &self,
        py: Python<'_>,
        arrays: Vec<PyReadonlyArray3<'_, f32>>,
        size: (usize, usize, usize),
    ) -> PyResult<NativeState> {
        if arrays.len() != 4 {
            return Err(value_error(
                "EngineError",
                format!("a state has 4 arrays, got {}", arrays.len()),
            )
            .into_py(py));
        }
        let tensors: Vec<Tensor<3>> = arrays
            .iter()
            .map(|a| {
                let v = a.as_array();
                let (b, n, c) = v.dim();
                let values: Vec<f32> = v.iter().copied().collect();
                Tensor::<3>::from_data(TensorData::new(values, [b, n, c]), &*self.device)
            })
            .collect();
        let states: [Tensor<3>; 4] = match tensors.try_into() {
            Ok(s) => s,
            Err(_) => unreachable!("four arrays checked above"),
        };
        let state = RecurrentState {
            states: Some(states),
        };
        // Check it against the network now rather than at the next step.
        let probe = NativeState {
            state: Box::new(state),
            size: Some(size),
        };
        let current = self.get_state(py)?;
        self.set_state(py, &probe)?;
        self.set_state(py, &current)?;
        Ok(probe)
    }
}

#[pymethods]
impl NativeState {
    /// `(batch, height, width)`, or `None` for an empty state.
    #[getter]
    fn size(&self) -> Option<(usize, usize, usize)> {
        self.size
    }

    /// The four state tensors as float32 arrays `[B, N_i, C_i]` (copies), or `None`.
    fn arrays<'py>(&self, py: Python<'py>) -> PyResult<Option<Vec<Bound<'py, PyArray3<f32>>>>> {
        let Some(states) = &self.state.states else {
            return Ok(None);
        };
        let mut out = Vec::with_capacity(4);
        for s in states {
            let [b, n, c] = s.dims();
            let values = ereformer_core::model::snapshot(s)
                .try_to_vec::<f32>()
                .map_err(|e| {
                    value_error("InternalError", format!("cannot read the state: {e:?}"))
                        .into_py(py)
                })?;
            let a = Array3::from_shape_vec((b, n, c), values)
                .map_err(|e| value_error("InternalError", e.to_string()).into_py(py))?;
            out.push(a.into_pyarray(py));
        }
        Ok(Some(out))
    }
}

// ---------------------------------------------------------------------------------------------
// Reading events

/// Iterates over a recording's events (any supported format) in chunks of about
/// `chunk_events` events, each returned as `(t, x, y, p)` arrays.
#[pyclass(module = "ereformer._ereformer")]
struct NativeEventReader {
    /// Python objects must be shareable between threads; some readers are only `Send` (a
    /// rosbag2 sqlite connection), so the reader sits behind a mutex. Methods that take
    /// `&mut self` reach it without locking.
    reader: Option<Box<Mutex<Recording>>>,
    chunk_events: usize,
    pending: Vec<Event>,
    done: bool,
}

#[pymethods]
impl NativeEventReader {
    #[new]
    #[pyo3(signature = (path, topic=None, chunk_events=1_000_000, lenient=false, sensor_size=None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        topic: Option<String>,
        chunk_events: usize,
        lenient: bool,
        sensor_size: Option<(u32, u32)>,
    ) -> PyResult<Self> {
        let reader = compute(py, move || {
            Ok(Recording::open(
                &path,
                ReaderOptions {
                    topic,
                    lenient,
                    sensor_size,
                },
            )?)
        })?;
        Ok(Self {
            reader: Some(Box::new(Mutex::new(reader))),
            chunk_events: chunk_events.max(1),
            pending: Vec::new(),
            done: false,
        })
    }

    /// The topic read; `None` for single-stream files (RAW, DAT, AEDAT4, HDF5).
    #[getter]
    fn topic(&self) -> Option<String> {
        self.reader
            .as_deref()
            .and_then(|r| lock(r, "EventReader").ok()?.topic_name().map(str::to_owned))
    }

    /// The detected format's name (`mcap`, `rosbag2`, `ros1_bag`, `prophesee_raw`, ...).
    #[getter]
    fn format(&self) -> Option<&'static str> {
        self.reader
            .as_deref()
            .and_then(|r| Some(lock(r, "EventReader").ok()?.format().name()))
    }

    /// `(width, height)` declared by the messages or the file, else the one given, else
    /// derived from the events.
    fn sensor_size(&mut self, py: Python<'_>) -> PyResult<Option<(u32, u32)>> {
        let Some(r) = self.reader.as_deref() else {
            return Ok(None);
        };
        compute(py, move || Ok(lock(r, "EventReader")?.sensor_size()?))
    }

    fn warnings(&mut self, py: Python<'_>) -> PyResult<Vec<String>> {
        let Some(r) = self.reader.as_deref() else {
            return Ok(Vec::new());
        };
        let mut r = lock(r, "EventReader").map_err(|e| e.into_py(py))?;
        Ok(r.warnings().iter().map(|w| w.to_string()).collect())
    }

    /// Messages read and events dropped outside the declared sensor.
    fn stats(&self, py: Python<'_>) -> PyResult<(u64, u64)> {
        let Some(r) = self.reader.as_deref() else {
            return Ok((0, 0));
        };
        let s = lock(r, "EventReader").map_err(|e| e.into_py(py))?.stats();
        Ok((s.messages, s.dropped))
    }

    /// The next chunk, or `None` at the end.
    #[allow(clippy::type_complexity)]
    fn next_chunk<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<
        Option<(
            Bound<'py, PyArray1<i64>>,
            Bound<'py, PyArray1<u16>>,
            Bound<'py, PyArray1<u16>>,
            Bound<'py, PyArray1<u8>>,
        )>,
    > {
        if self.done {
            return Ok(None);
        }
        let Some(reader) = self.reader.as_deref() else {
            return Ok(None);
        };
        let chunk = self.chunk_events;
        let pending = &mut self.pending;
        let done = &mut self.done;
        let events = compute(py, move || {
            // Held through the decoding: a panic there poisons it, and the reader refuses
            // every later call instead of going on from a state it left halfway.
            let mut reader = lock(reader, "EventReader")?;
            while pending.len() < chunk {
                match reader.next() {
                    Some(Ok(b)) => pending.extend_from_slice(&b.events),
                    Some(Err(e)) => {
                        *done = true;
                        return Err(e.into());
                    }
                    None => {
                        *done = true;
                        break;
                    }
                }
            }
            let n = pending.len().min(chunk);
            let rest = pending.split_off(n);
            Ok(std::mem::replace(pending, rest))
        })?;
        if events.is_empty() {
            return Ok(None);
        }
        let t: Array1<i64> = events.iter().map(|e| e.t).collect();
        let x: Array1<u16> = events.iter().map(|e| e.x).collect();
        let y: Array1<u16> = events.iter().map(|e| e.y).collect();
        let p: Array1<u8> = events.iter().map(|e| e.p).collect();
        Ok(Some((
            t.into_pyarray(py),
            x.into_pyarray(py),
            y.into_pyarray(py),
            p.into_pyarray(py),
        )))
    }

    fn close(&mut self) {
        self.reader = None;
        self.pending.clear();
        self.done = true;
    }
}

/// `ereformer info --json` as a string, and the kind of the error that stopped the reading
/// (the JSON then holds what was read before it). An I/O error raises.
#[pyfunction]
#[pyo3(signature = (path, topic=None, lenient=false))]
fn file_info(
    py: Python<'_>,
    path: PathBuf,
    topic: Option<String>,
    lenient: bool,
) -> PyResult<(String, Option<String>)> {
    compute(py, move || {
        let outcome = core_file_info(&path, &InfoOptions { topic, lenient });
        if let Some(EventsError::Io { file, source }) = outcome.error {
            return Err(CoreError::Io { path: file, source });
        }
        let json = serde_json::to_string(&outcome.info)
            .map_err(|e| value_error("InternalError", e.to_string()))?;
        Ok((json, outcome.error.map(|e| e.kind().to_string())))
    })
}

// ---------------------------------------------------------------------------------------------
// Tensors and metrics

/// One tensor of `representation` from events (all in one bin), `[C, H, W]` float32.
#[pyfunction]
#[pyo3(signature = (representation, t, x, y, p, sensor_size, t_ref_us=None, crop=None, resize=None,
    swap_colors=false, normalize_voxel=true, histogram_clip=None, histogram_normalize=false,
    tau_us=50_000.0))]
#[allow(clippy::too_many_arguments)]
fn build_tensor<'py>(
    py: Python<'py>,
    representation: &str,
    t: PyReadonlyArray1<'py, i64>,
    x: PyReadonlyArray1<'py, u16>,
    y: PyReadonlyArray1<'py, u16>,
    p: PyReadonlyArray1<'py, u8>,
    sensor_size: (u32, u32),
    t_ref_us: Option<i64>,
    crop: Option<(usize, usize, usize, usize)>,
    resize: Option<(usize, usize)>,
    swap_colors: bool,
    normalize_voxel: bool,
    histogram_clip: Option<u32>,
    histogram_normalize: bool,
    tau_us: f64,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let repr = parse_representation(representation).map_err(|e| e.into_py(py))?;
    let events = events_from_arrays(&t, &x, &y, &p).map_err(|e| e.into_py(py))?;
    let opts = tensor_options(
        crop,
        resize,
        swap_colors,
        normalize_voxel,
        histogram_clip,
        histogram_normalize,
        tau_us,
    );
    let out = compute(py, move || {
        let mut builder = TensorBuilder::new(repr, sensor_size, opts)?;
        let t_ref = t_ref_us.unwrap_or_else(|| events.last().map(|e| e.t).unwrap_or(0));
        let bin = Bin {
            t_ref_us: t_ref,
            end_us: t_ref,
            events,
            reset: true,
            ..Bin::default()
        };
        Ok(builder.build(&bin))
    })?;
    Ok(out.into_pyarray(py))
}

/// The reference metrics of `[N, H, W]` predictions against targets, as `eval --json`.
#[pyfunction]
#[pyo3(signature = (pred, target, clip_distance=depth::CLIP_DISTANCE_M, reg_factor=depth::REG_FACTOR, units="normalized", crop_ymax=None, skip_empty=false, constant_baseline=None))]
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    pred: PyReadonlyArray3<'_, f32>,
    target: PyReadonlyArray3<'_, f32>,
    clip_distance: f32,
    reg_factor: f32,
    units: &str,
    crop_ymax: Option<usize>,
    skip_empty: bool,
    constant_baseline: Option<f32>,
) -> PyResult<String> {
    let units = match units {
        "normalized" | "normalised" => Units::Normalized,
        "metres" | "meters" | "m" => Units::Metres,
        other => {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "units must be \"normalized\" or \"metres\", got {other:?}"
            )))
        }
    };
    let config = EvalConfig {
        clip_distance,
        reg_factor,
        units,
        crop_ymax,
        empty_mask: if skip_empty {
            EmptyMask::Skip
        } else {
            EmptyMask::Nan
        },
        constant_baseline,
        target_crop: None,
    };
    let (pred, target) = (pred.as_array(), target.as_array());
    compute(py, move || {
        if pred.dim().0 != target.dim().0 {
            return Err(value_error(
                "EvalError",
                format!(
                    "{} predictions but {} targets",
                    pred.dim().0,
                    target.dim().0
                ),
            ));
        }
        let mut ev = Evaluator::new(config);
        for (p, t) in pred.outer_iter().zip(target.outer_iter()) {
            ev.add_frame(p, t)?;
        }
        serde_json::to_string(&ev.finish()).map_err(|e| value_error("InternalError", e.to_string()))
    })
}

/// `D = D_max · exp(−α (1 − y))`, elementwise (the core's `DepthNormalization::to_metres`).
#[pyfunction]
#[pyo3(signature = (depth, clip_distance=depth::CLIP_DISTANCE_M, reg_factor=depth::REG_FACTOR))]
fn to_metres<'py>(
    py: Python<'py>,
    depth: PyReadonlyArray4<'py, f32>,
    clip_distance: f32,
    reg_factor: f32,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let norm = DepthNormalization {
        clip_distance,
        reg_factor,
        ..DepthNormalization::default()
    };
    let view = depth.as_array();
    let out = compute(py, move || Ok(view.mapv(|y| norm.to_metres(y))))?;
    Ok(out.into_pyarray(py))
}

// ---------------------------------------------------------------------------------------------
// Streaming

struct StreamState {
    binner: Binner<std::iter::Empty<Result<ereformer_core::events::EventBatch, EventsError>>>,
    builder: TensorBuilder,
    finished: bool,
}

/// Events in, depth frames out: the core `Binner` (push mode), `TensorBuilder` and engine, the
/// same path as `pipeline::run`.
#[pyclass(frozen, module = "ereformer._ereformer")]
struct NativeStream {
    engine: Py<NativeEngine>,
    state: Box<Mutex<StreamState>>,
}

/// One finished bin: `(index, start_us, end_us, t_ref_us, reset, events, depth [1, 1, H, W])`.
type FrameTuple<'py> = (u64, i64, i64, i64, bool, usize, Bound<'py, PyArray4<f32>>);

#[pymethods]
impl NativeStream {
    #[new]
    #[pyo3(signature = (engine, sensor_size, bin_us=50_000, bin_events=None, stamps_us=None,
        representation="frame", crop=None, resize=None, swap_colors=false, normalize_voxel=true,
        histogram_clip=None, histogram_normalize=false, tau_us=50_000.0, start_us=None, end_us=None,
        reset_gap_us=1_000_000, backward_reset_us=1_000_000))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        engine: Py<NativeEngine>,
        sensor_size: (u32, u32),
        bin_us: i64,
        bin_events: Option<usize>,
        stamps_us: Option<Vec<i64>>,
        representation: &str,
        crop: Option<(usize, usize, usize, usize)>,
        resize: Option<(usize, usize)>,
        swap_colors: bool,
        normalize_voxel: bool,
        histogram_clip: Option<u32>,
        histogram_normalize: bool,
        tau_us: f64,
        start_us: Option<i64>,
        end_us: Option<i64>,
        reset_gap_us: i64,
        backward_reset_us: i64,
    ) -> PyResult<Self> {
        let build = || -> CoreResult<StreamState> {
            let repr = parse_representation(representation)?;
            let in_chans = engine.get().config.in_chans;
            if repr.channels() != in_chans {
                return Err(value_error(
                    "EngineError",
                    format!(
                        "representation `{repr}` has {} channels but the network takes {in_chans} (its in_chans)",
                        repr.channels()
                    ),
                ));
            }
            let mode = match (stamps_us, bin_events) {
                (Some(s), _) => BinningMode::Stamps(s),
                (None, Some(n)) => BinningMode::Count { n },
                (None, None) => BinningMode::Duration { us: bin_us },
            };
            let mut cfg = BinningConfig::new(mode, sensor_size);
            cfg.start_us = start_us;
            cfg.end_us = end_us;
            cfg.reset_gap_us = reset_gap_us;
            cfg.backward_reset_us = backward_reset_us;
            let binner = Binner::push_mode(cfg)?;
            let opts = tensor_options(
                crop,
                resize,
                swap_colors,
                normalize_voxel,
                histogram_clip,
                histogram_normalize,
                tau_us,
            );
            let builder = TensorBuilder::new(repr, sensor_size, opts)?;
            Ok(StreamState {
                binner,
                builder,
                finished: false,
            })
        };
        let state = build().map_err(|e| e.into_py(py))?;
        Ok(Self {
            engine,
            state: Box::new(Mutex::new(state)),
        })
    }

    /// `[C, H, W]` of the network input.
    fn input_shape(&self, py: Python<'_>) -> PyResult<(usize, usize, usize)> {
        let st = lock(&self.state, "Stream").map_err(|e| e.into_py(py))?;
        let [c, h, w] = st.builder.output_shape();
        Ok((c, h, w))
    }

    fn push<'py>(
        &self,
        py: Python<'py>,
        t: PyReadonlyArray1<'py, i64>,
        x: PyReadonlyArray1<'py, u16>,
        y: PyReadonlyArray1<'py, u16>,
        p: PyReadonlyArray1<'py, u8>,
    ) -> PyResult<Vec<FrameTuple<'py>>> {
        let events = events_from_arrays(&t, &x, &y, &p).map_err(|e| e.into_py(py))?;
        self.run(py, Some(events))
    }

    fn flush<'py>(&self, py: Python<'py>) -> PyResult<Vec<FrameTuple<'py>>> {
        self.run(py, None)
    }

    #[getter]
    fn finished(&self) -> bool {
        lock(&self.state, "Stream").map_or(true, |st| st.finished)
    }
}

impl NativeStream {
    fn run<'py>(
        &self,
        py: Python<'py>,
        events: Option<Vec<Event>>,
    ) -> PyResult<Vec<FrameTuple<'py>>> {
        let engine = self.engine.get();
        let frames = compute(py, || {
            let mut st = lock(&self.state, "Stream")?;
            if st.finished {
                return Err(value_error(
                    "BinningError",
                    "the stream was flushed; make a new Stream",
                ));
            }
            let mut bins = Vec::new();
            match &events {
                Some(ev) => st.binner.push_events(ev, &mut bins),
                None => {
                    st.binner.finish(&mut bins);
                    st.finished = true;
                }
            }
            let mut engine = engine.engine()?;
            let mut out = Vec::with_capacity(bins.len());
            for bin in bins {
                if bin.reset {
                    engine.reset();
                    st.builder.reset();
                }
                let tensor = st.builder.build(&bin);
                let depth = engine.step_array(tensor.view().insert_axis(Axis(0)))?;
                out.push((
                    bin.index,
                    bin.start_us,
                    bin.end_us,
                    bin.t_ref_us,
                    bin.reset,
                    bin.events.len(),
                    depth,
                ));
            }
            Ok(out)
        })?;
        Ok(frames
            .into_iter()
            .map(|(i, s, e, r, reset, n, d)| (i, s, e, r, reset, n, d.into_pyarray(py)))
            .collect())
    }
}

// ---------------------------------------------------------------------------------------------
// The offline job

/// Runs `pipeline::run` (the CLI's `infer`); returns the summary as JSON. `progress` is called
/// with a dict after every bin; an exception from it (or Ctrl-C) stops the job after the
/// current bin, the output is finished, and the exception is raised.
#[pyfunction]
#[pyo3(signature = (engine, input, output, format=None, units=None, topic=None, bin_us=50_000,
    bin_events=None, representation="frame", swap_colors=false, crop=None, resize=None,
    clip_distance=depth::CLIP_DISTANCE_M, reg_factor=depth::REG_FACTOR, start_us=None, end_us=None, reset_gap_us=1_000_000,
    max_bins=None, preview=false, side_by_side=false, lenient=false, force=false, progress=None,
    sensor_size=None))]
#[allow(clippy::too_many_arguments)]
fn infer(
    py: Python<'_>,
    engine: &NativeEngine,
    input: PathBuf,
    output: PathBuf,
    format: Option<&str>,
    units: Option<&str>,
    topic: Option<String>,
    bin_us: i64,
    bin_events: Option<usize>,
    representation: &str,
    swap_colors: bool,
    crop: Option<(usize, usize, usize, usize)>,
    resize: Option<(usize, usize)>,
    clip_distance: f32,
    reg_factor: f32,
    start_us: Option<i64>,
    end_us: Option<i64>,
    reset_gap_us: i64,
    max_bins: Option<u64>,
    preview: bool,
    side_by_side: bool,
    lenient: bool,
    force: bool,
    progress: Option<Py<PyAny>>,
    sensor_size: Option<(u32, u32)>,
) -> PyResult<String> {
    let bad = |m: String| pyo3::exceptions::PyValueError::new_err(m);
    let format = match format {
        Some("mcap") => OutputFormat::Mcap,
        Some("npy") => OutputFormat::Npy,
        Some("png16") => OutputFormat::Png16,
        Some("preview") => OutputFormat::Preview,
        Some(other) => {
            return Err(bad(format!(
                "unknown format {other:?}; expected mcap, npy, png16 or preview"
            )))
        }
        None if output
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("mcap")) =>
        {
            OutputFormat::Mcap
        }
        None => OutputFormat::Npy,
    };
    let units = match units {
        None => None,
        Some("metres" | "meters") => Some(DepthUnits::Metres),
        Some("mm" | "millimetres") => Some(DepthUnits::Millimetres),
        Some("normalized" | "normalised") => Some(DepthUnits::Normalized),
        Some(other) => {
            return Err(bad(format!(
                "unknown units {other:?}; expected metres, mm or normalized"
            )))
        }
    };
    if bin_events == Some(0) {
        return Err(bad("bin_events must be at least 1".into()));
    }
    let representation = parse_representation(representation).map_err(|e| e.into_py(py))?;
    let mut out = OutputConfig::new(&output, format);
    out.units = units;
    out.force = force;
    out.preview = preview;
    out.side_by_side = side_by_side;
    let mut config = InferConfig::new(out);
    config.topic = topic;
    config.lenient = lenient;
    config.sensor_size = sensor_size;
    config.binning = match bin_events {
        Some(n) => BinningMode::Count { n },
        None => BinningMode::Duration { us: bin_us },
    };
    config.start = start_us.map(|us| Offset { us });
    config.end = end_us.map(|us| Offset { us });
    config.reset_gap_us = Some(reset_gap_us);
    config.representation = representation;
    config.tensor = TensorOptions {
        crop: crop.map(|(row0, col0, height, width)| Crop {
            row0,
            col0,
            height,
            width,
        }),
        resize,
        swap_colors,
        ..TensorOptions::default()
    };
    config.normalization = DepthNormalization {
        clip_distance,
        reg_factor,
        ..DepthNormalization::default()
    };
    config.max_bins = max_bins;

    let cancel = AtomicBool::new(false);
    let mut raised: Option<PyErr> = None;
    let result = {
        let cancel = &cancel;
        let raised = &mut raised;
        let progress = progress.as_ref();
        let config = &config;
        let input = &input;
        compute(py, move || {
            let mut on_progress = |p: &Progress| {
                if raised.is_some() {
                    return;
                }
                let err = Python::attach(|py| -> PyResult<()> {
                    py.check_signals()?;
                    if let Some(cb) = progress {
                        let d = PyDict::new(py);
                        d.set_item("bins", p.bins)?;
                        d.set_item("events", p.events)?;
                        d.set_item("elapsed_us", p.elapsed_us)?;
                        d.set_item("last_step_ms", p.last_step_ms)?;
                        d.set_item("span_us", p.span_us)?;
                        cb.call1(py, (d,))?;
                    }
                    Ok(())
                })
                .err();
                if let Some(e) = err {
                    *raised = Some(e);
                    cancel.store(true, Ordering::Relaxed);
                }
            };
            let mut guard = engine.engine()?;
            let in_job = InJob::start(&engine.in_job);
            let summary = pipeline::run(input, &mut guard, config, &mut on_progress, cancel);
            if summary.is_err() {
                // A job that failed leaves the Model as a fresh one, never in a half state.
                guard.reset();
            }
            drop(in_job);
            let summary = summary?;
            serde_json::to_string(&summary).map_err(|e| value_error("InternalError", e.to_string()))
        })
    };
    if let Some(e) = raised {
        return Err(e);
    }
    result
}

#[pymodule]
fn _ereformer(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // As the shortest decimals that give these f32 back (3.70378, not 3.7037799358…).
    let decimal = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::from(v));
    m.add("CLIP_DISTANCE_M", decimal(depth::CLIP_DISTANCE_M))?;
    m.add("REG_FACTOR", decimal(depth::REG_FACTOR))?;
    m.add_class::<NativeEngine>()?;
    m.add_class::<NativeState>()?;
    m.add_class::<NativeEventReader>()?;
    m.add_class::<NativeStream>()?;
    m.add_function(wrap_pyfunction!(file_info, m)?)?;
    m.add_function(wrap_pyfunction!(build_tensor, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(to_metres, m)?)?;
    m.add_function(wrap_pyfunction!(infer, m)?)?;
    Ok(())
}
