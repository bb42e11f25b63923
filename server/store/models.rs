//! `model_versions`: every version of the tubesheet model, with what changed and from which
//! measurement, so the history is auditable and any version can be reloaded.
//!
//! A row holds the change (JSON, with its covariance) and the compact model state after it
//! ([`ModelSnapshot`]: the plane and only the holes that differ from the nominal prior), so a
//! version is reloaded without replaying its ancestors.

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;

use super::{StoreError, iso_sql, now_ms};
use crate::engine::geometry::TubesheetModel;
use crate::engine::geometry::tubesheet::{ModelChange, ModelSnapshot};

/// A version as listed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VersionRow {
    pub version: i64,
    pub parent: Option<i64>,
    pub change: String,
    pub source: Option<String>,
    pub created: String,
    pub details: serde_json::Value,
}

fn change_kind(change: &ModelChange) -> &'static str {
    match change {
        ModelChange::Nominal => "nominal",
        ModelChange::Plane { .. } => "plane",
        ModelChange::Holes { .. } => "holes",
    }
}

fn change_source(change: &ModelChange) -> Option<&str> {
    match change {
        ModelChange::Nominal => None,
        ModelChange::Plane { source, .. } | ModelChange::Holes { source, .. } => Some(source),
    }
}

/// Stores `model` (the state after `change`). Its version number must be new.
pub fn insert(
    conn: &Connection,
    model: &TubesheetModel,
    change: &ModelChange,
    prior_hole_sigma_m: f64,
) -> Result<(), StoreError> {
    let snapshot = model.snapshot(prior_hole_sigma_m);
    let parent = (model.version > 1).then(|| model.version as i64 - 1);
    let details = serde_json::to_string(change).map_err(|e| StoreError::Worker(e.to_string()))?;
    let state = serde_json::to_string(&snapshot).map_err(|e| StoreError::Worker(e.to_string()))?;
    // The parent must exist (or this is the first version); SQLite's foreign key enforces it.
    conn.execute(
        "INSERT INTO model_versions (version, parent, change, source, details, model, created_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![
            model.version as i64,
            parent,
            change_kind(change),
            change_source(change),
            details,
            state,
            now_ms()
        ],
    )?;
    Ok(())
}

/// The newest version number, if any.
pub fn latest(conn: &Connection) -> Result<Option<i64>, StoreError> {
    Ok(conn.query_row("SELECT max(version) FROM model_versions", [], |r| r.get(0))?)
}

/// The stored state of a version.
pub fn load(conn: &Connection, version: i64) -> Result<Option<ModelSnapshot>, StoreError> {
    let text: Option<String> = conn
        .query_row(
            "SELECT model FROM model_versions WHERE version = ?1",
            [version],
            |r| r.get(0),
        )
        .optional()?;
    match text {
        None => Ok(None),
        Some(t) => serde_json::from_str(&t)
            .map(Some)
            .map_err(|e| StoreError::Worker(format!("model version {version} is unreadable: {e}"))),
    }
}

/// Versions in order, newest last, after `after` (cursor), at most `limit`.
pub fn list(
    conn: &Connection,
    after: Option<i64>,
    limit: usize,
) -> Result<Vec<VersionRow>, StoreError> {
    let sql = format!(
        "SELECT version, parent, change, source, {}, details FROM model_versions WHERE (?1 IS NULL OR version > ?1) ORDER BY version LIMIT ?2",
        iso_sql("created_ms")
    );
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map(params![after, limit as i64], |r| {
        let details: String = r.get(5)?;
        Ok(VersionRow {
            version: r.get(0)?,
            parent: r.get(1)?,
            change: r.get(2)?,
            source: r.get(3)?,
            created: r.get(4)?,
            details: serde_json::from_str(&details).unwrap_or(serde_json::Value::Null),
        })
    })?;
    Ok(rows.collect::<Result<Vec<_>, _>>()?)
}
