//! What the HTTP handlers share: the service (sessions, engine, store) and the HTTP-only
//! concerns around it (body limit, API key, request metrics, what `/info` reports).

use std::sync::Arc;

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

/// Limits of the HTTP layer (the service enforces the rest, see [`Limits`]).
#[derive(Clone, Copy, Debug)]
pub struct HttpLimits {
    /// Largest request body, NDJSON line or WebSocket message.
    pub max_body_bytes: usize,
}

pub const DEFAULT_MAX_BODY_BYTES: usize = 64 * 1024 * 1024;

impl Default for HttpLimits {
    fn default() -> Self {
        HttpLimits { max_body_bytes: DEFAULT_MAX_BODY_BYTES }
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
