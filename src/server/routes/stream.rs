//! Streaming uploads: NDJSON in, NDJSON out while the upload is still running; and the
//! same over a WebSocket for browsers.

use axum::body::Body;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Request, State};
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::server::dto::{ErrorBody, FrameIn, StreamError, StreamLine};
use crate::server::error::ApiError;
use crate::server::frame_stream;
use crate::server::state::SharedState;

const NDJSON: &str = "application/x-ndjson";

/// Stream frames as NDJSON, one `FrameIn` object per line; each line is answered with
/// a `FrameDelta` line (or a `StreamError` line) as soon as it is applied, in input order,
/// while the upload goes on (`curl -sN -T - -H 'Expect:' -H 'Content-Type: application/x-ndjson'`).
/// A frame refused for a full queue gets an `overloaded` error line and is not applied.
#[utoipa::path(post, path = "/v1/sessions/{id}/stream", tag = "frames",
    params(("id" = String, Path, description = "Session id")),
    request_body(content = FrameIn, content_type = "application/x-ndjson", description = "One frame per line"),
    responses(
        (status = 200, description = "One line per input line: a FrameDelta, or a StreamError", content(
            (StreamLine = "application/x-ndjson"),
        )),
        (status = 404, body = ErrorBody),
        (status = 503, body = ErrorBody),
    ))]
pub async fn post_stream(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    req: Request,
) -> Result<Response, ApiError> {
    let entry = state.service.session(&id)?;
    state.service.require_model()?;
    let content_type = req.headers().get(CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let essence = content_type.split(';').next().unwrap_or("").trim().to_string();
    if !(essence.is_empty()
        || essence == NDJSON
        || essence == "application/jsonl"
        || essence == "application/json-seq"
        || essence == "text/plain")
    {
        return Err(ApiError::UnsupportedMediaType(content_type));
    }
    let lines = frame_stream::ndjson_lines(req.into_body().into_data_stream(), state.http.max_body_bytes);
    let (tx, rx) = mpsc::channel::<String>(64);
    tokio::spawn(frame_stream::run(state.clone(), entry, lines, tx));
    let body = Body::from_stream(ReceiverStream::new(rx).map(|mut line| {
        line.push('\n');
        Ok::<_, std::convert::Infallible>(line)
    }));
    Ok(([(CONTENT_TYPE, NDJSON)], body).into_response())
}

/// WebSocket: send one `FrameIn` JSON per text message; each is answered with a
/// `FrameDelta` (or `StreamError`) message, in order.
#[utoipa::path(get, path = "/v1/sessions/{id}/ws", tag = "frames",
    params(("id" = String, Path, description = "Session id"),
        // The handshake headers the upgrade needs (RFC 6455), matched as axum matches them.
        ("Connection" = String, Header, pattern = r"^(?:[^,]*,)*[\t ]*[Uu][Pp][Gg][Rr][Aa][Dd][Ee][\t ]*(?:,[^,]*)*$", description = "A list with the token `upgrade`"),
        ("Upgrade" = String, Header, pattern = "^[Ww][Ee][Bb][Ss][Oo][Cc][Kk][Ee][Tt]$", description = "`websocket`"),
        ("Sec-WebSocket-Version" = String, Header, pattern = "^13$", description = "`13`"),
        ("Sec-WebSocket-Key" = String, Header, description = "The client's nonce")),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "Not a WebSocket upgrade request", body = ErrorBody),
        (status = 404, body = ErrorBody),
    ))]
pub async fn websocket(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let entry = state.service.session(&id)?;
    let ws = ws.map_err(|e| ApiError::InvalidRequest(format!("not a WebSocket upgrade: {}", e.body_text())))?;
    let limit = state.http.max_body_bytes;
    // One limit for the message and each of its frames: the documented `--max-body-bytes`.
    // The frame limit otherwise stays at tungstenite's 16 MiB, which refused single-frame
    // messages the message limit allows (and the default limit is 64 MiB).
    Ok(ws
        .max_message_size(limit)
        .max_frame_size(limit)
        .on_upgrade(move |socket| serve_socket(state, entry, socket))
        .into_response())
}

async fn serve_socket(state: SharedState, entry: std::sync::Arc<crate::service::SessionEntry>, socket: WebSocket) {
    let (mut sink, stream) = socket.split();
    let messages = Box::pin(stream.filter_map(|m| async move {
        match m {
            Ok(Message::Text(t)) => Some(Ok(t.to_string())),
            Ok(Message::Binary(b)) => Some(
                String::from_utf8(b.to_vec())
                    .map_err(|_| ApiError::InvalidRequest("binary message is not UTF-8 JSON".into())),
            ),
            Ok(_) => None,
            Err(e) => Some(Err(ApiError::InvalidRequest(format!("websocket: {e}")))),
        }
    }))
    // A close frame (or a dead socket) ends the input.
    .take_while(|m| std::future::ready(!matches!(m, Err(ApiError::InvalidRequest(s)) if s.starts_with("websocket:"))));
    let (tx, mut rx) = mpsc::channel::<String>(64);
    let writer = tokio::spawn(async move {
        while let Some(line) = rx.recv().await {
            if sink.send(Message::Text(line.into())).await.is_err() {
                return;
            }
        }
        let _ = sink.send(Message::Close(None)).await;
    });
    if let Err(e) = state.service.require_model() {
        let e = ApiError::Service(e);
        let body = StreamError { line: 0, frame_id: None, error: e.to_string(), error_type: e.error_type().into() };
        let _ = tx.send(serde_json::to_string(&body).unwrap_or_default()).await;
        drop(tx);
    } else {
        frame_stream::run(state, entry, messages, tx).await;
    }
    let _ = writer.await;
}
