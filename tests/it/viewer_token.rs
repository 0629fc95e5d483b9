//! Issue 12 item 9: the web viewer works on a server with `--api-key`. A browser cannot
//! add headers to a page load, an EventSource or an <img>, so `POST /v1/viewer-token`
//! (with the key) mints a short-lived token; `?token=` on the viewer URL swaps it for an
//! HttpOnly cookie (redirecting the token out of the address bar), and the cookie opens the
//! viewer's read routes only. No route but the probes (/health, /ready) is open without key or token.

use std::time::Duration;

use msg_server::server::auth::ApiKey;
use serde_json::{json, Value};

use crate::server_harness::{expect_error, synthetic_frame, Options, TestServer};

const KEY: &str = "s3cret-key";

async fn server(key: ApiKey) -> TestServer {
    let mut opts = Options::tiny();
    opts.server.api_key = Some(key);
    TestServer::start(opts).await
}

/// A client that neither follows redirects nor keeps cookies: each step is explicit.
fn browser() -> reqwest::Client {
    reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap()
}

async fn session_with_a_frame(srv: &TestServer) -> String {
    let r = srv.http.post(srv.url("/v1/sessions")).bearer_auth(KEY).json(&json!({})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let body = json!({ "frames": [synthetic_frame("f1", 1, 2).to_json()] });
    let r =
        srv.http.post(srv.url(&format!("/v1/sessions/{id}/frames"))).bearer_auth(KEY).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    id
}

async fn mint(srv: &TestServer, session: &str) -> Value {
    let r =
        srv.http.post(srv.url(&format!("/v1/viewer-token?session={session}"))).bearer_auth(KEY).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json().await.unwrap()
}

#[tokio::test]
async fn a_token_opens_the_viewer_and_nothing_else() {
    let srv = server(ApiKey::new(KEY)).await;
    let id = session_with_a_frame(&srv).await;
    let b = browser();
    let view = format!("/v1/sessions/{id}/view");
    expect_error(b.get(srv.url(&view)).send().await.unwrap(), 401, "unauthorized").await;
    expect_error(b.post(srv.url("/v1/viewer-token")).send().await.unwrap(), 401, "unauthorized").await;

    let minted = mint(&srv, &id).await;
    let token = minted["token"].as_str().unwrap();
    let view_url = minted["view_url"].as_str().unwrap();
    assert_eq!(view_url, format!("{view}?token={token}"));
    assert!(minted["expires_at_ms"].as_u64().unwrap() > msg_server::service::session::now_ms());

    // The page swaps the token for a cookie and drops it from the address.
    let r = b.get(srv.url(&format!("{view}?live=0&token={token}"))).send().await.unwrap();
    assert_eq!(r.status(), 303);
    assert_eq!(r.headers()["location"], format!("{view}?live=0"));
    let set_cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(set_cookie.starts_with(&format!("msg_viewer={token};")), "{set_cookie}");
    for attr in ["HttpOnly", "SameSite=Strict", "Path=/", "Max-Age="] {
        assert!(set_cookie.contains(attr), "{attr} in {set_cookie}");
    }
    let cookie = format!("msg_viewer={token}");

    // What the page loads, with the cookie alone (as a browser sends it).
    for path in [
        view.clone(),
        format!("{view}/graph.json"),
        format!("/v1/sessions/{id}/frames/f1/thumbnail"),
        "/v1/viewer/app.js".to_string(),
    ] {
        let r = b.get(srv.url(&path)).header("cookie", &cookie).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    let events = b.get(srv.url(&format!("/v1/sessions/{id}/events"))).header("cookie", &cookie).send().await.unwrap();
    assert_eq!(events.status(), 200);
    assert!(events.headers()["content-type"].to_str().unwrap().starts_with("text/event-stream"));
    drop(events);
    // A token in the query of a non-page read works once, and sets the cookie too.
    let r = b.get(srv.url(&format!("/v1/sessions/{id}/frames/f1/thumbnail?token={token}"))).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().contains_key("set-cookie"));

    // Everything else still needs the key.
    let closed = [
        ("GET", "/v1/sessions".to_string()),
        ("GET", format!("/v1/sessions/{id}")),
        ("GET", format!("/v1/sessions/{id}/graph")),
        ("GET", "/info".to_string()),
        ("GET", "/metrics".to_string()),
        ("POST", format!("/v1/sessions/{id}/frames")),
        ("POST", format!("/v1/sessions/{id}/localize")),
        ("DELETE", format!("/v1/sessions/{id}")),
        ("POST", "/v1/viewer-token".to_string()),
    ];
    for (method, path) in closed {
        let req = b.request(method.parse().unwrap(), srv.url(&path)).header("cookie", &cookie);
        let r = req.try_clone().unwrap().send().await.unwrap();
        assert_eq!(r.status(), 401, "{method} {path} with the cookie");
        let r = b.request(method.parse().unwrap(), srv.url(&format!("{path}?token={token}"))).send().await.unwrap();
        assert_eq!(r.status(), 401, "{method} {path} with ?token=");
    }
    assert_eq!(b.get(srv.url("/health")).send().await.unwrap().status(), 200);
    srv.stop().await;
}

#[tokio::test]
async fn forged_expired_or_foreign_tokens_are_refused_with_the_reason() {
    let srv = server(ApiKey::new(KEY).with_token_ttl(Duration::from_millis(200))).await;
    let id = session_with_a_frame(&srv).await;
    let token = mint(&srv, &id).await["token"].as_str().unwrap().to_string();
    let b = browser();
    let view = srv.url(&format!("/v1/sessions/{id}/view"));
    let graph = srv.url(&format!("/v1/sessions/{id}/view/graph.json"));
    assert_eq!(b.get(&graph).header("cookie", format!("msg_viewer={token}")).send().await.unwrap().status(), 200);

    let (foreign, _) = ApiKey::new("another key").tokens.mint(Duration::from_secs(60));
    let body = expect_error(b.get(format!("{view}?token={foreign}")).send().await.unwrap(), 401, "unauthorized").await;
    assert!(body["error"].as_str().unwrap().contains("not valid"), "{body}");
    let forged = format!("{}9", token);
    let r = b.get(&graph).header("cookie", format!("msg_viewer={forged}")).send().await.unwrap();
    expect_error(r, 401, "unauthorized").await;
    let r = b.get(&graph).header("cookie", "msg_viewer=garbage").send().await.unwrap();
    let body = expect_error(r, 401, "unauthorized").await;
    assert!(body["error"].as_str().unwrap().contains("malformed"), "{body}");

    tokio::time::sleep(Duration::from_millis(300)).await;
    let r = b.get(&graph).header("cookie", format!("msg_viewer={token}")).send().await.unwrap();
    let body = expect_error(r, 401, "unauthorized").await;
    assert!(body["error"].as_str().unwrap().contains("expired"), "{body}");
    srv.stop().await;
}

#[tokio::test]
async fn without_an_api_key_no_token_is_needed_or_minted() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    expect_error(srv.http.post(srv.url("/v1/viewer-token")).send().await.unwrap(), 404, "viewer_tokens_disabled").await;
    assert_eq!(srv.http.get(srv.url(&format!("/v1/sessions/{id}/view"))).send().await.unwrap().status(), 200);
    srv.stop().await;
}

#[tokio::test]
async fn a_token_for_an_unknown_session_is_404() {
    let srv = server(ApiKey::new(KEY)).await;
    let r = srv.http.post(srv.url("/v1/viewer-token?session=nope")).bearer_auth(KEY).send().await.unwrap();
    expect_error(r, 404, "session_not_found").await;
    srv.stop().await;
}
