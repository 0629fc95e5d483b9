//! `GET /v1/sessions/{id}/graph`: the session's graph in one of the export formats.

use std::collections::HashMap;

use axum::extract::{Path, Query, State};
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::graph::scene_graph::{graphml, node_link_json, pairs_txt, results_json};
use crate::server::dto::ErrorBody;
use crate::server::error::ApiError;
use crate::server::state::SharedState;

#[derive(Clone, Copy, Debug, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum GraphFormat {
    /// networkx node-link JSON (sparse edges with similarities).
    #[default]
    NodeLink,
    /// The published `results.json` (dense p-p matrix, detections per frame).
    Results,
    /// GraphML XML.
    Graphml,
    /// hloc/COLMAP image pairs, one `a b` line per place-place edge.
    Pairs,
}

#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct GraphQuery {
    /// Default `node-link`.
    pub format: Option<GraphFormat>,
    /// `video_id` written into `results` (default: the session id).
    pub video_id: Option<String>,
    /// Add the `pp-sim` similarity matrix to `results`.
    #[serde(default)]
    pub pp_sim: bool,
}

/// Export the graph.
#[utoipa::path(get, path = "/v1/sessions/{id}/graph", tag = "graph",
    params(("id" = String, Path, description = "Session id"), GraphQuery),
    responses(
        (status = 200, description = "The graph", content(
            (Object = "application/json"),
            (String = "application/graphml+xml"),
            (String = "text/plain"),
        )),
        (status = 400, description = "Unknown format", body = ErrorBody),
        (status = 404, body = ErrorBody),
    ))]
pub async fn get_graph(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    query: Result<Query<GraphQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let entry = state.service.session(&id)?;
    let Query(q) = query.map_err(|e| {
        ApiError::InvalidRequest(format!("{} (format: node-link, results, graphml or pairs)", e.body_text()))
    })?;
    // Exports are O(N^2) for `results`; the lock is held only while building the text.
    let live = entry.lock();
    let mapper = live.session.mapper();
    Ok(match q.format.unwrap_or_default() {
        GraphFormat::NodeLink => Json(node_link_json(mapper)).into_response(),
        GraphFormat::Results => {
            Json(results_json(mapper, q.video_id.as_deref().unwrap_or(&id), q.pp_sim)).into_response()
        }
        GraphFormat::Graphml => ([(CONTENT_TYPE, "application/graphml+xml")], graphml(mapper)).into_response(),
        GraphFormat::Pairs => {
            ([(CONTENT_TYPE, "text/plain; charset=utf-8")], pairs_txt(mapper, &HashMap::new())).into_response()
        }
    })
}
