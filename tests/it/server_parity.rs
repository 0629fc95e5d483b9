//! With the reference fixture weights, a session fed the frames of 41069025 and their
//! ground-truth boxes (half as multipart batches, half as an NDJSON stream) builds the
//! published graph (`expected/results.json`), as `msg-server infer` does.

use crate::common;
use crate::server_harness;

use msg_server::eval::dataset::GtVideo;
use msg_server::model::embedder::Mode;
use msg_server::service::Limits;
use serde_json::{json, Value};
use server_harness::{Frame, Options, TestServer};

const VIDEO: &str = "41069025";

fn frames_of(gt: &GtVideo) -> Vec<Frame> {
    gt.frames
        .iter()
        .map(|f| {
            let path = gt.frame_path(f);
            let png = std::fs::read(&path).expect("frame file");
            let size = image::image_dimensions(&path).expect("frame size");
            let detections = gt
                .gt_detections(f, size)
                .expect("gt boxes")
                .into_iter()
                // As `infer` submits ground truth: label, uniq, score 1.
                .map(|d| json!({"bbox": d.bbox, "label": d.label, "uniq": d.uniq, "score": 1.0}))
                .collect();
            Frame { frame_id: f.clone(), png, detections }
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn session_reproduces_the_published_graph() {
    let shared = require_shared!();
    let fx = shared.join("fixtures/reference").join(VIDEO);
    let gt = GtVideo::load(shared.join("data/arkitscenes-minival").join(VIDEO)).expect("dataset");
    let run: Value = serde_json::from_str(&std::fs::read_to_string(fx.join("expected/run.json")).unwrap()).unwrap();
    let reference: Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("expected/results.json")).unwrap()).unwrap();

    let opts = Options {
        mode: Mode::Aomsg,
        limits: Limits::for_mode(Mode::Aomsg),
        engine: msg_server::engine::EngineConfig::new(8, 256),
        dinov2_dir: fx.join("dinov2-tiny"),
        aomsg_file: fx.join("aomsg-tiny/aomsg-tiny.pth"),
        loader: None,
        server: Default::default(),
        detector: None,
    };
    let srv = TestServer::start(opts).await;
    let id = srv
        .create_session(json!({
            "box_source": "ground_truth",
            "pp_threshold": run["pp_threshold"],
            "object_threshold": run["object_threshold"],
        }))
        .await;
    let frames = frames_of(&gt);
    let half = frames.len() / 2;
    for chunk in frames[..half].chunks(10) {
        let r = srv.post_frames_multipart(&id, chunk).await;
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }
    let body: String = frames[half..].iter().map(|f| format!("{}\n", f.to_json())).collect();
    let r = srv.post_ndjson(&id, body).await;
    let lines = r.text().await.unwrap();
    for (line, f) in lines.lines().zip(&frames[half..]) {
        let v: Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["frame_id"], f.frame_id.as_str(), "{v}");
    }
    assert_eq!(lines.lines().count(), frames.len() - half);

    let ours = srv.results_json(&id).await;
    common::assert_published_graph(&ours, &reference, run["pp_threshold"].as_f64().unwrap());
    srv.stop().await;
}
