//! The OpenAPI document, generated from the route annotations and DTO schemas. The
//! committed `api/openapi.json` is this document; a test fails when it is stale
//! (`UPDATE_OPENAPI=1 cargo test --test server_openapi` rewrites it).

use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use utoipa::openapi::Required;
use utoipa::{Modify, OpenApi};

use crate::server::dto::*;
use crate::server::routes::{events, frames, graph, sessions, stream, system};
use crate::server::viewer_openapi;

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
        openapi_json,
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
        frames::FramesMultipart, graph::GraphFormat, events::DeltaEvent, StreamLine, ModelBoxesIn, ModelBoxesOut,
        viewer_openapi::LocalizeBody, viewer_openapi::SubgraphSeedQuery, viewer_openapi::SubgraphFormat,
    )),
    modifiers(&OptionalBodies),
    tags(
        (name = "sessions", description = "Scene sessions, one graph each"),
        (name = "frames", description = "Uploading frames: batch, NDJSON stream, WebSocket; following deltas over SSE"),
        (name = "graph", description = "Graph exports"),
        (name = "system", description = "Health, readiness, info, metrics"),
        (name = "viewer", description = "Web viewer, thumbnails, localisation, subgraphs"),
    )
)]
pub struct ApiDoc;

/// Request bodies the server also takes absent: a session with every default, an upload
/// stream of no frames.
struct OptionalBodies;

impl Modify for OptionalBodies {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        for path in ["/v1/sessions", "/v1/sessions/{id}/stream"] {
            let post = doc.paths.paths.get_mut(path).and_then(|p| p.post.as_mut());
            if let Some(body) = post.and_then(|op| op.request_body.as_mut()) {
                body.required = Some(Required::False);
            }
        }
    }
}

/// utoipa 5 writes a Link object's fields in snake case (`operation_id`); OpenAPI spells
/// them `operationId`, `operationRef`, `requestBody`, and tools ignore the others.
fn fix_link_fields(doc: &mut serde_json::Value) {
    let Some(paths) = doc.get_mut("paths").and_then(|p| p.as_object_mut()) else { return };
    let responses = paths
        .values_mut()
        .filter_map(|item| item.as_object_mut())
        .flat_map(|item| item.values_mut())
        .filter_map(|op| op.get_mut("responses").and_then(|r| r.as_object_mut()));
    for response in responses.flat_map(|r| r.values_mut()) {
        let Some(links) = response.get_mut("links").and_then(|l| l.as_object_mut()) else { continue };
        for link in links.values_mut().filter_map(|l| l.as_object_mut()) {
            for (snake, camel) in
                [("operation_id", "operationId"), ("operation_ref", "operationRef"), ("request_body", "requestBody")]
            {
                if let Some(v) = link.remove(snake) {
                    link.insert(camel.to_string(), v);
                }
            }
        }
    }
}

/// The document as pretty JSON with a trailing newline (the committed file's form).
pub fn document_json() -> String {
    let mut s = serde_json::to_value(ApiDoc::openapi())
        .and_then(|mut doc| {
            fix_link_fields(&mut doc);
            serde_json::to_string_pretty(&doc)
        })
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}

/// This API's OpenAPI document (the same as `api/openapi.json`).
#[utoipa::path(get, path = "/v1/openapi.json", tag = "system", responses((status = 200, description = "OpenAPI 3.1 document", body = Object)))]
pub async fn openapi_json() -> Response {
    ([(CONTENT_TYPE, "application/json")], document_json()).into_response()
}
