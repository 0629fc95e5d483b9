//! What the HTTP handlers share: the service (sessions, engine, store) and the HTTP-only
//! concerns around it (body limit, API key, request metrics, what `/info` reports).

use std::sync::Arc;
use std::time::Duration;

use crate::engine::Engine;
use crate::server::auth::ApiKey;
use crate::server::metrics::Metrics;
use crate::service::{Limits, Service, ServiceOptions};

/// Where the weights came from, for `/info`.
#[derive(Clone, Debug)]
pub struct ModelSpecs {
    pub dinov2: String,
    pub aomsg: Option<String>,
    pub device: String,
    /// The detector's weights (None with `--detector off`).
    pub detector: Option<String>,
}

/// Limits of the HTTP layer (the service enforces the rest, see [`Limits`]). The timeouts
/// and the connection cap are kept by the accept loop, `server::listener`.
#[derive(Clone, Copy, Debug)]
pub struct HttpLimits {
    /// Largest request body, NDJSON line or WebSocket message.
    pub max_body_bytes: usize,
    /// Time for a request head to arrive: from accept for a connection's first request,
    /// from its first byte for a later one. None: no limit.
    pub header_timeout: Option<Duration>,
    /// Longest a request body may go without data. None: no limit (and no rate check).
    pub body_timeout: Option<Duration>,
    /// Least rate of a request body, in bytes per second of waiting for it, after a first
    /// `body_timeout` of grace; 0: no rate check.
    pub body_min_rate: u64,
    /// Longest a kept-alive connection may wait for its next request. None: no limit.
    pub idle_timeout: Option<Duration>,
    /// Most open connections; lowered at start to fit the open-file limit.
    pub max_connections: usize,
}

pub const DEFAULT_MAX_BODY_BYTES: usize = 64 * 1024 * 1024;
pub const DEFAULT_HEADER_TIMEOUT: &str = "10s";
pub const DEFAULT_BODY_TIMEOUT: &str = "30s";
pub const DEFAULT_BODY_MIN_RATE: u64 = 512;
pub const DEFAULT_IDLE_TIMEOUT: &str = "60s";
pub const DEFAULT_MAX_CONNECTIONS: usize = 512;

impl Default for HttpLimits {
    fn default() -> Self {
        let duration = |text: &str| crate::store::duration::parse_ttl(text).expect("a valid default duration");
        HttpLimits {
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            header_timeout: duration(DEFAULT_HEADER_TIMEOUT),
            body_timeout: duration(DEFAULT_BODY_TIMEOUT),
            body_min_rate: DEFAULT_BODY_MIN_RATE,
            idle_timeout: duration(DEFAULT_IDLE_TIMEOUT),
            max_connections: DEFAULT_MAX_CONNECTIONS,
        }
    }
}

/// How sessions are kept and who may use the API.
#[derive(Default)]
pub struct ServerOptions {
    pub service: ServiceOptions,
    pub http: HttpLimits,
    pub api_key: Option<ApiKey>,
}

pub struct AppState {
    pub service: Arc<Service>,
    pub http: HttpLimits,
    pub specs: ModelSpecs,
    pub metrics: Arc<Metrics>,
    pub api_key: Option<ApiKey>,
}

pub type SharedState = Arc<AppState>;

impl AppState {
    /// Sessions in memory only, no API key, default HTTP limits.
    pub fn new(limits: Limits, engine: Arc<Engine>, specs: ModelSpecs) -> SharedState {
        AppState::with_options(limits, engine, specs, ServerOptions::default())
    }

    pub fn with_options(limits: Limits, engine: Arc<Engine>, specs: ModelSpecs, options: ServerOptions) -> SharedState {
        let ServerOptions { service, http, api_key } = options;
        Arc::new(AppState {
            service: Service::new(limits, engine, service),
            http,
            specs,
            metrics: Arc::new(Metrics::default()),
            api_key,
        })
    }
}
