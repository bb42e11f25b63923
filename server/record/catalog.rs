//! The `recordings` table: one row per MCAP file (path relative to the recordings folder,
//! time range in ms since the epoch, size, SHA-256, the job ids inside, message count, state
//! `open` while written, `closed` when finished with its summary, `recovered` when a run that
//! died left it open and the next start read what was readable), and the one function that
//! turns a row's path into a file inside the recordings folder.

use std::path::{Component, Path, PathBuf};

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;

use crate::store::StoreError;

/// A row of `recordings`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordingRow {
    pub id: i64,
    /// Relative to the recordings folder.
    pub path: String,
    pub started_ms: i64,
    pub ended_ms: Option<i64>,
    pub size_bytes: Option<i64>,
    pub sha256: Option<String>,
    pub jobs: Vec<i64>,
    pub state: String,
    pub messages: Option<i64>,
    pub note: Option<String>,
}

const COLUMNS: &str =
    "id, path, started_ms, ended_ms, size_bytes, sha256, jobs, status, messages, note";

fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<RecordingRow> {
    let jobs: String = r.get(6)?;
    Ok(RecordingRow {
        id: r.get(0)?,
        path: r.get(1)?,
        started_ms: r.get(2)?,
        ended_ms: r.get(3)?,
        size_bytes: r.get(4)?,
        sha256: r.get(5)?,
        jobs: serde_json::from_str(&jobs).unwrap_or_default(),
        state: r.get(7)?,
        messages: r.get(8)?,
        note: r.get(9)?,
    })
}

/// Lists a new file as `open`; returns its id.
pub fn insert_open(c: &Connection, path: &str, started_ms: i64) -> Result<i64, StoreError> {
    c.execute(
        "INSERT INTO recordings (path, started_ms, status) VALUES (?1, ?2, 'open')",
        params![path, started_ms],
    )?;
    Ok(c.last_insert_rowid())
}

/// What is known about a file once it is closed or recovered.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub ended_ms: i64,
    pub size_bytes: u64,
    /// `None` when there is no file to hash.
    pub sha256: Option<String>,
    pub jobs: Vec<i64>,
    pub messages: u64,
    pub note: String,
}

/// Marks a row `closed` or `recovered` with what is known about its file, and enters the
/// file in the audit chain in the same transaction: a `recording.closed` or
/// `recording.recovered` row (actor `system`, target `recording/{id}`) with its path, size,
/// SHA-256 and message count, so a file replaced later no longer matches the chain.
pub fn finish(c: &Connection, id: i64, state: &str, o: &Outcome) -> Result<(), StoreError> {
    crate::store::audit::write_transaction(c, |c| {
        let path = update_finished(c, id, state, o)?;
        crate::store::audit::record(
            c,
            &crate::store::audit::AuditEntry {
                actor: &crate::store::audit::Actor::system(),
                action: &format!("recording.{state}"),
                target: Some(&format!("recording/{id}")),
                outcome: "ok",
                details: serde_json::json!({"path": path, "size_bytes": o.size_bytes,
                    "sha256": o.sha256, "messages": o.messages, "note": o.note}),
            },
        )?;
        Ok(())
    })
}

fn update_finished(
    c: &Connection,
    id: i64,
    state: &str,
    o: &Outcome,
) -> Result<Option<String>, StoreError> {
    let jobs = serde_json::to_string(&o.jobs).unwrap_or_else(|_| "[]".into());
    c.execute(
        "UPDATE recordings SET ended_ms = ?2, size_bytes = ?3, sha256 = ?4, jobs = ?5, status = ?6,
                messages = ?7, note = ?8 WHERE id = ?1",
        params![
            id,
            o.ended_ms,
            o.size_bytes as i64,
            o.sha256,
            jobs,
            state,
            o.messages as i64,
            o.note
        ],
    )?;
    Ok(
        c.query_row("SELECT path FROM recordings WHERE id = ?1", [id], |r| {
            r.get(0)
        })
        .optional()?,
    )
}

/// Rows still `open` (files being written, or left by a run that died).
pub fn open_rows(c: &Connection) -> Result<Vec<RecordingRow>, StoreError> {
    let mut stmt = c.prepare(&format!(
        "SELECT {COLUMNS} FROM recordings WHERE status = 'open' ORDER BY id"
    ))?;
    let rows = stmt.query_map([], row)?.collect::<Result<Vec<_>, _>>()?;
    Ok(rows)
}

/// One row.
pub fn get(c: &Connection, id: i64) -> Result<Option<RecordingRow>, StoreError> {
    Ok(c.query_row(
        &format!("SELECT {COLUMNS} FROM recordings WHERE id = ?1"),
        [id],
        row,
    )
    .optional()?)
}

/// Filters of [`list`].
#[derive(Debug, Clone, Default)]
pub struct ListQuery {
    /// Only files whose time range overlaps `[since_ms, until_ms]`.
    pub since_ms: Option<i64>,
    pub until_ms: Option<i64>,
    pub state: Option<String>,
    /// Only files with this job inside.
    pub job: Option<i64>,
    /// Rows with an id below this (newest first).
    pub before_id: Option<i64>,
    pub limit: usize,
}

/// Rows, newest first.
pub fn list(c: &Connection, q: &ListQuery) -> Result<Vec<RecordingRow>, StoreError> {
    let mut stmt = c.prepare(&format!(
        "SELECT {COLUMNS} FROM recordings
         WHERE (?1 IS NULL OR COALESCE(ended_ms, 9223372036854775807) >= ?1)
           AND (?2 IS NULL OR started_ms <= ?2)
           AND (?3 IS NULL OR status = ?3)
           AND (?4 IS NULL OR EXISTS (SELECT 1 FROM json_each(recordings.jobs) WHERE value = ?4))
           AND (?5 IS NULL OR id < ?5)
         ORDER BY id DESC LIMIT ?6"
    ))?;
    let rows = stmt
        .query_map(
            params![
                q.since_ms,
                q.until_ms,
                q.state,
                q.job,
                q.before_id,
                q.limit as i64
            ],
            row,
        )?
        .collect::<Result<Vec<_>, _>>()?;
    Ok(rows)
}

/// Why a row's path cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("recording path {path:?} {reason}")]
pub struct PathRefused {
    pub path: String,
    pub reason: &'static str,
}

/// The file of a row: `dir` joined with a relative path of plain components only, so no path
/// in the table (or from anywhere else) can reach outside the recordings folder; a symbolic
/// link inside the folder that points out of it is refused too.
pub fn resolve(dir: &Path, relative: &str) -> Result<PathBuf, PathRefused> {
    let refuse = |reason| PathRefused {
        path: relative.to_string(),
        reason,
    };
    let p = Path::new(relative);
    if relative.is_empty() {
        return Err(refuse("is empty"));
    }
    for component in p.components() {
        match component {
            Component::Normal(_) => {}
            Component::ParentDir => return Err(refuse("climbs out with `..`")),
            Component::RootDir | Component::Prefix(_) => {
                return Err(refuse(
                    "is absolute; it must be relative to the recordings folder",
                ));
            }
            Component::CurDir => return Err(refuse("contains `.`")),
        }
    }
    let full = dir.join(p);
    if let (Ok(real_dir), Ok(real)) = (dir.canonicalize(), full.canonicalize())
        && !real.starts_with(&real_dir)
    {
        return Err(refuse("leads outside the recordings folder through a link"));
    }
    Ok(full)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_escape_the_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for bad in ["../x.mcap", "/etc/passwd", "a/../../b", "", "./x.mcap"] {
            assert!(resolve(dir.path(), bad).is_err(), "{bad}");
        }
        assert_eq!(
            resolve(dir.path(), "tubedock-1.mcap").unwrap(),
            dir.path().join("tubedock-1.mcap")
        );
        #[cfg(unix)]
        {
            let outside = tempfile::tempdir().unwrap();
            std::fs::write(outside.path().join("secret"), b"x").unwrap();
            std::os::unix::fs::symlink(outside.path().join("secret"), dir.path().join("link"))
                .unwrap();
            let err = resolve(dir.path(), "link").unwrap_err();
            assert!(err.to_string().contains("link"), "{err}");
        }
    }
}
