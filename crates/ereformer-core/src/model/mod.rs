//! The EReFormer network on burn tensors, one file per building block (spec
//! `shared/specs/architecture.md`). The backend is burn's run-time [`burn::tensor::Device`].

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
pub mod swin;

pub use config::{EreformerConfig, Preset};
pub use ereformer::{Ereformer, RecurrentState, Resolution, Stage, Trace};
