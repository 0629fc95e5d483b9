//! The web viewer of a session's graph: one HTML page and one script, embedded in the
//! binary (no CDN, no build step), plus the JSON, thumbnail, subgraph and localisation
//! routes it and other clients use.
//!
//! - [`routes`]: axum handlers over any [`routes::SessionGraphs`], and [`routes::viewer_router`].
//! - [`streamed`]: response bodies written while they are sent (the graph exports here and
//!   in the server).
//! - [`lod`]: the level-of-detail route for large graphs (place edges ranked, in pages).
//!
//! The server implements [`routes::SessionGraphs`] over its sessions
//! (`server/viewer_backend.rs`) and maps [`routes::ViewerError`] to responses with every
//! other error (`server/error.rs`); this module imports nothing from the server.

pub mod lod;
pub mod routes;
pub mod streamed;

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_carries_the_escaped_session_id_and_loads_the_script() {
        let html = viewer_html("a\"<b>");
        assert!(html.contains("data-session=\"a&quot;&lt;b&gt;\""));
        assert!(html.contains(routes::APP_JS_PATH));
        assert!(!html.contains("{{"));
    }
}
