//! Issue 12, item 12: the viewer at scale. Thumbnails are kept in the session store, so they
//! survive a restart and go with the session.
//! `cargo test --test it viewer_scale:: -- --nocapture`.

use crate::server_harness;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use msg_server::graph::mapper::{FrameInput, Mapper};
use msg_server::model::preprocess::BoxSource;
use msg_server::service::ServiceOptions;
use msg_server::store::{MemoryStore, RedbStore, SessionStore, StoreError};
use serde_json::{json, Value};
use server_harness::{expect_error, synthetic_frame, Options, TestServer};

fn durable(dir: &Path, ttl: Option<Duration>) -> Options {
    let mut opts = Options::tiny();
    opts.server.service =
        ServiceOptions { store: Arc::new(open_when_free(dir)), session_ttl: ttl, ..ServiceOptions::default() };
    opts
}

/// redb locks its file while open; a stopped server's last snapshot thread may hold it a
/// moment longer.
fn open_when_free(dir: &Path) -> RedbStore {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match RedbStore::open(dir) {
            Ok(store) => return store,
            Err(e) if Instant::now() < deadline => {
                eprintln!("store busy ({e}); retrying");
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => panic!("{e}"),
        }
    }
}

async fn thumbnail(srv: &TestServer, session: &str, frame: &str) -> reqwest::Response {
    srv.http.get(srv.url(&format!("/v1/sessions/{session}/frames/{frame}/thumbnail"))).send().await.unwrap()
}

async fn jpeg_of(srv: &TestServer, session: &str, frame: &str) -> Vec<u8> {
    let r = thumbnail(srv, session, frame).await;
    assert_eq!(r.status(), 200, "thumbnail of {frame}");
    assert_eq!(r.headers()["content-type"], "image/jpeg");
    let bytes = r.bytes().await.unwrap().to_vec();
    assert!(image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg).is_ok(), "{frame}: not a JPEG");
    bytes
}

/// Thumbnails are written with the frames and read from the store on demand: after a
/// restart on the same data dir the route serves the very bytes it served before; DELETE
/// and TTL expiry take them out of the database with the session.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn thumbnails_survive_a_restart_and_go_with_the_session() {
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<_> = (0..5).map(|k| synthetic_frame(&format!("f{k}"), k, 1)).collect();

    let first = TestServer::start(durable(dir.path(), None)).await;
    let kept = first.create_session(json!({"box_source": "ground_truth"})).await;
    let deleted = first.create_session(json!({"box_source": "ground_truth"})).await;
    for id in [&kept, &deleted] {
        assert_eq!(first.post_frames_json(id, &frames[..3]).await.status(), 200);
        assert_eq!(first.post_frames_json(id, &frames[3..]).await.status(), 200);
    }
    let mut before = Vec::new();
    for f in &frames {
        before.push(jpeg_of(&first, &kept, &f.frame_id).await);
    }
    first.stop().await;

    let second = TestServer::start(durable(dir.path(), None)).await;
    for (f, jpeg) in frames.iter().zip(&before) {
        assert_eq!(&jpeg_of(&second, &kept, &f.frame_id).await, jpeg, "{} after the restart", f.frame_id);
    }
    expect_error(thumbnail(&second, &kept, "nope").await, 404, "thumbnail_not_found").await;
    assert_eq!(second.http.delete(second.url(&format!("/v1/sessions/{deleted}"))).send().await.unwrap().status(), 204);
    expect_error(thumbnail(&second, &deleted, "f0").await, 404, "session_not_found").await;
    second.stop().await;

    // TTL expiry: the session idles past its TTL and the expiry pass deletes it.
    let third = TestServer::start(durable(dir.path(), Some(Duration::from_millis(300)))).await;
    let state = third.state.clone();
    tokio::time::sleep(Duration::from_millis(400)).await;
    let expired = tokio::task::spawn_blocking(move || state.service.expire_idle()).await.unwrap().unwrap();
    assert_eq!(expired, std::slice::from_ref(&kept));
    expect_error(thumbnail(&third, &kept, "f0").await, 404, "session_not_found").await;
    third.stop().await;

    let store = open_when_free(dir.path());
    for id in [&kept, &deleted] {
        for seq in 0..frames.len() as u64 {
            assert_eq!(store.thumbnail(id, seq).unwrap(), None, "session {id} place {seq} kept its thumbnail");
        }
    }
}

/// The store contract for both stores: previews belong to stored frames only, are read
/// back as written, and are deleted with their session.
#[test]
fn both_stores_keep_thumbnails_by_place_and_drop_them_with_the_session() {
    let dir = tempfile::tempdir().unwrap();
    let stores: [Box<dyn SessionStore>; 2] =
        [Box::new(MemoryStore::new()), Box::new(RedbStore::open(dir.path()).unwrap())];
    for store in &stores {
        let srv_meta = session_meta_via_service(store.as_ref());
        let id = srv_meta.as_str();
        let frames = vec![place_frame("a", vec![1.0, 0.0]), place_frame("b", vec![0.0, 1.0])];
        store.append_with_thumbnails(id, 0, &frames, &[Some(b"jpeg-a"), None], 5).unwrap();
        assert_eq!(store.thumbnail(id, 0).unwrap().as_deref(), Some(&b"jpeg-a"[..]));
        assert_eq!(store.thumbnail(id, 1).unwrap(), None, "a frame without a preview");
        assert_eq!(store.load(id).unwrap().unwrap().frames, 2, "the frame without a preview is stored");
        store.put_thumbnails(id, &[(1, b"jpeg-b")]).unwrap();
        assert_eq!(store.thumbnail(id, 1).unwrap().as_deref(), Some(&b"jpeg-b"[..]));
        assert!(matches!(store.put_thumbnails(id, &[(2, b"x")]), Err(StoreError::OutOfOrder { .. })));
        assert!(store.delete(id).unwrap());
        assert_eq!(store.thumbnail(id, 0).unwrap(), None);
    }
}

/// A store that cannot keep previews (the trait's default) still stores every frame: the
/// viewer answers 404 for the picture and draws a placeholder.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_without_thumbnails_still_takes_every_frame() {
    struct NoPreviews(MemoryStore);
    impl SessionStore for NoPreviews {
        fn create(&self, meta: &msg_server::store::SessionMeta) -> Result<(), StoreError> {
            self.0.create(meta)
        }
        fn append(&self, id: &str, first_seq: u64, frames: &[FrameInput], now_ms: u64) -> Result<(), StoreError> {
            self.0.append(id, first_seq, frames, now_ms)
        }
        fn put_thumbnails(&self, _: &str, _: &[(u64, &[u8])]) -> Result<(), StoreError> {
            Err(StoreError::Database("no room for previews".into()))
        }
        fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
            self.0.save_snapshot(id, mapper)
        }
        fn load(&self, id: &str) -> Result<Option<msg_server::store::StoredSession>, StoreError> {
            self.0.load(id)
        }
        fn list(&self) -> Result<Vec<msg_server::store::SessionSummary>, StoreError> {
            self.0.list()
        }
        fn delete(&self, id: &str) -> Result<bool, StoreError> {
            self.0.delete(id)
        }
    }
    let mut opts = Options::tiny();
    opts.server.service.store = Arc::new(NoPreviews(MemoryStore::new()));
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({"box_source": "ground_truth"})).await;
    let r = srv.post_frames_json(&id, &[synthetic_frame("f0", 0, 1), synthetic_frame("f1", 1, 2)]).await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 2);
    expect_error(thumbnail(&srv, &id, "f0").await, 404, "thumbnail_not_found").await;
    srv.stop().await;
}

fn place_frame(id: &str, place: Vec<f32>) -> FrameInput {
    FrameInput { frame_id: id.into(), place, detections: vec![], image_size: (64, 48) }
}

/// A session row made the way the server makes it (so whatever the meta holds, it is
/// filled in by the code that owns it); returns the id.
fn session_meta_via_service(store: &dyn SessionStore) -> String {
    let meta =
        msg_server::service::session::Session::new(format!("s{}", store.list().unwrap().len()), default_config())
            .store_meta();
    store.create(&meta).unwrap();
    meta.id
}

fn default_config() -> msg_server::service::session::SessionConfig {
    msg_server::service::session::SessionConfig {
        mode: msg_server::model::embedder::Mode::Aomsg,
        pp_threshold: 0.5,
        object_threshold: 0.5,
        box_source: BoxSource::GroundTruth,
        detector: None,
    }
}
