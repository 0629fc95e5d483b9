//! OpenAPI descriptions of the viewer routes (`src/viewer/routes.rs`); the document is the
//! server's, so they live here. The handlers are generic over the graph
//! source, which utoipa's path macro cannot annotate, so each route is described here on a
//! body-less function of the same name.
#![allow(dead_code)]

/// The viewer page: place nodes (thumbnails) and object nodes, live while frames stream in.
#[utoipa::path(get, path = "/v1/sessions/{id}/view", tag = "viewer",
    params(("id" = String, Path, description = "Session id"),
           ("object" = Option<usize>, Query, description = "Show only this object and its places"),
           ("live" = Option<u8>, Query, description = "0 turns live updates off")),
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
    responses((status = 200, description = "Node-link JSON with image sizes", content_type = "application/json"),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody)))]
pub fn view_graph() {}

/// Level of detail for large graphs: every node and place-object link, and the place-place
/// edges a page at a time in one ranked order (each place's strongest edges first, then by
/// similarity), so a viewer can draw a bounded first picture and add edges after.
#[utoipa::path(get, path = "/v1/sessions/{id}/view/lod.json", tag = "viewer",
    params(("id" = String, Path, description = "Session id"),
           ("offset" = Option<usize>, Query, description = "Place edges to skip in the ranked order; 0 (default) also answers `nodes` and the place-object links"),
           ("limit" = Option<usize>, Query, description = "Place edges in this page; default 20000, at most 200000")),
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
           ("node" = Option<String>, Query, description = "A frame id, `frame:<id>` or `object:<n>`"),
           ("frame" = Option<String>, Query, description = "Seed frame id"),
           ("object" = Option<usize>, Query, description = "Seed object id"),
           ("hops" = Option<usize>, Query, description = "Hops over place-place and place-object edges"),
           ("format" = Option<String>, Query, description = "`json` (default) or `pairs` (hloc/COLMAP pairs.txt)")),
    responses((status = 200, description = "Subgraph JSON, or pairs text"),
              (status = 400, description = "No or bad seed", body = crate::server::dto::ErrorBody),
              (status = 404, description = "Unknown session or node", body = crate::server::dto::ErrorBody)))]
pub fn subgraph() {}

/// Localise an image: the k most similar places and, per query box, the object the
/// mapper's assignment would match it with. The session is not changed.
#[utoipa::path(post, path = "/v1/sessions/{id}/localize", tag = "viewer",
    params(("id" = String, Path, description = "Session id")),
    request_body(content_type = "application/json", description = "`{\"image_base64\": ..., \"detections\"?: [{\"bbox\": [x1,y1,x2,y2]}], \"k\"?: 5}`"),
    responses((status = 200, description = "Ranked places and matched objects", content_type = "application/json"),
              (status = 400, description = "Bad image or body", body = crate::server::dto::ErrorBody),
              (status = 404, description = "Unknown session", body = crate::server::dto::ErrorBody),
              (status = 422, description = "Bad boxes", body = crate::server::dto::ErrorBody),
              (status = 429, description = "Queue full", body = crate::server::dto::ErrorBody)))]
pub fn localize() {}
