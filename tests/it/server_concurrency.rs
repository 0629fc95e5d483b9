//! Sessions streaming at once are batched together by the engine, yet each gets exactly
//! the graph it gets alone, with its frames applied in upload order.

use crate::server_harness;

use std::sync::atomic::Ordering;

use futures_util::future::join_all;
use serde_json::{json, Value};
use server_harness::{synthetic_frame, Frame, Options, TestServer};

const SESSIONS: u32 = 8;
const FRAMES: u32 = 12;

fn session_frames(s: u32) -> Vec<Frame> {
    // Ids that do not sort in upload order, so order mistakes would show.
    (0..FRAMES)
        .map(|i| synthetic_frame(&format!("{:02}-{s}", (i * 7) % FRAMES), s * 100 + i, (i % 4) as usize))
        .collect()
}

/// Streams all frames in one NDJSON upload; returns the answer lines.
async fn stream_all(srv: &TestServer, id: &str, frames: &[Frame]) -> Vec<Value> {
    let body: String = frames.iter().map(|f| format!("{}\n", f.to_json())).collect();
    let r = srv.post_ndjson(id, body).await;
    assert_eq!(r.status(), 200);
    r.text().await.unwrap().lines().map(|l| serde_json::from_str(l).expect("NDJSON")).collect()
}

/// Equal JSON, except that floats may differ by 1e-5: a batch of other sizes runs the
/// GEMMs with other blockings, which moves similarities by an ulp or so.
fn assert_close(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>(), "{at}: keys");
            for (k, v) in x {
                assert_close(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: length");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                assert_close(v, w, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-5, "{at}: {x} vs {y}");
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

fn check_order(lines: &[Value], frames: &[Frame]) {
    assert_eq!(lines.len(), frames.len());
    for (i, (l, f)) in lines.iter().zip(frames).enumerate() {
        assert!(l.get("error").is_none(), "frame refused: {l}");
        assert_eq!(l["frame_id"], f.frame_id.as_str());
        assert_eq!(l["place_index"], i, "applied in upload order");
        assert_eq!(l["seq"], i + 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn eight_concurrent_streams_match_one_by_one() {
    let srv = TestServer::start(Options::tiny()).await;
    let inputs: Vec<Vec<Frame>> = (0..SESSIONS).map(session_frames).collect();

    let mut together = Vec::new();
    for _ in 0..SESSIONS {
        together.push(srv.create_session(json!({})).await);
    }
    let answers = join_all(together.iter().zip(&inputs).map(|(id, frames)| stream_all(&srv, id, frames))).await;
    for (lines, frames) in answers.iter().zip(&inputs) {
        check_order(lines, frames);
    }
    let stats = srv.state.service.engine().stats();
    let batches = stats.batches_total.load(Ordering::Relaxed);
    let frames_run = stats.frames_total.load(Ordering::Relaxed);
    assert!(frames_run >= u64::from(SESSIONS * FRAMES));
    assert!(
        batches < frames_run,
        "frames of different sessions shared batches ({batches} batches for {frames_run} frames)"
    );
    let max_batch_seen = answers.iter().flatten().map(|l| l["batch_frames"].as_u64().unwrap()).max().unwrap();
    assert!(max_batch_seen > 1 && max_batch_seen <= 8, "batch of {max_batch_seen} frames");

    // One by one: each session alone, one frame per request.
    let alone = srv.assert_same_as_one_by_one(&together, &inputs, "concurrent").await;
    for (s, alone) in alone.iter().enumerate() {
        let a: Value = srv.graph(alone, "node-link").await.json().await.unwrap();
        let b: Value = srv.graph(&together[s], "node-link").await.json().await.unwrap();
        assert_close(&a, &b, &format!("session {s} node-link"));
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_requests_to_one_session_apply_each_request_in_order() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let requests: Vec<Vec<Frame>> =
        (0..6).map(|r| (0..3).map(|i| synthetic_frame(&format!("r{r}-{i}"), r * 10 + i, 1)).collect()).collect();
    let replies = join_all(requests.iter().map(|frames| srv.post_frames_json(&id, frames))).await;
    let mut seen = Vec::new();
    for reply in replies {
        assert_eq!(reply.status(), 200);
        let body: Value = reply.json().await.unwrap();
        let idx: Vec<u64> =
            body["frames"].as_array().unwrap().iter().map(|d| d["place_index"].as_u64().unwrap()).collect();
        // A request's frames are applied together and in the order given.
        assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "{idx:?}");
        seen.extend(idx);
    }
    seen.sort_unstable();
    assert_eq!(seen, (0..18).collect::<Vec<u64>>());
    srv.stop().await;
}
