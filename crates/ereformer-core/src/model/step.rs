//! The two things a step runs with besides the weights, on either backend: what is fixed for
//! an input size ([`Resolution`]) and what one step hands to the next ([`RecurrentState`]).
//! Each is one type whose storage is the backend's: burn tensors for
//! [`super::Ereformer`], host buffers for [`super::cpu::CpuNetwork`].

use burn::tensor::{Device, Tensor, TensorData};

use super::grid::{scale_grids, Grid};

/// Everything that depends on the input size but not on the step, built once per size: the
/// grids of the four scales (architecture §11) and the backend's `tables` for them (window
/// layouts and masks, merge and split gathers, resized position embeddings, the head's
/// resize).
#[derive(Debug, Clone)]
pub struct Resolution<T> {
    pub height: usize,
    pub width: usize,
    pub grids: [Grid; 4],
    pub tables: T,
}

impl<T> Resolution<T> {
    pub fn new(height: usize, width: usize, tables: impl FnOnce([Grid; 4]) -> T) -> Self {
        let grids = scale_grids(height, width);
        Self {
            height,
            width,
            grids,
            tables: tables(grids),
        }
    }
}

/// The four recurrent states `[s'_0, …, s'_3]`, each `[B, N_i, C_i]` (architecture §6.3), as
/// burn tensors (the default) or host buffers (`RecurrentState<Vec<f32>>`, the native
/// backend's). `None` after a reset: the next step starts from zeros.
#[derive(Debug, Clone)]
pub struct RecurrentState<T = Tensor<3>> {
    pub states: Option<[T; 4]>,
}

impl<T> Default for RecurrentState<T> {
    fn default() -> Self {
        Self { states: None }
    }
}

/// `[B, N_i, C_i]` of the four states for `batch` inputs of `height × width`.
pub fn state_shapes(
    batch: usize,
    height: usize,
    width: usize,
    widths: [usize; 4],
) -> [[usize; 3]; 4] {
    let grids = scale_grids(height, width);
    std::array::from_fn(|i| [batch, grids[i].tokens(), widths[i]])
}

impl RecurrentState {
    /// The states copied to host buffers (`None` stays `None`).
    pub fn to_host(&self) -> Result<RecurrentState<Vec<f32>>, String> {
        let Some(states) = &self.states else {
            return Ok(RecurrentState::default());
        };
        let mut host: [Vec<f32>; 4] = Default::default();
        for (i, s) in states.iter().enumerate() {
            host[i] = super::snapshot(s)
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| format!("cannot read state {i}: {e:?}"))?;
        }
        Ok(RecurrentState { states: Some(host) })
    }
}

impl RecurrentState<Vec<f32>> {
    /// Zero states of the given shapes.
    pub fn zeros(shapes: [[usize; 3]; 4]) -> Self {
        Self {
            states: Some(shapes.map(|[b, n, c]| vec![0.0; b * n * c])),
        }
    }

    /// Whether the states hold exactly `shapes`' numbers of values.
    pub fn fits(&self, shapes: [[usize; 3]; 4]) -> bool {
        self.states.as_ref().is_some_and(|s| {
            s.iter()
                .zip(shapes)
                .all(|(v, [b, n, c])| v.len() == b * n * c)
        })
    }

    /// The states as tensors of `shapes` on `device` (`None` stays `None`).
    pub fn to_tensors(
        &self,
        shapes: [[usize; 3]; 4],
        device: &Device,
    ) -> Result<RecurrentState, String> {
        let Some(states) = &self.states else {
            return Ok(RecurrentState::default());
        };
        if !self.fits(shapes) {
            let found: Vec<usize> = states.iter().map(Vec::len).collect();
            return Err(format!(
                "states of {found:?} values do not have the shapes {shapes:?}"
            ));
        }
        let tensors = std::array::from_fn(|i| {
            Tensor::<3>::from_data(TensorData::new(states[i].clone(), shapes[i]), device)
        });
        Ok(RecurrentState {
            states: Some(tensors),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_states_go_to_tensors_and_back_unchanged() {
        let shapes = state_shapes(2, 40, 56, [8, 16, 32, 64]);
        assert_eq!(shapes[0], [2, 10 * 14, 8]);
        let mut host = RecurrentState::<Vec<f32>>::zeros(shapes);
        assert!(host.fits(shapes));
        if let Some(states) = host.states.as_mut() {
            for (i, s) in states.iter_mut().enumerate() {
                for (j, v) in s.iter_mut().enumerate() {
                    *v = (i * 1000 + j) as f32 * 0.5;
                }
            }
        }
        let tensors = host.to_tensors(shapes, &Device::flex()).unwrap();
        let back = tensors.to_host().unwrap();
        assert_eq!(back.states, host.states);
        let other = state_shapes(1, 40, 56, [8, 16, 32, 64]);
        assert!(!host.fits(other));
        assert!(host.to_tensors(other, &Device::flex()).is_err());
        let empty = RecurrentState::<Vec<f32>>::default();
        assert!(empty
            .to_tensors(shapes, &Device::flex())
            .unwrap()
            .states
            .is_none());
    }
}
