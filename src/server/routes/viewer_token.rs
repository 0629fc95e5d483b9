//! `POST /v1/viewer-token`: a short-lived token that opens the web viewer on a server
//! with `--api-key` (see `server/viewer_token.rs`).

use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::server::dto::ErrorBody;
use crate::server::error::ApiError;
use crate::server::state::SharedState;

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ViewerToken {
    /// Give it once as `?token=` on a viewer URL; the browser then keeps it in an HttpOnly
    /// cookie for the viewer's page, data, thumbnails and events (GET only).
    pub token: String,
    /// Unix milliseconds.
    pub expires_at_ms: u64,
    /// The viewer of `session`, with the token (when a session was named).
    pub view_url: Option<String>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ViewerTokenQuery {
    /// A session whose viewer URL to return.
    pub session: Option<String>,
}

/// Mint a viewer token.
///
/// Needs the API key like every route; the token then opens only the viewer's read routes,
/// until it expires (`--viewer-token-ttl`, default 1 h). Tokens are signed with a key
/// derived from the API key: changing the key revokes them all.
#[utoipa::path(post, path = "/v1/viewer-token", tag = "viewer", params(ViewerTokenQuery),
    responses(
        (status = 201, description = "A token", body = ViewerToken),
        (status = 401, description = "Missing or wrong API key", body = ErrorBody),
        (status = 404, description = "Unknown session, or a server without --api-key (no viewer tokens exist there: the viewer needs none)", body = ErrorBody),
    ))]
pub async fn mint(
    State(state): State<SharedState>,
    Query(q): Query<ViewerTokenQuery>,
) -> Result<(StatusCode, Json<ViewerToken>), ApiError> {
    let Some(key) = &state.api_key else {
        // Not 400: the request is well formed; what it asks for does not exist here.
        return Err(ApiError::NoViewerTokens);
    };
    if let Some(id) = &q.session {
        state.service.session(id)?;
    }
    let (token, expires_at_ms) = key.tokens.mint(key.token_ttl);
    let view_url = q.session.map(|id| format!("/v1/sessions/{id}/view?token={token}"));
    Ok((StatusCode::CREATED, Json(ViewerToken { token, expires_at_ms, view_url })))
}
