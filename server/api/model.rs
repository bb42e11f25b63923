//! The tubesheet model, read-only: `GET /model` (current version: plane with
//! covariance, hole counts by status), `GET /model/versions` (history, cursor), `GET
//! /model/holes?status=&rows=&cols=` and `GET /model/holes/{row}/{col}` (estimate, covariance,
//! status, and the versions that changed it). Viewer role.

use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};

use super::auth::Caller;
use super::{ApiError, AppState};
use crate::engine::geometry::HoleId;
use crate::store::models;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/model", get(current))
        .route("/model/versions", get(versions))
        .route("/model/holes", get(holes))
        .route("/model/holes/{row}/{col}", get(hole))
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

async fn current(_caller: Caller, State(state): State<AppState>) -> Json<Value> {
    let m = state.runtime.model();
    let p = &m.plane;
    let counts: serde_json::Map<String, Value> = m
        .status_counts()
        .iter()
        .map(|(s, n)| (s.as_str().to_string(), json!(n)))
        .collect();
    Json(json!({
        "version": m.version,
        "plane": {"height_m": p.height_m, "roll_rad": p.roll_rad, "pitch_rad": p.pitch_rad,
                  "covariance": [[p.covariance[(0, 0)], p.covariance[(0, 1)], p.covariance[(0, 2)]],
                                 [p.covariance[(1, 0)], p.covariance[(1, 1)], p.covariance[(1, 2)]],
                                 [p.covariance[(2, 0)], p.covariance[(2, 1)], p.covariance[(2, 2)]]],
                  "order": ["height_m", "roll_rad", "pitch_rad"]},
        "holes": {"total": m.grid.hole_count(), "by_status": counts, "rows": m.grid.rows, "cols": m.grid.cols},
    }))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Page {
    cursor: Option<i64>,
    limit: Option<usize>,
}

fn page_limit(limit: Option<usize>) -> Result<usize, ApiError> {
    let limit = limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(invalid(format!("limit: must be 1..1000 (got {limit})")));
    }
    Ok(limit)
}

async fn versions(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<Page>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(q) = q?;
    let limit = page_limit(q.limit)?;
    let rows = state
        .store
        .call(move |c| models::list(c, q.cursor, limit))
        .await?;
    let next = (rows.len() == limit)
        .then(|| rows.last().map(|r| r.version))
        .flatten();
    Ok(Json(json!({"versions": rows, "next_cursor": next})))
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

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct HoleQuery {
    status: Option<String>,
    rows: Option<String>,
    cols: Option<String>,
    limit: Option<usize>,
}

fn hole_json(m: &crate::engine::geometry::TubesheetModel, id: HoleId) -> Option<Value> {
    let e = m.hole(id)?;
    let c = m.hole_center_in_tubesheet(id)?;
    let cov = e.covariance;
    Some(json!({
        "row": id.row, "col": id.col, "name": id.to_string(), "status": e.status.as_str(),
        "center_in_tubesheet_m": [c.x, c.y],
        "offset_from_nominal_m": [e.offset_m.x, e.offset_m.y],
        "covariance_m2": [[cov[(0, 0)], cov[(0, 1)]], [cov[(1, 0)], cov[(1, 1)]]],
        "diameter_m": m.grid.diameter(id),
    }))
}

async fn holes(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<HoleQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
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
            if let Some(h) = hole_json(&m, id) {
                out.push(h);
            }
        }
    }
    Ok(Json(json!({"version": m.version, "holes": out})))
}

async fn hole(
    _caller: Caller,
    State(state): State<AppState>,
    p: Result<Path<(u16, u16)>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    let Path((row, col)) = p?;
    let m = state.runtime.model();
    let id = HoleId::new(row, col);
    let Some(mut h) = hole_json(&m, id) else {
        return Err(ApiError::not_found(format!(
            "no hole R{row}C{col} on this tubesheet ({} rows, {} columns, half-disc outline)",
            m.grid.rows, m.grid.cols
        )));
    };
    // The versions whose change named this hole.
    let history = state
        .store
        .call(move |c| {
            let all = models::list(c, None, 100_000)?;
            Ok(all
                .into_iter()
                .filter(|v| {
                    v.details["updates"]
                        .as_array()
                        .is_some_and(|u| u.iter().any(|x| x["hole"]["row"] == row && x["hole"]["col"] == col))
                })
                .map(|v| json!({"version": v.version, "change": v.change, "source": v.source, "created": v.created}))
                .collect::<Vec<_>>())
        })
        .await?;
    h["history"] = json!(history);
    h["model_version"] = json!(m.version);
    Ok(Json(h))
}
