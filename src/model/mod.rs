//! Pure inference: preprocessing, DINOv2, RoIAlign, the AoMSG decoder, weight loading.
//! No HTTP, no sessions.

pub mod alloc;
pub mod aomsg;
pub mod bicubic;
pub mod dense;
pub mod detector;
pub mod dinov2;
pub mod embedder;
#[cfg(msg_mkl)]
pub mod fused_layer;
pub mod gemm;
pub mod hub;
pub mod kernels;
#[cfg(msg_dnnl)]
mod onednn;
pub mod ops;
pub mod preprocess;
pub mod pth;
pub mod roi_align;
pub mod spec;
pub mod weights;
