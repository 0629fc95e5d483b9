//! Replicas on a shared store: a request for a session goes to the one replica holding its
//! lease. This middleware runs before the routes: a session this replica holds (or takes
//! over, its lease being free or expired) is served here; one a live replica holds is
//! passed to it (request and response streamed through unchanged), so every replica
//! answers for every session, with one graph behind it. A forwarded request is never
//! forwarded again: if ownership moved meanwhile, or the owner cannot be reached (it died
//! and its lease has not run out yet), the answer is 503 `session_owned_elsewhere` with a
//! Retry-After of the lease's remaining time, after which a retry takes the session over.
//!
//! WebSocket upgrades are not passed on: they are served by the owner only (503 elsewhere).

use std::sync::OnceLock;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderName, HeaderValue, Uri};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use hyper_util::client::legacy::connect::HttpConnector;
use hyper_util::client::legacy::Client;
use hyper_util::rt::TokioExecutor;

use crate::server::error::ApiError;
use crate::server::state::SharedState;
use crate::service::{Located, ServiceError};

/// Marks a request one replica passed to another.
pub const FORWARDED: HeaderName = HeaderName::from_static("x-msg-forwarded");
/// Time to connect to the owner before the request is answered 503.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);

/// Headers of one hop only (RFC 9110 7.6.1): not passed on.
const HOP_BY_HOP: [HeaderName; 6] = [
    header::CONNECTION,
    HeaderName::from_static("keep-alive"),
    header::TE,
    header::TRAILER,
    header::TRANSFER_ENCODING,
    header::UPGRADE,
];

fn client() -> &'static Client<HttpConnector, Body> {
    static CLIENT: OnceLock<Client<HttpConnector, Body>> = OnceLock::new();
    CLIENT.get_or_init(|| {
        let mut connector = HttpConnector::new();
        connector.set_connect_timeout(Some(CONNECT_TIMEOUT));
        connector.set_nodelay(true);
        Client::builder(TokioExecutor::new()).build(connector)
    })
}

/// The session id of a `/v1/sessions/{id}` or `/v1/sessions/{id}/...` path.
pub fn session_in_path(path: &str) -> Option<&str> {
    let id = path.strip_prefix("/v1/sessions/")?.split('/').next()?;
    (!id.is_empty()).then_some(id)
}

pub async fn route_to_owner(State(state): State<SharedState>, req: Request, next: Next) -> Response {
    let Some(id) = session_in_path(req.uri().path()).map(str::to_string) else { return next.run(req).await };
    if !state.service.is_shared() {
        return next.run(req).await;
    }
    let service = state.service.clone();
    let session = id.clone();
    let located = match tokio::task::spawn_blocking(move || service.locate(&session)).await {
        Ok(Ok(located)) => located,
        Ok(Err(e)) => return ApiError::Service(e).into_response(),
        Err(e) => return ApiError::Internal(format!("locating the session: {e}")).into_response(),
    };
    let (owner_url, expires_in_ms) = match located {
        Located::Local | Located::Missing => return next.run(req).await,
        Located::Remote { owner_url, expires_in_ms } => (owner_url, expires_in_ms),
    };
    let elsewhere = |owner: &str| {
        ApiError::Service(ServiceError::OwnedElsewhere {
            session: id.clone(),
            owner: owner.to_string(),
            retry_after_ms: expires_in_ms,
        })
        .into_response()
    };
    if req.headers().contains_key(FORWARDED) || req.headers().contains_key(header::UPGRADE) {
        return elsewhere(&owner_url);
    }
    match forward(req, &owner_url).await {
        Ok(response) => response,
        Err(e) => {
            tracing::warn!(session = %id, owner = %owner_url, error = %e, "the session's owner cannot be reached");
            elsewhere(&owner_url)
        }
    }
}

/// Sends `req` to the replica at `base` and streams its answer back.
async fn forward(mut req: Request, base: &str) -> Result<Response, String> {
    let path = req.uri().path_and_query().map_or("/", |p| p.as_str());
    let uri: Uri = format!("{base}{path}").parse().map_err(|e| format!("owner URL {base:?}: {e}"))?;
    *req.uri_mut() = uri;
    let headers = req.headers_mut();
    for name in &HOP_BY_HOP {
        headers.remove(name);
    }
    headers.remove(header::HOST);
    headers.insert(FORWARDED, HeaderValue::from_static("1"));
    let mut response = client().request(req).await.map_err(|e| e.to_string())?;
    for name in &HOP_BY_HOP {
        response.headers_mut().remove(name);
    }
    Ok(response.map(Body::new))
}

#[cfg(test)]
mod tests {
    use super::session_in_path;

    #[test]
    fn session_ids_are_read_from_session_paths_only() {
        assert_eq!(session_in_path("/v1/sessions/abc"), Some("abc"));
        assert_eq!(session_in_path("/v1/sessions/abc/frames"), Some("abc"));
        assert_eq!(session_in_path("/v1/sessions/abc/thumbnails/3"), Some("abc"));
        assert_eq!(session_in_path("/v1/sessions"), None);
        assert_eq!(session_in_path("/v1/sessions/"), None);
        assert_eq!(session_in_path("/health"), None);
    }
}
