//! The control lease over HTTP: `GET /lease` (who holds it), `POST /lease` (take or renew it;
//! `{"take_over": true}` takes it from another operator, audited), `DELETE /lease` (give it
//! back). The lease itself (its rules, state, policy and watcher) is
//! [`crate::docking::lease`]; this module translates calls and refusals, and publishes
//! nothing.
//!
//! A REST-only holder keeps the lease by calling `POST /lease` more often than the timeout; a
//! holder with a WebSocket stream open (`api::stream`, which pings its client and closes one
//! that stops answering) is connected for as long as the stream lives.

use std::time::Instant;

use axum::Json;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::{Caller, refuse};
use super::openapi::ErrorBody;
use super::{ApiError, AppState};
pub use crate::docking::lease::moves_arm;
use crate::docking::lease::{Holder, LeaseState, ReleaseRefusal};
use crate::store::tokens::Role;

/// `GET /lease`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LeaseView {
    /// Whether an operator holds the lease.
    pub held: bool,
    pub holder: Option<LeaseHolder>,
    /// How long the lease outlives its holder's connection, seconds.
    pub timeout_s: f64,
}

/// The holder of the lease.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LeaseHolder {
    /// The holder's token name.
    pub name: String,
    /// `operator` or `admin`.
    pub role: String,
    /// When it took the lease, ms since the epoch.
    pub since_ms: i64,
    /// Whether the holder has a stream open.
    pub connected: bool,
    /// Seconds before the lease expires; `null` while the holder is connected.
    pub expires_in_s: Option<f64>,
    /// Jobs queued or running under the lease.
    pub jobs: Vec<i64>,
}

/// `POST /lease`'s optional body.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    /// Take the lease from another operator (audited). Default false.
    #[serde(default)]
    pub take_over: bool,
}

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(show, take, release))
}

fn held_message(h: &Holder) -> String {
    format!(
        "the control lease is held by {} ({}); motion commands from anyone else are refused \
         (an operator can take it over with POST /api/v1/lease {{\"take_over\": true}})",
        h.name,
        h.role.as_str()
    )
}

/// The 409 for a lease someone else holds.
pub fn held_error(h: &Holder) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "lease_held", held_message(h))
}

/// The lease as `GET /lease` shows it.
pub fn view(s: &LeaseState, now: Instant) -> LeaseView {
    LeaseView {
        held: s.holder().is_some(),
        holder: s.holder().map(|h| LeaseHolder {
            name: h.name.clone(),
            role: h.role.as_str().to_string(),
            since_ms: h.since_ms,
            connected: s.is_connected(&h.name),
            expires_in_s: s.expires_in(now).map(|d| d.as_secs_f64()),
            jobs: h.jobs.iter().copied().collect(),
        }),
        timeout_s: s.timeout().as_secs_f64(),
    }
}

/// Lets `caller` command motion now ([`crate::docking::lease::LeaseControl::claim_for_motion`]);
/// refuses 409 (audited as `action`) when someone else holds the lease. Call with the gate held.
pub async fn claim_for_motion(
    state: &AppState,
    caller: &Caller,
    action: &str,
) -> Result<(), ApiError> {
    match state
        .lease
        .claim_for_motion(&caller.actor(), caller.role, action)
        .await
    {
        Ok(()) => Ok(()),
        Err(h) => Err(refuse(state, caller.actor(), action, held_error(&h)).await),
    }
}

/// Refuses (409, audited) when someone other than `caller` holds the lease.
pub async fn check_not_held_by_other(
    state: &AppState,
    caller: &Caller,
    action: &str,
) -> Result<(), ApiError> {
    match state.lease.held_by_other(&caller.name) {
        Some(h) => Err(refuse(state, caller.actor(), action, held_error(&h)).await),
        None => Ok(()),
    }
}

/// Who holds the control lease, whether it is connected, and when it would expire.
#[utoipa::path(
    get,
    path = "/lease",
    operation_id = "show_lease",
    tag = "lease",
    responses(
        (status = 200, description = "The lease", body = LeaseView),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn show(_caller: Caller, State(state): State<AppState>) -> Json<LeaseView> {
    state.lease.expire_now().await;
    Json(view(&state.lease.lock(), Instant::now()))
}

/// Reads an optional JSON body: empty means the defaults.
pub fn optional_json<T: serde::de::DeserializeOwned + Default>(
    headers: &HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<T, ApiError> {
    let bytes = body.map_err(|r| ApiError::new(r.status(), "invalid_body", r.body_text()))?;
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    let is_json = headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| {
            let m = m.trim().to_ascii_lowercase();
            m == "application/json" || (m.starts_with("application/") && m.ends_with("+json"))
        });
    if !is_json {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "a body must be JSON: send `Content-Type: application/json`",
        ));
    }
    // `null` is the defaults too (the document allows it).
    serde_json::from_slice::<Option<T>>(&bytes)
        .map(Option::unwrap_or_default)
        .map_err(|e| {
            use serde_json::error::Category;
            match e.classify() {
                Category::Data => ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "invalid_field",
                    format!("body: {e}"),
                ),
                _ => ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "malformed_json",
                    format!("body is not valid JSON: {e}"),
                ),
            }
        })
}

/// Takes the control lease, or renews it (a REST-only holder renews it more often than the
/// timeout). With `{"take_over": true}`, takes it from another operator: the jobs queued under
/// the old lease are cancelled and the one running is stopped (audited `lease.take_over`).
#[utoipa::path(
    post,
    path = "/lease",
    operation_id = "take_lease",
    tag = "lease",
    request_body(content = Option<LeaseRequest>, description = "Optional; empty means `{\"take_over\": false}`"),
    responses(
        (status = 200, description = "The caller holds the lease", body = LeaseView),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
        (status = 409, description = "Someone else holds it (send take_over)", body = ErrorBody),
        (status = 413, description = "Body over 1 MiB", body = ErrorBody),
        (status = 415, description = "A body that is not JSON", body = ErrorBody),
        (status = 422, description = "An unknown field or a wrong type, named", body = ErrorBody),
    )
)]
async fn take(
    caller: Caller,
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Json<LeaseView>, ApiError> {
    caller
        .require(
            &state,
            Role::Operator,
            "lease.acquire",
            "hold the control lease",
        )
        .await?;
    let req: LeaseRequest = optional_json(&headers, body)?;
    if let Err(h) = state
        .lease
        .take(&caller.actor(), caller.role, req.take_over)
        .await
    {
        return Err(refuse(&state, caller.actor(), "lease.acquire", held_error(&h)).await);
    }
    Ok(Json(view(&state.lease.lock(), Instant::now())))
}

/// `DELETE /lease`'s answer.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Released {
    /// Whether the caller held the lease (false: nobody did).
    pub released: bool,
}

/// Gives the control lease back; refused while jobs are queued or running under it.
#[utoipa::path(
    delete,
    path = "/lease",
    operation_id = "release_lease",
    tag = "lease",
    responses(
        (status = 200, description = "Released (or nobody held it)", body = Released),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
        (status = 409, description = "Someone else holds it, or its jobs are unfinished", body = ErrorBody),
    )
)]
async fn release(
    caller: Caller,
    State(state): State<AppState>,
) -> Result<Json<Released>, ApiError> {
    caller
        .require(
            &state,
            Role::Operator,
            "lease.release",
            "release the control lease",
        )
        .await?;
    let refusal = match state.lease.release(&caller.actor()).await {
        Ok(released) => return Ok(Json(Released { released })),
        Err(ReleaseRefusal::HeldBy(h)) => held_error(&h),
        Err(ReleaseRefusal::Busy(unfinished)) => ApiError::new(
            StatusCode::CONFLICT,
            "lease_busy",
            format!(
                "jobs {unfinished:?} are queued or running under your lease: cancel them or let them \
                 finish before releasing it"
            ),
        ),
        Err(ReleaseRefusal::Store(e)) => return Err(e.into()),
    };
    Err(refuse(&state, caller.actor(), "lease.release", refusal).await)
}
