//! The web viewer in a real browser: the server (with the viewer routes merged in) holds a
//! session built from real frames (../shared), headless Chromium loads
//! `/v1/sessions/{id}/view`, and the counts the page reports having drawn must equal the
//! graph's, with and without the object filter. Also takes a screenshot (written to
//! `MSG_VIEWER_SCREENSHOT` when set, e.g. `docs/viewer.png`).
//!
//! Skips when Chromium is not installed, unless `MSG_REQUIRE_CHROMIUM` is set (CI sets it).

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use msg_server::engine::{Engine, EngineConfig};
use msg_server::eval::dataset::GtVideo;
use msg_server::model::embedder::Mode;
use msg_server::model::preprocess::decode_image;
use msg_server::model::spec::ModelSpec;
use msg_server::server::{self, AppState, ModelSpecs};
use msg_server::service::Limits;
use serde_json::{json, Value};

const VIDEO: &str = "41069025";
/// Every 8th frame keeps the browser-side layout quick while covering the whole video.
const FRAME_STRIDE: usize = 8;
/// A guard against a hung browser, not a speed limit (the tests that time the page measure
/// it at the server). A `--virtual-time-budget` run ends when the page goes idle, which takes
/// longer in real time on a slow machine: with the million-edge session under CI's parallel
/// tests on a 2-vCPU machine running at half its usual speed, 30 s was once not enough.
const CHROMIUM_TIMEOUT: Duration = Duration::from_secs(120);

fn find_chromium() -> Option<PathBuf> {
    let candidates: Vec<PathBuf> = match std::env::var_os("MSG_CHROMIUM") {
        Some(p) => vec![PathBuf::from(p)],
        None => ["chromium", "chromium-browser", "google-chrome"].iter().map(PathBuf::from).collect(),
    };
    candidates.into_iter().find(|c| {
        Command::new(c).arg("--version").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
    })
}

pub(crate) fn chromium_or_skip() -> Option<PathBuf> {
    let found = find_chromium();
    if found.is_none() {
        if std::env::var_os("MSG_REQUIRE_CHROMIUM").is_some() {
            panic!("MSG_REQUIRE_CHROMIUM is set but no chromium was found (set MSG_CHROMIUM to its path)");
        }
        eprintln!(
            "skipping: chromium is not installed (apt-get install chromium; MSG_REQUIRE_CHROMIUM=1 makes this fail)"
        );
    }
    found
}

/// Runs headless Chromium with `extra` flags (a later `--virtual-time-budget` replaces the
/// default) on `url`; returns stdout.
pub(crate) fn run_chromium(chromium: &Path, url: &str, extra: &[String]) -> String {
    let profile = tempfile::tempdir().expect("profile dir");
    let log_path = profile.path().join("chromium.log");
    let log = std::fs::File::create(&log_path).expect("chromium log");
    let mut child = Command::new(chromium)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run"])
        .args(["--disable-background-networking", "--disable-component-update", "--disable-sync"])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("--virtual-time-budget=8000")
        .args(extra)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .expect("start chromium");
    let mut stdout = child.stdout.take().expect("stdout");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut stdout, &mut s).ok();
        s
    });
    let log_tail = || {
        let text = std::fs::read_to_string(&log_path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().filter(|l| !l.contains("dbus")).collect();
        lines[lines.len().saturating_sub(20)..].join("\n")
    };
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait chromium") {
            assert!(status.success(), "chromium exited with {status} on {url}; its log ends:\n{}", log_tail());
            break;
        }
        if started.elapsed() > CHROMIUM_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium did not finish within {CHROMIUM_TIMEOUT:?} on {url}; its log ends:\n{}", log_tail());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    reader.join().expect("stdout reader")
}

/// The value of `data-<name>="..."` on the dumped `<body>`.
pub(crate) fn body_attr(dom: &str, name: &str) -> String {
    let start = dom.find("<body").unwrap_or_else(|| panic!("no <body> in the dumped DOM:\n{dom}"));
    let tag = &dom[start..start + dom[start..].find('>').expect("end of <body>")];
    let key = format!("data-{name}=\"");
    let at = tag.find(&key).unwrap_or_else(|| panic!("no data-{name} on {tag}")) + key.len();
    tag[at..at + tag[at..].find('"').expect("closing quote")].to_string()
}

pub(crate) fn rendered_counts(dom: &str) -> (usize, usize) {
    assert_eq!(body_attr(dom, "status"), "ready", "the page did not finish rendering");
    (body_attr(dom, "rendered-nodes").parse().unwrap(), body_attr(dom, "rendered-edges").parse().unwrap())
}

/// Nodes and links the viewer must draw when filtering on `object`: the object, its places,
/// its place-object links and the place-place links among those places.
fn filtered_counts(graph: &Value, object: &str) -> (usize, usize) {
    let links = graph["links"].as_array().unwrap();
    let places: std::collections::HashSet<&str> =
        links.iter().filter(|l| l["target"] == object).map(|l| l["source"].as_str().unwrap()).collect();
    let edges = links
        .iter()
        .filter(|l| {
            l["target"] == object
                || (l["type"] == "place-place"
                    && places.contains(l["source"].as_str().unwrap())
                    && places.contains(l["target"].as_str().unwrap()))
        })
        .count();
    (1 + places.len(), edges)
}

struct Served {
    base: String,
    /// Requests to `/events` so far: the page opens it right after its first render.
    event_streams: Arc<AtomicUsize>,
    listening: Listening,
}

/// A router served on 127.0.0.1:0 until `shut_down` (the viewer tests wrap the real
/// router in middleware that notes what the page asks for, so they serve it themselves).
pub(crate) struct Listening {
    pub(crate) base: String,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Listening {
    pub(crate) async fn serve(app: axum::Router) -> Listening {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(async move {
                    let _ = stopped.await;
                })
                .await
        });
        Listening { base, stop, task }
    }

    pub(crate) async fn shut_down(self) {
        let _ = self.stop.send(());
        self.task.await.unwrap().unwrap();
    }
}

/// The real server (its router carries the viewer routes), on the fixture's tiny weights.
async fn start_server(shared: &Path) -> Served {
    let fx = shared.join("fixtures/reference").join(VIDEO);
    let model = ModelSpec::local(Mode::Aomsg, &fx.join("dinov2-tiny"), Some(&fx.join("aomsg-tiny/aomsg-tiny.pth")));
    let engine = Arc::new(Engine::start(server::model_loader(model).unwrap(), EngineConfig::new(8, 256)).unwrap());
    let specs = ModelSpecs {
        dinov2: "dinov2-tiny".into(),
        aomsg: Some("aomsg-tiny".into()),
        device: "cpu".into(),
        detector: None,
    };
    let state = AppState::new(Limits::for_mode(Mode::Aomsg), engine.clone(), specs);
    let event_streams = Arc::new(AtomicUsize::new(0));
    let counter = event_streams.clone();
    let app = server::router(state.clone()).layer(axum::middleware::from_fn(
        move |req: axum::extract::Request, next: axum::middleware::Next| {
            if req.uri().path().ends_with("/events") {
                counter.fetch_add(1, Ordering::SeqCst);
            }
            next.run(req)
        },
    ));
    let listening = Listening::serve(app).await;
    engine.wait_ready().await.expect("model loads");
    Served { base: listening.base.clone(), event_streams, listening }
}

async fn create_session(http: &reqwest::Client, base: &str, shared: &Path) -> String {
    let run: Value = serde_json::from_str(
        &std::fs::read_to_string(shared.join("fixtures/reference").join(VIDEO).join("expected/run.json")).unwrap(),
    )
    .unwrap();
    let body = json!({"pp_threshold": run["pp_threshold"], "object_threshold": run["object_threshold"], "box_source": "ground_truth"});
    let r = http.post(format!("{base}/v1/sessions")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

/// Every `FRAME_STRIDE`-th frame of the video, in the published order.
fn sampled_frames(gt: &GtVideo) -> Vec<String> {
    gt.frames.iter().step_by(FRAME_STRIDE).cloned().collect()
}

/// Posts frames with their GT boxes, storing each frame's thumbnail as the server's ingest
/// path does.
async fn post_frames(http: &reqwest::Client, base: &str, session: &str, gt: &GtVideo, frames: &[String]) {
    for chunk in frames.chunks(8) {
        let mut items = Vec::new();
        for frame in chunk {
            let bytes = std::fs::read(gt.frame_path(frame)).unwrap();
            let image = decode_image(&bytes, 1 << 24).unwrap();
            let dets: Vec<Value> = gt
                .gt_detections(frame, (image.width as u32, image.height as u32))
                .unwrap()
                .into_iter()
                .map(|d| json!({"bbox": d.bbox, "label": d.label, "score": 1.0, "uniq": d.uniq}))
                .collect();
            items.push(json!({"frame_id": frame, "image_base64": base64::engine::general_purpose::STANDARD.encode(&bytes), "detections": dets}));
        }
        let r = http
            .post(format!("{base}/v1/sessions/{session}/frames"))
            .json(&json!({"frames": items}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }
}

async fn node_link(http: &reqwest::Client, base: &str, session: &str) -> (Value, (usize, usize)) {
    let graph: Value = http
        .get(format!("{base}/v1/sessions/{session}/graph?format=node-link"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let counts = (graph["nodes"].as_array().unwrap().len(), graph["links"].as_array().unwrap().len());
    (graph, counts)
}

pub(crate) async fn chromium_async(chromium: &Path, url: String, extra: Vec<String>) -> String {
    let chromium = chromium.to_path_buf();
    tokio::task::spawn_blocking(move || run_chromium(&chromium, &url, &extra)).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn viewer_draws_the_whole_graph_in_chromium() {
    let shared = require_shared!();
    let Some(chromium) = chromium_or_skip() else {
        return;
    };
    let served = start_server(&shared).await;
    let base = served.base.clone();
    let http = reqwest::Client::new();
    let gt = GtVideo::load(shared.join("data/arkitscenes-minival").join(VIDEO)).unwrap();
    let frames = sampled_frames(&gt);
    let (first, rest) = frames.split_at(frames.len() / 2);
    let session = create_session(&http, &base, &shared).await;
    post_frames(&http, &base, &session, &gt, first).await;
    // The ingest path stored a thumbnail of every applied frame.
    let thumb = http.get(format!("{base}/v1/sessions/{session}/frames/{}/thumbnail", first[0])).send().await.unwrap();
    assert_eq!(thumb.status(), 200);
    assert_eq!(thumb.headers()["content-type"], "image/jpeg");
    assert!(image::load_from_memory(&thumb.bytes().await.unwrap()).is_ok());

    // A snapshot (live=0: an open event stream would hold the browser's virtual clock).
    let (graph, want) = node_link(&http, &base, &session).await;
    assert!(want.0 > first.len() && want.1 > 0, "a real session has objects and edges: {want:?}");
    let view = format!("{base}/v1/sessions/{session}/view");
    let dom = chromium_async(&chromium, format!("{view}?live=0"), vec!["--dump-dom".into()]).await;
    assert_eq!(rendered_counts(&dom), want, "rendered (nodes, edges) vs the graph's");

    // The object seen in the most frames, through the filter given in the URL.
    let busiest = graph["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|n| n["type"] == "object")
        .max_by_key(|n| n["appearances"].as_array().map_or(0, Vec::len))
        .expect("an object");
    let object_id = busiest["object_id"].as_u64().unwrap();
    let dom = chromium_async(&chromium, format!("{view}?live=0&object={object_id}"), vec!["--dump-dom".into()]).await;
    assert_eq!(
        rendered_counts(&dom),
        filtered_counts(&graph, busiest["id"].as_str().unwrap()),
        "filtered on object {object_id}"
    );

    // Live: the page follows the deltas of the frames posted while it is open. Deleting the
    // session ends the event stream, which lets the browser's clock run out and dump.
    let opened = served.event_streams.load(Ordering::SeqCst);
    let live = {
        let (chromium, view) = (chromium.clone(), view.clone());
        tokio::task::spawn_blocking(move || run_chromium(&chromium, &view, &["--dump-dom".to_string()]))
    };
    let deadline = Instant::now() + CHROMIUM_TIMEOUT;
    while served.event_streams.load(Ordering::SeqCst) == opened {
        assert!(Instant::now() < deadline, "the page never opened the event stream");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    post_frames(&http, &base, &session, &gt, rest).await;
    let (_, want_live) = node_link(&http, &base, &session).await;
    assert!(want_live.0 > want.0, "the second half adds nodes");
    // Let the last deltas reach the page before the stream closes.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(http.delete(format!("{base}/v1/sessions/{session}")).send().await.unwrap().status(), 204);
    let dom = live.await.unwrap();
    assert_eq!(rendered_counts(&dom), want_live, "rendered (nodes, edges) after live deltas");

    // A screenshot of a full session, for the README.
    let session = create_session(&http, &base, &shared).await;
    post_frames(&http, &base, &session, &gt, &frames).await;
    let shots = tempfile::tempdir().unwrap();
    let shot = shots.path().join("viewer.png");
    let url = format!("{base}/v1/sessions/{session}/view?live=0");
    chromium_async(&chromium, url, vec![format!("--screenshot={}", shot.display()), "--window-size=1280,800".into()])
        .await;
    let png = image::open(&shot).expect("screenshot decodes");
    assert_eq!((png.width(), png.height()), (1280, 800));
    if let Some(dest) = std::env::var_os("MSG_VIEWER_SCREENSHOT") {
        std::fs::copy(&shot, &dest).expect("copy screenshot");
    }

    served.listening.shut_down().await;
}
