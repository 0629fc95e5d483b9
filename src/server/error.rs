//! The one place errors become HTTP responses. Every failure a handler can meet (its own,
//! the service's, the viewer's) becomes a status and a `{"error": message, "error_type":
//! kind}` body; nothing reaches the client as a plain-text rejection or a panic.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::graph::localize::LocalizeError;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::service::ServiceError;
use crate::store::StoreError;
use crate::viewer::routes::ViewerError;

/// Every error body.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    /// What went wrong, for people.
    pub error: String,
    /// Stable snake_case kind, for programs (e.g. `session_not_found`, `overloaded`).
    pub error_type: String,
}

/// A request body the client sent too slowly (kept by `listener::body`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum BodyTimeout {
    #[error("the request body sent no data for {0:?} (--body-timeout)")]
    Stalled(std::time::Duration),
    #[error("the request body arrived slower than {0} bytes/s (--body-min-rate)")]
    TooSlow(u64),
}

/// Failures of the HTTP layer itself, and the layers below it carried whole.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("no route for {0}")]
    RouteNotFound(String),
    #[error("method not allowed")]
    MethodNotAllowed,
    #[error("malformed JSON: {0}")]
    MalformedJson(String),
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    #[error("malformed multipart body: {0}")]
    MalformedMultipart(String),
    #[error("unsupported content type {0:?}; use multipart/form-data or application/json")]
    UnsupportedMediaType(String),
    #[error("request body is larger than the limit of {limit} bytes")]
    PayloadTooLarge { limit: usize },
    /// The client sent its body too slowly (`--body-timeout`, `--body-min-rate`).
    #[error(transparent)]
    BodyTimeout(#[from] BodyTimeout),
    #[error("missing or wrong API key: send `Authorization: Bearer <key>` or `x-api-key: <key>`")]
    Unauthorized,
    /// A viewer token (query or cookie) that is malformed, forged or expired.
    #[error("{0}")]
    ViewerToken(#[from] crate::server::viewer_token::TokenError),
    /// `POST /v1/viewer-token` on a server without `--api-key`: no tokens exist there.
    #[error("this server runs without --api-key: the viewer needs no token, and none are minted")]
    NoViewerTokens,
    #[error("internal error: {0}")]
    Internal(String),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error(transparent)]
    Viewer(#[from] ViewerError),
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        ApiError::Service(ServiceError::Store(e))
    }
}

fn service_status(e: &ServiceError) -> StatusCode {
    use ServiceError::*;
    match e {
        SessionNotFound(_) => StatusCode::NOT_FOUND,
        InvalidImage { .. } | InvalidRequest(_) => StatusCode::BAD_REQUEST,
        ImageTooLarge { .. } | TooManyFrames { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        InvalidDetections { .. }
        | TooManyBoxes { .. }
        | ModeMismatch { .. }
        | InvalidConfig(_)
        | DetectorUnavailable(_)
        | BoxesFromDetector(_) => StatusCode::UNPROCESSABLE_ENTITY,
        DuplicateFrame(_) | ModelMismatch { .. } => StatusCode::CONFLICT,
        Overloaded(_) | SessionLimit(_) => StatusCode::TOO_MANY_REQUESTS,
        NotReady(_) | OwnedElsewhere { .. } => StatusCode::SERVICE_UNAVAILABLE,
        // 499 is nginx's "client closed request"; nobody reads it, but logs do.
        Cancelled => StatusCode::from_u16(499).unwrap_or(StatusCode::BAD_REQUEST),
        // A damaged stored session: the server's fault and no retry fixes it (see the
        // variant's doc for why 500 rather than 410).
        SessionCorrupt { .. } => StatusCode::INTERNAL_SERVER_ERROR,
        // The database is down or full: worth retrying later. Anything else stored is
        // broken, which a retry will not fix.
        Store(StoreError::Database(_) | StoreError::LeaseLost(_)) => StatusCode::SERVICE_UNAVAILABLE,
        Store(StoreError::SessionNotFound(_)) => StatusCode::NOT_FOUND,
        Store(_) | Model(_) | Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

fn service_error_type(e: &ServiceError) -> &'static str {
    use ServiceError::*;
    match e {
        SessionNotFound(_) => "session_not_found",
        InvalidRequest(_) => "invalid_request",
        InvalidImage { .. } => "invalid_image",
        ImageTooLarge { .. } => "image_too_large",
        InvalidDetections { .. } => "invalid_detections",
        TooManyBoxes { .. } => "too_many_boxes",
        DuplicateFrame(_) => "duplicate_frame",
        ModeMismatch { .. } => "mode_mismatch",
        ModelMismatch { .. } => "model_mismatch",
        InvalidConfig(_) => "invalid_config",
        DetectorUnavailable(_) => "detector_unavailable",
        BoxesFromDetector(_) => "invalid_detections",
        TooManyFrames { .. } => "too_many_frames",
        Overloaded(_) => "overloaded",
        SessionLimit(_) => "session_limit",
        NotReady(_) => "not_ready",
        OwnedElsewhere { .. } => "session_owned_elsewhere",
        Model(_) => "model_error",
        Cancelled => "cancelled",
        SessionCorrupt { .. } => "session_corrupt",
        Store(StoreError::Database(_)) => "store_unavailable",
        Store(StoreError::LeaseLost(_)) => "session_moved",
        Store(StoreError::SessionNotFound(_)) => "session_not_found",
        Store(_) => "store_error",
        Internal(_) => "internal",
    }
}

fn viewer_status(e: &ViewerError) -> StatusCode {
    match e {
        ViewerError::SessionNotFound(_) | ViewerError::ThumbnailNotFound { .. } | ViewerError::Subgraph(_) => {
            StatusCode::NOT_FOUND
        }
        ViewerError::Localize(LocalizeError::Assignment(_)) => StatusCode::INTERNAL_SERVER_ERROR,
        ViewerError::Localize(_) => StatusCode::UNPROCESSABLE_ENTITY,
        ViewerError::InvalidRequest(_) => StatusCode::BAD_REQUEST,
        ViewerError::Service(s) => service_status(s),
    }
}

fn viewer_error_type(e: &ViewerError) -> &'static str {
    match e {
        ViewerError::SessionNotFound(_) => "session_not_found",
        ViewerError::ThumbnailNotFound { .. } => "thumbnail_not_found",
        ViewerError::Subgraph(_) => "node_not_found",
        ViewerError::Localize(LocalizeError::Assignment(_)) => "internal",
        ViewerError::Localize(_) => "invalid_query",
        ViewerError::InvalidRequest(_) => "invalid_request",
        ViewerError::Service(s) => service_error_type(s),
    }
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        use ApiError::*;
        match self {
            RouteNotFound(_) | NoViewerTokens => StatusCode::NOT_FOUND,
            MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            MalformedJson(_) | MalformedMultipart(_) | InvalidRequest(_) => StatusCode::BAD_REQUEST,
            UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            BodyTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            Unauthorized | ViewerToken(_) => StatusCode::UNAUTHORIZED,
            Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            Service(e) => service_status(e),
            Viewer(e) => viewer_status(e),
        }
    }

    /// The stable, machine-readable kind (`error_type`).
    pub fn error_type(&self) -> &'static str {
        use ApiError::*;
        match self {
            RouteNotFound(_) => "not_found",
            MethodNotAllowed => "method_not_allowed",
            MalformedJson(_) => "malformed_json",
            InvalidRequest(_) => "invalid_request",
            MalformedMultipart(_) => "malformed_multipart",
            UnsupportedMediaType(_) => "unsupported_media_type",
            PayloadTooLarge { .. } => "payload_too_large",
            BodyTimeout(_) => "request_timeout",
            Unauthorized | ViewerToken(_) => "unauthorized",
            NoViewerTokens => "viewer_tokens_disabled",
            Internal(_) => "internal",
            Service(e) => service_error_type(e),
            Viewer(e) => viewer_error_type(e),
        }
    }

    /// Seconds a client should wait before retrying (`Retry-After`), on every answer that a
    /// retry can cure: a session between two replicas is served again once its lease has
    /// been taken over; a full queue drains in about a batch's time; a loading model or a
    /// database that is down is worth asking again shortly; sessions free up only when one
    /// is deleted or expires, so that wait is longer.
    pub fn retry_after_s(&self) -> Option<u64> {
        let service = match self {
            ApiError::Service(s) | ApiError::Viewer(ViewerError::Service(s)) => s,
            _ => return None,
        };
        match service {
            ServiceError::OwnedElsewhere { retry_after_ms, .. } => Some(retry_after_ms.div_ceil(1000).max(1)),
            ServiceError::Store(StoreError::LeaseLost(_) | StoreError::Database(_)) => Some(1),
            ServiceError::Overloaded(_) | ServiceError::NotReady(_) => Some(1),
            ServiceError::SessionLimit(_) => Some(10),
            _ => None,
        }
    }

    pub fn body(&self) -> ErrorBody {
        ErrorBody { error: self.to_string(), error_type: self.error_type().to_string() }
    }

    /// A serde_json failure: syntax errors are malformed JSON (400), well-formed JSON of
    /// the wrong shape is an invalid request (422 would also do; 400 keeps one rule).
    pub fn from_json(e: serde_json::Error) -> ApiError {
        match e.classify() {
            serde_json::error::Category::Data => ApiError::InvalidRequest(e.to_string()),
            _ => ApiError::MalformedJson(e.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let unauthorized = matches!(self, ApiError::Unauthorized | ApiError::ViewerToken(_));
        let retry_after = self.retry_after_s();
        if status.is_server_error() {
            tracing::error!(error = %self, error_type = self.error_type(), "request failed");
        } else {
            tracing::debug!(error = %self, error_type = self.error_type(), "request rejected");
        }
        let mut response = (status, Json(self.body())).into_response();
        if let Some(secs) = retry_after {
            response.headers_mut().insert(axum::http::header::RETRY_AFTER, axum::http::HeaderValue::from(secs));
        }
        if unauthorized {
            response
                .headers_mut()
                .insert(axum::http::header::WWW_AUTHENTICATE, axum::http::HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// The viewer's routes answer through the same mapping and body as every other route.
impl IntoResponse for ViewerError {
    fn into_response(self) -> Response {
        ApiError::Viewer(self).into_response()
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        ApiError::Service(self).into_response()
    }
}

#[cfg(test)]
mod retry_after_tests {
    use super::*;

    fn header(e: ApiError) -> Option<String> {
        let r = e.into_response();
        r.headers().get(axum::http::header::RETRY_AFTER).map(|v| v.to_str().unwrap().to_string())
    }

    #[test]
    fn every_429_and_every_retryable_503_says_when_to_retry() {
        let full = ApiError::Service(ServiceError::Overloaded("queue full".into()));
        assert_eq!(full.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(header(full).as_deref(), Some("1"));
        let limit = ApiError::Service(ServiceError::SessionLimit(4));
        assert_eq!(limit.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(header(limit).as_deref(), Some("10"));
        let loading = ApiError::Service(ServiceError::NotReady("loading".into()));
        assert_eq!(loading.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(header(loading).as_deref(), Some("1"));
        // A refusal no retry cures says nothing of retrying.
        assert_eq!(header(ApiError::Service(ServiceError::DuplicateFrame("f".into()))), None);
        assert_eq!(header(ApiError::MethodNotAllowed), None);
    }
}
