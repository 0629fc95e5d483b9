//! Starts the real server in-process on 127.0.0.1:0 with given weights and limits, and
//! helpers to build frames and requests. Shared by the `server_*` tests.
#![allow(dead_code)]

use std::io::Cursor;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use base64::Engine as _;
use msg_server::engine::{Engine, EngineConfig, Loader};
use msg_server::model::embedder::Mode;
use msg_server::model::spec::ModelSpec;
use msg_server::server::{self, AppState, ModelSpecs, ServerOptions, SharedState};
use msg_server::service::Limits;
use serde_json::{json, Value};
use tokio::sync::oneshot;

use crate::common::tiny_weights::{write_tiny_weights, TinyWeights};

pub mod process;

/// Tiny random weights, written once per test binary.
pub fn tiny_weights() -> &'static TinyWeights {
    static W: OnceLock<(tempfile::TempDir, TinyWeights)> = OnceLock::new();
    &W.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let w = write_tiny_weights(dir.path(), 7);
        (dir, w)
    })
    .1
}

pub struct Options {
    pub mode: Mode,
    pub limits: Limits,
    pub engine: EngineConfig,
    pub dinov2_dir: PathBuf,
    pub aomsg_file: PathBuf,
    /// Replaces the weight loader (e.g. to hold the server in "loading").
    pub loader: Option<Loader>,
    /// Store, snapshots, TTL, API key (default: in memory, open).
    pub server: ServerOptions,
    /// A GroundingDINO folder for model-boxes sessions (default: none, as `--detector off`).
    pub detector: Option<PathBuf>,
}

impl Options {
    pub fn tiny() -> Options {
        let w = tiny_weights();
        Options {
            mode: Mode::Aomsg,
            limits: Limits::for_mode(Mode::Aomsg),
            engine: EngineConfig::new(8, 256),
            dinov2_dir: w.dinov2_dir.clone(),
            aomsg_file: w.aomsg_file.clone(),
            loader: None,
            server: ServerOptions::default(),
            detector: None,
        }
    }

    /// The model these options load, as the `serve` flags would name it.
    pub fn model(&self) -> ModelSpec {
        ModelSpec::local(self.mode, &self.dinov2_dir, Some(&self.aomsg_file))
    }
}

pub struct TestServer {
    pub base: String,
    pub http: reqwest::Client,
    pub state: SharedState,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestServer {
    /// Starts the server; waits for readiness unless a custom loader is given.
    pub async fn start(opts: Options) -> TestServer {
        let (server, report) = Self::start_reporting(opts).await;
        assert!(report.failed.is_empty(), "sessions failed to restore: {:?}", report.failed);
        server
    }

    /// [`TestServer::start`] that serves whatever restored and hands back what did not.
    pub async fn start_reporting(opts: Options) -> (TestServer, msg_server::service::RestoreReport) {
        let wait = opts.loader.is_none();
        let loader = match opts.loader {
            Some(l) => l,
            None => server::model_loader(opts.model()).expect("model loader"),
        };
        let detector_loader = opts.detector.clone().map(|dir| -> msg_server::engine::DetectorLoader {
            Box::new(move || {
                msg_server::model::spec::load_detector(
                    &dir.display().to_string(),
                    &candle_core::Device::Cpu,
                    800,
                    msg_server::model::kernels::gemm::Numerics::from(candle_core::DType::F32),
                )
            })
        });
        let engine =
            Arc::new(Engine::start_with_detector(loader, detector_loader, opts.engine).expect("engine thread"));
        let specs = ModelSpecs {
            dinov2: opts.dinov2_dir.display().to_string(),
            aomsg: Some(opts.aomsg_file.display().to_string()),
            device: "cpu".into(),
            detector: None,
        };
        let state = AppState::with_options(opts.limits, engine.clone(), specs, opts.server);
        let restore = state.clone();
        let report = tokio::task::spawn_blocking(move || restore.service.restore_sessions())
            .await
            .expect("restore task")
            .expect("restore sessions");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let base = format!("http://{}", listener.local_addr().expect("addr"));
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(server::serve_on(listener, state.clone(), async move {
            let _ = stopped.await;
        }));
        if wait {
            engine.wait_ready().await.expect("model loads");
            while engine.detector_status() == msg_server::engine::DetectorStatus::Loading {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
        }
        (TestServer { base, http: reqwest::Client::new(), state, stop: Some(stop), task: Some(task) }, report)
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn create_session(&self, body: Value) -> String {
        let r = self.http.post(self.url("/v1/sessions")).json(&body).send().await.expect("create session");
        assert_eq!(r.status(), 201, "create session");
        r.json::<Value>().await.expect("json")["id"].as_str().expect("id").to_string()
    }

    /// `POST /v1/sessions/{session}/stream` with an NDJSON body (a string, or a stream).
    pub async fn post_ndjson(&self, session: &str, body: impl Into<reqwest::Body>) -> reqwest::Response {
        self.http
            .post(self.url(&format!("/v1/sessions/{session}/stream")))
            .header("content-type", "application/x-ndjson")
            .body(body)
            .send()
            .await
            .expect("post NDJSON")
    }

    pub async fn post_frames_json(&self, session: &str, frames: &[Frame]) -> reqwest::Response {
        let body = json!({ "frames": frames.iter().map(Frame::to_json).collect::<Vec<_>>() });
        self.http
            .post(self.url(&format!("/v1/sessions/{session}/frames")))
            .json(&body)
            .send()
            .await
            .expect("post frames")
    }

    pub async fn post_frames_multipart(&self, session: &str, frames: &[Frame]) -> reqwest::Response {
        let mut form = reqwest::multipart::Form::new();
        let mut dets = serde_json::Map::new();
        for f in frames {
            form = form.part(
                f.frame_id.clone(),
                reqwest::multipart::Part::bytes(f.png.clone())
                    .file_name(format!("{}.png", f.frame_id))
                    .mime_str("image/png")
                    .expect("mime"),
            );
            if !f.detections.is_empty() {
                dets.insert(f.frame_id.clone(), Value::Array(f.detections.clone()));
            }
        }
        form = form.text("detections", Value::Object(dets).to_string());
        self.http
            .post(self.url(&format!("/v1/sessions/{session}/frames")))
            .multipart(form)
            .send()
            .await
            .expect("post multipart")
    }

    pub async fn graph(&self, session: &str, format: &str) -> reqwest::Response {
        self.http.get(self.url(&format!("/v1/sessions/{session}/graph?format={format}"))).send().await.expect("graph")
    }

    pub async fn results_json(&self, session: &str) -> Value {
        let r = self.graph(session, "results").await;
        assert_eq!(r.status(), 200);
        r.json().await.expect("results json")
    }

    /// Each of `sessions` (made together, frames interleaved) has the graph a new session
    /// gets from the same `frames`, one per request, alone; returns the lone sessions' ids.
    pub async fn assert_same_as_one_by_one(
        &self,
        sessions: &[String],
        frames: &[Vec<Frame>],
        how: &str,
    ) -> Vec<String> {
        let mut alone_ids = Vec::new();
        for (s, frames) in frames.iter().enumerate() {
            let alone = self.create_session(json!({})).await;
            for f in frames {
                assert_eq!(self.post_frames_json(&alone, std::slice::from_ref(f)).await.status(), 200);
            }
            let mut expected = self.results_json(&alone).await;
            let mut got = self.results_json(&sessions[s]).await;
            // The video id defaults to the session id; the graphs are what is compared.
            expected["video_id"] = Value::Null;
            got["video_id"] = Value::Null;
            assert_eq!(got, expected, "session {s}: {how} graph differs from the one-by-one graph");
            alone_ids.push(alone);
        }
        alone_ids
    }

    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.task.take() {
            t.await.expect("server task").expect("server");
        }
    }
}

/// A frame to upload: PNG bytes and detections as JSON values.
#[derive(Clone, Debug)]
pub struct Frame {
    pub frame_id: String,
    pub png: Vec<u8>,
    pub detections: Vec<Value>,
}

impl Frame {
    pub fn to_json(&self) -> Value {
        json!({
            "frame_id": self.frame_id,
            "image_base64": base64::engine::general_purpose::STANDARD.encode(&self.png),
            "detections": self.detections,
        })
    }
}

pub fn png(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        let v =
            |k: u32| ((x * (3 + k + seed % 5) + y * (5 + 2 * k) + seed * 37 + (x * y) % (7 + seed % 11)) % 256) as u8;
        image::Rgb([v(0), v(1), v(2)])
    });
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).expect("encode png");
    out
}

/// A synthetic 64x48 frame with up to three boxes, varying with `seed`.
pub fn synthetic_frame(frame_id: &str, seed: u32, boxes: usize) -> Frame {
    let detections = (0..boxes)
        .map(|k| {
            let k = k as u32;
            let x = ((seed * 7 + k * 13) % 30) as f32;
            let y = ((seed * 5 + k * 11) % 20) as f32;
            json!({ "bbox": [x, y, x + 20.0 + k as f32, y + 16.0], "label": (seed + k) % 18, "score": 0.9 })
        })
        .collect();
    Frame { frame_id: frame_id.to_string(), png: png(64, 48, seed), detections }
}

/// Asserts an error reply: status and the JSON body's `error_type` (and that `error` is a message).
pub async fn expect_error(resp: reqwest::Response, status: u16, error_type: &str) -> Value {
    assert_eq!(resp.status().as_u16(), status, "status for expected {error_type}");
    let body: Value = resp.json().await.expect("error body is JSON");
    assert_eq!(body["error_type"], error_type, "error_type in {body}");
    assert!(body["error"].as_str().is_some_and(|m| !m.is_empty()), "error message in {body}");
    body
}
