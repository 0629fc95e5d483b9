//! msg-server: Multiview Scene Graph (AoMSG) inference as a library and a service.
//!
//! Layers, each knowing only the one below: `model` (pure inference), `graph` (the scene
//! graph, plain data), `eval` (dataset reader and metrics).

pub mod eval;
pub mod graph;
pub mod model;
