//! Sessions in PostgreSQL (`--store postgres://USER@HOST:PORT/DB`), shared by replicas:
//! the same contract as the embedded store (an append is committed before it returns,
//! snapshots, restore), plus [`Leases`]: each session is written by one replica at a time.
//!
//! The driver is async (tokio-postgres, a deadpool pool) and runs on the store's own small
//! runtime; the trait's blocking methods hand it their query and wait. The store is called
//! from the model thread, blocking tasks and async handlers alike, and a synchronous
//! driver that drives its own runtime panics when called on a runtime thread.
//!
//! - [`schema`]: the tables, migrated at start under an advisory lock;
//! - [`lease`]: the leases and the fencing every write goes through;
//! - `sessions`: the session records (the `SessionStore` methods).
//!
//! An unreachable database is `StoreError::Database` (503) within [`OP_TIMEOUT`]; nothing
//! is acknowledged that was not committed.

pub mod lease;
pub mod schema;
mod sessions;

use std::future::Future;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use deadpool_postgres::{Manager, ManagerConfig, Object, Pool, RecyclingMethod};
use tokio_postgres::NoTls;

use crate::store::{Claim, FenceToken, Leases, StoreError};
use lease::LeaseState;

/// Longest any one store operation may take (waiting for a connection included) before it
/// fails with `Database`; a restore of a long session reads tens of MB, well within it.
pub const OP_TIMEOUT: Duration = Duration::from_secs(30);
/// Time to open a connection to the database.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// Connections per replica: the model thread, snapshots, restores and requests.
pub const POOL_SIZE: usize = 8;

impl From<tokio_postgres::Error> for StoreError {
    fn from(e: tokio_postgres::Error) -> StoreError {
        StoreError::Database(format!("postgres: {e}"))
    }
}

/// Column `idx` of a stored row, as `T`; a NULL or a value of another type (a table
/// changed by hand) is a `Corrupt` error naming `what`, never a panic.
pub(crate) fn col<'a, T: tokio_postgres::types::FromSql<'a>>(
    row: &'a tokio_postgres::Row,
    idx: usize,
    what: &'static str,
) -> Result<T, StoreError> {
    row.try_get(idx).map_err(|e| StoreError::Corrupt { what, detail: format!("column {idx}: {e}") })
}

/// A stored count or time (a `bigint` that must not be negative) as u64.
pub(crate) fn count(row: &tokio_postgres::Row, idx: usize, what: &'static str) -> Result<u64, StoreError> {
    let v: i64 = col(row, idx, what)?;
    u64::try_from(v).map_err(|_| StoreError::Corrupt { what, detail: format!("column {idx} is {v}, below zero") })
}

/// A connection from the pool; none within the timeouts is `Database` (503).
pub(crate) async fn connection(pool: &Pool) -> Result<Object, StoreError> {
    pool.get().await.map_err(|e| StoreError::Database(format!("postgres: cannot get a connection: {e}")))
}

/// How a replica takes part in leases.
#[derive(Clone, Debug)]
pub struct LeaseOptions {
    /// Where other replicas reach this one (forwarded requests); may be set later with
    /// [`Leases::advertise`] once the listener is bound.
    pub owner_url: String,
    pub ttl: Duration,
}

pub struct PostgresStore {
    /// Some until drop (shut down in the background: dropping a runtime may not block).
    runtime: Option<tokio::runtime::Runtime>,
    pool: Pool,
    lease: Arc<LeaseState>,
    /// The URL without a password, for messages.
    shown: String,
}

impl PostgresStore {
    /// Connects (one connection is opened at once, so a wrong URL or a database that is
    /// down stops the start with its reason) and applies the missing migrations.
    pub fn connect(url: &str, leases: LeaseOptions) -> Result<PostgresStore, StoreError> {
        let mut config = tokio_postgres::Config::from_str(url)
            .map_err(|e| StoreError::Database(format!("--store: not a PostgreSQL URL: {e}")))?;
        config.connect_timeout(CONNECT_TIMEOUT);
        if config.get_application_name().is_none() {
            config.application_name("msg-server");
        }
        let shown = shown_url(&config);
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("postgres")
            .enable_all()
            .build()
            .map_err(|e| StoreError::Database(format!("postgres: cannot start its runtime: {e}")))?;
        let manager = Manager::from_config(config, NoTls, ManagerConfig { recycling_method: RecyclingMethod::Fast });
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .runtime(deadpool_postgres::Runtime::Tokio1)
            .wait_timeout(Some(OP_TIMEOUT))
            .create_timeout(Some(CONNECT_TIMEOUT))
            .recycle_timeout(Some(CONNECT_TIMEOUT))
            .build()
            .map_err(|e| StoreError::Database(format!("postgres: {e}")))?;
        let store = PostgresStore {
            runtime: Some(runtime),
            pool,
            lease: Arc::new(LeaseState::new(leases.owner_url, leases.ttl)),
            shown,
        };
        let applied = store.run(|pool| async move {
            let mut client = connection(&pool).await?;
            schema::migrate(&mut client).await
        })?;
        tracing::info!(database = %store.shown, migrations = ?applied, "postgres session store open");
        Ok(store)
    }

    /// The database, without its password.
    pub fn shown(&self) -> &str {
        &self.shown
    }

    /// This replica's lease owner id (unique per process).
    pub fn owner_id(&self) -> &str {
        &self.lease.owner_id
    }

    /// Runs the query `f` builds on the store's runtime and waits for it (any thread).
    fn run<T, Fut>(&self, f: impl FnOnce(Pool) -> Fut) -> Result<T, StoreError>
    where
        T: Send + 'static,
        Fut: Future<Output = Result<T, StoreError>> + Send + 'static,
    {
        let runtime = self.runtime.as_ref().ok_or_else(|| StoreError::Database("postgres: store closed".into()))?;
        let fut = f(self.pool.clone());
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        runtime.spawn(async move {
            let out = tokio::time::timeout(OP_TIMEOUT, fut).await.unwrap_or_else(|_| {
                Err(StoreError::Database(format!("postgres: no answer within {}s", OP_TIMEOUT.as_secs())))
            });
            let _ = tx.send(out);
        });
        rx.recv().unwrap_or_else(|_| Err(StoreError::Database("postgres: the store's runtime stopped".into())))
    }

    fn exists(&self, id: &str) -> Result<bool, StoreError> {
        let id = id.to_string();
        self.run(|pool| async move {
            let client = connection(&pool).await?;
            Ok(client.query_opt("SELECT 1 FROM msg_sessions WHERE id = $1", &[&id]).await?.is_some())
        })
    }

    /// A write of session `id` under this replica's lease: `f` gets the pool, the owner id
    /// and the token to open its transaction with [`begin_fenced`]. A lost lease is
    /// forgotten here, so later writes fail at once.
    fn write<T, Fut>(&self, id: &str, f: impl FnOnce(Pool, String, i64) -> Fut) -> Result<T, StoreError>
    where
        T: Send + 'static,
        Fut: Future<Output = Result<T, StoreError>> + Send + 'static,
    {
        self.write_fenced(id, None, f)
    }

    /// [`PostgresStore::write`] under `fence` (the writing copy's token) when given, else
    /// under the token held now. A refused older token leaves the lease held now alone.
    fn write_fenced<T, Fut>(
        &self,
        id: &str,
        fence: Option<FenceToken>,
        f: impl FnOnce(Pool, String, i64) -> Fut,
    ) -> Result<T, StoreError>
    where
        T: Send + 'static,
        Fut: Future<Output = Result<T, StoreError>> + Send + 'static,
    {
        // The held lease is looked up only for a write that brings no token of its own.
        let token = match fence {
            Some(FenceToken(token)) => token,
            None => match self.lease.token(id) {
                Ok(token) => token,
                // Not held here: a session that does not exist is reported as such.
                Err(lost) => {
                    return Err(if self.exists(id)? { lost } else { StoreError::SessionNotFound(id.to_string()) })
                }
            },
        };
        let owner = self.lease.owner_id.clone();
        let out = self.run(|pool| f(pool, owner, token));
        if let Err(StoreError::LeaseLost(_)) = &out {
            self.lease.drop_lease_if(id, token);
        }
        out
    }
}

/// `user@host:port/db` of a config (never its password).
fn shown_url(config: &tokio_postgres::Config) -> String {
    let host = config
        .get_hosts()
        .first()
        .map(|h| match h {
            tokio_postgres::config::Host::Tcp(name) => name.clone(),
            tokio_postgres::config::Host::Unix(path) => path.display().to_string(),
        })
        .unwrap_or_default();
    let port = config.get_ports().first().copied().unwrap_or(5432);
    format!("postgres://{}@{host}:{port}/{}", config.get_user().unwrap_or(""), config.get_dbname().unwrap_or(""))
}

impl Drop for PostgresStore {
    fn drop(&mut self) {
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

impl Leases for PostgresStore {
    fn claim(&self, id: &str) -> Result<Claim, StoreError> {
        let (id_owned, owner, url, ttl) =
            (id.to_string(), self.lease.owner_id.clone(), self.lease.owner_url(), self.lease.ttl_ms());
        let sent = std::time::Instant::now();
        let (claim, token) = self.run(|pool| lease::claim(pool, id_owned, owner, url, ttl))?;
        if claim == Claim::Acquired {
            self.lease.hold(id, token, sent);
        }
        Ok(claim)
    }

    fn renew(&self) -> Result<Vec<String>, StoreError> {
        let held = self.lease.held_snapshot();
        let (owner, ttl) = (self.lease.owner_id.clone(), self.lease.ttl_ms());
        let sent = std::time::Instant::now();
        let still = self.run(|pool| lease::renew(pool, owner, held.clone(), ttl))?;
        self.lease.renewed(&still, sent);
        let lost: Vec<String> = held.into_iter().filter(|(id, t)| still.get(id) != Some(t)).map(|(id, _)| id).collect();
        for id in &lost {
            self.lease.drop_lease(id);
        }
        Ok(lost)
    }

    fn release(&self, id: &str) -> Result<(), StoreError> {
        let (owner, id_owned) = (self.lease.owner_id.clone(), id.to_string());
        self.lease.drop_lease(id);
        self.run(|pool| lease::release(pool, owner, Some(id_owned)))
    }

    fn release_all(&self) -> Result<(), StoreError> {
        let owner = self.lease.owner_id.clone();
        self.lease.clear();
        self.run(|pool| lease::release(pool, owner, None))
    }

    fn holds(&self, id: &str) -> bool {
        self.lease.holds(id)
    }

    fn token(&self, id: &str) -> Option<FenceToken> {
        self.lease.token(id).ok().map(FenceToken)
    }

    fn ttl(&self) -> Duration {
        self.lease.ttl
    }

    fn advertise(&self, url: &str) {
        self.lease.set_owner_url(url);
    }
}
