//! The HTTP service (`msg-server serve`): axum routes over the session registry and the
//! engine. Layers: routes -> ingest (validation) -> engine (model thread) -> session.

pub mod auth;
pub mod config;
pub mod dto;
pub mod error;
pub mod events;
pub mod frame_stream;
pub mod ingest;
pub mod metrics;
pub mod openapi;
pub mod routes;
pub mod state;

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use candle_core::{DType, Device};
use tokio::net::TcpListener;

pub use config::{Limits, ServeArgs};
pub use routes::router;
pub use state::{AppState, ModelSpecs, ServerOptions, SharedState};

use crate::engine::{Engine, EngineConfig, Loader};
use crate::model::embedder::{Embedder, Head, Mode};
use crate::model::gemm::Numerics;
use crate::model::weights::{load_aomsg, load_dinov2};
use crate::store::{MemoryStore, RedbStore, SessionStore, SnapshotPolicy};

/// Local weight paths for one model.
#[derive(Clone, Debug)]
pub struct ModelPaths {
    pub dinov2_dir: PathBuf,
    /// Required in aomsg mode, unused in direct mode.
    pub aomsg_file: Option<PathBuf>,
    pub mode: Mode,
}

pub fn parse_device(spec: &str) -> anyhow::Result<Device> {
    match spec {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Device::new_cuda(0).context("--device cuda"),
        s => match s.strip_prefix("cuda:").and_then(|n| n.parse::<usize>().ok()) {
            Some(n) => Device::new_cuda(n).with_context(|| format!("--device {s}")),
            None => anyhow::bail!("--device {s:?}: expected cpu, cuda or cuda:N"),
        },
    }
}

/// Loads the backbone and the head for the mode, in f32 (the published numerics).
pub fn load_embedder(paths: &ModelPaths, device: &Device) -> anyhow::Result<Embedder> {
    load_embedder_with(paths, device, Numerics::from(DType::F32))
}

/// As [`load_embedder`], the backbone in `numerics` (the decoder stays in its dtype).
pub fn load_embedder_with(paths: &ModelPaths, device: &Device, numerics: Numerics) -> anyhow::Result<Embedder> {
    let backbone = load_dinov2(&paths.dinov2_dir, device, numerics)?;
    let head = match paths.mode {
        Mode::Aomsg => {
            let file = paths.aomsg_file.as_ref().context("aomsg mode needs an AoMSG checkpoint (--aomsg)")?;
            Head::Aomsg(load_aomsg(file, device, numerics.dtype)?)
        }
        Mode::Direct => Head::Direct,
    };
    Ok(Embedder { backbone, head, crop_batch: 32 })
}

/// A loader for local paths (tests, or weights already resolved).
pub fn local_loader(paths: ModelPaths, device: Device) -> Loader {
    Box::new(move || load_embedder(&paths, &device))
}

/// A loader that resolves the specs (local path or Hugging Face id; downloads happen on the
/// engine thread, while /health already answers) and then loads.
fn hub_loader(dinov2: String, aomsg: String, mode: Mode, device: Device, numerics: Numerics) -> Loader {
    Box::new(move || {
        let dinov2_dir = crate::model::hub::resolve_dinov2(&dinov2)?;
        let aomsg_file = match mode {
            Mode::Aomsg => Some(crate::model::hub::resolve_aomsg(&aomsg)?),
            Mode::Direct => None,
        };
        load_embedder_with(&ModelPaths { dinov2_dir, aomsg_file, mode }, &device, numerics)
    })
}

/// The store, snapshot policy, TTL and API key from the flags; opens (and after a crash,
/// repairs) the database.
pub fn server_options(args: &ServeArgs) -> anyhow::Result<ServerOptions> {
    let store: Arc<dyn SessionStore> = if args.in_memory {
        tracing::warn!("--in-memory: sessions are lost when the server stops");
        Arc::new(MemoryStore::new())
    } else {
        let store = RedbStore::open(&args.data_dir).with_context(|| format!("--data-dir {}", args.data_dir.display()))?;
        tracing::info!(path = %store.path().display(), "session store open");
        Arc::new(store)
    };
    let api_key = match args.api_key.as_deref() {
        // An empty key would be a typo that opens everything; refuse it.
        Some("") => anyhow::bail!("--api-key / MSG_API_KEY is set but empty"),
        Some(k) => Some(auth::ApiKey::new(k)),
        None => None,
    };
    Ok(ServerOptions { store, snapshots: SnapshotPolicy { every: args.snapshot_every }, session_ttl: args.session_ttl.0, api_key })
}

/// Drops expired sessions, then loads the rest, before the listener opens: a client that
/// retries after a restart must find its session, never a 404.
async fn restore_sessions(state: &SharedState) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let st = state.clone();
    let (expired, report) = tokio::task::spawn_blocking(move || -> Result<_, crate::store::StoreError> { Ok((st.expire_idle()?, st.restore_sessions()?)) })
        .await
        .context("restore task")?
        .context("restoring sessions")?;
    for (id, e) in &report.failed {
        tracing::error!(session = %id, error = %e, "stored session cannot be restored; left in the store, not served");
    }
    tracing::info!(sessions = report.sessions, frames = report.frames, expired = expired.len(), failed = report.failed.len(), ms = started.elapsed().as_millis() as u64, "sessions restored");
    Ok(())
}

/// Every so often (a quarter of the TTL, between 1 s and 1 min), deletes idle sessions.
async fn expire_idle_sessions(state: SharedState) {
    let Some(ttl) = state.session_ttl else { return };
    let mut tick = tokio::time::interval((ttl / 4).clamp(std::time::Duration::from_secs(1), std::time::Duration::from_secs(60)));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let closed = state.closed();
    tokio::pin!(closed);
    loop {
        tokio::select! {
            _ = &mut closed => return,
            _ = tick.tick() => {}
        }
        let st = state.clone();
        match tokio::task::spawn_blocking(move || st.expire_idle()).await {
            Ok(Ok(gone)) if !gone.is_empty() => tracing::info!(sessions = ?gone, "idle sessions expired"),
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::error!(error = %e, "expiring idle sessions failed"),
            Err(e) => tracing::error!(error = %e, "expiry task failed"),
        }
    }
}

/// Serves `router(state)` on an already bound listener until `shutdown` resolves, then
/// lets open requests finish.
pub async fn serve_on(listener: TcpListener, state: SharedState, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
    let app = router(state.clone());
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown.await;
            state.begin_shutdown();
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
    let device = parse_device(&args.device)?;
    // Refused here, before listening, rather than after the weights are fetched.
    let numerics = args.precision.numerics_on(&device)?;
    let limits = args.limits();
    let engine_config = EngineConfig { max_batch: args.max_batch, queue_capacity: args.queue_capacity };
    let engine = Arc::new(Engine::start(hub_loader(args.dinov2.clone(), args.aomsg.clone(), args.mode, device, numerics), engine_config)?);
    let specs = ModelSpecs {
        dinov2: args.dinov2.clone(),
        aomsg: (args.mode == Mode::Aomsg).then(|| args.aomsg.clone()),
        device: args.device.clone(),
    };
    let options = server_options(&args)?;
    let state = AppState::with_options(limits, engine.clone(), specs, options);
    restore_sessions(&state).await?;
    if state.session_ttl.is_some() {
        tokio::spawn(expire_idle_sessions(state.clone()));
    }
    let addr = args.addr()?;
    let listener = TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
    tracing::info!(addr = %listener.local_addr()?, mode = %args.mode, max_batch = args.max_batch, queue_capacity = args.queue_capacity, "listening; loading the model");
    let mut server = tokio::spawn(serve_on(listener, state, shutdown_signal()));
    tokio::select! {
        ready = engine.wait_ready() => match ready {
            Ok(info) => tracing::info!(mode = %info.mode, output_dim = info.output_dim, load_ms = info.load_ms, warmup_ms = info.warmup_ms, "ready"),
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
    tracing::info!("stopped");
    Ok(())
}
