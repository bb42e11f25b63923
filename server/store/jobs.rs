//! `jobs` and `job_events`: every job with its state, reason and the model version, calibration
//! and seed it used; every step as an event. A job that was running (or waiting to run) when
//! the server stopped is marked `interrupted` on the next start and never resumed by itself.

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;

use super::{StoreError, iso_sql, now_ms};
use crate::protocol::JobState;
use crate::protocol::job::UnknownJobState;

/// A job as read back.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct JobRow {
    pub id: i64,
    /// `move`, ... (see `POST /jobs`).
    pub kind: String,
    pub state: JobState,
    /// The parameters as submitted.
    #[schema(schema_with = crate::protocol::job::params_schema)]
    pub params: serde_json::Value,
    /// Why it did not succeed.
    pub reason: Option<String>,
    /// A summary on success.
    #[schema(schema_with = crate::protocol::job::result_schema)]
    pub result: Option<serde_json::Value>,
    /// The token name that submitted it.
    pub submitted_by: String,
    /// The model version it worked with.
    pub model_version: Option<i64>,
    pub calibration_id: Option<i64>,
    pub scenario_seed: Option<i64>,
    /// ISO-8601 UTC.
    pub created: String,
    pub started: Option<String>,
    pub finished: Option<String>,
}

/// One step of a job.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct EventRow {
    pub id: i64,
    /// ISO-8601 UTC.
    pub time: String,
    pub phase: String,
    pub message: String,
    /// The step's details.
    pub data: serde_json::Value,
}

fn columns() -> String {
    format!(
        "id, kind, state, params, reason, result, submitted_by, model_version, calibration_id, scenario_seed, {}, \
         CASE WHEN started_ms IS NULL THEN NULL ELSE {} END, CASE WHEN finished_ms IS NULL THEN NULL ELSE {} END",
        iso_sql("created_ms"),
        iso_sql("started_ms"),
        iso_sql("finished_ms")
    )
}

fn json_or_text(s: String) -> serde_json::Value {
    serde_json::from_str(&s).unwrap_or(serde_json::Value::String(s))
}

fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<JobRow> {
    Ok(JobRow {
        id: r.get(0)?,
        kind: r.get(1)?,
        state: r
            .get::<_, String>(2)?
            .parse()
            .map_err(|e: UnknownJobState| {
                rusqlite::Error::FromSqlConversionFailure(
                    2,
                    rusqlite::types::Type::Text,
                    Box::new(e),
                )
            })?,
        params: json_or_text(r.get(3)?),
        reason: r.get(4)?,
        result: r.get::<_, Option<String>>(5)?.map(json_or_text),
        submitted_by: r.get(6)?,
        model_version: r.get(7)?,
        calibration_id: r.get(8)?,
        scenario_seed: r.get(9)?,
        created: r.get(10)?,
        started: r.get(11)?,
        finished: r.get(12)?,
    })
}

/// Inserts a queued job, or returns the existing one with the same idempotency key (and
/// `false`).
pub fn insert(
    conn: &Connection,
    kind: &str,
    params: &serde_json::Value,
    submitted_by: &str,
    idempotency_key: Option<&str>,
    scenario_seed: Option<i64>,
) -> Result<(JobRow, bool), StoreError> {
    insert_in_state(
        conn,
        &NewJob {
            kind,
            params,
            submitted_by,
            idempotency_key,
            idempotency_fingerprint: None,
            scenario_seed,
            state: "queued",
        },
    )
}

/// A job to insert.
#[derive(Debug, Clone, Copy)]
pub struct NewJob<'a> {
    pub kind: &'a str,
    pub params: &'a serde_json::Value,
    pub submitted_by: &'a str,
    pub idempotency_key: Option<&'a str>,
    /// What the key stands for (the request's hash), compared when the key is reused.
    pub idempotency_fingerprint: Option<&'a str>,
    pub scenario_seed: Option<i64>,
    /// `queued`, or `waiting_for_operator` (a scheduler's job waiting for acceptance).
    pub state: &'a str,
}

/// Inserts a job in its first state, or returns the existing one with the same idempotency
/// key (and `false`).
pub fn insert_in_state(conn: &Connection, job: &NewJob<'_>) -> Result<(JobRow, bool), StoreError> {
    if let Some(key) = job.idempotency_key
        && let Some(existing) = find_by_key(conn, key)?
    {
        return Ok((existing, false));
    }
    conn.execute(
        "INSERT INTO jobs (kind, state, params, submitted_by, idempotency_key, scenario_seed, created_ms, idempotency_fingerprint)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
        params![
            job.kind,
            job.state,
            job.params.to_string(),
            job.submitted_by,
            job.idempotency_key,
            job.scenario_seed,
            now_ms(),
            job.idempotency_fingerprint
        ],
    )?;
    let id = conn.last_insert_rowid();
    Ok((
        get(conn, id)?.ok_or_else(|| StoreError::Worker("job vanished".into()))?,
        true,
    ))
}

/// A stored idempotency key: the job it returned, what it stood for, when it was used first.
#[derive(Debug, Clone)]
pub struct KeyedJob {
    pub job: JobRow,
    pub fingerprint: Option<String>,
    pub created_ms: i64,
}

/// The job stored under an idempotency key, with the key's fingerprint and age.
pub fn find_keyed(conn: &Connection, key: &str) -> Result<Option<KeyedJob>, StoreError> {
    let sql = format!(
        "SELECT {}, idempotency_fingerprint, created_ms FROM jobs WHERE idempotency_key = ?1",
        columns()
    );
    let n = 13; // the columns() count
    Ok(conn
        .query_row(&sql, [key], |r| {
            Ok(KeyedJob {
                job: row(r)?,
                fingerprint: r.get(n)?,
                created_ms: r.get(n + 1)?,
            })
        })
        .optional()?)
}

/// Forgets an idempotency key (it expired): the job stays, the key can be used again.
pub fn expire_key(conn: &Connection, key: &str) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET idempotency_key = NULL WHERE idempotency_key = ?1",
        [key],
    )?;
    Ok(())
}

/// The job submitted with this idempotency key.
pub fn find_by_key(conn: &Connection, key: &str) -> Result<Option<JobRow>, StoreError> {
    let sql = format!("SELECT {} FROM jobs WHERE idempotency_key = ?1", columns());
    Ok(conn.query_row(&sql, [key], row).optional()?)
}

/// Cancels a job that has not started (queued, or waiting for acceptance), with the reason as
/// an event. Returns the cancelled job, or `None` when it was not in such a state (nothing
/// changed). One statement, so a runner starting it at the same moment cannot be overruled.
pub fn cancel_unstarted(
    conn: &Connection,
    id: i64,
    reason: &str,
) -> Result<Option<JobRow>, StoreError> {
    let changed = conn.execute(
        "UPDATE jobs SET state = 'cancelled', reason = ?2, finished_ms = ?3
         WHERE id = ?1 AND state IN ('queued', 'waiting_for_operator') AND started_ms IS NULL",
        params![id, reason, now_ms()],
    )?;
    if changed == 0 {
        return Ok(None);
    }
    add_event(conn, id, "finished", reason, &serde_json::json!({}))?;
    get(conn, id)
}

/// Accepts a scheduler's job waiting for an operator: it becomes `queued`, with an event
/// naming who accepted it. `None` when it was not waiting (nothing changed).
pub fn accept(conn: &Connection, id: i64, by: &str) -> Result<Option<JobRow>, StoreError> {
    let changed = conn.execute(
        "UPDATE jobs SET state = 'queued'
         WHERE id = ?1 AND state = 'waiting_for_operator' AND started_ms IS NULL",
        params![id],
    )?;
    if changed == 0 {
        return Ok(None);
    }
    add_event(
        conn,
        id,
        "accepted",
        &format!("accepted by {by}"),
        &serde_json::json!({"by": by}),
    )?;
    get(conn, id)
}

/// Of `ids`, those queued or running (or waiting), in id order.
pub fn unfinished(conn: &Connection, ids: &[i64]) -> Result<Vec<i64>, StoreError> {
    let mut stmt = conn.prepare(
        "SELECT state FROM jobs WHERE id = ?1 AND state IN ('queued', 'running', 'waiting_for_operator')",
    )?;
    let mut out = Vec::new();
    for &id in ids {
        if stmt.exists([id])? {
            out.push(id);
        }
    }
    Ok(out)
}

pub fn get(conn: &Connection, id: i64) -> Result<Option<JobRow>, StoreError> {
    let sql = format!("SELECT {} FROM jobs WHERE id = ?1", columns());
    Ok(conn.query_row(&sql, [id], row).optional()?)
}

/// Moves a job to `running`, recording the model version it works with.
pub fn start(conn: &Connection, id: i64, model_version: u64) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET state = 'running', started_ms = ?2, model_version = ?3 WHERE id = ?1",
        params![id, now_ms(), model_version as i64],
    )?;
    Ok(())
}

/// Ends a job: `succeeded` with a result, or `failed` / `cancelled` with the reason.
pub fn finish(
    conn: &Connection,
    id: i64,
    state: &str,
    reason: Option<&str>,
    result: Option<&serde_json::Value>,
) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET state = ?2, reason = ?3, result = ?4, finished_ms = ?5 WHERE id = ?1",
        params![id, state, reason, result.map(|r| r.to_string()), now_ms()],
    )?;
    Ok(())
}

/// Appends an event.
pub fn add_event(
    conn: &Connection,
    id: i64,
    phase: &str,
    message: &str,
    data: &serde_json::Value,
) -> Result<(), StoreError> {
    conn.execute(
        "INSERT INTO job_events (job_id, t_ms, phase, message, data) VALUES (?1, ?2, ?3, ?4, ?5)",
        params![id, now_ms(), phase, message, data.to_string()],
    )?;
    Ok(())
}

pub fn events(conn: &Connection, id: i64) -> Result<Vec<EventRow>, StoreError> {
    let sql = format!(
        "SELECT id, {}, phase, message, data FROM job_events WHERE job_id = ?1 ORDER BY id",
        iso_sql("t_ms")
    );
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map([id], |r| {
        Ok(EventRow {
            id: r.get(0)?,
            time: r.get(1)?,
            phase: r.get(2)?,
            message: r.get(3)?,
            data: json_or_text(r.get(4)?),
        })
    })?;
    Ok(rows.collect::<Result<Vec<_>, _>>()?)
}

/// Filters for listing. `None` means any.
#[derive(Debug, Clone, Default)]
pub struct JobQuery {
    pub state: Option<String>,
    pub kind: Option<String>,
    pub since_ms: Option<i64>,
    pub until_ms: Option<i64>,
    /// Cursor: only jobs with a smaller id (newest first).
    pub before_id: Option<i64>,
    pub limit: usize,
}

/// Jobs newest first.
pub fn list(conn: &Connection, q: &JobQuery) -> Result<Vec<JobRow>, StoreError> {
    let sql = format!(
        "SELECT {} FROM jobs WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR kind = ?2)
           AND (?3 IS NULL OR created_ms >= ?3) AND (?4 IS NULL OR created_ms < ?4) AND (?5 IS NULL OR id < ?5)
         ORDER BY id DESC LIMIT ?6",
        columns()
    );
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map(
        params![
            q.state,
            q.kind,
            q.since_ms,
            q.until_ms,
            q.before_id,
            q.limit as i64
        ],
        row,
    )?;
    Ok(rows.collect::<Result<Vec<_>, _>>()?)
}

/// On start: jobs left running, waiting or queued by a server that stopped are `interrupted`.
/// Returns their ids.
pub fn interrupt_unfinished(conn: &Connection) -> Result<Vec<i64>, StoreError> {
    let mut stmt = conn.prepare(
        "SELECT id FROM jobs WHERE state IN ('queued', 'running', 'waiting_for_operator')",
    )?;
    let ids = stmt
        .query_map([], |r| r.get::<_, i64>(0))?
        .collect::<Result<Vec<_>, _>>()?;
    for id in &ids {
        conn.execute(
            "UPDATE jobs SET state = 'interrupted', reason = 'the server stopped before the job finished; it is not resumed by itself', finished_ms = ?2 WHERE id = ?1",
            params![id, now_ms()],
        )?;
        add_event(
            conn,
            *id,
            "interrupted",
            "the server stopped before the job finished",
            &serde_json::json!({}),
        )?;
    }
    Ok(ids)
}

/// Moves a running job to `waiting_for_operator` (a prompt) or back to `running`.
pub fn set_waiting(conn: &Connection, id: i64, waiting: bool) -> Result<(), StoreError> {
    let (from, to) = if waiting {
        ("running", "waiting_for_operator")
    } else {
        ("waiting_for_operator", "running")
    };
    conn.execute(
        "UPDATE jobs SET state = ?3 WHERE id = ?1 AND state = ?2",
        params![id, from, to],
    )?;
    Ok(())
}

/// Records the calibration a job works with.
pub fn set_calibration(
    conn: &Connection,
    id: i64,
    calibration_id: Option<i64>,
) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET calibration_id = ?2 WHERE id = ?1",
        params![id, calibration_id],
    )?;
    Ok(())
}

/// [`start`] at a given time (the job journal writes a start kept in memory with the time it
/// happened).
pub fn start_at(
    conn: &Connection,
    id: i64,
    model_version: u64,
    t_ms: i64,
) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET state = 'running', started_ms = ?2, model_version = ?3 WHERE id = ?1",
        params![id, t_ms, model_version as i64],
    )?;
    Ok(())
}

/// [`finish`] at a given time.
pub fn finish_at(
    conn: &Connection,
    id: i64,
    state: &str,
    reason: Option<&str>,
    result: Option<&serde_json::Value>,
    t_ms: i64,
) -> Result<(), StoreError> {
    conn.execute(
        "UPDATE jobs SET state = ?2, reason = ?3, result = ?4, finished_ms = ?5 WHERE id = ?1",
        params![id, state, reason, result.map(|r| r.to_string()), t_ms],
    )?;
    Ok(())
}

/// [`add_event`] at a given time.
pub fn add_event_at(
    conn: &Connection,
    id: i64,
    phase: &str,
    message: &str,
    data: &serde_json::Value,
    t_ms: i64,
) -> Result<(), StoreError> {
    conn.execute(
        "INSERT INTO job_events (job_id, t_ms, phase, message, data) VALUES (?1, ?2, ?3, ?4, ?5)",
        params![id, t_ms, phase, message, data.to_string()],
    )?;
    Ok(())
}
