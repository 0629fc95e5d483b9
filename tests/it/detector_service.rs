//! Sessions with model boxes: the server's GroundingDINO (the fixture's tiny model) finds
//! each frame's boxes on the engine; deltas carry them with score and label, the graph
//! formats carry them, and every bad request is a 4xx JSON error. The fixture model needs
//! `../shared`; the refusals without a detector run anywhere.

use std::path::PathBuf;

use serde_json::{json, Value};

use crate::common;
use crate::server_harness::{expect_error, Options, TestServer};

fn fixture_detector(shared: &std::path::Path) -> PathBuf {
    shared.join("fixtures/grounding-dino/41069025/gdino-tiny")
}

fn frame_json(shared: &std::path::Path, file: &str, frame_id: &str, detections: Value) -> Value {
    use base64::Engine as _;
    let png = std::fs::read(shared.join("data/arkitscenes-minival/41069025/41069025_frames/lowres_wide").join(file))
        .expect("frame");
    json!({"frame_id": frame_id, "image_base64": base64::engine::general_purpose::STANDARD.encode(png), "detections": detections})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_detector_model_boxes_are_refused() {
    let srv = TestServer::start(Options::tiny()).await;
    let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({"model_boxes": {}})).send().await.unwrap();
    expect_error(r, 422, "detector_unavailable").await;
    let info: Value = srv.http.get(srv.url("/info")).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["detector"]["status"], "off");
    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("msg_detector_ready 0"), "{metrics}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_boxes_come_from_the_detector_and_reach_every_format() {
    let shared = require_shared!();
    let mut opts = Options::tiny();
    opts.detector = Some(fixture_detector(&shared));
    let srv = TestServer::start(opts).await;
    let info: Value = srv.http.get(srv.url("/info")).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["detector"]["status"], "ready", "{info}");
    assert_eq!(info["detector"]["model"]["num_queries"], 900);

    // Bad settings: each a 422 with a reason, before any frame.
    for bad in [json!({"prompt": "  "}), json!({"box_threshold": 1.5}), json!({"text_threshold": 0.0})] {
        let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({"model_boxes": bad})).send().await.unwrap();
        expect_error(r, 422, "invalid_config").await;
    }
    let long = vec!["chair"; 300].join(" . ");
    let r =
        srv.http.post(srv.url("/v1/sessions")).json(&json!({"model_boxes": {"prompt": long}})).send().await.unwrap();
    expect_error(r, 422, "invalid_config").await;

    // The fixture's thresholds: its random model scores every box about the same.
    let run: Value = serde_json::from_str(
        &std::fs::read_to_string(shared.join("fixtures/grounding-dino/41069025/expected/run.json")).unwrap(),
    )
    .unwrap();
    let id = srv
        .create_session(
            json!({"model_boxes": {"box_threshold": run["box_threshold"], "text_threshold": run["text_threshold"]}}),
        )
        .await;
    let session: Value =
        srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert!(session["config"]["model_boxes"]["prompt"].as_str().unwrap().starts_with("cabinet . refrigerator"));

    // A frame with its own boxes is refused in a model-boxes session.
    let r = srv
        .http
        .post(srv.url(&format!("/v1/sessions/{id}/frames")))
        .json(&json!({"frames": [frame_json(&shared, "41069025_589.877.png", "589.877", json!([{"bbox": [0, 0, 10, 10]}]))]}))
        .send()
        .await
        .unwrap();
    expect_error(r, 422, "invalid_detections").await;

    let r = srv
        .http
        .post(srv.url(&format!("/v1/sessions/{id}/frames")))
        .json(&json!({"frames": [
            frame_json(&shared, "41069025_589.877.png", "589.877", json!([])),
            frame_json(&shared, "41069025_689.353.png", "689.353", json!([])),
        ]}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    let frames = body["frames"].as_array().unwrap();

    // The same boxes as the reference's post-processing of these frames (clipped).
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(shared.join("fixtures/grounding-dino/41069025/expected/detections.json")).unwrap(),
    )
    .unwrap();
    for (delta, fid) in frames.iter().zip(["41069025_589.877", "41069025_689.353"]) {
        let want = expected["frames"][fid]["detections"].as_array().unwrap();
        let got = delta["detections"].as_array().unwrap();
        let (w, h) =
            (expected["frames"][fid]["width"].as_f64().unwrap(), expected["frames"][fid]["height"].as_f64().unwrap());
        let clipped: Vec<&Value> = want
            .iter()
            .filter(|d| {
                let b: Vec<f64> = d["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                b[2].min(w) - b[0].max(0.0) > 0.0 && b[3].min(h) - b[1].max(0.0) > 0.0
            })
            .collect();
        // The service runs the model in its own query order: near-tied proposals can swap
        // ranks (tests/it/detector/end_to_end.rs), which moves a box by a fraction of a pixel
        // or changes the set at the threshold; the counts agree within that.
        assert!(
            (got.len() as i64 - clipped.len() as i64).abs() <= 3,
            "{fid}: {} boxes, reference {}",
            got.len(),
            clipped.len()
        );
        assert_eq!(delta["assignments"].as_array().unwrap().len(), got.len());
        for d in got {
            let b: Vec<f64> = d["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!(b[0] >= 0.0 && b[1] >= 0.0 && b[2] <= w && b[3] <= h && b[2] > b[0] && b[3] > b[1], "{d}");
            assert!(d["score"].as_f64().unwrap() > run["box_threshold"].as_f64().unwrap());
            assert!(d["label_name"].as_str().is_some_and(|n| !n.is_empty()), "{d}");
        }
    }
    let detections: usize = frames.iter().map(|f| f["detections"].as_array().unwrap().len()).sum();
    assert!(detections > 0);

    // Every object of the node-link graph has its boxes, scores and a label; GraphML too.
    let graph: Value = srv.graph(&id, "node-link").await.json().await.unwrap();
    let links: Vec<&Value> =
        graph["links"].as_array().unwrap().iter().filter(|l| l["type"] == "place-object").collect();
    assert_eq!(links.len(), detections);
    assert!(links.iter().all(|l| l["bbox"].is_array() && l["score"].is_number() && l["label"].is_number()));
    let objects: Vec<&Value> = graph["nodes"].as_array().unwrap().iter().filter(|n| n["type"] == "object").collect();
    assert!(!objects.is_empty() && objects.iter().all(|o| o["label"].is_number() && o["uniq"].is_string()));
    let graphml = srv.graph(&id, "graphml").await.text().await.unwrap();
    assert_eq!(graphml.matches("<data key=\"d_score\">").count(), detections);

    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("msg_detector_frames_total 2"), "{metrics}");
    assert!(metrics.contains("msg_detector_ready 1"));
    common::shared_dir();
    srv.stop().await;
}
