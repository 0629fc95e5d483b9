//! msg-server: Multiview Scene Graph (AoMSG) inference as a library and a service.
//!
//! Layers, each knowing only the one below: `model` (pure inference), `graph` (the scene
//! graph, plain data), `eval` (dataset reader and metrics).

pub mod cli;
pub mod eval;
pub mod graph;
pub mod model;
pub mod pipeline;
pub mod engine;
pub mod server;
pub mod session;
pub mod store;
pub mod viewer;
