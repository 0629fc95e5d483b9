//! The router: every route of the API and the layers around them. Apart from the routes
//! (and the OpenAPI document, which is made from them) so neither imports the other.

use axum::extract::DefaultBodyLimit;
use axum::http::header::X_CONTENT_TYPE_OPTIONS;
use axum::http::{HeaderValue, Uri};
use axum::routing::{get, post};
use axum::{middleware, Router};
use std::sync::Arc;
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::trace::{DefaultOnFailure, TraceLayer};
use tracing::Level;

use crate::server::auth;
use crate::server::error::ApiError;
use crate::server::metrics;
use crate::server::openapi;
use crate::server::routes::{events, frames, graph, sessions, stream, system, viewer_token};
use crate::server::state::SharedState;
use crate::server::viewer_backend::ServiceGraphs;

async fn not_found(uri: Uri) -> ApiError {
    ApiError::RouteNotFound(uri.path().to_string())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

pub fn router(state: SharedState) -> Router {
    Router::new()
        .route("/health", get(system::health))
        .route("/ready", get(system::ready))
        .route("/info", get(system::info))
        .route("/metrics", get(system::prometheus))
        .route("/v1/openapi.json", get(openapi::openapi_json))
        .route("/v1/sessions", post(sessions::create_session).get(sessions::list_sessions))
        .route("/v1/sessions/{id}", get(sessions::get_session).delete(sessions::delete_session))
        .route("/v1/sessions/{id}/frames", post(frames::post_frames))
        .route("/v1/sessions/{id}/stream", post(stream::post_stream))
        .route("/v1/sessions/{id}/events", get(events::events))
        .route("/v1/sessions/{id}/ws", get(stream::websocket))
        .route("/v1/sessions/{id}/graph", get(graph::get_graph))
        .route("/v1/viewer-token", post(viewer_token::mint))
        // The web viewer, thumbnails, localize and subgraph (src/viewer).
        .merge(crate::viewer::routes::viewer_router(Arc::new(ServiceGraphs::new(state.service.clone()))))
        // route_layer: runs after routing, so the metric is labelled with the route template.
        .route_layer(middleware::from_fn_with_state(state.metrics.clone(), metrics::track))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.http.max_body_bytes))
        // Replicas on a shared store: a session held by another replica is served there.
        .layer(middleware::from_fn_with_state(state.clone(), crate::server::forward::route_to_owner))
        // Outside the routes and the fallback: without the key, an unknown path is 401 too.
        .layer(middleware::from_fn_with_state(state.api_key.clone(), auth::require_key))
        // Failures are logged once, with their reason, by ApiError; a 503 from /ready while
        // loading is expected and not worth an error line per probe.
        .layer(TraceLayer::new_for_http().on_failure(DefaultOnFailure::new().level(Level::DEBUG)))
        // Outermost, so every response carries it (401s, 404s, thumbnails, the viewer): a
        // browser must never sniff an uploaded frame or an error body into HTML or script.
        .layer(SetResponseHeaderLayer::overriding(X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff")))
        .with_state(state)
}
