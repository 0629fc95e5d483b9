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

use std::path::{Path, PathBuf};

use redb::{Database, Durability, ReadableTable, ReadableTableMetadata, TableDefinition};
use serde::{Deserialize, Serialize};

use crate::graph::mapper::{FrameInput, Mapper};
use crate::store::codec::{decode, encode};
use crate::store::{SessionMeta, SessionStore, SessionSummary, Snapshot, StoreError, StoredSession};

const SESSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("sessions");
const FRAMES: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("frames");
const SNAPSHOTS: TableDefinition<&str, &[u8]> = TableDefinition::new("snapshots");
const SNAPSHOT_CHUNKS: TableDefinition<(&str, u32), &[u8]> = TableDefinition::new("snapshot_chunks");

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

pub struct RedbStore {
    db: Database,
    path: PathBuf,
}

impl RedbStore {
    /// Opens (or creates) `<dir>/sessions.redb`, creating `dir` if needed. After a crash
    /// redb repairs the file here, before the first request.
    pub fn open(dir: &Path) -> Result<RedbStore, StoreError> {
        std::fs::create_dir_all(dir).map_err(|e| StoreError::Database(format!("creating {}: {e}", dir.display())))?;
        let path = dir.join(FILE_NAME);
        let db =
            Database::create(&path).map_err(|e| StoreError::Database(format!("opening {}: {e}", path.display())))?;
        let store = RedbStore { db, path };
        // Create the tables once, so read transactions never meet a missing table.
        store.write(|txn| {
            txn.open_table(SESSIONS)?;
            txn.open_table(FRAMES)?;
            txn.open_table(SNAPSHOTS)?;
            txn.open_table(SNAPSHOT_CHUNKS)?;
            Ok(())
        })?;
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs `f` in one write transaction, committed durably if it returns Ok and rolled
    /// back (dropped uncommitted) otherwise.
    fn write<T>(&self, f: impl FnOnce(&redb::WriteTransaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        let mut txn = self.db.begin_write()?;
        txn.set_durability(Durability::Immediate);
        let out = f(&txn)?;
        txn.commit()?;
        Ok(out)
    }

    fn row(
        table: &impl ReadableTable<&'static str, &'static [u8]>,
        id: &str,
    ) -> Result<Option<SessionRow>, StoreError> {
        table.get(id)?.map(|v| decode("session row", v.value())).transpose()
    }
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

    fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError> {
        // Encode outside the transaction: the single writer is held only for the writes.
        let records = frames.iter().map(|f| encode("frame", f)).collect::<Result<Vec<_>, _>>()?;
        self.write(|txn| {
            let mut sessions = txn.open_table(SESSIONS)?;
            let mut row = Self::row(&sessions, id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
            if row.frames != first_seq {
                return Err(StoreError::OutOfOrder { session: id.to_string(), stored: row.frames, first_seq });
            }
            let mut log = txn.open_table(FRAMES)?;
            for (seq, record) in (first_seq..).zip(&records) {
                log.insert((id, seq), record.as_slice())?;
            }
            row.frames += records.len() as u64;
            row.last_active_ms = row.last_active_ms.max(now_ms);
            sessions.insert(id, encode("session row", &row)?.as_slice())?;
            Ok(())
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
        let txn = self.db.begin_read()?;
        let Some(row) = Self::row(&txn.open_table(SESSIONS)?, id)? else { return Ok(None) };
        // A snapshot is only a shortcut: one this build cannot read means a longer replay.
        let snapshot = match read_snapshot(&txn, id) {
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
        Ok(Some(StoredSession {
            frames: row.frames,
            last_active_ms: row.last_active_ms,
            meta: row.meta,
            snapshot,
            tail,
        }))
    }

    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        let txn = self.db.begin_read()?;
        let sessions = txn.open_table(SESSIONS)?;
        let mut all = Vec::with_capacity(sessions.len()? as usize);
        for entry in sessions.iter()? {
            let (_, value) = entry?;
            all.push(decode::<SessionRow>("session row", value.value())?.summary());
        }
        all.sort_by(|a, b| (a.created_at_ms, &a.id).cmp(&(b.created_at_ms, &b.id)));
        Ok(all)
    }

    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        self.write(|txn| delete_in(txn, id))
    }

    fn expire(&self, idle_before_ms: u64) -> Result<Vec<String>, StoreError> {
        // One transaction: the check and the deletion see the same state.
        self.write(|txn| {
            let idle: Vec<String> = {
                let sessions = txn.open_table(SESSIONS)?;
                let mut idle = Vec::new();
                for entry in sessions.iter()? {
                    let (key, value) = entry?;
                    let row: SessionRow = decode("session row", value.value())?;
                    if row.last_active_ms < idle_before_ms {
                        idle.push(key.value().to_string());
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
    Ok(existed)
}

/// [`Snapshot`]'s layout, borrowing the mapper so saving does not clone it.
#[derive(Serialize)]
struct SnapshotRef<'a> {
    frames: u64,
    mapper: &'a Mapper,
}
