//! A live session as the service holds it: its graph behind a lock, the ids accepted but
//! not yet applied, its delta log.

use std::collections::HashSet;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, MutexGuard};

use crate::service::events::EventLog;
use crate::service::session::Session;
use crate::store::FenceToken;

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
    /// Shared store: the lease token this copy was loaded under, which its frames are
    /// written with (so a copy dropped and loaded again cannot write as the new one).
    pub fence: Option<FenceToken>,
    /// Woken whenever reserved ids are released ([`SessionEntry::release`]): a re-sent
    /// frame whose first copy is still queued waits on it (`ingest::submit`).
    released: tokio::sync::Notify,
}

impl SessionEntry {
    /// `session` with the ids in `pending` reserved; event ids continue from its frames.
    pub fn new(
        session: Session,
        pending: HashSet<String>,
        event_buffer: usize,
        fence: Option<FenceToken>,
    ) -> SessionEntry {
        let applied = session.stats.frames;
        SessionEntry {
            id: session.id.clone(),
            live: Mutex::new(LiveSession { session, pending }),
            // Event ids continue from the stored frames, so Last-Event-ID survives a restart.
            events: EventLog::resume(event_buffer, applied),
            snapshot_busy: Arc::new(AtomicBool::new(false)),
            fence,
            released: tokio::sync::Notify::new(),
        }
    }

    /// Releases reserved ids (their frames are about to be applied, or were refused) and
    /// wakes the requests waiting for them.
    pub fn release<'a>(&self, live: &mut LiveSession, ids: impl IntoIterator<Item = &'a str>) {
        for id in ids {
            live.pending.remove(id);
        }
        self.released.notify_waiters();
    }

    /// Resolves at the next [`SessionEntry::release`] after this call (even if not yet
    /// polled by then).
    pub fn released(&self) -> tokio::sync::futures::Notified<'_> {
        self.released.notified()
    }

    /// Held briefly (validation of ids, one mapper update); never across an `.await`.
    pub fn lock(&self) -> MutexGuard<'_, LiveSession> {
        self.live.lock().unwrap_or_else(|e| e.into_inner())
    }
}
