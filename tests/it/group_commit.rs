//! Issue 13 items 3 and 4: the applier stores each model batch in one redb commit (one
//! fsync per batch, counted at the file backend), answers only after it, keeps each
//! session's order when one batch holds several of its jobs; and several model threads
//! (`--workers 2`) give every session the graph it gets alone, in upload order.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::future::join_all;
use msg_server::engine::EngineConfig;
use msg_server::service::ServiceOptions;
use msg_server::store::{RedbStore, SnapshotPolicy};
use serde_json::{json, Value};

use crate::server_harness::{self, synthetic_frame, Frame, Options, TestServer};

/// redb's file backend, counting fsyncs.
#[derive(Debug)]
struct CountingDisk {
    inner: redb::backends::FileBackend,
    syncs: Arc<AtomicU64>,
}

impl redb::StorageBackend for CountingDisk {
    fn len(&self) -> std::io::Result<u64> {
        self.inner.len()
    }
    fn read(&self, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
        self.inner.read(offset, len)
    }
    fn set_len(&self, len: u64) -> std::io::Result<()> {
        self.inner.set_len(len)
    }
    fn sync_data(&self, eventual: bool) -> std::io::Result<()> {
        self.syncs.fetch_add(1, Ordering::SeqCst);
        self.inner.sync_data(eventual)
    }
    fn write(&self, offset: u64, data: &[u8]) -> std::io::Result<()> {
        self.inner.write(offset, data)
    }
}

/// Answers of one NDJSON upload of `frames`.
async fn stream_all(srv: &TestServer, id: &str, frames: &[Frame]) -> Vec<Value> {
    let body: String = frames.iter().map(|f| format!("{}\n", f.to_json())).collect();
    let r = srv.post_ndjson(id, body).await;
    assert_eq!(r.status(), 200);
    r.text().await.unwrap().lines().map(|l| serde_json::from_str(l).expect("NDJSON")).collect()
}

/// One frame per request, in order; the place index of each answer.
async fn post_one_by_one(srv: &TestServer, id: &str, frames: &[Frame]) -> Vec<u64> {
    let mut places = Vec::new();
    for f in frames {
        let r = srv.post_frames_json(id, std::slice::from_ref(f)).await;
        assert_eq!(r.status(), 200);
        let body: Value = r.json().await.unwrap();
        places.push(body["frames"][0]["place_index"].as_u64().unwrap());
    }
    places
}

/// The live graph's places, in place-index order.
fn place_ids(srv: &TestServer, id: &str) -> Vec<String> {
    let entry = srv.state.service.session(id).unwrap();
    let live = entry.lock();
    live.session.mapper().places().iter().map(|p| p.frame_id.clone()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn each_batch_is_one_commit_and_one_fsync() {
    let dir = tempfile::tempdir().unwrap();
    let syncs = Arc::new(AtomicU64::new(0));
    let counter = syncs.clone();
    let store = Arc::new(
        RedbStore::open_with_backend(dir.path(), move |inner| Box::new(CountingDisk { inner, syncs: counter.clone() }))
            .unwrap(),
    );
    let mut opts = Options::tiny();
    // Snapshots are commits of their own: off, so every commit counted is a batch's.
    opts.server.service =
        ServiceOptions { store: store.clone(), snapshots: SnapshotPolicy { every: 0 }, ..ServiceOptions::default() };
    let srv = TestServer::start(opts).await;

    // Creating a session is one commit: what one commit costs in fsyncs.
    let before = syncs.load(Ordering::SeqCst);
    let streamed = srv.create_session(json!({})).await;
    let per_commit = syncs.load(Ordering::SeqCst) - before;
    assert!(per_commit >= 1, "a durable commit fsyncs");
    let mut posted = Vec::new();
    for _ in 0..8 {
        posted.push(srv.create_session(json!({})).await);
    }

    let stats = srv.state.service.engine().stats();
    let (syncs0, batches0) = (syncs.load(Ordering::SeqCst), stats.batches_total.load(Ordering::SeqCst));
    let stream_frames: Vec<Frame> = (0..16).map(|i| synthetic_frame(&format!("st-{i:02}"), 500 + i, 2)).collect();
    let per_session: Vec<Vec<Frame>> = (0..8u32)
        .map(|s| (0..5).map(|i| synthetic_frame(&format!("p{s}-{i}"), s * 10 + i, (i % 3) as usize)).collect())
        .collect();
    let (lines, places) = tokio::join!(
        stream_all(&srv, &streamed, &stream_frames),
        join_all(posted.iter().zip(&per_session).map(|(id, frames)| post_one_by_one(&srv, id, frames)))
    );
    let syncs_used = syncs.load(Ordering::SeqCst) - syncs0;
    let batches = stats.batches_total.load(Ordering::SeqCst) - batches0;
    let commits = srv.state.service.commits().commits_total.load(Ordering::SeqCst);
    let jobs = (stream_frames.len() + per_session.iter().map(Vec::len).sum::<usize>()) as u64;

    // The pipelined stream puts several jobs of one session into one batch: they are
    // stored and applied in upload order.
    assert_eq!(lines.len(), stream_frames.len());
    for (i, (l, f)) in lines.iter().zip(&stream_frames).enumerate() {
        assert!(l.get("error").is_none(), "frame refused: {l}");
        assert_eq!((l["frame_id"].as_str(), l["place_index"].as_u64()), (Some(f.frame_id.as_str()), Some(i as u64)));
    }
    for p in &places {
        assert_eq!(p, &(0..5).collect::<Vec<u64>>());
    }
    // What was acknowledged is in the store, in order.
    for (id, frames) in posted.iter().zip(&per_session).chain([(&streamed, &stream_frames)]) {
        let stored = store_ids(&store, id);
        assert_eq!(stored, frames.iter().map(|f| f.frame_id.clone()).collect::<Vec<_>>());
        assert_eq!(place_ids(&srv, id), stored);
    }
    assert_eq!(commits, batches, "one commit per model batch ({commits} commits, {batches} batches)");
    assert_eq!(syncs_used, commits * per_commit, "{syncs_used} fsyncs for {commits} commits of {per_commit}");
    assert!(commits < jobs, "batches carried several requests' frames: {commits} commits for {jobs} requests");
    eprintln!("{jobs} requests, {batches} batches, {commits} commits, {syncs_used} fsyncs");
    srv.stop().await;
}

fn store_ids(store: &RedbStore, id: &str) -> Vec<String> {
    use msg_server::store::SessionStore;
    let stored = store.load(id).unwrap().expect("stored session");
    stored.tail.iter().map(|f| f.frame_id.clone()).collect()
}

/// Sessions streamed at once through two model threads: each ends with the graph it gets
/// alone, its frames in upload order, although the threads finish batches in any order.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_workers_keep_each_sessions_order() {
    let mut opts = Options::tiny();
    opts.engine = EngineConfig { workers: 2, ..EngineConfig::new(4, 256) };
    let srv = TestServer::start(opts).await;
    let inputs: Vec<Vec<Frame>> = (0..6u32)
        .map(|s| {
            (0..10)
                .map(|i| synthetic_frame(&format!("{:02}-{s}", (i * 7) % 10), s * 100 + i, (i % 4) as usize))
                .collect()
        })
        .collect();
    let mut together = Vec::new();
    for _ in &inputs {
        together.push(srv.create_session(json!({})).await);
    }
    let answers = join_all(together.iter().zip(&inputs).map(|(id, frames)| stream_all(&srv, id, frames))).await;
    for (lines, frames) in answers.iter().zip(&inputs) {
        assert_eq!(lines.len(), frames.len());
        for (i, (l, f)) in lines.iter().zip(frames).enumerate() {
            assert!(l.get("error").is_none(), "frame refused: {l}");
            assert_eq!(l["frame_id"], f.frame_id.as_str());
            assert_eq!(l["place_index"], i, "applied in upload order");
        }
    }
    let stats = srv.state.service.engine().stats();
    assert!(stats.batches_total.load(Ordering::SeqCst) < stats.frames_total.load(Ordering::SeqCst), "batched");
    srv.assert_same_as_one_by_one(&together, &inputs, "two-worker").await;
    server_harness::expect_error(srv.post_frames_json(&together[0], &inputs[0][..1]).await, 409, "duplicate_frame")
        .await;
    srv.stop().await;
}
