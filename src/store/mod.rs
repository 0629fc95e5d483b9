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
//! - [`codec`]: the record layout; [`keys`]: the key layout; [`duration`]: parsing
//!   `--session-ttl`; [`guard`]: panics of the database engine on damaged pages as errors.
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
//! - no stored bytes can panic the process: every decode of a key, row or record returns a
//!   typed error, and a session that cannot be read is reported on its own
//!   ([`SessionStore::restore_all`], [`check_sessions`]) while the others are served.

pub mod codec;
pub mod duration;
pub mod guard;
pub mod keys;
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
    /// The server refuses to start on it (one damaged session never stops it; a file the
    /// database engine cannot open at all does).
    #[error(
        "session store {path} is not a valid database ({detail}); it was left unchanged: restore a backup, or move it away to start with an empty store (`msg-server store check --data-dir DIR` reports what can be read of a store)"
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

impl StoreError {
    /// The error with `place` (which session, which frame) put before a corrupt record's
    /// detail; other errors are returned as they are.
    pub fn at(self, place: impl std::fmt::Display) -> StoreError {
        match self {
            StoreError::Corrupt { what, detail } => StoreError::Corrupt { what, detail: format!("{place}: {detail}") },
            other => other,
        }
    }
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
    /// Shared stores: the lease token the writing copy of the session was loaded under. A
    /// copy this replica dropped and loaded again holds a newer one, so the old copy's
    /// frames are refused ([`StoreError::LeaseLost`]) instead of landing with the new
    /// token. None: the token this replica holds now (and any store without leases).
    pub fence: Option<FenceToken>,
}

/// A session lease's fencing token in a shared store: every claim of the lease, by any
/// replica, takes a higher one, and a write is accepted only under the current one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FenceToken(pub i64);

/// A stored session that could not be rebuilt, and why. The id is the session's, or
/// [`keys::damaged_key_id`] for a stored key that names no session.
pub type FailedRestore = (String, StoreError);

/// What can still be read of one stored session, damaged or not
/// ([`SessionStore::salvage`]): for exporting what is left of a damaged one.
#[derive(Clone, Debug)]
pub struct Salvage {
    pub id: String,
    /// Its settings, or why they cannot be read.
    pub meta: Result<SessionMeta, String>,
    /// How many frames its row records, when the row can be read.
    pub frames_recorded: Option<u64>,
    pub last_active_ms: Option<u64>,
    /// Every stored frame record of it, in place order, decoded or with why not.
    pub frames: Vec<(u64, Result<FrameInput, String>)>,
}

/// One line of [`check_sessions`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SessionCheck {
    pub id: String,
    /// Frames it restores to (0 for a damaged one).
    pub frames: u64,
    /// Why it cannot be served; None: it restores.
    pub damage: Option<String>,
    /// For a session that restores: frame records its snapshot covers (so the restore did
    /// not read them) that cannot be read, with why. It is served; the log is no longer
    /// whole, so a later snapshot that cannot be read would make it damaged.
    pub log_damage: Option<String>,
}

/// Durable session storage. Methods block (disk I/O, fsync): call them from a blocking
/// context (the engine thread, `spawn_blocking`), never directly on the async runtime.
pub trait SessionStore: Send + Sync + 'static {
    /// Records a new, empty session.
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError>;

    /// Appends `frames` as place indices `first_seq..`, atomically and durably, and marks
    /// the session active at `now_ms`. `first_seq` must equal the stored frame count.
    fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError> {
        self.append_with_thumbnails(id, first_seq, frames, &[], now_ms)
    }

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
    /// (`thumbnails[k]` is `frames[k]`'s; None: it has none), written with the frames.
    fn append_with_thumbnails(
        &self,
        id: &str,
        first_seq: u64,
        frames: &[FrameInput],
        thumbnails: &[Option<&[u8]>],
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let append = Append { id, first_seq, frames, thumbnails, now_ms, fence: None };
        self.append_many(std::slice::from_ref(&append)).pop().unwrap_or(Ok(()))
    }

    /// The one write of frames every append goes through: the appends of several sessions
    /// at once (one model batch), one result each, in order. Each is all its frames (and
    /// their previews) or none; one that does not continue its log (or whose session is
    /// gone) fails alone; a session listed twice continues with its first append. Durable
    /// when it returns. Stores that can commit them all in one transaction (one fsync for
    /// the batch) do so.
    fn append_many(&self, appends: &[Append<'_>]) -> Vec<Result<(), StoreError>>;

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

    /// Everything readable of the stored session `id` (a damaged one included: a record that
    /// cannot be read is listed with why), or None when nothing is stored under it. The
    /// default reads [`SessionStore::load`], so a session it cannot load has nothing.
    fn salvage(&self, id: &str) -> Result<Option<Salvage>, StoreError> {
        let Some(stored) = self.load(id)? else { return Ok(None) };
        let start = stored.snapshot.as_ref().map_or(0, |s| s.frames);
        Ok(Some(Salvage {
            id: id.to_string(),
            frames_recorded: Some(stored.frames),
            last_active_ms: Some(stored.last_active_ms),
            frames: (start..).zip(stored.tail.into_iter().map(Ok)).collect(),
            meta: Ok(stored.meta),
        }))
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
    /// Whether this replica surely still holds the session's lease (on its own clock: a
    /// replica whose renewals fail or hang must stop serving its copy once the lease may
    /// have run out, as another replica may have taken the session over by then).
    fn holds(&self, id: &str) -> bool;
    /// The token this replica holds `id`'s lease with, if it holds it (for a copy loaded
    /// now to write under: [`Append::fence`]).
    fn token(&self, id: &str) -> Option<FenceToken>;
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

/// Loads and rebuilds one stored session; None when it is gone. A panic on the way (a
/// replay of records that passed their checksums but make no sense) is that session's
/// `Replay` error, not the caller's.
pub fn restore_one<S: SessionStore + ?Sized>(store: &S, id: &str) -> Result<Option<RestoredSession>, StoreError> {
    let Some(stored) = store.load(id)? else { return Ok(None) };
    if stored.meta.id != id {
        return Err(StoreError::Corrupt {
            what: "session row",
            detail: format!("stored under {id:?}, it names session {:?}", stored.meta.id),
        });
    }
    let (meta, last_active_ms) = (stored.meta.clone(), stored.last_active_ms);
    let mapper = guard::quietly(|| stored.restore()).unwrap_or_else(|panic| {
        Err(StoreError::Replay { session: id.to_string(), seq: 0, detail: format!("replaying it failed: {panic}") })
    })?;
    Ok(Some(RestoredSession { meta, last_active_ms, mapper }))
}

/// Each stored session on its own, so one corrupt record costs only its session: `f` gets
/// every readable session's restore result and the unreadable ones' errors. Stops only when
/// the database itself fails (that is no session's fault).
fn each_session<S: SessionStore + ?Sized>(
    store: &S,
    mut f: impl FnMut(String, Result<RestoredSession, StoreError>),
) -> Result<(), StoreError> {
    for (id, e) in store.list_unreadable()? {
        f(id, Err(e));
    }
    for summary in store.list()? {
        match restore_one(store, &summary.id) {
            Ok(Some(restored)) => f(summary.id, Ok(restored)),
            // Listed but not found by its key: the table's order is damaged (or, in a shared
            // store, another replica deleted it just now).
            Ok(None) => f(
                summary.id,
                Err(StoreError::Corrupt {
                    what: "session row",
                    detail: "listed, but not found under its own key".into(),
                }),
            ),
            Err(e @ StoreError::Database(_)) => return Err(e),
            Err(e) => f(summary.id, Err(e)),
        }
    }
    Ok(())
}

/// [`SessionStore::restore_all`]'s default: each session on its own, so one corrupt record
/// costs only its session.
pub fn restore_each<S: SessionStore + ?Sized>(
    store: &S,
) -> Result<(Vec<RestoredSession>, Vec<FailedRestore>), StoreError> {
    let (mut restored, mut failed) = (Vec::new(), Vec::new());
    each_session(store, |id, r| match r {
        Ok(r) => restored.push(r),
        Err(e) => failed.push((id, e)),
    })?;
    Ok((restored, failed))
}

/// Every stored session, restored and dropped one at a time: which restore and which are
/// damaged (`msg-server store check`). Reads the whole store, lazily restoring ones too,
/// and of each session that restores also the frame records its snapshot covers.
pub fn check_sessions<S: SessionStore + ?Sized>(store: &S) -> Result<Vec<SessionCheck>, StoreError> {
    let mut out = Vec::new();
    each_session(store, |id, r| {
        out.push(match r {
            Ok(r) => SessionCheck { id, frames: r.mapper.places().len() as u64, damage: None, log_damage: None },
            Err(e) => SessionCheck { id, frames: 0, damage: Some(e.to_string()), log_damage: None },
        })
    })?;
    for check in out.iter_mut().filter(|c| c.damage.is_none()) {
        let frames = match store.salvage(&check.id) {
            Ok(Some(s)) => s.frames,
            Ok(None) => continue,
            Err(e @ StoreError::Database(_)) => return Err(e),
            Err(e) => {
                check.log_damage = Some(e.to_string());
                continue;
            }
        };
        let mut problems = Vec::new();
        let mut expected = 0u64;
        for (seq, frame) in &frames {
            if *seq != expected {
                problems.push(format!("frames {expected}..{seq} are missing"));
            }
            if let Err(e) = frame {
                problems.push(format!("frame {seq}: {e}"));
            }
            expected = seq + 1;
        }
        if expected < check.frames {
            problems.push(format!("frames {expected}..{} are missing", check.frames));
        }
        if !problems.is_empty() {
            check.log_damage = Some(problems.join("; "));
        }
    }
    Ok(out)
}

/// Copies one stored session whole, as it restores (settings, every frame, a snapshot of
/// its last state, its previews), from one store into another where it does not exist yet:
/// `msg-server store check --drop-damaged` rebuilding a file without its damaged sessions.
/// Returns its frame count; a session with any unreadable record is refused.
pub fn copy_session<A: SessionStore + ?Sized, B: SessionStore + ?Sized>(
    from: &A,
    to: &B,
    id: &str,
) -> Result<u64, StoreError> {
    let salvage = from.salvage(id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
    let meta = salvage.meta.map_err(|detail| StoreError::Corrupt { what: "session row", detail })?;
    let mut frames = Vec::with_capacity(salvage.frames.len());
    for (expected, (seq, frame)) in (0u64..).zip(salvage.frames) {
        if seq != expected {
            return Err(StoreError::Corrupt { what: "frame log", detail: format!("frame {expected} is missing") });
        }
        frames.push(frame.map_err(|detail| StoreError::Corrupt { what: "frame", detail })?);
    }
    let n = frames.len() as u64;
    if salvage.frames_recorded != Some(n) {
        return Err(StoreError::Corrupt {
            what: "frame log",
            detail: format!("{:?} frames are recorded, {n} are stored", salvage.frames_recorded),
        });
    }
    let last_active_ms = salvage.last_active_ms.unwrap_or(meta.created_at_ms);
    to.create(&meta)?;
    const BATCH: usize = 256;
    for (i, chunk) in frames.chunks(BATCH).enumerate() {
        to.append(id, (i * BATCH) as u64, chunk, last_active_ms)?;
    }
    if n > 0 {
        let mut mapper = Mapper::new(meta.mapper);
        for (seq, frame) in (0u64..).zip(frames) {
            mapper.update(frame).map_err(|e| StoreError::Replay {
                session: id.to_string(),
                seq,
                detail: e.to_string(),
            })?;
        }
        to.save_snapshot(id, &mapper)?;
    }
    let mut previews = Vec::new();
    for seq in 0..n {
        if let Ok(Some(jpeg)) = from.thumbnail(id, seq) {
            previews.push((seq, jpeg));
        }
        if previews.len() == 64 || (seq + 1 == n && !previews.is_empty()) {
            let batch: Vec<(u64, &[u8])> = previews.iter().map(|(s, j)| (*s, j.as_slice())).collect();
            to.put_thumbnails(id, &batch)?;
            previews.clear();
        }
    }
    Ok(n)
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
