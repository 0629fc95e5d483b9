//! [`SessionStore`] on PostgreSQL: every write in one transaction that first checks this
//! replica's lease token (fencing), reads in one consistent snapshot.

use crate::graph::mapper::{FrameInput, Mapper};
use crate::store::codec::{decode, encode, SnapshotRef};
use crate::store::postgres::lease::fence;
use crate::store::postgres::{connection, PostgresStore};
use crate::store::{
    FailedRestore, Leases, RestoredSession, SessionMeta, SessionStore, SessionSummary, Snapshot, StoreError,
    StoredSession,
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
    row.map(|r| r.get::<_, i64>(0) as u64).ok_or_else(|| StoreError::SessionNotFound(id.to_string()))
}

impl SessionStore for PostgresStore {
    /// The session and this replica's lease of it, in one transaction.
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let record = encode("session meta", meta)?;
        let (id, created) = (meta.id.clone(), meta.created_at_ms as i64);
        let (owner, url, ttl) = (self.lease.owner_id.clone(), self.lease.owner_url(), self.lease.ttl_ms());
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
            let token: i64 = tx
                .query_one(
                    "INSERT INTO msg_leases (session_id, owner_id, owner_url, token, expires_at)
                     VALUES ($1, $2, $3, 1, now() + $4::bigint * interval '1 millisecond')
                     ON CONFLICT (session_id) DO UPDATE SET owner_id = EXCLUDED.owner_id,
                         owner_url = EXCLUDED.owner_url, token = msg_leases.token + 1,
                         expires_at = EXCLUDED.expires_at
                     RETURNING token",
                    &[&id, &owner, &url, &ttl],
                )
                .await?
                .get(0);
            tx.commit().await?;
            Ok(token)
        })?;
        self.lease.hold(&meta.id, token);
        Ok(())
    }

    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let record = encode("session meta", meta)?;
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

    fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError> {
        self.append_with_thumbnails(id, first_seq, frames, &[], now_ms)
    }

    /// The frames, their previews and the new count in one transaction (one commit).
    fn append_with_thumbnails(
        &self,
        id: &str,
        first_seq: u64,
        frames: &[FrameInput],
        thumbnails: &[Option<&[u8]>],
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let records = frames.iter().map(|f| encode("frame", f)).collect::<Result<Vec<_>, _>>()?;
        let end = first_seq + records.len() as u64;
        let (preview_seqs, previews): (Vec<i64>, Vec<Vec<u8>>) = (first_seq..)
            .zip(thumbnails)
            .filter_map(|(seq, t)| Some((seq, (*t)?)))
            .filter(|(seq, _)| *seq < end)
            .filter_map(|(seq, jpeg)| match encode("thumbnail", &jpeg) {
                Ok(record) => Some((seq as i64, record)),
                Err(e) => {
                    tracing::warn!(session = id, seq, error = %e, "thumbnail not stored");
                    None
                }
            })
            .unzip();
        let id_owned = id.to_string();
        self.write(id, |pool, owner, token| async move {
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
            if !previews.is_empty() {
                tx.execute(
                    "INSERT INTO msg_thumbnails (session_id, seq, record)
                     SELECT $1, t.seq, t.record FROM unnest($2::bigint[], $3::bytea[]) AS t(seq, record)
                     ON CONFLICT (session_id, seq) DO UPDATE SET record = EXCLUDED.record",
                    &[&id, &preview_seqs, &previews],
                )
                .await?;
            }
            tx.execute(
                "UPDATE msg_sessions SET frames = $2, last_active_ms = greatest(last_active_ms, $3) WHERE id = $1",
                &[&id, &(end as i64), &(now_ms as i64)],
            )
            .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    fn put_thumbnails(&self, id: &str, thumbnails: &[(u64, &[u8])]) -> Result<(), StoreError> {
        let mut seqs = Vec::with_capacity(thumbnails.len());
        let mut records = Vec::with_capacity(thumbnails.len());
        for &(seq, jpeg) in thumbnails {
            seqs.push(seq as i64);
            records.push(encode("thumbnail", &jpeg)?);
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
            tx.execute(
                "INSERT INTO msg_thumbnails (session_id, seq, record)
                 SELECT $1, t.seq, t.record FROM unnest($2::bigint[], $3::bytea[]) AS t(seq, record)
                 ON CONFLICT (session_id, seq) DO UPDATE SET record = EXCLUDED.record",
                &[&id, &seqs, &records],
            )
            .await?;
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
            row.map(|r| decode::<Vec<u8>>("thumbnail", r.get::<_, &[u8]>(0))).transpose()
        })
    }

    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        let frames = mapper.places().len() as u64;
        // Encoded before the transaction, so no row stays locked while it runs.
        let record = encode("snapshot", &SnapshotRef { frames, mapper })?;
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
            let meta: SessionMeta = decode("session meta", row.get::<_, &[u8]>(0))?;
            let frames = row.get::<_, i64>(1) as u64;
            let last_active_ms = row.get::<_, i64>(2) as u64;
            let snapshot_row = tx.query_opt("SELECT record FROM msg_snapshots WHERE session_id = $1", &[&id]).await?;
            // A snapshot is only a shortcut: one this build cannot read means a longer replay.
            let snapshot = match snapshot_row.map(|r| decode::<Snapshot>("snapshot", r.get::<_, &[u8]>(0))) {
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
                let seq = r.get::<_, i64>(0) as u64;
                if seq != expected {
                    return Err(StoreError::Corrupt {
                        what: "frame log",
                        detail: format!("session {id:?}: frame {expected} is missing (next is {seq})"),
                    });
                }
                tail.push(decode("frame", r.get::<_, &[u8]>(1))?);
            }
            tx.commit().await?;
            Ok(Some(StoredSession { meta, frames, last_active_ms, snapshot, tail }))
        })
    }

    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        self.run(|pool| async move {
            let client = connection(&pool).await?;
            let rows = client
                .query(
                    "SELECT id, frames, created_at_ms, last_active_ms FROM msg_sessions ORDER BY created_at_ms, id",
                    &[],
                )
                .await?;
            Ok(rows
                .iter()
                .map(|r| SessionSummary {
                    id: r.get(0),
                    frames: r.get::<_, i64>(1) as u64,
                    created_at_ms: r.get::<_, i64>(2) as u64,
                    last_active_ms: r.get::<_, i64>(3) as u64,
                })
                .collect())
        })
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
            let ids: Vec<String> = rows.iter().map(|r| r.get(0)).collect();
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
}
