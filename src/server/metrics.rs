//! Prometheus text exposition, written by hand: a request-latency histogram per route,
//! engine counters (frames, batches, batch sizes and durations), queue depth, sessions.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

use crate::engine::Histogram;
use crate::service::Service;

const LATENCY_BOUNDS: [f64; 12] = [0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

#[derive(Default)]
pub struct Metrics {
    /// (method, route) -> latency histogram.
    latency: Mutex<BTreeMap<(String, String), Histogram>>,
    /// (method, route, status) -> count.
    responses: Mutex<BTreeMap<(String, String, u16), u64>>,
}

impl Metrics {
    pub fn record(&self, method: &str, route: &str, status: u16, seconds: f64) {
        let key = (method.to_string(), route.to_string());
        self.latency
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(key.clone())
            .or_insert_with(|| Histogram::new(&LATENCY_BOUNDS))
            .observe(seconds);
        *self.responses.lock().unwrap_or_else(|e| e.into_inner()).entry((key.0, key.1, status)).or_insert(0) += 1;
    }
}

/// Middleware: times every request, labelled by its route template (not the raw path, so
/// session ids do not explode the label set). Streaming routes are timed to their headers.
pub async fn track(State(metrics): State<Arc<Metrics>>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = req.method().to_string();
    let route =
        req.extensions().get::<MatchedPath>().map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let response = next.run(req).await;
    metrics.record(&method, &route, response.status().as_u16(), started.elapsed().as_secs_f64());
    response
}

fn escape_label(v: &str) -> String {
    v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

fn write_histogram(out: &mut String, name: &str, labels: &str, h: &Histogram) {
    let (buckets, sum, count) = h.snapshot();
    let sep = if labels.is_empty() { "" } else { "," };
    for (bound, c) in buckets {
        let le = if bound.is_infinite() { "+Inf".to_string() } else { bound.to_string() };
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{le}\"}} {c}");
    }
    let braces = if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
    let _ = writeln!(out, "{name}_sum{braces} {sum}");
    let _ = writeln!(out, "{name}_count{braces} {count}");
}

fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

/// The whole exposition.
pub fn render(m: &Metrics, service: &Service) -> String {
    let mut out = String::new();
    header(
        &mut out,
        "msg_request_duration_seconds",
        "histogram",
        "HTTP request latency by route (to response headers).",
    );
    for ((method, route), h) in m.latency.lock().unwrap_or_else(|e| e.into_inner()).iter() {
        write_histogram(
            &mut out,
            "msg_request_duration_seconds",
            &format!("method=\"{}\",route=\"{}\"", escape_label(method), escape_label(route)),
            h,
        );
    }
    header(&mut out, "msg_requests_total", "counter", "HTTP responses by route and status.");
    for ((method, route, status), c) in m.responses.lock().unwrap_or_else(|e| e.into_inner()).iter() {
        let _ = writeln!(
            out,
            "msg_requests_total{{method=\"{}\",route=\"{}\",status=\"{status}\"}} {c}",
            escape_label(method),
            escape_label(route)
        );
    }
    let engine = &service.engine();
    let stats = engine.stats();
    header(&mut out, "msg_queue_depth", "gauge", "Frames queued or running in the engine.");
    let _ = writeln!(out, "msg_queue_depth {}", engine.queue_depth());
    header(&mut out, "msg_queue_capacity", "gauge", "Most frames the engine queue holds.");
    let _ = writeln!(out, "msg_queue_capacity {}", engine.config().queue_capacity);
    header(&mut out, "msg_batch_size", "histogram", "Frames per model batch.");
    write_histogram(&mut out, "msg_batch_size", "", &stats.batch_size);
    header(&mut out, "msg_batch_duration_seconds", "histogram", "Model time per batch.");
    write_histogram(&mut out, "msg_batch_duration_seconds", "", &stats.batch_seconds);
    header(&mut out, "msg_store_commit_seconds", "histogram", "Store time per group commit (one per model batch).");
    write_histogram(&mut out, "msg_store_commit_seconds", "", &service.commits().seconds);
    header(&mut out, "msg_detector_duration_seconds", "histogram", "Detector time per frame (model-boxes sessions).");
    write_histogram(&mut out, "msg_detector_duration_seconds", "", &stats.detector_seconds);
    for (name, help, v) in [
        ("msg_model_frames_total", "Frames run through the model.", stats.frames_total.load(Ordering::Relaxed)),
        ("msg_batches_total", "Model batches run.", stats.batches_total.load(Ordering::Relaxed)),
        (
            "msg_jobs_skipped_total",
            "Jobs dropped unrun because their client went away.",
            stats.jobs_skipped_total.load(Ordering::Relaxed),
        ),
        ("msg_model_errors_total", "Batches whose model run failed.", stats.model_errors_total.load(Ordering::Relaxed)),
        (
            "msg_detector_frames_total",
            "Frames run through the detector.",
            stats.detector_frames_total.load(Ordering::Relaxed),
        ),
        (
            "msg_store_commits_total",
            "Group commits: each model batch's frames in one store transaction.",
            service.commits().commits_total.load(Ordering::Relaxed),
        ),
        (
            "msg_store_commit_frames_total",
            "Frames stored by group commits.",
            service.commits().frames_total.load(Ordering::Relaxed),
        ),
        ("msg_frames_applied_total", "Frames applied to session graphs.", service.frames_applied()),
    ] {
        header(&mut out, name, "counter", help);
        let _ = writeln!(out, "{name} {v}");
    }
    header(&mut out, "msg_sessions", "gauge", "Live sessions.");
    let _ = writeln!(out, "msg_sessions {}", service.session_count());
    header(
        &mut out,
        "msg_sessions_damaged",
        "gauge",
        "Stored sessions quarantined as damaged (not served; see GET /v1/sessions and msg-server store check).",
    );
    let _ = writeln!(out, "msg_sessions_damaged {}", service.damaged_count());
    header(&mut out, "msg_ready", "gauge", "1 once the model is loaded and warmed up.");
    let _ = writeln!(out, "msg_ready {}", u8::from(engine.model_info().is_some()));
    header(&mut out, "msg_detector_ready", "gauge", "1 once the detector is loaded and warmed up.");
    let _ = writeln!(out, "msg_detector_ready {}", u8::from(engine.detector().is_some()));
    out
}
