//! The tubesheet model, read-only: `GET /model` (current version: plane with
//! covariance, hole counts by status), `GET /model/versions` (history, cursor), `GET
//! /model/holes?status=&rows=&cols=` and `GET /model/holes/{row}/{col}` (estimate, covariance,
//! status, and the versions that changed it). Viewer role.

use std::collections::BTreeMap;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::Caller;
use super::openapi::ErrorBody;
use super::{ApiError, AppState};
use crate::engine::geometry::HoleId;
use crate::store::models;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(current))
        .routes(routes!(versions))
        .routes(routes!(holes))
        .routes(routes!(hole))
}

/// The current model version.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelSummary {
    pub version: u64,
    pub plane: PlaneEstimate,
    pub holes: HoleCounts,
}

/// The tubesheet plane in the base frame: height, roll and pitch with their covariance.
#[derive(Debug, Serialize, ToSchema)]
pub struct PlaneEstimate {
    pub height_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// 3×3, in the order of `order` (m², m·rad, rad²).
    pub covariance: [[f64; 3]; 3],
    pub order: [&'static str; 3],
}

#[derive(Debug, Serialize, ToSchema)]
pub struct HoleCounts {
    pub total: usize,
    /// Holes per status (`unknown`, `open`, `plugged`, `sleeved`).
    pub by_status: BTreeMap<String, usize>,
    pub rows: u16,
    pub cols: u16,
}

/// One model version as listed.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelVersion {
    pub version: i64,
    pub parent: Option<i64>,
    /// `nominal`, `plane`, `holes`, ...
    pub change: String,
    /// The measurement it came from.
    pub source: Option<String>,
    /// ISO-8601 UTC.
    pub created: String,
    /// The update with its covariance.
    pub details: Value,
}

impl From<models::VersionRow> for ModelVersion {
    fn from(v: models::VersionRow) -> ModelVersion {
        ModelVersion {
            version: v.version,
            parent: v.parent,
            change: v.change,
            source: v.source,
            created: v.created,
            details: v.details,
        }
    }
}

/// A page of versions.
#[derive(Debug, Serialize, ToSchema)]
pub struct VersionPage {
    pub versions: Vec<ModelVersion>,
    /// Pass as `cursor` for the next page; `null` on the last.
    pub next_cursor: Option<i64>,
}

/// A hole's estimate (tubesheet frame, metres).
#[derive(Debug, Serialize, ToSchema)]
pub struct HoleEstimate {
    pub row: u16,
    pub col: u16,
    /// e.g. `R8C45`.
    pub name: String,
    /// `unknown`, `open`, `plugged` or `sleeved`.
    pub status: String,
    pub center_in_tubesheet_m: [f64; 2],
    pub offset_from_nominal_m: [f64; 2],
    /// 2×2 covariance of the centre, m².
    pub covariance_m2: [[f64; 2]; 2],
    pub diameter_m: f64,
}

/// Holes of one model version.
#[derive(Debug, Serialize, ToSchema)]
pub struct HolesPage {
    pub version: u64,
    pub holes: Vec<HoleEstimate>,
}

/// A version that changed a hole.
#[derive(Debug, Serialize, ToSchema)]
pub struct HoleChange {
    pub version: i64,
    pub change: String,
    pub source: Option<String>,
    pub created: String,
}

/// One hole with its history.
#[derive(Debug, Serialize, ToSchema)]
pub struct HoleDetail {
    #[serde(flatten)]
    pub hole: HoleEstimate,
    pub history: Vec<HoleChange>,
    pub model_version: u64,
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

const UNAUTHORIZED: &str = "No token, or an unknown or revoked one";

/// The current model version: the plane with its covariance and the hole counts by status.
#[utoipa::path(
    get,
    path = "/model",
    operation_id = "show_model",
    tag = "model",
    responses(
        (status = 200, description = "The current version", body = ModelSummary),
        (status = 401, description = UNAUTHORIZED, body = ErrorBody),
    )
)]
async fn current(_caller: Caller, State(state): State<AppState>) -> Json<ModelSummary> {
    let m = state.runtime.model();
    let p = &m.plane;
    let c = |i: usize, j: usize| p.covariance[(i, j)];
    Json(ModelSummary {
        version: m.version,
        plane: PlaneEstimate {
            height_m: p.height_m,
            roll_rad: p.roll_rad,
            pitch_rad: p.pitch_rad,
            covariance: [
                [c(0, 0), c(0, 1), c(0, 2)],
                [c(1, 0), c(1, 1), c(1, 2)],
                [c(2, 0), c(2, 1), c(2, 2)],
            ],
            order: ["height_m", "roll_rad", "pitch_rad"],
        },
        holes: HoleCounts {
            total: m.grid.hole_count(),
            by_status: m
                .status_counts()
                .iter()
                .map(|(s, n)| (s.as_str().to_string(), *n))
                .collect(),
            rows: m.grid.rows,
            cols: m.grid.cols,
        },
    })
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Page {
    /// The previous page's `next_cursor`.
    cursor: Option<i64>,
    /// Page size, 1..1000 (default 100).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
}

fn page_limit(limit: Option<usize>) -> Result<usize, ApiError> {
    let limit = limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(invalid(format!("limit: must be 1..1000 (got {limit})")));
    }
    Ok(limit)
}

/// Every model version: what changed, from which measurement.
#[utoipa::path(
    get,
    path = "/model/versions",
    operation_id = "list_model_versions",
    tag = "model",
    params(Page),
    responses(
        (status = 200, description = "A page of versions", body = VersionPage),
        (status = 400, description = "An unknown or unreadable query parameter", body = ErrorBody),
        (status = 401, description = UNAUTHORIZED, body = ErrorBody),
        (status = 422, description = "A limit out of range", body = ErrorBody),
    )
)]
async fn versions(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<Page>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<VersionPage>, ApiError> {
    let Query(q) = q?;
    let limit = page_limit(q.limit)?;
    let rows = state
        .store
        .read(move |c| models::list(c, q.cursor, limit))
        .await?;
    let next = (rows.len() == limit)
        .then(|| rows.last().map(|r| r.version))
        .flatten();
    Ok(Json(VersionPage {
        versions: rows.into_iter().map(ModelVersion::from).collect(),
        next_cursor: next,
    }))
}

/// `a..b` or `a` (inclusive), from 1.
fn parse_range(field: &str, text: &str, max: u16) -> Result<(u16, u16), ApiError> {
    let bad = || {
        invalid(format!(
            "{field}: expected N or A..B with 1 <= A <= B <= {max} (got {text:?})"
        ))
    };
    let (a, b) = match text.split_once("..") {
        Some((a, b)) => (
            a.trim().parse::<u16>().map_err(|_| bad())?,
            b.trim().parse::<u16>().map_err(|_| bad())?,
        ),
        None => {
            let v = text.trim().parse::<u16>().map_err(|_| bad())?;
            (v, v)
        }
    };
    if a == 0 || a > b || b > max {
        return Err(bad());
    }
    Ok((a, b))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct HoleQuery {
    /// Only holes of this status (`unknown`, `open`, `plugged`, `sleeved`).
    status: Option<String>,
    /// Rows `N` or `A..B` (inclusive, from 1).
    rows: Option<String>,
    /// Columns `N` or `A..B` (inclusive, from 1).
    cols: Option<String>,
    /// At most this many holes, 1..10000 (default 5000).
    #[param(minimum = 1, maximum = 10000)]
    limit: Option<usize>,
}

fn hole_estimate(m: &crate::engine::geometry::TubesheetModel, id: HoleId) -> Option<HoleEstimate> {
    let e = m.hole(id)?;
    let c = m.hole_center_in_tubesheet(id)?;
    let cov = e.covariance;
    Some(HoleEstimate {
        row: id.row,
        col: id.col,
        name: id.to_string(),
        status: e.status.as_str().to_string(),
        center_in_tubesheet_m: [c.x, c.y],
        offset_from_nominal_m: [e.offset_m.x, e.offset_m.y],
        covariance_m2: [[cov[(0, 0)], cov[(0, 1)]], [cov[(1, 0)], cov[(1, 1)]]],
        diameter_m: m.grid.diameter(id),
    })
}

/// Hole estimates of the current version, filtered by status, rows and columns.
#[utoipa::path(
    get,
    path = "/model/holes",
    operation_id = "list_holes",
    tag = "model",
    params(HoleQuery),
    responses(
        (status = 200, description = "The holes", body = HolesPage),
        (status = 400, description = "An unknown or unreadable query parameter", body = ErrorBody),
        (status = 401, description = UNAUTHORIZED, body = ErrorBody),
        (status = 422, description = "A range off the sheet, an unknown status or a limit out of range", body = ErrorBody),
    )
)]
async fn holes(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<HoleQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<HolesPage>, ApiError> {
    let Query(q) = q?;
    let m = state.runtime.model();
    let rows = match &q.rows {
        Some(t) => parse_range("rows", t, m.grid.rows)?,
        None => (1, m.grid.rows),
    };
    let cols = match &q.cols {
        Some(t) => parse_range("cols", t, m.grid.cols)?,
        None => (1, m.grid.cols),
    };
    if let Some(s) = &q.status
        && !["unknown", "open", "plugged", "sleeved"].contains(&s.as_str())
    {
        return Err(invalid(format!(
            "status: unknown status {s:?} (unknown, open, plugged, sleeved)"
        )));
    }
    let limit = q.limit.unwrap_or(5000);
    if !(1..=10_000).contains(&limit) {
        return Err(invalid(format!("limit: must be 1..10000 (got {limit})")));
    }
    let mut out = Vec::new();
    for r in rows.0..=rows.1 {
        for c in cols.0..=cols.1 {
            let id = HoleId::new(r, c);
            let Some(e) = m.hole(id) else { continue };
            if q.status.as_deref().is_some_and(|s| s != e.status.as_str()) {
                continue;
            }
            if out.len() == limit {
                break;
            }
            if let Some(h) = hole_estimate(&m, id) {
                out.push(h);
            }
        }
    }
    Ok(Json(HolesPage {
        version: m.version,
        holes: out,
    }))
}

/// One hole: estimate, covariance, status, and the versions that changed it.
#[utoipa::path(
    get,
    path = "/model/holes/{row}/{col}",
    operation_id = "show_hole",
    tag = "model",
    params(
        ("row" = u16, Path, description = "Row, from 1"),
        ("col" = u16, Path, description = "Column, from 1"),
    ),
    responses(
        (status = 200, description = "The hole", body = HoleDetail),
        (status = 400, description = "Row or column not a number from 0 to 65535", body = ErrorBody),
        (status = 401, description = UNAUTHORIZED, body = ErrorBody),
        (status = 404, description = "No such hole on this tubesheet", body = ErrorBody),
    )
)]
async fn hole(
    _caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<(u16, u16)>, axum::extract::rejection::PathRejection>,
) -> Result<Json<HoleDetail>, ApiError> {
    let Path((row, col)) = p?;
    let m = state.runtime.model();
    let id = HoleId::new(row, col);
    let Some(h) = hole_estimate(&m, id) else {
        return Err(ApiError::not_found(format!(
            "no hole R{row}C{col} on this tubesheet ({} rows, {} columns, half-disc outline)",
            m.grid.rows, m.grid.cols
        )));
    };
    // The versions whose change named this hole.
    let history = state
        .store
        .read(move |c| {
            let all = models::list(c, None, 100_000)?;
            Ok(all
                .into_iter()
                .filter(|v| {
                    v.details["updates"].as_array().is_some_and(|u| {
                        u.iter()
                            .any(|x| x["hole"]["row"] == row && x["hole"]["col"] == col)
                    })
                })
                .map(|v| HoleChange {
                    version: v.version,
                    change: v.change,
                    source: v.source,
                    created: v.created,
                })
                .collect::<Vec<_>>())
        })
        .await?;
    Ok(Json(HoleDetail {
        hole: h,
        history,
        model_version: m.version,
    }))
}
