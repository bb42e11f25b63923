//! Camera calibrations (`calibrations`): every accepted calibration with its inputs, parameters,
//! covariance and residuals; at most one is active (a unique partial index enforces it).
//! Switching the active one is the caller's to audit.

use rusqlite::{Connection, OptionalExtension, params};
use serde_json::{Value, json};

use super::{StoreError, now_ms};

/// One stored calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRow {
    pub id: i64,
    pub model: String,
    pub params: Value,
    pub covariance: Option<Value>,
    pub residuals: Option<Value>,
    pub points: Option<Value>,
    pub images: Option<Value>,
    pub created_by: String,
    pub created_ms: i64,
    pub accepted_by: Option<String>,
    pub accepted_ms: Option<i64>,
    pub is_active: bool,
}

impl CalibrationRow {
    /// The API's shape (`full` adds the points and per-view residuals).
    pub fn to_json(&self, full: bool) -> Value {
        let mut v = json!({"id": self.id, "model": self.model, "params": self.params,
            "covariance": self.covariance, "created_by": self.created_by,
            "created_ms": self.created_ms, "accepted_by": self.accepted_by,
            "accepted_ms": self.accepted_ms, "active": self.is_active});
        if full {
            v["residuals"] = self.residuals.clone().unwrap_or(Value::Null);
            v["points"] = self.points.clone().unwrap_or(Value::Null);
            v["images"] = self.images.clone().unwrap_or(Value::Null);
        }
        v
    }
}

fn parse(text: Option<String>) -> Option<Value> {
    text.and_then(|t| serde_json::from_str(&t).ok())
}

fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<CalibrationRow> {
    let params: String = r.get(2)?;
    Ok(CalibrationRow {
        id: r.get(0)?,
        model: r.get(1)?,
        params: serde_json::from_str(&params).unwrap_or(Value::Null),
        covariance: parse(r.get(3)?),
        residuals: parse(r.get(4)?),
        points: parse(r.get(5)?),
        images: parse(r.get(6)?),
        created_by: r.get(7)?,
        created_ms: r.get(8)?,
        accepted_by: r.get(9)?,
        accepted_ms: r.get(10)?,
        is_active: r.get::<_, i64>(11)? == 1,
    })
}

const COLUMNS: &str = "id, model, params, covariance, residuals, points, images, created_by, created_ms, accepted_by, accepted_ms, is_active";

/// What an accepted calibration stores.
pub struct NewCalibration<'a> {
    pub params: &'a Value,
    pub covariance: Option<&'a Value>,
    pub residuals: &'a Value,
    pub points: &'a Value,
    pub images: &'a Value,
    pub created_by: &'a str,
    pub accepted_by: &'a str,
}

/// Stores an accepted calibration and makes it the active one, in one transaction.
pub fn insert_active(conn: &Connection, c: &NewCalibration<'_>) -> Result<i64, StoreError> {
    let tx = conn.unchecked_transaction()?;
    tx.execute(
        "UPDATE calibrations SET is_active = 0 WHERE is_active = 1",
        [],
    )?;
    let now = now_ms();
    tx.execute(
        "INSERT INTO calibrations (model, params, covariance, residuals, points, images, created_by, created_ms, accepted_by, accepted_ms, is_active)
         VALUES ('tsai', ?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?7, 1)",
        params![
            c.params.to_string(),
            c.covariance.map(|v| v.to_string()),
            c.residuals.to_string(),
            c.points.to_string(),
            c.images.to_string(),
            c.created_by,
            now,
            c.accepted_by
        ],
    )?;
    let id = tx.last_insert_rowid();
    tx.commit()?;
    Ok(id)
}

pub fn get(conn: &Connection, id: i64) -> Result<Option<CalibrationRow>, StoreError> {
    let sql = format!("SELECT {COLUMNS} FROM calibrations WHERE id = ?1");
    Ok(conn.query_row(&sql, [id], row).optional()?)
}

pub fn active(conn: &Connection) -> Result<Option<CalibrationRow>, StoreError> {
    let sql = format!("SELECT {COLUMNS} FROM calibrations WHERE is_active = 1");
    Ok(conn.query_row(&sql, [], row).optional()?)
}

/// Newest first.
pub fn list(conn: &Connection) -> Result<Vec<CalibrationRow>, StoreError> {
    let sql = format!("SELECT {COLUMNS} FROM calibrations ORDER BY id DESC");
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map([], row)?.collect::<Result<Vec<_>, _>>()?;
    Ok(rows)
}

/// Makes `id` the active calibration; `false` when there is no such calibration (nothing
/// changes then).
pub fn activate(conn: &Connection, id: i64) -> Result<bool, StoreError> {
    let tx = conn.unchecked_transaction()?;
    let exists: bool = tx
        .query_row("SELECT 1 FROM calibrations WHERE id = ?1", [id], |_| {
            Ok(true)
        })
        .optional()?
        .unwrap_or(false);
    if !exists {
        return Ok(false);
    }
    tx.execute(
        "UPDATE calibrations SET is_active = 0 WHERE is_active = 1",
        [],
    )?;
    tx.execute("UPDATE calibrations SET is_active = 1 WHERE id = ?1", [id])?;
    tx.commit()?;
    Ok(true)
}
