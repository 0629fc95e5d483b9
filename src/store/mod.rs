//! Durable sessions. The mapper is deterministic, so a session is stored as its settings
//! plus the ordered log of the [`FrameInput`]s applied to it (model outputs, not images);
//! replaying the log rebuilds the graph exactly. A periodic mapper snapshot bounds the
//! replay: restore = snapshot + the frames after it.
//!
//! - [`SessionStore`]: the interface (so a shared store can serve several replicas);
//! - [`redb_store::RedbStore`]: the default, an embedded ACID database file;
//! - [`memory::MemoryStore`]: the same semantics in memory, for tests and `--data-dir none`;
//! - [`postgres::PostgresStore`]: one PostgreSQL database shared by several replicas, each
//!   session written by the one replica holding its [`Leases`] lease;
//! - [`codec`]: the record layout; [`duration`]: parsing `--session-ttl`.
//!
//! Rules every implementation keeps:
//! - `append` is atomic and durable when it returns: all its frames or none, and a crash
//!   after the return loses nothing. Callers acknowledge a frame only after it.
//! - frames carry their place index (`first_seq`); an append that does not continue the
//!   log exactly is refused, so a frame can never be stored twice or out of order.
//! - the log is kept whole; snapshots only shorten the replay, so a snapshot that cannot be
//!   read (e.g. after a mapper layout change) costs time, not data.
//! - each frame's JPEG preview (for the web viewer) is kept beside the log by place index,
//!   read one at a time and deleted with the session; it is an extra, so a preview that
//!   cannot be kept never fails its frame (the viewer draws a placeholder).

pub mod codec;
pub mod duration;
pub mod memory;
pub mod postgres;
pub mod redb_store;

use serde::{Deserialize, Serialize};

use crate::graph::mapper::{FrameInput, Mapper, MapperConfig};

pub use memory::MemoryStore;
pub use postgres::PostgresStore;
pub use redb_store::RedbStore;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database itself failed (I/O, full disk, a file another process holds).
    #[error("session store: {0}")]
    Database(String),
    #[error("session store: cannot encode {what}: {detail}")]
    Encode { what: &'static str, detail: String },
    /// The database file exists but is not a database this build can open (zero-length,
    /// truncated, damaged, another format). It is left as it is.
    #[error(
        "session store {path} is not a valid database ({detail}); it was left unchanged: move it away to start with an empty store, or restore a backup"
    )]
    InvalidFile { path: String, detail: String },
    #[error("session store: {what} is corrupt: {detail}")]
    Corrupt { what: &'static str, detail: String },
    #[error("session store: session {0:?} not found")]
    SessionNotFound(String),
    #[error("session store: session {0:?} already exists")]
    SessionExists(String),
    /// The append does not continue the stored log (a lost or repeated write upstream).
    #[error(
        "session store: session {session:?} has {stored} frames stored; an append at {first_seq} does not continue it"
    )]
    OutOfOrder { session: String, stored: u64, first_seq: u64 },
    /// A shared store: another replica has taken the session's lease over, so this one may
    /// no longer write it (fencing); nothing of the write was stored.
    #[error(
        "session store: this replica no longer holds the lease of session {0:?} (another replica took it over); retry"
    )]
    LeaseLost(String),
    /// Replaying the stored frames failed, so the stored session cannot be rebuilt.
    #[error("session store: session {session:?} cannot be replayed at frame {seq}: {detail}")]
    Replay { session: String, seq: u64, detail: String },
}

/// What a session was created with. `settings` is the session layer's own configuration
/// (JSON), opaque here so this layer knows only the graph below it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionMeta {
    pub id: String,
    pub mapper: MapperConfig,
    pub settings: String,
    /// Unix milliseconds.
    pub created_at_ms: u64,
}

/// One line of [`SessionStore::list`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionSummary {
    pub id: String,
    pub frames: u64,
    pub created_at_ms: u64,
    /// Creation or the last append, Unix milliseconds; the TTL counts from it.
    pub last_active_ms: u64,
}

/// The mapper after its first `frames` frames.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Snapshot {
    pub frames: u64,
    pub mapper: Mapper,
}

/// Everything needed to continue a session: [`StoredSession::restore`] rebuilds its mapper.
#[derive(Clone, Debug)]
pub struct StoredSession {
    pub meta: SessionMeta,
    pub frames: u64,
    pub last_active_ms: u64,
    pub snapshot: Option<Snapshot>,
    /// The frames after the snapshot (all of them without one), in apply order.
    pub tail: Vec<FrameInput>,
}

impl StoredSession {
    /// The mapper exactly as it was after the last stored frame.
    pub fn restore(self) -> Result<Mapper, StoreError> {
        let id = self.meta.id;
        let (start, mut mapper) = match self.snapshot {
            Some(s) => (s.frames, s.mapper),
            None => (0, Mapper::new(self.meta.mapper)),
        };
        if mapper.config() != self.meta.mapper || mapper.places().len() as u64 != start {
            return Err(StoreError::Replay {
                session: id,
                seq: start,
                detail: "the snapshot does not match the session".into(),
            });
        }
        for (seq, frame) in (start..).zip(self.tail) {
            mapper.update(frame).map_err(|e| StoreError::Replay { session: id.clone(), seq, detail: e.to_string() })?;
        }
        let rebuilt = mapper.places().len() as u64;
        if rebuilt != self.frames {
            return Err(StoreError::Replay {
                session: id,
                seq: rebuilt,
                detail: format!("{} frames are recorded but {rebuilt} could be read", self.frames),
            });
        }
        Ok(mapper)
    }
}

/// A restored session, ready to continue.
#[derive(Debug)]
pub struct RestoredSession {
    pub meta: SessionMeta,
    pub last_active_ms: u64,
    pub mapper: Mapper,
}

/// One session's part of [`SessionStore::append_many`]: what
/// [`SessionStore::append_with_thumbnails`] takes.
#[derive(Clone, Copy, Debug)]
pub struct Append<'a> {
    pub id: &'a str,
    pub first_seq: u64,
    pub frames: &'a [FrameInput],
    pub thumbnails: &'a [Option<&'a [u8]>],
    pub now_ms: u64,
}

/// A stored session that could not be rebuilt, and why.
pub type FailedRestore = (String, StoreError);

/// Durable session storage. Methods block (disk I/O, fsync): call them from a blocking
/// context (the engine thread, `spawn_blocking`), never directly on the async runtime.
pub trait SessionStore: Send + Sync + 'static {
    /// Records a new, empty session.
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError>;

    /// Appends `frames` as place indices `first_seq..`, atomically and durably, and marks
    /// the session active at `now_ms`. `first_seq` must equal the stored frame count.
    fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError>;

    /// Replaces the session's meta (its id must stay): settings recorded after creation,
    /// such as the model identity of a session created while the model was loading.
    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError>;

    /// Stores `mapper` as the session's snapshot: it must be the state after the first
    /// `mapper.places().len()` stored frames (more than are stored is refused). A snapshot
    /// not newer than the current one is ignored, so snapshots may be written in the
    /// background and finish in any order.
    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError>;

    /// The stored session, or None if there is none with this id.
    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError>;

    /// Every stored session, oldest first.
    fn list(&self) -> Result<Vec<SessionSummary>, StoreError>;

    /// Deletes the session with its log and snapshot; false if there was none.
    fn delete(&self, id: &str) -> Result<bool, StoreError>;

    /// Deletes the sessions last active before `idle_before_ms`; returns their ids.
    fn expire(&self, idle_before_ms: u64) -> Result<Vec<String>, StoreError> {
        let mut gone = Vec::new();
        for s in self.list()? {
            if s.last_active_ms < idle_before_ms && self.delete(&s.id)? {
                gone.push(s.id);
            }
        }
        Ok(gone)
    }

    /// [`SessionStore::append`] plus each frame's JPEG preview for the web viewer
    /// (`thumbnails[k]` is `frames[k]`'s; None: it has none). A preview is an extra: the
    /// default appends, then stores the previews separately and only logs if that fails;
    /// stores that can write both in the append's transaction do so.
    fn append_with_thumbnails(
        &self,
        id: &str,
        first_seq: u64,
        frames: &[FrameInput],
        thumbnails: &[Option<&[u8]>],
        now_ms: u64,
    ) -> Result<(), StoreError> {
        self.append(id, first_seq, frames, now_ms)?;
        let previews: Vec<(u64, &[u8])> =
            (first_seq..).zip(thumbnails).filter_map(|(seq, t)| t.map(|jpeg| (seq, jpeg))).collect();
        if let Err(e) = self.put_thumbnails(id, &previews) {
            tracing::warn!(session = id, error = %e, "storing frame thumbnails failed; the viewer shows placeholders");
        }
        Ok(())
    }

    /// The appends of several sessions at once (one model batch), one result each, in
    /// order. Each keeps [`SessionStore::append_with_thumbnails`]'s rules: all its frames or
    /// none, and one that does not continue its log (or whose session is gone) fails alone;
    /// a session listed twice continues with its first append. Durable when it returns.
    /// The default appends one by one; stores that can commit them all in one transaction
    /// (one fsync for the batch) do so.
    fn append_many(&self, appends: &[Append<'_>]) -> Vec<Result<(), StoreError>> {
        appends
            .iter()
            .map(|a| self.append_with_thumbnails(a.id, a.first_seq, a.frames, a.thumbnails, a.now_ms))
            .collect()
    }

    /// Stores JPEG previews of stored frames by place index (deleted with the session).
    /// The default keeps none.
    fn put_thumbnails(&self, id: &str, thumbnails: &[(u64, &[u8])]) -> Result<(), StoreError> {
        let _ = (id, thumbnails);
        Ok(())
    }

    /// The stored preview of the session's place `seq`, if it has one.
    fn thumbnail(&self, id: &str, seq: u64) -> Result<Option<Vec<u8>>, StoreError> {
        let _ = (id, seq);
        Ok(None)
    }

    /// Sessions whose stored row cannot be read at all (ids with why); [`SessionStore::list`]
    /// leaves them out.
    fn list_unreadable(&self) -> Result<Vec<FailedRestore>, StoreError> {
        Ok(Vec::new())
    }

    /// Loads and replays every stored session. One that cannot be read or rebuilt is
    /// reported and left in the store (for inspection), so it does not keep the others
    /// from starting.
    fn restore_all(&self) -> Result<(Vec<RestoredSession>, Vec<FailedRestore>), StoreError> {
        restore_each(self)
    }

    /// The sessions the last [`SessionStore::restore_all`] could not rebuild, with why, until
    /// they are deleted (for listing them next to the served ones).
    fn failed_sessions(&self) -> Vec<(String, String)> {
        Vec::new()
    }

    /// Session ownership, for a store that several replicas share; None for a store that
    /// one process owns whole (every session it holds is this process's).
    fn leases(&self) -> Option<&dyn Leases> {
        None
    }
}

/// Who may write a session of a shared store: the replica holding its lease. A lease
/// expires unless renewed and carries a fencing token that grows with each new holder;
/// every write checks the writer's token in its own transaction, so a replica that lost
/// the lease (paused, cut off) can never write again, even if it does not know yet.
pub trait Leases: Send + Sync {
    /// Takes the session's lease if it is free, expired or already this replica's.
    fn claim(&self, id: &str) -> Result<Claim, StoreError>;
    /// Extends every lease this replica holds; returns the sessions whose lease it lost.
    fn renew(&self) -> Result<Vec<String>, StoreError>;
    /// Lets the session's lease go (it expires at once), so another replica may take it.
    fn release(&self, id: &str) -> Result<(), StoreError>;
    /// [`Leases::release`] of every lease held: at graceful shutdown.
    fn release_all(&self) -> Result<(), StoreError>;
    /// How long a lease lasts unless renewed.
    fn ttl(&self) -> std::time::Duration;
    /// Sets the address other replicas forward this one's sessions to (known once bound).
    fn advertise(&self, url: &str);
}

/// What [`Leases::claim`] found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Claim {
    /// This replica holds the lease now (restore the session from the store).
    Acquired,
    /// A live replica holds it: its address, and how long its lease still runs.
    HeldElsewhere { owner_url: String, expires_in_ms: u64 },
    /// There is no such session.
    Missing,
}

/// [`SessionStore::restore_all`]'s default: each session on its own, so one corrupt record
/// costs only its session.
pub fn restore_each<S: SessionStore + ?Sized>(
    store: &S,
) -> Result<(Vec<RestoredSession>, Vec<FailedRestore>), StoreError> {
    let mut restored = Vec::new();
    let mut failed = store.list_unreadable()?;
    for summary in store.list()? {
        let stored = match store.load(&summary.id) {
            Ok(Some(stored)) => stored,
            Ok(None) => continue,
            // The database itself failing is not this session's fault: stop.
            Err(e @ StoreError::Database(_)) => return Err(e),
            Err(e) => {
                failed.push((summary.id, e));
                continue;
            }
        };
        let (meta, last_active_ms) = (stored.meta.clone(), stored.last_active_ms);
        match stored.restore() {
            Ok(mapper) => restored.push(RestoredSession { meta, last_active_ms, mapper }),
            Err(e) => failed.push((summary.id, e)),
        }
    }
    Ok((restored, failed))
}

/// When to write a snapshot: each time the frame count crosses a multiple of `every`
/// (0 = never), so a restore replays fewer than `every` frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SnapshotPolicy {
    pub every: u64,
}

impl SnapshotPolicy {
    pub fn due(&self, frames_before: u64, frames_after: u64) -> bool {
        self.every > 0 && frames_before / self.every != frames_after / self.every
    }
}

impl Default for SnapshotPolicy {
    /// Measured (see the store benchmark in tests/store_durability.rs): at 256 a 7,200-frame
    /// session with 1024-d vectors restores in well under a second of replay.
    fn default() -> Self {
        SnapshotPolicy { every: 256 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_is_due_when_a_multiple_is_crossed() {
        let p = SnapshotPolicy { every: 4 };
        assert!(!p.due(0, 3));
        assert!(p.due(3, 4));
        assert!(p.due(2, 9));
        assert!(!p.due(4, 7));
        assert!(!SnapshotPolicy { every: 0 }.due(0, 1000));
    }
}
