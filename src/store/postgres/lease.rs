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
use std::time::{Duration, Instant};

use deadpool_postgres::{Pool, Transaction};

use crate::store::postgres::{col, connection};
use crate::store::{Claim, StoreError};

/// This replica's identity and the leases it holds.
pub struct LeaseState {
    /// Unique per process: a restarted replica is a new owner.
    pub owner_id: String,
    owner_url: Mutex<String>,
    pub ttl: Duration,
    /// Session id -> the fencing token this replica holds, and until when (on this
    /// process's clock) it surely holds it.
    held: Mutex<HashMap<String, Held>>,
}

#[derive(Clone, Copy, Debug)]
struct Held {
    token: i64,
    /// The moment the claim or last renewal was sent plus the lease's lifetime: the
    /// database's `now()` came later, so the lease cannot have run out before this.
    valid_until: Instant,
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

    fn held(&self) -> MutexGuard<'_, HashMap<String, Held>> {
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

    /// The token to write `id` with; none held is [`StoreError::LeaseLost`]. (The database
    /// checks it on every write, so a token past its time is refused there.)
    pub fn token(&self, id: &str) -> Result<i64, StoreError> {
        self.held().get(id).map(|h| h.token).ok_or_else(|| StoreError::LeaseLost(id.to_string()))
    }

    /// `id`'s lease was taken with `token` by a statement sent at `sent`.
    pub fn hold(&self, id: &str, token: i64, sent: Instant) {
        self.held().insert(id.to_string(), Held { token, valid_until: sent + self.ttl });
    }

    /// Whether this replica surely still holds `id`'s lease: held, and not run out on this
    /// process's clock since the last claim or renewal that reached the database. A replica
    /// whose renewals fail or hang stops serving the session when this turns false, though
    /// nobody told it that another replica has taken over.
    pub fn holds(&self, id: &str) -> bool {
        self.held().get(id).is_some_and(|h| Instant::now() < h.valid_until)
    }

    pub fn drop_lease(&self, id: &str) {
        self.held().remove(id);
    }

    /// Drops `id`'s lease if it is still held with `token` (a newer claim stays).
    pub fn drop_lease_if(&self, id: &str, token: i64) {
        let mut held = self.held();
        if held.get(id).is_some_and(|h| h.token == token) {
            held.remove(id);
        }
    }

    /// The tokens held, by session.
    pub fn held_snapshot(&self) -> HashMap<String, i64> {
        self.held().iter().map(|(id, h)| (id.clone(), h.token)).collect()
    }

    /// A renewal sent at `sent` extended the leases in `still`.
    pub fn renewed(&self, still: &HashMap<String, i64>, sent: Instant) {
        let valid_until = sent + self.ttl;
        for (id, held) in self.held().iter_mut() {
            if still.get(id) == Some(&held.token) {
                held.valid_until = valid_until;
            }
        }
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
        Some(r) if col::<i64>(&r, 0, "lease")? == token => Ok(()),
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
        return Ok((Claim::Acquired, col(&row, 0, "lease")?));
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
        Some(row) => (
            Claim::HeldElsewhere {
                owner_url: col(&row, 0, "lease")?,
                expires_in_ms: col::<i64>(&row, 1, "lease")?.max(0) as u64,
            },
            0,
        ),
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
    rows.iter().map(|r| Ok((col(r, 0, "lease")?, col(r, 1, "lease")?))).collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lease_is_held_only_until_its_lifetime_after_the_last_claim_or_renewal_sent() {
        let ttl = Duration::from_millis(200);
        let state = LeaseState::new("http://a".into(), ttl);
        let now = Instant::now();
        state.hold("fresh", 3, now);
        state.hold("stale", 4, now - ttl - Duration::from_millis(1));
        assert!(state.holds("fresh"));
        assert!(!state.holds("stale"), "renewals stopped a lifetime ago: not served any more");
        assert!(!state.holds("never"));
        assert_eq!(state.token("stale").unwrap(), 4, "the token stays for the database to refuse");

        // A renewal extends what it renewed with the same token, from when it was sent.
        let renewed: HashMap<String, i64> = [("stale".to_string(), 4)].into();
        state.renewed(&renewed, Instant::now());
        assert!(state.holds("stale"));
        state.hold("moved", 5, now - ttl * 2);
        state.renewed(&[("moved".to_string(), 6)].into(), Instant::now());
        assert!(!state.holds("moved"), "another token's renewal is not this one's");
        state.drop_lease("fresh");
        assert!(!state.holds("fresh"));

        // A refused older token does not drop the lease claimed again since.
        state.hold("again", 8, Instant::now());
        state.drop_lease_if("again", 7);
        assert_eq!(state.token("again").unwrap(), 8);
        state.drop_lease_if("again", 8);
        assert!(!state.holds("again"));
    }
}
