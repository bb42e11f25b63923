//! Authentication: `Authorization: Bearer <token>` on every API route except health; the
//! WebSocket stream takes the same token as its first message. Refusals (401, 403) are
//! audited with who tried what.

use axum::extract::{FromRef, FromRequestParts};
use axum::http::StatusCode;
use axum::http::request::Parts;

use super::{ApiError, AppState};
use crate::store::audit::{self, Actor, AuditEntry};
use crate::store::tokens::{self, Role};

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

/// Audits a refused call (`outcome` = status and code, the message in the details) and
/// returns its error, for `return Err(refuse(..).await)`.
pub async fn refuse(state: &AppState, actor: Actor, action: &str, error: ApiError) -> ApiError {
    let outcome = format!("{} {}", error.status.as_u16(), error.code);
    audit_refusal_with(
        state,
        actor,
        action,
        &outcome,
        serde_json::json!({"message": error.message}),
    )
    .await;
    error
}

/// Writes a refused call to the audit log (its own failure is logged, not returned).
pub async fn audit_refusal(state: &AppState, actor: Actor, action: &str, outcome: &str) {
    audit_refusal_with(state, actor, action, outcome, serde_json::json!({})).await;
}

async fn audit_refusal_with(
    state: &AppState,
    actor: Actor,
    action: &str,
    outcome: &str,
    details: serde_json::Value,
) {
    record_audit(
        state,
        actor,
        action,
        None,
        outcome,
        details,
        "a refused call",
    )
    .await;
}

/// Writes one audit entry; a failure to write it is logged (naming `what` was audited), not
/// returned: the call it audits has already been answered or refused.
pub(super) async fn record_audit(
    state: &AppState,
    actor: Actor,
    action: &str,
    target: Option<String>,
    outcome: &str,
    details: serde_json::Value,
    what: &'static str,
) {
    let action = action.to_string();
    let outcome = outcome.to_string();
    let result = state
        .store
        .call(move |c| {
            audit::record(
                c,
                &AuditEntry {
                    actor: &actor,
                    action: &action,
                    target: target.as_deref(),
                    outcome: &outcome,
                    details,
                },
            )
        })
        .await;
    if let Err(e) = result {
        tracing::error!(error = %e, "could not audit {what}");
    }
}

/// Looks a token up; `None` when it is unknown or revoked.
pub async fn verify_token(state: &AppState, token: String) -> Result<Option<Caller>, ApiError> {
    let found = state.store.call(move |c| tokens::verify(c, &token)).await?;
    Ok(found.map(|(name, role)| Caller { name, role }))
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
        let header = parts
            .headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let Some(token) = header
            .and_then(|h| h.strip_prefix("Bearer "))
            .map(str::trim)
        else {
            audit_refusal(
                &state,
                Actor {
                    name: "anonymous".into(),
                    role: None,
                },
                &action,
                "401 no token",
            )
            .await;
            return Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this route needs a token: send `Authorization: Bearer <token>` (create one with `tubedock token create`)",
            ));
        };
        match verify_token(&state, token.to_string()).await? {
            Some(caller) => Ok(caller),
            None => {
                audit_refusal(
                    &state,
                    Actor {
                        name: "anonymous".into(),
                        role: None,
                    },
                    &action,
                    "401 unknown or revoked token",
                )
                .await;
                Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "unauthorized",
                    "the token is unknown or revoked",
                ))
            }
        }
    }
}
