//! Command-line front ends over the library: each subcommand's arguments and its run
//! function. `main.rs` only dispatches.

pub mod args;
pub mod bench;
pub mod bench_detector;
pub mod calibrate;
pub mod detect;
pub mod embed;
pub mod eval;
pub mod infer;
pub mod serve;
pub mod store;
pub mod video;
