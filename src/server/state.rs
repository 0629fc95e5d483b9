//! Shared server state: limits, the engine, the live sessions and the store behind them.
//!
//! The store is the truth: a session is created, extended and deleted there first, and the
//! in-memory copy follows only once the store has committed.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Duration;

use crate::engine::Engine;
use crate::server::auth::ApiKey;
use crate::server::config::Limits;
use crate::server::error::ApiError;
use crate::server::events::EventLog;
use crate::server::metrics::Metrics;
use crate::session::{now_ms, Session, SessionConfig};
use crate::store::{MemoryStore, SessionStore, SnapshotPolicy, StoreError};

/// The mutable part of a session: its graph and the frame ids accepted but not yet applied
/// (so a duplicate is refused at submission, before any model work).
pub struct LiveSession {
    pub session: Session,
    pub pending: HashSet<String>,
}

pub struct SessionEntry {
    pub id: String,
    live: Mutex<LiveSession>,
    pub events: EventLog,
    /// Set while a snapshot of this session is being written.
    pub snapshot_busy: Arc<AtomicBool>,
}

impl SessionEntry {
    /// Held briefly (validation of ids, one mapper update); never across an `.await`.
    pub fn lock(&self) -> MutexGuard<'_, LiveSession> {
        self.live.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Where the weights came from, for `/info`.
#[derive(Clone, Debug)]
pub struct ModelSpecs {
    pub dinov2: String,
    pub aomsg: Option<String>,
    pub device: String,
}

/// How sessions are kept and who may use the API.
pub struct ServerOptions {
    pub store: Arc<dyn SessionStore>,
    pub snapshots: SnapshotPolicy,
    /// Idle sessions older than this are deleted; None keeps them.
    pub session_ttl: Option<Duration>,
    pub api_key: Option<ApiKey>,
}

impl Default for ServerOptions {
    /// In memory, no expiry, no key: what in-process tests want.
    fn default() -> Self {
        ServerOptions { store: Arc::new(MemoryStore::new()), snapshots: SnapshotPolicy::default(), session_ttl: None, api_key: None }
    }
}

/// What [`AppState::restore_sessions`] found.
#[derive(Debug, Default)]
pub struct RestoreReport {
    pub sessions: usize,
    pub frames: u64,
    /// Sessions that could not be rebuilt (left in the store, not served).
    pub failed: Vec<(String, StoreError)>,
}

pub struct AppState {
    pub limits: Limits,
    pub engine: Arc<Engine>,
    pub specs: ModelSpecs,
    pub metrics: Metrics,
    pub store: Arc<dyn SessionStore>,
    pub snapshots: SnapshotPolicy,
    pub session_ttl: Option<Duration>,
    pub api_key: Option<ApiKey>,
    /// Frame thumbnails for the web viewer (memory only).
    pub thumbnails: Arc<crate::viewer::thumbnail::ThumbnailStore>,
    sessions: RwLock<HashMap<String, Arc<SessionEntry>>>,
    /// Set when shutdown begins, so endless responses (SSE, open uploads) wind down and
    /// graceful shutdown can complete.
    closing: tokio::sync::watch::Sender<bool>,
}

pub type SharedState = Arc<AppState>;

impl AppState {
    /// Sessions in memory only, no API key.
    pub fn new(limits: Limits, engine: Arc<Engine>, specs: ModelSpecs) -> SharedState {
        AppState::with_options(limits, engine, specs, ServerOptions::default())
    }

    pub fn with_options(limits: Limits, engine: Arc<Engine>, specs: ModelSpecs, options: ServerOptions) -> SharedState {
        let (closing, _) = tokio::sync::watch::channel(false);
        let ServerOptions { store, snapshots, session_ttl, api_key } = options;
        Arc::new(AppState { limits, engine, specs, metrics: Metrics::default(), store, snapshots, session_ttl, api_key, thumbnails: Arc::new(crate::viewer::thumbnail::ThumbnailStore::new()), sessions: RwLock::new(HashMap::new()), closing })
    }

    pub fn begin_shutdown(&self) {
        self.closing.send_replace(true);
    }

    /// Resolves once shutdown has begun.
    pub fn closed(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.closing.subscribe();
        async move {
            let _ = rx.wait_for(|closing| *closing).await;
        }
    }

    pub fn session(&self, id: &str) -> Result<Arc<SessionEntry>, ApiError> {
        self.sessions.read().unwrap_or_else(|e| e.into_inner()).get(id).cloned().ok_or_else(|| ApiError::SessionNotFound(id.to_string()))
    }

    fn entry(&self, session: Session, pending: HashSet<String>) -> Arc<SessionEntry> {
        let applied = session.stats.frames;
        Arc::new(SessionEntry {
            id: session.id.clone(),
            live: Mutex::new(LiveSession { session, pending }),
            // Event ids continue from the stored frames, so Last-Event-ID survives a restart.
            events: EventLog::resume(self.limits.event_buffer, applied),
            snapshot_busy: Arc::new(AtomicBool::new(false)),
        })
    }

    /// Creates a session, in the store first. Blocks on the store's commit: call it from
    /// a blocking context.
    pub fn create_session(&self, config: SessionConfig) -> Result<Arc<SessionEntry>, ApiError> {
        if self.session_count() >= self.limits.max_sessions {
            return Err(ApiError::SessionLimit(self.limits.max_sessions));
        }
        let id = uuid::Uuid::new_v4().simple().to_string();
        let session = Session::new(id.clone(), config);
        self.store.create(&session.store_meta())?;
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        // Checked again under the lock: concurrent creates may have filled the table.
        if sessions.len() >= self.limits.max_sessions {
            drop(sessions);
            let _ = self.store.delete(&id);
            return Err(ApiError::SessionLimit(self.limits.max_sessions));
        }
        let entry = self.entry(session, HashSet::new());
        sessions.insert(id, entry.clone());
        Ok(entry)
    }

    /// Deletes the session from the store, then from memory; queued frames of it still
    /// run but land nowhere visible (their append finds no session). Blocks on the store.
    /// A session only the store has (one that failed to restore) is deleted too.
    pub fn delete_session(&self, id: &str) -> Result<(), ApiError> {
        let stored = self.store.delete(id)?;
        self.thumbnails.remove_session(id);
        if !self.forget(id) && !stored {
            return Err(ApiError::SessionNotFound(id.to_string()));
        }
        Ok(())
    }

    /// Drops the in-memory copy only (the store has already let it go, or still holds it);
    /// false if there was none.
    pub fn forget(&self, id: &str) -> bool {
        let entry = self.sessions.write().unwrap_or_else(|e| e.into_inner()).remove(id);
        entry.map(|e| e.events.close()).is_some()
    }

    /// Loads every stored session into memory (at startup, before serving). Blocks.
    pub fn restore_sessions(&self) -> Result<RestoreReport, StoreError> {
        let (restored, failed) = self.store.restore_all()?;
        let mut report = RestoreReport { failed, ..RestoreReport::default() };
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        for r in restored {
            let id = r.meta.id.clone();
            match Session::restored(r) {
                Ok(session) => {
                    report.sessions += 1;
                    report.frames += session.stats.frames;
                    sessions.insert(id, self.entry(session, HashSet::new()));
                }
                Err(e) => report.failed.push((id, e)),
            }
        }
        Ok(report)
    }

    /// Deletes the sessions idle for longer than the TTL, from the store and memory;
    /// returns their ids. Blocks.
    pub fn expire_idle(&self) -> Result<Vec<String>, StoreError> {
        let Some(ttl) = self.session_ttl else { return Ok(Vec::new()) };
        let cutoff = now_ms().saturating_sub(ttl.as_millis() as u64);
        let gone = self.store.expire(cutoff)?;
        for id in &gone {
            self.forget(id);
        }
        Ok(gone)
    }

    /// All sessions, oldest first.
    pub fn sessions(&self) -> Vec<Arc<SessionEntry>> {
        let mut all: Vec<Arc<SessionEntry>> = self.sessions.read().unwrap_or_else(|e| e.into_inner()).values().cloned().collect();
        all.sort_by_key(|e| (e.lock().session.created_at_ms, e.id.clone()));
        all
    }

    pub fn session_count(&self) -> usize {
        self.sessions.read().unwrap_or_else(|e| e.into_inner()).len()
    }
}
