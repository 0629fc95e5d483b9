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

pub use config::ServeArgs;
pub use router::router;
pub use state::{AppState, HttpLimits, ModelSpecs, ServerOptions, SharedState};

use crate::engine::{DetectorLoader, Engine, EngineConfig, Loader};
use crate::model::embedder::Mode;
use crate::model::spec::{load_detector, ModelArgs};
use crate::service::ServiceOptions;
use crate::store::postgres::LeaseOptions;
use crate::store::{MemoryStore, PostgresStore, RedbStore, SessionStore, SnapshotPolicy};

/// The engine's loader for a model spec: resolving (local path or Hugging Face id;
/// downloads happen on the engine thread, while /health already answers) and loading
/// through the one loader, [`ModelArgs::load`].
pub fn model_loader(model: ModelArgs) -> anyhow::Result<Loader> {
    // Refused here, before listening, rather than after the weights are fetched.
    let (device, numerics) = model.compute.resolve()?;
    Ok(Box::new(move || model.load(&device, numerics)))
}

/// The engine's detector loader for `--detector` (None with `off`): resolving and loading
/// run on a thread of their own, so a first-start download does not hold up `/ready`.
pub fn detector_loader(args: &ServeArgs) -> anyhow::Result<Option<DetectorLoader>> {
    let Some(spec) = args.detector_spec() else { return Ok(None) };
    let settings = args.prompt.settings();
    crate::model::detector::model::check_thresholds(&settings.thresholds())
        .map_err(|e| anyhow::anyhow!("--box-threshold / --text-threshold: {e}"))?;
    let (device, numerics) = args.model.compute.resolve()?;
    let (spec, size) = (spec.to_string(), args.prompt.detector_size);
    Ok(Some(Box::new(move || {
        let detector = load_detector(&spec, &device, size, numerics)?;
        // The sessions' default prompt must be usable: refused here, not at their first frame.
        detector.phrases(&settings).map_err(|e| anyhow::anyhow!("--prompt: {e}"))?;
        Ok(detector)
    })))
}

/// The store, snapshot policy, TTL, HTTP limits and API key from the flags; opens (and
/// after a crash, repairs) the database.
pub fn server_options(args: &ServeArgs) -> anyhow::Result<ServerOptions> {
    let store: Arc<dyn SessionStore> = if let Some(url) = &args.store {
        if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            anyhow::bail!("--store / MSG_STORE: only postgres://USER@HOST:PORT/DB is supported (unset: the embedded database under --data-dir)");
        }
        // The owner URL is final once the listener is bound (see `run`).
        let leases = LeaseOptions { owner_url: args.advertised_url(args.addr()?), ttl: args.lease_ttl };
        Arc::new(PostgresStore::connect(url, leases).context("--store")?)
    } else if args.in_memory {
        tracing::warn!("--in-memory: sessions are lost when the server stops");
        Arc::new(MemoryStore::new())
    } else {
        let store =
            RedbStore::open(&args.data_dir).with_context(|| format!("--data-dir {}", args.data_dir.display()))?;
        tracing::info!(path = %store.path().display(), "session store open");
        Arc::new(store)
    };
    let api_key = match args.api_key.as_deref() {
        // An empty key would be a typo that opens everything; refuse it.
        Some("") => anyhow::bail!("--api-key / MSG_API_KEY is set but empty"),
        Some(k) => Some(auth::ApiKey::new(k).with_token_ttl(args.viewer_token_ttl)),
        None => None,
    };
    Ok(ServerOptions {
        service: ServiceOptions {
            store,
            snapshots: SnapshotPolicy { every: args.snapshot_every },
            session_ttl: args.session_ttl.0,
        },
        http: args.http_limits(),
        api_key,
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
pub async fn run(args: ServeArgs) -> anyhow::Result<()> {
    let limits = args.limits();
    // The store first: a damaged database must stop the start before any weights are
    // fetched or loaded, with its one error line.
    let options = server_options(&args)?;
    let engine_config =
        EngineConfig { max_batch: args.max_batch, queue_capacity: args.queue_capacity, workers: args.workers };
    let engine = Arc::new(Engine::start_with_detector(
        model_loader(args.model.clone())?,
        detector_loader(&args)?,
        engine_config,
    )?);
    let model = &args.model;
    let specs = ModelSpecs {
        dinov2: model.dinov2.clone(),
        aomsg: (model.mode == Mode::Aomsg).then(|| model.aomsg.clone()),
        device: model.compute.device.to_string(),
        detector: args.detector_spec().map(str::to_string),
    };
    let state = AppState::with_options(limits, engine.clone(), specs, options);
    state.service.restore_at_start().await?;
    tokio::spawn(state.service.clone().expire_idle_sessions());
    let addr = args.addr()?;
    let listener = TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
    if let Some(leases) = state.service.store().leases() {
        let url = args.advertised_url(listener.local_addr()?);
        tracing::info!(url = %url, lease_ttl_ms = leases.ttl().as_millis() as u64, "replica of a shared store");
        leases.advertise(&url);
    }
    tokio::spawn(state.service.clone().renew_leases());
    tracing::info!(addr = %listener.local_addr()?, mode = %args.model.mode, max_batch = args.max_batch, queue_capacity = args.queue_capacity, workers = args.workers, "listening; loading the model");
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
