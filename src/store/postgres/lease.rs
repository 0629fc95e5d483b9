//! Session leases in PostgreSQL (`msg_leases`): one writer per session. A lease is taken
//! when it is free, expired or already this replica's, each time with a higher fencing
//! token; it is renewed in the background and released at shutdown. Every write checks,
//! in its own transaction and under a share lock on the lease row, that the writer still
//! holds its token, so a takeover waits for a write in progress to commit and a former
//! owner's later writes fail ([`StoreError::LeaseLost`]).
//!
//! Times are the database's (`now()`), so replicas' clocks need not agree.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use deadpool_postgres::{Pool, Transaction};

use crate::store::postgres::connection;
use crate::store::{Claim, StoreError};

/// This replica's identity and the leases it holds.
pub struct LeaseState {
    /// Unique per process: a restarted replica is a new owner.
    pub owner_id: String,
    owner_url: Mutex<String>,
    pub ttl: Duration,
    /// Session id -> the fencing token this replica holds.
    held: Mutex<HashMap<String, i64>>,
}

impl LeaseState {
    pub fn new(owner_url: String, ttl: Duration) -> LeaseState {
        LeaseState {
            owner_id: uuid::Uuid::new_v4().simple().to_string(),
            owner_url: Mutex::new(owner_url),
            ttl,
            held: Mutex::new(HashMap::new()),
        }
    }

    fn held(&self) -> MutexGuard<'_, HashMap<String, i64>> {
        self.held.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn owner_url(&self) -> String {
        self.owner_url.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    pub fn set_owner_url(&self, url: &str) {
        *self.owner_url.lock().unwrap_or_else(|e| e.into_inner()) = url.to_string();
    }

    pub fn ttl_ms(&self) -> i64 {
        self.ttl.as_millis() as i64
    }

    /// The token to write `id` with; none held is [`StoreError::LeaseLost`].
    pub fn token(&self, id: &str) -> Result<i64, StoreError> {
        self.held().get(id).copied().ok_or_else(|| StoreError::LeaseLost(id.to_string()))
    }

    pub fn hold(&self, id: &str, token: i64) {
        self.held().insert(id.to_string(), token);
    }

    pub fn drop_lease(&self, id: &str) {
        self.held().remove(id);
    }

    pub fn held_snapshot(&self) -> HashMap<String, i64> {
        self.held().clone()
    }

    pub fn clear(&self) {
        self.held().clear();
    }
}

/// Fails unless `owner` still holds `id` with `token`. Takes a share lock on the lease row
/// until the transaction ends, so a takeover (an UPDATE of that row) waits for this write.
pub async fn fence(tx: &Transaction<'_>, id: &str, owner: &str, token: i64) -> Result<(), StoreError> {
    let row = tx
        .query_opt("SELECT token FROM msg_leases WHERE session_id = $1 AND owner_id = $2 FOR SHARE", &[&id, &owner])
        .await?;
    match row {
        Some(r) if r.get::<_, i64>(0) == token => Ok(()),
        _ => Err(StoreError::LeaseLost(id.to_string())),
    }
}

/// Takes `id`'s lease if it is free, expired or this owner's; else who holds it.
pub async fn claim(
    pool: Pool,
    id: String,
    owner: String,
    url: String,
    ttl_ms: i64,
) -> Result<(Claim, i64), StoreError> {
    let mut client = connection(&pool).await?;
    let tx = client.transaction().await?;
    let taken = tx
        .query_opt(
            "INSERT INTO msg_leases (session_id, owner_id, owner_url, token, expires_at)
             SELECT $1::text, $2::text, $3::text, 1, now() + $4::bigint * interval '1 millisecond'
             WHERE EXISTS (SELECT 1 FROM msg_sessions WHERE id = $1)
             ON CONFLICT (session_id) DO UPDATE SET owner_id = EXCLUDED.owner_id,
                 owner_url = EXCLUDED.owner_url, token = msg_leases.token + 1,
                 expires_at = EXCLUDED.expires_at
             WHERE msg_leases.expires_at <= now() OR msg_leases.owner_id = EXCLUDED.owner_id
             RETURNING token",
            &[&id, &owner, &url, &ttl_ms],
        )
        .await?;
    if let Some(row) = taken {
        // Only a lease of a stored session is taken (the EXISTS above).
        tx.commit().await?;
        return Ok((Claim::Acquired, row.get(0)));
    }
    let holder = tx
        .query_opt(
            "SELECT l.owner_url, greatest(0, extract(epoch FROM l.expires_at - now()) * 1000)::bigint
             FROM msg_leases l JOIN msg_sessions s ON s.id = l.session_id WHERE l.session_id = $1",
            &[&id],
        )
        .await?;
    tx.commit().await?;
    Ok(match holder {
        Some(row) => {
            (Claim::HeldElsewhere { owner_url: row.get(0), expires_in_ms: row.get::<_, i64>(1).max(0) as u64 }, 0)
        }
        None => (Claim::Missing, 0),
    })
}

/// Extends the leases `owner` holds with the given tokens; returns those still held.
pub async fn renew(
    pool: Pool,
    owner: String,
    held: HashMap<String, i64>,
    ttl_ms: i64,
) -> Result<HashMap<String, i64>, StoreError> {
    if held.is_empty() {
        return Ok(held);
    }
    let (ids, tokens): (Vec<String>, Vec<i64>) = held.into_iter().unzip();
    let client = connection(&pool).await?;
    let rows = client
        .query(
            "UPDATE msg_leases l SET expires_at = now() + $3::bigint * interval '1 millisecond'
             FROM unnest($1::text[], $2::bigint[]) AS h(session_id, token)
             WHERE l.session_id = h.session_id AND l.token = h.token AND l.owner_id = $4
             RETURNING l.session_id, l.token",
            &[&ids, &tokens, &ttl_ms, &owner],
        )
        .await?;
    Ok(rows.into_iter().map(|r| (r.get(0), r.get(1))).collect())
}

/// Ends `owner`'s leases (of `id`, or all with None) now; the rows stay for their tokens.
pub async fn release(pool: Pool, owner: String, id: Option<String>) -> Result<(), StoreError> {
    let client = connection(&pool).await?;
    client
        .execute(
            "UPDATE msg_leases SET expires_at = now() - interval '1 millisecond'
             WHERE owner_id = $1 AND ($2::text IS NULL OR session_id = $2)",
            &[&owner, &id],
        )
        .await?;
    Ok(())
}
