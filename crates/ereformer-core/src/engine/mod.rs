//! The stateful stepper: load a network once, then one `step` per time bin with the four
//! GRViT states carried (spec §6: the state is reset once and carried through a recording).

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use ndarray::{Array4, ArrayView4};
use serde_json::Value;

use crate::model::{Ereformer, EreformerConfig, RecurrentState, Resolution, Trace};
use crate::weights::{Checkpoint, WeightsError};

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

#[derive(Debug, Clone, Default)]
pub struct EngineConfig {
    pub on_size_change: SizeChangePolicy,
}

/// A loaded network with its carried state and the per-size tables it last ran at.
pub struct Engine {
    model: Ereformer,
    config: EreformerConfig,
    device: Device,
    settings: EngineConfig,
    resolution: Option<Resolution>,
    state: RecurrentState,
    /// (batch, height, width) of the carried state.
    state_size: Option<(usize, usize, usize)>,
    steps: u64,
}

impl Engine {
    /// Wraps a built network (the relative position biases are expanded once here).
    pub fn new(mut model: Ereformer, config: EreformerConfig, device: Device) -> Self {
        model.cache_biases();
        Self {
            model,
            config,
            device,
            settings: EngineConfig::default(),
            resolution: None,
            state: RecurrentState::default(),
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

    pub fn model(&self) -> &Ereformer {
        &self.model
    }

    /// Steps run since the last reset.
    pub fn steps_since_reset(&self) -> u64 {
        self.steps
    }

    /// Forgets the recurrent state: the next step starts from zeros, like the reference's
    /// `reset_states()`.
    pub fn reset(&mut self) {
        self.state = RecurrentState::default();
        self.state_size = None;
        self.steps = 0;
    }

    /// The carried state (to fork or checkpoint a stream).
    pub fn state(&self) -> &RecurrentState {
        &self.state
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
        self.state = state;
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
        if self.resolution.as_ref().map(|r| (r.height, r.width)) != Some((h, w)) {
            self.resolution = Some(self.model.resolution(h, w));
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
        let resolution = self
            .resolution
            .as_ref()
            .ok_or_else(|| EngineError::State("no resolution".into()))?;
        let (depth, state) = self.model.forward(input, &self.state, resolution, trace);
        self.state = state;
        self.state_size = Some((dims[0], dims[2], dims[3]));
        self.steps += 1;
        Ok(depth)
    }

    /// [`Engine::step`] on host arrays: `[B, Cin, H, W]` in, `[B, 1, H, W]` out.
    pub fn step_array(&mut self, input: ArrayView4<f32>) -> Result<Array4<f32>, EngineError> {
        let shape = input.shape().to_vec();
        let dims = [shape[0], shape[1], shape[2], shape[3]];
        let values: Vec<f32> = input.iter().copied().collect();
        let tensor = Tensor::<4>::from_data(TensorData::new(values, dims), &self.device);
        let depth = self.step(tensor)?;
        tensor_to_array4(depth)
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
