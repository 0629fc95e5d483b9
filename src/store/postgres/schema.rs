//! The database layout, as numbered migrations. At start each replica applies, in one
//! transaction, those the database has not recorded yet; a transaction-scoped advisory lock
//! makes replicas starting together take turns, so each migration runs exactly once.
//!
//! Records are the embedded store's: `codec` records (format byte, checksum, postcard) as
//! `bytea`, so both stores decode and verify them with the same code.

use tokio_postgres::Client;

use crate::store::StoreError;

/// Key of the advisory lock held while migrating (any constant unlikely to be another
/// application's: "msg-srv" in ASCII).
const MIGRATION_LOCK: i64 = 0x006d_7367_2d73_7276;

/// (version, SQL), in order. Never edit a released one: add the next.
pub const MIGRATIONS: &[(i32, &str)] = &[(
    1,
    "CREATE TABLE msg_sessions (
        id text PRIMARY KEY,
        meta bytea NOT NULL,
        frames bigint NOT NULL,
        created_at_ms bigint NOT NULL,
        last_active_ms bigint NOT NULL
    );
    CREATE TABLE msg_frames (
        session_id text NOT NULL REFERENCES msg_sessions (id) ON DELETE CASCADE,
        seq bigint NOT NULL,
        record bytea NOT NULL,
        PRIMARY KEY (session_id, seq)
    );
    CREATE TABLE msg_snapshots (
        session_id text PRIMARY KEY REFERENCES msg_sessions (id) ON DELETE CASCADE,
        frames bigint NOT NULL,
        record bytea NOT NULL
    );
    CREATE TABLE msg_thumbnails (
        session_id text NOT NULL REFERENCES msg_sessions (id) ON DELETE CASCADE,
        seq bigint NOT NULL,
        record bytea NOT NULL,
        PRIMARY KEY (session_id, seq)
    );
    -- One writer per session. token grows with every new holder (fencing); a row is kept
    -- after release (expired) so the token never starts over.
    CREATE TABLE msg_leases (
        session_id text PRIMARY KEY,
        owner_id text NOT NULL,
        owner_url text NOT NULL,
        token bigint NOT NULL,
        expires_at timestamptz NOT NULL
    );",
)];

/// Applies the missing migrations; returns the versions applied now. A database newer
/// than this build is refused rather than written with an older layout.
pub async fn migrate(client: &mut Client) -> Result<Vec<i32>, StoreError> {
    let tx = client.transaction().await?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK]).await?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS msg_schema_migrations (
            version integer PRIMARY KEY,
            applied_at timestamptz NOT NULL DEFAULT now()
        )",
    )
    .await?;
    let current: i32 = crate::store::postgres::col(
        &tx.query_one("SELECT coalesce(max(version), 0) FROM msg_schema_migrations", &[]).await?,
        0,
        "schema version",
    )?;
    let latest = MIGRATIONS.last().map_or(0, |m| m.0);
    if current > latest {
        return Err(StoreError::Database(format!(
            "the database schema is version {current}, newer than this build's {latest}: upgrade the server"
        )));
    }
    let mut applied = Vec::new();
    for &(version, sql) in MIGRATIONS.iter().filter(|m| m.0 > current) {
        tx.batch_execute(sql).await?;
        tx.execute("INSERT INTO msg_schema_migrations (version) VALUES ($1)", &[&version]).await?;
        applied.push(version);
    }
    tx.commit().await?;
    Ok(applied)
}
