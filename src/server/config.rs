//! What `msg-server serve` runs with, as plain values: where it listens, the model and the
//! detector, the engine's batching, the limits the handlers enforce and where sessions are
//! kept. The command line (`cli::serve`) checks its flags and builds one; tests build their
//! own.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::engine::EngineConfig;
use crate::model::spec::ModelSpec;
use crate::server::auth::ApiKey;
use crate::server::state::HttpLimits;
use crate::service::Limits;
use crate::store::SnapshotPolicy;

pub const DEFAULT_MAX_BATCH: usize = 8;
pub const DEFAULT_QUEUE_CAPACITY: usize = 128;

#[derive(Clone, Debug)]
pub struct ServeConfig {
    pub listen: SocketAddr,
    pub model: ModelSpec,
    /// GroundingDINO for model-boxes sessions; None runs without one (their creation is refused).
    pub detector: Option<DetectorChoice>,
    pub engine: EngineConfig,
    /// What the service enforces, the sessions' default thresholds and detector prompt.
    pub limits: Limits,
    pub http: HttpLimits,
    pub store: StoreChoice,
    pub snapshots: SnapshotPolicy,
    /// Sessions idle for longer are deleted; None keeps them.
    pub session_ttl: Option<Duration>,
    /// Required on every route but the health checks; None leaves the API open.
    pub api_key: Option<ApiKey>,
}

impl ServeConfig {
    /// Where other replicas reach this one once it listens on `bound` (see [`advertised_url`]).
    pub fn advertised_url(&self, bound: SocketAddr) -> String {
        let configured = match &self.store {
            StoreChoice::Shared { advertise_url, .. } => advertise_url.as_deref(),
            StoreChoice::InMemory | StoreChoice::Embedded { .. } => None,
        };
        advertised_url(configured, bound)
    }
}

/// The detector to load in the background at start.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DetectorChoice {
    /// A local folder (config.json, model.safetensors, tokenizer.json) or a Hugging Face id.
    pub spec: String,
    /// Shortest image edge it resizes to.
    pub shortest_edge: usize,
}

/// Where sessions are kept.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StoreChoice {
    /// Lost when the server stops.
    InMemory,
    /// The embedded database (`sessions.redb`) under a folder: survives restarts and crashes.
    Embedded { data_dir: PathBuf },
    /// A PostgreSQL database shared by replicas, each session leased to one of them.
    Shared {
        /// `postgres://USER[:PASSWORD]@HOST:PORT/DB`.
        url: String,
        /// The base URL other replicas reach this one at; None derives it from the bound address.
        advertise_url: Option<String>,
        /// How long a lease lasts unless renewed.
        lease_ttl: Duration,
    },
}

/// Where other replicas reach this one once it listens on `bound`: the configured URL, or
/// `http://<bound>` with 127.0.0.1 for an unspecified address.
pub fn advertised_url(configured: Option<&str>, bound: SocketAddr) -> String {
    if let Some(url) = configured {
        return url.trim_end_matches('/').to_string();
    }
    let ip = match bound.ip() {
        ip if ip.is_unspecified() => std::net::IpAddr::from([127, 0, 0, 1]),
        ip => ip,
    };
    format!("http://{}", SocketAddr::new(ip, bound.port()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_advertised_url_is_the_configured_one_or_the_bound_address() {
        let bound: SocketAddr = "0.0.0.0:8081".parse().unwrap();
        assert_eq!(advertised_url(None, bound), "http://127.0.0.1:8081");
        assert_eq!(advertised_url(None, "10.1.2.3:80".parse().unwrap()), "http://10.1.2.3:80");
        assert_eq!(advertised_url(None, "[::]:9000".parse().unwrap()), "http://127.0.0.1:9000");
        assert_eq!(advertised_url(Some("http://replica-1:8080/"), bound), "http://replica-1:8080");
    }
}
