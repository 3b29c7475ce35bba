//! What a step records besides its result, on either backend: named intermediate tensors
//! (parity tests, debugging) and the time spent in each [`Stage`] (benchmarks). The names and
//! the points where stages end come from the step's [`super::plan::Plan`].

use std::collections::BTreeMap;
use std::time::Instant;

use burn::tensor::TensorData;

/// The parts of a step, as the reference's FLOP table splits them (architecture §16).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Encoder,
    Grvit,
    Decoder,
    Head,
}

/// Named intermediates (names as in the golden files, without their `step{t}.` prefix) and
/// seconds per [`Stage`].
#[derive(Debug)]
pub struct Trace {
    pub record_tensors: bool,
    pub time_stages: bool,
    pub tensors: BTreeMap<String, TensorData>,
    pub stage_seconds: BTreeMap<Stage, f64>,
    stage_start: Option<Instant>,
}

impl Default for Trace {
    fn default() -> Self {
        Self::tensors()
    }
}

impl Trace {
    /// Records every named intermediate.
    pub fn tensors() -> Self {
        Self {
            record_tensors: true,
            time_stages: false,
            tensors: BTreeMap::new(),
            stage_seconds: BTreeMap::new(),
            stage_start: None,
        }
    }

    /// Times the stages only.
    pub fn timing() -> Self {
        Self {
            record_tensors: false,
            time_stages: true,
            ..Self::tensors()
        }
    }

    /// Whether a step should hand over its intermediates (reading them back costs a copy).
    pub fn wants_tensors(trace: &Option<&mut Trace>) -> bool {
        trace.as_ref().is_some_and(|t| t.record_tensors)
    }

    /// Records `make()` under `name` when tensors are recorded (`make` is not called otherwise).
    pub fn record(trace: &mut Option<&mut Trace>, name: &str, make: impl FnOnce() -> TensorData) {
        if let Some(trace) = trace.as_deref_mut() {
            if trace.record_tensors {
                trace.tensors.insert(name.to_owned(), make());
            }
        }
    }

    /// Starts the clock of the first stage.
    pub fn begin(trace: &mut Option<&mut Trace>) {
        if let Some(trace) = trace.as_deref_mut() {
            if trace.time_stages {
                trace.stage_start = Some(Instant::now());
            }
        }
    }

    /// Ends `stage` once `finish` has returned: a device backend waits there for the work it
    /// queued for the stage; the host backend has nothing to wait for.
    pub fn end(trace: &mut Option<&mut Trace>, stage: Stage, finish: impl FnOnce()) {
        if let Some(trace) = trace.as_deref_mut() {
            if let (true, Some(start)) = (trace.time_stages, trace.stage_start) {
                finish();
                let now = Instant::now();
                *trace.stage_seconds.entry(stage).or_default() += (now - start).as_secs_f64();
                trace.stage_start = Some(now);
            }
        }
    }
}
