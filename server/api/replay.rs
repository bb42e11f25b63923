//! Replay over HTTP (viewer role; the playback is `record::playback`, the sessions
//! `record::sessions`): translation only, from requests to playback calls and from
//! [`PlaybackError`]s and [`SessionError`]s to [`ApiError`]s.
//!
//! - `POST /recordings/{id}/replay` opens a session on a closed (or recovered) recording,
//!   paused at its start.
//! - `GET /replays/{id}` tells where it is, `POST /replays/{id}` plays, pauses, sets the speed
//!   or seeks, `DELETE /replays/{id}` ends it, and `GET /replays/{id}/stream` is its WebSocket
//!   (the live stream's protocol and token handshake, fed by the session's own cell).
//! - `GET`/`POST /replay` is the same for the one session of `tubedock replay FILE` (the
//!   server's pinned session; 404 on a live server).
//!
//! Every route answers one document, [`ReplayView`]: the session and, beside it, the
//! playback's [`Status`]. A session moves nothing: the live cell, its hub and its lease are
//! never touched. A session belongs to its opener: another viewer controlling, ending or
//! streaming it is refused 403 (admins excepted). Every refusal here is audited
//! (`recording.replay`, `replay.show`, `replay.control`, `replay.close`, `replay.stream`).
//! Under `tubedock replay` every call that could command anything is refused 409
//! ([`read_only`]).

use std::sync::Arc;

use axum::extract::{Path, Request, State};
use axum::http::{Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::{Caller, audit_ok, refuse};
use super::openapi::ErrorBody;
use super::{ApiError, ApiJson, AppState};
use crate::record::catalog;
use crate::record::playback::{Command, PlaybackError, Status};
use crate::record::sessions::{ReplaySession, SessionError};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(open_replay))
        .routes(routes!(show_replay, control_replay, close_replay))
        .routes(routes!(replay_stream))
        .routes(routes!(show_pinned, control_pinned))
}

/// A replay session and where its playback is: what every replay route answers.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ReplayView {
    /// The session's id.
    pub session: u64,
    /// The recording it plays (`null`: the file `tubedock replay` was given).
    pub recording: Option<i64>,
    /// Who opened it (only they, or an admin, may drive, end or stream it).
    pub opened_by: String,
    /// Clients on its stream (`stream_url`) now.
    pub clients: usize,
    pub control_url: String,
    pub stream_url: String,
    #[serde(flatten)]
    pub status: Status,
}

impl ReplayView {
    fn of(s: &ReplaySession, status: Status) -> ReplayView {
        ReplayView {
            session: s.id,
            recording: s.recording_id,
            opened_by: s.opened_by.clone(),
            clients: s.clients(),
            control_url: format!("/api/v1/replays/{}", s.id),
            stream_url: format!("/api/v1/replays/{}/stream", s.id),
            status,
        }
    }

    fn now(s: &ReplaySession) -> ReplayView {
        ReplayView::of(s, s.playback.status())
    }
}

/// A playback control request: `{"action":"play"}`, `{"action":"pause"}`,
/// `{"action":"speed","speed":2.0}` (0.1 to 10) or `{"action":"seek","t_ms":...}` (a log time
/// in the recording, ms since the Unix epoch).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlBody {
    /// `play`, `pause`, `speed` or `seek`.
    pub action: String,
    /// For `speed`: times faster than recorded, 0.1 to 10.
    pub speed: Option<f64>,
    /// For `seek`: the log time to go to, ms since the Unix epoch.
    pub t_ms: Option<i64>,
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

fn conflict(message: String) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "conflict", message)
}

/// The command a control request names; an unknown action or a missing field is refused
/// (422) naming the field (the ranges are the playback's to check).
fn command_of(body: &ControlBody) -> Result<Command, ApiError> {
    Ok(match body.action.as_str() {
        "play" => Command::Play,
        "pause" => Command::Pause,
        "speed" => match body.speed {
            Some(x) => Command::Speed(x),
            None => return Err(invalid("speed: missing for action \"speed\"".into())),
        },
        "seek" => match body.t_ms {
            Some(t_ms) => Command::Seek { t_ms },
            None => return Err(invalid("t_ms: missing for action \"seek\"".into())),
        },
        other => {
            return Err(invalid(format!(
                "action: unknown action {other:?} (play, pause, speed, seek)"
            )));
        }
    })
}

impl From<PlaybackError> for ApiError {
    fn from(e: PlaybackError) -> ApiError {
        match e {
            PlaybackError::Speed { .. } | PlaybackError::SeekOutside { .. } => {
                invalid(e.to_string())
            }
            PlaybackError::File(_) | PlaybackError::Cell(_) => {
                conflict(format!("the recording cannot be replayed: {e}"))
            }
            PlaybackError::Worker(_) | PlaybackError::Stopped => ApiError::internal(e),
        }
    }
}

/// Opens a replay session on a recording, paused at its start (201): the [`ReplayView`]. The
/// viewer watches it on `stream_url` and drives it on `control_url`. Refused while the file is
/// still being written, when it cannot be read, or when the server already keeps its most
/// sessions (4; an unwatched session ends after 120 s without a control call).
#[utoipa::path(
    post,
    path = "/recordings/{id}/replay",
    operation_id = "open_replay",
    tag = "recordings",
    params(("id" = i64, Path, description = "The recording's id", example = 1)),
    responses(
        (status = 201, description = "The session, paused at the recording's start", body = ReplayView),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The stored path would leave the recordings folder", body = ErrorBody),
        (status = 404, description = "No such recording", body = ErrorBody),
        (status = 409, description = "The recording is still being written, cannot be read, or too many sessions are open", body = ErrorBody),
        (status = 410, description = "The file is no longer on disk", body = ErrorBody),
    )
)]
async fn open_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<(StatusCode, axum::Json<ReplayView>), ApiError> {
    const ACTION: &str = "recording.replay";
    let opened = async {
        let Path(id) = p?;
        let row = super::recordings::find(&state, id).await?;
        if row.state == "open" {
            return Err(conflict(format!(
                "recording {id} is still being written (state open): it can be replayed once it is closed (on rotation or when the server stops), or downloaded now"
            )));
        }
        let dir = crate::record::recordings_dir(state.store.path());
        let path = catalog::resolve(&dir, &row.path)
            .map_err(|e| ApiError::new(StatusCode::FORBIDDEN, "path_refused", e.to_string()))?;
        if !path.is_file() {
            return Err(ApiError::new(
                StatusCode::GONE,
                "file_missing",
                format!("recording {id}'s file {} is no longer on disk", row.path),
            ));
        }
        state
            .replays
            .open(&path, id, caller.name.clone())
            .await
            .map(|session| (session, id))
            .map_err(|e| match e {
                SessionError::Full { .. } => conflict(e.to_string()),
                SessionError::Playback(e) => {
                    conflict(format!("recording {id} cannot be replayed: {e}"))
                }
            })
    }
    .await;
    match opened {
        Ok((session, id)) => {
            let details = json!({"session": session.id});
            audit_ok(&state, &caller, ACTION, format!("recording/{id}"), details).await;
            Ok((StatusCode::CREATED, axum::Json(ReplayView::now(&session))))
        }
        Err(e) => Err(refuse(&state, caller.actor(), ACTION, e).await),
    }
}

fn session_of(
    state: &AppState,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<Arc<ReplaySession>, ApiError> {
    let Path(id) = p?;
    state.replays.get(id).ok_or_else(|| {
        ApiError::not_found(format!("no replay session {id} (ended, or never opened)"))
    })
}

fn pinned_of(state: &AppState) -> Result<Arc<ReplaySession>, ApiError> {
    state.replays.pinned().ok_or_else(|| {
        ApiError::not_found(
            "this server replays no file (`tubedock replay FILE` does; here, open a recording with POST /api/v1/recordings/{id}/replay)",
        )
    })
}

/// Refuses (403) anyone but the session's opener or an admin; `what` says what was refused.
fn check_owner(caller: &Caller, s: &ReplaySession, what: &str) -> Result<(), ApiError> {
    if s.may_be_used_by(
        &caller.name,
        caller.role == crate::store::tokens::Role::Admin,
    ) {
        return Ok(());
    }
    Err(ApiError::new(
        StatusCode::FORBIDDEN,
        "forbidden",
        format!(
            "{} may not {what} replay session {}: it was opened by {} (only its opener or an admin may)",
            caller.name, s.id, s.opened_by
        ),
    ))
}

async fn show(
    state: &AppState,
    caller: &Caller,
    session: Result<Arc<ReplaySession>, ApiError>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    match session {
        Ok(s) => Ok(axum::Json(ReplayView::now(&s))),
        Err(e) => Err(refuse(state, caller.actor(), "replay.show", e).await),
    }
}

async fn control(
    state: &AppState,
    caller: &Caller,
    session: Result<Arc<ReplaySession>, ApiError>,
    body: Result<ApiJson<ControlBody>, ApiError>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    const ACTION: &str = "replay.control";
    let done = async {
        let session = session?;
        check_owner(caller, &session, "control")?;
        let ApiJson(body) = body?;
        let status = session.playback.apply(command_of(&body)?).await?;
        Ok::<_, ApiError>((ReplayView::of(&session, status), body.action))
    }
    .await;
    match done {
        Ok((view, action)) => {
            let target = format!("replay/{}", view.session);
            audit_ok(state, caller, ACTION, target, json!({"action": action})).await;
            Ok(axum::Json(view))
        }
        Err(e) => Err(refuse(state, caller.actor(), ACTION, e).await),
    }
}

/// A replay session: where playback is (file, start/end/position in ms since the epoch,
/// playing, speed, ended, jobs with their phases), who opened it, its stream clients.
#[utoipa::path(
    get,
    path = "/replays/{id}",
    operation_id = "show_replay",
    tag = "recordings",
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    responses(
        (status = 200, description = "The session", body = ReplayView),
        (status = 400, description = "The id is not a non-negative integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
    )
)]
async fn show_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    show(&state, &caller, session_of(&state, p)).await
}

/// Plays, pauses, sets the speed (0.1 to 10) or seeks (a log time in the recording, ms since
/// the epoch) a replay session; answers the session with its new status. A seek sends its
/// viewers a snapshot with the arm where it was.
#[utoipa::path(
    post,
    path = "/replays/{id}",
    operation_id = "control_replay",
    tag = "recordings",
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    request_body = ControlBody,
    responses(
        (status = 200, description = "The session with its new status", body = ReplayView),
        (status = 400, description = "The id is not a non-negative integer, or malformed JSON", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The session was opened by another caller (only its opener or an admin may control it)", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
        (status = 413, description = "Body over 1 MiB", body = ErrorBody),
        (status = 415, description = "Body not JSON", body = ErrorBody),
        (status = 422, description = "An unknown action or field, a speed out of 0.1..10, a time outside the recording", body = ErrorBody),
    )
)]
async fn control_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
    body: Result<ApiJson<ControlBody>, ApiError>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    control(&state, &caller, session_of(&state, p), body).await
}

/// `tubedock replay FILE`'s session (the server's pinned one): the same document as `GET
/// /replays/{id}`'s. A live server has none (404).
#[utoipa::path(
    get,
    path = "/replay",
    operation_id = "show_pinned_replay",
    tag = "recordings",
    responses(
        (status = 200, description = "The session", body = ReplayView),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "This server replays no file", body = ErrorBody),
    )
)]
async fn show_pinned(
    caller: Caller,
    State(state): State<AppState>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    show(&state, &caller, pinned_of(&state)).await
}

/// Plays, pauses, sets the speed or seeks `tubedock replay FILE`'s session, as `POST
/// /replays/{id}` does. A live server has none (404).
#[utoipa::path(
    post,
    path = "/replay",
    operation_id = "control_pinned_replay",
    tag = "recordings",
    request_body = ControlBody,
    responses(
        (status = 200, description = "The session with its new status", body = ReplayView),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The session was opened by another caller (only its opener or an admin may control it)", body = ErrorBody),
        (status = 404, description = "This server replays no file", body = ErrorBody),
        (status = 413, description = "Body over 1 MiB", body = ErrorBody),
        (status = 415, description = "Body not JSON", body = ErrorBody),
        (status = 422, description = "An unknown action or field, a speed out of 0.1..10, a time outside the recording", body = ErrorBody),
    )
)]
async fn control_pinned(
    caller: Caller,
    State(state): State<AppState>,
    body: Result<ApiJson<ControlBody>, ApiError>,
) -> Result<axum::Json<ReplayView>, ApiError> {
    control(&state, &caller, pinned_of(&state), body).await
}

/// Ends a replay session at once (its streams close). `tubedock replay`'s own session ends
/// only with the server (409).
#[utoipa::path(
    delete,
    path = "/replays/{id}",
    operation_id = "close_replay",
    tag = "recordings",
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    responses(
        (status = 200, description = "Ended: `{closed}`", body = super::openapi::JsonObject),
        (status = 400, description = "The id is not a non-negative integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The session was opened by another caller (only its opener or an admin may end it)", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
        (status = 409, description = "The session is `tubedock replay`'s own: it ends with the server", body = ErrorBody),
    )
)]
async fn close_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<super::openapi::JsonObject>, ApiError> {
    const ACTION: &str = "replay.close";
    let closed = session_of(&state, p).and_then(|s| {
        check_owner(&caller, &s, "end")?;
        if state.replays.is_pinned(s.id) {
            return Err(conflict(format!(
                "replay session {} is this server's own (tubedock replay): it ends with the server",
                s.id
            )));
        }
        state.replays.remove(s.id);
        Ok(s.id)
    });
    match closed {
        Ok(id) => {
            audit_ok(&state, &caller, ACTION, format!("replay/{id}"), json!({})).await;
            Ok(axum::Json(super::openapi::JsonObject(
                json!({"closed": id}),
            )))
        }
        Err(e) => Err(refuse(&state, caller.actor(), ACTION, e).await),
    }
}

/// A replay session's stream (WebSocket): the live stream's protocol — send
/// `{"type":"auth","token":"..."}` first; then a `snapshot` and the recording's messages as
/// playback reaches them. Closed when the session ends. Only the session's opener (or an
/// admin) may stream it: anyone else gets an `error` message with code `forbidden` (403) and
/// the close code 4403.
#[utoipa::path(
    get,
    path = "/replays/{id}/stream",
    operation_id = "replay_stream",
    tag = "viewer",
    security(()),
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "Not a WebSocket upgrade request, or the id is not a non-negative integer", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
        (status = 426, description = "The connection cannot be upgraded", body = ErrorBody),
        (status = 503, description = "Too many stream sockets are waiting for their auth message", body = ErrorBody),
    )
)]
async fn replay_stream(
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
    ws: Result<
        axum::extract::ws::WebSocketUpgrade,
        axum::extract::ws::rejection::WebSocketUpgradeRejection,
    >,
) -> Result<Response, ApiError> {
    let session = session_of(&state, p)?;
    let (ws, slot) = super::stream::limit_upgrade(&state, ws)?;
    Ok(ws.on_upgrade(move |mut socket| async move {
        let Some(caller) = super::stream::authenticate(&mut socket, &state, slot).await else {
            return;
        };
        if let Err(e) = check_owner(&caller, &session, "stream") {
            let refusal = crate::protocol::Event::error(e.code, e.message.clone());
            refuse(&state, caller.actor(), "replay.stream", e).await;
            let _ = socket
                .send(axum::extract::ws::Message::Text(refusal.to_json().into()))
                .await;
            let _ = socket
                .send(axum::extract::ws::Message::Close(Some(
                    axum::extract::ws::CloseFrame {
                        code: 4403,
                        reason: "forbidden".into(),
                    },
                )))
                .await;
            return;
        }
        let _client = session.client();
        let runtime = session.playback.runtime.clone();
        let config = state.stream.config;
        super::stream::stream_runtime(socket, runtime, config, session.ended()).await;
    }))
}

/// `tubedock replay`'s app: every call that could command anything is refused (409): a replay
/// moves nothing. Reads pass, and so do the controls of its session (`POST /api/v1/replay`
/// and `POST /api/v1/replays/{id}`).
pub fn read_only(app: axum::Router) -> axum::Router {
    app.layer(axum::middleware::from_fn(refuse_commands))
        .layer(axum::middleware::from_fn(super::headers::security_headers))
}

async fn refuse_commands(request: Request, next: Next) -> Response {
    let path = request.uri().path();
    let reading = matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    );
    let controlling = *request.method() == Method::POST
        && (path == "/api/v1/replay"
            || path
                .strip_prefix("/api/v1/replays/")
                .is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit())));
    if path.starts_with("/api/") && !reading && !controlling {
        let message = format!(
            "this server replays a recording: {} {path} is refused (nothing can be commanded in replay)",
            request.method()
        );
        return ApiError::new(StatusCode::CONFLICT, "replay", message).into_response();
    }
    next.run(request).await
}
