//! Issue 29 item 1 on PostgreSQL: rows changed by hand (a flipped byte in a record, a frame
//! deleted, a record copied from another session, a negative count, garbage meta) are
//! typed errors of their own session, never a panic and never another session's data; a
//! replica that takes such a session over quarantines it (500 `session_corrupt`, listed,
//! counted) and serves the rest; `msg-server store check --store` reports, exports and
//! drops them. Runs where the other PostgreSQL tests run (a throwaway cluster on loopback;
//! skipped without one unless `MSG_REQUIRE_POSTGRES=1`).

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use msg_server::graph::mapper::Mapper;
use msg_server::store::postgres::{LeaseOptions, PostgresStore};
use msg_server::store::{check_sessions, restore_one, SessionMeta, SessionStore, SnapshotPolicy, StoreError};
use serde_json::Value;

use crate::common;
use crate::common::pg::Postgres;
use crate::server_harness::{expect_error, Options, TestServer};
use crate::store_durability::{feed, json, mapper_config, Scene};

fn open(url: &str, name: &str) -> PostgresStore {
    PostgresStore::connect(url, LeaseOptions { owner_url: format!("http://{name}"), ttl: Duration::from_secs(30) })
        .unwrap()
}

fn sql(bin: &std::path::Path, pg: &Postgres, db: &str, statement: &str) -> String {
    let out = std::process::Command::new(bin.join("psql"))
        .args(["-h", "127.0.0.1", "-p", &pg.port.to_string(), "-U", "msg", "-d", db, "-v", "ON_ERROR_STOP=1", "-At"])
        .arg("-c")
        .arg(statement)
        .output()
        .unwrap();
    assert!(out.status.success(), "{statement}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

fn meta(id: &str, created: u64) -> SessionMeta {
    SessionMeta {
        id: id.into(),
        mapper: mapper_config(),
        settings: crate::store_damage::settings(),
        created_at_ms: created,
    }
}

/// Sessions `ids`, 9 frames each (a snapshot after 4: damage to frames 4.. is met by a
/// restore), previews of place 0; their mappers.
fn fill(store: &PostgresStore, ids: &[&str]) -> Vec<Mapper> {
    let scene = Scene::new(16, 6);
    ids.iter()
        .enumerate()
        .map(|(k, id)| {
            store.create(&meta(id, 10 + k as u64)).unwrap();
            let mut live = Mapper::new(mapper_config());
            feed(store, &mut live, id, &scene.frames(0..4, 2), 2, SnapshotPolicy { every: 4 });
            feed(store, &mut live, id, &scene.frames(4..9, 2), 2, SnapshotPolicy { every: 0 });
            store.put_thumbnails(id, &[(0, format!("jpeg-{id}").as_bytes())]).unwrap();
            live
        })
        .collect()
}

const DAMAGE: [(&str, &str); 6] = [
    ("a", "UPDATE msg_frames SET record = set_byte(record, 20, get_byte(record, 20) # 1) WHERE session_id = 'a' AND seq = 5"),
    ("b", "DELETE FROM msg_frames WHERE session_id = 'b' AND seq = 7"),
    ("c", "UPDATE msg_frames SET record = (SELECT record FROM msg_frames WHERE session_id = 'g' AND seq = 8) WHERE session_id = 'c' AND seq = 8"),
    ("d", "UPDATE msg_sessions SET frames = -3 WHERE id = 'd'"),
    ("e", "UPDATE msg_sessions SET meta = '\\x0102'::bytea WHERE id = 'e'"),
    ("f", "UPDATE msg_sessions SET meta = (SELECT meta FROM msg_sessions WHERE id = 'g') WHERE id = 'f'"),
];

#[test]
fn rows_changed_by_hand_are_typed_errors_of_their_own_session() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("damage");
    let store = open(&url, "a");
    let ids = ["a", "b", "c", "d", "e", "f", "g"];
    let live = fill(&store, &ids);
    for (_, statement) in DAMAGE {
        sql(&bin, &pg, "damage", statement);
    }
    // g's snapshot damaged too (a shortcut only: it replays the log) and a's preview
    // copied over g's.
    sql(
        &bin,
        &pg,
        "damage",
        "UPDATE msg_snapshots SET record = set_byte(record, 30, get_byte(record, 30) # 8) WHERE session_id = 'g'",
    );
    sql(&bin, &pg, "damage", "UPDATE msg_thumbnails SET record = (SELECT record FROM msg_thumbnails WHERE session_id = 'a' AND seq = 0) WHERE session_id = 'g' AND seq = 0");

    let checks = check_sessions(&store).unwrap();
    let damaged: BTreeSet<&str> = checks.iter().filter(|c| c.damage.is_some()).map(|c| c.id.as_str()).collect();
    assert_eq!(damaged, BTreeSet::from(["a", "b", "c", "d", "e", "f"]), "{checks:?}");
    let g = checks.iter().find(|c| c.id == "g").unwrap();
    assert_eq!((g.frames, &g.damage), (9, &None));
    for (id, _) in DAMAGE {
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| restore_one(&store, id))) {
            Ok(Err(StoreError::Corrupt { .. } | StoreError::Replay { .. })) => {}
            Ok(Ok(_)) if id == "d" => {} // listed as unreadable; its load reads no count
            other => panic!("{id}: {other:?}"),
        }
    }
    let restored = restore_one(&store, "g").unwrap().unwrap();
    assert_eq!(json(&restored.mapper), json(&live[6]), "g is served exactly as stored");
    assert!(store.thumbnail("g", 0).is_err(), "another session's preview is refused, not served");
    assert_eq!(store.thumbnail("a", 0).unwrap().as_deref(), Some(b"jpeg-a".as_slice()));
    let failed = store.list_unreadable().unwrap();
    assert_eq!(failed.iter().map(|(id, _)| id.as_str()).collect::<Vec<_>>(), ["d"], "{failed:?}");
    drop(store);

    // store check --store: reports (exit 2), exports, drops (exit 0) and keeps g.
    let check = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_msg-server"))
            .args(["store", "check", "--store", &url])
            .args(args)
            .env_remove("MSG_DATA_DIR")
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(!stderr.contains("panicked"), "{stderr}");
        (out.status.code(), serde_json::from_slice::<Value>(&out.stdout).unwrap_or(Value::Null), stderr)
    };
    let (code, report, stderr) = check(&[]);
    assert_eq!(code, Some(2), "{report}\n{stderr}");
    assert_eq!(report["damaged"], 6, "{report}");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a.json");
    let (code, _, stderr) = check(&["--export", "a", file.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{stderr}");
    let export: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(export["frames"].as_array().unwrap().len(), 8, "all but the damaged frame: {export}");
    assert_eq!(export["unreadable_frames"][0]["seq"], 5);
    assert_eq!(export["replayed_frames"], 5, "the graph of the frames before the damaged one");
    let (code, report, stderr) = check(&["--drop-damaged"]);
    assert_eq!(code, Some(0), "{report}\n{stderr}");
    assert_eq!(report["dropped"].as_array().unwrap().len(), 6, "{report}");
    let (code, report, _) = check(&[]);
    assert_eq!((code, report["damaged"].clone()), (Some(0), Value::from(0)), "{report}");
    let store = open(&url, "b");
    assert_eq!(store.list().unwrap().iter().map(|s| s.id.as_str()).collect::<Vec<_>>(), ["g"]);
}

/// A replica asked for a damaged session takes it over, finds the damage and quarantines
/// it (holding its lease, so every replica's requests for it end here): 500
/// `session_corrupt`, listed and counted; the healthy session is served; DELETE removes it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_quarantines_a_damaged_session_it_takes_over() {
    let (bin, _) = require_postgres!();
    let pg = Postgres::start(&bin);
    let url = pg.database("takeover");
    {
        let store = open(&url, "writer");
        fill(&store, &["good", "bad"]);
        store.leases().unwrap().release_all().unwrap();
    }
    sql(&bin, &pg, "takeover", "UPDATE msg_frames SET record = set_byte(record, 25, get_byte(record, 25) # 2) WHERE session_id = 'bad' AND seq = 6");
    let mut opts = Options::tiny();
    let store = open(&url, "server");
    opts.server.service.store = Arc::new(store);
    let srv = TestServer::start(opts).await;
    let r = srv.http.get(srv.url("/v1/sessions/good")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let info: Value = r.json().await.unwrap();
    assert_eq!((info["state"].as_str(), info["counts"]["places"].as_u64()), (Some("ok"), Some(9)));
    let body =
        expect_error(srv.http.get(srv.url("/v1/sessions/bad")).send().await.unwrap(), 500, "session_corrupt").await;
    assert!(body["error"].as_str().unwrap().contains("checksum"), "{body}");
    expect_error(srv.http.get(srv.url("/v1/sessions/bad/graph")).send().await.unwrap(), 500, "session_corrupt").await;
    let list: Value = srv.http.get(srv.url("/v1/sessions")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["unreadable"][0]["id"], "bad", "{list}");
    assert_eq!(list["unreadable"][0]["state"], "damaged", "{list}");
    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.lines().any(|l| l == "msg_sessions_damaged 1"), "{metrics}");
    let r = srv.http.delete(srv.url("/v1/sessions/bad")).send().await.unwrap();
    assert_eq!(r.status(), 204);
    expect_error(srv.http.get(srv.url("/v1/sessions/bad")).send().await.unwrap(), 404, "session_not_found").await;
    srv.stop().await;
}
