//! `GET /v1/sessions/{id}/events`: Server-Sent Events of graph deltas. Each event's id is
//! the delta's `seq`; reconnecting with `Last-Event-ID` (or `?last_event_id=`) replays the
//! stored events after it (the newest --event-buffer per session) and then follows live.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;

use crate::server::dto::ErrorBody;
use crate::server::error::ApiError;
use crate::server::state::SharedState;
use crate::service::events::Event;
use crate::service::SessionEntry;

#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct EventsQuery {
    /// Same as the `Last-Event-ID` header (the header wins).
    #[param(maximum = 18446744073709551615usize)]
    pub last_event_id: Option<u64>,
}

/// The resume header, described for the document (the handler reads the raw header).
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)]
struct EventsHeaders {
    /// Resume after this event id.
    #[param(rename = "Last-Event-ID", nullable = false, maximum = 18446744073709551615usize)]
    last_event_id: Option<u64>,
}

/// One Server-Sent Event as the stream carries it: `event: delta`, `id: <seq>`, `data:` the
/// `FrameDelta` as JSON. Described by hand for `contentSchema`, which utoipa lacks.
pub struct DeltaEvent;

impl utoipa::PartialSchema for DeltaEvent {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, Type};
        let data = ObjectBuilder::new().schema_type(Type::String).content_media_type("application/json").extensions(
            Some(utoipa::openapi::extensions::Extensions::from_iter([(
                "contentSchema",
                serde_json::json!({"$ref": "#/components/schemas/FrameDelta"}),
            )])),
        );
        ObjectBuilder::new()
            .property("event", ObjectBuilder::new().schema_type(Type::String).enum_values(Some(["delta"])))
            .property("id", ObjectBuilder::new().schema_type(Type::String).pattern(Some("^[0-9]+$")))
            .property("data", data)
            .required("event")
            .required("id")
            .required("data")
            .into()
    }
}

impl utoipa::ToSchema for DeltaEvent {}

struct Follow {
    entry: Arc<SessionEntry>,
    backlog: VecDeque<Event>,
    live: Option<tokio::sync::broadcast::Receiver<Event>>,
    last_sent: u64,
}

fn sse(e: &Event) -> SseEvent {
    SseEvent::default().id(e.id.to_string()).event("delta").data(&*e.data)
}

fn follow(entry: Arc<SessionEntry>, after: Option<u64>) -> impl Stream<Item = Result<SseEvent, Infallible>> {
    let sub = entry.events.subscribe(after);
    if sub.gap {
        tracing::warn!(session = %entry.id, ?after, "events requested are older than the ring holds; replaying what is kept");
    }
    let state = Follow { backlog: sub.backlog.into(), live: sub.live, last_sent: after.unwrap_or(0), entry };
    futures_util::stream::unfold(state, |mut s| async move {
        loop {
            if let Some(e) = s.backlog.pop_front() {
                s.last_sent = e.id;
                return Some((Ok(sse(&e)), s));
            }
            let rx = s.live.as_mut()?;
            match rx.recv().await {
                // The backlog and the live feed overlap by construction; skip what was sent.
                Ok(e) if e.id <= s.last_sent => continue,
                Ok(e) => {
                    s.last_sent = e.id;
                    return Some((Ok(sse(&e)), s));
                }
                // Too slow for the live feed: refill from the ring after the last one sent.
                Err(RecvError::Lagged(_)) => {
                    let sub = s.entry.events.subscribe(Some(s.last_sent));
                    s.backlog = sub.backlog.into();
                    s.live = sub.live;
                }
                Err(RecvError::Closed) => return None,
            }
        }
    })
}

/// Follow a session's graph deltas (`text/event-stream`, event name `delta`, data a
/// `FrameDelta`, id its `seq`).
#[utoipa::path(get, path = "/v1/sessions/{id}/events", tag = "frames",
    params(("id" = String, Path, description = "Session id"), EventsQuery, EventsHeaders),
    responses(
        (status = 200, description = "Event stream of deltas", content((DeltaEvent = "text/event-stream"))),
        (status = 400, body = ErrorBody),
        (status = 404, body = ErrorBody),
    ))]
pub async fn events(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let entry = state.service.session(&id)?;
    let query = query.map_err(|e| ApiError::InvalidRequest(e.body_text()))?;
    let header = match headers.get("last-event-id") {
        Some(v) => Some(
            v.to_str()
                .ok()
                .and_then(|s| s.trim().parse::<u64>().ok())
                .ok_or_else(|| ApiError::InvalidRequest("Last-Event-ID must be an event id (a number)".into()))?,
        ),
        None => None,
    };
    let after = header.or(query.last_event_id);
    let events = futures_util::StreamExt::take_until(follow(entry, after), state.service.closed());
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))).into_response())
}
