//! Pure inference: preprocessing, DINOv2, RoIAlign, the AoMSG decoder, GroundingDINO.
//! No HTTP, no sessions. Three rooms: `kernels/` (the CPU arithmetic every network runs on),
//! `weights/` (reading checkpoints, the hub, the manifest) and the networks themselves.

pub mod kernels;
pub mod weights;

pub mod aomsg;
pub mod bicubic;
pub mod detector;
pub mod dinov2;
pub mod embedder;
pub mod preprocess;
pub mod roi_align;
pub mod spec;
