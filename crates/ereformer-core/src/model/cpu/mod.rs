//! A native CPU forward path for the EReFormer network: the same math as the burn network
//! ([`crate::model::Ereformer::forward`], every quirk included), on plain `f32` buffers with
//! fused kernels, tuned GEMMs and a thread pool of its own (architecture §18; §18.10 says when
//! it runs).
//!
//! * [`gemm`]: the matrix multiplies (`matrixmultiply` or `gemm`, both with run-time CPU
//!   feature detection) and the linear layers.
//! * [`amx`]: the linear layers' products on Intel's AMX tile unit, at f32 accuracy (each
//!   f32 split into three bf16).
//! * [`kernels`]: layer norm, exact GELU, softmax, φ, sigmoid (vectorised, dispatched at run
//!   time for AVX-512 / AVX2).
//! * [`isa`]: the instruction-set level the kernels run at (detected; `EREFORMER_CPU_ISA`
//!   caps it).
//! * [`attention`]: window tables and the shifted-window attention kernel.
//! * [`head`]: the head's convolutions (shifted GEMMs) and bicubic resize (4-tap, separable).
//! * [`threads`]: the pool the kernels run on (idle workers spin before they park;
//!   subnormals flushed to zero there).
//! * [`params`]: the parameters copied out of a loaded burn network.
//! * [`network`]: [`CpuNetwork`], [`CpuResolution`], [`CpuState`], [`Workspace`].

pub mod amx;
pub mod attention;
pub mod gemm;
pub mod head;
pub mod isa;
pub mod kernels;
pub mod network;
pub mod params;
pub mod threads;

pub use network::{CpuNetwork, CpuResolution, CpuState, CpuTrace, Workspace};
