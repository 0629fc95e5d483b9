//! The OpenAPI document, generated from the route annotations and DTO schemas. The
//! committed `api/openapi.json` is this document; a test fails when it is stale
//! (`UPDATE_OPENAPI=1 cargo test --test server_openapi` rewrites it).

use utoipa::OpenApi;

use crate::server::dto::*;
use crate::server::routes::{events, frames, graph, sessions, stream, system};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "msg-server",
        description = "Multiview Scene Graph (AoMSG) service: upload RGB frames with detections to a session and get the incremental place + object graph back. Errors are `{\"error\", \"error_type\"}` JSON bodies.",
        license(name = "MIT")
    ),
    paths(
        system::health,
        system::ready,
        system::info,
        system::prometheus,
        system::openapi_json,
        sessions::create_session,
        sessions::list_sessions,
        sessions::get_session,
        sessions::delete_session,
        frames::post_frames,
        stream::post_stream,
        stream::websocket,
        events::events,
        graph::get_graph,
        crate::server::viewer_openapi::view_page,
        crate::server::viewer_openapi::app_js,
        crate::server::viewer_openapi::view_graph,
        crate::server::viewer_openapi::view_lod,
        crate::server::viewer_openapi::thumbnail,
        crate::server::viewer_openapi::subgraph,
        crate::server::viewer_openapi::localize,
        crate::server::routes::viewer_token::mint,
    ),
    components(schemas(
        ErrorBody, ModeName, BoxSourceName, CreateSession, SessionCreated, SessionConfigOut, SessionCounts,
        SessionTimings, SessionInfo, SessionList, UnreadableSession, DetectionIn, FrameIn, FramesRequest, PlaceEdgeOut,
        AssignmentOut, FrameDelta, FramesResponse, StreamError, Health, Ready, ModelOut, LimitsOut, Info,
        frames::FramesMultipart, graph::GraphFormat,
    )),
    tags(
        (name = "sessions", description = "Scene sessions, one graph each"),
        (name = "frames", description = "Uploading frames: batch, NDJSON stream, WebSocket; following deltas over SSE"),
        (name = "graph", description = "Graph exports"),
        (name = "system", description = "Health, readiness, info, metrics"),
        (name = "viewer", description = "Web viewer, thumbnails, localisation, subgraphs"),
    )
)]
pub struct ApiDoc;

/// The document as pretty JSON with a trailing newline (the committed file's form).
pub fn document_json() -> String {
    let mut s = ApiDoc::openapi().to_pretty_json().unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}
