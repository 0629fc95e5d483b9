//! Short-lived viewer tokens for servers started with `--api-key`. A browser cannot add an
//! `Authorization` header to a page load, an `EventSource` or an `<img>`, so the web viewer
//! gets in with a token instead: minted by `POST /v1/viewer-token` (which needs the key),
//! opened once as `?token=` on a viewer URL, then carried by an HttpOnly, SameSite=Strict
//! cookie. A token opens only the viewer's read routes (GET), expires, and is an HMAC of
//! its expiry under a key derived from the API key: no server state, valid on every
//! replica with the same key, and revoked all at once by changing the key.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use hmac::{Hmac, Mac};
use sha2::Sha256;

/// The cookie the viewer's token travels in after its first use.
pub const COOKIE: &str = "msg_viewer";
pub const DEFAULT_TTL: Duration = Duration::from_secs(3600);
const VERSION: &str = "v1";

#[derive(Clone)]
pub struct TokenKey {
    key: [u8; 32],
}

impl std::fmt::Debug for TokenKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TokenKey(..)")
    }
}

#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    #[error("the viewer token is malformed")]
    Malformed,
    #[error("the viewer token is not valid for this server's API key")]
    BadSignature,
    #[error("the viewer token expired; mint a new one with POST /v1/viewer-token")]
    Expired,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl TokenKey {
    /// The signing key for tokens of the API key whose SHA-256 is `api_key_digest`.
    pub fn derive(api_key_digest: &[u8; 32]) -> TokenKey {
        let mut mac = Hmac::<Sha256>::new_from_slice(api_key_digest).expect("HMAC takes any key length");
        mac.update(b"msg-server viewer token v1");
        TokenKey { key: mac.finalize().into_bytes().into() }
    }

    fn signature(&self, expires_ms: u64) -> Hmac<Sha256> {
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.key).expect("HMAC takes any key length");
        mac.update(VERSION.as_bytes());
        mac.update(&expires_ms.to_be_bytes());
        mac
    }

    /// A token valid for `ttl` from now, and its expiry (Unix milliseconds).
    pub fn mint(&self, ttl: Duration) -> (String, u64) {
        let expires_ms = now_ms().saturating_add(ttl.as_millis() as u64);
        let sig = hex::encode(self.signature(expires_ms).finalize().into_bytes());
        (format!("{VERSION}.{expires_ms}.{sig}"), expires_ms)
    }

    /// Checks a presented token; the signature comparison is constant-time.
    pub fn verify(&self, token: &str) -> Result<(), TokenError> {
        let mut parts = token.split('.');
        let (Some(VERSION), Some(expiry), Some(sig), None) = (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(TokenError::Malformed);
        };
        let expires_ms: u64 = expiry.parse().map_err(|_| TokenError::Malformed)?;
        let sig = hex::decode(sig).map_err(|_| TokenError::Malformed)?;
        self.signature(expires_ms).verify_slice(&sig).map_err(|_| TokenError::BadSignature)?;
        if now_ms() >= expires_ms {
            return Err(TokenError::Expired);
        }
        Ok(())
    }
}

/// The viewer's read routes, the only ones a token opens: the page, its script, its data,
/// thumbnails and the live event stream.
pub fn is_viewer_read(method: &axum::http::Method, path: &str) -> bool {
    if method != axum::http::Method::GET && method != axum::http::Method::HEAD {
        return false;
    }
    if path == crate::viewer::routes::APP_JS_PATH {
        return true;
    }
    let Some(rest) = path.strip_prefix("/v1/sessions/") else { return false };
    let segments: Vec<&str> = rest.split('/').collect();
    matches!(
        segments.as_slice(),
        [_, "view"] | [_, "view", "graph.json"] | [_, "events"] | [_, "frames", _, "thumbnail"]
    )
}

/// The page route, where a `?token=` is swapped for the cookie by a redirect (so the
/// token leaves the address bar and the history).
pub fn is_view_page(path: &str) -> bool {
    path.strip_prefix("/v1/sessions/")
        .is_some_and(|rest| matches!(rest.split('/').collect::<Vec<_>>().as_slice(), [_, "view"]))
}

/// The `token` query parameter, if any.
pub fn query_token(query: Option<&str>) -> Option<&str> {
    query?.split('&').find_map(|pair| pair.strip_prefix("token="))
}

/// The query without its `token` parameter.
pub fn query_without_token(query: &str) -> String {
    query.split('&').filter(|p| !p.starts_with("token=") && !p.is_empty()).collect::<Vec<_>>().join("&")
}

/// The token cookie, if the request carries one.
pub fn cookie_token(headers: &axum::http::HeaderMap) -> Option<&str> {
    headers
        .get_all(axum::http::header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|c| c.trim().strip_prefix(COOKIE)?.strip_prefix('='))
}

/// `Set-Cookie` for a token expiring at `expires_ms`. The cookie is HttpOnly (no script
/// reads it) and SameSite=Strict (no other site's page sends it).
pub fn set_cookie(token: &str, expires_ms: u64) -> String {
    let max_age = expires_ms.saturating_sub(now_ms()) / 1000;
    format!("{COOKIE}={token}; Path=/; Max-Age={max_age}; HttpOnly; SameSite=Strict")
}

/// The expiry encoded in a token that has been verified.
pub fn expiry_of(token: &str) -> u64 {
    token.split('.').nth(1).and_then(|e| e.parse().ok()).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::Method;

    fn key(k: &str) -> TokenKey {
        TokenKey::derive(&sha2::Digest::finalize(<Sha256 as sha2::Digest>::new_with_prefix(k)).into())
    }

    #[test]
    fn a_token_is_valid_until_it_expires_and_only_under_its_key() {
        let (token, expires) = key("k1").mint(DEFAULT_TTL);
        assert!(expires > now_ms());
        assert_eq!(key("k1").verify(&token), Ok(()));
        assert_eq!(key("k2").verify(&token), Err(TokenError::BadSignature));
        let (old, _) = key("k1").mint(Duration::ZERO);
        assert_eq!(key("k1").verify(&old), Err(TokenError::Expired));
        // A later expiry cannot be written in by hand: the signature covers it.
        let forged = token.replacen(&expires.to_string(), &(expires + 1000).to_string(), 1);
        assert_eq!(key("k1").verify(&forged), Err(TokenError::BadSignature));
        for bad in ["", "v1", "v1.x.00", "v2.1.00", "v1.1.zz", &format!("{token}.x")] {
            assert_eq!(key("k1").verify(bad), Err(TokenError::Malformed), "{bad}");
        }
        assert_eq!(expiry_of(&token), expires);
    }

    #[test]
    fn a_token_opens_the_viewer_reads_only() {
        for path in [
            "/v1/sessions/a/view",
            "/v1/sessions/a/view/graph.json",
            "/v1/sessions/a/events",
            "/v1/sessions/a/frames/f1/thumbnail",
            "/v1/viewer/app.js",
        ] {
            assert!(is_viewer_read(&Method::GET, path), "{path}");
            assert!(!is_viewer_read(&Method::POST, path), "{path}");
        }
        for path in [
            "/v1/sessions",
            "/v1/sessions/a",
            "/v1/sessions/a/graph",
            "/v1/sessions/a/frames",
            "/info",
            "/metrics",
            "/v1/sessions/a/view/x",
            "/v1/viewer-token",
        ] {
            assert!(!is_viewer_read(&Method::GET, path), "{path}");
        }
        assert!(is_view_page("/v1/sessions/a/view") && !is_view_page("/v1/sessions/a/view/graph.json"));
    }

    #[test]
    fn token_query_and_cookie_are_found() {
        assert_eq!(query_token(Some("live=0&token=v1.2.ab")), Some("v1.2.ab"));
        assert_eq!(query_token(Some("live=0")), None);
        assert_eq!(query_without_token("token=t&live=0"), "live=0");
        let mut h = axum::http::HeaderMap::new();
        h.insert(axum::http::header::COOKIE, "a=b; msg_viewer=v1.9.cd".parse().unwrap());
        assert_eq!(cookie_token(&h), Some("v1.9.cd"));
        let c = set_cookie("v1.9.cd", now_ms() + 60_000);
        assert!(c.contains("HttpOnly") && c.contains("SameSite=Strict"), "{c}");
        let max_age: u64 = c.split("Max-Age=").nth(1).and_then(|r| r.split(';').next()).unwrap().parse().unwrap();
        assert!((58..=60).contains(&max_age), "{c}");
    }
}
