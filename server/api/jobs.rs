//! Jobs and e-stop over REST: `POST /jobs` (202 with the job; an `Idempotency-Key` header
//! returns the first job on a retry), `GET /jobs` (filters, newest first, cursor pagination),
//! `GET /jobs/{id}` (with its events), `POST /jobs/{id}/cancel`, `POST /jobs/{id}/accept`, and
//! `GET`/`POST`/`DELETE /estop` (state, latch and reset).
//!
//! Who may do what: schedulers submit and cancel; a scheduler's job waits in
//! `waiting_for_operator` until an operator holding the control lease accepts it (unless
//! `scheduler_needs_acceptance` is off: then it is queued at once, but only while an operator
//! holds the lease). An operator's motion job needs the lease ([`super::lease`]): it takes a
//! free lease, and is refused 409 when someone else holds it. E-stop is every operator's.
//! Every change and every refusal is audited.

use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};

use super::auth::{Caller, refuse};
use super::lease;
use super::{ApiError, ApiJson, AppState};
use crate::store::audit::{self, AuditEntry};
use crate::store::jobs::{self, JobQuery};
use crate::store::tokens::Role;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs", post(submit).get(list))
        .route("/jobs/{id}", get(show))
        .route("/jobs/{id}/cancel", post(cancel))
        .route("/jobs/{id}/accept", post(accept))
        .route("/estop", get(estop_state).post(estop).delete(reset_estop))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Submit {
    kind: String,
    #[serde(default)]
    params: Option<Value>,
}

pub(crate) async fn audit_ok(
    state: &AppState,
    caller: &Caller,
    action: &str,
    target: String,
    details: Value,
) -> Result<(), ApiError> {
    let actor = caller.actor();
    let action = action.to_string();
    state
        .store
        .call(move |c| {
            audit::record(
                c,
                &AuditEntry {
                    actor: &actor,
                    action: &action,
                    target: Some(&target),
                    outcome: "ok",
                    details,
                },
            )
        })
        .await?;
    Ok(())
}

/// Publishes a job's change on the hub as the runner does (`job_event`).
pub fn publish_job_event(state: &AppState, job: &jobs::JobRow, phase: &str, message: Option<&str>) {
    state.runtime.hub.publish(json!({"type": "job_event", "job_id": job.id, "kind": job.kind,
        "state": job.state, "phase": phase, "message": message.unwrap_or(""), "data": {},
        "progress": if job.state == "queued" || job.state == "waiting_for_operator" { 0.0 } else { 1.0 }}));
}

fn job_json(job: &jobs::JobRow) -> Result<Json<Value>, ApiError> {
    Ok(Json(serde_json::to_value(job).map_err(ApiError::internal)?))
}

async fn submit(
    caller: Caller,
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Result<ApiJson<Submit>, ApiError>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    caller
        .require(&state, Role::Scheduler, "job.submit", "submit jobs")
        .await?;
    let ApiJson(req) = body?;
    let params = req.params.unwrap_or_else(|| json!({}));
    if let Err(message) = crate::docking::jobs::validate(&state.runtime, &req.kind, &params) {
        return Err(refuse(
            &state,
            caller.actor(),
            "job.submit",
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message),
        )
        .await);
    }
    let key = match headers.get("idempotency-key") {
        Some(v) => Some(
            v.to_str()
                .ok()
                .filter(|k| !k.is_empty() && k.len() <= 200)
                .ok_or_else(|| {
                    ApiError::bad_request(
                        "Idempotency-Key must be 1 to 200 visible ASCII characters",
                    )
                })?
                .to_string(),
        ),
        None => None,
    };
    // A retry returns the first job, whatever the lease says now.
    if let Some(k) = key.clone()
        && let Some(first) = state.store.call(move |c| jobs::find_by_key(c, &k)).await?
    {
        return Ok((StatusCode::ACCEPTED, job_json(&first)?));
    }
    let gate = state.lease.gate().await;
    let first_state = if caller.role == Role::Scheduler {
        if state.scheduler_needs_acceptance {
            "waiting_for_operator"
        } else {
            // Without acceptance a scheduler's job still runs only under an operator's lease.
            lease::expire_due(&state).await;
            if state.lease.lock().holder().is_none() {
                return Err(refuse(
                    &state,
                    caller.actor(),
                    "job.submit",
                    ApiError::new(
                        StatusCode::CONFLICT,
                        "no_lease",
                        "no operator holds the control lease, so nobody would supervise this job; \
                         submit it when an operator holds the lease",
                    ),
                )
                .await);
            }
            "queued"
        }
    } else {
        if lease::moves_arm(&req.kind) {
            lease::claim_for_motion(&state, &caller, "job.submit").await?;
        }
        "queued"
    };
    let (kind, who) = (req.kind.clone(), caller.name.clone());
    let p = params.clone();
    let (job, created) = state
        .store
        .call(move |c| {
            jobs::insert_in_state(
                c,
                &jobs::NewJob {
                    kind: &kind,
                    params: &p,
                    submitted_by: &who,
                    idempotency_key: key.as_deref(),
                    scenario_seed: None,
                    state: first_state,
                },
            )
        })
        .await?;
    if created {
        audit_ok(
            &state,
            &caller,
            "job.submit",
            format!("job/{}", job.id),
            json!({"kind": job.kind, "params": params, "state": job.state}),
        )
        .await?;
        if job.state == "queued" {
            if lease::moves_arm(&job.kind) {
                state.lease.lock().add_job(job.id);
            }
            state.runtime.enqueue(job.id);
        } else {
            let message = "waiting for an operator holding the control lease to accept it";
            let id = job.id;
            state
                .store
                .call(move |c| jobs::add_event(c, id, "submitted", message, &json!({})))
                .await?;
            publish_job_event(&state, &job, "submitted", Some(message));
        }
    }
    drop(gate);
    Ok((StatusCode::ACCEPTED, job_json(&job)?))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    state: Option<String>,
    kind: Option<String>,
    /// Only jobs created at or after this time, ms since the epoch.
    since_ms: Option<i64>,
    until_ms: Option<i64>,
    /// Cursor from a previous page's `next_cursor`.
    cursor: Option<i64>,
    limit: Option<usize>,
}

const STATES: &[&str] = &[
    "queued",
    "running",
    "waiting_for_operator",
    "succeeded",
    "failed",
    "cancelled",
    "interrupted",
];

async fn list(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Value>, ApiError> {
    let Query(q) = q?;
    if let Some(s) = &q.state
        && !STATES.contains(&s.as_str())
    {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!("state: unknown state {s:?} (known: {})", STATES.join(", ")),
        ));
    }
    let limit = q.limit.unwrap_or(50);
    if !(1..=500).contains(&limit) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!("limit: must be 1..500 (got {limit})"),
        ));
    }
    let query = JobQuery {
        state: q.state,
        kind: q.kind,
        since_ms: q.since_ms,
        until_ms: q.until_ms,
        before_id: q.cursor,
        limit,
    };
    let rows = state.store.call(move |c| jobs::list(c, &query)).await?;
    let next = (rows.len() == limit)
        .then(|| rows.last().map(|r| r.id))
        .flatten();
    Ok(Json(json!({"jobs": rows, "next_cursor": next})))
}

async fn show(
    _caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    let Path(id) = id?;
    let found = state
        .store
        .call(move |c| Ok(jobs::get(c, id)?.map(|j| (j, jobs::events(c, id)))))
        .await?;
    let Some((job, events)) = found else {
        return Err(ApiError::not_found(format!("no job {id}")));
    };
    let mut v = serde_json::to_value(&job).map_err(ApiError::internal)?;
    v["events"] = serde_json::to_value(events?).map_err(ApiError::internal)?;
    Ok(Json(v))
}

async fn cancel(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    caller
        .require(&state, Role::Scheduler, "job.cancel", "cancel jobs")
        .await?;
    let Path(id) = id?;
    let Some(job) = state.store.call(move |c| jobs::get(c, id)).await? else {
        return Err(ApiError::not_found(format!("no job {id}")));
    };
    let who = caller.name.clone();
    // Not started: cancelled in one statement; running: the runner stops the arm.
    let cancelled = state
        .store
        .call(move |c| {
            jobs::cancel_unstarted(c, id, &format!("cancelled by {who} before it started"))
        })
        .await?;
    if let Some(done) = &cancelled {
        publish_job_event(&state, done, "finished", done.reason.as_deref());
    } else if !state.runtime.cancel(id) {
        let now = state.store.call(move |c| jobs::get(c, id)).await?;
        let now_state = now.map(|j| j.state).unwrap_or(job.state.clone());
        return Err(refuse(
            &state,
            caller.actor(),
            "job.cancel",
            ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                format!("job {id} is already {now_state}"),
            ),
        )
        .await);
    }
    audit_ok(
        &state,
        &caller,
        "job.cancel",
        format!("job/{id}"),
        json!({"was": job.state}),
    )
    .await?;
    Ok(Json(
        json!({"id": id, "cancel": if cancelled.is_some() { "done" } else { "requested" }}),
    ))
}

async fn accept(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    caller
        .require(
            &state,
            Role::Operator,
            "job.accept",
            "accept a scheduler's job",
        )
        .await?;
    let Path(id) = id?;
    let _gate = state.lease.gate().await;
    let Some(job) = state.store.call(move |c| jobs::get(c, id)).await? else {
        return Err(ApiError::not_found(format!("no job {id}")));
    };
    let not_waiting = || {
        ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            format!(
                "job {id} is {}: only a scheduler's job waiting for acceptance can be accepted",
                job.state
            ),
        )
    };
    if job.state != "waiting_for_operator" || job.started.is_some() {
        return Err(refuse(&state, caller.actor(), "job.accept", not_waiting()).await);
    }
    if lease::moves_arm(&job.kind) {
        lease::claim_for_motion(&state, &caller, "job.accept").await?;
    }
    let who = caller.name.clone();
    let Some(accepted) = state.store.call(move |c| jobs::accept(c, id, &who)).await? else {
        return Err(refuse(&state, caller.actor(), "job.accept", not_waiting()).await);
    };
    audit_ok(
        &state,
        &caller,
        "job.accept",
        format!("job/{id}"),
        json!({"kind": accepted.kind, "submitted_by": accepted.submitted_by}),
    )
    .await?;
    if lease::moves_arm(&accepted.kind) {
        state.lease.lock().add_job(id);
    }
    state.runtime.enqueue(id);
    publish_job_event(
        &state,
        &accepted,
        "accepted",
        Some(&format!("accepted by {}", caller.name)),
    );
    job_json(&accepted)
}

async fn estop_state(_caller: Caller, State(state): State<AppState>) -> Json<Value> {
    let by = state.runtime.estopped_by();
    Json(json!({"latched": by.is_some(), "by": by}))
}

async fn estop(caller: Caller, State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    caller
        .require(&state, Role::Operator, "estop", "press e-stop")
        .await?;
    let job = state.runtime.current_job();
    state.runtime.estop(&caller.name);
    audit_ok(
        &state,
        &caller,
        "estop",
        "arm".into(),
        json!({"running_job": job}),
    )
    .await?;
    Ok(Json(
        json!({"estop": "latched", "by": caller.name, "running_job": job}),
    ))
}

async fn reset_estop(
    caller: Caller,
    State(state): State<AppState>,
) -> Result<Json<Value>, ApiError> {
    caller
        .require(&state, Role::Operator, "estop.reset", "reset the e-stop")
        .await?;
    // Resetting re-enables motion: not while someone else holds the lease.
    {
        let _gate = state.lease.gate().await;
        lease::expire_due(&state).await;
    }
    lease::check_not_held_by_other(&state, &caller, "estop.reset").await?;
    let was = state.runtime.reset_estop(&caller.name);
    audit_ok(
        &state,
        &caller,
        "estop.reset",
        "arm".into(),
        json!({"was_latched": was}),
    )
    .await?;
    Ok(Json(json!({"estop": "clear", "was_latched": was})))
}
