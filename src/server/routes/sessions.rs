//! Session lifecycle: create, list, inspect, delete.

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;

use crate::model::embedder::Mode;
use crate::model::preprocess::BoxSource;
use crate::server::dto::{
    CreateSession, ErrorBody, ModelBoxesOut, SessionConfigOut, SessionCounts, SessionCreated, SessionInfo, SessionList,
    SessionModelOut, SessionState, SessionTimings, UnreadableSession,
};
use crate::server::error::ApiError;
use crate::server::routes::body_bytes;
use crate::server::state::SharedState;
use crate::service::registry::DetectorRequest;
use crate::service::{NewSession, Service, SessionEntry};

fn new_session(req: CreateSession) -> NewSession {
    NewSession {
        mode: req.mode.map(Mode::from),
        pp_threshold: req.pp_threshold,
        object_threshold: req.object_threshold,
        box_source: req.box_source.map(BoxSource::from),
        detector: req.model_boxes.map(|m| DetectorRequest {
            prompt: m.prompt,
            box_threshold: m.box_threshold,
            text_threshold: m.text_threshold,
        }),
    }
}

pub fn session_info(entry: &SessionEntry) -> SessionInfo {
    let live = entry.lock();
    let s = &live.session;
    let mapper = s.mapper();
    let place_edges = mapper.places().iter().map(|p| p.edges.len()).sum::<usize>() / 2;
    SessionInfo {
        id: s.id.clone(),
        state: SessionState::Ok,
        config: SessionConfigOut {
            mode: s.config.mode.into(),
            pp_threshold: s.config.pp_threshold,
            object_threshold: s.config.object_threshold,
            box_source: s.config.box_source.into(),
            model_boxes: s.config.detector.as_ref().map(|d| ModelBoxesOut {
                prompt: d.prompt.clone(),
                box_threshold: d.box_threshold,
                text_threshold: d.text_threshold,
            }),
            model: s.config.model.as_ref().map(|m| SessionModelOut {
                weights_digest: m.weights.clone(),
                mode: m.mode.into(),
                output_dim: m.output_dim,
            }),
        },
        counts: SessionCounts {
            places: mapper.places().len(),
            place_edges,
            objects: mapper.objects().len(),
            detections: s.stats.detections,
            pending_frames: live.pending.len(),
        },
        timings: SessionTimings {
            created_at_ms: s.created_at_ms,
            updated_at_ms: s.updated_at_ms,
            model_ms_total: s.stats.model_ms_total,
            queued_ms_total: s.stats.queued_ms_total,
            mapper_ms_total: s.stats.mapper_ms_total,
        },
        last_event_id: entry.events.last_id(),
    }
}

/// Runs a store-touching service call (it commits to disk) off the async workers.
async fn blocking<T: Send + 'static>(
    state: &SharedState,
    f: impl FnOnce(&Service) -> Result<T, crate::service::ServiceError> + Send + 'static,
) -> Result<T, ApiError> {
    let service = state.service.clone();
    Ok(tokio::task::spawn_blocking(move || f(&service))
        .await
        .map_err(|e| ApiError::Internal(format!("session store task failed: {e}")))??)
}

/// Create a session. The body is optional; an empty body takes every default.
// `openapi::OptionalBodies` marks the body optional: utoipa only does that for an
// `Option<_>` body, whose schema would then admit a JSON `null` (refused).
#[utoipa::path(post, path = "/v1/sessions", tag = "sessions",
    request_body(content = CreateSession, description = "Optional settings (no body: every default)", content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = SessionCreated, links(
            ("GetSession" = (operation_id = "get_session", parameters(("id" = "$response.body#/id")))),
            ("DeleteSession" = (operation_id = "delete_session", parameters(("id" = "$response.body#/id")))),
            ("PostFrames" = (operation_id = "post_frames", parameters(("id" = "$response.body#/id")))),
            ("PostStream" = (operation_id = "post_stream", parameters(("id" = "$response.body#/id")))),
            ("Events" = (operation_id = "events", parameters(("id" = "$response.body#/id")))),
            ("WebSocket" = (operation_id = "websocket", parameters(("id" = "$response.body#/id")))),
            ("GetGraph" = (operation_id = "get_graph", parameters(("id" = "$response.body#/id")))),
            ("ViewPage" = (operation_id = "view_page", parameters(("id" = "$response.body#/id")))),
            ("ViewGraph" = (operation_id = "view_graph", parameters(("id" = "$response.body#/id")))),
            ("ViewLod" = (operation_id = "view_lod", parameters(("id" = "$response.body#/id")))),
            ("Subgraph" = (operation_id = "subgraph", parameters(("id" = "$response.body#/id")))),
            ("Localize" = (operation_id = "localize", parameters(("id" = "$response.body#/id")))),
        )),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 422, description = "Mode other than the server's, or a bad threshold", body = ErrorBody),
        (status = 429, description = "Session limit reached", body = ErrorBody),
        (status = 503, description = "The session store is unavailable", body = ErrorBody),
    ))]
pub async fn create_session(
    State(state): State<SharedState>,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<(StatusCode, Json<SessionCreated>), ApiError> {
    let bytes = body_bytes(body, state.http.max_body_bytes)?;
    // No body takes every default; a body must be the JSON object (white space alone is
    // no JSON, and the document does not allow it).
    let req: CreateSession = if bytes.is_empty() {
        CreateSession::default()
    } else {
        serde_json::from_slice(&bytes).map_err(ApiError::from_json)?
    };
    let config = state.service.session_config(new_session(req))?;
    tracing::info!(?config, "creating a session");
    let entry = blocking(&state, move |service| service.create_session(config)).await?;
    tracing::info!(session = %entry.id, "session created");
    Ok((StatusCode::CREATED, Json(SessionCreated { id: entry.id.clone() })))
}

/// List sessions, oldest first, and the damaged ones (quarantined, by id).
#[utoipa::path(get, path = "/v1/sessions", tag = "sessions", responses((status = 200, body = SessionList)))]
pub async fn list_sessions(State(state): State<SharedState>) -> Json<SessionList> {
    let unreadable = damaged_sessions(&state.service);
    Json(SessionList { sessions: state.service.sessions().iter().map(|e| session_info(e)).collect(), unreadable })
}

/// The quarantined sessions as listed (`GET /v1/sessions`, `/info`).
pub fn damaged_sessions(service: &Service) -> Vec<UnreadableSession> {
    service
        .damaged_sessions()
        .into_iter()
        .map(|d| UnreadableSession {
            id: d.id,
            state: SessionState::Damaged,
            error: d.damage.clone(),
            damage: d.damage,
            key_hex: d.key_hex,
        })
        .collect()
}

/// A session's config, counts and timings. A damaged session (listed under `unreadable`)
/// answers 500 `session_corrupt` with what is damaged.
#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "Session id")),
    responses((status = 200, body = SessionInfo), (status = 404, body = ErrorBody),
        (status = 500, description = "The session is damaged in the store (`session_corrupt`)", body = ErrorBody)))]
pub async fn get_session(
    State(state): State<SharedState>,
    Path(id): Path<String>,
) -> Result<Json<SessionInfo>, ApiError> {
    let entry = state.service.session(&id)?;
    Ok(Json(session_info(&entry)))
}

/// Delete a session and its graph, from memory and the store. Open event streams of it end.
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "Session id")),
    responses((status = 204, description = "Deleted, from the store too"), (status = 404, body = ErrorBody), (status = 503, description = "The session store is unavailable", body = ErrorBody)))]
pub async fn delete_session(State(state): State<SharedState>, Path(id): Path<String>) -> Result<StatusCode, ApiError> {
    let target = id.clone();
    blocking(&state, move |service| service.delete_session(&target)).await?;
    tracing::info!(session = %id, "session deleted");
    Ok(StatusCode::NO_CONTENT)
}
