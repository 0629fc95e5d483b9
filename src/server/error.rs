//! The one error type of the HTTP layer. Every failure a handler can meet becomes a status
//! and a `{"error": message, "error_type": kind}` body; nothing reaches the client as a
//! plain-text rejection or a panic.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::engine::{EngineError, SubmitError};
use crate::model::preprocess::PreprocessError;
use crate::pipeline::DetectionError;
use crate::server::dto::ErrorBody;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("session {0:?} not found")]
    SessionNotFound(String),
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
    #[error("frame {frame_id:?}: {source}")]
    InvalidImage { frame_id: String, source: PreprocessError },
    #[error("frame {frame_id:?}: {source}")]
    ImageTooLarge { frame_id: String, source: PreprocessError },
    #[error("frame {frame_id:?}: {source}")]
    InvalidDetections { frame_id: String, source: DetectionError },
    #[error("frame {frame_id:?}: {source}")]
    TooManyBoxes { frame_id: String, source: DetectionError },
    #[error("frame {0:?} was already added to this session (a frame id may be added once per session)")]
    DuplicateFrame(String),
    #[error("this server runs the {server} model; a session cannot use {requested} (start the server with --mode {requested})")]
    ModeMismatch { server: String, requested: String },
    #[error("invalid session config: {0}")]
    InvalidConfig(String),
    #[error("too many frames in one request: {frames}, the queue holds {capacity}")]
    TooManyFrames { frames: usize, capacity: usize },
    #[error("server overloaded: {0}")]
    Overloaded(String),
    #[error("session limit reached ({0} sessions); delete one first")]
    SessionLimit(usize),
    #[error("model not ready: {0}")]
    NotReady(String),
    #[error("model error: {0}")]
    Model(String),
    #[error("the request was cancelled before the model ran")]
    Cancelled,
    #[error("missing or wrong API key: send `Authorization: Bearer <key>` or `x-api-key: <key>`")]
    Unauthorized,
    /// The session store failed; nothing of the request was acknowledged.
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        use ApiError::*;
        match self {
            SessionNotFound(_) | RouteNotFound(_) => StatusCode::NOT_FOUND,
            MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            MalformedJson(_) | MalformedMultipart(_) | InvalidImage { .. } | InvalidRequest(_) => StatusCode::BAD_REQUEST,
            UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            PayloadTooLarge { .. } | ImageTooLarge { .. } | TooManyFrames { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            InvalidDetections { .. } | TooManyBoxes { .. } | ModeMismatch { .. } | InvalidConfig(_) => StatusCode::UNPROCESSABLE_ENTITY,
            DuplicateFrame(_) => StatusCode::CONFLICT,
            Overloaded(_) | SessionLimit(_) => StatusCode::TOO_MANY_REQUESTS,
            NotReady(_) => StatusCode::SERVICE_UNAVAILABLE,
            // 499 is nginx's "client closed request"; nobody reads it, but logs do.
            Cancelled => StatusCode::from_u16(499).unwrap_or(StatusCode::BAD_REQUEST),
            Unauthorized => StatusCode::UNAUTHORIZED,
            // The database is down or full: worth retrying later. Anything else stored is
            // broken, which a retry will not fix.
            Store(StoreError::Database(_)) => StatusCode::SERVICE_UNAVAILABLE,
            Store(StoreError::SessionNotFound(_)) => StatusCode::NOT_FOUND,
            Store(_) => StatusCode::INTERNAL_SERVER_ERROR,
            Model(_) | Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The stable, machine-readable kind (`error_type`).
    pub fn error_type(&self) -> &'static str {
        use ApiError::*;
        match self {
            SessionNotFound(_) => "session_not_found",
            RouteNotFound(_) => "not_found",
            MethodNotAllowed => "method_not_allowed",
            MalformedJson(_) => "malformed_json",
            InvalidRequest(_) => "invalid_request",
            MalformedMultipart(_) => "malformed_multipart",
            UnsupportedMediaType(_) => "unsupported_media_type",
            PayloadTooLarge { .. } => "payload_too_large",
            InvalidImage { .. } => "invalid_image",
            ImageTooLarge { .. } => "image_too_large",
            InvalidDetections { .. } => "invalid_detections",
            TooManyBoxes { .. } => "too_many_boxes",
            DuplicateFrame(_) => "duplicate_frame",
            ModeMismatch { .. } => "mode_mismatch",
            InvalidConfig(_) => "invalid_config",
            TooManyFrames { .. } => "too_many_frames",
            Overloaded(_) => "overloaded",
            SessionLimit(_) => "session_limit",
            NotReady(_) => "not_ready",
            Model(_) => "model_error",
            Cancelled => "cancelled",
            Unauthorized => "unauthorized",
            Store(StoreError::Database(_)) => "store_unavailable",
            Store(StoreError::SessionNotFound(_)) => "session_not_found",
            Store(_) => "store_error",
            Internal(_) => "internal",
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

    pub fn from_image(frame_id: &str, e: PreprocessError) -> ApiError {
        let frame_id = frame_id.to_string();
        match e {
            PreprocessError::TooManyPixels { .. } => ApiError::ImageTooLarge { frame_id, source: e },
            _ => ApiError::InvalidImage { frame_id, source: e },
        }
    }

    pub fn from_detections(frame_id: &str, e: DetectionError) -> ApiError {
        let frame_id = frame_id.to_string();
        match e {
            DetectionError::TooMany { .. } => ApiError::TooManyBoxes { frame_id, source: e },
            _ => ApiError::InvalidDetections { frame_id, source: e },
        }
    }
}

impl From<SubmitError> for ApiError {
    fn from(e: SubmitError) -> ApiError {
        match e {
            SubmitError::NotReady => ApiError::NotReady("weights are loading or warming up".into()),
            SubmitError::Failed(msg) => ApiError::NotReady(msg),
            SubmitError::QueueFull { .. } => ApiError::Overloaded(e.to_string()),
            SubmitError::TooManyFrames { frames, capacity } => ApiError::TooManyFrames { frames, capacity },
            SubmitError::Stopped => ApiError::NotReady("the server is shutting down".into()),
        }
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> ApiError {
        match e {
            EngineError::Abandoned => ApiError::Cancelled,
            EngineError::Model(msg) => ApiError::Model(msg),
            EngineError::Stopped => ApiError::NotReady("the server is shutting down".into()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let unauthorized = matches!(self, ApiError::Unauthorized);
        if status.is_server_error() {
            tracing::error!(error = %self, error_type = self.error_type(), "request failed");
        } else {
            tracing::debug!(error = %self, error_type = self.error_type(), "request rejected");
        }
        let mut response = (status, Json(self.body())).into_response();
        if unauthorized {
            response.headers_mut().insert(axum::http::header::WWW_AUTHENTICATE, axum::http::HeaderValue::from_static("Bearer"));
        }
        response
    }
}
