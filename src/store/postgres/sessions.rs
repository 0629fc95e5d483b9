//! [`SessionStore`] on PostgreSQL: every write in one transaction that first checks this
//! replica's lease token (fencing), reads in one consistent snapshot.
//!
//! Every record is a `codec` record bound to its key (the session id, or the id and place
//! index, laid out as [`keys`] does for the embedded store), and every column is read with
//! `try_get`: a row changed by hand (a flipped byte, a record moved to another session or
//! place, a negative count, a NULL) is a `Corrupt` error of that session, never a panic
//! and never another session's data.

use crate::graph::mapper::Mapper;
use crate::store::codec::{decode_at, encode_at, SnapshotRef};
use crate::store::postgres::lease::fence;
use crate::store::postgres::{col, connection, count, PostgresStore};
use crate::store::{
    keys, Append, FailedRestore, Leases, RestoredSession, Salvage, SessionMeta, SessionStore, SessionSummary, Snapshot,
    StoreError, StoredSession,
};
use deadpool_postgres::Object;

/// A transaction that goes on only while `owner` holds `id` with `token` (see [`fence`]).
async fn begin_fenced<'a>(
    client: &'a mut Object,
    id: &str,
    owner: &str,
    token: i64,
) -> Result<deadpool_postgres::Transaction<'a>, StoreError> {
    let tx = client.transaction().await?;
    fence(&tx, id, owner, token).await?;
    Ok(tx)
}

/// The session's stored frame count, locking its row until the transaction ends.
async fn stored_frames(tx: &deadpool_postgres::Transaction<'_>, id: &str) -> Result<u64, StoreError> {
    let row = tx.query_opt("SELECT frames FROM msg_sessions WHERE id = $1 FOR UPDATE", &[&id]).await?;
    let row = row.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
    count(&row, 0, "session row").map_err(|e| e.at(format!("session {id:?}")))
}

/// Record kinds (part of each record's checksum: never rename one).
const META: &str = "session meta";
const FRAME: &str = "frame";
const SNAPSHOT: &str = "snapshot";
const THUMBNAIL: &str = "thumbnail";

/// One `msg_sessions` row as [`SessionStore::list`] shows it, every column checked.
fn summary(r: &tokio_postgres::Row) -> Result<SessionSummary, (String, StoreError)> {
    let id: String = col(r, 0, "session row").map_err(|e| (unreadable_id(r), e))?;
    let checked = || -> Result<SessionSummary, StoreError> {
        Ok(SessionSummary {
            frames: count(r, 1, "session row")?,
            created_at_ms: count(r, 2, "session row")?,
            last_active_ms: count(r, 3, "session row")?,
            id: id.clone(),
        })
    };
    checked().map_err(|e| (id.clone(), e.at(format!("session {id:?}"))))
}

/// How a row whose id column cannot be read is listed.
fn unreadable_id(r: &tokio_postgres::Row) -> String {
    match r.try_get::<_, Option<&[u8]>>(0) {
        Ok(Some(raw)) => keys::damaged_key_id(raw),
        _ => "table:msg_sessions".into(),
    }
}

/// The stored meta of session `id`, checked to be its own.
fn meta_of(id: &str, record: &[u8]) -> Result<SessionMeta, StoreError> {
    let meta: SessionMeta = decode_at(META, &keys::session(id), record).map_err(|e| e.at(format!("session {id:?}")))?;
    if meta.id != id {
        return Err(StoreError::Corrupt {
            what: META,
            detail: format!("session {id:?}: the stored meta names session {:?}", meta.id),
        });
    }
    Ok(meta)
}

impl SessionStore for PostgresStore {
    /// The session and this replica's lease of it, in one transaction.
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let record = encode_at(META, &keys::session(&meta.id), meta)?;
        let (id, created) = (meta.id.clone(), meta.created_at_ms as i64);
        let (owner, url, ttl) = (self.lease.owner_id.clone(), self.lease.owner_url(), self.lease.ttl_ms());
        let sent = std::time::Instant::now();
        let token = self.run(|pool| async move {
            let mut client = connection(&pool).await?;
            let tx = client.transaction().await?;
            let inserted = tx
                .execute(
                    "INSERT INTO msg_sessions (id, meta, frames, created_at_ms, last_active_ms)
                     VALUES ($1, $2, 0, $3, $3) ON CONFLICT (id) DO NOTHING",
                    &[&id, &record, &created],
                )
                .await?;
            if inserted == 0 {
                return Err(StoreError::SessionExists(id));
            }
            let token: i64 = col(
                &tx.query_one(
                    "INSERT INTO msg_leases (session_id, owner_id, owner_url, token, expires_at)
                     VALUES ($1, $2, $3, 1, now() + $4::bigint * interval '1 millisecond')
                     ON CONFLICT (session_id) DO UPDATE SET owner_id = EXCLUDED.owner_id,
                         owner_url = EXCLUDED.owner_url, token = msg_leases.token + 1,
                         expires_at = EXCLUDED.expires_at
                     RETURNING token",
                    &[&id, &owner, &url, &ttl],
                )
                .await?,
                0,
                "lease",
            )?;
            tx.commit().await?;
            Ok(token)
        })?;
        self.lease.hold(&meta.id, token, sent);
        Ok(())
    }

    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let record = encode_at(META, &keys::session(&meta.id), meta)?;
        let id = meta.id.clone();
        self.write(&meta.id, |pool, owner, token| async move {
            let mut client = connection(&pool).await?;
            let tx = begin_fenced(&mut client, &id, &owner, token).await?;
            if tx.execute("UPDATE msg_sessions SET meta = $2 WHERE id = $1", &[&id, &record]).await? == 0 {
                return Err(StoreError::SessionNotFound(id));
            }
            tx.commit().await?;
            Ok(())
        })
    }

    /// Each append in its own fenced transaction (each session's lease is checked by its own
    /// write): the frames, their previews and the new count in one commit.
    fn append_many(&self, appends: &[Append<'_>]) -> Vec<Result<(), StoreError>> {
        appends.iter().map(|a| self.append_one(a)).collect()
    }
    fn put_thumbnails(&self, id: &str, thumbnails: &[(u64, &[u8])]) -> Result<(), StoreError> {
        let mut seqs = Vec::with_capacity(thumbnails.len());
        let mut records = Vec::with_capacity(thumbnails.len());
        for &(seq, jpeg) in thumbnails {
            seqs.push(seq as i64);
            records.push(encode_at(THUMBNAIL, &keys::numbered(id, seq), &jpeg)?);
        }
        let id_owned = id.to_string();
        self.write(id, |pool, owner, token| async move {
            let id = id_owned;
            let mut client = connection(&pool).await?;
            let tx = begin_fenced(&mut client, &id, &owner, token).await?;
            let stored = stored_frames(&tx, &id).await?;
            if let Some(&seq) = seqs.iter().find(|&&s| s as u64 >= stored) {
                return Err(StoreError::OutOfOrder { session: id, stored, first_seq: seq as u64 });
            }
            upsert_thumbnails(&tx, &id, &seqs, &records).await?;
            tx.commit().await?;
            Ok(())
        })
    }

    fn thumbnail(&self, id: &str, seq: u64) -> Result<Option<Vec<u8>>, StoreError> {
        let id = id.to_string();
        self.run(|pool| async move {
            let client = connection(&pool).await?;
            let row = client
                .query_opt(
                    "SELECT record FROM msg_thumbnails WHERE session_id = $1 AND seq = $2",
                    &[&id, &(seq as i64)],
                )
                .await?;
            let Some(row) = row else { return Ok(None) };
            let record: &[u8] = col(&row, 0, THUMBNAIL)?;
            decode_at::<Vec<u8>>(THUMBNAIL, &keys::numbered(&id, seq), record)
                .map(Some)
                .map_err(|e| e.at(format!("session {id:?} place {seq}")))
        })
    }

    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        let frames = mapper.places().len() as u64;
        // Encoded before the transaction, so no row stays locked while it runs.
        let record = encode_at(SNAPSHOT, &keys::session(id), &SnapshotRef { frames, mapper })?;
        let id_owned = id.to_string();
        self.write(id, |pool, owner, token| async move {
            let id = id_owned;
            let mut client = connection(&pool).await?;
            let tx = begin_fenced(&mut client, &id, &owner, token).await?;
            let stored = stored_frames(&tx, &id).await?;
            if frames > stored {
                return Err(StoreError::OutOfOrder { session: id, stored, first_seq: frames });
            }
            // An older snapshot finishing late must not replace a newer one.
            tx.execute(
                "INSERT INTO msg_snapshots (session_id, frames, record) VALUES ($1, $2, $3)
                 ON CONFLICT (session_id) DO UPDATE SET frames = EXCLUDED.frames, record = EXCLUDED.record
                 WHERE msg_snapshots.frames < EXCLUDED.frames",
                &[&id, &(frames as i64), &record],
            )
            .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    /// One consistent read (REPEATABLE READ): the row, the snapshot and the frames after it.
    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError> {
        let id = id.to_string();
        self.run(|pool| async move {
            let mut client = connection(&pool).await?;
            let tx = client
                .build_transaction()
                .isolation_level(tokio_postgres::IsolationLevel::RepeatableRead)
                .read_only(true)
                .start()
                .await?;
            let Some(row) =
                tx.query_opt("SELECT meta, frames, last_active_ms FROM msg_sessions WHERE id = $1", &[&id]).await?
            else {
                return Ok(None);
            };
            let meta = meta_of(&id, col(&row, 0, META)?)?;
            let at = |e: StoreError| e.at(format!("session {id:?}"));
            let frames = count(&row, 1, "session row").map_err(at)?;
            let last_active_ms = count(&row, 2, "session row").map_err(at)?;
            let snapshot_row = tx.query_opt("SELECT record FROM msg_snapshots WHERE session_id = $1", &[&id]).await?;
            let key = keys::session(&id);
            let read_snapshot = |r: &tokio_postgres::Row| -> Result<Snapshot, StoreError> {
                decode_at::<Snapshot>(SNAPSHOT, &key, col(r, 0, SNAPSHOT)?)
            };
            // A snapshot is only a shortcut: one this build cannot read means a longer replay.
            let snapshot = match snapshot_row.as_ref().map(read_snapshot) {
                Some(Ok(s)) if s.frames <= frames => Some(s),
                Some(Ok(s)) => {
                    tracing::warn!(session = %id, snapshot_frames = s.frames, frames, "snapshot is ahead of the log; replaying the whole log");
                    None
                }
                Some(Err(e)) => {
                    tracing::warn!(session = %id, error = %e, "unreadable snapshot; replaying the whole log");
                    None
                }
                None => None,
            };
            let start = snapshot.as_ref().map_or(0, |s| s.frames);
            let rows = tx
                .query(
                    "SELECT seq, record FROM msg_frames WHERE session_id = $1 AND seq >= $2 AND seq < $3 ORDER BY seq",
                    &[&id, &(start as i64), &(frames as i64)],
                )
                .await?;
            let mut tail = Vec::with_capacity(rows.len());
            for (expected, r) in (start..).zip(&rows) {
                let seq = count(r, 0, FRAME).map_err(at)?;
                if seq != expected {
                    return Err(StoreError::Corrupt {
                        what: "frame log",
                        detail: format!("session {id:?}: frame {expected} is missing (next is {seq})"),
                    });
                }
                let record: &[u8] = col(r, 1, FRAME).map_err(at)?;
                tail.push(
                    decode_at(FRAME, &keys::numbered(&id, seq), record)
                        .map_err(|e| e.at(format!("session {id:?} frame {seq}")))?,
                );
            }
            if start + tail.len() as u64 != frames {
                return Err(StoreError::Corrupt {
                    what: "frame log",
                    detail: format!(
                        "session {id:?}: {frames} frames are recorded, frame {} is missing",
                        start + tail.len() as u64
                    ),
                });
            }
            tx.commit().await?;
            Ok(Some(StoredSession { meta, frames, last_active_ms, snapshot, tail }))
        })
    }

    /// The sessions whose row reads; the others are [`SessionStore::list_unreadable`]'s.
    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        Ok(self.rows()?.0)
    }

    fn list_unreadable(&self) -> Result<Vec<FailedRestore>, StoreError> {
        Ok(self.rows()?.1)
    }

    /// Deletes under this replica's lease; a session that does not exist is `false`.
    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        if !self.exists(id)? {
            return Ok(false);
        }
        let id_owned = id.to_string();
        let deleted = self.write(id, |pool, owner, token| async move {
            let id = id_owned;
            let mut client = connection(&pool).await?;
            let tx = begin_fenced(&mut client, &id, &owner, token).await?;
            let n = tx.execute("DELETE FROM msg_sessions WHERE id = $1", &[&id]).await?;
            tx.execute("DELETE FROM msg_leases WHERE session_id = $1", &[&id]).await?;
            tx.commit().await?;
            Ok(n > 0)
        })?;
        self.lease.drop_lease(id);
        Ok(deleted)
    }

    /// Deletes idle sessions that no other live replica holds (theirs expire there).
    fn expire(&self, idle_before_ms: u64) -> Result<Vec<String>, StoreError> {
        let owner = self.lease.owner_id.clone();
        let gone: Vec<String> = self.run(|pool| async move {
            let mut client = connection(&pool).await?;
            let tx = client.transaction().await?;
            let rows = tx
                .query(
                    "DELETE FROM msg_sessions s WHERE s.last_active_ms < $1 AND NOT EXISTS (
                         SELECT 1 FROM msg_leases l WHERE l.session_id = s.id AND l.expires_at > now()
                         AND l.owner_id <> $2)
                     RETURNING s.id",
                    &[&(idle_before_ms as i64), &owner],
                )
                .await?;
            let ids: Vec<String> = rows.iter().map(|r| col(r, 0, "session row")).collect::<Result<_, _>>()?;
            tx.execute("DELETE FROM msg_leases WHERE session_id = ANY($1)", &[&ids]).await?;
            tx.commit().await?;
            Ok(ids)
        })?;
        for id in &gone {
            self.lease.drop_lease(id);
        }
        Ok(gone)
    }

    /// Nothing at start: each session is restored by the replica that is asked for it
    /// ([`Leases::claim`]), so replicas do not all load every session.
    fn restore_all(&self) -> Result<(Vec<RestoredSession>, Vec<FailedRestore>), StoreError> {
        Ok((Vec::new(), Vec::new()))
    }

    fn leases(&self) -> Option<&dyn Leases> {
        Some(self)
    }

    /// The meta and every frame row of the session, each decoded on its own.
    fn salvage(&self, id: &str) -> Result<Option<Salvage>, StoreError> {
        let id = id.to_string();
        self.run(|pool| async move {
            let mut client = connection(&pool).await?;
            let tx = client
                .build_transaction()
                .isolation_level(tokio_postgres::IsolationLevel::RepeatableRead)
                .read_only(true)
                .start()
                .await?;
            let Some(row) =
                tx.query_opt("SELECT meta, frames, last_active_ms FROM msg_sessions WHERE id = $1", &[&id]).await?
            else {
                return Ok(None);
            };
            let meta = col::<&[u8]>(&row, 0, META).and_then(|m| meta_of(&id, m)).map_err(|e| e.to_string());
            let frames_recorded = count(&row, 1, "session row").ok();
            let last_active_ms = count(&row, 2, "session row").ok();
            let rows =
                tx.query("SELECT seq, record FROM msg_frames WHERE session_id = $1 ORDER BY seq", &[&id]).await?;
            let frames = rows
                .iter()
                .filter_map(|r| {
                    let seq = count(r, 0, FRAME).ok()?;
                    let frame = col::<&[u8]>(r, 1, FRAME)
                        .and_then(|record| decode_at(FRAME, &keys::numbered(&id, seq), record))
                        .map_err(|e| e.to_string());
                    Some((seq, frame))
                })
                .collect();
            tx.commit().await?;
            Ok(Some(Salvage { id: id.clone(), meta, frames_recorded, last_active_ms, frames }))
        })
    }
}

impl PostgresStore {
    /// One append: the frames, their previews and the new count in one transaction.
    fn append_one(&self, append: &Append<'_>) -> Result<(), StoreError> {
        let Append { id, first_seq, frames, thumbnails, now_ms, fence } = *append;
        let records = (first_seq..)
            .zip(frames)
            .map(|(seq, f)| encode_at(FRAME, &keys::numbered(id, seq), f))
            .collect::<Result<Vec<_>, _>>()?;
        let end = first_seq + records.len() as u64;
        let (preview_seqs, previews): (Vec<i64>, Vec<Vec<u8>>) = (first_seq..)
            .zip(thumbnails)
            .filter_map(|(seq, t)| Some((seq, (*t)?)))
            .filter(|(seq, _)| *seq < end)
            .filter_map(|(seq, jpeg)| match encode_at(THUMBNAIL, &keys::numbered(id, seq), &jpeg) {
                Ok(record) => Some((seq as i64, record)),
                Err(e) => {
                    tracing::warn!(session = id, seq, error = %e, "thumbnail not stored");
                    None
                }
            })
            .unzip();
        let id_owned = id.to_string();
        self.write_fenced(id, fence, |pool, owner, token| async move {
            let id = id_owned;
            let mut client = connection(&pool).await?;
            let tx = begin_fenced(&mut client, &id, &owner, token).await?;
            let stored = stored_frames(&tx, &id).await?;
            if stored != first_seq {
                return Err(StoreError::OutOfOrder { session: id, stored, first_seq });
            }
            let first = first_seq as i64;
            tx.execute(
                "INSERT INTO msg_frames (session_id, seq, record)
                 SELECT $1, $2::bigint + t.ord - 1, t.record FROM unnest($3::bytea[]) WITH ORDINALITY AS t(record, ord)",
                &[&id, &first, &records],
            )
            .await?;
            upsert_thumbnails(&tx, &id, &preview_seqs, &previews).await?;
            tx.execute(
                "UPDATE msg_sessions SET frames = $2, last_active_ms = greatest(last_active_ms, $3) WHERE id = $1",
                &[&id, &(end as i64), &(now_ms as i64)],
            )
            .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    /// Every session row: those whose columns read, and those that do not, with why.
    fn rows(&self) -> Result<(Vec<SessionSummary>, Vec<FailedRestore>), StoreError> {
        self.run(|pool| async move {
            let client = connection(&pool).await?;
            let rows = client
                .query(
                    "SELECT id, frames, created_at_ms, last_active_ms FROM msg_sessions ORDER BY created_at_ms, id",
                    &[],
                )
                .await?;
            let (mut ok, mut bad) = (Vec::with_capacity(rows.len()), Vec::new());
            for r in &rows {
                match summary(r) {
                    Ok(s) => ok.push(s),
                    Err(e) => bad.push(e),
                }
            }
            Ok((ok, bad))
        })
    }

    /// Deletes a session with everything stored of it and its lease, whoever holds it: an
    /// operator's tool (`msg-server store check --drop-damaged`) removing a damaged session,
    /// not a replica's write. False if there was none.
    pub fn purge(&self, id: &str) -> Result<bool, StoreError> {
        let id_owned = id.to_string();
        let n = self.run(|pool| async move {
            let mut client = connection(&pool).await?;
            let tx = client.transaction().await?;
            let n = tx.execute("DELETE FROM msg_sessions WHERE id = $1", &[&id_owned]).await?;
            tx.execute("DELETE FROM msg_leases WHERE session_id = $1", &[&id_owned]).await?;
            tx.commit().await?;
            Ok(n)
        })?;
        self.lease.drop_lease(id);
        Ok(n > 0)
    }
}

/// Stores (or replaces) previews of `id` by place index, inside the caller's fenced
/// transaction.
async fn upsert_thumbnails(
    tx: &deadpool_postgres::Transaction<'_>,
    id: &str,
    seqs: &[i64],
    records: &[Vec<u8>],
) -> Result<(), StoreError> {
    if seqs.is_empty() {
        return Ok(());
    }
    tx.execute(
        "INSERT INTO msg_thumbnails (session_id, seq, record)
         SELECT $1, t.seq, t.record FROM unnest($2::bigint[], $3::bytea[]) AS t(seq, record)
         ON CONFLICT (session_id, seq) DO UPDATE SET record = EXCLUDED.record",
        &[&id, &seqs, &records],
    )
    .await?;
    Ok(())
}
