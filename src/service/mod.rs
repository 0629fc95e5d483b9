//! Sessions below HTTP: the registry of live sessions, validating and queueing their
//! frames, applying the model's output to each session's graph in order, making it durable
//! before it is acknowledged, restoring sessions at start and expiring idle ones.
//!
//! Nothing here knows about HTTP: errors are [`ServiceError`], mapped to statuses once in
//! `server/error.rs`.
//!
//! - [`registry`]: [`Service`], the sessions and their lifecycle; [`entry`]: one live session.
//! - [`ingest`]: uploaded frames -> validated frames -> engine job -> applied deltas.
//! - [`applier`]: each model batch stored in one commit, then applied to its sessions.
//! - [`session`]: one session's settings and graph; [`delta`]: what a frame changed;
//!   [`events`]: the per-session delta log; [`thumbnail`]: frame previews.

pub mod admission;
pub mod applier;
pub mod delta;
pub mod entry;
pub mod error;
pub mod events;
pub mod ingest;
pub mod limits;
pub mod registry;
pub mod session;
pub mod thumbnail;

pub use error::ServiceError;
pub use limits::Limits;
pub use registry::{DamagedSession, Located, NewSession, RestoreReport, Service, ServiceOptions, SessionEntry};
