//! GroundingDINO's staged parity tests against `../shared/fixtures/grounding-dino` (skipped
//! without it): pixels and text, backbone, encoder, decoder and post-processing, end to end.
#![allow(dead_code)]

mod backbone;
mod bf16_agreement;
mod common;
mod decoder;
mod encoder;
mod end_to_end;
mod padded_batch;
mod text_and_pixels;
