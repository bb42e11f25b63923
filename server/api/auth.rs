//! Authentication: `Authorization: Bearer <token>` on every API route except health; the
//! WebSocket stream takes the same token as its first message. Tokens are looked up in the
//! server's in-memory view ([`super::tokens`]), never in the database on the request path.
//! Refusals (401, 403, 429) are audited with who tried what, bounded per source
//! (`store::audit_queue`); calls are rate limited per source without a valid token and per
//! token ([`super::limits`]), the e-stop excepted.

use axum::extract::{FromRef, FromRequestParts};
use axum::http::StatusCode;
use axum::http::request::Parts;

use super::{ApiError, AppState};
use crate::store::audit::{Actor, AuditEntry};
use crate::store::tokens::Role;

/// The authenticated caller of a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub name: String,
    pub role: Role,
}

impl Caller {
    pub fn actor(&self) -> Actor {
        Actor {
            name: self.name.clone(),
            role: Some(self.role.as_str().to_string()),
        }
    }

    /// Refuses (403, audited as `action`) unless the caller's role is at least `needed`;
    /// `what` says in words what was refused.
    pub async fn require(
        &self,
        state: &AppState,
        needed: Role,
        action: &str,
        what: &str,
    ) -> Result<(), ApiError> {
        if self.role >= needed {
            return Ok(());
        }
        let message = format!(
            "{} (role {}) may not {what}: it needs role {} or above",
            self.name,
            self.role.as_str(),
            needed.as_str()
        );
        Err(refuse(
            state,
            self.actor(),
            action,
            ApiError::new(StatusCode::FORBIDDEN, "forbidden", message),
        )
        .await)
    }
}

/// How long a refusal's answer waits for its audit row (when the database is healthy), so the
/// row is there when the caller reads the log; a failing database is never waited for.
const REFUSAL_AUDIT_WAIT: std::time::Duration = std::time::Duration::from_millis(250);
/// How long an accepted change's answer waits for its audit row.
const AUDIT_WAIT: std::time::Duration = std::time::Duration::from_secs(1);

/// Audits a refused call (`outcome` = status and code, the message in the details, truncated)
/// and returns its error, for `return Err(refuse(..).await)`.
pub async fn refuse(state: &AppState, actor: Actor, action: &str, error: ApiError) -> ApiError {
    let outcome = format!("{} {}", error.status.as_u16(), error.code);
    let source = format!("token:{}", actor.name);
    state
        .audit
        .refused(&source, actor, action, &outcome, Some(&error.message))
        .written(REFUSAL_AUDIT_WAIT)
        .await;
    error
}

/// Writes a refused call to the audit log, bounded per source (see `store::audit_queue`).
pub async fn audit_refusal(
    state: &AppState,
    source: &str,
    actor: Actor,
    action: &str,
    outcome: &str,
) {
    state
        .audit
        .refused(source, actor, action, outcome, None)
        .written(REFUSAL_AUDIT_WAIT)
        .await;
}

/// Queues one audit entry and waits (at most a second) for it to be written, so that the
/// answer normally follows its audit row; the entry is written later if the database is
/// busy, never lost. Stop paths use [`audit_later`] instead.
pub(super) async fn record_audit(
    state: &AppState,
    actor: Actor,
    action: &str,
    target: Option<String>,
    outcome: &str,
    details: serde_json::Value,
    what: &'static str,
) {
    let ticket = state.audit.push(&AuditEntry {
        actor: &actor,
        action,
        target: target.as_deref(),
        outcome,
        details,
    });
    if !ticket.written(AUDIT_WAIT).await {
        tracing::warn!(
            "{what} is audited in memory; its row is written when the database takes it"
        );
    }
}

/// Audits an accepted call of `caller` on `target` ([`record_audit`]: written before the
/// answer when the database takes it, kept in memory and written later when not).
pub(super) async fn audit_ok(
    state: &AppState,
    caller: &Caller,
    action: &str,
    target: String,
    details: serde_json::Value,
) {
    record_audit(
        state,
        caller.actor(),
        action,
        Some(target),
        "ok",
        details,
        "an accepted call",
    )
    .await;
}

/// Queues an audit entry without waiting: for stop paths, which act first and audit after.
pub fn audit_later(
    state: &AppState,
    actor: &Actor,
    action: &str,
    target: Option<&str>,
    details: serde_json::Value,
) {
    let _ = state.audit.push(&AuditEntry {
        actor,
        action,
        target,
        outcome: "ok",
        details,
    });
}

/// Looks a token up in the server's in-memory view; `None` when it is unknown or revoked.
pub async fn verify_token(state: &AppState, token: &str) -> Option<Caller> {
    state.tokens.authenticate(token).await
}

/// The caller's address as a rate-limit and audit key (`unknown` without one).
pub fn source_of(parts: &Parts) -> String {
    parts
        .extensions
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map(|c| c.0.ip().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn too_many(wait: std::time::Duration, who: &str) -> ApiError {
    let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "rate_limited",
        format!("{who} made too many requests; retry after {secs} s"),
    )
    .with_retry_after(secs)
}

impl<S> FromRequestParts<S> for Caller
where
    AppState: FromRef<S>,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        let state = AppState::from_ref(state);
        // Inside the nested `/api/v1` router the URI has lost its prefix; the original has it.
        let path = parts
            .extensions
            .get::<axum::extract::OriginalUri>()
            .map(|u| u.0.path().to_string())
            .unwrap_or_else(|| parts.uri.path().to_string());
        let action = format!("{} {path}", parts.method);
        // The e-stop is never rate limited.
        let is_estop = path == "/api/v1/estop" && parts.method == axum::http::Method::POST;
        let source = source_of(parts);
        let anonymous = || Actor {
            name: "anonymous".into(),
            role: None,
        };
        let header = parts
            .headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let token = header
            .and_then(|h| h.strip_prefix("Bearer "))
            .map(str::trim);
        let caller = match token {
            Some(t) => verify_token(&state, t).await,
            None => None,
        };
        let Some(caller) = caller else {
            if let Err(wait) = state.limits.anonymous.check(&source) {
                let e = too_many(wait, &format!("{source} (without a valid token)"));
                audit_refusal(&state, &source, anonymous(), &action, "429 rate_limited").await;
                return Err(e);
            }
            let (outcome, e) = if token.is_none() {
                (
                    "401 no token",
                    ApiError::new(
                        StatusCode::UNAUTHORIZED,
                        "unauthorized",
                        "this route needs a token: send `Authorization: Bearer <token>` (create one with `tubedock token create`)",
                    ),
                )
            } else {
                (
                    "401 unknown or revoked token",
                    ApiError::new(
                        StatusCode::UNAUTHORIZED,
                        "unauthorized",
                        "the token is unknown or revoked",
                    ),
                )
            };
            audit_refusal(&state, &source, anonymous(), &action, outcome).await;
            return Err(e);
        };
        if !is_estop && let Err(wait) = state.limits.per_token.check(&caller.name) {
            let e = too_many(wait, &format!("token {}", caller.name));
            audit_refusal(
                &state,
                &format!("token:{}", caller.name),
                caller.actor(),
                &action,
                "429 rate_limited",
            )
            .await;
            return Err(e);
        }
        Ok(caller)
    }
}
