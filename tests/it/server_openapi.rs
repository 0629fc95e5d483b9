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

/// Every link names an operation of the document and only parameters that operation has:
/// a stateful run (Schemathesis, tests/schemathesis) follows these to reach the session
/// routes, and a link it cannot resolve is an error there.
#[test]
fn links_name_operations_and_their_parameters() {
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let mut operations = std::collections::BTreeMap::new();
    for item in doc["paths"].as_object().expect("paths").values() {
        for op in item.as_object().expect("path item").values() {
            let names: Vec<String> = op["parameters"]
                .as_array()
                .map(|ps| ps.iter().map(|p| p["name"].as_str().expect("name").to_string()).collect())
                .unwrap_or_default();
            operations.insert(op["operationId"].as_str().expect("operationId").to_string(), names);
        }
    }
    let mut links = 0;
    for item in doc["paths"].as_object().expect("paths").values() {
        for op in item.as_object().expect("path item").values() {
            for response in op["responses"].as_object().expect("responses").values() {
                for (name, link) in response["links"].as_object().into_iter().flatten() {
                    let target = link["operationId"].as_str().unwrap_or_else(|| panic!("link {name}: no operationId"));
                    let params = operations.get(target).unwrap_or_else(|| panic!("link {name}: no operation {target}"));
                    for param in link["parameters"].as_object().expect("parameters").keys() {
                        assert!(params.contains(param), "link {name}: {target} has no parameter {param}");
                    }
                    links += 1;
                }
            }
        }
    }
    assert!(links > 0, "the document has no links");
}

/// A created session links to every operation on it, so a stateful run reaches them all.
#[test]
fn a_created_session_links_to_every_session_route() {
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let links = doc["paths"]["/v1/sessions"]["post"]["responses"]["201"]["links"].as_object().expect("links");
    let linked: Vec<&str> = links.values().filter_map(|l| l["operationId"].as_str()).collect();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        // Routes of one session: the id is their only path parameter (a thumbnail also
        // needs a frame id, which the frames response links to).
        if !path.starts_with("/v1/sessions/{id}") || path.matches('{').count() != 1 {
            continue;
        }
        for op in item.as_object().expect("path item").values() {
            let id = op["operationId"].as_str().expect("operationId");
            assert!(linked.contains(&id), "POST /v1/sessions 201 has no link to {id} ({path})");
        }
    }
}

/// The character class of the frame-id `pattern`, read back from the document, refuses
/// exactly the Basic Multilingual Plane characters `check_frame_id` refuses.
#[test]
fn frame_id_pattern_is_the_frame_id_rule() {
    use msg_server::graph::frame_id::check_frame_id;
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let pattern =
        doc["components"]["schemas"]["FrameIn"]["properties"]["frame_id"]["pattern"].as_str().expect("pattern");
    let class = pattern.strip_prefix("^[^").and_then(|p| p.strip_suffix("]+$")).expect("^[^...]+$");
    let code = |s: &str| u32::from_str_radix(s.strip_prefix("\\u").expect("\\uXXXX"), 16).expect("hex");
    let mut refused = Vec::new();
    let mut rest = class;
    while !rest.is_empty() {
        let start = code(&rest[..6]);
        rest = &rest[6..];
        let end = match rest.strip_prefix('-') {
            Some(r) => {
                rest = &r[6..];
                code(&r[..6])
            }
            None => start,
        };
        refused.push(start..=end);
    }
    for c in (0..=0xFFFFu32).filter_map(char::from_u32) {
        let in_class = refused.iter().any(|r| r.contains(&(c as u32)));
        let rule_refuses = check_frame_id(c.encode_utf8(&mut [0; 4])).is_err();
        assert_eq!(in_class, rule_refuses, "U+{:04X}: pattern and rule disagree", c as u32);
    }
}

/// Session settings as the document states them: the body is optional (absent: 201) but,
/// when sent, JSON (white space alone or `null`: 400); a session at each threshold bound is
/// created, one just outside is refused with 422.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_settings_are_the_documented_ones() {
    use crate::server_harness::{Options, TestServer};
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let server = TestServer::start(Options::tiny()).await;
    assert_eq!(doc["paths"]["/v1/sessions"]["post"]["requestBody"]["required"], false);
    for (body, status) in [("", 201), (" ", 400), ("\n", 400), ("null", 400)] {
        let r = server
            .http
            .post(server.url("/v1/sessions"))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .expect("request");
        assert_eq!(r.status().as_u16(), status, "body {body:?}");
    }
    for field in ["pp_threshold", "object_threshold"] {
        let schema = &doc["components"]["schemas"]["CreateSession"]["properties"][field];
        let (lo, hi) = (schema["minimum"].as_f64().expect("minimum"), schema["maximum"].as_f64().expect("maximum"));
        for (value, status) in [(lo, 201), (hi, 201), (lo - 1e-3, 422), (hi + 1e-3, 422)] {
            let r = server
                .http
                .post(server.url("/v1/sessions"))
                .json(&serde_json::json!({ field: value }))
                .send()
                .await
                .expect("request");
            assert_eq!(r.status().as_u16(), status, "{field} = {value}");
        }
    }
    server.stop().await;
}

/// `38.0` is an integer to JSON Schema, so a box's `label` and localisation's `k` take it
/// (and the results carry it as 38); `38.5` is no integer and is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn whole_numbers_are_integers() {
    use crate::server_harness::{expect_error, synthetic_frame, Options, TestServer};
    let server = TestServer::start(Options::tiny()).await;
    let session = server.create_session(serde_json::json!({})).await;
    let mut frame = synthetic_frame("a", 1, 1);
    frame.detections[0]["label"] = serde_json::json!(38.0);
    let r = server.post_frames_json(&session, &[frame.clone()]).await;
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.expect("json");
    assert_eq!(body["frames"][0]["detections"][0]["label"], 38);
    frame.frame_id = "b".into();
    frame.detections[0]["label"] = serde_json::json!(38.5);
    expect_error(server.post_frames_json(&session, &[frame.clone()]).await, 400, "invalid_request").await;

    let localize = |k: serde_json::Value| {
        let mut query = frame.to_json();
        query["k"] = k;
        query["detections"][0]["label"] = serde_json::json!(2.0);
        server.http.post(server.url(&format!("/v1/sessions/{session}/localize"))).json(&query).send()
    };
    let r = localize(serde_json::json!(1.0)).await.expect("localize");
    assert_eq!(r.status(), 200);
    let found: serde_json::Value = r.json().await.expect("json");
    assert_eq!(found["places"].as_array().map(Vec::len), Some(1));
    expect_error(localize(serde_json::json!(1.5)).await.expect("localize"), 400, "invalid_request").await;
    server.stop().await;
}

/// The viewer's level-of-detail page size: the document's `maximum` is the server's (at it
/// 200, one over 400).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lod_page_limit_is_the_documented_one() {
    use crate::server_harness::{Options, TestServer};
    let doc: serde_json::Value = serde_json::from_str(&document_json()).expect("valid JSON");
    let params = doc["paths"]["/v1/sessions/{id}/view/lod.json"]["get"]["parameters"].as_array().expect("parameters");
    let limit = params.iter().find(|p| p["name"] == "limit").expect("limit parameter");
    let max = limit["schema"]["maximum"].as_u64().expect("maximum");
    let server = TestServer::start(Options::tiny()).await;
    let session = server.create_session(serde_json::json!({})).await;
    for (value, status) in [(max, 200), (max + 1, 400)] {
        let url = server.url(&format!("/v1/sessions/{session}/view/lod.json?limit={value}"));
        let r = server.http.get(url).send().await.expect("request");
        assert_eq!(r.status().as_u16(), status, "limit = {value}");
    }
    server.stop().await;
}
