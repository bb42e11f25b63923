//! The audit log: every state-changing action goes through [`record`], and so does every
//! refused one (with its outcome: `ok`, or the status and code of the refusal, e.g.
//! `409 lease_held`). Rows are never updated or deleted.

use rusqlite::{Connection, params};
use serde::Serialize;

use super::{StoreError, iso_sql, now_ms};

/// Who did something: a token's name and role, the CLI, or the server itself.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Actor {
    pub name: String,
    pub role: Option<String>,
}

impl Actor {
    /// The server acting on its own (start, stop, recovery).
    pub fn system() -> Actor {
        Actor {
            name: "system".into(),
            role: None,
        }
    }

    /// A person at the command line.
    pub fn cli() -> Actor {
        Actor {
            name: "cli".into(),
            role: None,
        }
    }
}

/// One audit entry to write.
#[derive(Debug, Clone)]
pub struct AuditEntry<'a> {
    pub actor: &'a Actor,
    pub action: &'a str,
    pub target: Option<&'a str>,
    /// `"ok"`, or why the action was refused.
    pub outcome: &'a str,
    pub details: serde_json::Value,
}

/// An audit row as read back.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct AuditRow {
    pub id: i64,
    /// When, ms since the epoch.
    pub t_ms: i64,
    /// When, ISO-8601 UTC.
    pub time: String,
    /// A token name, `cli`, `system` or `anonymous`.
    pub actor: String,
    /// The actor's role, when it has one.
    pub role: Option<String>,
    /// e.g. `job.submit`, `lease.take_over`, or `METHOD /path` for a call refused 401.
    pub action: String,
    /// What it acted on, e.g. `job/12`.
    pub target: Option<String>,
    /// `ok`, or the refusal's status and code, e.g. `409 lease_held`.
    pub outcome: String,
    pub details: serde_json::Value,
}

/// Appends an entry; returns its id.
pub fn record(conn: &Connection, entry: &AuditEntry<'_>) -> Result<i64, StoreError> {
    record_at(conn, entry, now_ms())
}

/// Appends an entry that happened at `t_ms` (the audit writer's queued entries); returns its id.
pub fn record_at(conn: &Connection, entry: &AuditEntry<'_>, t_ms: i64) -> Result<i64, StoreError> {
    conn.execute(
        "INSERT INTO audit_log (t_ms, actor, role, action, target, outcome, details) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![
            t_ms,
            entry.actor.name,
            entry.actor.role,
            entry.action,
            entry.target,
            entry.outcome,
            entry.details.to_string()
        ],
    )?;
    Ok(conn.last_insert_rowid())
}

/// Filters for reading the log. `None` means "any".
#[derive(Debug, Clone, Default)]
pub struct AuditQuery {
    pub action: Option<String>,
    pub actor: Option<String>,
    pub since_ms: Option<i64>,
    pub until_ms: Option<i64>,
    /// `Some(true)`: only refused calls (outcome other than `ok`); `Some(false)`: only `ok`.
    pub refused: Option<bool>,
    /// Only rows with an id greater than this (cursor pagination).
    pub after_id: Option<i64>,
    /// Only rows with an id at most this (an export's end, fixed when it starts).
    pub up_to_id: Option<i64>,
    pub limit: usize,
}

/// The newest entry's id (0 when the log is empty).
pub fn last_id(conn: &Connection) -> Result<i64, StoreError> {
    Ok(
        conn.query_row("SELECT coalesce(max(id), 0) FROM audit_log", [], |r| {
            r.get(0)
        })?,
    )
}

/// How many entries there are.
pub fn count(conn: &Connection) -> Result<i64, StoreError> {
    Ok(conn.query_row("SELECT count(*) FROM audit_log", [], |r| r.get(0))?)
}

/// Reads entries in id order.
pub fn query(conn: &Connection, q: &AuditQuery) -> Result<Vec<AuditRow>, StoreError> {
    let sql = format!(
        "SELECT id, t_ms, {}, actor, role, action, target, outcome, details FROM audit_log
         WHERE (?1 IS NULL OR action = ?1) AND (?2 IS NULL OR actor = ?2)
           AND (?3 IS NULL OR t_ms >= ?3) AND (?4 IS NULL OR t_ms < ?4) AND (?5 IS NULL OR id > ?5)
           AND (?7 IS NULL OR (outcome <> 'ok') = ?7) AND (?8 IS NULL OR id <= ?8)
         ORDER BY id LIMIT ?6",
        iso_sql("t_ms")
    );
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map(
        params![
            q.action,
            q.actor,
            q.since_ms,
            q.until_ms,
            q.after_id,
            q.limit as i64,
            q.refused,
            q.up_to_id
        ],
        |r| {
            let details: String = r.get(8)?;
            Ok(AuditRow {
                id: r.get(0)?,
                t_ms: r.get(1)?,
                time: r.get(2)?,
                actor: r.get(3)?,
                role: r.get(4)?,
                action: r.get(5)?,
                target: r.get(6)?,
                outcome: r.get(7)?,
                details: serde_json::from_str(&details)
                    .unwrap_or(serde_json::Value::String(details)),
            })
        },
    )?;
    Ok(rows.collect::<Result<Vec<_>, _>>()?)
}
