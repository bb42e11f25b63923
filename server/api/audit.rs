//! The audit log over REST, read-only (viewer role): `GET /audit` (filters by action, actor,
//! time range and refusal; oldest first; cursor pagination) and `GET /audit/export` (the same
//! filters, the whole selection as CSV or JSON lines, streamed page by page so a long log never
//! sits in memory). An export ends at the newest entry that existed when it started.

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::Caller;
use super::openapi::ErrorBody;
use super::{ApiError, AppState};
use crate::store::audit::{self, AuditQuery, AuditRow};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(export))
}

/// Filters shared by the list and the export.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuditFilter {
    /// Only this action, e.g. `job.submit`, `lease.take_over`.
    pub action: Option<String>,
    /// Only this actor (a token name, `cli`, `system` or `anonymous`).
    pub actor: Option<String>,
    /// Only entries at or after this time, ms since the epoch.
    pub since_ms: Option<i64>,
    /// Only entries before this time, ms since the epoch.
    pub until_ms: Option<i64>,
    /// `true`: only refused calls; `false`: only the ones that went through.
    pub refused: Option<bool>,
}

// The filters are spelled out in each query struct: serde's `flatten` neither denies unknown
// keys nor parses numbers from a query string.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListParams {
    /// Only this action, e.g. `job.submit`, `lease.take_over`.
    action: Option<String>,
    /// Only this actor (a token name, `cli`, `system` or `anonymous`).
    actor: Option<String>,
    /// Only entries at or after this time, ms since the epoch.
    since_ms: Option<i64>,
    /// Only entries before this time, ms since the epoch.
    until_ms: Option<i64>,
    /// `true`: only refused calls; `false`: only the ones that went through.
    refused: Option<bool>,
    /// The previous page's `next_cursor`.
    cursor: Option<i64>,
    /// Page size, 1..1000 (default 100).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
}

/// A page of the log.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditPage {
    pub entries: Vec<AuditRow>,
    /// Pass as `cursor` for the next page; `null` on the last.
    pub next_cursor: Option<i64>,
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

/// The filter both the list and the export take from their query; an empty time range is
/// refused.
fn filter_of(
    action: Option<String>,
    actor: Option<String>,
    since_ms: Option<i64>,
    until_ms: Option<i64>,
    refused: Option<bool>,
) -> Result<AuditFilter, ApiError> {
    if let (Some(a), Some(b)) = (since_ms, until_ms)
        && a > b
    {
        return Err(invalid(format!(
            "since_ms ({a}) is after until_ms ({b}): the range is empty"
        )));
    }
    Ok(AuditFilter {
        action,
        actor,
        since_ms,
        until_ms,
        refused,
    })
}

fn query(filter: &AuditFilter, after_id: Option<i64>, limit: usize) -> AuditQuery {
    AuditQuery {
        action: filter.action.clone(),
        actor: filter.actor.clone(),
        since_ms: filter.since_ms,
        until_ms: filter.until_ms,
        refused: filter.refused,
        after_id,
        up_to_id: None,
        limit,
    }
}

/// The audit log, oldest first, with filters and cursor pagination.
#[utoipa::path(
    get,
    path = "/audit",
    operation_id = "list_audit",
    tag = "audit",
    params(ListParams),
    responses(
        (status = 200, description = "A page of entries", body = AuditPage),
        (status = 400, description = "An unknown or unreadable query parameter", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 422, description = "An empty time range or a limit out of range", body = ErrorBody),
    )
)]
async fn list(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<ListParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<AuditPage>, ApiError> {
    let Query(q) = q?;
    let filter = filter_of(q.action, q.actor, q.since_ms, q.until_ms, q.refused)?;
    let limit = q.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(invalid(format!("limit: must be 1..1000 (got {limit})")));
    }
    let query = query(&filter, q.cursor, limit);
    let entries = state.store.read(move |c| audit::query(c, &query)).await?;
    let next_cursor = (entries.len() == limit)
        .then(|| entries.last().map(|r| r.id))
        .flatten();
    Ok(Json(AuditPage {
        entries,
        next_cursor,
    }))
}

/// An export's format.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// One JSON object per line, the entries as `GET /audit` gives them.
    #[default]
    Jsonl,
    /// RFC 4180 CSV with a header row; `details` is a JSON text cell.
    Csv,
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ExportParams {
    /// Only this action.
    action: Option<String>,
    /// Only this actor.
    actor: Option<String>,
    /// Only entries at or after this time, ms since the epoch.
    since_ms: Option<i64>,
    /// Only entries before this time, ms since the epoch.
    until_ms: Option<i64>,
    /// `true`: only refused calls; `false`: only the ones that went through.
    refused: Option<bool>,
    /// `jsonl` (default) or `csv`.
    #[serde(default)]
    #[param(inline)]
    format: Option<ExportFormat>,
}

/// Entries read per database call while exporting.
const EXPORT_PAGE: usize = 500;

/// The CSV header row.
pub const CSV_HEADER: &str = "id,time,t_ms,actor,role,action,target,outcome,details\r\n";

/// One CSV cell: quoted when it holds a comma, quote or line break (quotes doubled).
fn csv_cell(out: &mut String, text: &str) {
    if text.contains([',', '"', '\n', '\r']) {
        out.push('"');
        out.push_str(&text.replace('"', "\"\""));
        out.push('"');
    } else {
        out.push_str(text);
    }
}

/// One entry as a CSV record (CRLF-terminated).
pub fn csv_row(r: &AuditRow) -> String {
    let mut out = String::new();
    let details = r.details.to_string();
    let cells: [&str; 9] = [
        &r.id.to_string(),
        &r.time,
        &r.t_ms.to_string(),
        &r.actor,
        r.role.as_deref().unwrap_or(""),
        &r.action,
        r.target.as_deref().unwrap_or(""),
        &r.outcome,
        &details,
    ];
    for (i, cell) in cells.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        csv_cell(&mut out, cell);
    }
    out.push_str("\r\n");
    out
}

fn render(format: ExportFormat, rows: &[AuditRow]) -> Result<String, serde_json::Error> {
    let mut out = String::new();
    for r in rows {
        match format {
            ExportFormat::Csv => out.push_str(&csv_row(r)),
            ExportFormat::Jsonl => {
                out.push_str(&serde_json::to_string(r)?);
                out.push('\n');
            }
        }
    }
    Ok(out)
}

/// The audit log with the same filters, whole, as JSON lines (the entries of `GET /audit`) or
/// CSV, streamed. It ends at the newest entry when it started.
#[utoipa::path(
    get,
    path = "/audit/export",
    operation_id = "export_audit",
    tag = "audit",
    params(ExportParams),
    responses(
        (status = 200, description = "The entries", content(
            (String = "application/jsonl"),
            (String = "text/csv"),
        )),
        (status = 400, description = "An unknown or unreadable query parameter (or format)", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 422, description = "An empty time range", body = ErrorBody),
    )
)]
async fn export(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<ExportParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let filter = filter_of(q.action, q.actor, q.since_ms, q.until_ms, q.refused)?;
    let format = q.format.unwrap_or_default();
    let end = state.store.read(audit::last_id).await?;
    let store = state.store.clone();
    // (cursor, header sent, finished)
    let pages = futures_util::stream::unfold(
        (None::<i64>, false, false),
        move |(cursor, header_sent, finished)| {
            let store = store.clone();
            let filter = filter.clone();
            async move {
                if finished {
                    return None;
                }
                if !header_sent && format == ExportFormat::Csv {
                    return Some((Ok(Bytes::from(CSV_HEADER)), (cursor, true, false)));
                }
                let mut query = query(&filter, cursor, EXPORT_PAGE);
                query.up_to_id = Some(end);
                let rows = match store.read(move |c| audit::query(c, &query)).await {
                    Ok(rows) => rows,
                    Err(e) => {
                        // The status is sent already: end the body short, and say why in the log.
                        tracing::error!(error = %e, "audit export stopped by a database error");
                        return Some((
                            Err(std::io::Error::other(e.to_string())),
                            (cursor, true, true),
                        ));
                    }
                };
                if rows.is_empty() {
                    return None;
                }
                let last = rows.last().map(|r| r.id);
                let done = rows.len() < EXPORT_PAGE;
                match render(format, &rows) {
                    Ok(text) => Some((Ok(Bytes::from(text)), (last, true, done))),
                    Err(e) => Some((
                        Err(std::io::Error::other(e.to_string())),
                        (last, true, true),
                    )),
                }
            }
        },
    );
    let (content_type, name) = match format {
        ExportFormat::Csv => ("text/csv; charset=utf-8", "audit.csv"),
        ExportFormat::Jsonl => ("application/jsonl", "audit.jsonl"),
    };
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        Body::from_stream(pages),
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(target: Option<&str>, details: serde_json::Value) -> AuditRow {
        AuditRow {
            id: 3,
            t_ms: 1_700_000_000_000,
            time: "2023-11-14T22:13:20.000Z".into(),
            actor: "alice".into(),
            role: Some("operator".into()),
            action: "job.submit".into(),
            target: target.map(str::to_string),
            outcome: "ok".into(),
            details,
        }
    }

    #[test]
    fn csv_quotes_only_what_needs_it() {
        let r = row(
            Some("job/1"),
            serde_json::json!({"kind": "move", "note": "a \"b\""}),
        );
        assert_eq!(
            csv_row(&r),
            "3,2023-11-14T22:13:20.000Z,1700000000000,alice,operator,job.submit,job/1,ok,\
             \"{\"\"kind\"\":\"\"move\"\",\"\"note\"\":\"\"a \\\"\"b\\\"\"\"\"}\"\r\n"
        );
        let plain = row(None, serde_json::json!(1));
        assert_eq!(
            csv_row(&plain),
            "3,2023-11-14T22:13:20.000Z,1700000000000,alice,operator,job.submit,,ok,1\r\n"
        );
        let mut cell = String::new();
        csv_cell(&mut cell, "two\nlines");
        assert_eq!(cell, "\"two\nlines\"");
    }
}
