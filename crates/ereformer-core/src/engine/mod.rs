//! The stateful stepper: load a network once, then one `step` per time bin with the four
//! GRViT states carried (architecture §6.3: the state is reset once and carried through a
//! recording).

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use ndarray::{Array4, ArrayView4};
use serde_json::Value;

use std::sync::OnceLock;

use crate::model::cpu::{CpuNetwork, HostTables, Workspace};
use crate::model::step::state_shapes;
use crate::model::{Ereformer, EreformerConfig, RecurrentState, Resolution, TensorTables, Trace};
use crate::weights::{Checkpoint, WeightsError};
use burn::module::Module;

/// What can stop a step.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("input has shape {found:?}; expected [B, {channels}, H, W] with B, H, W ≥ 1")]
    InputShape { found: Vec<usize>, channels: usize },
    #[error("input has {found} channels but the network takes {expected} (its `in_chans`); pick a representation with {expected} channels")]
    Channels { expected: usize, found: usize },
    #[error("input size changed from {from:?} to {to:?} (batch, height, width) while a recurrent state is carried; reset the engine first (or use SizeChangePolicy::Reset)")]
    SizeChanged {
        from: (usize, usize, usize),
        to: (usize, usize, usize),
    },
    #[error("state does not fit this network: {0}")]
    State(String),
}

/// What to do when a step's batch or spatial size differs from the carried state's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SizeChangePolicy {
    /// Refuse the step; the caller decides (the state belongs to one input size).
    #[default]
    Error,
    /// Drop the state and start again at the new size.
    Reset,
}

/// Where the network's hyper-parameters come from, beyond the checkpoint itself.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Contents of a JSON configuration file, used when the checkpoint has none.
    pub config_file: Option<Value>,
    /// Keys replacing those of the found configuration.
    pub overrides: Option<Value>,
}

/// Which backend executes the step's plan ([`crate::model::plan`]): both run the same ops
/// with the same math; [`Engine::uses_native_path`] says which one a setting picks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendPath {
    /// The native CPU kernels ([`crate::model::cpu`]) on burn's CPU device (`flex`, without
    /// autodiff), where they are several times faster than burn's own CPU kernels; burn on
    /// every other device.
    #[default]
    Auto,
    /// Always the burn network (any device; the path for wgpu and training).
    Burn,
    /// Always the native CPU kernels (results are handed back on the engine's device).
    Native,
}

#[derive(Debug, Clone, Default)]
pub struct EngineConfig {
    pub on_size_change: SizeChangePolicy,
    pub backend_path: BackendPath,
}

/// The native path's network, per-size tables and scratch memory.
struct NativeRuntime {
    net: CpuNetwork,
    resolution: Option<Resolution<HostTables>>,
    workspace: Workspace,
}

/// The carried state, in the storage of the backend that last stepped (burn tensors or host
/// buffers); it changes storage only when the other backend steps or asks for it.
enum Carried {
    Tensors(RecurrentState),
    Host(RecurrentState<Vec<f32>>),
}

/// Scratch-memory figures of the native path (for tests that memory stays flat).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NativeStats {
    /// Total capacity of the scratch buffers, in f32 elements.
    pub workspace_elements: usize,
}

/// A loaded network with its carried state and the per-size tables it last ran at.
pub struct Engine {
    /// The burn network; released once the native path has copied its weights (holding both
    /// would double the weights' memory).
    model: Option<Ereformer>,
    num_params: usize,
    config: EreformerConfig,
    device: Device,
    settings: EngineConfig,
    resolution: Option<Resolution<TensorTables>>,
    carried: Carried,
    /// The carried state as burn tensors, materialised on demand by [`Engine::state`] when it
    /// lives on the native path.
    state_view: OnceLock<RecurrentState>,
    native: Option<Box<NativeRuntime>>,
    /// (batch, height, width) of the carried state.
    state_size: Option<(usize, usize, usize)>,
    steps: u64,
}

impl Engine {
    /// Wraps a built network (the relative position biases are expanded once here).
    pub fn new(mut model: Ereformer, config: EreformerConfig, device: Device) -> Self {
        model.cache_biases();
        Self {
            num_params: model.num_params(),
            model: Some(model),
            config,
            device,
            settings: EngineConfig::default(),
            resolution: None,
            carried: Carried::Tensors(RecurrentState::default()),
            state_view: OnceLock::new(),
            native: None,
            state_size: None,
            steps: 0,
        }
    }

    /// Loads a `.pth.tar` or safetensors checkpoint onto `device`.
    pub fn load(
        path: impl AsRef<Path>,
        options: &LoadOptions,
        device: &Device,
    ) -> Result<Self, EngineError> {
        let checkpoint = Checkpoint::open(path)?;
        Self::from_checkpoint(&checkpoint, options, device)
    }

    pub fn from_checkpoint(
        checkpoint: &Checkpoint,
        options: &LoadOptions,
        device: &Device,
    ) -> Result<Self, EngineError> {
        let config = EreformerConfig::resolve(
            checkpoint,
            options.config_file.as_ref(),
            options.overrides.as_ref(),
        )?;
        let model = Ereformer::load(checkpoint, &config, device)?;
        Ok(Self::new(model, config, device.clone()))
    }

    pub fn with_settings(mut self, settings: EngineConfig) -> Self {
        self.settings = settings;
        self
    }

    pub fn config(&self) -> &EreformerConfig {
        &self.config
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The burn network, unless the native path has taken over its weights (after the first
    /// step on the native path).
    pub fn model(&self) -> Option<&Ereformer> {
        self.model.as_ref()
    }

    /// Number of parameters of the network.
    pub fn num_params(&self) -> usize {
        self.num_params
    }

    fn burn_model(&self) -> Result<&Ereformer, EngineError> {
        self.model.as_ref().ok_or_else(released)
    }

    /// Steps run since the last reset.
    pub fn steps_since_reset(&self) -> u64 {
        self.steps
    }

    /// Forgets the recurrent state: the next step starts from zeros, like the reference's
    /// `reset_states()`.
    pub fn reset(&mut self) {
        self.set_carried(Carried::Tensors(RecurrentState::default()));
        self.state_size = None;
        self.steps = 0;
    }

    /// Forgets the recurrent state of batch element `i` only: its next step starts from zeros,
    /// as after [`Engine::reset`], while the other elements keep theirs (independent streams
    /// batched together, one of which starts again). Before the first step there is nothing to
    /// forget.
    pub fn reset_element(&mut self, i: usize) -> Result<(), EngineError> {
        let Some((b, h, w)) = self.state_size else {
            return Ok(());
        };
        if i >= b {
            return Err(EngineError::State(format!(
                "element {i} of a batch of {b} cannot be reset"
            )));
        }
        let mut rows = self.state_rows()?;
        for s in rows.iter_mut() {
            let n = s.len() / b;
            s[i * n..(i + 1) * n].fill(0.0);
        }
        self.set_state_rows(rows, (b, h, w));
        Ok(())
    }

    /// Keeps the recurrent states of the batch elements `keep` (in that order) and drops the
    /// others: the next step takes `keep.len()` inputs, the `k`-th continuing the stream of
    /// element `keep[k]` (a stream of a batch that has ended drops out). An empty `keep` is a
    /// [`Engine::reset`].
    pub fn retain_elements(&mut self, keep: &[usize]) -> Result<(), EngineError> {
        let Some((b, h, w)) = self.state_size else {
            return Ok(());
        };
        if let Some(&bad) = keep.iter().find(|&&i| i >= b) {
            return Err(EngineError::State(format!(
                "element {bad} of a batch of {b} cannot be kept"
            )));
        }
        if keep.is_empty() {
            self.reset();
            return Ok(());
        }
        if keep.iter().copied().eq(0..b) {
            return Ok(());
        }
        let rows = self.state_rows()?;
        let kept = rows.map(|s| {
            let n = s.len() / b;
            keep.iter()
                .flat_map(|&i| s[i * n..(i + 1) * n].iter().copied())
                .collect()
        });
        self.set_state_rows(kept, (keep.len(), h, w));
        Ok(())
    }

    /// The carried state as four host buffers `[B, N_i, C_i]`.
    fn state_rows(&mut self) -> Result<[Vec<f32>; 4], EngineError> {
        let host = match &mut self.carried {
            Carried::Host(state) => std::mem::take(state),
            Carried::Tensors(state) => state.to_host().map_err(EngineError::State)?,
        };
        host.states
            .ok_or_else(|| EngineError::State("no state carried".into()))
    }

    /// Stores host buffers taken by [`Engine::state_rows`] (possibly edited) back where the
    /// state lives.
    fn set_state_rows(&mut self, rows: [Vec<f32>; 4], size: (usize, usize, usize)) {
        let host = RecurrentState { states: Some(rows) };
        let carried = match &self.carried {
            Carried::Host(_) => Carried::Host(host),
            Carried::Tensors(_) => {
                let shapes = self.state_shapes(size);
                match host.to_tensors(shapes, &self.device) {
                    Ok(state) => Carried::Tensors(state),
                    // Rows taken from this state always have its shapes; keep them on the host
                    // rather than lose them.
                    Err(_) => Carried::Host(host),
                }
            }
        };
        self.set_carried(carried);
        self.state_size = Some(size);
    }

    fn state_shapes(&self, (b, h, w): (usize, usize, usize)) -> [[usize; 3]; 4] {
        state_shapes(b, h, w, self.config.widths())
    }

    /// The carried state (to fork or checkpoint a stream), as burn tensors.
    pub fn state(&self) -> &RecurrentState {
        match &self.carried {
            Carried::Tensors(state) => state,
            Carried::Host(state) => self.state_view.get_or_init(|| {
                let shapes = self.state_shapes(self.state_size.unwrap_or((0, 0, 0)));
                state.to_tensors(shapes, &self.device).unwrap_or_default()
            }),
        }
    }

    /// Whether steps run on the native CPU kernels with the current settings and device.
    pub fn uses_native_path(&self) -> bool {
        match self.settings.backend_path {
            BackendPath::Native => true,
            BackendPath::Burn => false,
            BackendPath::Auto => self.device == Device::flex() && !self.device.is_autodiff(),
        }
    }

    /// Scratch-memory figures of the native path (zero before its first step).
    pub fn native_stats(&self) -> NativeStats {
        NativeStats {
            workspace_elements: self.native.as_ref().map_or(0, |n| n.workspace.capacity()),
        }
    }

    fn set_carried(&mut self, carried: Carried) {
        self.carried = carried;
        self.state_view = OnceLock::new();
    }

    /// `(batch, height, width)` of the carried state; `None` before the first step after a reset.
    pub fn state_size(&self) -> Option<(usize, usize, usize)> {
        self.state_size
    }

    /// Replaces the carried state with one taken earlier from an engine of the same network at
    /// `(batch, height, width)`.
    pub fn set_state(
        &mut self,
        state: RecurrentState,
        size: (usize, usize, usize),
    ) -> Result<(), EngineError> {
        if let Some(states) = &state.states {
            let grids = crate::model::grid::scale_grids(size.1, size.2);
            for (i, s) in states.iter().enumerate() {
                let expected = [size.0, grids[i].tokens(), self.config.width(i)];
                if s.dims() != expected {
                    return Err(EngineError::State(format!(
                        "state {i} has shape {:?}, expected {expected:?}",
                        s.dims()
                    )));
                }
            }
        }
        self.state_size = state.states.as_ref().map(|_| size);
        self.set_carried(Carried::Tensors(state));
        Ok(())
    }

    fn prepare(&mut self, dims: [usize; 4]) -> Result<(), EngineError> {
        let [b, c, h, w] = dims;
        if b == 0 || h == 0 || w == 0 {
            return Err(EngineError::InputShape {
                found: dims.to_vec(),
                channels: self.config.in_chans,
            });
        }
        if c != self.config.in_chans {
            return Err(EngineError::Channels {
                expected: self.config.in_chans,
                found: c,
            });
        }
        if let Some(from) = self.state_size {
            if from != (b, h, w) {
                match self.settings.on_size_change {
                    SizeChangePolicy::Error => {
                        return Err(EngineError::SizeChanged {
                            from,
                            to: (b, h, w),
                        })
                    }
                    SizeChangePolicy::Reset => self.reset(),
                }
            }
        }
        if self.uses_native_path() {
            if self.native.is_none() {
                let model = self.model.take().ok_or_else(released)?;
                self.native = Some(Box::new(NativeRuntime::new(model)));
            }
            let native = self
                .native
                .as_mut()
                .ok_or_else(|| EngineError::State("no native runtime".into()))?;
            if native.resolution.as_ref().map(|r| (r.height, r.width)) != Some((h, w)) {
                native.resolution = Some(native.net.resolution(h, w));
            }
        } else if self.resolution.as_ref().map(|r| (r.height, r.width)) != Some((h, w)) {
            self.resolution = Some(self.burn_model()?.resolution(h, w));
        }
        Ok(())
    }

    /// One time bin: `input [B, Cin, H, W]` → normalised log depth `[B, 1, H, W]`.
    pub fn step(&mut self, input: Tensor<4>) -> Result<Tensor<4>, EngineError> {
        self.step_inner(input, None)
    }

    /// [`Engine::step`], recording every named intermediate into `trace`.
    pub fn step_traced(
        &mut self,
        input: Tensor<4>,
        trace: &mut Trace,
    ) -> Result<Tensor<4>, EngineError> {
        self.step_inner(input, Some(trace))
    }

    fn step_inner(
        &mut self,
        input: Tensor<4>,
        trace: Option<&mut Trace>,
    ) -> Result<Tensor<4>, EngineError> {
        let dims = input.dims();
        self.prepare(dims)?;
        if self.uses_native_path() {
            let values = input
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| EngineError::State(format!("cannot read the input: {e:?}")))?;
            let depth = self.step_native(&values, dims, trace)?;
            let [b, _, h, w] = dims;
            return Ok(Tensor::from_data(
                TensorData::new(depth, [b, 1, h, w]),
                &self.device,
            ));
        }
        let state = match std::mem::replace(
            &mut self.carried,
            Carried::Tensors(RecurrentState::default()),
        ) {
            Carried::Tensors(state) => state,
            Carried::Host(state) => state
                .to_tensors(self.state_shapes((dims[0], dims[2], dims[3])), &self.device)
                .map_err(EngineError::State)?,
        };
        let resolution = self
            .resolution
            .as_ref()
            .ok_or_else(|| EngineError::State("no resolution".into()))?;
        let (depth, state) = self.burn_model()?.forward(input, &state, resolution, trace);
        self.set_carried(Carried::Tensors(state));
        self.finish_step(dims);
        Ok(depth)
    }

    fn finish_step(&mut self, [b, _, h, w]: [usize; 4]) {
        self.state_size = Some((b, h, w));
        self.steps += 1;
    }

    /// A step on the native path, from host values straight to host values.
    fn step_native(
        &mut self,
        input: &[f32],
        dims: [usize; 4],
        trace: Option<&mut Trace>,
    ) -> Result<Vec<f32>, EngineError> {
        let [b, _, h, w] = dims;
        let shapes = self.state_shapes((b, h, w));
        let mut state =
            match std::mem::replace(&mut self.carried, Carried::Host(RecurrentState::default())) {
                Carried::Host(state) if state.fits(shapes) => state,
                Carried::Host(_) => RecurrentState::default(),
                Carried::Tensors(state) => {
                    let host = state.to_host().map_err(EngineError::State)?;
                    if host.states.is_some() && !host.fits(shapes) {
                        return Err(EngineError::State(format!(
                            "the carried state does not have the shapes {shapes:?}"
                        )));
                    }
                    host
                }
            };
        let native = self
            .native
            .as_mut()
            .ok_or_else(|| EngineError::State("no native runtime".into()))?;
        let resolution = native
            .resolution
            .as_ref()
            .ok_or_else(|| EngineError::State("no resolution".into()))?;
        let depth = native.net.forward(
            input,
            dims,
            &mut state,
            resolution,
            &mut native.workspace,
            trace,
        );
        self.set_carried(Carried::Host(state));
        self.finish_step(dims);
        Ok(depth)
    }

    /// [`Engine::step`] on host arrays: `[B, Cin, H, W]` in, `[B, 1, H, W]` out. On the native
    /// path the values go to the kernels and back without passing through burn tensors.
    pub fn step_array(&mut self, input: ArrayView4<f32>) -> Result<Array4<f32>, EngineError> {
        let &[b, c, h, w] = input.shape() else {
            unreachable!("a 4-D view has four axes")
        };
        let dims = [b, c, h, w];
        if self.uses_native_path() {
            self.prepare(dims)?;
            let depth = match input.as_slice() {
                Some(values) => self.step_native(values, dims, None)?,
                None => {
                    let values: Vec<f32> = input.iter().copied().collect();
                    self.step_native(&values, dims, None)?
                }
            };
            return Array4::from_shape_vec((b, 1, h, w), depth)
                .map_err(|e| EngineError::State(e.to_string()));
        }
        let values: Vec<f32> = input.iter().copied().collect();
        let tensor = Tensor::<4>::from_data(TensorData::new(values, dims), &self.device);
        let depth = self.step(tensor)?;
        tensor_to_array4(depth)
    }
}

/// Asking for the burn network after the native path took it over.
fn released() -> EngineError {
    EngineError::State(
        "the burn network was released when the native path took over its weights; \
         choose the backend path before the first step"
            .into(),
    )
}

impl NativeRuntime {
    fn new(model: Ereformer) -> Self {
        Self {
            net: CpuNetwork::from_model(model),
            resolution: None,
            workspace: Workspace::default(),
        }
    }
}

/// Copies a tensor back to the host as an ndarray.
pub fn tensor_to_array4(t: Tensor<4>) -> Result<Array4<f32>, EngineError> {
    let [a, b, c, d] = t.dims();
    let data = t.into_data();
    let values = data
        .try_to_vec::<f32>()
        .map_err(|e| EngineError::State(format!("cannot read the result: {e:?}")))?;
    Array4::from_shape_vec((a, b, c, d), values).map_err(|e| EngineError::State(e.to_string()))
}
