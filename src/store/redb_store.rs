//! The default store: one redb file (`<data-dir>/sessions.redb`). redb commits are ACID
//! and, with `Durability::Immediate`, fsync'd before `commit` returns, so an acknowledged
//! append survives a crash and an interrupted one leaves no trace. redb also locks the file,
//! so two servers cannot share a data dir by accident.
//!
//! Tables:
//! - `sessions`: id -> [`SessionRow`] (meta, stored frame count, last activity);
//! - `frames`: (id, place index) -> [`FrameInput`], the append-only log;
//! - `snapshots`: id -> [`SnapshotHeader`] of the latest snapshot;
//! - `snapshot_chunks`: (id, chunk) -> its bytes, in [`CHUNK`]-sized pieces. One value per
//!   snapshot would need one contiguous region of the file per size, and a growing session
//!   would leave a trail of freed regions too small for the next one (measured: 2 GiB for
//!   one hour-long session); small chunks reuse the freed space.
//! - `thumbnails`: (id, place index) -> the frame's JPEG preview (a `codec` record, a few
//!   kB), written in the transaction that appends the frame and deleted with the session;
//!   read one at a time by the viewer, never at restore.
//!
//! Faults: an existing file is only ever opened, never initialised (a zero-length or
//! foreign file is an error, not an empty store). After a failed write (a full disk, an
//! I/O error) redb refuses every later transaction until the database is reopened, so the
//! store drops and reopens it by itself before the next operation (at most every
//! [`REOPEN_INTERVAL`]); until that succeeds operations fail with `Database` (503).

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, RwLock};
use std::time::{Duration, Instant};

use redb::backends::FileBackend;
use redb::{Database, Durability, ReadableTable, ReadableTableMetadata, StorageBackend, TableDefinition};
use serde::{Deserialize, Serialize};

use crate::graph::mapper::{FrameInput, Mapper};
use crate::store::codec::{decode, encode, SnapshotRef};
use crate::store::{
    restore_each, Append, FailedRestore, RestoredSession, SessionMeta, SessionStore, SessionSummary, Snapshot,
    StoreError, StoredSession,
};

const SESSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("sessions");
const FRAMES: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("frames");
const SNAPSHOTS: TableDefinition<&str, &[u8]> = TableDefinition::new("snapshots");
const SNAPSHOT_CHUNKS: TableDefinition<(&str, u32), &[u8]> = TableDefinition::new("snapshot_chunks");
const THUMBNAILS: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("thumbnails");

/// Snapshot chunk size.
pub const CHUNK: usize = 1 << 20;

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

/// Every redb error type becomes `StoreError::Database` with its message.
macro_rules! database_errors {
    ($($t:ty),*) => {$(
        impl From<$t> for StoreError {
            fn from(e: $t) -> StoreError {
                StoreError::Database(e.to_string())
            }
        }
    )*};
}
database_errors!(redb::DatabaseError, redb::TransactionError, redb::TableError, redb::StorageError, redb::CommitError);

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
    last_reopen: Mutex<Option<Instant>>,
    path: PathBuf,
    wrap: Box<WrapBackend>,
    /// Sessions [`SessionStore::restore_all`] could not rebuild, with why (until deleted).
    failed: Mutex<Vec<(String, String)>>,
}

impl RedbStore {
    /// Opens `<dir>/sessions.redb`, creating `dir` and the file only if the file is missing.
    /// After a crash redb repairs the file here, before the first request. A file that is
    /// not a valid database (zero-length, truncated, foreign) is an error and is left as it
    /// is: replacing it with an empty store would silently drop every session in it.
    pub fn open(dir: &Path) -> Result<RedbStore, StoreError> {
        Self::open_with_backend(dir, |file| Box::new(file))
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
            last_reopen: Mutex::new(None),
            path,
            wrap,
            failed: Mutex::new(Vec::new()),
        };
        // Create the tables once, so read transactions never meet a missing table.
        store.write(|txn| {
            txn.open_table(SESSIONS)?;
            txn.open_table(FRAMES)?;
            txn.open_table(SNAPSHOTS)?;
            txn.open_table(SNAPSHOT_CHUNKS)?;
            txn.open_table(THUMBNAILS)?;
            Ok(())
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

    /// Drops the failed database and opens the file again (redb repairs it), at most once
    /// per [`REOPEN_INTERVAL`].
    fn reopen(&self) -> Result<(), StoreError> {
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
        *db = None;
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
    /// `Database` error from `f` (I/O, full disk) marks it for reopening.
    fn with_db<T>(&self, f: impl FnOnce(&Database) -> Result<T, StoreError>) -> Result<T, StoreError> {
        if self.is_broken() {
            self.reopen()?;
        }
        let guard = self.db.read().unwrap_or_else(|e| e.into_inner());
        let db = guard.as_ref().ok_or_else(|| StoreError::Database("unavailable: being reopened".into()))?;
        let out = f(db);
        if let Err(StoreError::Database(e)) = &out {
            if !self.broken.swap(true, Ordering::AcqRel) {
                tracing::error!(path = %self.path.display(), error = %e, "session store failed; it will be reopened");
            }
        }
        out
    }

    /// Runs `f` in one write transaction, committed durably if it returns Ok and rolled
    /// back (dropped uncommitted) otherwise.
    fn write<T>(&self, f: impl FnOnce(&redb::WriteTransaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        self.with_db(|db| {
            let mut txn = db.begin_write()?;
            txn.set_durability(Durability::Immediate);
            let out = f(&txn)?;
            txn.commit()?;
            Ok(out)
        })
    }

    fn read<T>(&self, f: impl FnOnce(&redb::ReadTransaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        self.with_db(|db| f(&db.begin_read()?))
    }

    fn row(
        table: &impl ReadableTable<&'static str, &'static [u8]>,
        id: &str,
    ) -> Result<Option<SessionRow>, StoreError> {
        table.get(id)?.map(|v| decode("session row", v.value())).transpose()
    }

    /// Every session row: the decodable ones, and the ids of those that are not, with why.
    fn rows(&self) -> Result<(Vec<SessionRow>, Vec<FailedRestore>), StoreError> {
        self.read(|txn| {
            let sessions = txn.open_table(SESSIONS)?;
            let mut rows = Vec::with_capacity(sessions.len()? as usize);
            let mut bad = Vec::new();
            for entry in sessions.iter()? {
                let (key, value) = entry?;
                match decode::<SessionRow>("session row", value.value()) {
                    Ok(row) => rows.push(row),
                    Err(e) => bad.push((key.value().to_string(), e)),
                }
            }
            Ok((rows, bad))
        })
    }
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

thread_local! {
    /// Set while [`quietly`] runs on this thread.
    static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f`, turning a panic into `Err(its message)` without the panic hook printing it
/// (a damaged file must give one error line, not a backtrace). Panics on other threads
/// still reach the previous hook.
fn quietly<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(|q| q.get()) {
                previous(info);
            }
        }));
    });
    QUIET.with(|q| q.set(true));
    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(false));
    out.map_err(|payload| {
        payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown failure".into())
    })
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
        let row =
            encode("session row", &SessionRow { meta: meta.clone(), frames: 0, last_active_ms: meta.created_at_ms })?;
        self.write(|txn| {
            let mut sessions = txn.open_table(SESSIONS)?;
            if sessions.get(meta.id.as_str())?.is_some() {
                return Err(StoreError::SessionExists(meta.id.clone()));
            }
            sessions.insert(meta.id.as_str(), row.as_slice())?;
            Ok(())
        })
    }

    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        self.write(|txn| {
            let mut sessions = txn.open_table(SESSIONS)?;
            let mut row =
                Self::row(&sessions, &meta.id)?.ok_or_else(|| StoreError::SessionNotFound(meta.id.clone()))?;
            row.meta = meta.clone();
            let bytes = encode("session row", &row)?;
            sessions.insert(meta.id.as_str(), bytes.as_slice())?;
            Ok(())
        })
    }

    fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError> {
        self.append_with_thumbnails(id, first_seq, frames, &[], now_ms)
    }

    /// One transaction for the frames and their previews: no second commit (fsync) per
    /// append, and no preview without its frame.
    fn append_with_thumbnails(
        &self,
        id: &str,
        first_seq: u64,
        frames: &[FrameInput],
        thumbnails: &[Option<&[u8]>],
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let append = Append { id, first_seq, frames, thumbnails, now_ms };
        // Encode outside the transaction: the single writer is held only for the writes.
        let encoded = EncodedAppend::new(&append)?;
        self.write(|txn| append_in(txn, &append, &encoded)?)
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
                table.insert((id, *seq), record.as_slice())?;
            }
            Ok(())
        })
    }

    fn thumbnail(&self, id: &str, seq: u64) -> Result<Option<Vec<u8>>, StoreError> {
        self.read(|txn| {
            let table = txn.open_table(THUMBNAILS)?;
            let record = table.get((id, seq))?;
            record.map(|v| decode::<Vec<u8>>("thumbnail", v.value())).transpose()
        })
    }

    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        let frames = mapper.places().len() as u64;
        // Encoded before the transaction: the single writer is not held while it runs.
        let bytes = encode("snapshot", &SnapshotRef { frames, mapper })?;
        let header = SnapshotHeader { frames, chunks: bytes.chunks(CHUNK).len() as u32, bytes: bytes.len() as u64 };
        self.write(|txn| {
            let sessions = txn.open_table(SESSIONS)?;
            let row = Self::row(&sessions, id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
            if frames > row.frames {
                return Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq: frames });
            }
            let mut headers = txn.open_table(SNAPSHOTS)?;
            let current = headers.get(id)?.map(|v| decode::<SnapshotHeader>("snapshot header", v.value())).transpose();
            // An older snapshot finishing late must not replace a newer one. (An unreadable
            // header is replaced: it is of no use.)
            if matches!(current, Ok(Some(h)) if h.frames >= frames) {
                return Ok(());
            }
            let mut chunks = txn.open_table(SNAPSHOT_CHUNKS)?;
            chunks.retain_in((id, 0)..=(id, u32::MAX), |_, _| false)?;
            for (i, chunk) in (0u32..).zip(bytes.chunks(CHUNK)) {
                chunks.insert((id, i), chunk)?;
            }
            headers.insert(id, encode("snapshot header", &header)?.as_slice())?;
            Ok(())
        })
    }

    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError> {
        self.read(|txn| load_in(txn, id))
    }

    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        let (rows, bad) = self.rows()?;
        for (id, e) in &bad {
            tracing::warn!(session = %id, error = %e, "unreadable session row; not listed");
        }
        let mut all: Vec<SessionSummary> = rows.iter().map(SessionRow::summary).collect();
        all.sort_by(|a, b| (a.created_at_ms, &a.id).cmp(&(b.created_at_ms, &b.id)));
        Ok(all)
    }

    fn list_unreadable(&self) -> Result<Vec<FailedRestore>, StoreError> {
        Ok(self.rows()?.1)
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

    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let existed = self.write(|txn| delete_in(txn, id))?;
        self.failed.lock().unwrap_or_else(|e| e.into_inner()).retain(|(f, _)| f != id);
        Ok(existed)
    }

    fn expire(&self, idle_before_ms: u64) -> Result<Vec<String>, StoreError> {
        // One transaction: the check and the deletion see the same state. An unreadable
        // row is skipped (kept for inspection), so it cannot stop expiry of the others.
        self.write(|txn| {
            let idle: Vec<String> = {
                let sessions = txn.open_table(SESSIONS)?;
                let mut idle = Vec::new();
                for entry in sessions.iter()? {
                    let (key, value) = entry?;
                    match decode::<SessionRow>("session row", value.value()) {
                        Ok(row) if row.last_active_ms < idle_before_ms => idle.push(key.value().to_string()),
                        Ok(_) => {}
                        Err(e) => {
                            tracing::warn!(session = %key.value(), error = %e, "unreadable session row; not expired")
                        }
                    }
                }
                idle
            };
            for id in &idle {
                delete_in(txn, id)?;
            }
            Ok(idle)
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
    let mut tail = Vec::with_capacity((row.frames - start) as usize);
    for (expected, entry) in (start..).zip(log.range((id, start)..(id, row.frames))?) {
        let (key, value) = entry?;
        let seq = key.value().1;
        if seq != expected {
            return Err(StoreError::Corrupt {
                what: "frame log",
                detail: format!("session {id:?}: frame {expected} is missing (next is {seq})"),
            });
        }
        tail.push(decode("frame", value.value())?);
    }
    Ok(Some(StoredSession { frames: row.frames, last_active_ms: row.last_active_ms, meta: row.meta, snapshot, tail }))
}

fn read_snapshot(txn: &redb::ReadTransaction, id: &str) -> Result<Option<Snapshot>, StoreError> {
    let Some(header) = txn
        .open_table(SNAPSHOTS)?
        .get(id)?
        .map(|v| decode::<SnapshotHeader>("snapshot header", v.value()))
        .transpose()?
    else {
        return Ok(None);
    };
    let mut bytes = Vec::with_capacity(header.bytes as usize);
    for entry in txn.open_table(SNAPSHOT_CHUNKS)?.range((id, 0)..(id, header.chunks))? {
        bytes.extend_from_slice(entry?.1.value());
    }
    if bytes.len() as u64 != header.bytes {
        return Err(StoreError::Corrupt {
            what: "snapshot",
            detail: format!("{} of {} bytes present", bytes.len(), header.bytes),
        });
    }
    decode("snapshot", &bytes).map(Some)
}

fn delete_in(txn: &redb::WriteTransaction, id: &str) -> Result<bool, StoreError> {
    let existed = txn.open_table(SESSIONS)?.remove(id)?.is_some();
    txn.open_table(SNAPSHOTS)?.remove(id)?;
    txn.open_table(SNAPSHOT_CHUNKS)?.retain_in((id, 0)..=(id, u32::MAX), |_, _| false)?;
    txn.open_table(FRAMES)?.retain_in((id, 0)..=(id, u64::MAX), |_, _| false)?;
    txn.open_table(THUMBNAILS)?.retain_in((id, 0)..=(id, u64::MAX), |_, _| false)?;
    Ok(existed)
}

/// An append's records, encoded before its transaction.
struct EncodedAppend {
    frames: Vec<Vec<u8>>,
    previews: Vec<(u64, Vec<u8>)>,
}

impl EncodedAppend {
    fn new(a: &Append<'_>) -> Result<EncodedAppend, StoreError> {
        let frames = a.frames.iter().map(|f| encode("frame", f)).collect::<Result<Vec<_>, _>>()?;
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
    let Some(mut row) = RedbStore::row(&sessions, id)? else {
        return Ok(Err(StoreError::SessionNotFound(id.to_string())));
    };
    if row.frames != first_seq {
        return Ok(Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq }));
    }
    let records = &encoded.frames;
    let mut log = txn.open_table(FRAMES)?;
    for (seq, record) in (first_seq..).zip(records) {
        log.insert((id, seq), record.as_slice())?;
    }
    let mut table = txn.open_table(THUMBNAILS)?;
    for (seq, record) in encoded.previews.iter().filter(|(seq, _)| *seq < first_seq + records.len() as u64) {
        table.insert((id, *seq), record.as_slice())?;
    }
    row.frames += records.len() as u64;
    row.last_active_ms = row.last_active_ms.max(a.now_ms);
    sessions.insert(id, encode("session row", &row)?.as_slice())?;
    Ok(Ok(()))
}

/// Previews as store records. One that cannot be encoded is left out (the viewer shows a
/// placeholder): a preview must never cost its frame.
fn thumbnail_records<'a>(id: &str, previews: impl Iterator<Item = (u64, &'a [u8])>) -> Vec<(u64, Vec<u8>)> {
    previews
        .filter_map(|(seq, jpeg)| match encode("thumbnail", &jpeg) {
            Ok(record) => Some((seq, record)),
            Err(e) => {
                tracing::warn!(session = id, seq, error = %e, "thumbnail not stored");
                None
            }
        })
        .collect()
}
