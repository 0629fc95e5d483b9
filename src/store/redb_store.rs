//! The default store: one redb file (`<data-dir>/sessions.redb`). redb commits are ACID
//! and, with `Durability::Immediate`, fsync'd before `commit` returns, so an acknowledged
//! append survives a crash and an interrupted one leaves no trace. redb also locks the file,
//! so two servers cannot share a data dir by accident.
//!
//! Tables (layout 2; every key is plain bytes laid out by [`crate::store::keys`], every
//! value a [`crate::store::codec`] record bound to its key):
//! - `sessions.v2`: id -> [`SessionRow`] (meta, stored frame count, last activity);
//! - `frames.v2`: (id, place index) -> [`FrameInput`], the append-only log;
//! - `snapshots.v2`: id -> [`SnapshotHeader`] of the latest snapshot;
//! - `snapshot_chunks.v2`: (id, chunk) -> its bytes, in [`CHUNK`]-sized pieces. One value
//!   per snapshot would need one contiguous region of the file per size, and a growing
//!   session would leave a trail of freed regions too small for the next one (measured:
//!   2 GiB for one hour-long session); small chunks reuse the freed space.
//! - `thumbnails.v2`: (id, place index) -> the frame's JPEG preview (a `codec` record, a few
//!   kB), written in the transaction that appends the frame and deleted with the session;
//!   read one at a time by the viewer, never at restore.
//!
//! Layout 1 had the same tables without the suffix, keyed by redb's `&str` and `(&str, n)`,
//! which redb decodes with `unwrap` whenever it compares keys: one damaged byte in a stored
//! id made every lookup that passed it panic. A file of layout 1 is moved to layout 2 once,
//! in one transaction, when it is first opened ([`RedbStore::open`]).
//!
//! Damage: a session whose records cannot be read (a checksum fails, a key names no session,
//! a frame is missing, a record sits under another key) is reported by
//! [`SessionStore::list_unreadable`] and left as it is; the others are served. Panics of the
//! database engine on damaged pages become `Corrupt` errors ([`crate::store::guard`]). One
//! inside a write transaction leaves redb's writer lock held for good, so the store then
//! refuses writes (503) until the process restarts, while reads go on. A file redb cannot
//! open at all is [`StoreError::InvalidFile`] (the server refuses to start and says so).
//!
//! Faults: an existing file is only ever opened, never initialised (a zero-length or
//! foreign file is an error, not an empty store). After a failed write (a full disk, an
//! I/O error) redb refuses every later transaction until the database is reopened, so the
//! store drops and reopens it by itself before the next operation (at most every
//! [`REOPEN_INTERVAL`]); until that succeeds operations fail with `Database` (503).

use std::collections::{BTreeSet, HashMap};
use std::fs::OpenOptions;
use std::ops::Bound;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, RwLock};
use std::time::{Duration, Instant};

use redb::backends::FileBackend;
use redb::{Database, Durability, ReadableTable, ReadableTableMetadata, StorageBackend, TableDefinition, TableHandle};
use serde::{Deserialize, Serialize};

use crate::graph::mapper::{FrameInput, Mapper};
use crate::store::codec::{decode_at, encode_at, rebind, SnapshotRef};
use crate::store::guard::quietly;
use crate::store::{
    check_sessions, copy_session, keys, restore_each, Append, FailedRestore, RestoredSession, Salvage, SessionMeta,
    SessionStore, SessionSummary, Snapshot, StoreError, StoredSession,
};

type Bytes = &'static [u8];
const SESSIONS: TableDefinition<Bytes, Bytes> = TableDefinition::new("sessions.v2");
const FRAMES: TableDefinition<Bytes, Bytes> = TableDefinition::new("frames.v2");
const SNAPSHOTS: TableDefinition<Bytes, Bytes> = TableDefinition::new("snapshots.v2");
const SNAPSHOT_CHUNKS: TableDefinition<Bytes, Bytes> = TableDefinition::new("snapshot_chunks.v2");
const THUMBNAILS: TableDefinition<Bytes, Bytes> = TableDefinition::new("thumbnails.v2");

/// Record kinds (part of each record's checksum: never rename one).
const ROW: &str = "session row";
const FRAME: &str = "frame";
const SNAPSHOT_HEADER: &str = "snapshot header";
const SNAPSHOT: &str = "snapshot";
const THUMBNAIL: &str = "thumbnail";

/// Layout 1, read only to move a file to layout 2.
mod v1 {
    use redb::TableDefinition;
    pub const SESSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("sessions");
    pub const FRAMES: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("frames");
    pub const SNAPSHOTS: TableDefinition<&str, &[u8]> = TableDefinition::new("snapshots");
    pub const SNAPSHOT_CHUNKS: TableDefinition<(&str, u32), &[u8]> = TableDefinition::new("snapshot_chunks");
    pub const THUMBNAILS: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("thumbnails");
}

/// Snapshot chunk size.
pub const CHUNK: usize = 1 << 20;
/// Most bytes or records reserved ahead of reading them: a count read from a damaged
/// record of the unchecked format must not reserve the address space.
const RESERVE_LIMIT: usize = 1 << 16;

#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
struct SnapshotHeader {
    frames: u64,
    chunks: u32,
    bytes: u64,
}

pub const FILE_NAME: &str = "sessions.redb";

#[derive(Clone, Debug, Serialize, Deserialize)]
struct SessionRow {
    meta: SessionMeta,
    frames: u64,
    last_active_ms: u64,
}

impl SessionRow {
    fn summary(&self) -> SessionSummary {
        SessionSummary {
            id: self.meta.id.clone(),
            frames: self.frames,
            created_at_ms: self.meta.created_at_ms,
            last_active_ms: self.last_active_ms,
        }
    }
}

/// A redb storage error: damaged contents (a corrupt page, a read past the end of a
/// truncated file) are `Corrupt`; the disk or the engine failing is `Database` (503).
fn storage_error(e: redb::StorageError) -> StoreError {
    match e {
        redb::StorageError::Corrupted(detail) => StoreError::Corrupt { what: "database file", detail },
        redb::StorageError::Io(io) if !is_io_fault(&io) => {
            StoreError::Corrupt { what: "database file", detail: format!("reading it: {io}") }
        }
        other => StoreError::Database(other.to_string()),
    }
}

impl From<redb::StorageError> for StoreError {
    fn from(e: redb::StorageError) -> StoreError {
        storage_error(e)
    }
}

impl From<redb::TransactionError> for StoreError {
    fn from(e: redb::TransactionError) -> StoreError {
        match e {
            redb::TransactionError::Storage(s) => storage_error(s),
            other => StoreError::Database(other.to_string()),
        }
    }
}

impl From<redb::CommitError> for StoreError {
    fn from(e: redb::CommitError) -> StoreError {
        match e {
            redb::CommitError::Storage(s) => storage_error(s),
            other => StoreError::Database(other.to_string()),
        }
    }
}

impl From<redb::TableError> for StoreError {
    fn from(e: redb::TableError) -> StoreError {
        match e {
            redb::TableError::Storage(s) => storage_error(s),
            // A table of ours with another key or value type: not a file this build wrote.
            e @ (redb::TableError::TableTypeMismatch { .. }
            | redb::TableError::TableIsMultimap(_)
            | redb::TableError::TypeDefinitionChanged { .. }) => {
                StoreError::Corrupt { what: "database file", detail: e.to_string() }
            }
            other => StoreError::Database(other.to_string()),
        }
    }
}

impl From<redb::DatabaseError> for StoreError {
    fn from(e: redb::DatabaseError) -> StoreError {
        match e {
            redb::DatabaseError::Storage(s) => storage_error(s),
            other => StoreError::Database(other.to_string()),
        }
    }
}

/// A panic of the database engine, as the error of the operation it ended.
fn engine_panic(panic: String) -> StoreError {
    StoreError::Corrupt {
        what: "database file",
        detail: format!("the database engine failed on damaged data ({panic})"),
    }
}

/// Shortest time between two attempts to reopen a failed database: a dead disk must not
/// turn every request into a file open plus repair.
pub const REOPEN_INTERVAL: Duration = Duration::from_millis(200);

/// Wraps the file backend of every (re)open; the identity in production, a fault injector
/// in tests.
type WrapBackend = dyn Fn(FileBackend) -> Box<dyn StorageBackend> + Send + Sync;

pub struct RedbStore {
    /// None only between dropping a failed database and reopening it.
    db: RwLock<Option<Database>>,
    /// Set by a failed write: the database must be reopened before it is used again.
    broken: AtomicBool,
    /// Set when the engine panicked inside a write transaction. redb then never releases
    /// its writer lock, so no write can start again and the database cannot be closed
    /// (closing writes); reads still work. Cleared only by a new process.
    poisoned: AtomicBool,
    /// Held for each write transaction, before the database: a writer waits here rather
    /// than inside redb, so after a poisoning it gets an error instead of waiting forever.
    writer: Mutex<()>,
    last_reopen: Mutex<Option<Instant>>,
    path: PathBuf,
    wrap: Box<WrapBackend>,
    /// Sessions [`SessionStore::restore_all`] could not rebuild, with why (until deleted).
    failed: Mutex<Vec<(String, String)>>,
}

/// What moving a layout-1 file to layout 2 found.
#[derive(Debug, Default)]
struct Migration {
    records: usize,
    /// Entries that could not be carried over (a key that names no session, a table that
    /// cannot be read to its end), with why. Layout 1 is then kept beside layout 2.
    lost: Vec<String>,
}

/// Every record of layout 1, read (the key decoded under the panic guard, one by one) and
/// keyed as layout 2; `lost` says what could not be read.
type V1Records = Vec<(TableDefinition<'static, Bytes, Bytes>, Vec<(Vec<u8>, Vec<u8>)>)>;

impl RedbStore {
    /// Opens `<dir>/sessions.redb`, creating `dir` and the file only if the file is missing.
    /// After a crash redb repairs the file here, before the first request. A file that is
    /// not a valid database (zero-length, truncated, foreign) is an error and is left as it
    /// is: replacing it with an empty store would silently drop every session in it.
    pub fn open(dir: &Path) -> Result<RedbStore, StoreError> {
        Self::open_with_backend(dir, |file| Box::new(file))
    }

    /// [`RedbStore::open`] of a store that must exist (`msg-server store check`): a missing
    /// file is an error, not a new empty store.
    pub fn open_existing(dir: &Path) -> Result<RedbStore, StoreError> {
        let path = dir.join(FILE_NAME);
        if !path.is_file() {
            return Err(StoreError::Database(format!("no session store at {}", path.display())));
        }
        Self::open(dir)
    }

    /// [`RedbStore::open`] with every file backend (of the first open and of each reopen
    /// after a fault) passed through `wrap`: for fault injection.
    pub fn open_with_backend(
        dir: &Path,
        wrap: impl Fn(FileBackend) -> Box<dyn StorageBackend> + Send + Sync + 'static,
    ) -> Result<RedbStore, StoreError> {
        std::fs::create_dir_all(dir).map_err(|e| StoreError::Database(format!("creating {}: {e}", dir.display())))?;
        let path = dir.join(FILE_NAME);
        let wrap: Box<WrapBackend> = Box::new(wrap);
        let db = open_database(&path, &wrap)?;
        let store = RedbStore {
            db: RwLock::new(Some(db)),
            broken: AtomicBool::new(false),
            poisoned: AtomicBool::new(false),
            writer: Mutex::new(()),
            last_reopen: Mutex::new(None),
            path,
            wrap,
            failed: Mutex::new(Vec::new()),
        };
        store.prepare().map_err(|e| match e {
            e @ (StoreError::Database(_) | StoreError::InvalidFile { .. }) => e,
            other => StoreError::InvalidFile { path: store.path.display().to_string(), detail: other.to_string() },
        })?;
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the database failed and has not been reopened yet.
    pub fn is_broken(&self) -> bool {
        self.broken.load(Ordering::Acquire)
    }

    /// Whether the engine failed inside a write (see the module doc): writes are refused
    /// until the process restarts.
    pub fn is_poisoned(&self) -> bool {
        self.poisoned.load(Ordering::Acquire)
    }

    /// Reads what the file holds (without writing: a file that turns out damaged is left as
    /// it is), moves a layout-1 file to layout 2, and creates the tables of a new one, so
    /// read transactions never meet a missing table.
    fn prepare(&self) -> Result<(), StoreError> {
        let names: BTreeSet<String> = self.read(|txn| {
            let names: BTreeSet<String> = txn.list_tables()?.map(|t| t.name().to_string()).collect();
            // Every table of ours that exists must open with our types.
            for table in [SESSIONS, FRAMES, SNAPSHOTS, SNAPSHOT_CHUNKS, THUMBNAILS] {
                if names.contains(table.name()) {
                    txn.open_table(table)?;
                }
            }
            Ok(names)
        })?;
        let ours = [SESSIONS, FRAMES, SNAPSHOTS, SNAPSHOT_CHUNKS, THUMBNAILS];
        if ours.iter().all(|t| names.contains(t.name())) {
            return Ok(());
        }
        let migration = if names.contains(v1::SESSIONS.name()) && !names.contains(SESSIONS.name()) {
            Some(self.migrate_v1()?)
        } else {
            self.write(|txn| {
                for table in ours {
                    txn.open_table(table)?;
                }
                Ok(())
            })?;
            None
        };
        if let Some(m) = migration {
            if m.lost.is_empty() {
                tracing::info!(path = %self.path.display(), records = m.records, "session store moved to layout 2");
            } else {
                tracing::warn!(
                    path = %self.path.display(),
                    records = m.records,
                    lost = ?m.lost,
                    "session store moved to layout 2; some layout-1 entries could not be read (their sessions are reported as damaged) and the layout-1 tables are kept"
                );
            }
        }
        Ok(())
    }

    /// Moves a layout-1 file to layout 2 in one transaction: every record rekeyed and, where
    /// its checksum holds, bound to its new key ([`rebind`]). Read first, entry by entry
    /// under the panic guard (layout 1's keys are what panics), then written; the old
    /// tables are deleted only when all of them were read whole.
    fn migrate_v1(&self) -> Result<Migration, StoreError> {
        let mut migration = Migration::default();
        let records: V1Records = self.read(|txn| {
            let mut out: V1Records = Vec::new();
            let tables = txn.list_tables()?.map(|t| t.name().to_string()).collect::<BTreeSet<_>>();
            let mut lost = Vec::new();
            let mut sessions = Vec::new();
            if tables.contains(v1::SESSIONS.name()) {
                let table = txn.open_table(v1::SESSIONS)?;
                read_v1(
                    &table,
                    "sessions",
                    &mut lost,
                    |key: &str, value: &[u8]| {
                        let k = keys::session(key);
                        Some((k.clone(), rebind(ROW, &k, value)))
                    },
                    &mut sessions,
                    |value| {
                        // The key itself cannot be read: a row whose checksum holds names its session.
                        let row: SessionRow = crate::store::codec::decode(ROW, value).ok()?;
                        let k = keys::session(&row.meta.id);
                        Some((k.clone(), rebind(ROW, &k, value)))
                    },
                );
            }
            out.push((SESSIONS, sessions));
            let mut frames = Vec::new();
            if tables.contains(v1::FRAMES.name()) {
                let table = txn.open_table(v1::FRAMES)?;
                read_v1(
                    &table,
                    "frames",
                    &mut lost,
                    |(id, seq): (&str, u64), value: &[u8]| {
                        let k = keys::numbered(id, seq);
                        Some((k.clone(), rebind(FRAME, &k, value)))
                    },
                    &mut frames,
                    |_| None,
                );
            }
            out.push((FRAMES, frames));
            let mut headers = Vec::new();
            if tables.contains(v1::SNAPSHOTS.name()) {
                let table = txn.open_table(v1::SNAPSHOTS)?;
                read_v1(
                    &table,
                    "snapshots",
                    &mut lost,
                    |id: &str, value: &[u8]| {
                        let k = keys::session(id);
                        Some((k.clone(), rebind(SNAPSHOT_HEADER, &k, value)))
                    },
                    &mut headers,
                    |_| None,
                );
            }
            out.push((SNAPSHOTS, headers));
            // Snapshot chunks are raw pieces of one record (bound as a whole below).
            let mut chunks = Vec::new();
            if tables.contains(v1::SNAPSHOT_CHUNKS.name()) {
                let table = txn.open_table(v1::SNAPSHOT_CHUNKS)?;
                read_v1(
                    &table,
                    "snapshot_chunks",
                    &mut lost,
                    |(id, n): (&str, u32), value: &[u8]| Some((keys::numbered(id, n as u64), value.to_vec())),
                    &mut chunks,
                    |_| None,
                );
            }
            rebind_snapshots(&mut chunks);
            out.push((SNAPSHOT_CHUNKS, chunks));
            let mut thumbnails = Vec::new();
            if tables.contains(v1::THUMBNAILS.name()) {
                let table = txn.open_table(v1::THUMBNAILS)?;
                read_v1(
                    &table,
                    "thumbnails",
                    &mut lost,
                    |(id, seq): (&str, u64), value: &[u8]| {
                        let k = keys::numbered(id, seq);
                        Some((k.clone(), rebind(THUMBNAIL, &k, value)))
                    },
                    &mut thumbnails,
                    |_| None,
                );
            }
            out.push((THUMBNAILS, thumbnails));
            migration.lost = lost;
            Ok(out)
        })?;
        migration.records = records.iter().map(|(_, r)| r.len()).sum();
        let clean = migration.lost.is_empty();
        self.write(|txn| {
            for (table, entries) in &records {
                let mut t = txn.open_table(*table)?;
                for (key, value) in entries {
                    t.insert(key.as_slice(), value.as_slice())?;
                }
            }
            for table in [SESSIONS, FRAMES, SNAPSHOTS, SNAPSHOT_CHUNKS, THUMBNAILS] {
                txn.open_table(table)?;
            }
            if clean {
                txn.delete_table(v1::SESSIONS)?;
                txn.delete_table(v1::FRAMES)?;
                txn.delete_table(v1::SNAPSHOTS)?;
                txn.delete_table(v1::SNAPSHOT_CHUNKS)?;
                txn.delete_table(v1::THUMBNAILS)?;
            }
            Ok(())
        })?;
        Ok(migration)
    }

    /// Drops the failed database and opens the file again (redb repairs it), at most once
    /// per [`REOPEN_INTERVAL`]. Never after a poisoning: closing that database would wait
    /// for ever on the writer lock the failed write still holds.
    fn reopen(&self) -> Result<(), StoreError> {
        if self.is_poisoned() {
            return Err(poisoned_error());
        }
        let mut db = self.db.write().unwrap_or_else(|e| e.into_inner());
        if !self.is_broken() {
            return Ok(());
        }
        let mut last = self.last_reopen.lock().unwrap_or_else(|e| e.into_inner());
        if last.is_some_and(|t| t.elapsed() < REOPEN_INTERVAL) {
            return Err(StoreError::Database("unavailable after a failed write; reopening shortly".into()));
        }
        *last = Some(Instant::now());
        // The old handle holds the file lock; it must be gone before the file is opened.
        // (Closing may meet the engine's own failure again: that is no reason to stop.)
        if let Some(old) = db.take() {
            let _ = quietly(move || drop(old));
        }
        match open_database(&self.path, &self.wrap) {
            Ok(fresh) => {
                *db = Some(fresh);
                self.broken.store(false, Ordering::Release);
                tracing::info!(path = %self.path.display(), "session store reopened after a failed write");
                Ok(())
            }
            Err(e) => {
                tracing::warn!(path = %self.path.display(), error = %e, "session store still unavailable");
                Err(StoreError::Database(format!("unavailable after a failed write: {e}")))
            }
        }
    }

    /// Runs `f` on the database, reopening it first if a write failed before. A
    /// `Database` error from `f` (I/O, full disk) marks it for reopening; a panic of the
    /// engine is a `Corrupt` error (and, in a write, poisons the store).
    fn with_db<T>(&self, writing: bool, f: impl FnOnce(&Database) -> Result<T, StoreError>) -> Result<T, StoreError> {
        if self.is_broken() {
            self.reopen()?;
        }
        let guard = self.db.read().unwrap_or_else(|e| e.into_inner());
        let db = guard.as_ref().ok_or_else(|| StoreError::Database("unavailable: being reopened".into()))?;
        let out = quietly(|| f(db)).unwrap_or_else(|panic| {
            if writing && !self.poisoned.swap(true, Ordering::AcqRel) {
                tracing::error!(
                    path = %self.path.display(),
                    panic = %panic,
                    "the database engine failed inside a write on damaged data: writes are refused until restart; stop the server and run `msg-server store check`"
                );
            }
            Err(engine_panic(panic))
        });
        if let Err(StoreError::Database(e)) = &out {
            if !self.is_poisoned() && !self.broken.swap(true, Ordering::AcqRel) {
                tracing::error!(path = %self.path.display(), error = %e, "session store failed; it will be reopened");
            }
        }
        out
    }

    /// Runs `f` in one write transaction, committed durably if it returns Ok and rolled
    /// back (dropped uncommitted) otherwise.
    fn write<T>(&self, f: impl FnOnce(&redb::WriteTransaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        let _one_writer = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        if self.is_poisoned() {
            return Err(poisoned_error());
        }
        self.with_db(true, |db| {
            let mut txn = db.begin_write()?;
            txn.set_durability(Durability::Immediate);
            let out = f(&txn)?;
            txn.commit()?;
            Ok(out)
        })
    }

    fn read<T>(&self, f: impl FnOnce(&redb::ReadTransaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        self.with_db(false, |db| f(&db.begin_read()?))
    }

    fn row(table: &impl ReadableTable<Bytes, Bytes>, id: &str) -> Result<Option<SessionRow>, StoreError> {
        let key = keys::session(id);
        let Some(value) = table.get(key.as_slice())? else { return Ok(None) };
        let row: SessionRow = decode_at(ROW, &key, value.value()).map_err(|e| e.at(format!("session {id:?}")))?;
        if row.meta.id != id {
            return Err(StoreError::Corrupt {
                what: ROW,
                detail: format!("stored under {id:?}, it names session {:?}", row.meta.id),
            });
        }
        Ok(Some(row))
    }

    /// Every session row: the readable ones, and those that are not (a key that names no
    /// session, a record that fails its checksum, a key stored twice), with why. Entry by
    /// entry under the panic guard, so a damaged page costs the rows in it.
    fn rows(&self) -> Result<(Vec<SessionRow>, Vec<FailedRestore>), StoreError> {
        self.read(|txn| {
            let sessions = txn.open_table(SESSIONS)?;
            let mut entries: Vec<(Vec<u8>, Result<SessionRow, StoreError>)> =
                Vec::with_capacity((sessions.len().unwrap_or(0) as usize).min(RESERVE_LIMIT));
            let mut bad = Vec::new();
            let mut iter = match quietly(|| sessions.iter()) {
                Ok(Ok(iter)) => iter,
                Ok(Err(e)) => {
                    let e = StoreError::from(e);
                    if matches!(e, StoreError::Database(_)) {
                        return Err(e);
                    }
                    return Ok((Vec::new(), vec![(unreadable_table("sessions"), e)]));
                }
                Err(panic) => return Ok((Vec::new(), vec![(unreadable_table("sessions"), engine_panic(panic))])),
            };
            loop {
                let next = quietly(|| next_entry(&mut iter));
                match next {
                    Ok(Ok(Some((key, value)))) => {
                        let row = keys::parse_session(&key).and_then(|id| {
                            let row: SessionRow =
                                decode_at(ROW, &key, &value).map_err(|e| e.at(format!("session {id:?}")))?;
                            if row.meta.id != id {
                                return Err(StoreError::Corrupt {
                                    what: ROW,
                                    detail: format!("stored under {id:?}, it names session {:?}", row.meta.id),
                                });
                            }
                            Ok(row)
                        });
                        entries.push((key, row));
                    }
                    Ok(Ok(None)) => break,
                    Ok(Err(e @ StoreError::Database(_))) => return Err(e),
                    Ok(Err(e)) => {
                        bad.push((unreadable_table("sessions"), e));
                        break;
                    }
                    Err(panic) => {
                        bad.push((unreadable_table("sessions"), engine_panic(panic)));
                        break;
                    }
                }
            }
            let mut seen: HashMap<Vec<u8>, usize> = HashMap::new();
            for (key, _) in &entries {
                *seen.entry(key.clone()).or_default() += 1;
            }
            let mut rows = Vec::with_capacity(entries.len());
            for (key, row) in entries {
                let id = keys::parse_session(&key).map_or_else(|_| keys::damaged_key_id(&key), str::to_string);
                match row {
                    _ if seen[&key] > 1 => bad.push((
                        id,
                        StoreError::Corrupt {
                            what: ROW,
                            detail: "its key is stored twice (the table is damaged)".into(),
                        },
                    )),
                    Ok(row) => rows.push(row),
                    Err(e) => bad.push((id, e)),
                }
            }
            bad.dedup_by(|a, b| a.0 == b.0);
            Ok((rows, bad))
        })
    }

    /// Sessions whose frames are stored but whose row is not readable (its key damaged, the
    /// row lost): found by visiting each distinct session of the frame log (one seek per
    /// session, not a read of every frame). `known` are the ids of every row, readable or not.
    fn orphans(&self, known: &BTreeSet<String>) -> Result<Vec<FailedRestore>, StoreError> {
        self.read(|txn| {
            let frames = txn.open_table(FRAMES)?;
            let mut out = Vec::new();
            let mut from: Option<Vec<u8>> = None;
            loop {
                let next = quietly(|| -> Result<Option<Vec<u8>>, StoreError> {
                    let lower = match &from {
                        Some(k) => Bound::Excluded(k.as_slice()),
                        None => Bound::Unbounded,
                    };
                    let mut range = frames.range::<&[u8]>((lower, Bound::Unbounded))?;
                    Ok(range.next().transpose()?.map(|(k, _)| k.value().to_vec()))
                });
                let key = match next {
                    Ok(Ok(Some(key))) => key,
                    Ok(Ok(None)) => break,
                    Ok(Err(e @ StoreError::Database(_))) => return Err(e),
                    Ok(Err(e)) => {
                        out.push((unreadable_table("frames"), e));
                        break;
                    }
                    Err(panic) => {
                        out.push((unreadable_table("frames"), engine_panic(panic)));
                        break;
                    }
                };
                match keys::split_numbered(&key) {
                    Ok((raw, _)) => {
                        let id = std::str::from_utf8(raw).map_or_else(|_| keys::damaged_key_id(raw), str::to_string);
                        if !known.contains(&id) {
                            out.push((
                                id,
                                StoreError::Corrupt {
                                    what: ROW,
                                    detail: "its frames are stored but its session row is missing or stored under a damaged key"
                                        .into(),
                                },
                            ));
                        }
                        from = Some(keys::numbered_raw(raw, u64::MAX));
                    }
                    Err(e) => {
                        out.push((keys::damaged_key_id(&key), e));
                        from = Some(key);
                    }
                }
                if out.len() > RESERVE_LIMIT {
                    break;
                }
            }
            Ok(out)
        })
    }

    /// Copies every session that restores into a new file in place of this one, leaving the
    /// damaged ones behind: `msg-server store check --drop-damaged`. The old file is kept
    /// beside it (`sessions.redb.damaged-<unix ms>`), never written: a damaged file is only
    /// ever read. Needs the store closed elsewhere (redb locks the file).
    pub fn rebuild_without_damaged(dir: &Path) -> Result<Rebuilt, StoreError> {
        let source = RedbStore::open_existing(dir)?;
        let checks = check_sessions(&source)?;
        let stamp = now_ms();
        let staging = dir.join(format!(".rebuild-{stamp}"));
        let fail = |what: &str, e: std::io::Error| StoreError::Database(format!("{what}: {e}"));
        let target = RedbStore::open(&staging)?;
        let (mut kept, mut dropped) = (Vec::new(), Vec::new());
        for check in checks {
            match check.damage {
                None => {
                    copy_session(&source, &target, &check.id)?;
                    kept.push(check.id);
                }
                Some(_) => dropped.push(check.id),
            }
        }
        drop(target);
        drop(source);
        let old = dir.join(format!("{FILE_NAME}.damaged-{stamp}"));
        std::fs::rename(dir.join(FILE_NAME), &old).map_err(|e| fail("keeping the damaged file", e))?;
        std::fs::rename(staging.join(FILE_NAME), dir.join(FILE_NAME)).map_err(|e| fail("moving the new file in", e))?;
        std::fs::remove_dir(&staging).map_err(|e| fail("removing the staging folder", e))?;
        Ok(Rebuilt { kept, dropped, old_file: old })
    }
}

/// A stored key and value, copied out of the page.
type Entry = (Vec<u8>, Vec<u8>);

/// The next entry of a table iteration, copied (so a damaged page is read only here, under
/// the caller's panic guard).
fn next_entry(iter: &mut redb::Range<'_, Bytes, Bytes>) -> Result<Option<Entry>, StoreError> {
    Ok(iter.next().transpose()?.map(|(k, v)| (k.value().to_vec(), v.value().to_vec())))
}

/// What [`RedbStore::rebuild_without_damaged`] did.
#[derive(Clone, Debug)]
pub struct Rebuilt {
    pub kept: Vec<String>,
    pub dropped: Vec<String>,
    /// The damaged file, kept as it was.
    pub old_file: PathBuf,
}

/// How a table that could not be read to its end is listed (its remaining entries are
/// unknown; their frames still name the sessions, see [`RedbStore::orphans`]).
fn unreadable_table(name: &str) -> String {
    format!("table:{name}")
}

fn poisoned_error() -> StoreError {
    StoreError::Database(
        "the session store refuses writes: the database engine failed inside an earlier write on damaged data; restart the server (after `msg-server store check`)".into(),
    )
}

impl Drop for RedbStore {
    fn drop(&mut self) {
        let db = self.db.get_mut().unwrap_or_else(|e| e.into_inner()).take();
        if self.is_poisoned() {
            // Closing would wait for ever on the writer lock of the failed write; the file
            // stays marked as needing repair, which redb does at the next open.
            std::mem::forget(db);
        } else if let Err(panic) = quietly(move || drop(db)) {
            // Closing writes the allocator's state, which a damaged file can make the engine
            // fail on; the file then needs the repair redb does at the next open.
            tracing::warn!(path = %self.path.display(), panic = %panic, "closing the damaged session store failed");
        }
    }
}

/// Reads every entry of a layout-1 table with `rekey`, each key decoded under the panic
/// guard. An entry whose key panics is given to `salvage` (by its value alone) or listed
/// in `lost`; an iteration that fails stops the table, also listed.
fn read_v1<K: redb::Key + 'static>(
    table: &redb::ReadOnlyTable<K, &'static [u8]>,
    name: &str,
    lost: &mut Vec<String>,
    rekey: impl Fn(K::SelfType<'_>, &[u8]) -> Option<(Vec<u8>, Vec<u8>)>,
    out: &mut Vec<(Vec<u8>, Vec<u8>)>,
    salvage: impl Fn(&[u8]) -> Option<(Vec<u8>, Vec<u8>)>,
) {
    let mut iter = match quietly(|| table.iter()) {
        Ok(Ok(iter)) => iter,
        Ok(Err(e)) => return lost.push(format!("{name}: {e}")),
        Err(panic) => return lost.push(format!("{name}: {panic}")),
    };
    let mut n = 0usize;
    loop {
        let entry = match quietly(|| iter.next()) {
            Ok(Some(Ok(entry))) => entry,
            Ok(None) => break,
            Ok(Some(Err(e))) => return lost.push(format!("{name} after {n} entries: {e}")),
            Err(panic) => return lost.push(format!("{name} after {n} entries: {panic}")),
        };
        n += 1;
        let (key, value) = entry;
        let value = value.value().to_vec();
        match quietly(|| rekey(key.value(), &value)) {
            Ok(Some(record)) => out.push(record),
            Ok(None) => lost.push(format!("{name} entry {n}")),
            Err(_) => match salvage(&value) {
                Some(record) => out.push(record),
                None => lost.push(format!("{name} entry {n}: its key cannot be read")),
            },
        }
    }
}

/// Layout 1's snapshot chunks rebound: each session's chunks concatenated are one record,
/// which is checked and re-checksummed for its new key as a whole, then cut again.
fn rebind_snapshots(chunks: &mut Vec<(Vec<u8>, Vec<u8>)>) {
    let mut by_session: Vec<(Vec<u8>, Vec<u8>)> = Vec::new();
    for (key, value) in chunks.drain(..) {
        let id = keys::split_numbered(&key).map(|(id, _)| id.to_vec()).unwrap_or_default();
        match by_session.last_mut() {
            Some((last, whole)) if *last == id => whole.extend_from_slice(&value),
            _ => by_session.push((id, value)),
        }
    }
    for (id, whole) in by_session {
        // Either re-checksummed, or (damaged, unchecked) the same bytes cut as before.
        let rebound = rebind(SNAPSHOT, &id, &whole);
        chunks.extend((0u64..).zip(rebound.chunks(CHUNK)).map(|(i, c)| (keys::numbered_raw(&id, i), c.to_vec())));
    }
}

/// Unix milliseconds now (names of kept files).
fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Opens the database file: initialised only when it does not exist yet.
fn open_database(path: &Path, wrap: &WrapBackend) -> Result<Database, StoreError> {
    let shown = path.display();
    let invalid = |detail: String| StoreError::InvalidFile { path: shown.to_string(), detail };
    let (file, created) = match OpenOptions::new().read(true).write(true).create_new(true).open(path) {
        Ok(f) => (f, true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            let f = OpenOptions::new()
                .read(true)
                .write(true)
                .open(path)
                .map_err(|e| StoreError::Database(format!("opening {shown}: {e}")))?;
            (f, false)
        }
        Err(e) => return Err(StoreError::Database(format!("creating {shown}: {e}"))),
    };
    let len = file.metadata().map_err(|e| StoreError::Database(format!("reading {shown}: {e}")))?.len();
    if !created && len == 0 {
        // redb would initialise an empty file; one that exists was a store once.
        return Err(invalid("the file is empty".into()));
    }
    let backend = FileBackend::new(file).map_err(|e| match e {
        redb::DatabaseError::DatabaseAlreadyOpen => {
            StoreError::Database(format!("{shown} is in use by another process (another server on this data dir?)"))
        }
        other => StoreError::Database(format!("opening {shown}: {other}")),
    })?;
    // redb asserts on some damaged files (e.g. one cut short) instead of returning an
    // error; that panic is this file's fault, not a bug here, so it becomes the error.
    let opened = quietly(|| Database::builder().create_with_backend(Wrapped(wrap(backend))));
    let opened = match opened {
        Ok(result) => result,
        Err(panic) => return Err(invalid(format!("the database engine rejected it: {panic}"))),
    };
    match opened {
        Ok(db) => Ok(db),
        Err(e) if created => Err(StoreError::Database(format!("creating {shown}: {e}"))),
        Err(redb::DatabaseError::Storage(redb::StorageError::Io(io))) if is_io_fault(&io) => {
            Err(StoreError::Database(format!("opening {shown}: {io}")))
        }
        Err(e) => Err(invalid(e.to_string())),
    }
}

/// A boxed backend as redb's `impl StorageBackend`.
#[derive(Debug)]
struct Wrapped(Box<dyn StorageBackend>);

impl StorageBackend for Wrapped {
    fn len(&self) -> Result<u64, std::io::Error> {
        self.0.len()
    }
    fn read(&self, offset: u64, len: usize) -> Result<Vec<u8>, std::io::Error> {
        self.0.read(offset, len)
    }
    fn set_len(&self, len: u64) -> Result<(), std::io::Error> {
        self.0.set_len(len)
    }
    fn sync_data(&self, eventual: bool) -> Result<(), std::io::Error> {
        self.0.sync_data(eventual)
    }
    fn write(&self, offset: u64, data: &[u8]) -> Result<(), std::io::Error> {
        self.0.write(offset, data)
    }
}

/// I/O errors that say something about the disk rather than the file's contents (reading
/// a foreign or truncated file fails with UnexpectedEof / InvalidData).
fn is_io_fault(e: &std::io::Error) -> bool {
    !matches!(e.kind(), std::io::ErrorKind::UnexpectedEof | std::io::ErrorKind::InvalidData)
}

impl SessionStore for RedbStore {
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let key = keys::session(&meta.id);
        let row =
            encode_at(ROW, &key, &SessionRow { meta: meta.clone(), frames: 0, last_active_ms: meta.created_at_ms })?;
        self.write(|txn| {
            let mut sessions = txn.open_table(SESSIONS)?;
            if sessions.get(key.as_slice())?.is_some() {
                return Err(StoreError::SessionExists(meta.id.clone()));
            }
            sessions.insert(key.as_slice(), row.as_slice())?;
            Ok(())
        })
    }

    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        self.write(|txn| {
            let mut sessions = txn.open_table(SESSIONS)?;
            let mut row =
                Self::row(&sessions, &meta.id)?.ok_or_else(|| StoreError::SessionNotFound(meta.id.clone()))?;
            row.meta = meta.clone();
            let key = keys::session(&meta.id);
            let bytes = encode_at(ROW, &key, &row)?;
            sessions.insert(key.as_slice(), bytes.as_slice())?;
            Ok(())
        })
    }

    /// Every append in one transaction: one commit, one fsync, for the whole batch. An
    /// append refused on its own (gone session, out of order) is checked before it writes
    /// anything, so it is left out and the others commit.
    fn append_many(&self, appends: &[Append<'_>]) -> Vec<Result<(), StoreError>> {
        let encoded: Vec<Result<EncodedAppend, StoreError>> = appends.iter().map(EncodedAppend::new).collect();
        let written = self.write(|txn| {
            let mut results = Vec::with_capacity(appends.len());
            for (append, encoded) in appends.iter().zip(&encoded) {
                results.push(match encoded {
                    Ok(encoded) => append_in(txn, append, encoded)?,
                    // Replaced by the encoding error below.
                    Err(_) => Ok(()),
                });
            }
            Ok(results)
        });
        match written {
            Ok(results) => encoded.into_iter().zip(results).map(|(encoded, r)| encoded.and(r)).collect(),
            Err(e) => {
                let why = match e {
                    StoreError::Database(why) => why,
                    other => other.to_string(),
                };
                appends.iter().map(|_| Err(StoreError::Database(why.clone()))).collect()
            }
        }
    }

    fn put_thumbnails(&self, id: &str, thumbnails: &[(u64, &[u8])]) -> Result<(), StoreError> {
        let previews = thumbnail_records(id, thumbnails.iter().copied());
        self.write(|txn| {
            let row = Self::row(&txn.open_table(SESSIONS)?, id)?
                .ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
            if let Some(&(seq, _)) = previews.iter().find(|(seq, _)| *seq >= row.frames) {
                return Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq: seq });
            }
            let mut table = txn.open_table(THUMBNAILS)?;
            for (seq, record) in &previews {
                table.insert(keys::numbered(id, *seq).as_slice(), record.as_slice())?;
            }
            Ok(())
        })
    }

    fn thumbnail(&self, id: &str, seq: u64) -> Result<Option<Vec<u8>>, StoreError> {
        self.read(|txn| {
            let table = txn.open_table(THUMBNAILS)?;
            let key = keys::numbered(id, seq);
            let record = table.get(key.as_slice())?;
            record
                .map(|v| {
                    decode_at::<Vec<u8>>(THUMBNAIL, &key, v.value())
                        .map_err(|e| e.at(format!("session {id:?} place {seq}")))
                })
                .transpose()
        })
    }

    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        let frames = mapper.places().len() as u64;
        let key = keys::session(id);
        // Encoded before the transaction: the single writer is not held while it runs.
        let bytes = encode_at(SNAPSHOT, &key, &SnapshotRef { frames, mapper })?;
        let header = SnapshotHeader { frames, chunks: bytes.chunks(CHUNK).len() as u32, bytes: bytes.len() as u64 };
        let header_record = encode_at(SNAPSHOT_HEADER, &key, &header)?;
        self.write(|txn| {
            let sessions = txn.open_table(SESSIONS)?;
            let row = Self::row(&sessions, id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
            if frames > row.frames {
                return Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq: frames });
            }
            let mut headers = txn.open_table(SNAPSHOTS)?;
            let current = headers
                .get(key.as_slice())?
                .map(|v| decode_at::<SnapshotHeader>(SNAPSHOT_HEADER, &key, v.value()))
                .transpose();
            // An older snapshot finishing late must not replace a newer one. (An unreadable
            // header is replaced: it is of no use.)
            if matches!(current, Ok(Some(h)) if h.frames >= frames) {
                return Ok(());
            }
            let mut chunks = txn.open_table(SNAPSHOT_CHUNKS)?;
            let (lo, hi) = keys::numbered_range(id.as_bytes());
            chunks.retain_in(lo.as_slice()..=hi.as_slice(), |_, _| false)?;
            for (i, chunk) in (0u64..).zip(bytes.chunks(CHUNK)) {
                chunks.insert(keys::numbered(id, i).as_slice(), chunk)?;
            }
            headers.insert(key.as_slice(), header_record.as_slice())?;
            Ok(())
        })
    }

    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError> {
        self.read(|txn| load_in(txn, id))
    }

    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        let (rows, bad) = self.rows()?;
        for (id, e) in &bad {
            tracing::debug!(session = %id, error = %e, "unreadable session row; not listed");
        }
        let mut all: Vec<SessionSummary> = rows.iter().map(SessionRow::summary).collect();
        all.sort_by(|a, b| (a.created_at_ms, &a.id).cmp(&(b.created_at_ms, &b.id)));
        Ok(all)
    }

    /// The rows that cannot be read, and the sessions whose frames are stored without a
    /// readable row (their key damaged): every session the store holds is either listed or
    /// here.
    fn list_unreadable(&self) -> Result<Vec<FailedRestore>, StoreError> {
        let (rows, mut bad) = self.rows()?;
        let known: BTreeSet<String> =
            rows.iter().map(|r| r.meta.id.clone()).chain(bad.iter().map(|(id, _)| id.clone())).collect();
        bad.extend(self.orphans(&known)?);
        Ok(bad)
    }

    fn restore_all(&self) -> Result<(Vec<RestoredSession>, Vec<FailedRestore>), StoreError> {
        let (restored, failed) = restore_each(self)?;
        *self.failed.lock().unwrap_or_else(|e| e.into_inner()) =
            failed.iter().map(|(id, e)| (id.clone(), e.to_string())).collect();
        Ok((restored, failed))
    }

    fn failed_sessions(&self) -> Vec<(String, String)> {
        self.failed.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Deletes everything stored under the id; an id of a damaged key
    /// ([`keys::damaged_key_id`]) deletes what is stored under those raw bytes.
    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let raw = keys::session_key_of(id);
        let existed = self.write(|txn| delete_in(txn, &raw))?;
        self.failed.lock().unwrap_or_else(|e| e.into_inner()).retain(|(f, _)| f != id);
        Ok(existed)
    }

    fn expire(&self, idle_before_ms: u64) -> Result<Vec<String>, StoreError> {
        // Candidates from a read (an unreadable row is skipped, kept for inspection, so it
        // cannot stop expiry of the others), each checked again in the deleting
        // transaction: the check and the deletion see the same state.
        let (rows, _) = self.rows()?;
        let idle: Vec<String> =
            rows.into_iter().filter(|r| r.last_active_ms < idle_before_ms).map(|r| r.meta.id).collect();
        if idle.is_empty() {
            return Ok(idle);
        }
        self.write(|txn| {
            let mut gone = Vec::new();
            for id in idle {
                let still = matches!(Self::row(&txn.open_table(SESSIONS)?, &id), Ok(Some(r)) if r.last_active_ms < idle_before_ms);
                if still {
                    delete_in(txn, id.as_bytes())?;
                    gone.push(id);
                }
            }
            Ok(gone)
        })
    }

    /// Reads the row and every frame record under the id one by one, keeping what decodes.
    fn salvage(&self, id: &str) -> Result<Option<Salvage>, StoreError> {
        let raw = keys::session_key_of(id);
        self.read(|txn| {
            let row = txn
                .open_table(SESSIONS)?
                .get(raw.as_slice())?
                .map(|v| decode_at::<SessionRow>(ROW, &raw, v.value()).map_err(|e| e.to_string()));
            let log = txn.open_table(FRAMES)?;
            let (lo, hi) = keys::numbered_range(&raw);
            let mut frames = Vec::new();
            let mut iter = log.range(lo.as_slice()..=hi.as_slice())?;
            loop {
                let next = quietly(|| next_entry(&mut iter));
                let (key, value) = match next {
                    Ok(Ok(Some(entry))) => entry,
                    Ok(Ok(None)) => break,
                    Ok(Err(e)) => {
                        frames.push((frames.last().map_or(0, |(s, _): &(u64, _)| s + 1), Err(e.to_string())));
                        break;
                    }
                    Err(panic) => {
                        let next_seq = frames.last().map_or(0, |(s, _): &(u64, _)| s + 1);
                        frames.push((next_seq, Err(engine_panic(panic).to_string())));
                        break;
                    }
                };
                let Ok((_, seq)) = keys::split_numbered(&key) else { continue };
                frames.push((seq, decode_at::<FrameInput>(FRAME, &key, &value).map_err(|e| e.to_string())));
            }
            if row.is_none() && frames.is_empty() {
                return Ok(None);
            }
            let (meta, frames_recorded, last_active_ms) = match row {
                Some(Ok(r)) => (Ok(r.meta), Some(r.frames), Some(r.last_active_ms)),
                Some(Err(e)) => (Err(e), None, None),
                None => (Err("no session row is stored under this id".to_string()), None, None),
            };
            Ok(Some(Salvage { id: id.to_string(), meta, frames_recorded, last_active_ms, frames }))
        })
    }
}

fn load_in(txn: &redb::ReadTransaction, id: &str) -> Result<Option<StoredSession>, StoreError> {
    let Some(row) = RedbStore::row(&txn.open_table(SESSIONS)?, id)? else { return Ok(None) };
    // A snapshot is only a shortcut: one this build cannot read means a longer replay.
    let snapshot = match read_snapshot(txn, id) {
        Ok(Some(s)) if s.frames <= row.frames => Some(s),
        Ok(Some(s)) => {
            tracing::warn!(
                session = id,
                snapshot_frames = s.frames,
                frames = row.frames,
                "snapshot is ahead of the log; replaying the whole log"
            );
            None
        }
        Ok(None) => None,
        Err(e) => {
            tracing::warn!(session = id, error = %e, "unreadable snapshot; replaying the whole log");
            None
        }
    };
    let start = snapshot.as_ref().map_or(0, |s| s.frames);
    let log = txn.open_table(FRAMES)?;
    let mut tail = Vec::with_capacity(((row.frames - start) as usize).min(RESERVE_LIMIT));
    let (lo, hi) = (keys::numbered(id, start), keys::numbered(id, row.frames));
    let mut expected = start;
    for entry in log.range(lo.as_slice()..hi.as_slice())? {
        let (key, value) = entry?;
        let key = key.value();
        let seq = match keys::parse_numbered(key) {
            Ok((owner, seq)) if owner == id => seq,
            Ok((owner, seq)) => {
                return Err(StoreError::Corrupt {
                    what: "frame log",
                    detail: format!("session {id:?}: frame {expected} is stored under session {owner:?} place {seq}"),
                })
            }
            Err(e) => return Err(e.at(format!("session {id:?} frame {expected}"))),
        };
        if seq != expected {
            return Err(StoreError::Corrupt {
                what: "frame log",
                detail: format!("session {id:?}: frame {expected} is missing (next is {seq})"),
            });
        }
        tail.push(decode_at(FRAME, key, value.value()).map_err(|e| e.at(format!("session {id:?} frame {seq}")))?);
        expected += 1;
    }
    if expected != row.frames {
        return Err(StoreError::Corrupt {
            what: "frame log",
            detail: format!("session {id:?}: {} frames are recorded, frame {expected} is missing", row.frames),
        });
    }
    Ok(Some(StoredSession { frames: row.frames, last_active_ms: row.last_active_ms, meta: row.meta, snapshot, tail }))
}

fn read_snapshot(txn: &redb::ReadTransaction, id: &str) -> Result<Option<Snapshot>, StoreError> {
    let key = keys::session(id);
    let Some(header) = txn
        .open_table(SNAPSHOTS)?
        .get(key.as_slice())?
        .map(|v| decode_at::<SnapshotHeader>(SNAPSHOT_HEADER, &key, v.value()))
        .transpose()?
    else {
        return Ok(None);
    };
    let mut bytes = Vec::with_capacity((header.bytes as usize).min(CHUNK * 64));
    let (lo, hi) = (keys::numbered(id, 0), keys::numbered(id, header.chunks as u64));
    for (expected, entry) in (0u64..).zip(txn.open_table(SNAPSHOT_CHUNKS)?.range(lo.as_slice()..hi.as_slice())?) {
        let (k, v) = entry?;
        if keys::parse_numbered(k.value()).ok() != Some((id, expected)) {
            return Err(StoreError::Corrupt { what: "snapshot", detail: format!("chunk {expected} is missing") });
        }
        bytes.extend_from_slice(v.value());
    }
    if bytes.len() as u64 != header.bytes {
        return Err(StoreError::Corrupt {
            what: "snapshot",
            detail: format!("{} of {} bytes present", bytes.len(), header.bytes),
        });
    }
    decode_at(SNAPSHOT, &key, &bytes).map(Some)
}

/// Deletes everything stored under the session key `raw` (an id's bytes, or a damaged key's).
fn delete_in(txn: &redb::WriteTransaction, raw: &[u8]) -> Result<bool, StoreError> {
    let existed = txn.open_table(SESSIONS)?.remove(raw)?.is_some();
    txn.open_table(SNAPSHOTS)?.remove(raw)?;
    let (lo, hi) = keys::numbered_range(raw);
    let mut any = false;
    for table in [SNAPSHOT_CHUNKS, FRAMES, THUMBNAILS] {
        txn.open_table(table)?.retain_in(lo.as_slice()..=hi.as_slice(), |_, _| {
            any = true;
            false
        })?;
    }
    Ok(existed || any)
}

/// An append's records, encoded before its transaction.
struct EncodedAppend {
    frames: Vec<(Vec<u8>, Vec<u8>)>,
    previews: Vec<(u64, Vec<u8>)>,
}

impl EncodedAppend {
    fn new(a: &Append<'_>) -> Result<EncodedAppend, StoreError> {
        let frames = (a.first_seq..)
            .zip(a.frames)
            .map(|(seq, f)| {
                let key = keys::numbered(a.id, seq);
                encode_at(FRAME, &key, f).map(|record| (key, record))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let previews =
            thumbnail_records(a.id, (a.first_seq..).zip(a.thumbnails).filter_map(|(seq, t)| Some((seq, (*t)?))));
        Ok(EncodedAppend { frames, previews })
    }
}

/// Writes one append in `txn`. The inner error refuses this append alone and is returned
/// before anything is written; the outer one (the database failing) fails the transaction.
fn append_in(
    txn: &redb::WriteTransaction,
    a: &Append<'_>,
    encoded: &EncodedAppend,
) -> Result<Result<(), StoreError>, StoreError> {
    let (id, first_seq) = (a.id, a.first_seq);
    let mut sessions = txn.open_table(SESSIONS)?;
    let mut row = match RedbStore::row(&sessions, id) {
        Ok(Some(row)) => row,
        Ok(None) => return Ok(Err(StoreError::SessionNotFound(id.to_string()))),
        Err(e @ StoreError::Database(_)) => return Err(e),
        // This session's row is damaged: its append fails alone.
        Err(e) => return Ok(Err(e)),
    };
    if row.frames != first_seq {
        return Ok(Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq }));
    }
    let records = &encoded.frames;
    let mut log = txn.open_table(FRAMES)?;
    for (key, record) in records {
        log.insert(key.as_slice(), record.as_slice())?;
    }
    let mut table = txn.open_table(THUMBNAILS)?;
    for (seq, record) in encoded.previews.iter().filter(|(seq, _)| *seq < first_seq + records.len() as u64) {
        table.insert(keys::numbered(id, *seq).as_slice(), record.as_slice())?;
    }
    row.frames += records.len() as u64;
    row.last_active_ms = row.last_active_ms.max(a.now_ms);
    let key = keys::session(id);
    sessions.insert(key.as_slice(), encode_at(ROW, &key, &row)?.as_slice())?;
    Ok(Ok(()))
}

/// Previews as store records. One that cannot be encoded is left out (the viewer shows a
/// placeholder): a preview must never cost its frame.
fn thumbnail_records<'a>(id: &str, previews: impl Iterator<Item = (u64, &'a [u8])>) -> Vec<(u64, Vec<u8>)> {
    previews
        .filter_map(|(seq, jpeg)| match encode_at(THUMBNAIL, &keys::numbered(id, seq), &jpeg) {
            Ok(record) => Some((seq, record)),
            Err(e) => {
                tracing::warn!(session = id, seq, error = %e, "thumbnail not stored");
                None
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{DetectionInput, MapperConfig};
    use crate::store::codec::encode_unbound;

    fn frames(seed: usize, n: usize) -> Vec<FrameInput> {
        (0..n)
            .map(|k| FrameInput {
                frame_id: format!("f{k}"),
                place: (0..8).map(|d| (((d * 5 + k * 3 + seed) % 7) as f32) - 3.0).collect(),
                detections: vec![DetectionInput {
                    bbox: [1.0, 2.0, 20.0, 30.0],
                    vector: (0..4).map(|d| (((d + k + seed) % 3) as f32) - 1.0).collect(),
                    label: Some(2),
                    score: Some(0.8),
                    uniq: None,
                }],
                image_size: (32, 24),
            })
            .collect()
    }

    fn config() -> MapperConfig {
        MapperConfig { pp_threshold: 0.3, object_threshold: 0.2 }
    }

    fn replay(frames: &[FrameInput]) -> Mapper {
        let mut m = Mapper::new(config());
        for f in frames {
            m.update(f.clone()).unwrap();
        }
        m
    }

    fn json(m: &Mapper) -> String {
        serde_json::to_string(m).unwrap()
    }

    /// A file as layout 1 wrote it: `&str` keys, format-2 records, a snapshot after two
    /// frames and a preview of frame 0 per session.
    fn write_layout_1(path: &Path, sessions: &[(&str, Vec<FrameInput>)]) {
        let db = Database::create(path).unwrap();
        let txn = db.begin_write().unwrap();
        {
            let mut rows = txn.open_table(v1::SESSIONS).unwrap();
            let mut log = txn.open_table(v1::FRAMES).unwrap();
            let mut previews = txn.open_table(v1::THUMBNAILS).unwrap();
            let mut headers = txn.open_table(v1::SNAPSHOTS).unwrap();
            let mut chunks = txn.open_table(v1::SNAPSHOT_CHUNKS).unwrap();
            for (id, frames) in sessions {
                let meta =
                    SessionMeta { id: id.to_string(), mapper: config(), settings: "{}".into(), created_at_ms: 3 };
                let row = SessionRow { meta, frames: frames.len() as u64, last_active_ms: 9 };
                rows.insert(*id, encode_unbound(&row).as_slice()).unwrap();
                for (seq, f) in (0u64..).zip(frames) {
                    log.insert((*id, seq), encode_unbound(f).as_slice()).unwrap();
                }
                previews.insert((*id, 0), encode_unbound(&b"jpeg-0".as_slice()).as_slice()).unwrap();
                let snapshot = encode_unbound(&SnapshotRef { frames: 2, mapper: &replay(&frames[..2]) });
                let header = SnapshotHeader { frames: 2, chunks: 1, bytes: snapshot.len() as u64 };
                chunks.insert((*id, 0), snapshot.as_slice()).unwrap();
                headers.insert(*id, encode_unbound(&header).as_slice()).unwrap();
            }
        }
        txn.commit().unwrap();
    }

    #[test]
    fn a_layout_1_file_moves_to_layout_2_whole() {
        let dir = tempfile::tempdir().unwrap();
        let sessions = [("one", frames(1, 5)), ("twö", frames(2, 3))];
        write_layout_1(&dir.path().join(FILE_NAME), &sessions);
        let store = RedbStore::open(dir.path()).unwrap();
        let names: BTreeSet<String> =
            store.read(|txn| Ok(txn.list_tables()?.map(|t| t.name().to_string()).collect())).unwrap();
        assert!(names.contains("sessions.v2") && !names.contains("sessions"), "{names:?}");
        let (restored, failed) = store.restore_all().unwrap();
        assert!(failed.is_empty(), "{failed:?}");
        assert_eq!(restored.len(), 2);
        for (id, frames) in &sessions {
            let r = restored.iter().find(|r| r.meta.id == *id).unwrap();
            assert_eq!(json(&r.mapper), json(&replay(frames)), "{id}");
            assert!(store.load(id).unwrap().unwrap().snapshot.is_some(), "{id}: the snapshot moved too");
            assert_eq!(store.thumbnail(id, 0).unwrap().as_deref(), Some(b"jpeg-0".as_slice()));
        }
        // And it goes on as any layout-2 store.
        store.append("one", 5, &frames(1, 6)[5..], 10).unwrap();
        drop(store);
        let store = RedbStore::open(dir.path()).unwrap();
        assert_eq!(json(&store.load("one").unwrap().unwrap().restore().unwrap()), json(&replay(&frames(1, 6))));
    }

    /// Layout 1's keys are what panicked: a damaged id byte at each place it is stored.
    #[test]
    fn a_damaged_layout_1_key_costs_at_most_its_session() {
        let dir = tempfile::tempdir().unwrap();
        let sessions = [("sé1", frames(3, 4)), ("ok", frames(4, 4))];
        let path = dir.path().join(FILE_NAME);
        write_layout_1(&path, &sessions);
        let pristine = std::fs::read(&path).unwrap();
        let needle = "sé1".as_bytes();
        let spots: Vec<usize> =
            (0..pristine.len() - needle.len()).filter(|&i| &pristine[i..i + needle.len()] == needle).collect();
        assert!(spots.len() >= 4, "the id is stored in keys and rows: {spots:?}");
        let mut reported = 0;
        for &at in &spots {
            let mut damaged = pristine.clone();
            damaged[at + 2] ^= 0x80; // the second byte of "é": no longer UTF-8
            std::fs::write(&path, &damaged).unwrap();
            let store = match RedbStore::open(dir.path()) {
                Ok(store) => store,
                Err(e) => panic!("spot {at}: {e}"),
            };
            let (restored, failed) = store.restore_all().unwrap();
            for r in &restored {
                let (_, frames) = sessions.iter().find(|(id, _)| *id == r.meta.id).expect("a stored session");
                assert_eq!(json(&r.mapper), json(&replay(frames)), "spot {at}: {} is served as stored", r.meta.id);
            }
            assert!(restored.iter().any(|r| r.meta.id == "ok"), "spot {at}: the other session is served: {failed:?}");
            reported += usize::from(!failed.is_empty());
        }
        assert!(reported > 0, "some spot must have damaged the session");
    }

    #[test]
    fn a_key_that_names_no_session_is_listed_by_its_bytes_and_deletable() {
        let dir = tempfile::tempdir().unwrap();
        let store = RedbStore::open(dir.path()).unwrap();
        for id in ["good", "bad"] {
            let meta = SessionMeta { id: id.into(), mapper: config(), settings: "{}".into(), created_at_ms: 1 };
            store.create(&meta).unwrap();
            store.append(id, 0, &frames(5, 3), 2).unwrap();
        }
        // The row of "bad" under a key that is no UTF-8: its checksum (bound to "bad") fails
        // and its frames are found without a row.
        let raw = b"b\xffd".to_vec();
        store
            .write(|txn| {
                let mut rows = txn.open_table(SESSIONS)?;
                let row = rows.remove(b"bad".as_slice())?.map(|v| v.value().to_vec()).unwrap();
                rows.insert(raw.as_slice(), row.as_slice())?;
                Ok(())
            })
            .unwrap();
        let (restored, failed) = store.restore_all().unwrap();
        assert_eq!(restored.iter().map(|r| r.meta.id.as_str()).collect::<Vec<_>>(), ["good"]);
        let ids: BTreeSet<&str> = failed.iter().map(|(id, _)| id.as_str()).collect();
        assert_eq!(ids, BTreeSet::from(["bad", "key:62ff64"]), "{failed:?}");
        assert!(store.delete("key:62ff64").unwrap());
        assert!(store.delete("bad").unwrap());
        let (restored, failed) = store.restore_all().unwrap();
        assert_eq!((restored.len(), failed.len()), (1, 0), "{failed:?}");
    }
}
