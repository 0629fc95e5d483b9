//! Issue 12 item 8: TTL expiry frees what DELETE frees, thumbnails included. In process:
//! an expired session's thumbnails, graph and events are gone like a deleted one's. On the
//! real binary: rounds of many sessions, ended by expiry in one server and by DELETE in
//! another: expiry leaves no more RSS than DELETE, and neither grows from round to round
//! (malloc keeps freed memory for reuse, so a leak shows as growth per round).

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::server_harness::process::ServerProcess;
use crate::server_harness::{png, synthetic_frame, Frame, Options, TestServer};

fn frame_with_thumbnail(id: &str, seed: u32) -> Frame {
    Frame { png: png(320, 240, seed), ..synthetic_frame(id, seed, 2) }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_expired_session_leaves_nothing_behind() {
    let mut opts = Options::tiny();
    opts.server.service.session_ttl = Some(Duration::from_millis(300));
    let srv = TestServer::start(opts).await;
    tokio::spawn(srv.state.service.clone().expire_idle_sessions());
    let id = srv.create_session(json!({})).await;
    assert_eq!(srv.post_frames_json(&id, &[frame_with_thumbnail("f1", 1)]).await.status(), 200);
    let stored_thumbnail = || srv.state.service.store().thumbnail(&id, 0).unwrap();
    assert!(stored_thumbnail().is_some());
    let deadline = Instant::now() + Duration::from_secs(10);
    while srv.state.service.session(&id).is_ok() {
        assert!(Instant::now() < deadline, "the session did not expire");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(stored_thumbnail().is_none(), "thumbnails expire with the session");
    for path in [
        format!("/v1/sessions/{id}"),
        format!("/v1/sessions/{id}/frames/f1/thumbnail"),
        format!("/v1/sessions/{id}/graph"),
    ] {
        assert_eq!(srv.http.get(srv.url(&path)).send().await.unwrap().status(), 404, "{path}");
    }
    assert!(srv.state.service.store().load(&id).unwrap().is_none(), "the store let it go");
    srv.stop().await;
}

const SESSIONS: usize = 100;
const FRAMES: u32 = 4;
const ROUNDS: usize = 4;

/// Fills `SESSIONS` sessions of `FRAMES` frames each; returns their ids.
async fn fill(http: &reqwest::Client, server: &ServerProcess, round: usize) -> Vec<String> {
    let mut ids = Vec::new();
    for s in 0..SESSIONS {
        let r = http.post(server.url("/v1/sessions")).json(&json!({})).send().await.unwrap();
        let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
        let frames: Vec<Value> = (0..FRAMES)
            .map(|f| frame_with_thumbnail(&format!("f{f}"), (round * 1000 + s * 10) as u32 + f).to_json())
            .collect();
        let r = http
            .post(server.url(&format!("/v1/sessions/{id}/frames")))
            .json(&json!({ "frames": frames }))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        ids.push(id);
    }
    ids
}

async fn session_count(http: &reqwest::Client, server: &ServerProcess) -> usize {
    let list: Value = http.get(server.url("/v1/sessions")).send().await.unwrap().json().await.unwrap();
    list["sessions"].as_array().map_or(0, Vec::len)
}

/// RSS in MiB after each round (its sessions ended by expiry or DELETE), and what the
/// first round's sessions held while alive.
async fn rounds(server: &ServerProcess, expire: bool) -> (Vec<f64>, f64) {
    let http = reqwest::Client::new();
    let mut rss = Vec::new();
    let mut footprint = 0.0;
    for round in 0..ROUNDS {
        let before = server.rss_mib();
        let ids = fill(&http, server, round).await;
        if round == 0 {
            footprint = server.rss_mib() - before;
        }
        if expire {
            let deadline = Instant::now() + Duration::from_secs(30);
            while session_count(&http, server).await > 0 {
                assert!(Instant::now() < deadline, "sessions did not expire");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        } else {
            for id in ids {
                assert_eq!(http.delete(server.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().status(), 204);
            }
        }
        rss.push(server.rss_mib());
    }
    (rss, footprint)
}

/// One malloc arena: where freed blocks land then depends less on which thread freed
/// them, so the two servers' RSS compare objects kept, not thread timing.
fn start(flags: &[&str]) -> ServerProcess {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_msg-server"));
    cmd.env("MALLOC_ARENA_MAX", "1");
    ServerProcess::start_with(cmd, crate::server_harness::tiny_weights(), flags)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_after_expiry_equals_memory_after_delete() {
    let deleting = start(&["--in-memory"]);
    let (deleted, footprint) = rounds(&deleting, false).await;
    drop(deleting);
    let expiring = start(&["--in-memory", "--session-ttl", "2s"]);
    let (expired, _) = rounds(&expiring, true).await;
    println!(
        "RSS after each round of {SESSIONS} sessions x {FRAMES} frames: DELETE {deleted:.1?} MiB, TTL expiry {expired:.1?} MiB; one round's sessions hold {footprint:.1} MiB"
    );
    // Were expired sessions (or their thumbnails) kept, each round would add its footprint.
    assert!(footprint > 1.0, "the sessions must hold measurable memory: {footprint:.1} MiB");
    // Expiry frees at least what DELETE frees (malloc's placement differs between the two
    // runs by a few MiB either way; measured: expiry ends lower).
    let (d, e) = (deleted[ROUNDS - 1], expired[ROUNDS - 1]);
    assert!(e < d + footprint / 2.0, "after expiry {e:.1} MiB vs after delete {d:.1} MiB");
    // Neither grows once malloc has the first round's memory to reuse: a leak of the
    // ended sessions would add a footprint per round.
    for (what, rss) in [("DELETE", &deleted), ("expiry", &expired)] {
        let growth = rss[ROUNDS - 1] - rss[1];
        assert!(growth < footprint / 4.0, "{what} rounds grow by {growth:.1} MiB: {rss:?}");
    }
}
