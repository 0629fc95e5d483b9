//! The session registry: the live sessions, the engine that embeds their frames and the
//! store behind them, with their lifecycle (create, delete, restore, expire).
//!
//! The store is the truth: a session is created, extended and deleted there first, and the
//! in-memory copy follows only once the store has committed.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use crate::engine::{DetectorStatus, Engine, QueueRoom, SubmitError};
use crate::model::detector::DetectorSettings;
use crate::model::embedder::Mode;
use crate::model::embedder::ModelIdentity;
use crate::model::preprocess::BoxSource;
use crate::service::admission::Admission;
use crate::service::applier::{Applier, ApplyContext, CommitStats};
pub use crate::service::entry::{LiveSession, SessionEntry};
use crate::service::error::ServiceError;
use crate::service::limits::Limits;
use crate::service::session::{now_ms, Session, SessionConfig};
use crate::store::{keys, Claim, MemoryStore, RestoredSession, SessionStore, SnapshotPolicy, StoreError};

/// How sessions are kept.
pub struct ServiceOptions {
    pub store: Arc<dyn SessionStore>,
    pub snapshots: SnapshotPolicy,
    /// Idle sessions older than this are deleted; None keeps them.
    pub session_ttl: Option<Duration>,
}

impl Default for ServiceOptions {
    /// In memory, no expiry: what in-process tests want.
    fn default() -> Self {
        ServiceOptions { store: Arc::new(MemoryStore::new()), snapshots: SnapshotPolicy::default(), session_ttl: None }
    }
}

/// What [`Service::restore_sessions`] found.
#[derive(Debug, Default)]
pub struct RestoreReport {
    pub sessions: usize,
    pub frames: u64,
    /// Sessions that could not be rebuilt (left in the store, not served).
    pub failed: Vec<(String, StoreError)>,
}

/// A stored session that is not served because its stored data is damaged (quarantined):
/// listed with why, its routes answer [`ServiceError::SessionCorrupt`], and it stays in the
/// store until deleted.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DamagedSession {
    /// The session id, or `key:<hex>` for a stored key that names no session.
    pub id: String,
    /// What is damaged.
    pub damage: String,
    /// The stored key's bytes in hex, when they are no session id.
    pub key_hex: Option<String>,
}

impl DamagedSession {
    fn new(id: &str, error: &StoreError) -> DamagedSession {
        DamagedSession { id: id.to_string(), damage: error.to_string(), key_hex: keys::raw_key_of(id).map(hex::encode) }
    }
}

/// Whether a store error says the session's own stored data is damaged (rather than the
/// database being unreachable, or the session being absent).
fn is_damage(e: &StoreError) -> bool {
    matches!(e, StoreError::Corrupt { .. } | StoreError::Replay { .. } | StoreError::InvalidFile { .. })
}

/// Where a request for a session is to be served ([`Service::locate`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Located {
    /// Here: the session is in memory (taken over from the store if it had to be).
    Local,
    /// By the replica at `owner_url`, which holds its lease for `expires_in_ms` more.
    Remote { owner_url: String, expires_in_ms: u64 },
    /// Nowhere: the route answers as for any unknown session.
    Missing,
}

/// A session as a client asks for it; unset fields take the server's defaults.
#[derive(Clone, Debug, Default)]
pub struct NewSession {
    pub mode: Option<Mode>,
    pub pp_threshold: Option<f32>,
    pub object_threshold: Option<f32>,
    pub box_source: Option<BoxSource>,
    /// Model boxes: the detector finds each frame's boxes; unset fields take the server's.
    pub detector: Option<DetectorRequest>,
}

/// A session's detector settings as asked for.
#[derive(Clone, Debug, Default)]
pub struct DetectorRequest {
    pub prompt: Option<String>,
    pub box_threshold: Option<f32>,
    pub text_threshold: Option<f32>,
}

fn check_threshold(name: &str, v: f32) -> Result<f32, ServiceError> {
    if v.is_finite() && (-1.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(ServiceError::InvalidConfig(format!("{name} {v} must be a cosine similarity in [-1, 1]")))
    }
}

/// The only door from HTTP to the engine and the store: no public fields; outside the
/// service layer its parts are read through accessors (for reporting) and changed through
/// its methods.
pub struct Service {
    pub(in crate::service) limits: Limits,
    pub(in crate::service) engine: Arc<Engine>,
    pub(in crate::service) store: Arc<dyn SessionStore>,
    pub(in crate::service) snapshots: SnapshotPolicy,
    pub(in crate::service) session_ttl: Option<Duration>,
    /// Frames applied since start, all sessions.
    pub(in crate::service) frames_applied: AtomicU64,
    /// Bounds on decoding uploads (frames per request, decodes at once).
    pub(in crate::service) admission: Admission,
    /// Stores and applies each model batch's results (on the engine's completing thread).
    pub(crate) applier: Applier,
    sessions: RwLock<HashMap<String, Arc<SessionEntry>>>,
    /// Stored sessions found damaged (at restore, or when taken over from a shared store):
    /// not served, listed, answered `session_corrupt`.
    quarantine: RwLock<BTreeMap<String, DamagedSession>>,
    /// Held while a session is taken over from a shared store, so two requests for it do
    /// not both restore it.
    claiming: Mutex<()>,
    /// Set when shutdown begins, so endless responses (SSE, open uploads) wind down and
    /// graceful shutdown can complete.
    closing: tokio::sync::watch::Sender<bool>,
}

impl Service {
    pub fn new(limits: Limits, engine: Arc<Engine>, options: ServiceOptions) -> Arc<Service> {
        let (closing, _) = tokio::sync::watch::channel(false);
        let ServiceOptions { store, snapshots, session_ttl } = options;
        let hook_engine = engine.clone();
        let service = Arc::new(Service {
            limits,
            engine,
            store,
            snapshots,
            session_ttl,
            frames_applied: AtomicU64::new(0),
            admission: Admission::per_core(),
            applier: Applier::default(),
            sessions: RwLock::new(HashMap::new()),
            quarantine: RwLock::new(BTreeMap::new()),
            claiming: Mutex::new(()),
            closing,
        });
        // Weak: the engine may outlive the service (and must not keep it alive).
        let weak = Arc::downgrade(&service);
        hook_engine.on_batch_done(move || {
            if let Some(service) = weak.upgrade() {
                service.flush_batch();
            }
        });
        service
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

    /// The request and session limits it enforces.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Frames applied since start, all sessions.
    pub fn frames_applied(&self) -> u64 {
        self.frames_applied.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The model engine, for reporting (status, configuration, statistics).
    pub fn engine(&self) -> &Arc<Engine> {
        &self.engine
    }

    /// The session store, for reporting and reading (leases, previews).
    pub fn store(&self) -> &Arc<dyn SessionStore> {
        &self.store
    }

    /// Whether sessions live in a store shared by several replicas (each served by the one
    /// holding its lease).
    pub fn is_shared(&self) -> bool {
        self.store.leases().is_some()
    }

    /// [`ServiceError::NotReady`] until the model is loaded and warmed up.
    pub fn require_model(&self) -> Result<(), ServiceError> {
        match self.engine.model_info() {
            Some(_) => Ok(()),
            None => Err(SubmitError::NotReady.into()),
        }
    }

    /// Waits for room for `frames` frames in the model queue and reserves it (streams; a
    /// single request is refused at once instead, see `ingest::shed_when_full`).
    pub async fn queue_room(&self, frames: usize) -> Result<QueueRoom, ServiceError> {
        Ok(self.engine.queue_room(frames).await?)
    }

    /// The live session `id`; a damaged one is [`ServiceError::SessionCorrupt`].
    pub fn session(&self, id: &str) -> Result<Arc<SessionEntry>, ServiceError> {
        if let Some(entry) = self.sessions.read().unwrap_or_else(|e| e.into_inner()).get(id) {
            return Ok(entry.clone());
        }
        match self.quarantine.read().unwrap_or_else(|e| e.into_inner()).get(id) {
            Some(d) => Err(ServiceError::SessionCorrupt { session: d.id.clone(), damage: d.damage.clone() }),
            None => Err(ServiceError::SessionNotFound(id.to_string())),
        }
    }

    /// Quarantines the stored session `id` (its data is damaged): logged, listed, counted.
    fn quarantine(&self, id: &str, error: &StoreError) {
        let damaged = DamagedSession::new(id, error);
        tracing::warn!(
            session = %id,
            damage = %damaged.damage,
            "stored session is damaged: quarantined (listed, not served; its routes answer 500 session_corrupt); `msg-server store check` reports it, `--export` and `--drop-damaged` keep the rest"
        );
        self.quarantine.write().unwrap_or_else(|e| e.into_inner()).insert(id.to_string(), damaged);
    }

    fn is_quarantined(&self, id: &str) -> bool {
        self.quarantine.read().unwrap_or_else(|e| e.into_inner()).contains_key(id)
    }

    /// The quarantined sessions, by id.
    pub fn damaged_sessions(&self) -> Vec<DamagedSession> {
        self.quarantine.read().unwrap_or_else(|e| e.into_inner()).values().cloned().collect()
    }

    pub fn damaged_count(&self) -> usize {
        self.quarantine.read().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// A copy of `session` to serve, with a shared store under the lease token held now.
    fn entry(&self, session: Session, pending: HashSet<String>) -> Arc<SessionEntry> {
        let fence = self.store.leases().and_then(|l| l.token(&session.id));
        Arc::new(SessionEntry::new(session, pending, self.limits.event_buffer, fence))
    }

    /// The settings a session gets for `req`: the server's mode (another is refused),
    /// thresholds in [-1, 1].
    pub fn session_config(&self, req: NewSession) -> Result<SessionConfig, ServiceError> {
        let server_mode = self.limits.mode;
        if let Some(requested) = req.mode {
            if requested != server_mode {
                return Err(ServiceError::ModeMismatch {
                    server: server_mode.to_string(),
                    requested: requested.to_string(),
                });
            }
        }
        Ok(SessionConfig {
            mode: server_mode,
            pp_threshold: check_threshold("pp_threshold", req.pp_threshold.unwrap_or(self.limits.pp_threshold))?,
            object_threshold: check_threshold(
                "object_threshold",
                req.object_threshold.unwrap_or(self.limits.object_threshold),
            )?,
            box_source: req.box_source.unwrap_or(BoxSource::Detector),
            detector: req.detector.map(|d| self.detector_settings(d)).transpose()?,
            // While the model loads, the first frame records it.
            model: self.engine.model_info().map(|m| m.identity.clone()),
        })
    }

    /// The settings of a model-boxes session, checked against the loaded detector's
    /// tokenizer (empty prompt, over 256 tokens, thresholds outside (0, 1) are refused).
    fn detector_settings(&self, req: DetectorRequest) -> Result<DetectorSettings, ServiceError> {
        let defaults = &self.limits.detector;
        let settings = DetectorSettings {
            prompt: req.prompt.unwrap_or_else(|| defaults.prompt.clone()),
            box_threshold: req.box_threshold.unwrap_or(defaults.box_threshold),
            text_threshold: req.text_threshold.unwrap_or(defaults.text_threshold),
        };
        match self.engine.detector_status() {
            DetectorStatus::Ready => {}
            DetectorStatus::Loading => return Err(ServiceError::NotReady("the detector is loading".into())),
            DetectorStatus::Off => return Err(ServiceError::DetectorUnavailable("started with --detector off".into())),
            DetectorStatus::Failed(why) => {
                return Err(ServiceError::DetectorUnavailable(format!("it failed to load: {why}")))
            }
        }
        let detector =
            self.engine.detector().ok_or_else(|| ServiceError::NotReady("the detector is loading".into()))?;
        detector.phrases(&settings).map_err(|e| ServiceError::InvalidConfig(format!("detector: {e}")))?;
        Ok(settings)
    }

    /// Creates a session, in the store first. Blocks on the store's commit: call it from
    /// a blocking context.
    pub fn create_session(&self, config: SessionConfig) -> Result<Arc<SessionEntry>, ServiceError> {
        if self.session_count() >= self.limits.max_sessions {
            return Err(ServiceError::SessionLimit(self.limits.max_sessions));
        }
        let id = uuid::Uuid::new_v4().simple().to_string();
        let session = Session::new(id.clone(), config);
        self.store.create(&session.store_meta())?;
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        // Checked again under the lock: concurrent creates may have filled the table.
        if sessions.len() >= self.limits.max_sessions {
            drop(sessions);
            let _ = self.store.delete(&id);
            return Err(ServiceError::SessionLimit(self.limits.max_sessions));
        }
        let entry = self.entry(session, HashSet::new());
        sessions.insert(id, entry.clone());
        Ok(entry)
    }

    /// Deletes the session from the store, then from memory; queued frames of it still
    /// run but land nowhere visible (their append finds no session). Blocks on the store.
    /// A session only the store has (a damaged one, quarantined) is deleted too.
    pub fn delete_session(&self, id: &str) -> Result<(), ServiceError> {
        let stored = self.store.delete(id)?;
        let damaged = self.quarantine.write().unwrap_or_else(|e| e.into_inner()).remove(id).is_some();
        if !self.forget(id) && !stored && !damaged {
            return Err(ServiceError::SessionNotFound(id.to_string()));
        }
        Ok(())
    }

    /// Drops the in-memory copy (the store has already let the session go, or still holds
    /// it); false if there was no copy.
    pub fn forget(&self, id: &str) -> bool {
        let entry = self.sessions.write().unwrap_or_else(|e| e.into_inner()).remove(id);
        entry.map(|e| e.events.close()).is_some()
    }

    /// Drops `copy` if it is still the one served; a newer copy of the session (loaded
    /// again meanwhile) stays. False if `copy` was not served.
    pub fn forget_copy(&self, copy: &SessionEntry) -> bool {
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        if !sessions.get(&copy.id).is_some_and(|e| std::ptr::eq(Arc::as_ptr(e), copy)) {
            return false;
        }
        sessions.remove(&copy.id).map(|e| e.events.close()).is_some()
    }

    /// Where `id` is served. With a shared store, a session not in memory is taken over
    /// when its lease is free or expired (restored from the store, so it continues exactly
    /// where its last owner committed), and otherwise belongs to the replica holding it.
    /// Without one, every session this process has is in memory. Blocks on the store.
    pub fn locate(&self, id: &str) -> Result<Located, ServiceError> {
        // A damaged session this replica found keeps its lease here: its routes answer
        // `session_corrupt` here (and DELETE works), wherever the request arrived.
        let known = |svc: &Service| {
            svc.sessions.read().unwrap_or_else(|e| e.into_inner()).contains_key(id) || svc.is_quarantined(id)
        };
        let Some(leases) = self.store.leases() else {
            return Ok(if known(self) { Located::Local } else { Located::Missing });
        };
        if known(self) && (self.is_quarantined(id) || leases.holds(id)) {
            return Ok(Located::Local);
        }
        let _one_at_a_time = self.claiming.lock().unwrap_or_else(|e| e.into_inner());
        if known(self) {
            if self.is_quarantined(id) || leases.holds(id) {
                return Ok(Located::Local);
            }
            // Renewals have failed (or hung) for the lease's lifetime: another replica may
            // have taken the session over and moved it on, so this copy is not served. It
            // is claimed again below, which restores it from the store if the lease is free.
            tracing::warn!(
                session = id,
                "lease may have run out (renewals failing); dropping this copy and claiming the session again"
            );
            self.forget(id);
        }
        match leases.claim(id)? {
            Claim::Missing => Ok(Located::Missing),
            Claim::HeldElsewhere { owner_url, expires_in_ms } => Ok(Located::Remote { owner_url, expires_in_ms }),
            Claim::Acquired => {
                let started = std::time::Instant::now();
                let adopted = self.adopt(id);
                if let Err(ServiceError::Store(e)) = &adopted {
                    if is_damage(e) {
                        // Held, not released: another replica would only find the same damage.
                        self.quarantine(id, e);
                        return Ok(Located::Local);
                    }
                }
                if adopted.is_err() {
                    // Not served here after all: let another replica (or a retry) take it.
                    if let Err(e) = leases.release(id) {
                        tracing::warn!(session = id, error = %e, "releasing a lease failed; it expires by itself");
                    }
                }
                let frames = adopted?;
                tracing::info!(
                    session = id,
                    frames,
                    ms = started.elapsed().as_millis() as u64,
                    "session taken over from the store"
                );
                Ok(Located::Local)
            }
        }
    }

    /// Restores `id` from the store into memory (this replica holds its lease); its frames.
    fn adopt(&self, id: &str) -> Result<u64, ServiceError> {
        let stored = self.store.load(id)?.ok_or_else(|| ServiceError::SessionNotFound(id.to_string()))?;
        let (meta, last_active_ms) = (stored.meta.clone(), stored.last_active_ms);
        let session = Session::restored(RestoredSession { meta, last_active_ms, mapper: stored.restore()? })?;
        let frames = session.stats.frames;
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        if sessions.len() >= self.limits.max_sessions {
            return Err(ServiceError::SessionLimit(self.limits.max_sessions));
        }
        sessions.insert(id.to_string(), self.entry(session, HashSet::new()));
        Ok(frames)
    }

    /// With a shared store: renews this replica's leases every third of their lifetime
    /// until shutdown, and drops the sessions whose lease was lost (another replica has
    /// taken them over; this copy may be behind). Returns at once without one.
    pub async fn renew_leases(self: Arc<Self>) {
        let Some(ttl) = self.store.leases().map(|l| l.ttl()) else { return };
        let period = (ttl / 3).max(Duration::from_millis(50));
        self.every(period, "lease renewal", |svc| svc.store.leases().map(|l| l.renew()), |svc, renewed| match renewed {
            Some(Ok(lost)) => {
                for id in lost {
                    tracing::warn!(session = %id, "lease lost (another replica took the session over); dropped here");
                    svc.forget(&id);
                }
            }
            Some(Err(e)) => tracing::error!(error = %e, "renewing session leases failed"),
            None => {}
        })
        .await
    }

    /// Runs `work` on a blocking thread every `period` until shutdown and hands each result
    /// to `done` (on the async side); a panicking run is logged as `what` and the loop goes on.
    async fn every<T: Send + 'static>(
        self: Arc<Self>,
        period: Duration,
        what: &'static str,
        work: impl Fn(&Service) -> T + Send + Sync + Clone + 'static,
        done: impl Fn(&Service, T),
    ) {
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let closed = self.closed();
        tokio::pin!(closed);
        loop {
            tokio::select! {
                _ = &mut closed => return,
                _ = tick.tick() => {}
            }
            let (svc, work) = (self.clone(), work.clone());
            match tokio::task::spawn_blocking(move || work(&svc)).await {
                Ok(out) => done(&self, out),
                Err(e) => tracing::error!(error = %e, task = what, "periodic task failed"),
            }
        }
    }

    /// Lets every lease go (graceful shutdown), so other replicas take the sessions over
    /// at once instead of after the lease expires. Blocks.
    pub fn release_leases(&self) {
        if let Some(leases) = self.store.leases() {
            match leases.release_all() {
                Ok(()) => tracing::info!("session leases released"),
                Err(e) => tracing::warn!(error = %e, "releasing session leases failed; they expire by themselves"),
            }
        }
    }

    /// Loads every stored session into memory (at startup, before serving). Blocks.
    /// A session that cannot be read or rebuilt is quarantined (listed, not served).
    pub fn restore_sessions(&self) -> Result<RestoreReport, StoreError> {
        let (restored, failed) = self.store.restore_all()?;
        let mut report = RestoreReport { failed, ..RestoreReport::default() };
        {
            let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
            for r in restored {
                let id = r.meta.id.clone();
                match Session::restored(r) {
                    Ok(session) => {
                        report.sessions += 1;
                        report.frames += session.stats.frames;
                        self.quarantine.write().unwrap_or_else(|e| e.into_inner()).remove(&id);
                        sessions.insert(id, self.entry(session, HashSet::new()));
                    }
                    Err(e) => report.failed.push((id, e)),
                }
            }
        }
        for (id, e) in &report.failed {
            self.quarantine(id, e);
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

    /// Drops expired sessions, then loads the rest: at start, before the listener opens, so
    /// a client that retries after a restart finds its session, never a 404.
    pub async fn restore_at_start(self: &Arc<Self>) -> anyhow::Result<()> {
        use anyhow::Context;
        let started = std::time::Instant::now();
        let svc = self.clone();
        let (expired, report) = tokio::task::spawn_blocking(move || -> Result<_, StoreError> {
            Ok((svc.expire_idle()?, svc.restore_sessions()?))
        })
        .await
        .context("restore task")?
        .context("restoring sessions")?;
        tracing::info!(
            sessions = report.sessions,
            frames = report.frames,
            expired = expired.len(),
            damaged = report.failed.len(),
            ms = started.elapsed().as_millis() as u64,
            "sessions restored"
        );
        Ok(())
    }

    /// Every so often (a quarter of the TTL, between 1 s and 1 min), deletes idle sessions,
    /// until shutdown. Returns at once without a TTL.
    pub async fn expire_idle_sessions(self: Arc<Self>) {
        let Some(ttl) = self.session_ttl else { return };
        let period = (ttl / 4).clamp(Duration::from_secs(1), Duration::from_secs(60));
        self.every(period, "session expiry", Service::expire_idle, |_, expired| match expired {
            Ok(gone) if !gone.is_empty() => tracing::info!(sessions = ?gone, "idle sessions expired"),
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "expiring idle sessions failed"),
        })
        .await
    }

    /// All sessions, oldest first.
    pub fn sessions(&self) -> Vec<Arc<SessionEntry>> {
        let mut all: Vec<Arc<SessionEntry>> =
            self.sessions.read().unwrap_or_else(|e| e.into_inner()).values().cloned().collect();
        all.sort_by_key(|e| (e.lock().session.created_at_ms, e.id.clone()));
        all
    }

    /// Logs each session whose vectors come from another model than `server` (once the
    /// model is loaded; sessions are restored before). Returns their ids.
    pub fn report_model_mismatches(&self, server: &ModelIdentity) -> Vec<String> {
        let sessions = self.sessions.read().unwrap_or_else(|e| e.into_inner());
        let mut ids: Vec<String> = sessions
            .values()
            .filter_map(|entry| match entry.lock().session.config.check_model(&entry.id, server) {
                Ok(()) => None,
                Err(e) => {
                    tracing::warn!(session = %entry.id, error = %e, "session made with another model: its graph is served read-only, its frames get 409 model_mismatch");
                    Some(entry.id.clone())
                }
            })
            .collect();
        ids.sort();
        ids
    }

    pub fn session_count(&self) -> usize {
        self.sessions.read().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// The group commits so far.
    pub fn commits(&self) -> &CommitStats {
        self.applier.commits()
    }

    /// The batch hook: stores and applies the batch's parked results.
    fn flush_batch(&self) {
        let forget = |copy: &SessionEntry| self.forget_copy(copy);
        self.applier.flush(&ApplyContext {
            store: &self.store,
            snapshots: self.snapshots,
            engine: &self.engine,
            frames_applied: &self.frames_applied,
            forget: &forget,
        });
    }
}
