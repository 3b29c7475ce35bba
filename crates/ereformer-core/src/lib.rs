//! # ereformer-core
//!
//! A streaming inference engine for EReFormer (Liu et al., "Event-Based Monocular Depth
//! Estimation With Recurrent Transformers", IEEE TCSVT 2024): event-camera recordings in,
//! dense depth maps out.
//!
//! Data flows one way: bytes → [`events`] → [`binning`] → [`tensors`] → [`engine`] (running
//! the [`model`] with weights from [`weights`]) → depth → [`output`]; [`eval`] scores depth
//! against ground truth with the reference's metrics; [`sim`] makes labelled event data from
//! procedural scenes.

pub mod atomic;
pub mod binning;
pub mod depth;
pub mod engine;
pub mod eval;
pub mod events;
pub mod model;
pub mod output;
pub mod pipeline;
pub mod sim;
pub mod tensors;
pub mod train;
pub mod weights;
