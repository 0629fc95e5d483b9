//! The HTTP service (`msg-server serve`): routes, DTOs and HTTP concerns over the service
//! layer. Layers: routes -> service (sessions) -> engine (model thread) -> model / graph.

pub mod auth;
pub mod bench;
pub mod config;
pub mod dto;
pub mod error;
pub mod forward;
pub mod frame_stream;
pub mod listener;
pub mod metrics;
pub mod openapi;
pub mod router;
pub mod routes;
pub mod state;
pub mod viewer_backend;
pub mod viewer_openapi;
pub mod viewer_token;

use std::future::Future;
use std::sync::Arc;

use anyhow::Context;
use tokio::net::TcpListener;

pub use config::{ServeConfig, StoreChoice};
pub use router::router;
pub use state::{AppState, HttpLimits, ModelSpecs, ServerOptions, SharedState};

use crate::engine::{DetectorLoader, Engine, Loader};
use crate::model::embedder::Mode;
use crate::model::spec::{load_detector, ModelSpec};
use crate::service::ServiceOptions;
use crate::store::postgres::LeaseOptions;
use crate::store::{MemoryStore, PostgresStore, RedbStore, SessionStore};

/// The engine's loader for a model spec: resolving (local path or Hugging Face id;
/// downloads happen on the engine thread, while /health already answers) and loading
/// through the one loader, [`ModelSpec::load`].
pub fn model_loader(model: ModelSpec) -> anyhow::Result<Loader> {
    // Refused here, before listening, rather than after the weights are fetched.
    let (device, numerics) = model.compute.resolve()?;
    Ok(Box::new(move || model.load(&device, numerics)))
}

/// The engine's detector loader (None without a detector): resolving and loading run on a
/// thread of their own, so a first-start download does not hold up `/ready`.
pub fn detector_loader(config: &ServeConfig) -> anyhow::Result<Option<DetectorLoader>> {
    let Some(choice) = &config.detector else { return Ok(None) };
    let settings = config.limits.detector.clone();
    crate::model::detector::model::check_thresholds(&settings.thresholds())
        .map_err(|e| anyhow::anyhow!("--box-threshold / --text-threshold: {e}"))?;
    let (device, numerics) = config.model.compute.resolve()?;
    let (spec, size) = (choice.spec.clone(), choice.shortest_edge);
    Ok(Some(Box::new(move || {
        let detector = load_detector(&spec, &device, size, numerics)?;
        // The sessions' default prompt must be usable: refused here, not at their first frame.
        detector.phrases(&settings).map_err(|e| anyhow::anyhow!("--prompt: {e}"))?;
        Ok(detector)
    })))
}

/// Opens (and after a crash, repairs) the store; with the snapshot policy, TTL, HTTP
/// limits and API key of `config`.
pub fn server_options(config: &ServeConfig) -> anyhow::Result<ServerOptions> {
    let store: Arc<dyn SessionStore> = match &config.store {
        StoreChoice::Shared { url, lease_ttl, .. } => {
            // The owner URL is final once the listener is bound (see `run`).
            let owner_url = config.advertised_url(config.listen);
            Arc::new(PostgresStore::connect(url, LeaseOptions { owner_url, ttl: *lease_ttl }).context("--store")?)
        }
        StoreChoice::InMemory => {
            tracing::warn!("--in-memory: sessions are lost when the server stops");
            Arc::new(MemoryStore::new())
        }
        StoreChoice::Embedded { data_dir } => {
            let store = RedbStore::open(data_dir).with_context(|| format!("--data-dir {}", data_dir.display()))?;
            tracing::info!(path = %store.path().display(), "session store open");
            Arc::new(store)
        }
    };
    Ok(ServerOptions {
        service: ServiceOptions { store, snapshots: config.snapshots, session_ttl: config.session_ttl },
        http: config.http,
        api_key: config.api_key.clone(),
    })
}

/// Serves `router(state)` on an already bound listener until `shutdown` resolves, then
/// lets open requests finish; with the timeouts and connection cap of `state.http`.
pub async fn serve_on(
    listener: TcpListener,
    state: SharedState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(state.clone());
    let limits = state.http;
    listener::serve(listener, app, limits, async move {
        shutdown.await;
        state.service.begin_shutdown();
    })
    .await
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown signal received; finishing open requests");
}

/// `msg-server serve`: listen at once (so /health answers while weights load), load and
/// warm up the model on the engine thread, flip /ready, serve until SIGTERM/Ctrl-C.
/// Fails if the model cannot be loaded.
pub async fn run(config: ServeConfig) -> anyhow::Result<()> {
    // The store first: a damaged database must stop the start before any weights are
    // fetched or loaded, with its one error line.
    let options = server_options(&config)?;
    let engine = Arc::new(Engine::start_with_detector(
        model_loader(config.model.clone())?,
        detector_loader(&config)?,
        config.engine,
    )?);
    let model = &config.model;
    let specs = ModelSpecs {
        dinov2: model.dinov2.clone(),
        aomsg: (model.mode == Mode::Aomsg).then(|| model.aomsg.clone()),
        device: model.compute.device.to_string(),
        detector: config.detector.as_ref().map(|d| d.spec.clone()),
    };
    let state = AppState::with_options(config.limits.clone(), engine.clone(), specs, options);
    state.service.restore_at_start().await?;
    tokio::spawn(state.service.clone().expire_idle_sessions());
    let addr = config.listen;
    let listener = TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
    if let Some(leases) = state.service.store().leases() {
        let url = config.advertised_url(listener.local_addr()?);
        tracing::info!(url = %url, lease_ttl_ms = leases.ttl().as_millis() as u64, "replica of a shared store");
        leases.advertise(&url);
    }
    tokio::spawn(state.service.clone().renew_leases());
    let engine_config = config.engine;
    tracing::info!(addr = %listener.local_addr()?, mode = %config.model.mode, max_batch = engine_config.max_batch, queue_capacity = engine_config.queue_capacity, workers = engine_config.workers, "listening; loading the model");
    let state_for_report = state.clone();
    let service = state.service.clone();
    let mut server = tokio::spawn(serve_on(listener, state, shutdown_signal()));
    tokio::select! {
        ready = engine.wait_ready() => match ready {
            Ok(info) => {
                tracing::info!(mode = %info.mode, output_dim = info.output_dim, weights = info.identity.weights.as_deref().unwrap_or("in-memory"), load_ms = info.load_ms, warmup_ms = info.warmup_ms, "ready");
                state_for_report.service.report_model_mismatches(&info.identity);
            }
            Err(e) => {
                server.abort();
                anyhow::bail!("the model could not be loaded: {e}");
            }
        },
        served = &mut server => {
            served.context("server task")?.context("serving")?;
            return Ok(());
        }
    }
    server.await.context("server task")?.context("serving")?;
    // Let the model thread finish what is queued (callers have gone, so mostly skips).
    tokio::task::spawn_blocking(move || engine.shutdown()).await.context("engine shutdown")?;
    // After the queue has drained: nothing of this replica writes any more.
    tokio::task::spawn_blocking(move || service.release_leases()).await.context("releasing leases")?;
    tracing::info!("stopped");
    Ok(())
}
