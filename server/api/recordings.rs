//! Recordings (viewer role): `GET /recordings` (newest first; filters `since_ms`, `until_ms`
//! (time-range overlap), `state`, `job`; `cursor`, `limit`), `GET /recordings/{id}` and `GET
//! /recordings/{id}/file` (the MCAP file, streamed). Paths in the table are relative to the
//! recordings folder beside the database; one that would lead outside it is refused (403),
//! never opened. Replaying one (`POST /recordings/{id}/replay`) is [`super::replay`]'s.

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

use super::auth::Caller;
use super::openapi::{ErrorBody, JsonObject};
use super::{ApiError, AppState};
use crate::record::catalog::{self, ListQuery, RecordingRow};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(one))
        .routes(routes!(download))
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

/// The `recordings` row `id`, or 404.
pub(super) async fn find(state: &AppState, id: i64) -> Result<RecordingRow, ApiError> {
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
