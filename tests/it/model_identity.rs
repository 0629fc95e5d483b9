//! Issue 12 item 5: a session records the model it was made with (weights digest, mode,
//! vector size); after a restart with other weights or another mode its new frames get
//! 409 `model_mismatch` before any model work, its graph stays readable and the log says
//! so. Two models' vectors never meet in one session.

use std::sync::mpsc;
use std::time::Duration;

use serde_json::{json, Value};

use crate::common::tiny_weights::write_tiny_weights;
use crate::server_harness::process::ServerProcess;
use crate::server_harness::{expect_error, synthetic_frame, tiny_weights, Frame, Options, TestServer};

async fn post_frames(http: &reqwest::Client, base: &str, session: &str, frames: &[Frame]) -> reqwest::Response {
    let body = json!({ "frames": frames.iter().map(Frame::to_json).collect::<Vec<_>>() });
    http.post(format!("{base}/v1/sessions/{session}/frames")).json(&body).send().await.unwrap()
}

async fn get_json(http: &reqwest::Client, url: String) -> Value {
    let r = http.get(url).send().await.unwrap();
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn other_weights_or_mode_after_a_restart_refuse_frames_and_keep_the_graph() {
    let data = tempfile::tempdir().unwrap();
    let data_dir = data.path().to_str().unwrap();
    let http = reqwest::Client::new();

    // Made with the test binary's tiny weights.
    let first = ServerProcess::start(&["--data-dir", data_dir]);
    let r = http.post(first.url("/v1/sessions")).json(&json!({})).send().await.unwrap();
    let session = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let frames: Vec<Frame> = (0..3).map(|i| synthetic_frame(&format!("f{i}"), i, 2)).collect();
    assert_eq!(post_frames(&http, &first.base, &session, &frames).await.status(), 200);
    let info = get_json(&http, first.url(&format!("/v1/sessions/{session}"))).await;
    let recorded = info["config"]["model"].clone();
    assert_eq!(recorded["mode"], "aomsg", "{info}");
    assert!(recorded["weights_digest"].as_str().is_some_and(|d| d.len() == 64), "{info}");
    let graph = get_json(&http, first.url(&format!("/v1/sessions/{session}/graph"))).await;
    drop(first);

    // The same weights again: the session goes on.
    let same = ServerProcess::start(&["--data-dir", data_dir]);
    let more = [synthetic_frame("f3", 3, 1)];
    assert_eq!(post_frames(&http, &same.base, &session, &more).await.status(), 200);
    let graph = {
        let g = get_json(&http, same.url(&format!("/v1/sessions/{session}/graph"))).await;
        assert_ne!(g, graph);
        g
    };
    drop(same);

    // Other weights of the same shapes: frames refused, graph unchanged, the log says so.
    let other_dir = tempfile::tempdir().unwrap();
    let other = write_tiny_weights(other_dir.path(), 99);
    let cmd = std::process::Command::new(env!("CARGO_BIN_EXE_msg-server"));
    let changed = ServerProcess::start_with(cmd, &other, &["--data-dir", data_dir]);
    let late = [synthetic_frame("f4", 4, 1)];
    let body = expect_error(post_frames(&http, &changed.base, &session, &late).await, 409, "model_mismatch").await;
    assert!(body["error"].as_str().unwrap().contains("weights"), "{body}");
    assert_eq!(get_json(&http, changed.url(&format!("/v1/sessions/{session}/graph"))).await, graph);
    let info = get_json(&http, changed.url(&format!("/v1/sessions/{session}"))).await;
    assert_eq!(info["config"]["model"], recorded, "the session keeps its own model");
    assert_eq!(info["counts"]["places"], 4);
    let log = wait_for_log(&changed, "made with another model");
    assert!(log.contains(&session), "{log}");
    // A new session on this server takes this server's model.
    let r = http.post(changed.url("/v1/sessions")).json(&json!({})).send().await.unwrap();
    let fresh = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    assert_eq!(post_frames(&http, &changed.base, &fresh, &late).await.status(), 200);
    drop(changed);

    // Another mode with the original weights: refused too.
    let direct = ServerProcess::start(&["--data-dir", data_dir, "--mode", "direct"]);
    let body = expect_error(post_frames(&http, &direct.base, &session, &late).await, 409, "model_mismatch").await;
    assert!(body["error"].as_str().unwrap().contains("mode aomsg vs direct"), "{body}");
    assert_eq!(get_json(&http, direct.url(&format!("/v1/sessions/{session}/graph"))).await, graph);
}

fn wait_for_log(server: &ServerProcess, needle: &str) -> String {
    for _ in 0..100 {
        let log = server.log();
        if log.contains(needle) {
            return log;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("no {needle:?} in the log:\n{}", server.log());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_created_while_loading_records_the_model_with_its_first_frame() {
    let (go, wait) = mpsc::channel::<()>();
    let data = tempfile::tempdir().unwrap();
    let mut opts = Options::tiny();
    let store = std::sync::Arc::new(msg_server::store::RedbStore::open(data.path()).unwrap());
    opts.server.service.store = store.clone();
    let load = msg_server::server::model_loader(opts.model()).expect("loader");
    opts.loader = Some(Box::new(move || {
        wait.recv_timeout(Duration::from_secs(30))?;
        load()
    }));
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert!(info["config"]["model"].is_null(), "unknown while loading: {info}");
    go.send(()).unwrap();
    let model = srv.state.service.engine().wait_ready().await.expect("loads");
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("a", 1, 1)]).await.status(), 200);
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["config"]["model"]["weights_digest"], json!(model.identity.weights), "{info}");
    assert_eq!(info["config"]["model"]["output_dim"], model.output_dim, "{info}");
    srv.stop().await;
    // Durable: the store's copy has it, before any snapshot.
    use msg_server::store::SessionStore;
    let stored = store.load(&id).unwrap().expect("stored");
    assert!(stored.meta.settings.contains(model.identity.weights.as_deref().unwrap()), "{}", stored.meta.settings);
}

#[tokio::test]
async fn the_same_files_anywhere_are_the_same_model() {
    // Identity follows content: a copy of the weights in another folder is the same model,
    // so moving a deployment's weights does not strand its sessions.
    let w = tiny_weights();
    let copy = tempfile::tempdir().unwrap();
    let dinov2 = copy.path().join("dinov2");
    std::fs::create_dir_all(&dinov2).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(w.dinov2_dir.join(f), dinov2.join(f)).unwrap();
    }
    let aomsg_dir = copy.path().join("aomsg");
    std::fs::create_dir_all(&aomsg_dir).unwrap();
    let aomsg = aomsg_dir.join(w.aomsg_file.file_name().unwrap());
    std::fs::copy(&w.aomsg_file, &aomsg).unwrap();
    let sidecar = w.aomsg_file.parent().unwrap().join("config.json");
    if sidecar.is_file() {
        std::fs::copy(&sidecar, aomsg_dir.join("config.json")).unwrap();
    }
    let load = |d: &std::path::Path, a: &std::path::Path| {
        let args = msg_server::model::spec::ModelSpec::local(msg_server::model::embedder::Mode::Aomsg, d, Some(a));
        let (embedder, _) = args.load_on_device().unwrap();
        embedder.identity()
    };
    let original = load(&w.dinov2_dir, &w.aomsg_file);
    assert_eq!(load(&dinov2, &aomsg), original);
    assert!(original.weights.is_some());
}
