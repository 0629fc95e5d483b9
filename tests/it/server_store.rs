//! The server over a durable store: sessions survive a restart and continue exactly, DELETE
//! and the TTL remove data from the database, a store failure acknowledges nothing, and the
//! optional API key guards every route but the probes (/health, /ready).

use crate::server_harness;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use msg_server::graph::mapper::Mapper;
use msg_server::server::auth::ApiKey;
use msg_server::service::ServiceOptions;
use msg_server::store::{
    MemoryStore, RedbStore, SessionMeta, SessionStore, SessionSummary, SnapshotPolicy, StoreError, StoredSession,
};
use serde_json::{json, Value};
use server_harness::{expect_error, synthetic_frame, Options, TestServer};

fn durable(dir: &Path, snapshot_every: u64) -> Options {
    let mut opts = Options::tiny();
    opts.server.service = ServiceOptions {
        store: Arc::new(open_when_free(dir)),
        snapshots: SnapshotPolicy { every: snapshot_every },
        ..ServiceOptions::default()
    };
    opts
}

/// redb locks its file while open; a stopped server's last snapshot thread may hold the
/// store a moment longer.
fn open_when_free(dir: &Path) -> RedbStore {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        match RedbStore::open(dir) {
            Ok(store) => return store,
            Err(e) if std::time::Instant::now() < deadline => {
                eprintln!("store busy ({e}); retrying");
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("{e}"),
        }
    }
}

async fn session_info(srv: &TestServer, id: &str) -> Value {
    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap();
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

/// Sends frames one request each, as a robot would (and so each runs in a batch of one,
/// which keeps model outputs bit-identical between runs).
async fn send(srv: &TestServer, id: &str, seeds: std::ops::Range<u32>) {
    for seed in seeds {
        let r =
            srv.post_frames_json(id, &[synthetic_frame(&format!("f{seed:03}"), seed, (seed % 3) as usize + 1)]).await;
        assert_eq!(r.status(), 200, "frame {seed}: {}", r.text().await.unwrap());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restarted_server_continues_its_sessions_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let settings = json!({"pp_threshold": 0.4, "object_threshold": 0.3, "box_source": "ground_truth"});

    let reference = TestServer::start(Options::tiny()).await;
    let ref_id = reference.create_session(settings.clone()).await;
    send(&reference, &ref_id, 0..12).await;
    let expected = reference.results_json(&ref_id).await;
    reference.stop().await;

    // Snapshots every 4 frames: the restart loads one and replays the rest.
    let first = TestServer::start(durable(dir.path(), 4)).await;
    let id = first.create_session(settings).await;
    send(&first, &id, 0..7).await;
    let before = first.results_json(&id).await;
    first.stop().await;

    let second = TestServer::start(durable(dir.path(), 4)).await;
    let info = session_info(&second, &id).await;
    assert_eq!(info["counts"]["places"], 7);
    assert_eq!(info["config"]["pp_threshold"].as_f64().unwrap() as f32, 0.4);
    assert_eq!(info["config"]["box_source"], "ground_truth");
    assert_eq!(info["last_event_id"], 7, "event ids continue after a restart");
    assert_eq!(second.results_json(&id).await, before);
    // A frame it already has is still a duplicate: a client retrying after the restart can
    // tell it was applied.
    let again = second.post_frames_json(&id, &[synthetic_frame("f006", 6, 1)]).await;
    expect_error(again, 409, "duplicate_frame").await;
    send(&second, &id, 7..12).await;
    let results = second.results_json(&id).await;
    second.stop().await;
    // Same object ids, same edges, as the run that never stopped (up to the session id).
    let strip = |mut v: Value| {
        v.as_object_mut().unwrap().remove("video_id");
        v
    };
    assert_eq!(strip(results), strip(expected));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn delete_and_ttl_remove_sessions_from_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = durable(dir.path(), 0);
    opts.server.service.session_ttl = Some(Duration::from_millis(400));
    let srv = TestServer::start(opts).await;
    let gone = srv.create_session(json!({})).await;
    let kept = srv.create_session(json!({})).await;
    send(&srv, &gone, 0..2).await;
    let r = srv.http.delete(srv.url(&format!("/v1/sessions/{gone}"))).send().await.unwrap();
    assert_eq!(r.status(), 204);
    expect_error(
        srv.http.get(srv.url(&format!("/v1/sessions/{gone}"))).send().await.unwrap(),
        404,
        "session_not_found",
    )
    .await;

    let idle = srv.create_session(json!({})).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    send(&srv, &kept, 0..1).await;
    let state = srv.state.clone();
    let expired = tokio::task::spawn_blocking(move || state.service.expire_idle()).await.unwrap().unwrap();
    assert_eq!(expired, std::slice::from_ref(&idle));
    expect_error(
        srv.http.get(srv.url(&format!("/v1/sessions/{idle}"))).send().await.unwrap(),
        404,
        "session_not_found",
    )
    .await;
    srv.stop().await;

    let store = open_when_free(dir.path());
    let ids: Vec<String> = store.list().unwrap().into_iter().map(|s| s.id).collect();
    assert_eq!(ids, std::slice::from_ref(&kept));
    assert!(store.load(&gone).unwrap().is_none());
    assert!(store.load(&idle).unwrap().is_none());
    assert_eq!(store.load(&kept).unwrap().unwrap().frames, 1);
}

/// A store whose appends fail while `down` is set (a full disk, a lost network store).
struct FlakyStore {
    inner: MemoryStore,
    down: AtomicBool,
}

impl SessionStore for FlakyStore {
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        self.inner.create(meta)
    }
    fn append_many(&self, appends: &[msg_server::store::Append<'_>]) -> Vec<Result<(), StoreError>> {
        if self.down.load(Ordering::SeqCst) {
            return appends.iter().map(|_| Err(StoreError::Database("disk full".into()))).collect();
        }
        self.inner.append_many(appends)
    }
    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        self.inner.update_meta(meta)
    }
    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        self.inner.save_snapshot(id, mapper)
    }
    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError> {
        self.inner.load(id)
    }
    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        self.inner.list()
    }
    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        self.inner.delete(id)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_failing_store_acknowledges_nothing_and_the_session_recovers() {
    let store = Arc::new(FlakyStore { inner: MemoryStore::new(), down: AtomicBool::new(false) });
    let mut opts = Options::tiny();
    opts.server.service.store = store.clone();
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    send(&srv, &id, 0..3).await;
    let before = srv.results_json(&id).await;

    store.down.store(true, Ordering::SeqCst);
    let r = srv.post_frames_json(&id, &[synthetic_frame("f003", 3, 2), synthetic_frame("f004", 4, 1)]).await;
    expect_error(r, 503, "store_unavailable").await;
    assert_eq!(srv.results_json(&id).await, before, "an unstored frame must not show in the graph");
    assert_eq!(session_info(&srv, &id).await["counts"]["places"], 3);

    store.down.store(false, Ordering::SeqCst);
    // The refused frames were never applied, so the same ids go in now.
    send(&srv, &id, 3..5).await;
    assert_eq!(session_info(&srv, &id).await["counts"]["places"], 5);
    assert_eq!(store.load(&id).unwrap().unwrap().frames, 5);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_api_key_guards_every_route_but_the_probes() {
    let mut opts = Options::tiny();
    opts.server.api_key = Some(ApiKey::new("s3cret"));
    let srv = TestServer::start(opts).await;
    assert_eq!(srv.http.get(srv.url("/health")).send().await.unwrap().status(), 200);
    let ready = srv.http.get(srv.url("/ready")).send().await.unwrap();
    assert_eq!(ready.status(), 200, "readiness probes carry no key");
    assert_eq!(ready.json::<serde_json::Value>().await.unwrap()["ready"], true);
    for path in ["/info", "/metrics", "/v1/openapi.json", "/v1/sessions", "/v1/sessions/x/graph", "/no/such/route"] {
        for headers in [
            vec![],
            vec![("authorization", "Bearer wrong")],
            vec![("x-api-key", "s3cre")],
            vec![("authorization", "s3cret")],
        ] {
            let mut req = srv.http.get(srv.url(path));
            for (k, v) in &headers {
                req = req.header(*k, *v);
            }
            let r = req.send().await.unwrap();
            assert_eq!(r.headers().get("www-authenticate").map(|v| v.to_str().unwrap()), Some("Bearer"), "{path}");
            expect_error(r, 401, "unauthorized").await;
        }
    }
    let r = srv.http.post(srv.url("/v1/sessions")).body("{}").send().await.unwrap();
    expect_error(r, 401, "unauthorized").await;
    assert!(srv.state.service.session_count() == 0, "an unauthorised request must not create anything");

    let r = srv.http.post(srv.url("/v1/sessions")).bearer_auth("s3cret").json(&json!({})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).header("x-api-key", "s3cret").send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(srv.http.get(srv.url("/ready")).bearer_auth("s3cret").send().await.unwrap().status(), 200);
    srv.stop().await;
}
