//! `api_tokens`: bearer tokens, stored only as their SHA-256; the token itself is shown once,
//! when it is created. Roles are ordered: viewer < scheduler < operator < admin.
//!
//! A token exists only with its `token.create` audit row, written in the same transaction
//! and carrying its `token_hash`; [`verify`] accepts a token only when that row is in the
//! audit chain, so a row put straight into `api_tokens` does not work (issue 21, finding 9).

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::audit::{self, Actor, AuditEntry};
use super::{StoreError, iso_sql, now_ms};

/// What a token may do; each role includes the ones below it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Read everything.
    Viewer,
    /// Also submit and cancel jobs.
    Scheduler,
    /// Also command motion, answer prompts, e-stop.
    Operator,
    /// Also tokens and calibrations.
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Scheduler => "scheduler",
            Role::Operator => "operator",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        Some(match s {
            "viewer" => Role::Viewer,
            "scheduler" => Role::Scheduler,
            "operator" => Role::Operator,
            "admin" => Role::Admin,
            _ => return None,
        })
    }
}

/// A token as listed (never the token itself).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TokenRow {
    pub name: String,
    pub role: Role,
    pub created: String,
    pub revoked: Option<String>,
    pub last_used: Option<String>,
}

/// The SHA-256 of a token, hex.
pub fn hash_token(token: &str) -> String {
    let digest = Sha256::digest(token.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// 32 random bytes from the operating system, as a `tdk_`-prefixed hex string.
fn new_token() -> Result<String, StoreError> {
    use std::io::Read;
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| StoreError::Worker(format!("cannot read random bytes for a token: {e}")))?;
    Ok(format!(
        "tdk_{}",
        bytes.iter().map(|b| format!("{b:02x}")).collect::<String>()
    ))
}

/// Why a token could not be created or revoked.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("a token named {0:?} already exists")]
    NameTaken(String),
    #[error(
        "token name must be 1 to 64 characters of letters, digits, '-', '_' or '.' (got {0:?})"
    )]
    BadName(String),
    #[error("no active token named {0:?}")]
    Unknown(String),
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Creates a token, audited as `token.create` by the CLI; returns the token (shown once).
pub fn create(conn: &Connection, name: &str, role: Role) -> Result<String, TokenError> {
    create_by(conn, name, role, &Actor::cli(), serde_json::json!({}))
}

/// Creates a token and its `token.create` audit row (by `actor`, with `details` plus the
/// role and the token's `token_hash`) in one transaction; returns the token (shown once).
pub fn create_by(
    conn: &Connection,
    name: &str,
    role: Role,
    actor: &Actor,
    details: serde_json::Value,
) -> Result<String, TokenError> {
    if !valid_name(name) {
        return Err(TokenError::BadName(name.to_string()));
    }
    let token = new_token()?;
    let token_hash = hash_token(&token);
    let mut details = match details {
        serde_json::Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    details.insert("role".into(), role.as_str().into());
    details.insert("token_hash".into(), token_hash.clone().into());
    let taken = std::cell::Cell::new(false);
    let made = audit::write_transaction(conn, |c| {
        let inserted = c.execute(
            "INSERT INTO api_tokens (name, role, token_hash, created_ms) VALUES (?1, ?2, ?3, ?4)",
            params![name, role.as_str(), token_hash, now_ms()],
        );
        match inserted {
            Ok(_) => {}
            Err(e) if e.sqlite_error_code() == Some(rusqlite::ErrorCode::ConstraintViolation) => {
                taken.set(true);
                return Err(e.into());
            }
            Err(e) => return Err(e.into()),
        }
        audit::record(
            c,
            &AuditEntry {
                actor,
                action: "token.create",
                target: Some(&format!("token/{name}")),
                outcome: "ok",
                details: serde_json::Value::Object(details),
            },
        )
    });
    match made {
        Ok(_) => Ok(token),
        Err(_) if taken.get() => Err(TokenError::NameTaken(name.to_string())),
        Err(e) => Err(TokenError::Store(e)),
    }
}

/// The (name, role) of an active token whose `token.create` row is in the audit chain,
/// recording its use.
pub fn verify(conn: &Connection, token: &str) -> Result<Option<(String, Role)>, StoreError> {
    let token_hash = hash_token(token);
    let row: Option<(String, String)> = conn
        .query_row(
            "SELECT name, role FROM api_tokens WHERE token_hash = ?1 AND revoked_ms IS NULL",
            [&token_hash],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .optional()?;
    if let Some((name, _)) = &row
        && !audit::token_is_vouched(conn, &token_hash)?
    {
        tracing::warn!(
            token = %name,
            "refused a token that has no token.create row in the audit chain (put straight into api_tokens?)"
        );
        return Ok(None);
    }
    match row {
        Some((name, role)) => {
            conn.execute(
                "UPDATE api_tokens SET last_used_ms = ?1 WHERE name = ?2",
                params![now_ms(), name],
            )?;
            Ok(Role::parse(&role).map(|r| (name, r)))
        }
        None => Ok(None),
    }
}

/// An active (not revoked) token as the server's in-memory view holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActiveToken {
    pub name: String,
    pub role: Role,
    /// The SHA-256 of the token, hex (what is stored; never the token).
    pub token_hash: String,
}

/// Every active token that the audit chain vouches for (its `token.create` row carries its
/// hash, intact and linked: see `audit::token_is_vouched`), for the server's in-memory view,
/// and the names of active tokens it does not vouch for (put straight into `api_tokens`?),
/// which are not honoured. A row with an unknown role is left out and logged.
pub fn load_vouched(conn: &Connection) -> Result<(Vec<ActiveToken>, Vec<String>), StoreError> {
    let mut vouched = Vec::new();
    let mut unvouched = Vec::new();
    for t in load_active(conn)? {
        if audit::token_is_vouched(conn, &t.token_hash)? {
            vouched.push(t);
        } else {
            unvouched.push(t.name);
        }
    }
    Ok((vouched, unvouched))
}

/// Every active token, vouched or not (a row with an unknown role is left out and logged: it
/// cannot be honoured).
pub fn load_active(conn: &Connection) -> Result<Vec<ActiveToken>, StoreError> {
    let mut stmt = conn.prepare(
        "SELECT name, role, token_hash FROM api_tokens WHERE revoked_ms IS NULL ORDER BY id",
    )?;
    let rows = stmt.query_map([], |r| {
        Ok((
            r.get::<_, String>(0)?,
            r.get::<_, String>(1)?,
            r.get::<_, String>(2)?,
        ))
    })?;
    let mut out = Vec::new();
    for row in rows {
        let (name, role, token_hash) = row?;
        match Role::parse(&role) {
            Some(role) => out.push(ActiveToken {
                name,
                role,
                token_hash,
            }),
            None => {
                tracing::warn!(token = %name, role = %role, "a token with an unknown role is not honoured")
            }
        }
    }
    Ok(out)
}

/// Writes the last-use times the server collected in memory (`(name, ms)`), in one
/// transaction; a time never moves back.
pub fn record_usage(conn: &Connection, used: &[(String, i64)]) -> Result<(), StoreError> {
    let tx = conn.unchecked_transaction()?;
    {
        let mut stmt = tx.prepare(
            "UPDATE api_tokens SET last_used_ms = max(coalesce(last_used_ms, 0), ?1) WHERE name = ?2",
        )?;
        for (name, ms) in used {
            stmt.execute(params![ms, name])?;
        }
    }
    tx.commit()?;
    Ok(())
}

/// Revokes a token by name.
pub fn revoke(conn: &Connection, name: &str) -> Result<(), TokenError> {
    let n = conn
        .execute(
            "UPDATE api_tokens SET revoked_ms = ?1 WHERE name = ?2 AND revoked_ms IS NULL",
            params![now_ms(), name],
        )
        .map_err(StoreError::from)?;
    if n == 0 {
        return Err(TokenError::Unknown(name.to_string()));
    }
    Ok(())
}

/// How many tokens exist (revoked included).
pub fn count(conn: &Connection) -> Result<i64, StoreError> {
    Ok(conn.query_row("SELECT count(*) FROM api_tokens", [], |r| r.get(0))?)
}

/// Every token, oldest first.
pub fn list(conn: &Connection) -> Result<Vec<TokenRow>, StoreError> {
    let sql = format!(
        "SELECT name, role, {}, CASE WHEN revoked_ms IS NULL THEN NULL ELSE {} END,
                CASE WHEN last_used_ms IS NULL THEN NULL ELSE {} END FROM api_tokens ORDER BY id",
        iso_sql("created_ms"),
        iso_sql("revoked_ms"),
        iso_sql("last_used_ms")
    );
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map([], |r| {
        let role: String = r.get(1)?;
        Ok(TokenRow {
            name: r.get(0)?,
            role: Role::parse(&role).unwrap_or(Role::Viewer),
            created: r.get(2)?,
            revoked: r.get(3)?,
            last_used: r.get(4)?,
        })
    })?;
    Ok(rows.collect::<Result<Vec<_>, _>>()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn create_verify_revoke() {
        let dir = tempfile::tempdir().unwrap();
        let store = super::super::Store::open(&dir.path().join("t.db")).unwrap();
        store
            .with_conn(|c| {
                let t = create(c, "plant-scheduler", Role::Scheduler).unwrap();
                assert!(t.starts_with("tdk_") && t.len() == 68);
                assert_eq!(
                    verify(c, &t)?,
                    Some(("plant-scheduler".into(), Role::Scheduler))
                );
                assert_eq!(verify(c, "tdk_garbage")?, None);
                assert!(matches!(
                    create(c, "plant-scheduler", Role::Admin),
                    Err(TokenError::NameTaken(_))
                ));
                assert!(matches!(
                    create(c, "bad name", Role::Admin),
                    Err(TokenError::BadName(_))
                ));
                // Only the hash is stored.
                let stored: String =
                    c.query_row("SELECT token_hash FROM api_tokens", [], |r| r.get(0))?;
                assert_ne!(stored, t);
                assert_eq!(stored, hash_token(&t));
                revoke(c, "plant-scheduler").unwrap();
                assert_eq!(verify(c, &t)?, None);
                assert!(matches!(
                    revoke(c, "plant-scheduler"),
                    Err(TokenError::Unknown(_))
                ));
                let rows = list(c)?;
                assert_eq!(rows.len(), 1);
                assert!(rows[0].revoked.is_some() && rows[0].last_used.is_some());
                Ok(())
            })
            .unwrap();
    }

    #[test]
    fn roles_are_ordered() {
        assert!(
            Role::Viewer < Role::Scheduler
                && Role::Scheduler < Role::Operator
                && Role::Operator < Role::Admin
        );
        for r in [Role::Viewer, Role::Scheduler, Role::Operator, Role::Admin] {
            assert_eq!(Role::parse(r.as_str()), Some(r));
        }
    }
}
