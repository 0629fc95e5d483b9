//! Optional API-key check (`--api-key` / `MSG_API_KEY`): every route but `/health` needs
//! `Authorization: Bearer <key>` or `x-api-key: <key>`; the web viewer's read routes also
//! take a viewer token (`server/viewer_token.rs`). `/health` stays open so liveness
//! probes need no secret.

use axum::extract::{Request, State};
use std::time::Duration;

use axum::http::header::SET_COOKIE;
use axum::http::{HeaderMap, HeaderValue};
use axum::middleware::Next;
use axum::response::Redirect;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use crate::server::error::ApiError;
use crate::server::viewer_token::{self, TokenKey};

/// The configured key, kept as its SHA-256: comparing fixed-length digests in constant
/// time reveals neither the key's bytes nor its length through timing.
#[derive(Clone)]
pub struct ApiKey {
    digest: [u8; 32],
    /// Signs and checks viewer tokens.
    pub tokens: TokenKey,
    /// How long a minted viewer token lasts.
    pub token_ttl: Duration,
}

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(..)")
    }
}

impl ApiKey {
    pub fn new(key: &str) -> ApiKey {
        let digest = Sha256::digest(key.as_bytes()).into();
        ApiKey { digest, tokens: TokenKey::derive(&digest), token_ttl: viewer_token::DEFAULT_TTL }
    }

    pub fn with_token_ttl(self, token_ttl: Duration) -> ApiKey {
        ApiKey { token_ttl, ..self }
    }

    pub fn matches(&self, presented: &str) -> bool {
        let other: [u8; 32] = Sha256::digest(presented.as_bytes()).into();
        // No early exit: every byte is compared whatever the first difference.
        self.digest.iter().zip(other.iter()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    }
}

/// The key a request presents: a Bearer token (scheme case-insensitive) or `x-api-key`.
pub fn presented_key(headers: &HeaderMap) -> Option<&str> {
    let bearer = headers.get(axum::http::header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| {
        let (scheme, token) = v.trim().split_once(' ')?;
        scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
    });
    bearer.or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()).map(str::trim))
}

/// Liveness and readiness answer without the key: orchestrators' probes (Kubernetes, compose,
/// a balancer's health check) carry none, and the two say nothing but "up" and "model loaded".
fn is_probe(path: &str) -> bool {
    path == "/health" || path == "/ready"
}

/// Middleware (state: the configured key, if any): 401 with the JSON error body unless
/// the request presents the key, or is a viewer read with a valid viewer token.
pub async fn require_key(State(key): State<Option<ApiKey>>, req: Request, next: Next) -> Response {
    let Some(key) = &key else { return next.run(req).await };
    if is_probe(req.uri().path()) || presented_key(req.headers()).is_some_and(|k| key.matches(k)) {
        return next.run(req).await;
    }
    if viewer_token::is_viewer_read(req.method(), req.uri().path()) {
        return viewer_read(key, req, next).await;
    }
    ApiError::Unauthorized.into_response()
}

/// A viewer read without the key: a `?token=` is checked and swapped for the cookie (the
/// page redirects to its address without it); otherwise the cookie must hold a valid one.
async fn viewer_read(key: &ApiKey, req: Request, next: Next) -> Response {
    if let Some(token) = viewer_token::query_token(req.uri().query()).map(str::to_string) {
        if let Err(e) = key.tokens.verify(&token) {
            return ApiError::from(e).into_response();
        }
        let cookie = viewer_token::set_cookie(&token, viewer_token::expiry_of(&token));
        let mut response = if viewer_token::is_view_page(req.uri().path()) {
            let rest = viewer_token::query_without_token(req.uri().query().unwrap_or(""));
            let path = req.uri().path();
            let location = if rest.is_empty() { path.to_string() } else { format!("{path}?{rest}") };
            Redirect::to(&location).into_response()
        } else {
            next.run(req).await
        };
        if let Ok(v) = HeaderValue::from_str(&cookie) {
            response.headers_mut().append(SET_COOKIE, v);
        }
        return response;
    }
    match viewer_token::cookie_token(req.headers()) {
        Some(token) => match key.tokens.verify(token) {
            Ok(()) => next.run(req).await,
            Err(e) => ApiError::from(e).into_response(),
        },
        None => ApiError::Unauthorized.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, HeaderValue::from_str(v).unwrap());
        }
        h
    }

    #[test]
    fn bearer_or_x_api_key() {
        assert_eq!(presented_key(&headers(&[("authorization", "Bearer s3cret")])), Some("s3cret"));
        assert_eq!(presented_key(&headers(&[("authorization", "bearer  s3cret ")])), Some("s3cret"));
        assert_eq!(presented_key(&headers(&[("x-api-key", "k")])), Some("k"));
        assert_eq!(presented_key(&headers(&[("authorization", "Basic dXNlcjpw")])), None);
        assert_eq!(presented_key(&headers(&[])), None);
    }

    #[test]
    fn only_the_exact_key_matches() {
        let key = ApiKey::new("s3cret");
        assert!(key.matches("s3cret"));
        for wrong in ["", "s3cre", "s3cret!", "S3CRET", "s3crex"] {
            assert!(!key.matches(wrong), "{wrong}");
        }
        assert_eq!(format!("{key:?}"), "ApiKey(..)");
    }
}
