//! The web viewer of a session's graph: one HTML page and one script, embedded in the
//! binary (no CDN, no build step), plus the JSON, thumbnail, subgraph and localisation
//! routes it and other clients use.
//!
//! - [`routes`]: axum handlers over any [`routes::SessionGraphs`], and [`routes::viewer_router`].
//! - [`lod`]: the level-of-detail route for large graphs (place edges ranked, in pages).
//!
//! The server implements [`routes::SessionGraphs`] over its sessions
//! (`server/viewer_backend.rs`) and maps [`routes::ViewerError`] to responses with every
//! other error (`server/error.rs`); this module imports nothing from the server.

pub mod lod;
pub mod routes;

use serde_json::{json, Value};

use crate::graph::mapper::Mapper;
use crate::graph::scene_graph::node_link_json;

const INDEX_HTML: &str = include_str!("../../assets/viewer/index.html");
/// The viewer script, served at [`routes::APP_JS_PATH`].
pub const APP_JS: &str = include_str!("../../assets/viewer/app.js");

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;").replace('\'', "&#39;")
}

/// The viewer page for one session; the script reads the id from `<body data-session>`.
pub fn viewer_html(session_id: &str) -> String {
    INDEX_HTML.replace("{{SESSION_ID}}", &html_escape(session_id))
}

/// Node-link JSON (as `/graph?format=node-link`) with each place's original `image_size`,
/// which the viewer needs to draw boxes (kept in original pixels) over a thumbnail.
pub fn viewer_graph_json(mapper: &Mapper) -> Value {
    let mut graph = node_link_json(mapper);
    let places = mapper.places();
    if let Some(nodes) = graph.get_mut("nodes").and_then(Value::as_array_mut) {
        for node in nodes.iter_mut().filter(|n| n["type"] == "place") {
            if let Some(place) = node["index"].as_u64().and_then(|i| places.get(i as usize)) {
                node["image_size"] = json!([place.image_size.0, place.image_size.1]);
            }
        }
    }
    graph
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{FrameInput, MapperConfig};

    #[test]
    fn page_carries_the_escaped_session_id_and_loads_the_script() {
        let html = viewer_html("a\"<b>");
        assert!(html.contains("data-session=\"a&quot;&lt;b&gt;\""));
        assert!(html.contains(routes::APP_JS_PATH));
        assert!(!html.contains("{{"));
    }

    #[test]
    fn graph_json_adds_image_sizes_to_places() {
        let mut m = Mapper::new(MapperConfig::default());
        m.update(FrameInput { frame_id: "1".into(), place: vec![1.0], detections: vec![], image_size: (256, 192) })
            .unwrap();
        let g = viewer_graph_json(&m);
        assert_eq!(g["nodes"][0]["image_size"], json!([256, 192]));
        assert_eq!(g["links"], node_link_json(&m)["links"]);
    }
}
