//! Pipelined processing of a stream of frame messages (NDJSON lines, WebSocket messages):
//! each message is validated and queued as soon as it arrives, while earlier ones are still
//! in the model, and the answers go out in input order, one JSON line per message.
//!
//! A bad message gets an error line and the stream goes on. A full queue is waited out
//! (backpressure), never refused, so the graph's order is the order sent. When the client goes away the
//! outstanding receivers are dropped and the shared cancel flag makes the engine skip the
//! rest, so the session keeps a prefix of what was sent.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use futures_util::{Stream, StreamExt};
use tokio::sync::mpsc;

use crate::engine::{cancel_flag, CancelFlag};
use crate::server::dto::{FrameIn, StreamError};
use crate::server::error::ApiError;
use crate::server::state::SharedState;
use crate::service::ingest;
use crate::service::SessionEntry;

/// Frames of one stream in flight at once; reading pauses beyond it (backpressure).
const MAX_IN_FLIGHT: usize = 16;

type Answer = Pin<Box<dyn Future<Output = Vec<String>> + Send>>;

fn error_line(line: usize, frame_id: Option<String>, e: &ApiError) -> String {
    let body = StreamError { line, frame_id, error: e.to_string(), error_type: e.error_type().to_string() };
    serde_json::to_string(&body).unwrap_or_default()
}

fn ready(lines: Vec<String>) -> Answer {
    Box::pin(async move { lines })
}

/// Validates and queues one message; the answer resolves to its output line(s).
async fn accept(
    state: &SharedState,
    entry: &Arc<SessionEntry>,
    cancel: &CancelFlag,
    line: usize,
    text: &str,
) -> Answer {
    let frame: FrameIn = match serde_json::from_str(text) {
        Ok(f) => f,
        Err(e) => return ready(vec![error_line(line, None, &ApiError::from_json(e))]),
    };
    let frame_id = frame.frame_id.clone();
    let queued: Result<_, ApiError> = async {
        let raw = frame.into_raw()?;
        // Waits for queue room rather than refusing (as a single request is, 429): a refused
        // message the client re-sends would land after the ones that followed it.
        let room = state.service.queue_room(1).await?;
        let checked = ingest::check_frames(&state.service, entry, vec![raw]).await?;
        Ok(ingest::submit(&state.service, entry, checked, Some(cancel.clone()), Some(room)).await?)
    }
    .await;
    match queued {
        Err(e) => ready(vec![error_line(line, Some(frame_id), &e)]),
        Ok(rx) => Box::pin(async move {
            match ingest::applied(rx).await {
                Ok(deltas) => deltas.iter().map(|d| serde_json::to_string(d).unwrap_or_default()).collect(),
                Err(e) => vec![error_line(line, Some(frame_id), &ApiError::from(e))],
            }
        }),
    }
}

/// Reads messages from `input` until it ends (or errs), writing answers to `output` in
/// input order. Returns when everything sent has been answered or the client has gone.
pub async fn run<S>(state: SharedState, entry: Arc<SessionEntry>, input: S, output: mpsc::Sender<String>)
where
    S: Stream<Item = Result<String, ApiError>> + Unpin,
{
    let cancel = cancel_flag();
    // On shutdown stop reading, answer what was accepted, and end the response.
    let closing = state.service.closed();
    tokio::pin!(closing);
    let mut input = input;
    let mut pending: VecDeque<Answer> = VecDeque::new();
    let mut line = 0usize;
    let mut input_done = false;
    loop {
        if input_done && pending.is_empty() {
            return;
        }
        tokio::select! {
            // Answer the oldest first: keeps output order and bounds memory.
            biased;
            _ = output.closed() => return,
            _ = &mut closing, if !input_done => input_done = true,
            lines = async { pending.front_mut().expect("guarded by the branch condition").await }, if !pending.is_empty() => {
                pending.pop_front();
                for l in lines {
                    if output.send(l).await.is_err() {
                        return;
                    }
                }
            }
            next = input.next(), if !input_done && pending.len() < MAX_IN_FLIGHT => match next {
                None => input_done = true,
                Some(Err(e)) => {
                    line += 1;
                    pending.push_back(ready(vec![error_line(line, None, &e)]));
                    input_done = true;
                }
                Some(Ok(text)) => {
                    line += 1;
                    if !text.trim().is_empty() {
                        let answer = accept(&state, &entry, &cancel, line, &text).await;
                        pending.push_back(answer);
                    }
                }
            },
        }
    }
}

/// Splits a byte stream into lines (`\n`, optional `\r`), refusing lines over `max_line`.
///
/// Linear in the bytes received: each byte is scanned for a newline once (`scanned` marks
/// how far), lines are sliced out without moving the rest (`start`), and the buffer is
/// compacted only before it grows, once per chunk. The limit holds while reading: no more
/// than `max_line` bytes plus one chunk of an unfinished line are ever buffered.
pub fn ndjson_lines<B, E>(body: B, max_line: usize) -> impl Stream<Item = Result<String, ApiError>> + Unpin
where
    B: Stream<Item = Result<axum::body::Bytes, E>> + Unpin,
    E: std::fmt::Display,
{
    struct State<B> {
        body: B,
        buf: Vec<u8>,
        /// Where the current (unfinished) line begins in `buf`.
        start: usize,
        /// `buf[..scanned]` holds no newline after `start`.
        scanned: usize,
        done: bool,
    }
    fn text(mut line: &[u8]) -> Result<String, ApiError> {
        if line.last() == Some(&b'\r') {
            line = &line[..line.len() - 1];
        }
        String::from_utf8(line.to_vec()).map_err(|_| ApiError::InvalidRequest("line is not UTF-8".into()))
    }
    let state = State { body, buf: Vec::new(), start: 0, scanned: 0, done: false };
    Box::pin(futures_util::stream::unfold(state, move |mut s| async move {
        loop {
            if let Some(rel) = s.buf[s.scanned..].iter().position(|&b| b == b'\n') {
                let end = s.scanned + rel;
                let line = &s.buf[s.start..end];
                s.start = end + 1;
                s.scanned = s.start;
                if line.len() > max_line {
                    s.done = true;
                    s.buf.clear();
                    (s.start, s.scanned) = (0, 0);
                    return Some((Err(ApiError::PayloadTooLarge { limit: max_line }), s));
                }
                let item = text(line);
                return Some((item, s));
            }
            s.scanned = s.buf.len();
            if s.buf.len() - s.start > max_line {
                s.done = true;
                s.buf.clear();
                (s.start, s.scanned) = (0, 0);
                return Some((Err(ApiError::PayloadTooLarge { limit: max_line }), s));
            }
            if s.done {
                if s.start == s.buf.len() {
                    return None;
                }
                let item = text(&s.buf[s.start..]);
                s.start = s.buf.len();
                return Some((item, s));
            }
            if s.start > 0 {
                s.buf.drain(..s.start);
                s.scanned -= s.start;
                s.start = 0;
            }
            match s.body.next().await {
                Some(Ok(chunk)) => s.buf.extend_from_slice(&chunk),
                Some(Err(e)) => {
                    s.done = true;
                    s.buf.clear();
                    (s.start, s.scanned) = (0, 0);
                    return Some((Err(ApiError::InvalidRequest(format!("reading the request body failed: {e}"))), s));
                }
                None => s.done = true,
            }
        }
    }))
}
