//! Replicas on one PostgreSQL database behind a real nginx (Debian packages, started here
//! on loopback and stopped at the end):
//! - a session streamed through nginx to two replicas; the replica that owns it is
//!   SIGKILLed mid-stream (a frame in flight); the stream goes on through nginx on the
//!   other, which takes the session over once the lease expires. The final graph equals a
//!   single-process `msg-server infer` of the same frames and every acknowledged frame is in
//!   it;
//! - frames posted alternately straight to each replica give that same graph.
//!
//! The client keeps the README's retry rule: a frame is acknowledged by a 200; a lost
//! answer, a 502 (the replica died under nginx) or a 503 (Retry-After: the session is
//! between owners) is re-sent; 409 `duplicate_frame` means it had been stored.
//!
//! Needs ../shared (fixture weights and frames), PostgreSQL and nginx.
//! `cargo test --test it -- --ignored --nocapture replica_figures` prints the
//! figures of the README (throughput and p99 with one and two replicas, takeover time).

use std::path::Path;
use std::time::{Duration, Instant};

use msg_server::eval::dataset::GtVideo;
use serde_json::{json, Value};

use crate::common;
use crate::common::pg::{Nginx, Postgres};
use crate::common::tiny_weights::TinyWeights;
use crate::server_harness::process::{binary, ServerProcess};
use crate::server_harness::{synthetic_frame, tiny_weights, Frame};

const VIDEO: &str = "41069025";
/// Frames of the video streamed (the first ones, in order).
const FRAMES: usize = 36;

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// A dataset holding the first `n` frames of `VIDEO` only: its ground truth cut to them,
/// the frame images linked.
fn cut_dataset(shared: &Path, n: usize) -> tempfile::TempDir {
    let src = shared.join("data/arkitscenes-minival").join(VIDEO);
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join(VIDEO);
    std::fs::create_dir(&dir).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        if entry.file_name() != "refine_topo_gt.json" {
            std::os::unix::fs::symlink(entry.path(), dir.join(entry.file_name())).unwrap();
        }
    }
    let mut gt = read_json(&src.join("refine_topo_gt.json"));
    let mut sampled: Vec<String> =
        gt["sampled_frames"].as_array().unwrap().iter().map(|f| f.as_str().unwrap().to_string()).collect();
    // Matrix rows follow the sorted frame order (eval::dataset).
    sampled.sort();
    sampled.truncate(n);
    gt["sampled_frames"] = json!(sampled);
    let cut = |m: &Value, cols: Option<usize>| -> Value {
        Value::Array(
            m.as_array().unwrap()[..n]
                .iter()
                .map(|row| match cols {
                    Some(c) => Value::Array(row.as_array().unwrap()[..c].to_vec()),
                    None => row.clone(),
                })
                .collect(),
        )
    };
    gt["p-p"] = cut(&gt["p-p"], Some(n));
    if gt.get("p-o").is_some_and(|v| !v.is_null()) {
        gt["p-o"] = cut(&gt["p-o"], None);
    }
    // Every per-frame field keeps the kept frames only.
    if let Some(annotations) = gt["annotations"].as_object_mut() {
        annotations.retain(|f, _| sampled.contains(f));
    }
    for list in ["noobj_frames", "allsmall_frames"] {
        if let Some(frames) = gt[list].as_array_mut() {
            frames.retain(|f| f.as_str().is_some_and(|f| sampled.iter().any(|s| s == f)));
        }
    }
    std::fs::write(dir.join("refine_topo_gt.json"), serde_json::to_vec(&gt).unwrap()).unwrap();
    out
}

struct Fixture {
    weights: TinyWeights,
    pp: String,
    obj: String,
    frames: Vec<Frame>,
    /// `results.json` of a single-process `msg-server infer` of `frames`.
    expected: Value,
}

fn fixture(shared: &Path) -> Fixture {
    let fx = shared.join("fixtures/reference").join(VIDEO);
    let run = read_json(&fx.join("expected/run.json"));
    let weights = TinyWeights { dinov2_dir: fx.join("dinov2-tiny"), aomsg_file: fx.join("aomsg-tiny/aomsg-tiny.pth") };
    let (pp, obj) = (run["pp_threshold"].to_string(), run["object_threshold"].to_string());
    let dataset = cut_dataset(shared, FRAMES);
    let out = tempfile::tempdir().unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .args(["infer", "--mode", "aomsg", "--batch", "1", "--dataset"])
        .arg(dataset.path())
        .arg("--dinov2")
        .arg(&weights.dinov2_dir)
        .arg("--aomsg")
        .arg(&weights.aomsg_file)
        .args(["--pp-threshold", &pp, "--object-threshold", &obj, "--out"])
        .arg(out.path())
        .env("HF_HUB_OFFLINE", "1")
        .status()
        .unwrap();
    assert!(status.success(), "infer failed");
    let expected = read_json(&out.path().join(VIDEO).join("results.json"));
    let gt = GtVideo::load(dataset.path().join(VIDEO)).unwrap();
    let frames = gt
        .frames
        .iter()
        .map(|f| {
            let path = gt.frame_path(f);
            let size = image::image_dimensions(&path).unwrap();
            let detections = gt
                .gt_detections(f, size)
                .unwrap()
                .into_iter()
                // As `infer` submits ground truth: label, uniq, score 1.
                .map(|d| json!({"bbox": d.bbox, "label": d.label, "uniq": d.uniq, "score": 1.0}))
                .collect();
            Frame { frame_id: f.clone(), png: std::fs::read(&path).unwrap(), detections }
        })
        .collect();
    Fixture { weights, pp, obj, frames, expected }
}

fn replica(w: &TinyWeights, store: &str, extra: &[&str]) -> ServerProcess {
    let mut flags = vec!["--store", store, "--lease-ttl", "2s", "--snapshot-every", "8"];
    flags.extend_from_slice(extra);
    ServerProcess::start_with(binary(), w, &flags)
}

fn addr(p: &ServerProcess) -> String {
    p.base.trim_start_matches("http://").to_string()
}

/// What one upload came to.
#[derive(Debug, PartialEq)]
enum Outcome {
    /// 200: stored and applied.
    Acked,
    /// 409 duplicate_frame: it had been stored before (its answer was lost).
    AlreadyStored,
}

/// Posts one frame, following the retry rule until it is acknowledged; returns how it
/// ended and how many tries it took.
async fn post_until_stored(http: &reqwest::Client, base: &str, sid: &str, frame: &Frame) -> (Outcome, u32) {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut tries = 0;
    loop {
        tries += 1;
        let sent = http
            .post(format!("{base}/v1/sessions/{sid}/frames"))
            .json(&json!({"frames": [frame.to_json()]}))
            .timeout(Duration::from_secs(30))
            .send()
            .await;
        let wait = match sent {
            Ok(r) if r.status() == 200 => return (Outcome::Acked, tries),
            Ok(r) if r.status() == 409 => {
                let body: Value = r.json().await.unwrap();
                assert_eq!(body["error_type"], "duplicate_frame", "{body}");
                return (Outcome::AlreadyStored, tries);
            }
            Ok(r) if [502, 503, 504].contains(&r.status().as_u16()) => {
                let after = r.headers().get("retry-after").and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
                let body = r.text().await.unwrap_or_default();
                assert!(Instant::now() < deadline, "frame {} not stored within 60 s: {body}", frame.frame_id);
                // Retry-After is in whole seconds; poll a little faster to measure takeover.
                Duration::from_millis(after.map_or(100, |s| (s * 1000).min(250)))
            }
            Ok(r) => {
                panic!("frame {}: unexpected {} {}", frame.frame_id, r.status(), r.text().await.unwrap_or_default())
            }
            Err(e) => {
                assert!(Instant::now() < deadline, "frame {} not stored within 60 s: {e}", frame.frame_id);
                Duration::from_millis(100)
            }
        };
        tokio::time::sleep(wait).await;
    }
}

async fn create_session(http: &reqwest::Client, base: &str) -> String {
    let r = http.post(format!("{base}/v1/sessions")).json(&json!({"box_source": "ground_truth"})).send().await.unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap_or_default());
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

/// The session's graph in `results` form, and its places in order.
async fn graph(http: &reqwest::Client, base: &str, sid: &str) -> (Value, Vec<String>) {
    let get = |q: &str| {
        let url = format!("{base}/v1/sessions/{sid}/graph?{q}");
        async move {
            // Between owners (the last one died, its lease still runs) reads get 502/503 too.
            let deadline = Instant::now() + Duration::from_secs(60);
            loop {
                let r = http.get(&url).send().await.unwrap();
                match r.status().as_u16() {
                    200 => return r.json::<Value>().await.unwrap(),
                    502 | 503 if Instant::now() < deadline => tokio::time::sleep(Duration::from_millis(100)).await,
                    other => panic!("GET {url}: {other} {}", r.text().await.unwrap_or_default()),
                }
            }
        }
    };
    let results = get(&format!("format=results&video_id={VIDEO}")).await;
    let nodes = get("format=node-link").await;
    let places = nodes["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|n| n["type"] == "place")
        .map(|n| n["frame_id"].as_str().unwrap().to_string())
        .collect();
    (results, places)
}

/// Whether `replica` serves the session itself (it holds the lease): asked as a forwarded
/// request, which a replica never passes on.
async fn owns(http: &reqwest::Client, replica: &ServerProcess, sid: &str) -> bool {
    let r = http.get(replica.url(&format!("/v1/sessions/{sid}"))).header("x-msg-forwarded", "1").send().await.unwrap();
    if r.status() == 200 {
        return true;
    }
    // Elsewhere: a retryable answer naming the owner, never a 404.
    assert_eq!(r.status(), 503);
    let retry_after: u64 = r.headers()["retry-after"].to_str().unwrap().parse().unwrap();
    assert!((1..=2).contains(&retry_after), "Retry-After {retry_after} s with a 2 s lease");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error_type"], "session_owned_elsewhere", "{body}");
    false
}

fn same_graph(got: &Value, expected: &Value, what: &str) {
    for key in ["detections", "p-p", "p-o"] {
        assert_eq!(got.get(key), expected.get(key), "{what}: {key} differs from `infer`");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_owner_hands_its_session_over_through_nginx() {
    let (pg_bin, nginx_bin) = require_postgres!();
    let shared = require_shared!();
    let fx = fixture(&shared);
    let pg = Postgres::start(&pg_bin);
    let store = pg.database("replicas");
    let thresholds = ["--pp-threshold", fx.pp.as_str(), "--object-threshold", fx.obj.as_str()];
    let mut replicas = vec![replica(&fx.weights, &store, &thresholds), replica(&fx.weights, &store, &thresholds)];
    let nginx = Nginx::start(&nginx_bin, &replicas.iter().map(addr).collect::<Vec<_>>());
    let http = reqwest::Client::new();

    // 1. Through nginx; the owner is killed with a frame in flight at about a third.
    let sid = create_session(&http, &nginx.base()).await;
    let kill_at = FRAMES / 3;
    let mut acked = Vec::new();
    let mut takeover = None;
    for (i, frame) in fx.frames.iter().enumerate() {
        if i == kill_at {
            let owner = if owns(&http, &replicas[0], &sid).await { 0 } else { 1 };
            assert!(owns(&http, &replicas[owner], &sid).await, "one replica holds the session");
            let (http2, base, sid2, f) = (http.clone(), nginx.base(), sid.clone(), frame.clone());
            let in_flight = tokio::spawn(async move {
                http2
                    .post(format!("{base}/v1/sessions/{sid2}/frames"))
                    .json(&json!({"frames": [f.to_json()]}))
                    .send()
                    .await
                    .map(|r| r.status().as_u16())
            });
            tokio::time::sleep(Duration::from_millis(5)).await;
            replicas[owner].child.kill().unwrap();
            replicas[owner].child.wait().unwrap();
            let killed = Instant::now();
            let first = in_flight.await.unwrap();
            eprintln!("replica {owner} killed; the frame in flight got {first:?}");
            let (outcome, tries) = if matches!(first, Ok(200)) {
                (Outcome::Acked, 1)
            } else {
                post_until_stored(&http, &nginx.base(), &sid, frame).await
            };
            acked.push(frame.frame_id.clone());
            // The survivor now owns the session and has every acknowledged frame.
            let (_, places) = graph(&http, &nginx.base(), &sid).await;
            takeover = Some((killed.elapsed(), tries, outcome));
            assert_eq!(places, acked, "acknowledged frames after the takeover");
            assert!(owns(&http, &replicas[1 - owner], &sid).await);
            continue;
        }
        let (outcome, _) = post_until_stored(&http, &nginx.base(), &sid, frame).await;
        assert_eq!(outcome, Outcome::Acked, "frame {i}: nothing was in flight");
        acked.push(frame.frame_id.clone());
    }
    let (took, tries, outcome) = takeover.expect("the kill happened");
    eprintln!(
        "takeover: the session was served by the survivor {took:?} after the kill (frame in flight: {tries} tries, {outcome:?})"
    );
    let (got, places) = graph(&http, &nginx.base(), &sid).await;
    assert_eq!(places, acked, "every acknowledged frame, in order");
    same_graph(&got, &fx.expected, "after the kill");

    // 2. Frames posted alternately straight to each replica (the killed one restarted).
    let dead = replicas.iter_mut().position(|r| r.child.try_wait().ok().flatten().is_some()).expect("one was killed");
    replicas[dead] = replica(&fx.weights, &store, &thresholds);
    let sid = create_session(&http, &replicas[0].base).await;
    let mut retried = 0;
    for (i, frame) in fx.frames.iter().enumerate() {
        let (outcome, tries) = post_until_stored(&http, &replicas[i % 2].base, &sid, frame).await;
        assert_eq!(outcome, Outcome::Acked, "frame {i}: nothing was lost, so nothing is a duplicate");
        retried += tries - 1;
    }
    // Each frame reaches the owner at the first try (passed on by the other replica); a
    // renewal delayed past the 2 s lease on a loaded machine may move the session once.
    assert!(retried <= 2, "{retried} retries while both replicas were up");
    for r in &replicas {
        let (got, places) = graph(&http, &r.base, &sid).await;
        assert_eq!(places.len(), FRAMES);
        same_graph(&got, &fx.expected, "alternating replicas");
    }
    drop(nginx);
    drop(replicas);
    drop(pg);
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() as f64 * p).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Frames/s and p99 latency through nginx with `n` replicas: `clients` sessions at once,
/// `frames` frames each (tiny weights, 64x48 synthetic frames).
async fn load(nginx_bin: &Path, store: &str, n: usize, clients: usize, frames: u32) -> (f64, f64, f64) {
    let replicas: Vec<ServerProcess> = (0..n).map(|_| replica(tiny_weights(), store, &[])).collect();
    let nginx = Nginx::start(nginx_bin, &replicas.iter().map(addr).collect::<Vec<_>>());
    let http = reqwest::Client::new();
    let mut sids = Vec::new();
    for _ in 0..clients {
        sids.push(create_session(&http, &nginx.base()).await);
    }
    let started = Instant::now();
    let tasks: Vec<_> = sids
        .into_iter()
        .enumerate()
        .map(|(c, sid)| {
            let (http, base) = (http.clone(), nginx.base());
            tokio::spawn(async move {
                let mut latencies = Vec::new();
                for k in 0..frames {
                    let f = synthetic_frame(&format!("f{k}"), c as u32 * 1000 + k, 2);
                    let t = Instant::now();
                    let (outcome, _) = post_until_stored(&http, &base, &sid, &f).await;
                    assert_eq!(outcome, Outcome::Acked);
                    latencies.push(t.elapsed().as_secs_f64() * 1e3);
                }
                latencies
            })
        })
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let wall = started.elapsed().as_secs_f64();
    all.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (all.len() as f64 / wall, percentile(&all, 0.5), percentile(&all, 0.99))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "figures: cargo test --test it -- --ignored --nocapture replica_figures"]
async fn replica_figures() {
    let (pg_bin, nginx_bin) = require_postgres!();
    let pg = Postgres::start(&pg_bin);
    let (clients, frames) = (8, 40);
    for n in [1, 2] {
        let store = pg.database(&format!("load{n}"));
        let (fps, p50, p99) = load(&nginx_bin, &store, n, clients, frames).await;
        println!("{n} replica(s): {fps:.0} frames/s, p50 {p50:.1} ms, p99 {p99:.1} ms ({clients} sessions x {frames} frames through nginx)");
    }
    // Takeover: kill the owner of an idle session; time until a frame is stored again.
    let store = pg.database("takeover");
    let mut replicas = [replica(tiny_weights(), &store, &[]), replica(tiny_weights(), &store, &[])];
    let nginx = Nginx::start(&nginx_bin, &replicas.iter().map(addr).collect::<Vec<_>>());
    let http = reqwest::Client::new();
    let sid = create_session(&http, &nginx.base()).await;
    post_until_stored(&http, &nginx.base(), &sid, &synthetic_frame("a", 1, 2)).await;
    let owner = if owns(&http, &replicas[0], &sid).await { 0 } else { 1 };
    replicas[owner].child.kill().unwrap();
    replicas[owner].child.wait().unwrap();
    let t = Instant::now();
    let (_, tries) = post_until_stored(&http, &nginx.base(), &sid, &synthetic_frame("b", 2, 2)).await;
    println!(
        "takeover after SIGKILL of the owner (lease 2 s): next frame stored after {:.2} s ({tries} tries)",
        t.elapsed().as_secs_f64()
    );
}

/// SIGTERM releases the leases: the other replica takes the session over at the next
/// request, long before the lease would expire. With the database gone, a frame is 503
/// `store_unavailable` and not acknowledged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_replica_hands_over_at_once_and_a_lost_database_is_503() {
    let (pg_bin, _) = require_postgres!();
    let pg = Postgres::start(&pg_bin);
    let store = pg.database("handover");
    let long = ["--lease-ttl", "60s"];
    let mut a =
        ServerProcess::start_with(binary(), tiny_weights(), &[&["--store", store.as_str()][..], &long].concat());
    let b = ServerProcess::start_with(binary(), tiny_weights(), &[&["--store", store.as_str()][..], &long].concat());
    let http = reqwest::Client::new();
    let sid = create_session(&http, &a.base).await;
    assert_eq!(post_until_stored(&http, &a.base, &sid, &synthetic_frame("f0", 1, 2)).await, (Outcome::Acked, 1));
    // SAFETY: signalling our own child by its pid.
    unsafe { libc::kill(a.child.id() as i32, libc::SIGTERM) };
    assert!(a.child.wait().unwrap().success(), "graceful stop:\n{}", a.log());
    let t = Instant::now();
    assert_eq!(post_until_stored(&http, &b.base, &sid, &synthetic_frame("f1", 2, 2)).await, (Outcome::Acked, 1));
    assert!(t.elapsed() < Duration::from_secs(10), "taken over at once, not after the 60 s lease");
    let (_, places) = graph(&http, &b.base, &sid).await;
    assert_eq!(places, ["f0", "f1"]);

    drop(pg);
    let r = http
        .post(b.url(&format!("/v1/sessions/{sid}/frames")))
        .json(&json!({"frames": [synthetic_frame("f2", 3, 2).to_json()]}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.json::<Value>().await.unwrap()["error_type"], "store_unavailable");
}
