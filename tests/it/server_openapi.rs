//! `api/openapi.json` is the document generated from the code. This test regenerates it and
//! fails when the committed file differs; `UPDATE_OPENAPI=1 cargo test --test it server_openapi::`
//! rewrites the file instead.

use std::path::PathBuf;

use msg_server::server::openapi::document_json;

#[test]
fn committed_openapi_document_is_current() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("api/openapi.json");
    let generated = document_json();
    if std::env::var_os("UPDATE_OPENAPI").is_some_and(|v| v != "0") {
        std::fs::write(&path, &generated).expect("write api/openapi.json");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is stale (or missing): run `UPDATE_OPENAPI=1 cargo test --test it server_openapi::` and commit the result",
        path.display()
    );
}

#[test]
fn every_route_is_documented() {
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let paths = doc["paths"].as_object().expect("paths");
    for (path, method) in [
        ("/health", "get"),
        ("/ready", "get"),
        ("/info", "get"),
        ("/metrics", "get"),
        ("/v1/openapi.json", "get"),
        ("/v1/sessions", "post"),
        ("/v1/sessions", "get"),
        ("/v1/sessions/{id}", "get"),
        ("/v1/sessions/{id}", "delete"),
        ("/v1/sessions/{id}/frames", "post"),
        ("/v1/sessions/{id}/stream", "post"),
        ("/v1/sessions/{id}/events", "get"),
        ("/v1/sessions/{id}/ws", "get"),
        ("/v1/sessions/{id}/graph", "get"),
        ("/v1/sessions/{id}/view", "get"),
        ("/v1/viewer/app.js", "get"),
        ("/v1/sessions/{id}/view/graph.json", "get"),
        ("/v1/sessions/{id}/frames/{frame_id}/thumbnail", "get"),
        ("/v1/sessions/{id}/subgraph", "get"),
        ("/v1/sessions/{id}/localize", "post"),
    ] {
        assert!(
            paths.get(path).and_then(|p| p.get(method)).is_some(),
            "{method} {path} missing from the OpenAPI document"
        );
    }
    assert!(doc["components"]["schemas"]["ErrorBody"].is_object());
}
