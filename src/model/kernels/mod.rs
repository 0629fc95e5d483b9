//! The CPU arithmetic the networks run on: GEMMs (MKL, oneDNN, candle's as the fallback),
//! fused layers and attention, row kernels, and the one check of what the CPU can run.
//! Knows nothing of any network or checkpoint.

pub mod alloc;
pub mod cpu;
pub mod dense;
pub mod fma_peak;
#[cfg(msg_mkl)]
pub mod fused_layer;
pub mod gemm;
#[cfg(msg_dnnl)]
mod onednn;
pub mod ops;
pub mod rows;
