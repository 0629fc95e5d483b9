//! The PostgreSQL store against a real server (a throwaway cluster on loopback): the same
//! contract as the embedded store, migrations safe when replicas start together, leases
//! with fencing (a paused former owner cannot write), and a database that goes away is a
//! `Database` error (503), not a hang or an acknowledged frame.
//!
//! `cargo test --test it -- --ignored --nocapture postgres_restore_benchmark`
//! measures the restore time of a 7,200-frame session from PostgreSQL.

use std::time::{Duration, Instant};

use msg_server::graph::mapper::Mapper;
use msg_server::store::postgres::{LeaseOptions, PostgresStore};
use msg_server::store::{Append, Claim, FenceToken, SessionStore, SnapshotPolicy, StoreError};

use crate::common;
use crate::common::pg::Postgres;
use crate::store_durability::{check_semantics, feed, json, mapper_config, meta, Scene};

fn open(url: &str, name: &str, ttl: Duration) -> PostgresStore {
    PostgresStore::connect(url, LeaseOptions { owner_url: format!("http://{name}"), ttl }).unwrap()
}

#[test]
fn postgres_store_semantics() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let store = open(&pg.database("semantics"), "a", Duration::from_secs(30));
    check_semantics(&store);
    // Reopened (a restarted replica): the session is there, restorable, and a write needs
    // the lease first.
    drop(store);
    let store = open(&pg.url("semantics"), "b", Duration::from_secs(30));
    assert_eq!(store.list().unwrap().iter().map(|s| (s.id.as_str(), s.frames)).collect::<Vec<_>>(), [("s", 37)]);
    let scene = Scene::new(24, 12);
    let more = scene.frames(37..38, 3);
    assert!(matches!(store.append("s", 37, &more, 9_000), Err(StoreError::LeaseLost(_))));
    // The first owner is gone but its lease runs for 30 s: taken only once released.
    assert!(matches!(store.leases().unwrap().claim("s").unwrap(), Claim::HeldElsewhere { .. }));
    assert!(store.delete("s").is_err(), "a delete needs the lease too");
    assert_eq!(store.leases().unwrap().claim("nope").unwrap(), Claim::Missing);
}

#[test]
fn replicas_starting_together_migrate_once() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("migrations");
    let stores: Vec<PostgresStore> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|i| {
                s.spawn({
                    let url = url.clone();
                    move || open(&url, &format!("r{i}"), Duration::from_secs(5))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    // Every replica sees the one schema; a session made by one is listed by all.
    stores[0].create(&meta("m", 1)).unwrap();
    for s in &stores {
        assert_eq!(s.list().unwrap().len(), 1);
    }
    let out = std::process::Command::new(bin.join("psql"))
        .args(["-h", "127.0.0.1", "-p", &pg.port.to_string(), "-U", "msg", "-d", "migrations", "-At", "-c"])
        .arg("SELECT count(*), max(version) FROM msg_schema_migrations")
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "1|1", "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_paused_former_owner_cannot_write_after_losing_its_lease() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("leases");
    let ttl = Duration::from_millis(400);
    let (a, b) = (open(&url, "a", ttl), open(&url, "b", ttl));
    let scene = Scene::new(24, 12);
    let frames = scene.frames(0..12, 3);
    a.create(&meta("s", 1)).unwrap();
    let mut live = Mapper::new(mapper_config());
    feed(&a, &mut live, "s", &frames[..6], 3, SnapshotPolicy { every: 4 });

    // While A renews, B is told where the session is served.
    a.leases().unwrap().renew().unwrap();
    match b.leases().unwrap().claim("s").unwrap() {
        Claim::HeldElsewhere { owner_url, expires_in_ms } => {
            assert_eq!(owner_url, "http://a");
            assert!(expires_in_ms <= ttl.as_millis() as u64, "{expires_in_ms}");
        }
        other => panic!("{other:?}"),
    }
    // A pauses past its lease; B takes the session over with a higher token.
    std::thread::sleep(ttl + Duration::from_millis(200));
    assert_eq!(b.leases().unwrap().claim("s").unwrap(), Claim::Acquired);
    let taken = b.load("s").unwrap().unwrap();
    assert_eq!(taken.frames, 6);
    // A wakes up and writes: every kind of write is refused, nothing is stored.
    assert!(matches!(a.append("s", 6, &frames[6..7], 5), Err(StoreError::LeaseLost(_))));
    assert!(matches!(a.save_snapshot("s", &live), Err(StoreError::LeaseLost(_))));
    assert!(matches!(a.update_meta(&meta("s", 1)), Err(StoreError::LeaseLost(_))));
    assert!(a.delete("s").is_err());
    // Renewal tells A what it lost (a token it held is no longer current).
    assert_eq!(b.load("s").unwrap().unwrap().frames, 6);
    // B continues the log exactly where A committed.
    let mut continued = taken.restore().unwrap();
    assert_eq!(json(&continued), json(&live));
    feed(&b, &mut continued, "s", &frames[6..], 3, SnapshotPolicy { every: 4 });
    for f in &frames[6..] {
        live.update(f.clone()).unwrap();
    }
    assert_eq!(json(&b.load("s").unwrap().unwrap().restore().unwrap()), json(&live));
    // A graceful release hands the session over at once (no wait for expiry).
    b.leases().unwrap().release_all().unwrap();
    assert_eq!(a.leases().unwrap().claim("s").unwrap(), Claim::Acquired);
    assert!(b.leases().unwrap().renew().unwrap().is_empty(), "B released everything");
    assert!(a.leases().unwrap().renew().unwrap().is_empty(), "A holds its lease again");
}

/// A replica that dropped its copy of a session (renewals hung: the lease may have run out)
/// and claimed the session again holds a newer token; frames of the old copy still queued
/// must not land under it (they were computed on a graph the new copy may have moved past).
#[test]
fn a_copy_loaded_before_the_lease_was_claimed_again_cannot_write() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("copies");
    let store = open(&url, "a", Duration::from_secs(30));
    let leases = store.leases().unwrap();
    let frames = Scene::new(24, 12).frames(0..3, 3);
    store.create(&meta("s", 1)).unwrap();
    let old = leases.token("s").unwrap();
    let append = |first_seq: u64, k: usize, fence: Option<FenceToken>| {
        let a = Append { id: "s", first_seq, frames: &frames[k..k + 1], thumbnails: &[], now_ms: 5, fence };
        store.append_many(std::slice::from_ref(&a)).pop().unwrap()
    };
    append(0, 0, Some(old)).unwrap();
    // Claimed again by the same replica (the old copy was dropped): a higher token.
    leases.release("s").unwrap();
    assert_eq!(leases.claim("s").unwrap(), Claim::Acquired);
    let new = leases.token("s").unwrap();
    assert!(new.0 > old.0, "{new:?} after {old:?}");
    // The old copy's next frame is refused, and the new lease stays held.
    assert!(matches!(append(1, 1, Some(old)), Err(StoreError::LeaseLost(_))));
    assert_eq!(leases.token("s"), Some(new));
    assert!(leases.holds("s"));
    // The new copy continues the log; so does a write under the token held now.
    append(1, 1, Some(new)).unwrap();
    append(2, 2, None).unwrap();
    assert_eq!(store.load("s").unwrap().unwrap().frames, 3);
}

#[test]
fn lost_leases_are_reported_by_renewal() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("renewal");
    let ttl = Duration::from_millis(300);
    let (a, b) = (open(&url, "a", ttl), open(&url, "b", ttl));
    a.create(&meta("x", 1)).unwrap();
    a.create(&meta("y", 2)).unwrap();
    std::thread::sleep(ttl + Duration::from_millis(200));
    assert_eq!(b.leases().unwrap().claim("x").unwrap(), Claim::Acquired);
    // y's lease ran out too, but nobody took it: renewing it is safe, nobody else wrote.
    assert_eq!(a.leases().unwrap().renew().unwrap(), vec!["x".to_string()]);
    assert!(matches!(b.leases().unwrap().claim("y").unwrap(), Claim::HeldElsewhere { .. }));
}

#[test]
fn an_unreachable_database_is_a_database_error() {
    let (bin, _) = require_postgres!();
    let nobody = common::pg::free_port();
    let t = Instant::now();
    let err = PostgresStore::connect(
        &format!("postgres://msg@127.0.0.1:{nobody}/x"),
        LeaseOptions { owner_url: "http://a".into(), ttl: Duration::from_secs(5) },
    )
    .err()
    .expect("nothing listens there");
    assert!(matches!(err, StoreError::Database(_)), "{err}");
    assert!(t.elapsed() < Duration::from_secs(10), "refused within the connect timeout");

    let pg = Postgres::start(&bin);
    let store = open(&pg.database("down"), "a", Duration::from_secs(30));
    store.create(&meta("d", 1)).unwrap();
    let frames = Scene::new(24, 12).frames(0..2, 3);
    store.append("d", 0, &frames[..1], 1).unwrap();
    drop(pg);
    let t = Instant::now();
    let err = store.append("d", 1, &frames[1..], 2).unwrap_err();
    assert!(matches!(err, StoreError::Database(_)), "{err}");
    assert!(t.elapsed() < Duration::from_secs(40), "no hang: {:?}", t.elapsed());
}

/// Restore time of an hour at 2 frames/s from PostgreSQL (as the embedded store's
/// `restore_benchmark_7200_frames`): 7,200 frames, 1024-d vectors, 4 detections each,
/// the default snapshot interval. Ignored by default; prints the figures.
#[test]
#[ignore = "benchmark: cargo test --test it -- --ignored --nocapture postgres_restore_benchmark"]
fn postgres_restore_benchmark() {
    let (bin, _) = require_postgres!();
    let frames: u64 = std::env::var("MSG_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(7_200);
    let policy = SnapshotPolicy::default();
    let pg = Postgres::start(&bin);
    let url = pg.database("bench");
    let scene = Scene::new(1024, 300);
    let mut live = Mapper::new(mapper_config());
    let writer = open(&url, "writer", Duration::from_secs(60));
    writer.create(&meta("hour", 1)).unwrap();
    let t = Instant::now();
    for seq in 0..frames {
        let f = scene.frame(seq, 4);
        live.update(f.clone()).unwrap();
        writer.append("hour", seq, std::slice::from_ref(&f), seq).unwrap();
        if policy.due(seq, seq + 1) {
            writer.save_snapshot("hour", &live).unwrap();
        }
    }
    let build_s = t.elapsed().as_secs_f64();
    writer.leases().unwrap().release_all().unwrap();
    drop(writer);
    let t = Instant::now();
    let reader = open(&url, "reader", Duration::from_secs(60));
    let connect_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    assert_eq!(reader.leases().unwrap().claim("hour").unwrap(), Claim::Acquired);
    let stored = reader.load("hour").unwrap().unwrap();
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let tail = stored.tail.len();
    let t = Instant::now();
    let restored = stored.restore().unwrap();
    let replay_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(restored, live);
    println!(
        "postgres restore benchmark: {frames} frames x (1024-d place + 4 x 1024-d detections), snapshot every {}\n  \
         built in {build_s:.1} s (mapper + append per frame)\n  \
         restore: connect {connect_ms:.0} ms + claim and load {load_ms:.0} ms (snapshot + {tail} frames) + replay {replay_ms:.0} ms = {:.0} ms",
        policy.every,
        connect_ms + load_ms + replay_ms,
    );
}
