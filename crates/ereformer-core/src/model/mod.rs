//! The EReFormer network on burn tensors, one file per building block (`docs/architecture.md`;
//! "architecture §N" in this crate's comments is its section N). The backend is burn's run-time
//! [`burn::tensor::Device`]; [`cpu`] is the native CPU path (architecture §18).

pub mod attention;
pub mod casc;
pub mod config;
pub mod cpu;
pub mod ereformer;
pub mod ffn;
pub mod flops;
pub mod grid;
pub mod grvit;
pub mod head;
pub mod interpolate;
pub mod patch_embed;
pub mod patch_merge;
pub mod patch_split;
pub mod plan;
pub mod step;
pub mod swin;
pub mod trace;

pub use config::{EreformerConfig, Preset};
pub use ereformer::{Ereformer, TensorTables};
pub use plan::Plan;
pub use step::{RecurrentState, Resolution};
pub use trace::{Stage, Trace};

/// The values of a tensor that stays in use, read through a fresh copy.
///
/// On burn 0.22's wgpu backend (with fusion; seen on Mesa's lavapipe) reading a tensor whose
/// buffer a later operation then overwrites in place can return the overwritten values: the
/// golden parity test saw every traced block input come back wrong while the network's own
/// results were right. Reading a copy that nothing else will touch gives the values as they
/// were. On the CPU backend the copy is just one more elementwise pass.
pub fn snapshot<const D: usize>(tensor: &burn::tensor::Tensor<D>) -> burn::tensor::TensorData {
    (tensor.clone() * 1.0).into_data()
}
