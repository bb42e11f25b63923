//! The audit log: every state-changing action goes through [`record`], and so does every
//! refused one (with its outcome: `ok`, or the status and code of the refusal, e.g.
//! `409 lease_held`). Rows are never updated or deleted.
//!
//! ## The hash chain (issue 21, finding 9)
//!
//! Every row carries `prev_hash` and `hash`, lowercase hex SHA-256, with the domain separation
//! of RFC 6962/9162 (0x00 for a leaf, 0x01 for an interior node):
//!
//! - `leaf = SHA-256(0x00 || canonical(row))`, where `canonical(row)` is the fields `id`,
//!   `t_ms`, `actor`, `role`, `action`, `target`, `outcome`, `details` in that order, each
//!   encoded as: an integer as 8 bytes big-endian two's complement; a text as 0x01, its
//!   UTF-8 length as 4 bytes big-endian, then the bytes; a NULL text as the single byte 0x00.
//!   `details` is the stored JSON text, byte for byte.
//! - `hash = SHA-256(0x01 || prev || leaf)` with `prev` the 32 bytes of `prev_hash`;
//! - `prev_hash` is the previous row's `hash`; the first row's is [`genesis_hash`],
//!   SHA-256 of the ASCII text `tubedock audit log genesis v1`.
//!
//! [`record`] computes both inside its insert's write transaction (`BEGIN IMMEDIATE`, or a
//! savepoint inside a caller's transaction), so every writer — the server, the CLI, another
//! process — appends to the one chain; a unique index on `prev_hash` makes a fork impossible
//! even so. [`verify_chain`] walks the rows and names the first one deleted (a gap in the ids),
//! changed (its hash does not match its content) or inserted (no hash, or a `prev_hash` that
//! is not the previous row's hash); [`Checkpoint`]s (signed with Ed25519) pin the chain at a
//! row so that a rewrite that recomputes every hash is caught too.
//!
//! Recordings enter the chain as `recording.closed` / `recording.recovered` rows with the
//! file's path, size and SHA-256 (`record::catalog::finish`); tokens as `token.create` rows
//! with the token's `token_hash`, and only those tokens are accepted ([`token_is_vouched`],
//! [`vouched_token_hashes`]).

use std::collections::HashSet;

use rusqlite::{Connection, OptionalExtension, TransactionBehavior, params};
use serde::Serialize;
use sha2::{Digest, Sha256};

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

/// Appends an entry, chained to the last row; returns its id.
///
/// Takes SQLite's write lock before reading the last row's hash (`BEGIN IMMEDIATE` when no
/// transaction is open; inside a caller's transaction, a savepoint in it), so two writers can
/// never chain from the same row.
pub fn record(conn: &Connection, entry: &AuditEntry<'_>) -> Result<i64, StoreError> {
    record_at(conn, entry, now_ms())
}

/// [`record`] for an entry that happened at `t_ms` (ms since the epoch; e.g. an entry kept in
/// memory while the database refused writes); the time is part of the row's leaf hash.
pub fn record_at(conn: &Connection, entry: &AuditEntry<'_>, t_ms: i64) -> Result<i64, StoreError> {
    let details = entry.details.to_string();
    let append = |c: &Connection| -> Result<i64, StoreError> {
        let (id, prev) = chain_tip(c)?;
        let id = id + 1;
        let leaf = leaf_hash(&RowContent {
            id,
            t_ms,
            actor: &entry.actor.name,
            role: entry.actor.role.as_deref(),
            action: entry.action,
            target: entry.target,
            outcome: entry.outcome,
            details: &details,
        });
        let hash = chain_hash(&prev, &leaf);
        c.execute(
            "INSERT INTO audit_log (id, t_ms, actor, role, action, target, outcome, details, prev_hash, hash)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
            params![
                id,
                t_ms,
                entry.actor.name,
                entry.actor.role,
                entry.action,
                entry.target,
                entry.outcome,
                details,
                hex(&prev),
                hex(&hash)
            ],
        )?;
        Ok(id)
    };
    write_transaction(conn, append)
}

/// Runs `f` in a write transaction: `BEGIN IMMEDIATE` (the write lock taken first) when none
/// is open, else a savepoint in the caller's; committed when `f` succeeds, rolled back if not.
pub fn write_transaction<T>(
    conn: &Connection,
    f: impl FnOnce(&Connection) -> Result<T, StoreError>,
) -> Result<T, StoreError> {
    if conn.is_autocommit() {
        let tx = rusqlite::Transaction::new_unchecked(conn, TransactionBehavior::Immediate)?;
        let value = f(&tx)?;
        tx.commit()?;
        Ok(value)
    } else {
        conn.execute_batch("SAVEPOINT tubedock_write")?;
        match f(conn) {
            Ok(value) => {
                conn.execute_batch("RELEASE tubedock_write")?;
                Ok(value)
            }
            Err(e) => {
                let _ = conn.execute_batch("ROLLBACK TO tubedock_write; RELEASE tubedock_write");
                Err(e)
            }
        }
    }
}

/// The last row's id (0 for an empty log) and the hash the next row chains from: the last
/// row's `hash`, or — when that row was written without one (outside tubedock) — the hash
/// it would have had, so the chain goes on and [`verify_chain`] names that row alone.
fn chain_tip(c: &Connection) -> Result<(i64, [u8; 32]), StoreError> {
    // The id and hash alone (a row's details can be long); the whole row only when it has
    // no usable hash.
    let last: Option<(i64, Option<String>)> = c
        .query_row(
            "SELECT id, hash FROM audit_log ORDER BY id DESC LIMIT 1",
            [],
            |r| Ok((r.get(0)?, r.get(1).ok().flatten())),
        )
        .optional()?;
    let Some((id, hash)) = last else {
        return Ok((0, genesis_hash()));
    };
    if let Some(h) = hash.as_deref().and_then(unhex32) {
        return Ok((id, h));
    }
    let row = c.query_row(
        &format!("SELECT {ROW_COLUMNS} FROM audit_log WHERE id = ?1"),
        [id],
        stored_row,
    )?;
    Ok((id, row.link_hash(&genesis_hash())))
}

// ------------------------------------------------------------------ hashing

/// The fields of a row that its leaf hash covers.
#[derive(Debug, Clone, Copy)]
pub struct RowContent<'a> {
    pub id: i64,
    pub t_ms: i64,
    pub actor: &'a str,
    pub role: Option<&'a str>,
    pub action: &'a str,
    pub target: Option<&'a str>,
    pub outcome: &'a str,
    /// The stored JSON text, byte for byte.
    pub details: &'a str,
}

/// The chain's starting value: SHA-256 of `tubedock audit log genesis v1`.
pub fn genesis_hash() -> [u8; 32] {
    Sha256::digest(b"tubedock audit log genesis v1").into()
}

/// `SHA-256(0x00 || canonical(row))` (the encoding is stated in the module docs).
pub fn leaf_hash(row: &RowContent<'_>) -> [u8; 32] {
    fn text(h: &mut Sha256, t: Option<&str>) {
        match t {
            None => h.update([0u8]),
            Some(t) => {
                h.update([1u8]);
                h.update((t.len() as u32).to_be_bytes());
                h.update(t.as_bytes());
            }
        }
    }
    let mut h = Sha256::new();
    h.update([0x00]);
    h.update(row.id.to_be_bytes());
    h.update(row.t_ms.to_be_bytes());
    text(&mut h, Some(row.actor));
    text(&mut h, row.role);
    text(&mut h, Some(row.action));
    text(&mut h, row.target);
    text(&mut h, Some(row.outcome));
    text(&mut h, Some(row.details));
    h.finalize().into()
}

/// `SHA-256(0x01 || prev || leaf)`.
pub fn chain_hash(prev: &[u8; 32], leaf: &[u8; 32]) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update([0x01]);
    h.update(prev);
    h.update(leaf);
    h.finalize().into()
}

/// Lowercase hex.
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut out = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        out.push(DIGITS[(b >> 4) as usize] as char);
        out.push(DIGITS[(b & 0xf) as usize] as char);
    }
    out
}

/// 32 bytes from 64 hex digits; `None` for anything else.
pub fn unhex32(text: &str) -> Option<[u8; 32]> {
    let t = text.trim().as_bytes();
    if t.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, pair) in t.chunks_exact(2).enumerate() {
        out[i] = (nibble(pair[0])? << 4) | nibble(pair[1])?;
    }
    Some(out)
}

fn nibble(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Bytes from hex digits (either case); `None` when the text is not even-length hex.
pub fn unhex(text: &str) -> Option<Vec<u8>> {
    let t = text.trim().as_bytes();
    if !t.len().is_multiple_of(2) {
        return None;
    }
    t.chunks_exact(2)
        .map(|pair| Some((nibble(pair[0])? << 4) | nibble(pair[1])?))
        .collect()
}

// ------------------------------------------------------------------ verifying

const ROW_COLUMNS: &str =
    "id, t_ms, actor, role, action, target, outcome, details, prev_hash, hash";

/// A row as stored, every column as it is (a column of the wrong type reads as `None`, and the
/// row then fails its hash).
#[derive(Debug, Clone)]
struct StoredRow {
    id: i64,
    t_ms: Option<i64>,
    actor: Option<String>,
    role: Option<String>,
    action: Option<String>,
    target: Option<String>,
    outcome: Option<String>,
    details: Option<String>,
    prev_hash: Option<String>,
    hash: Option<String>,
}

fn stored_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<StoredRow> {
    Ok(StoredRow {
        id: r.get(0)?,
        t_ms: r.get(1).ok(),
        actor: r.get(2).ok(),
        role: r.get(3).ok().flatten(),
        action: r.get(4).ok(),
        target: r.get(5).ok().flatten(),
        outcome: r.get(6).ok(),
        details: r.get(7).ok(),
        prev_hash: r.get(8).ok().flatten(),
        hash: r.get(9).ok().flatten(),
    })
}

impl StoredRow {
    /// The leaf hash of the content; `None` when a NOT NULL column is missing or mistyped.
    fn leaf(&self) -> Option<[u8; 32]> {
        Some(leaf_hash(&RowContent {
            id: self.id,
            t_ms: self.t_ms?,
            actor: self.actor.as_deref()?,
            role: self.role.as_deref(),
            action: self.action.as_deref()?,
            target: self.target.as_deref(),
            outcome: self.outcome.as_deref()?,
            details: self.details.as_deref()?,
        }))
    }

    /// The hash the next row links to: the stored `hash`, or (a row without one) the hash
    /// computed from its own `prev_hash` (else `fallback_prev`) and its content.
    fn link_hash(&self, fallback_prev: &[u8; 32]) -> [u8; 32] {
        if let Some(h) = self.hash.as_deref().and_then(unhex32) {
            return h;
        }
        let prev = self
            .prev_hash
            .as_deref()
            .and_then(unhex32)
            .unwrap_or(*fallback_prev);
        chain_hash(&prev, &self.leaf().unwrap_or([0; 32]))
    }
}

/// What was wrong with the chain at a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProblemKind {
    /// Rows are missing: the ids jump.
    Deleted,
    /// The row's hash does not match its content.
    Changed,
    /// The row was not appended by tubedock: it has no hash, or its `prev_hash` is not the
    /// previous row's hash.
    Inserted,
}

/// One break in the chain.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Problem {
    pub kind: ProblemKind,
    /// The first row deleted (for `deleted`), or the row changed or inserted.
    pub row: i64,
    /// The row at which it shows (for `deleted`: the first row after the gap).
    pub found_at: i64,
    pub message: String,
}

/// The result of walking the whole chain.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ChainReport {
    pub rows: u64,
    pub last_id: i64,
    /// The last row's stored hash (what a checkpoint pins).
    pub last_hash: Option<String>,
    /// Row 1's hash: names this database among tubedock databases.
    pub first_hash: Option<String>,
    /// The first problems in id order (at most [`MAX_PROBLEMS`]).
    pub problems: Vec<Problem>,
    /// Every problem found, listed or not.
    pub problem_count: u64,
    /// Rows `1..=intact_through` are an unbroken chain from the genesis value.
    pub intact_through: i64,
    /// The hash of row `pinned` recomputed from the genesis value over every row's content in
    /// id order, when [`verify_chain`] was asked for one (a checkpoint's row) and it exists.
    pub pinned: Option<(i64, String)>,
}

impl ChainReport {
    pub fn is_intact(&self) -> bool {
        self.problem_count == 0
    }

    pub fn first_problem(&self) -> Option<&Problem> {
        self.problems.first()
    }
}

/// Problems listed at most by [`verify_chain`] (the count goes on).
pub const MAX_PROBLEMS: usize = 100;

/// Walks every row in id order and checks the chain; `pin`: also recompute the chain over the
/// content alone up to that row (for a checkpoint).
pub fn verify_chain(conn: &Connection, pin: Option<i64>) -> Result<ChainReport, StoreError> {
    verify_chain_visit(conn, pin, &mut |_, _| {})
}

/// [`verify_chain`], calling `intact_row(action, details)` for every row of the intact prefix.
fn verify_chain_visit(
    conn: &Connection,
    pin: Option<i64>,
    intact_row: &mut dyn FnMut(&str, &str),
) -> Result<ChainReport, StoreError> {
    let mut stmt = conn.prepare(&format!("SELECT {ROW_COLUMNS} FROM audit_log ORDER BY id"))?;
    let mut rows = stmt.query([])?;
    let genesis = genesis_hash();
    let mut report = ChainReport::default();
    let mut prev_id = 0i64;
    let mut expected_prev = genesis;
    // The chain recomputed over content only (never the stored hashes).
    let mut recomputed = genesis;
    let mut broken = false;
    while let Some(r) = rows.next()? {
        let row = stored_row(r)?;
        report.rows += 1;
        let leaf = row.leaf();
        recomputed = chain_hash(&recomputed, &leaf.unwrap_or([0; 32]));
        if pin == Some(row.id) {
            report.pinned = Some((row.id, hex(&recomputed)));
        }
        let stored_prev = row.prev_hash.as_deref().and_then(unhex32);
        let stored_hash = row.hash.as_deref().and_then(unhex32);
        let problem = if row.id != prev_id + 1 {
            let (first, last) = (prev_id + 1, row.id - 1);
            Some(Problem {
                kind: ProblemKind::Deleted,
                row: first,
                found_at: row.id,
                message: if first == last {
                    format!(
                        "row {first} was deleted (the ids jump from {prev_id} to {})",
                        row.id
                    )
                } else {
                    format!(
                        "rows {first} to {last} were deleted (the ids jump from {prev_id} to {})",
                        row.id
                    )
                },
            })
        } else if stored_hash.is_none() || stored_prev.is_none() {
            Some(Problem {
                kind: ProblemKind::Inserted,
                row: row.id,
                found_at: row.id,
                message: format!(
                    "row {} was inserted: it has no chain hash (it was not written by tubedock)",
                    row.id
                ),
            })
        } else if stored_prev != Some(expected_prev) {
            Some(Problem {
                kind: ProblemKind::Inserted,
                row: row.id,
                found_at: row.id,
                message: format!(
                    "row {} was inserted: its prev_hash is not the hash of row {prev_id}",
                    row.id
                ),
            })
        } else if leaf.map(|l| chain_hash(&expected_prev, &l)) != stored_hash {
            Some(Problem {
                kind: ProblemKind::Changed,
                row: row.id,
                found_at: row.id,
                message: format!(
                    "row {} was changed: its hash does not match its content",
                    row.id
                ),
            })
        } else {
            None
        };
        match problem {
            Some(p) => {
                broken = true;
                report.problem_count += 1;
                if report.problems.len() < MAX_PROBLEMS {
                    report.problems.push(p);
                }
            }
            None if !broken => {
                report.intact_through = row.id;
                if let (Some(action), Some(details)) = (&row.action, &row.details) {
                    intact_row(action, details);
                }
            }
            None => {}
        }
        if row.id == 1 {
            report.first_hash = row.hash.clone();
        }
        expected_prev = row.link_hash(&expected_prev);
        prev_id = row.id;
        report.last_id = row.id;
        report.last_hash = row.hash.clone();
    }
    Ok(report)
}

/// The server's start-up check: walks the chain; a broken one is logged loudly and audited
/// (`audit.chain_broken`, target the first bad row, with the first problems in the details),
/// and — unless `allow_broken` — refused with one line naming the row. Returns the report.
pub fn check_chain_at_start(
    conn: &Connection,
    allow_broken: bool,
) -> Result<ChainReport, StoreError> {
    let report = verify_chain(conn, None)?;
    let Some(first) = report.first_problem().cloned() else {
        return Ok(report);
    };
    record(
        conn,
        &AuditEntry {
            actor: &Actor::system(),
            action: "audit.chain_broken",
            target: Some(&format!("audit/{}", first.row)),
            outcome: if allow_broken { "ok" } else { "refused" },
            details: serde_json::json!({
                "first_problem": first,
                "problem_count": report.problem_count,
                "problems": report.problems.iter().take(10).collect::<Vec<_>>(),
                "intact_through": report.intact_through,
                "served_anyway": allow_broken,
            }),
        },
    )?;
    if allow_broken {
        // Refused, the error line is the loud part; served anyway, this is.
        tracing::error!(
            row = first.row,
            problems = report.problem_count,
            "AUDIT LOG TAMPERED WITH: {}; serving anyway (--allow-broken-audit)",
            first.message
        );
        return Ok(report);
    }
    Err(StoreError::ChainBroken {
        message: first.message,
        problems: report.problem_count,
    })
}

/// The `token_hash`es of the `token.create` rows in the intact part of the chain (from the
/// first row up to the first problem): the only tokens that may be accepted. A token put
/// straight into `api_tokens`, without its row, is not among them. One walk of the chain.
pub fn vouched_token_hashes(conn: &Connection) -> Result<HashSet<String>, StoreError> {
    Ok(verify_chain_and_vouch(conn)?.1)
}

/// [`verify_chain`] and [`vouched_token_hashes`] in one walk of the chain.
pub fn verify_chain_and_vouch(
    conn: &Connection,
) -> Result<(ChainReport, HashSet<String>), StoreError> {
    let mut hashes = HashSet::new();
    let report = verify_chain_visit(conn, None, &mut |action, details| {
        if action == "token.create"
            && let Ok(v) = serde_json::from_str::<serde_json::Value>(details)
            && let Some(h) = v["token_hash"].as_str()
        {
            hashes.insert(h.to_string());
        }
    })?;
    Ok((report, hashes))
}

/// Whether the token whose SHA-256 is `token_hash` has its `token.create` row in the chain,
/// checked on that row alone (its hash matches its content and links to the row before it):
/// cheap enough for every request. The whole chain is checked at start ([`verify_chain`]).
pub fn token_is_vouched(conn: &Connection, token_hash: &str) -> Result<bool, StoreError> {
    let row = conn
        .query_row(
            &format!(
                "SELECT {ROW_COLUMNS} FROM audit_log WHERE action = 'token.create'
                   AND json_extract(details, '$.token_hash') = ?1 ORDER BY id LIMIT 1"
            ),
            [token_hash],
            stored_row,
        )
        .optional()?;
    let Some(row) = row else {
        return Ok(false);
    };
    let before = conn
        .query_row(
            &format!("SELECT {ROW_COLUMNS} FROM audit_log WHERE id = ?1"),
            [row.id - 1],
            stored_row,
        )
        .optional()?;
    let expected_prev = match before {
        Some(b) => b.hash.as_deref().and_then(unhex32),
        None if row.id == 1 => Some(genesis_hash()),
        None => None,
    };
    let prev = row.prev_hash.as_deref().and_then(unhex32);
    let linked = expected_prev.is_some() && prev == expected_prev;
    let hashed = match (prev, row.leaf()) {
        (Some(p), Some(leaf)) => {
            row.hash.as_deref().and_then(unhex32) == Some(chain_hash(&p, &leaf))
        }
        _ => false,
    };
    Ok(linked && hashed)
}

/// Appends a `token.create` row (actor `system`) with the `token_hash` of every token in
/// `api_tokens` that no `token.create` row names yet (migration 3: tokens made before rows
/// carried their hash). Returns how many.
pub fn vouch_existing_tokens(conn: &Connection) -> Result<u64, StoreError> {
    let mut stmt = conn.prepare(
        "SELECT name, role, token_hash FROM api_tokens WHERE token_hash NOT IN
           (SELECT json_extract(details, '$.token_hash') FROM audit_log
             WHERE action = 'token.create' AND json_extract(details, '$.token_hash') IS NOT NULL)
         ORDER BY id",
    )?;
    let tokens = stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, String>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
            ))
        })?
        .collect::<Result<Vec<_>, _>>()?;
    for (name, role, token_hash) in &tokens {
        record(
            conn,
            &AuditEntry {
                actor: &Actor::system(),
                action: "token.create",
                target: Some(&format!("token/{name}")),
                outcome: "ok",
                details: serde_json::json!({"role": role, "token_hash": token_hash,
                    "reason": "migration 0003: a token made before audit rows carried token hashes"}),
            },
        )?;
    }
    Ok(tokens.len() as u64)
}

/// Chains rows that have no hash yet, in id order, from the last chained row before them
/// (migration 3: the rows written before the chain existed). Returns how many it chained.
pub fn chain_unchained(conn: &Connection) -> Result<u64, rusqlite::Error> {
    let mut stmt = conn.prepare(&format!("SELECT {ROW_COLUMNS} FROM audit_log ORDER BY id"))?;
    let rows = stmt
        .query_map([], stored_row)?
        .collect::<Result<Vec<_>, _>>()?;
    let mut prev = genesis_hash();
    let mut chained = 0;
    for row in rows {
        if row.hash.is_none() {
            let hash = chain_hash(&prev, &row.leaf().unwrap_or([0; 32]));
            conn.execute(
                "UPDATE audit_log SET prev_hash = ?2, hash = ?3 WHERE id = ?1",
                params![row.id, hex(&prev), hex(&hash)],
            )?;
            prev = hash;
            chained += 1;
        } else {
            prev = row.link_hash(&prev);
        }
    }
    Ok(chained)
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

// ------------------------------------------------------------------ checkpoints

/// What a checkpoint states: at `time_ms`, row `row_id` of the database whose application id
/// is `application_id` and whose row 1 has hash `first_hash` had chain hash `chain_hash`, and
/// the log held `row_count` rows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct CheckpointStatement {
    /// `PRAGMA application_id`, hex (`0x5442444b`: a tubedock database).
    pub application_id: String,
    /// Row 1's hash (which database this is); `None` for an empty log.
    pub first_hash: Option<String>,
    pub row_id: i64,
    pub chain_hash: String,
    pub row_count: u64,
    /// When it was made, ms since the epoch.
    pub time_ms: i64,
}

impl CheckpointStatement {
    /// The exact bytes signed: one `key=value` line per field, in this order, after a first
    /// line naming the format (unambiguous: no field can hold a newline).
    pub fn signed_bytes(&self) -> Vec<u8> {
        format!(
            "{CHECKPOINT_FORMAT}\napplication_id={}\nfirst_hash={}\nrow_id={}\nchain_hash={}\nrow_count={}\ntime_ms={}\n",
            self.application_id,
            self.first_hash.as_deref().unwrap_or(""),
            self.row_id,
            self.chain_hash,
            self.row_count,
            self.time_ms
        )
        .into_bytes()
    }
}

/// The `format` of a checkpoint file, and the first line of what is signed.
pub const CHECKPOINT_FORMAT: &str = "tubedock.audit_checkpoint.v1";

/// A signed checkpoint, as written to a file (JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    pub format: String,
    pub statement: CheckpointStatement,
    /// ISO-8601 UTC of `statement.time_ms`, for people (not signed).
    pub time: String,
    /// Ed25519 public key, hex (32 bytes).
    pub public_key: String,
    /// Ed25519 signature of [`CheckpointStatement::signed_bytes`], hex (64 bytes).
    pub signature: String,
}

/// Why a checkpoint could not be made or does not hold.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("the audit log is empty: nothing to checkpoint")]
    Empty,
    #[error("the audit log's chain is broken ({0}): run `tubedock audit verify` first")]
    Broken(String),
    #[error("the signing key is not a valid Ed25519 seed")]
    BadKey,
    #[error("checkpoint: {0}")]
    Invalid(String),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// States the chain as it is now and signs it with the Ed25519 key whose 32-byte seed is
/// `seed`. Refuses a broken chain (a checkpoint vouches for an intact one).
pub fn make_checkpoint(conn: &Connection, seed: &[u8; 32]) -> Result<Checkpoint, CheckpointError> {
    let report = verify_chain(conn, None)?;
    if let Some(p) = report.first_problem() {
        return Err(CheckpointError::Broken(p.message.clone()));
    }
    let Some(chain_hash) = report.last_hash.clone() else {
        return Err(CheckpointError::Empty);
    };
    let app_id: i32 = conn
        .query_row("PRAGMA application_id", [], |r| r.get(0))
        .map_err(StoreError::from)?;
    let statement = CheckpointStatement {
        application_id: format!("{app_id:#010x}"),
        first_hash: report.first_hash.clone(),
        row_id: report.last_id,
        chain_hash,
        row_count: report.rows,
        time_ms: now_ms(),
    };
    let key = ring::signature::Ed25519KeyPair::from_seed_unchecked(seed)
        .map_err(|_| CheckpointError::BadKey)?;
    let signature = key.sign(&statement.signed_bytes());
    let time: String = conn
        .query_row(
            &format!("SELECT {}", iso_sql("?1")),
            [statement.time_ms],
            |r| r.get(0),
        )
        .map_err(StoreError::from)?;
    Ok(Checkpoint {
        format: CHECKPOINT_FORMAT.into(),
        statement,
        time,
        public_key: hex(ring::signature::KeyPair::public_key(&key).as_ref()),
        signature: hex(signature.as_ref()),
    })
}

/// The public key (hex) of the Ed25519 key whose seed is `seed`.
pub fn public_key_of(seed: &[u8; 32]) -> Result<String, CheckpointError> {
    let key = ring::signature::Ed25519KeyPair::from_seed_unchecked(seed)
        .map_err(|_| CheckpointError::BadKey)?;
    Ok(hex(ring::signature::KeyPair::public_key(&key).as_ref()))
}

/// How the log compares with a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CheckpointCheck {
    /// The signature is the checkpoint's public key's over its statement.
    pub signature_ok: bool,
    /// The checkpoint was made on a tubedock database with this log's row 1.
    pub same_database: bool,
    /// The chain recomputed from the log's content has the checkpoint's hash at its row.
    pub chain_ok: bool,
    /// What does not hold, in words (`None` when all of it does).
    pub problem: Option<String>,
}

/// Checks `checkpoint` against a chain walk made with `pin = Some(checkpoint row)`.
pub fn check_checkpoint(checkpoint: &Checkpoint, report: &ChainReport) -> CheckpointCheck {
    let s = &checkpoint.statement;
    let signature_ok = checkpoint.format == CHECKPOINT_FORMAT
        && match (unhex(&checkpoint.public_key), unhex(&checkpoint.signature)) {
            (Some(pk), Some(sig)) => {
                ring::signature::UnparsedPublicKey::new(&ring::signature::ED25519, pk)
                    .verify(&s.signed_bytes(), &sig)
                    .is_ok()
            }
            _ => false,
        };
    let same_database = s.application_id == format!("{:#010x}", super::APPLICATION_ID)
        && (s.first_hash.is_none() || s.first_hash == report.first_hash);
    let recomputed = report
        .pinned
        .as_ref()
        .filter(|(id, _)| *id == s.row_id)
        .map(|(_, h)| h.clone());
    let chain_ok = recomputed.as_deref() == Some(s.chain_hash.as_str());
    let problem = if !signature_ok {
        Some(
            "the checkpoint's signature does not verify (it was altered, or not signed by its key)"
                .to_string(),
        )
    } else if recomputed.is_none() {
        Some(format!(
            "row {} of the checkpoint is no longer in the log (the log ends at row {}): rows were deleted",
            s.row_id, report.last_id
        ))
    } else if !chain_ok && !same_database {
        Some(format!(
            "row 1 differs from the checkpoint's: this is another database, or the whole log was rewritten (the chain at row {} does not match)",
            s.row_id
        ))
    } else if !chain_ok {
        Some(format!(
            "the chain at row {} does not have the checkpoint's hash: rows up to it were rewritten (and rechained) since the checkpoint",
            s.row_id
        ))
    } else {
        None
    };
    CheckpointCheck {
        signature_ok,
        same_database,
        chain_ok,
        problem,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry<'a>(actor: &'a Actor, action: &'a str) -> AuditEntry<'a> {
        AuditEntry {
            actor,
            action,
            target: None,
            outcome: "ok",
            details: serde_json::json!({"n": 1}),
        }
    }

    #[test]
    fn the_encoding_is_unambiguous_and_the_chain_starts_at_genesis() {
        let row = RowContent {
            id: 1,
            t_ms: 5,
            actor: "ab",
            role: None,
            action: "c",
            target: Some(""),
            outcome: "ok",
            details: "{}",
        };
        // Moving a byte from one field to the next, or NULL against empty, changes the leaf.
        let moved = RowContent {
            actor: "a",
            action: "bc",
            ..row
        };
        let null_target = RowContent {
            target: None,
            ..row
        };
        assert_ne!(leaf_hash(&row), leaf_hash(&moved));
        assert_ne!(leaf_hash(&row), leaf_hash(&null_target));
        // Leaf and node hashes are domain-separated: a leaf is never a node of the same bytes.
        let leaf = leaf_hash(&row);
        assert_ne!(chain_hash(&genesis_hash(), &leaf), leaf);
        assert_eq!(
            hex(&genesis_hash()),
            hex(&Sha256::digest(b"tubedock audit log genesis v1"))
        );
    }

    // Rows from several connections (other processes, as the CLI is) at once still form one
    // chain: the write lock is taken before the last hash is read.
    #[test]
    fn concurrent_writers_never_fork_the_chain() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.db");
        let store = super::super::Store::open(&path).unwrap();
        let threads: Vec<_> = (0..4)
            .map(|k| {
                let path = path.clone();
                std::thread::spawn(move || {
                    let c = Connection::open(&path).unwrap();
                    c.busy_timeout(std::time::Duration::from_secs(30)).unwrap();
                    let actor = Actor {
                        name: format!("writer-{k}"),
                        role: None,
                    };
                    for _ in 0..50 {
                        record(&c, &entry(&actor, "test.write")).unwrap();
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        let report = store.with_conn(|c| verify_chain(c, None)).unwrap();
        assert!(report.is_intact(), "{:?}", report.problems);
        assert_eq!(report.rows, 200);
        assert_eq!(report.intact_through, 200);
    }

    #[test]
    fn a_savepoint_inside_a_callers_transaction_rolls_back_with_it() {
        let dir = tempfile::tempdir().unwrap();
        let store = super::super::Store::open(&dir.path().join("t.db")).unwrap();
        store
            .with_conn(|c| {
                record(c, &entry(&Actor::system(), "one"))?;
                let tx = c.unchecked_transaction()?;
                record(&tx, &entry(&Actor::system(), "two"))?;
                drop(tx); // rolled back
                record(c, &entry(&Actor::system(), "three"))?;
                let report = verify_chain(c, Some(2))?;
                assert!(report.is_intact(), "{:?}", report.problems);
                assert_eq!(report.rows, 2);
                assert_eq!(report.pinned.as_ref().map(|p| p.0), Some(2));
                assert_eq!(report.pinned.map(|p| p.1), report.last_hash);
                Ok(())
            })
            .unwrap();
    }

    // Migration 0003 on a database made before it: the rows are chained, the tokens that
    // existed keep working (a `token.create` row now names each), and nothing else changes.
    #[test]
    fn migration_3_chains_old_rows_and_vouches_for_old_tokens() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.db");
        {
            let c = Connection::open(&path).unwrap();
            c.execute_batch(include_str!("../../migrations/0001_initial.sql"))
                .unwrap();
            c.execute_batch(include_str!("../../migrations/0002_recordings.sql"))
                .unwrap();
            c.execute_batch(&format!(
                "PRAGMA user_version = 2; PRAGMA application_id = {};
                 INSERT INTO audit_log (t_ms, actor, action, outcome, details) VALUES
                   (1, 'system', 'server.start', 'ok', '{{}}'),
                   (2, 'cli', 'token.create', 'ok', '{{\"role\":\"admin\"}}');
                 INSERT INTO api_tokens (name, role, token_hash, created_ms) VALUES
                   ('old-admin', 'admin', 'abc123', 2);",
                super::super::APPLICATION_ID
            ))
            .unwrap();
        }
        let store = super::super::Store::open(&path).unwrap();
        store
            .with_conn(|c| {
                let report = verify_chain(c, None)?;
                assert!(report.is_intact(), "{:?}", report.problems);
                assert_eq!(report.rows, 3, "two old rows and one vouching row");
                assert!(vouched_token_hashes(c)?.contains("abc123"));
                assert!(token_is_vouched(c, "abc123")?);
                assert!(!token_is_vouched(c, "def456")?);
                let old: String =
                    c.query_row("SELECT details FROM audit_log WHERE id = 2", [], |r| {
                        r.get(0)
                    })?;
                assert_eq!(old, "{\"role\":\"admin\"}", "old rows are not rewritten");
                Ok(())
            })
            .unwrap();
    }

    /// How long the start-up walk takes: `cargo test --lib store::audit::tests::chain_walk_time
    /// -- --ignored --nocapture` (prints the figure; not a timed assertion).
    #[test]
    #[ignore]
    fn chain_walk_time() {
        let dir = tempfile::tempdir().unwrap();
        let store = super::super::Store::open(&dir.path().join("t.db")).unwrap();
        let n = 100_000;
        store
            .with_conn(|c| {
                let actor = Actor {
                    name: "operator-1".into(),
                    role: Some("operator".into()),
                };
                let t = std::time::Instant::now();
                c.execute_batch("BEGIN")?;
                for i in 0..n {
                    record(
                        c,
                        &AuditEntry {
                            actor: &actor,
                            action: "job.submit",
                            target: Some(&format!("job/{i}")),
                            outcome: "ok",
                            details: serde_json::json!({"kind": "move", "params": {"joints_deg": [1, 2, 3, 4, 5, 6]}}),
                        },
                    )?;
                }
                c.execute_batch("COMMIT")?;
                let wrote = t.elapsed();
                let t = std::time::Instant::now();
                let report = verify_chain(c, None)?;
                let walked = t.elapsed();
                assert!(report.is_intact());
                let t = std::time::Instant::now();
                let vouched = vouched_token_hashes(c)?;
                println!(
                    "{n} rows: appended in {:.0} ms ({:.1} us/row, one transaction), verified in {:.0} ms, vouched tokens in {:.0} ms ({})",
                    wrote.as_secs_f64() * 1e3,
                    wrote.as_secs_f64() * 1e6 / n as f64,
                    walked.as_secs_f64() * 1e3,
                    t.elapsed().as_secs_f64() * 1e3,
                    vouched.len()
                );
                Ok(())
            })
            .unwrap();
    }
}
