//! Each error the service can answer: status and the `error_type` of its JSON body, and
//! that a refused request leaves the session unchanged.

use crate::server_harness;

use std::sync::mpsc;
use std::time::Duration;

use msg_server::model::embedder::PreparedFrame;
use msg_server::model::preprocess::MODEL_SIZE;
use serde_json::{json, Value};
use server_harness::{expect_error, png, synthetic_frame, Frame, Options, TestServer};

async fn places(srv: &TestServer, id: &str) -> u64 {
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["pending_frames"], 0);
    info["counts"]["places"].as_u64().unwrap()
}

fn frame_with_boxes(id: &str, boxes: Value) -> Frame {
    Frame { frame_id: id.into(), png: png(64, 48, 1), detections: boxes.as_array().unwrap().clone() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unknown_sessions_and_routes_are_404() {
    let srv = TestServer::start(Options::tiny()).await;
    let base = "/v1/sessions/nope";
    for (method, path) in [
        ("GET", base.to_string()),
        ("DELETE", base.into()),
        ("GET", format!("{base}/graph")),
        ("GET", format!("{base}/events")),
    ] {
        let r = srv.http.request(method.parse().unwrap(), srv.url(&path)).send().await.unwrap();
        expect_error(r, 404, "session_not_found").await;
    }
    expect_error(srv.post_frames_json("nope", &[synthetic_frame("a", 1, 1)]).await, 404, "session_not_found").await;
    let r = srv.http.post(srv.url(&format!("{base}/stream"))).body("").send().await.unwrap();
    expect_error(r, 404, "session_not_found").await;
    expect_error(srv.http.get(srv.url("/v2/whatever")).send().await.unwrap(), 404, "not_found").await;
    expect_error(srv.http.put(srv.url("/v1/sessions")).send().await.unwrap(), 405, "method_not_allowed").await;
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_bodies_images_and_boxes_are_refused_and_change_nothing() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let frames_url = srv.url(&format!("/v1/sessions/{id}/frames"));

    let r = srv
        .http
        .post(&frames_url)
        .header("content-type", "application/json")
        .body("{\"frames\": [")
        .send()
        .await
        .unwrap();
    expect_error(r, 400, "malformed_json").await;
    let r = srv.http.post(&frames_url).json(&json!({"pictures": []})).send().await.unwrap();
    expect_error(r, 400, "invalid_request").await;
    let r = srv.http.post(&frames_url).json(&json!({"frames": []})).send().await.unwrap();
    expect_error(r, 400, "invalid_request").await;
    let r = srv.http.post(&frames_url).header("content-type", "text/csv").body("a,b").send().await.unwrap();
    expect_error(r, 415, "unsupported_media_type").await;
    let r = srv
        .http
        .post(&frames_url)
        .header("content-type", "multipart/form-data; boundary=XYZ")
        .body("--XYZ\r\nbroken")
        .send()
        .await
        .unwrap();
    expect_error(r, 400, "malformed_multipart").await;

    let not_png = Frame { frame_id: "x".into(), png: b"definitely not an image".to_vec(), detections: vec![] };
    expect_error(srv.post_frames_json(&id, std::slice::from_ref(&not_png)).await, 400, "invalid_image").await;
    expect_error(srv.post_frames_multipart(&id, &[not_png]).await, 400, "invalid_image").await;

    // JSON has no NaN; 1e300 overflows f32 to infinity, the non-finite case.
    let non_finite = frame_with_boxes("x", json!([{"bbox": [0.0, 0.0, 1e300, 10.0]}]));
    expect_error(srv.post_frames_json(&id, &[non_finite]).await, 422, "invalid_detections").await;
    let inverted = frame_with_boxes("x", json!([{"bbox": [30.0, 0.0, 10.0, 10.0]}]));
    expect_error(srv.post_frames_json(&id, &[inverted]).await, 422, "invalid_detections").await;
    let outside = frame_with_boxes("x", json!([{"bbox": [0.0, 0.0, 65.0, 10.0]}]));
    expect_error(srv.post_frames_multipart(&id, &[outside]).await, 422, "invalid_detections").await;

    // One bad frame among good ones: nothing of the request is applied.
    let batch = vec![
        synthetic_frame("g1", 1, 1),
        frame_with_boxes("g2", json!([{"bbox": [0.0, 0.0, 10.0, 99.0]}])),
        synthetic_frame("g3", 3, 1),
    ];
    expect_error(srv.post_frames_json(&id, &batch).await, 422, "invalid_detections").await;
    assert_eq!(places(&srv, &id).await, 0);
    // ...and its good frame ids stay free.
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("g1", 1, 1)]).await.status(), 200);

    // Duplicates: against the session, and within one request.
    expect_error(srv.post_frames_json(&id, &[synthetic_frame("g1", 1, 1)]).await, 409, "duplicate_frame").await;
    expect_error(
        srv.post_frames_multipart(&id, &[synthetic_frame("n1", 1, 1), synthetic_frame("g1", 1, 1)]).await,
        409,
        "duplicate_frame",
    )
    .await;
    expect_error(
        srv.post_frames_json(&id, &[synthetic_frame("n2", 1, 1), synthetic_frame("n2", 2, 1)]).await,
        409,
        "duplicate_frame",
    )
    .await;
    assert_eq!(places(&srv, &id).await, 1);

    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}/graph?format=svg"))).send().await.unwrap();
    expect_error(r, 400, "invalid_request").await;
    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}/ws"))).send().await.unwrap();
    expect_error(r, 400, "invalid_request").await;
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn session_settings_are_checked() {
    let mut opts = Options::tiny();
    opts.limits.max_sessions = 2;
    let srv = TestServer::start(opts).await;
    let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({"mode": "direct"})).send().await.unwrap();
    let body = expect_error(r, 422, "mode_mismatch").await;
    assert!(body["error"].as_str().unwrap().contains("--mode direct"));
    let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({"pp_threshold": 7.0})).send().await.unwrap();
    expect_error(r, 422, "invalid_config").await;
    let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({"box_source": "oracle"})).send().await.unwrap();
    expect_error(r, 400, "invalid_request").await;
    let r = srv
        .http
        .post(srv.url("/v1/sessions"))
        .header("content-type", "application/json")
        .body("{")
        .send()
        .await
        .unwrap();
    expect_error(r, 400, "malformed_json").await;
    srv.create_session(json!({})).await;
    srv.create_session(json!({})).await;
    let r = srv.http.post(srv.url("/v1/sessions")).send().await.unwrap();
    expect_error(r, 429, "session_limit").await;
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn size_limits_answer_413_with_json() {
    let mut opts = Options::tiny();
    opts.server.http.max_body_bytes = 16 * 1024;
    opts.limits.max_pixels = 64 * 48;
    opts.limits.max_boxes = 3;
    opts.engine.queue_capacity = 4;
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;

    // Noise does not compress: well over the body limit.
    let mut noise = server_harness::png(60, 45, 9);
    noise.resize(40 * 1024, 7);
    let big = Frame { frame_id: "big".into(), png: noise, detections: vec![] };
    expect_error(srv.post_frames_json(&id, std::slice::from_ref(&big)).await, 413, "payload_too_large").await;
    expect_error(srv.post_frames_multipart(&id, &[big]).await, 413, "payload_too_large").await;

    let wide = Frame { frame_id: "wide".into(), png: png(65, 48, 2), detections: vec![] };
    expect_error(srv.post_frames_json(&id, &[wide]).await, 413, "image_too_large").await;
    let crowded = synthetic_frame("crowded", 1, 4);
    expect_error(srv.post_frames_json(&id, &[crowded]).await, 422, "too_many_boxes").await;
    let five: Vec<Frame> =
        (0..5).map(|i| Frame { frame_id: format!("t{i}"), png: png(16, 12, i), detections: vec![] }).collect();
    expect_error(srv.post_frames_json(&id, &five).await, 413, "too_many_frames").await;
    assert_eq!(places(&srv, &id).await, 0);
    srv.stop().await;
}

/// Occupies the engine: a job whose completion blocks the model thread until released,
/// holding `frames` queue slots meanwhile.
fn block_engine(srv: &TestServer, frames: usize) -> mpsc::Sender<()> {
    let (release, wait) = mpsc::channel::<()>();
    let dummy = PreparedFrame { pixels: vec![0.0; 3 * MODEL_SIZE * MODEL_SIZE], boxes_224: vec![] };
    let rx = srv
        .state
        .service
        .engine()
        .submit(vec![dummy; frames], None, move |_| {
            let _ = wait.recv_timeout(Duration::from_secs(30));
        })
        .expect("blocking job queued");
    // Keep the receiver alive so the job is not skipped as abandoned.
    std::mem::forget(rx);
    release
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn full_queue_answers_429_at_once() {
    let mut opts = Options::tiny();
    opts.engine.queue_capacity = 2;
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    let release = block_engine(&srv, 2);
    let started = std::time::Instant::now();
    expect_error(srv.post_frames_json(&id, &[synthetic_frame("a", 1, 1)]).await, 429, "overloaded").await;
    assert!(started.elapsed() < Duration::from_secs(5), "429 must not wait for the queue");
    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("msg_queue_depth 2"), "{metrics}");
    release.send(()).unwrap();
    // Once the blocker is done the same frame goes through.
    let mut ok = false;
    for _ in 0..100 {
        let r = srv.post_frames_json(&id, &[synthetic_frame("a", 1, 1)]).await;
        if r.status() == 200 {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(ok, "frame accepted once the queue drains");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_client_that_leaves_leaves_no_work_behind() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let release = block_engine(&srv, 1);
    let impatient = reqwest::Client::builder().timeout(Duration::from_millis(300)).build().unwrap();
    let body = json!({"frames": [synthetic_frame("gone", 1, 2).to_json()]});
    let r = impatient.post(srv.url(&format!("/v1/sessions/{id}/frames"))).json(&body).send().await;
    assert!(r.is_err(), "the client gave up");
    // Let the server notice the closed connection before the engine gets to the job.
    tokio::time::sleep(Duration::from_millis(300)).await;
    release.send(()).unwrap();
    let stats = srv.state.service.engine().stats();
    for _ in 0..200 {
        if stats.jobs_skipped_total.load(std::sync::atomic::Ordering::Relaxed) > 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(stats.jobs_skipped_total.load(std::sync::atomic::Ordering::Relaxed), 1, "the abandoned job was skipped");
    assert_eq!(places(&srv, &id).await, 0);
    // The frame id was released with the job.
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("gone", 1, 2)]).await.status(), 200);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn not_ready_until_weights_load_and_warm_up() {
    let (go, wait) = mpsc::channel::<()>();
    let mut opts = Options::tiny();
    let load = msg_server::server::model_loader(opts.model()).expect("loader");
    opts.loader = Some(Box::new(move || {
        wait.recv_timeout(Duration::from_secs(30))?;
        load()
    }));
    let srv = TestServer::start(opts).await;
    assert_eq!(srv.http.get(srv.url("/health")).send().await.unwrap().status(), 200);
    let r = srv.http.get(srv.url("/ready")).send().await.unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "loading");
    let info: Value = srv.http.get(srv.url("/info")).send().await.unwrap().json().await.unwrap();
    assert!(info["model"].is_null());
    let id = srv.create_session(json!({})).await;
    expect_error(srv.post_frames_json(&id, &[synthetic_frame("a", 1, 1)]).await, 503, "not_ready").await;
    let r = srv.http.post(srv.url(&format!("/v1/sessions/{id}/stream"))).body("").send().await.unwrap();
    expect_error(r, 503, "not_ready").await;
    go.send(()).unwrap();
    srv.state.service.engine().wait_ready().await.expect("loads");
    assert_eq!(srv.http.get(srv.url("/ready")).send().await.unwrap().status(), 200);
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("a", 1, 1)]).await.status(), 200);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn failed_weights_keep_the_server_unready_with_the_reason() {
    let mut opts = Options::tiny();
    opts.aomsg_file = std::env::temp_dir().join("msg-server-test-missing-checkpoint.pth");
    opts.loader = Some(msg_server::server::model_loader(opts.model()).expect("loader"));
    let srv = TestServer::start(opts).await;
    assert!(srv.state.service.engine().wait_ready().await.is_err());
    let r = srv.http.get(srv.url("/ready")).send().await.unwrap();
    assert_eq!(r.status(), 503);
    let body: Value = r.json().await.unwrap();
    assert!(body["status"].as_str().unwrap().contains("msg-server-test-missing-checkpoint.pth"), "{body}");
    srv.stop().await;
}

/// Waits until the engine's queue holds `depth` frames.
async fn queue_reaches(srv: &TestServer, depth: usize) {
    for _ in 0..500 {
        if srv.state.service.engine().queue_depth() >= depth {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the queue never held {depth} frames");
}

/// A client times out while its frame is queued and re-sends it. The first copy is then
/// abandoned (nobody waits for it); the re-sent copy is not answered 409 (which the retry
/// rule reads as "stored") but waits for the first copy's outcome and is applied in its place.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_resent_frame_whose_first_copy_is_abandoned_is_applied_not_409() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let release = block_engine(&srv, 1);
    let impatient = reqwest::Client::builder().timeout(Duration::from_millis(300)).build().unwrap();
    let body = json!({"frames": [synthetic_frame("x", 1, 2).to_json()]});
    let r = impatient.post(srv.url(&format!("/v1/sessions/{id}/frames"))).json(&body).send().await;
    assert!(r.is_err(), "the client gave up");
    let again = {
        let (http, url) = (srv.http.clone(), srv.url(&format!("/v1/sessions/{id}/frames")));
        tokio::spawn(async move { http.post(url).json(&body).send().await.unwrap() })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!again.is_finished(), "the re-sent copy waits for the queued one, it is not refused");
    release.send(()).unwrap();
    let r = again.await.unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    assert_eq!(places(&srv, &id).await, 1);
    srv.stop().await;
}

/// The same, with the first copy's client still waiting: it is applied, and the re-sent copy
/// then answers 409 `duplicate_frame` (only once the frame really is stored).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_resent_frame_whose_first_copy_is_applied_is_409_after_it() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let release = block_engine(&srv, 1);
    let url = srv.url(&format!("/v1/sessions/{id}/frames"));
    let body = json!({"frames": [synthetic_frame("y", 1, 2).to_json()]});
    let send = |http: reqwest::Client, url: String, body: Value| {
        tokio::spawn(async move { http.post(url).json(&body).send().await.unwrap() })
    };
    let first = send(srv.http.clone(), url.clone(), body.clone());
    queue_reaches(&srv, 2).await;
    let second = send(srv.http.clone(), url, body);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!second.is_finished(), "no 409 while the first copy is only queued");
    release.send(()).unwrap();
    assert_eq!(first.await.unwrap().status(), 200);
    expect_error(second.await.unwrap(), 409, "duplicate_frame").await;
    assert_eq!(places(&srv, &id).await, 1);
    srv.stop().await;
}

/// A stream meeting a full queue waits for room instead of refusing the message (a refused
/// message, re-sent, would land after the ones that followed it): every line is applied, in
/// the order sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stream_waits_out_a_full_queue_and_keeps_its_order() {
    let mut opts = Options::tiny();
    opts.engine.queue_capacity = 2;
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    let release = block_engine(&srv, 2);
    let ids = ["s0", "s1", "s2", "s3"];
    let body: String =
        ids.iter().enumerate().map(|(i, f)| format!("{}\n", synthetic_frame(f, i as u32 + 1, 1).to_json())).collect();
    let stream = {
        let (http, url) = (srv.http.clone(), srv.url(&format!("/v1/sessions/{id}/stream")));
        tokio::spawn(async move {
            let r = http.post(url).header("content-type", "application/x-ndjson").body(body).send().await.unwrap();
            assert_eq!(r.status(), 200);
            r.text().await.unwrap()
        })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    // A single request is still refused at once meanwhile.
    expect_error(srv.post_frames_json(&id, &[synthetic_frame("other", 9, 1)]).await, 429, "overloaded").await;
    release.send(()).unwrap();
    let lines: Vec<Value> = stream.await.unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let answered: Vec<&str> = lines.iter().map(|l| l["frame_id"].as_str().unwrap()).collect();
    assert_eq!(answered, ids, "{lines:?}");
    assert!(lines.iter().all(|l| l.get("error_type").is_none()), "{lines:?}");
    let places_of: Vec<u64> = lines.iter().map(|l| l["place_index"].as_u64().unwrap()).collect();
    assert_eq!(places_of, [0, 1, 2, 3], "graph order is the order sent");
    srv.stop().await;
}
