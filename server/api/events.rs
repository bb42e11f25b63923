//! `GET /api/v1/events`: the hub's messages as Server-Sent Events, for plant systems that do
//! not speak WebSocket. The same typed messages as the WebSocket stream (web/PROTOCOL.md), one
//! per SSE event: `id: <run>-<seq>`, `event: <type>`, `data: <the message's JSON>`.
//!
//! - *Filters*: `?types=job_event,estop` (names from [`Event::KINDS`]; an unknown one is
//!   refused 400, named) and `?job=17` (only messages of that job).
//! - *Resuming*: the `Last-Event-ID` header (sent by every EventSource on reconnect) or
//!   `?after=<id>` asks for everything after that id: what the hub still retains
//!   ([`crate::hub::Retention`]) is sent first, then the live messages, none twice. Without
//!   either the stream starts with the next live message.
//! - *Gaps are said, never silent*: when messages after the id are no longer retained, when
//!   the id is from another server run (the run part differs: sequence numbers restart each
//!   run), or when the client fell so far behind that the ring no longer has what it missed,
//!   a `gap` event ([`Gap`]) says so, with how many were lost, before what follows. Its id is
//!   the position after the gap, so a client that reconnects then is not told twice.
//! - A comment (`: keep-alive`) every [`KEEP_ALIVE`] without an event keeps proxies and the
//!   connection's idle timeout from closing a quiet stream. The stream ends when the server
//!   stops ([`crate::hub::Hub::close`]).
//!
//! Any token may read it (viewer role); like every route it is rate limited per token, and
//! refusals are audited. This module only reads the hub: it never publishes.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::sse::{self, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;
use tokio::sync::broadcast::error::RecvError;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::Caller;
use super::openapi::ErrorBody;
use super::{ApiError, AppState};
use crate::hub::Hub;
use crate::protocol::{Event, Published};

/// Time without an event after which a keep-alive comment is sent.
pub const KEEP_ALIVE: std::time::Duration = std::time::Duration::from_secs(15);

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(events))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct EventsParams {
    /// Only these message types, comma-separated (e.g. `job_event,estop`); default all.
    types: Option<String>,
    /// Only messages of this job (`job_event`, `trajectory`, `range_reading`, and a
    /// `snapshot` whose active job it is).
    job: Option<i64>,
    /// Resume after this event id (`<run>-<seq>`, or a bare `<seq>` of this run); the
    /// `Last-Event-ID` header, when present, wins.
    after: Option<String>,
}

/// Why a `gap` event was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum GapReason {
    /// Messages after the id asked for are older than the retention: `lost` of them.
    Retention,
    /// The id is from another server run; the stream goes on from the oldest message of
    /// this run still retained (`lost`: this run's messages no longer retained).
    RunChanged,
    /// The id's sequence number is ahead of this run's newest message (not an id of this
    /// run); handled as `run_changed`.
    UnknownId,
    /// The client read so slowly that `lost` messages left the retention before it got them.
    Lagged,
}

/// The data of a `gap` event: messages the client will never get on this stream.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Gap {
    pub reason: GapReason,
    /// Messages (of every type, before filtering) lost in the gap.
    pub lost: u64,
    /// The id the client asked to resume after, if it asked.
    pub asked: Option<String>,
    /// This server run's id (the part before `-` in every event id).
    pub run: String,
}

/// Where a client asked to start.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Start {
    /// No id: the next live message.
    Live,
    /// After this sequence number of this run.
    After(u64),
    /// An id this run cannot place: from the oldest retained message, with a gap.
    Elsewhere(GapReason),
}

/// Places an event id (`<run>-<seq>` or a bare `<seq>`) in this run, `last_seq` being the
/// newest sequence number published.
fn place(id: &str, run: &str, last_seq: u64) -> Result<Start, ApiError> {
    let id = id.trim();
    let (id_run, seq) = match id.rsplit_once('-') {
        Some((r, s)) => (Some(r), s),
        None => (None, id),
    };
    let seq: u64 = seq.parse().map_err(|_| {
        ApiError::bad_request(format!(
            "event id {id:?}: expected <run>-<seq> (as this stream's ids) or a bare <seq>"
        ))
    })?;
    Ok(match id_run {
        Some(r) if r != run => Start::Elsewhere(GapReason::RunChanged),
        _ if seq > last_seq => Start::Elsewhere(GapReason::UnknownId),
        _ => Start::After(seq),
    })
}

/// The `types` filter's names, checked against [`Event::KINDS`]; `None` is every type.
fn parse_types(types: Option<&str>) -> Result<Option<Vec<&'static str>>, ApiError> {
    let Some(types) = types else {
        return Ok(None);
    };
    let mut kinds = Vec::new();
    let mut unknown = Vec::new();
    for name in types.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        match Event::KINDS.iter().find(|k| **k == name) {
            Some(k) => kinds.push(*k),
            None => unknown.push(name),
        }
    }
    if !unknown.is_empty() {
        return Err(ApiError::bad_request(format!(
            "types: unknown message type(s) {} (known: {})",
            unknown.join(", "),
            Event::KINDS.join(", ")
        )));
    }
    if kinds.is_empty() {
        return Err(ApiError::bad_request(
            "types: give at least one message type, or leave the parameter out for all",
        ));
    }
    Ok(Some(kinds))
}

/// Which messages a client wants.
#[derive(Debug, Clone)]
struct Filter {
    kinds: Option<Vec<&'static str>>,
    job: Option<i64>,
}

impl Filter {
    fn matches(&self, m: &Published) -> bool {
        self.kinds
            .as_ref()
            .is_none_or(|k| k.contains(&m.event.kind()))
            && self.job.is_none_or(|j| m.event.job_id() == Some(j))
    }
}

/// Everything the route answers, as Server-Sent Events (`text/event-stream`): each hub
/// message as `id: <run>-<seq>`, `event: <type>`, `data: <JSON>` (web/PROTOCOL.md), filtered
/// by `types` and `job`; with `Last-Event-ID` (or `after`), first what the hub retained after
/// that id; a `gap` event (data: `Gap`) where messages were lost or the server run changed;
/// a `: keep-alive` comment every 15 s without events.
/// One event of the stream as it is written (`id:`, `event:` and `data:` lines); the
/// document describes each event with it (OpenAPI 3.1's reading of an event stream's schema).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct ServerSentEvent {
    /// `<run>-<seq>`: send it back as `Last-Event-ID` to resume after this event.
    pub id: String,
    /// The message's `type` (`job_event`, `lease`, ...), or `gap`.
    pub event: String,
    /// The message's JSON, exactly as the WebSocket stream sends it (a `Gap` for `gap`).
    pub data: String,
}

#[utoipa::path(
    get,
    path = "/events",
    operation_id = "events",
    tag = "events",
    params(
        EventsParams,
        ("Last-Event-ID" = Option<String>, Header, description = "Resume after this event id (sent by EventSource on reconnect)"),
    ),
    responses(
        (status = 200, description = "The event stream: each event's `data` is one stream message's JSON (its `event` the message's `type`); `gap` events carry a `Gap`; comments keep the connection alive", content_type = "text/event-stream", body = ServerSentEvent),
        (status = 400, description = "An unknown message type, a malformed event id, or an unknown query parameter", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 429, description = "Too many requests from this token", body = ErrorBody),
    )
)]
async fn events(
    caller: Caller,
    State(state): State<AppState>,
    headers: HeaderMap,
    q: Result<Query<EventsParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    match open(&state, &headers, q) {
        Ok(response) => Ok(response),
        // A refused read is audited like every refusal.
        Err(e) => Err(super::auth::refuse(&state, caller.actor(), "GET /api/v1/events", e).await),
    }
}

/// Checks the query and the `Last-Event-ID`, and opens the stream.
fn open(
    state: &AppState,
    headers: &HeaderMap,
    q: Result<Query<EventsParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let filter = Filter {
        kinds: parse_types(q.types.as_deref())?,
        job: q.job,
    };
    let header = headers
        .get("last-event-id")
        .map(|v| {
            v.to_str().map(str::to_string).map_err(|_| {
                ApiError::bad_request("Last-Event-ID: not visible ASCII text".to_string())
            })
        })
        .transpose()?;
    let asked = header.or(q.after).filter(|id| !id.trim().is_empty());
    let hub = state.runtime.hub.clone();
    let start = match &asked {
        Some(id) => place(id, hub.run(), hub.last_seq())?,
        None => Start::Live,
    };
    let stream = EventStream::open(hub, filter, start, asked);
    let body = futures_util::stream::unfold(stream, |mut s| async move {
        let event = s.next().await?;
        Some((Ok::<_, Infallible>(event), s))
    });
    let mut response = Sse::new(body)
        .keep_alive(KeepAlive::new().interval(KEEP_ALIVE).text("keep-alive"))
        .into_response();
    // Proxies must not buffer or cache the stream.
    response.headers_mut().insert(
        axum::http::header::CACHE_CONTROL,
        axum::http::HeaderValue::from_static("no-cache"),
    );
    debug_assert_eq!(response.status(), StatusCode::OK);
    Ok(response)
}

/// One thing to send, queued before the live messages.
enum Queued {
    Gap(Gap, u64),
    Message(Arc<Published>),
}

/// One client's stream: queued catch-up first, then the hub's live messages; its position is
/// the last sequence number it has been given (or passed over by the filter or a gap).
struct EventStream {
    hub: Hub,
    filter: Filter,
    queued: VecDeque<Queued>,
    live: broadcast::Receiver<Arc<Published>>,
    position: u64,
    closed: Pin<Box<dyn Future<Output = ()> + Send>>,
}

impl EventStream {
    fn open(hub: Hub, filter: Filter, start: Start, asked: Option<String>) -> EventStream {
        let (after, gap_reason) = match start {
            Start::Live => (None, None),
            Start::After(seq) => (Some(seq), Some(GapReason::Retention)),
            Start::Elsewhere(reason) => (Some(0), Some(reason)),
        };
        let closing = hub.clone();
        let mut stream = EventStream {
            live: hub.subscribe(),
            hub,
            filter,
            queued: VecDeque::new(),
            position: 0,
            closed: Box::pin(async move { closing.closed().await }),
        };
        match after {
            None => {
                // Nothing retained is wanted: a receiver and the position, under the lock.
                let resume = stream.hub.resume(u64::MAX);
                stream.live = resume.live;
                stream.position = resume.last_seq;
            }
            Some(after) => {
                stream.position = after;
                let reason = gap_reason.unwrap_or(GapReason::Retention);
                // Another run's id is a gap even when nothing of this run is lost.
                let always = reason != GapReason::Retention;
                stream.catch_up(reason, asked, always);
            }
        }
        stream
    }

    /// Queues what the hub retains after the position (a gap first if some of it is gone)
    /// and takes a fresh live receiver, both under the hub's lock.
    fn catch_up(&mut self, reason: GapReason, asked: Option<String>, always_gap: bool) {
        let resume = self.hub.resume(self.position);
        self.live = resume.live;
        if resume.lost > 0 || always_gap {
            self.position += resume.lost;
            let gap = Gap {
                reason,
                lost: resume.lost,
                asked,
                run: self.hub.run().to_string(),
            };
            self.queued.push_back(Queued::Gap(gap, self.position));
        }
        for m in resume.missed {
            self.queued.push_back(Queued::Message(m));
        }
        self.position = self.position.max(resume.last_seq);
    }

    fn id(&self, seq: u64) -> String {
        format!("{}-{seq}", self.hub.run())
    }

    /// The next event to send; `None` when the server stops.
    async fn next(&mut self) -> Option<sse::Event> {
        loop {
            if let Some(q) = self.queued.pop_front() {
                match q {
                    Queued::Gap(gap, at) => {
                        let data = serde_json::to_string(&gap).unwrap_or_default();
                        return Some(
                            sse::Event::default()
                                .id(self.id(at))
                                .event("gap")
                                .data(data),
                        );
                    }
                    Queued::Message(m) if self.filter.matches(&m) => return Some(self.event(&m)),
                    Queued::Message(_) => continue,
                }
            }
            tokio::select! {
                _ = self.closed.as_mut() => return None,
                received = self.live.recv() => match received {
                    // Already queued from the ring, or already sent.
                    Ok(m) if m.seq <= self.position => {}
                    Ok(m) => {
                        self.position = m.seq;
                        if self.filter.matches(&m) {
                            return Some(self.event(&m));
                        }
                    }
                    Err(RecvError::Lagged(_)) => self.catch_up(GapReason::Lagged, None, false),
                    Err(RecvError::Closed) => return None,
                },
            }
        }
    }

    fn event(&self, m: &Published) -> sse::Event {
        sse::Event::default()
            .id(self.id(m.seq))
            .event(m.event.kind())
            .data(&m.json)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_placed_in_this_run_or_said_to_be_elsewhere() {
        assert_eq!(place("ab12cd34-5", "ab12cd34", 9).unwrap(), Start::After(5));
        assert_eq!(place("7", "ab12cd34", 9).unwrap(), Start::After(7));
        assert_eq!(
            place("00000000-5", "ab12cd34", 9).unwrap(),
            Start::Elsewhere(GapReason::RunChanged)
        );
        assert_eq!(
            place("ab12cd34-10", "ab12cd34", 9).unwrap(),
            Start::Elsewhere(GapReason::UnknownId)
        );
        let e = place("ab12cd34-x", "ab12cd34", 9).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
    }

    #[test]
    fn unknown_types_are_named() {
        let e = parse_types(Some("estop,teleport,job_event,warp")).unwrap_err();
        assert!(
            e.message.contains("teleport, warp") && e.message.contains("joint_state"),
            "{}",
            e.message
        );
        assert_eq!(
            parse_types(Some("estop, job_event")).unwrap(),
            Some(vec!["estop", "job_event"])
        );
        assert!(parse_types(Some(",")).is_err());
        assert_eq!(parse_types(None).unwrap(), None);
    }
}
