//! HTTP handlers for the viewer, thumbnails, subgraphs and localisation. They see the
//! service only through [`SessionGraphs`], so they do not depend on how sessions are kept;
//! [`viewer_router`] mounts them all for one implementation.

use std::collections::HashMap;
use std::future::Future;
use std::sync::Arc;

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::header::{CACHE_CONTROL, CONTENT_TYPE};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use thiserror::Error;

use crate::graph::localize::{localize, Localization, LocalizeError};
use crate::graph::mapper::Mapper;
use crate::graph::scene_graph::GraphExport;
use crate::graph::subgraph::{subgraph, SubgraphError, SubgraphSeed};
use crate::pipeline::Detection;
use crate::service::ServiceError;
use crate::viewer::lod::{lod_page, LodGraph, LodQuery};
use crate::viewer::streamed::streamed_response;
use crate::viewer::{viewer_html, APP_JS};

pub const APP_JS_PATH: &str = "/v1/viewer/app.js";
/// Localisation answers at most this many places, whatever `k` asks.
pub const MAX_LOCALIZE_K: usize = 100;
const DEFAULT_LOCALIZE_K: usize = 5;

/// A query image for [`SessionGraphs::embed_query`]: encoded PNG/JPEG bytes and boxes in
/// original pixels (validated by the implementation as frames are).
pub struct QueryImage {
    pub image: Vec<u8>,
    pub detections: Vec<Detection>,
}

/// The model's vectors for a [`QueryImage`].
pub struct QueryVectors {
    pub place: Vec<f32>,
    /// One per query box, in order.
    pub objects: Vec<Vec<f32>>,
}

/// What the routes need from the service.
pub trait SessionGraphs: Send + Sync + 'static {
    /// Runs `f` on the session's current graph; [`ViewerError::SessionNotFound`] when there
    /// is no such session, the service's own error when it has one but cannot serve it (a
    /// damaged session is `session_corrupt`, as on every other route). Implementations hold
    /// their session lock only for the call.
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Result<R, ViewerError>;

    /// The stored JPEG preview of a frame of the session; None when the session has no such
    /// frame or the frame has no preview. May read the store.
    fn thumbnail(
        &self,
        session: &str,
        frame_id: &str,
    ) -> impl Future<Output = Result<Option<Vec<u8>>, ViewerError>> + Send;

    /// Runs the session's model on a query image without adding it to the graph.
    fn embed_query(
        &self,
        session: &str,
        query: QueryImage,
    ) -> impl Future<Output = Result<QueryVectors, ViewerError>> + Send;
}

#[derive(Debug, Error)]
pub enum ViewerError {
    #[error("session {0:?} not found")]
    SessionNotFound(String),
    #[error("no thumbnail for frame {frame_id:?} in session {session:?}")]
    ThumbnailNotFound { session: String, frame_id: String },
    #[error(transparent)]
    Subgraph(#[from] SubgraphError),
    #[error("localisation failed: {0}")]
    Localize(#[from] LocalizeError),
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// An error of the service itself (e.g. from the model), answered as the service
    /// answers it everywhere.
    #[error(transparent)]
    Service(#[from] ServiceError),
}

fn mapper_of<G: SessionGraphs, R>(graphs: &G, session: &str, f: impl FnOnce(&Mapper) -> R) -> Result<R, ViewerError> {
    graphs.with_mapper(session, f)
}

/// `GET /v1/sessions/{id}/view`: the viewer page.
pub async fn view_page<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path(id): Path<String>,
) -> Result<Html<String>, ViewerError> {
    mapper_of(&*graphs, &id, |_| ())?;
    Ok(Html(viewer_html(&id)))
}

/// `GET /v1/viewer/app.js`: the viewer script.
pub async fn app_js() -> Response {
    ([(CONTENT_TYPE, "text/javascript; charset=utf-8"), (CACHE_CONTROL, "no-cache")], APP_JS).into_response()
}

/// `GET /v1/sessions/{id}/view/graph.json`: node-link JSON plus place image sizes,
/// streamed from a copy of the graph like `/graph` (the copy is taken on a blocking thread,
/// under the session lock only while copying).
pub async fn view_graph<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path(id): Path<String>,
) -> Result<Response, ViewerError> {
    let export = tokio::task::spawn_blocking(move || graphs.with_mapper(&id, GraphExport::of))
        .await
        .map_err(|e| ServiceError::Internal(format!("copying the graph for the viewer: {e}")))??;
    Ok(streamed_response("application/json", move |w| export.write_viewer_graph(w)))
}

/// `GET /v1/sessions/{id}/view/lod.json?offset=&limit=`: the graph a page of ranked place
/// edges at a time, for drawing large graphs ([`crate::viewer::lod`]).
pub async fn view_lod<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path(id): Path<String>,
    query: Result<Query<LodQuery>, QueryRejection>,
) -> Result<Json<LodGraph>, ViewerError> {
    let Query(q) = query.map_err(|e| ViewerError::InvalidRequest(e.body_text()))?;
    let (offset, limit) = q.page().map_err(ViewerError::InvalidRequest)?;
    // On the blocking pool: a large graph's page takes a while, under the session's lock.
    tokio::task::spawn_blocking(move || graphs.with_mapper(&id, |m| lod_page(m, offset, limit)))
        .await
        .map_err(|e| ServiceError::Internal(format!("level-of-detail task failed: {e}")))?
        .map(Json)
}

/// `GET /v1/sessions/{id}/frames/{frame_id}/thumbnail`: the frame's JPEG preview.
pub async fn thumbnail<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path((id, frame_id)): Path<(String, String)>,
) -> Result<Response, ViewerError> {
    mapper_of(&*graphs, &id, |_| ())?;
    let jpeg =
        graphs.thumbnail(&id, &frame_id).await?.ok_or(ViewerError::ThumbnailNotFound { session: id, frame_id })?;
    // A frame's image never changes once accepted.
    Ok((
        [(CONTENT_TYPE, "image/jpeg"), (CACHE_CONTROL, "private, max-age=86400, immutable")],
        axum::body::Bytes::from(jpeg),
    )
        .into_response())
}

#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SubgraphFormat {
    #[default]
    Json,
    /// hloc / COLMAP `pairs.txt` of the subgraph's place-place edges.
    Pairs,
}

#[derive(Debug, Deserialize)]
pub struct SubgraphQuery {
    /// A frame id, `frame:<frame id>` or `object:<id>` (a bare number that is no frame id
    /// means an object).
    pub node: Option<String>,
    /// The seed as a frame id (instead of `node`).
    pub frame: Option<String>,
    /// The seed as an object id (instead of `node`).
    pub object: Option<usize>,
    /// Edges from the seed; default 1.
    pub hops: Option<usize>,
    pub format: Option<SubgraphFormat>,
}

fn seed_of(q: &SubgraphQuery, mapper: &Mapper) -> Result<SubgraphSeed, ViewerError> {
    match (&q.node, &q.frame, q.object) {
        (Some(node), None, None) => Ok(SubgraphSeed::parse(node, mapper)?),
        (None, Some(frame_id), None) => Ok(SubgraphSeed::Place { frame_id: frame_id.clone() }),
        (None, None, Some(object_id)) => Ok(SubgraphSeed::Object { object_id }),
        _ => Err(ViewerError::InvalidRequest("give exactly one of node, frame or object".into())),
    }
}

/// `GET /v1/sessions/{id}/subgraph?node=..&hops=k[&format=pairs]`: the places and objects
/// within k hops of a node.
pub async fn subgraph_route<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path(id): Path<String>,
    query: Result<Query<SubgraphQuery>, QueryRejection>,
) -> Result<Response, ViewerError> {
    let Query(q) = query.map_err(|e| ViewerError::InvalidRequest(e.body_text()))?;
    let hops = q.hops.unwrap_or(1);
    let sub = mapper_of(&*graphs, &id, |m| seed_of(&q, m).and_then(|seed| Ok(subgraph(m, &seed, hops)?)))??;
    Ok(match q.format.unwrap_or_default() {
        SubgraphFormat::Json => Json(sub).into_response(),
        SubgraphFormat::Pairs => {
            ([(CONTENT_TYPE, "text/plain; charset=utf-8")], sub.pairs_txt(&HashMap::new())).into_response()
        }
    })
}

/// Body of `POST /v1/sessions/{id}/localize`.
#[derive(Debug, Deserialize)]
pub struct LocalizeRequest {
    /// PNG or JPEG, base64.
    pub image_base64: String,
    /// Boxes in original pixels, as for frames.
    #[serde(default)]
    pub detections: Vec<Detection>,
    /// Places to return; default 5, at most [`MAX_LOCALIZE_K`].
    #[serde(default, deserialize_with = "crate::pipeline::whole_number::option")]
    pub k: Option<usize>,
}

/// `POST /v1/sessions/{id}/localize`: the k most similar places and, per query box, the
/// object the mapper's assignment would pair it with. The session is not changed.
pub async fn localize_route<G: SessionGraphs>(
    State(graphs): State<Arc<G>>,
    Path(id): Path<String>,
    body: Result<Json<LocalizeRequest>, JsonRejection>,
) -> Result<Json<Localization>, ViewerError> {
    use base64::Engine as _;
    mapper_of(&*graphs, &id, |_| ())?;
    let Json(req) = body.map_err(|e| ViewerError::InvalidRequest(e.body_text()))?;
    let k = req.k.unwrap_or(DEFAULT_LOCALIZE_K);
    if k == 0 || k > MAX_LOCALIZE_K {
        return Err(ViewerError::InvalidRequest(format!("k must be between 1 and {MAX_LOCALIZE_K}, got {k}")));
    }
    let image = base64::engine::general_purpose::STANDARD
        .decode(req.image_base64.trim())
        .map_err(|e| ViewerError::InvalidRequest(format!("image_base64 is not valid base64: {e}")))?;
    let vectors = graphs.embed_query(&id, QueryImage { image, detections: req.detections }).await?;
    let found = mapper_of(&*graphs, &id, |m| localize(m, &vectors.place, &vectors.objects, k))??;
    Ok(Json(found))
}

/// All the routes above, for `.merge()` into the service's router. Generic over the outer
/// router's state `S`, so it can be merged before the service's own `.with_state(..)` (and
/// so sit under its route layers) or after it (`S = ()`).
pub fn viewer_router<G: SessionGraphs, S: Clone + Send + Sync + 'static>(graphs: Arc<G>) -> Router<S> {
    Router::new()
        .route(APP_JS_PATH, get(app_js))
        .route("/v1/sessions/{id}/view", get(view_page::<G>))
        .route("/v1/sessions/{id}/view/graph.json", get(view_graph::<G>))
        .route("/v1/sessions/{id}/view/lod.json", get(view_lod::<G>))
        .route("/v1/sessions/{id}/frames/{frame_id}/thumbnail", get(thumbnail::<G>))
        .route("/v1/sessions/{id}/subgraph", get(subgraph_route::<G>))
        .route("/v1/sessions/{id}/localize", post(localize_route::<G>))
        .with_state(graphs)
}
