//! The HTTP routes, one module per resource (`server::router` mounts them).

pub mod events;
pub mod frames;
pub mod graph;
pub mod sessions;
pub mod stream;
pub mod system;
pub mod viewer_token;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::http::StatusCode;

use crate::server::error::ApiError;

/// A buffered body, with axum's rejections (notably the body limit) turned into ApiError.
pub fn body_bytes(body: Result<Bytes, BytesRejection>, limit: usize) -> Result<Bytes, ApiError> {
    body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge { limit }
        } else {
            ApiError::InvalidRequest(e.body_text())
        }
    })
}
