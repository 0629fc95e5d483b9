//! Shared server state: limits, the engine, the live sessions.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};

use crate::engine::Engine;
use crate::server::config::Limits;
use crate::server::error::ApiError;
use crate::server::events::EventLog;
use crate::server::metrics::Metrics;
use crate::session::{Session, SessionConfig};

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

pub struct AppState {
    pub limits: Limits,
    pub engine: Arc<Engine>,
    pub specs: ModelSpecs,
    pub metrics: Metrics,
    sessions: RwLock<HashMap<String, Arc<SessionEntry>>>,
    /// Set when shutdown begins, so endless responses (SSE, open uploads) wind down and
    /// graceful shutdown can complete.
    closing: tokio::sync::watch::Sender<bool>,
}

pub type SharedState = Arc<AppState>;

impl AppState {
    pub fn new(limits: Limits, engine: Arc<Engine>, specs: ModelSpecs) -> SharedState {
        let (closing, _) = tokio::sync::watch::channel(false);
        Arc::new(AppState { limits, engine, specs, metrics: Metrics::default(), sessions: RwLock::new(HashMap::new()), closing })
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

    pub fn create_session(&self, config: SessionConfig) -> Result<Arc<SessionEntry>, ApiError> {
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        if sessions.len() >= self.limits.max_sessions {
            return Err(ApiError::SessionLimit(self.limits.max_sessions));
        }
        let id = uuid::Uuid::new_v4().simple().to_string();
        let entry = Arc::new(SessionEntry {
            id: id.clone(),
            live: Mutex::new(LiveSession { session: Session::new(id.clone(), config), pending: HashSet::new() }),
            events: EventLog::new(self.limits.event_buffer),
        });
        sessions.insert(id, entry.clone());
        Ok(entry)
    }

    /// Removes the session; queued frames of it still run but land nowhere visible.
    pub fn delete_session(&self, id: &str) -> Result<(), ApiError> {
        let entry = self.sessions.write().unwrap_or_else(|e| e.into_inner()).remove(id).ok_or_else(|| ApiError::SessionNotFound(id.to_string()))?;
        entry.events.close();
        Ok(())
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
