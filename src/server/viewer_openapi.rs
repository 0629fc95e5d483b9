//! OpenAPI descriptions of the viewer routes (`src/viewer/routes.rs`); the document is the
//! server's, so they live here. The handlers are generic over the graph
//! source, which utoipa's path macro cannot annotate, so each route is described here on a
//! body-less function of the same name, and the bodies and queries they read on types
//! that only describe them.
#![allow(dead_code)]

use utoipa::ToSchema;

use crate::server::dto::DetectionIn;

/// Body of `POST /v1/sessions/{id}/localize` (`viewer::routes::LocalizeRequest`).
#[derive(serde::Deserialize, ToSchema)]
pub struct LocalizeBody {
    #[schema(schema_with = crate::server::dto::image_base64_schema)]
    image_base64: String,
    /// Boxes in original pixels, as for frames (422 when one is not inside the image).
    #[serde(default)]
    detections: Vec<DetectionIn>,
    /// Places to return (default 5).
    #[schema(minimum = 1, maximum = 100)]
    k: Option<u64>,
}

/// The seed of a subgraph: exactly one of `node`, `frame` or `object` (400 otherwise).
#[derive(serde::Deserialize, ToSchema)]
#[serde(untagged)]
pub enum SubgraphSeedQuery {
    Node(SeedNode),
    Frame(SeedFrame),
    Object(SeedObject),
}

#[derive(serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SeedNode {
    /// A frame id, `frame:<id>` or `object:<n>`.
    node: String,
}

#[derive(serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SeedFrame {
    /// Seed frame id.
    frame: String,
}

#[derive(serde::Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SeedObject {
    /// Seed object id.
    #[schema(maximum = 18446744073709551615usize)]
    object: u64,
}

/// `json` (default) or `pairs` (hloc/COLMAP pairs.txt).
#[derive(serde::Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum SubgraphFormat {
    Json,
    Pairs,
}

/// The viewer page: place nodes (thumbnails) and object nodes, live while frames stream in.
/// Its query (`object`, `live=0`) is read by the page's script; the server ignores it.
#[utoipa::path(get, path = "/v1/sessions/{id}/view", tag = "viewer",
    params(("id" = String, Path, description = "Session id"),
           ("object" = Option<String>, Query, description = "Show only this object (an object id) and its places"),
           ("live" = Option<String>, Query, description = "`0` turns live updates off")),
    responses((status = 200, description = "HTML page", content_type = "text/html"),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody)))]
pub fn view_page() {}

/// The viewer's script (embedded in the binary).
#[utoipa::path(get, path = "/v1/viewer/app.js", tag = "viewer",
    responses((status = 200, description = "JavaScript", content_type = "text/javascript")))]
pub fn app_js() {}

/// Node-link JSON of the graph plus each place's image size, as the viewer draws it.
#[utoipa::path(get, path = "/v1/sessions/{id}/view/graph.json", tag = "viewer",
    params(("id" = String, Path, description = "Session id")),
    responses((status = 200, description = "Node-link JSON with image sizes", body = Object),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody)))]
pub fn view_graph() {}

/// Level of detail for large graphs: every node and place-object link, and the place-place
/// edges a page at a time in one ranked order (each place's strongest edges first, then by
/// similarity), so a viewer can draw a bounded first picture and add edges after.
#[utoipa::path(get, path = "/v1/sessions/{id}/view/lod.json", tag = "viewer",
    params(("id" = String, Path, description = "Session id"),
           ("offset" = Option<usize>, Query, maximum = 18446744073709551615usize, description = "Place edges to skip in the ranked order; 0 (default) also answers `nodes` and the place-object links"),
           ("limit" = Option<usize>, Query, maximum = 200000, description = "Place edges in this page; default 20000, at most 200000 (`viewer::lod::MAX_LOD_EDGES`)")),
    responses((status = 200, description = "Node-link JSON (`nodes` on the first page only) plus `lod`: `{place_edges, offset, returned, next_offset}` (`next_offset` null after the last page)", content_type = "application/json"),
              (status = 400, description = "Bad offset or limit", body = crate::server::dto::ErrorBody),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody)))]
pub fn view_lod() {}

/// A frame's JPEG thumbnail (stored with the frame, so it survives a restart).
#[utoipa::path(get, path = "/v1/sessions/{id}/frames/{frame_id}/thumbnail", tag = "viewer",
    params(("id" = String, Path, description = "Session id"), ("frame_id" = String, Path, description = "Frame id")),
    responses((status = 200, description = "JPEG", content_type = "image/jpeg"),
              (status = 404, description = "Unknown session or frame", body = crate::server::dto::ErrorBody)))]
pub fn thumbnail() {}

/// The places and objects within `hops` of a node, with image ids for a reconstruction tool.
#[utoipa::path(get, path = "/v1/sessions/{id}/subgraph", tag = "viewer",
    params(("id" = String, Path, description = "Session id"),
           ("seed" = SubgraphSeedQuery, Query, style = Form, explode, description = "Exactly one of `node`, `frame` or `object`"),
           ("hops" = Option<u64>, Query, maximum = 18446744073709551615usize, description = "Hops over place-place and place-object edges (default 1)"),
           ("format" = Option<SubgraphFormat>, Query)),
    responses((status = 200, description = "Subgraph JSON, or pairs text", content(
                  (crate::graph::subgraph::Subgraph = "application/json"),
                  (String = "text/plain"),
              )),
              (status = 400, description = "No or bad seed", body = crate::server::dto::ErrorBody),
              (status = 404, description = "Unknown session or node", body = crate::server::dto::ErrorBody)))]
pub fn subgraph() {}

/// Localise an image: the k most similar places and, per query box, the object the
/// mapper's assignment would match it with. The session is not changed.
#[utoipa::path(post, path = "/v1/sessions/{id}/localize", tag = "viewer",
    params(("id" = String, Path, description = "Session id")),
    request_body(content = LocalizeBody, content_type = "application/json"),
    responses((status = 200, description = "Ranked places and matched objects", body = crate::graph::localize::Localization),
              (status = 400, description = "Bad image or body", body = crate::server::dto::ErrorBody),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody),
              (status = 422, description = "Bad boxes", body = crate::server::dto::ErrorBody),
              (status = 429, description = "Queue full", body = crate::server::dto::ErrorBody),
              (status = 503, description = "Model not ready", body = crate::server::dto::ErrorBody)))]
pub fn localize() {}
