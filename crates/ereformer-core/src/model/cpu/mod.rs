//! The native CPU backend of the EReFormer network: it executes the same step
//! ([`crate::model::plan::Plan`]) as the burn network ([`crate::model::Ereformer::forward`]),
//! with the same math, every quirk included, on plain `f32` buffers with fused kernels, tuned
//! GEMMs and a thread pool of its own (architecture §18; §18.10 says when it runs).
//!
//! The modules, lowest layer first; each uses only those above it in this list:
//!
//! * [`isa`]: the instruction-set level the kernels run at (detected once, the tile unit's
//!   OS permission included; `EREFORMER_CPU_ISA` caps it).
//! * [`view`]: strided matrix views, [`view::BlockMut`] for the block of an output one task
//!   writes.
//! * [`threads`]: the pool the kernels run on (idle workers spin before they park;
//!   subnormals flushed to zero there) and how a product is cut into tasks.
//! * [`kernels`]: layer norm, exact GELU, softmax, φ, sigmoid, and the epilogues products
//!   apply to their blocks (vectorised, dispatched at run time for AVX-512 / AVX2).
//! * [`amx`]: the linear layers' products on Intel's AMX tile unit, at f32 accuracy (each
//!   f32 split into three bf16).
//! * [`gemm`]: the matrix multiplies (packed micro-kernels, `matrixmultiply` or `gemm` for
//!   unpacked operands) and the linear layers.
//! * [`attention`]: window tables and the shifted-window attention kernel.
//! * [`params`]: the parameters copied out of a loaded burn network.
//! * [`head`]: the head's convolutions (shifted GEMMs) and bicubic resize (4-tap, separable).
//! * [`network`]: [`CpuNetwork`], which executes the plan's ops on a [`Workspace`] of
//!   buffers named by the values they hold, and [`HostTables`], its tables for one input size.

pub mod amx;
pub mod attention;
pub mod gemm;
pub mod head;
pub mod isa;
pub mod kernels;
pub mod network;
pub mod params;
pub mod threads;
pub mod view;

pub use network::{CpuNetwork, HostTables, Workspace};
