//! `GET /v1/sessions/{id}/graph`: the session's graph in one of the export formats,
//! streamed: the graph is copied under the session lock (milliseconds), then written from
//! the copy as fast as the client reads, in bounded memory (`viewer/streamed.rs`).

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::{Path, Query, State};
use axum::response::Response;

use crate::graph::mapper::Mapper;
use crate::graph::scene_graph::{GraphExport, ResultsExport};
use crate::server::dto::ErrorBody;
use crate::server::error::ApiError;
use crate::server::state::SharedState;
use crate::service::SessionEntry;
use crate::viewer::streamed::streamed_response;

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
    const JSON: &str = "application/json";
    Ok(match q.format.unwrap_or_default() {
        GraphFormat::Results => {
            let video_id = q.video_id.unwrap_or(id);
            let export = copy_graph(entry, move |m| ResultsExport::of(m, &video_id, q.pp_sim)).await?;
            streamed_response(JSON, move |w| export.write(w))
        }
        GraphFormat::NodeLink => {
            let export = copy_graph(entry, GraphExport::of).await?;
            streamed_response(JSON, move |w| export.write_node_link(w))
        }
        GraphFormat::Graphml => {
            let export = copy_graph(entry, GraphExport::of).await?;
            streamed_response("application/graphml+xml", move |w| export.write_graphml(w))
        }
        GraphFormat::Pairs => {
            let export = copy_graph(entry, GraphExport::of).await?;
            streamed_response("text/plain; charset=utf-8", move |w| export.write_pairs(&HashMap::new(), w))
        }
    })
}

/// `copy(mapper)` under the session lock, on a blocking thread: copying a big graph takes
/// milliseconds that an async worker should not spend.
async fn copy_graph<R: Send + 'static>(
    entry: Arc<SessionEntry>,
    copy: impl FnOnce(&Mapper) -> R + Send + 'static,
) -> Result<R, ApiError> {
    tokio::task::spawn_blocking(move || copy(entry.lock().session.mapper()))
        .await
        .map_err(|e| ApiError::Internal(format!("copying the graph for export: {e}")))
}
