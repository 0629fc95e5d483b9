//! msg-server: Multiview Scene Graph (AoMSG) inference as a library and a service.
//!
//! Layers, each importing only those below it (README, "Where things are"):
//! `server` (HTTP) -> `viewer` (its routes) -> `service` (sessions) -> `engine` (the model
//! thread) -> `model` (pure inference); `service` -> `store` -> `graph` (the scene graph,
//! plain data); `pipeline` joins a frame's model input and mapper input; `eval` reads
//! datasets and scores graphs; `cli` is the command line over all of them.

pub mod cli;
pub mod engine;
pub mod eval;
pub mod graph;
pub mod model;
pub mod pipeline;
pub mod server;
pub mod service;
pub mod store;
pub mod viewer;
