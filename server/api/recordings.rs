//! Recordings (viewer role): `GET /recordings` (newest first; filters `since_ms`, `until_ms`
//! (time-range overlap), `state`, `job`; `cursor`, `limit`), `GET /recordings/{id}` and `GET
//! /recordings/{id}/file` (the MCAP file, streamed). Paths in the table are relative to the
//! recordings folder beside the database; one that would lead outside it is refused (403),
//! never opened.
//!
//! Replay in the browser (viewer role; see `record::sessions`): `POST /recordings/{id}/replay`
//! opens a session on a closed (or recovered) recording, paused at its start; `GET /replays/{id}`
//! tells where it is (the document of `tubedock replay`'s `GET /replay`), `POST /replays/{id}`
//! plays, pauses, sets the speed or seeks, `DELETE /replays/{id}` ends it, and `GET
//! /replays/{id}/stream` is its WebSocket (the live stream's protocol and token handshake, fed
//! by the session's own cell). A session moves nothing: the live cell, its hub and its lease
//! are never touched. A session belongs to its opener: another viewer controlling, ending or
//! streaming it is refused 403 (admins excepted). Every refusal here is audited
//! (`recording.replay`, `replay.control`, `replay.close`, `replay.stream`, ...).

use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};
use tokio::io::AsyncReadExt;
use utoipa::IntoParams;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::{Caller, audit_ok, refuse};
use super::openapi::{ErrorBody, JsonObject};
use super::{ApiError, ApiJson, AppState};
use crate::record::catalog::{self, ListQuery, RecordingRow};
use crate::record::replay::{ControlBody, Playback};
use crate::record::sessions::ReplaySession;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(one))
        .routes(routes!(download))
        .routes(routes!(open_replay))
        .routes(routes!(show_replay, control_replay, close_replay))
        .routes(routes!(replay_stream))
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

fn row_json(r: &RecordingRow) -> Value {
    json!({
        "id": r.id, "path": r.path, "state": r.state,
        "started_ms": r.started_ms, "ended_ms": r.ended_ms,
        "size_bytes": r.size_bytes, "sha256": r.sha256,
        "jobs": r.jobs, "messages": r.messages, "note": r.note,
        "file_url": format!("/api/v1/recordings/{}/file", r.id),
    })
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListParams {
    since_ms: Option<i64>,
    until_ms: Option<i64>,
    state: Option<String>,
    job: Option<i64>,
    cursor: Option<i64>,
    limit: Option<usize>,
}

/// Recordings, newest first: `{"recordings":[{id, path, state, started_ms, ended_ms,
/// size_bytes, sha256, jobs, messages, note, file_url}], "next_cursor"}`.
#[utoipa::path(
    get,
    path = "/recordings",
    operation_id = "list_recordings",
    tag = "recordings",
    params(ListParams),
    responses(
        (status = 200, description = "A page of recordings", body = JsonObject),
        (status = 400, description = "An unknown or unreadable query parameter", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 422, description = "A limit, state or time range out of range", body = ErrorBody),
    )
)]
async fn list(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<ListParams>, axum::extract::rejection::QueryRejection>,
) -> Result<axum::Json<JsonObject>, ApiError> {
    let Query(q) = q?;
    let limit = q.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(invalid(format!("limit: must be 1..1000 (got {limit})")));
    }
    if let Some(s) = &q.state
        && !["open", "closed", "recovered"].contains(&s.as_str())
    {
        return Err(invalid(format!(
            "state: unknown state {s:?} (open, closed, recovered)"
        )));
    }
    if let (Some(a), Some(b)) = (q.since_ms, q.until_ms)
        && a > b
    {
        return Err(invalid(format!("since_ms ({a}) is after until_ms ({b})")));
    }
    let query = ListQuery {
        since_ms: q.since_ms,
        until_ms: q.until_ms,
        state: q.state,
        job: q.job,
        before_id: q.cursor,
        limit,
    };
    let rows = state.store.read(move |c| catalog::list(c, &query)).await?;
    let next = (rows.len() == limit)
        .then(|| rows.last().map(|r| r.id))
        .flatten();
    Ok(axum::Json(JsonObject(json!({
        "recordings": rows.iter().map(row_json).collect::<Vec<_>>(),
        "next_cursor": next,
    }))))
}

async fn find(state: &AppState, id: i64) -> Result<RecordingRow, ApiError> {
    state
        .store
        .read(move |c| catalog::get(c, id))
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no recording {id}")))
}

/// One recording (the fields of the list's entries).
#[utoipa::path(
    get,
    path = "/recordings/{id}",
    operation_id = "show_recording",
    tag = "recordings",
    params(("id" = i64, Path, description = "The recording's id", example = 1)),
    responses(
        (status = 200, description = "The recording", body = JsonObject),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "No such recording", body = ErrorBody),
    )
)]
async fn one(
    _caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<JsonObject>, ApiError> {
    let Path(id) = p?;
    Ok(axum::Json(JsonObject(row_json(&find(&state, id).await?))))
}

/// The MCAP file, streamed.
#[utoipa::path(
    get,
    path = "/recordings/{id}/file",
    operation_id = "download_recording",
    tag = "recordings",
    params(("id" = i64, Path, description = "The recording's id", example = 1)),
    responses(
        (status = 200, description = "The MCAP file", content_type = "application/x-mcap"),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The stored path would leave the recordings folder", body = ErrorBody),
        (status = 404, description = "No such recording", body = ErrorBody),
        (status = 410, description = "The file is no longer on disk", body = ErrorBody),
    )
)]
async fn download(
    _caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Response, ApiError> {
    let Path(id) = p?;
    let row = find(&state, id).await?;
    let dir = crate::record::recordings_dir(state.store.path());
    let path = catalog::resolve(&dir, &row.path)
        .map_err(|e| ApiError::new(StatusCode::FORBIDDEN, "path_refused", e.to_string()))?;
    let file = tokio::fs::File::open(&path).await.map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            ApiError::new(
                StatusCode::GONE,
                "file_missing",
                format!("recording {id}'s file {} is no longer on disk", row.path),
            )
        } else {
            ApiError::internal(format!("cannot open {}: {e}", path.display()))
        }
    })?;
    let len = file
        .metadata()
        .await
        .map_err(|e| ApiError::internal(format!("cannot stat {}: {e}", path.display())))?
        .len();
    // 64 KiB at a time, never more than the length announced (an open file still grows): a
    // large file is never held in memory. A read error ends the body (the client sees a cut
    // transfer) and is logged.
    let reader = file.take(len);
    let stream = futures_util::stream::unfold(Some(reader), |state| async move {
        let mut reader = state?;
        let mut buf = vec![0u8; 64 << 10];
        match reader.read(&mut buf).await {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some((Ok::<Bytes, std::io::Error>(Bytes::from(buf)), Some(reader)))
            }
            Err(e) => {
                tracing::error!(error = %e, "reading a recording for download failed");
                Some((Err(e), None))
            }
        }
    });
    let mut response = Body::from_stream(stream).into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/x-mcap"),
    );
    headers.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    let file_name = row.path.rsplit('/').next().unwrap_or("recording.mcap");
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{file_name}\"")) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(response)
}

// ---------------------------------------------------------------- replay sessions

fn session_json(s: &ReplaySession) -> Value {
    json!({
        "session": s.id,
        "recording": s.recording_id,
        "opened_by": s.opened_by,
        "clients": s.clients(),
        "control_url": format!("/api/v1/replays/{}", s.id),
        "stream_url": format!("/api/v1/replays/{}/stream", s.id),
        "status": s.playback.status_json(),
    })
}

fn conflict(message: String) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "conflict", message)
}

/// Opens a replay session on a recording, paused at its start: `{session, recording,
/// opened_by, clients, control_url, stream_url, status}` (201). The viewer watches it on
/// `stream_url` and drives it on `control_url`. Refused while the file is still being
/// written, when it cannot be read, or when the server already keeps its most sessions (4; an
/// unwatched session ends after 120 s without a control call).
#[utoipa::path(
    post,
    path = "/recordings/{id}/replay",
    operation_id = "open_replay",
    tag = "recordings",
    params(("id" = i64, Path, description = "The recording's id", example = 1)),
    responses(
        (status = 201, description = "The session, paused at the recording's start", body = JsonObject),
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
) -> Result<(StatusCode, axum::Json<JsonObject>), ApiError> {
    const ACTION: &str = "recording.replay";
    let opened = async {
        let Path(id) = p?;
        let row = find(&state, id).await?;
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
        state.replays.check_room().map_err(|e| conflict(e.to_string()))?;
        let playback = Playback::open(&path, false, 1.0)
            .await
            .map_err(|e| conflict(format!("recording {id} cannot be replayed: {e:#}")))?;
        state
            .replays
            .insert(id, caller.name.clone(), playback)
            .map_err(|e| conflict(e.to_string()))
    }
    .await;
    match opened {
        Ok(session) => {
            let details = json!({"session": session.id});
            audit_ok(
                &state,
                &caller,
                ACTION,
                format!("recording/{}", session.recording_id),
                details,
            )
            .await;
            Ok((
                StatusCode::CREATED,
                axum::Json(JsonObject(session_json(&session))),
            ))
        }
        Err(e) => Err(refuse(&state, caller.actor(), ACTION, e).await),
    }
}

fn session_of(
    state: &AppState,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<std::sync::Arc<ReplaySession>, ApiError> {
    let Path(id) = p?;
    state.replays.get(id).ok_or_else(|| {
        ApiError::not_found(format!("no replay session {id} (ended, or never opened)"))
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

/// A replay session: where playback is (`status`: file, start/end/position in ms since the
/// epoch, playing, speed, ended, jobs with their phases), who opened it, its stream clients.
#[utoipa::path(
    get,
    path = "/replays/{id}",
    operation_id = "show_replay",
    tag = "recordings",
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    responses(
        (status = 200, description = "The session", body = JsonObject),
        (status = 400, description = "The id is not a non-negative integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
    )
)]
async fn show_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<JsonObject>, ApiError> {
    match session_of(&state, p) {
        Ok(s) => Ok(axum::Json(JsonObject(session_json(&s)))),
        Err(e) => Err(refuse(&state, caller.actor(), "replay.show", e).await),
    }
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
        (status = 200, description = "The session with its new status", body = JsonObject),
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
) -> Result<axum::Json<JsonObject>, ApiError> {
    const ACTION: &str = "replay.control";
    let done = async {
        let session = session_of(&state, p)?;
        check_owner(&caller, &session, "control")?;
        let ApiJson(body) = body?;
        session.playback.apply(&body).await?;
        Ok::<_, ApiError>((session, body.action))
    }
    .await;
    match done {
        Ok((session, action)) => {
            let target = format!("replay/{}", session.id);
            audit_ok(&state, &caller, ACTION, target, json!({"action": action})).await;
            Ok(axum::Json(JsonObject(session_json(&session))))
        }
        Err(e) => Err(refuse(&state, caller.actor(), ACTION, e).await),
    }
}

/// Ends a replay session at once (its streams close).
#[utoipa::path(
    delete,
    path = "/replays/{id}",
    operation_id = "close_replay",
    tag = "recordings",
    params(("id" = u64, Path, description = "The session's id", example = 1)),
    responses(
        (status = 200, description = "Ended: `{closed}`", body = JsonObject),
        (status = 400, description = "The id is not a non-negative integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "The session was opened by another caller (only its opener or an admin may end it)", body = ErrorBody),
        (status = 404, description = "No such session (ended, or never opened)", body = ErrorBody),
    )
)]
async fn close_replay(
    caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<u64>, axum::extract::rejection::PathRejection>,
) -> Result<axum::Json<JsonObject>, ApiError> {
    const ACTION: &str = "replay.close";
    let closed = session_of(&state, p).and_then(|s| {
        check_owner(&caller, &s, "end")?;
        state.replays.remove(s.id);
        Ok(s.id)
    });
    match closed {
        Ok(id) => {
            audit_ok(&state, &caller, ACTION, format!("replay/{id}"), json!({})).await;
            Ok(axum::Json(JsonObject(json!({"closed": id}))))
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
            let refusal = json!({"type": "error", "error": {"code": e.code, "message": e.message}});
            refuse(&state, caller.actor(), "replay.stream", e).await;
            let _ = socket
                .send(axum::extract::ws::Message::Text(refusal.to_string().into()))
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
