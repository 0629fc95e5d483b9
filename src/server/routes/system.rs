//! Liveness, readiness, model info, Prometheus metrics.

use axum::extract::State;
use axum::http::header::CONTENT_TYPE;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::engine::DetectorStatus;
use crate::engine::EngineStatus;
use crate::server::dto::{DetectorModelOut, DetectorOut, Health, Info, LimitsOut, ModelOut, Ready};
use crate::server::metrics;
use crate::server::routes::sessions::damaged_sessions;
use crate::server::state::SharedState;
use crate::service::ingest;

/// Liveness: 200 while the process serves HTTP (also while the model loads).
#[utoipa::path(get, path = "/health", tag = "system", responses((status = 200, body = Health)))]
pub async fn health() -> Json<Health> {
    Json(Health { status: "ok".into() })
}

/// Readiness: 200 only once the weights are loaded and a warm-up forward pass has run.
#[utoipa::path(get, path = "/ready", tag = "system", responses((status = 200, body = Ready), (status = 503, body = Ready)))]
pub async fn ready(State(state): State<SharedState>) -> (StatusCode, Json<Ready>) {
    match state.service.engine().status() {
        EngineStatus::Ready(_) => (StatusCode::OK, Json(Ready { ready: true, status: "ready".into() })),
        EngineStatus::Loading => {
            (StatusCode::SERVICE_UNAVAILABLE, Json(Ready { ready: false, status: "loading".into() }))
        }
        EngineStatus::Failed(msg) => {
            (StatusCode::SERVICE_UNAVAILABLE, Json(Ready { ready: false, status: format!("failed: {msg}") }))
        }
    }
}

/// The model, its dimensions and mode, limits and versions.
#[utoipa::path(get, path = "/info", tag = "system", responses((status = 200, body = Info)))]
pub async fn info(State(state): State<SharedState>) -> Json<Info> {
    let limits = state.service.limits();
    let detector_status = state.service.engine().detector_status();
    let engine = state.service.engine().config();
    let model = state.service.engine().model_info().map(|m| ModelOut {
        mode: m.mode.into(),
        dinov2: state.specs.dinov2.clone(),
        aomsg: state.specs.aomsg.clone(),
        output_dim: m.output_dim,
        backbone_hidden_size: m.backbone_hidden_size,
        backbone_layers: m.backbone_layers,
        backbone_heads: m.backbone_heads,
        patch_size: m.patch_size,
        decoder_hidden_dim: m.decoder.as_ref().map(|d| d.hidden_dim),
        decoder_layers: m.decoder.as_ref().map(|d| d.num_layers),
        decoder_heads: m.decoder.as_ref().map(|d| d.num_heads),
        load_ms: m.load_ms,
        warmup_ms: m.warmup_ms,
    });
    Json(Info {
        name: env!("CARGO_PKG_NAME").into(),
        version: env!("CARGO_PKG_VERSION").into(),
        api_version: "v1".into(),
        model,
        mode: limits.mode.into(),
        default_pp_threshold: limits.pp_threshold,
        default_object_threshold: limits.object_threshold,
        limits: LimitsOut {
            max_batch: engine.max_batch,
            queue_capacity: engine.queue_capacity,
            max_body_bytes: state.http.max_body_bytes,
            max_pixels: limits.max_pixels,
            max_boxes: limits.max_boxes,
            max_sessions: limits.max_sessions,
            event_buffer: limits.event_buffer,
            max_request_frames: ingest::request_frame_limit(&state.service),
        },
        device: state.specs.device.clone(),
        detector: DetectorOut {
            status: match &detector_status {
                DetectorStatus::Off => "off",
                DetectorStatus::Loading => "loading",
                DetectorStatus::Ready => "ready",
                DetectorStatus::Failed(_) => "failed",
            }
            .into(),
            reason: match detector_status {
                DetectorStatus::Failed(why) => Some(why),
                _ => None,
            },
            weights: state.specs.detector.clone(),
            model: state.service.engine().detector_info().map(|d| DetectorModelOut {
                backbone_embed_dim: d.backbone_embed_dim,
                backbone_depths: d.backbone_depths,
                text_hidden_size: d.text_hidden_size,
                d_model: d.d_model,
                encoder_layers: d.encoder_layers,
                decoder_layers: d.decoder_layers,
                num_queries: d.num_queries,
                shortest_edge: d.shortest_edge,
            }),
            default_prompt: limits.detector.prompt.clone(),
            default_box_threshold: limits.detector.box_threshold,
            default_text_threshold: limits.detector.text_threshold,
        },
        damaged_sessions: damaged_sessions(&state.service),
    })
}

/// Prometheus text exposition (format 0.0.4).
#[utoipa::path(get, path = "/metrics", tag = "system", responses((status = 200, description = "Prometheus text", content_type = "text/plain", body = String)))]
pub async fn prometheus(State(state): State<SharedState>) -> Response {
    ([(CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], metrics::render(&state.metrics, &state.service))
        .into_response()
}
