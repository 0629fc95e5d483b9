//! `msg-server bench --what server`: the live server end to end. It serves on loopback
//! with the given model (random weights of the published shapes, from `cli::bench`) and a
//! redb store in a temporary folder (real fsyncs), and `sessions` clients each upload
//! frames one request at a time over HTTP/1.1 keep-alive connections until `frames`
//! frames have been acknowledged after `warmup` more. Frames/s counts acknowledged frames
//! only, between the end of the warm-up and the last acknowledgement.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use axum::body::Body;
use base64::Engine as _;
use hyper::client::conn::http1::SendRequest;
use hyper_util::rt::TokioIo;
use serde_json::{json, Value};

use crate::engine::{Engine, EngineConfig, Loader};
use crate::model::embedder::Mode;
use crate::server::config::DEFAULT_QUEUE_CAPACITY;
use crate::server::state::{AppState, ModelSpecs, ServerOptions};
use crate::service::{Limits, ServiceOptions};
use crate::store::{RedbStore, SnapshotPolicy};

/// The batch `bench --what model` is compared at.
const BATCH: usize = 8;

pub struct ServerBench {
    /// Concurrent sessions, one client each.
    pub sessions: usize,
    /// Frames timed, after the warm-up.
    pub frames: usize,
    /// Frames acknowledged before the timing starts.
    pub warmup: usize,
    /// Model threads (`--workers`); batches of 8, the default queue.
    pub workers: usize,
    /// Side of the uploaded JPEGs (4:3, `width` x `width * 3 / 4`).
    pub width: u32,
}

/// Boxes per frame, as `bench --what model` uses (inside a 4:3 frame of any width).
fn boxes(width: u32) -> Vec<Value> {
    let (w, h) = (width as f32, (width * 3 / 4) as f32);
    [[0.05, 0.1, 0.45, 0.67], [0.54, 0.13, 0.9, 0.4], [0.0, 0.45, 1.0, 1.0], [0.27, 0.27, 0.4, 0.9]]
        .iter()
        .map(|b| json!({"bbox": [b[0] * w, b[1] * h, b[2] * w, b[3] * h]}))
        .collect()
}

/// A few distinct JPEGs (a gradient that shifts with `k`), base64.
fn images(width: u32, n: usize) -> Result<Vec<String>> {
    let height = width * 3 / 4;
    (0..n)
        .map(|k| {
            let img = image::RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([(x * 255 / width) as u8, (y * 255 / height) as u8, ((k * 40) % 256) as u8])
            });
            let mut bytes = Vec::new();
            image::DynamicImage::ImageRgb8(img)
                .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Jpeg)
                .context("encoding a bench frame")?;
            Ok(base64::engine::general_purpose::STANDARD.encode(bytes))
        })
        .collect()
}

async fn connect(addr: std::net::SocketAddr) -> Result<SendRequest<Body>> {
    let stream = tokio::net::TcpStream::connect(addr).await?;
    let (sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await?;
    tokio::spawn(conn);
    Ok(sender)
}

/// POSTs `body` as JSON; the status and the response body.
async fn post(sender: &mut SendRequest<Body>, path: &str, body: &Value) -> Result<(u16, Value)> {
    let req = hyper::Request::post(path)
        .header("host", "127.0.0.1")
        .header("content-type", "application/json")
        .body(Body::from(serde_json::to_vec(body)?))?;
    sender.ready().await?;
    let resp = sender.send_request(req).await?;
    let status = resp.status().as_u16();
    let bytes = axum::body::to_bytes(Body::new(resp.into_body()), 64 << 20).await?;
    Ok((status, serde_json::from_slice(&bytes).unwrap_or(Value::Null)))
}

/// Starts the server, streams the frames, stops it; the report as JSON.
pub fn run(loader: Loader, opts: ServerBench) -> Result<Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(run_async(loader, opts))
}

async fn run_async(loader: Loader, opts: ServerBench) -> Result<Value> {
    let dir = std::env::temp_dir().join(format!("msg-bench-server-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let store = Arc::new(RedbStore::open(&dir)?);
    let config = EngineConfig { max_batch: BATCH, queue_capacity: DEFAULT_QUEUE_CAPACITY, workers: opts.workers };
    let engine = Arc::new(Engine::start(loader, config)?);
    let info = engine.wait_ready().await.map_err(|e| anyhow::anyhow!("the model did not load: {e}"))?;
    let specs = ModelSpecs { dinov2: "random".into(), aomsg: None, device: "cpu".into(), detector: None };
    let service = ServiceOptions { store, snapshots: SnapshotPolicy::default(), session_ttl: None };
    let options = ServerOptions { service, ..ServerOptions::default() };
    let mut limits = Limits::for_mode(Mode::Aomsg);
    limits.max_sessions = limits.max_sessions.max(opts.sessions);
    let state = AppState::with_options(limits, engine.clone(), specs, options);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(super::serve_on(listener, state.clone(), async move {
        let _ = stopped.await;
    }));
    let report = drive(addr, &opts, &state).await;
    let _ = stop.send(());
    let _ = server.await;
    let engine_for_stop = engine.clone();
    tokio::task::spawn_blocking(move || engine_for_stop.shutdown()).await?;
    drop(state);
    let _ = std::fs::remove_dir_all(&dir);
    let mut report = report?;
    report["output_dim"] = json!(info.output_dim);
    Ok(report)
}

/// The clients: each creates its session, then uploads one frame per request, retrying
/// after a 429, until the shared budget is spent.
async fn drive(addr: std::net::SocketAddr, opts: &ServerBench, state: &AppState) -> Result<Value> {
    let images = Arc::new(images(opts.width, 8)?);
    let boxes = Arc::new(boxes(opts.width));
    let total = opts.warmup + opts.frames;
    let issued = Arc::new(AtomicUsize::new(0));
    let acked = Arc::new(AtomicUsize::new(0));
    let timing: Arc<std::sync::Mutex<(Option<Instant>, Option<Instant>)>> = Arc::default();
    let stats = &state.service.engine().stats();
    let mut clients = Vec::with_capacity(opts.sessions);
    for k in 0..opts.sessions {
        let (images, boxes, issued, acked, timing) =
            (images.clone(), boxes.clone(), issued.clone(), acked.clone(), timing.clone());
        let warmup = opts.warmup;
        clients.push(tokio::spawn(async move {
            let mut sender = connect(addr).await?;
            let (status, body) = post(&mut sender, "/v1/sessions", &json!({})).await?;
            if status != 201 {
                bail!("creating a session answered {status}: {body}");
            }
            let id = body["id"].as_str().context("no session id")?.to_string();
            let path = format!("/v1/sessions/{id}/frames");
            let mut n = 0usize;
            let mut latencies = Vec::new();
            while issued.fetch_add(1, Ordering::SeqCst) < total {
                let frame = json!({
                    "frame_id": format!("f{n:06}"),
                    "image_base64": images[(k + n) % images.len()],
                    "detections": *boxes,
                });
                let body = json!({ "frames": [frame] });
                loop {
                    let sent = Instant::now();
                    let (status, answer) = post(&mut sender, &path, &body).await?;
                    match status {
                        200 => {
                            latencies.push(sent.elapsed().as_secs_f64() * 1e3);
                            break;
                        }
                        429 => tokio::time::sleep(Duration::from_millis(20)).await,
                        other => bail!("a frame answered {other}: {answer}"),
                    }
                }
                n += 1;
                let done = acked.fetch_add(1, Ordering::SeqCst) + 1;
                let mut t = timing.lock().unwrap_or_else(|e| e.into_inner());
                if done == warmup {
                    t.0 = Some(Instant::now());
                }
                t.1 = Some(Instant::now());
            }
            Ok::<Vec<f64>, anyhow::Error>(latencies)
        }));
    }
    let (batches0, frames0) = (stats.batches_total.load(Ordering::Relaxed), stats.frames_total.load(Ordering::Relaxed));
    let mut latencies = Vec::new();
    for c in clients {
        latencies.extend(c.await??);
    }
    let (start, end) = *timing.lock().unwrap_or_else(|e| e.into_inner());
    let secs = match (start, end) {
        (Some(s), Some(e)) if e > s => (e - s).as_secs_f64(),
        _ => bail!("too few frames to time (warm-up {} of {total})", opts.warmup),
    };
    let timed = acked.load(Ordering::SeqCst) - opts.warmup;
    latencies.sort_by(f64::total_cmp);
    let pct = |q: f64| latencies.get(((latencies.len() as f64 * q) as usize).min(latencies.len().saturating_sub(1)));
    let batches = stats.batches_total.load(Ordering::Relaxed) - batches0;
    let frames = stats.frames_total.load(Ordering::Relaxed) - frames0;
    let commits = state.service.commits();
    let commits_total = commits.commits_total.load(Ordering::Relaxed);
    Ok(json!({
        "sessions": opts.sessions,
        "workers": opts.workers,
        "max_batch": BATCH,
        "frames_timed": timed,
        "seconds": secs,
        "frames_per_s": timed as f64 / secs,
        "mean_batch_frames": frames as f64 / batches.max(1) as f64,
        "commits": commits_total,
        "frames_per_commit": commits.frames_total.load(Ordering::Relaxed) as f64 / commits_total.max(1) as f64,
        "latency_ms_p50": pct(0.5),
        "latency_ms_p99": pct(0.99),
    }))
}
