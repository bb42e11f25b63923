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

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::{Caller, audit_ok, refuse};
use super::lease;
use super::openapi::ErrorBody;
use super::{ApiError, ApiJson, AppState};
use crate::docking::jobs::{CancelRefusal, Cancelled};
use crate::protocol::JobState;
use crate::store::jobs::{self, EventRow, JobQuery, JobRow};
use crate::store::tokens::Role;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(submit, list))
        .routes(routes!(show))
        .routes(routes!(cancel))
        .routes(routes!(accept))
        .routes(routes!(answer))
        .routes(routes!(estop_state, estop, reset_estop))
}

/// A job to run.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Submit {
    /// The job kind (the runner's kinds).
    #[schema(schema_with = kind_schema)]
    pub kind: String,
    /// The kind's parameters; for `move` exactly one of `joints_deg` or `joints_rad` (6 values
    /// inside the joint limits). Omitted or null: the kind's defaults.
    #[serde(default)]
    #[schema(schema_with = crate::protocol::job::params_schema)]
    pub params: Option<Value>,
}

/// `kind`: a string, one of the runner's kinds (read from the runner, so never out of date).
fn kind_schema() -> utoipa::openapi::schema::Object {
    utoipa::openapi::schema::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(crate::docking::jobs::KINDS.iter().copied()))
        .description(Some("The job kind; unknown kinds are refused 422"))
        .build()
}

/// A page of jobs, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<JobRow>,
    /// Pass as `cursor` for the next page; `null` on the last.
    pub next_cursor: Option<i64>,
}

/// A job with every event so far.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobDetail {
    #[serde(flatten)]
    pub job: JobRow,
    /// In order; an event with id 0 happened but is not in the database yet (it refused the
    /// write; it is kept in memory and written when the database takes writes again).
    pub events: Vec<EventRow>,
}

/// What a cancel did.
#[derive(Debug, Serialize, ToSchema)]
pub struct CancelAnswer {
    pub id: i64,
    /// `done` (it had not started: it is cancelled) or `requested` (it runs: the arm stops at
    /// the next control step and the job ends `cancelled`).
    pub cancel: String,
}

/// The e-stop latch.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstopState {
    pub latched: bool,
    /// Who latched it.
    pub by: Option<String>,
}

/// An e-stop pressed.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstopPressed {
    /// `latched`.
    pub estop: String,
    pub by: String,
    /// The job that was running (it fails with the reason).
    pub running_job: Option<i64>,
}

/// An e-stop reset.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstopCleared {
    /// `clear`.
    pub estop: String,
    pub was_latched: bool,
}

/// Submits a job. An operator's motion job takes the control lease when it is free and is
/// refused 409 when someone else holds it; a scheduler's job waits (`waiting_for_operator`)
/// for the lease holder to accept it.
#[utoipa::path(
    post,
    path = "/jobs",
    operation_id = "submit_job",
    tag = "jobs",
    request_body = Submit,
    params(("Idempotency-Key" = Option<String>, Header,
        description = "1 to 200 visible ASCII characters: a retry with the same key (the same caller, kind and params, within the server's idempotency_ttl_s) returns the first job; the same key with another body is refused 422")),
    responses(
        (status = 202, description = "Accepted: the job, queued or waiting for acceptance", body = JobRow),
        (status = 400, description = "Malformed JSON or a bad Idempotency-Key", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the scheduler role", body = ErrorBody),
        (status = 409, description = "The control lease is held by someone else (or, for a scheduler without acceptance, by nobody)", body = ErrorBody),
        (status = 413, description = "Body over 1 MiB", body = ErrorBody),
        (status = 415, description = "Body not JSON", body = ErrorBody),
        (status = 422, description = "Unknown kind, unknown field, wrong type or value out of range, named; or an Idempotency-Key reused with another body", body = ErrorBody),
        (status = 429, description = "Too many requests from this token (Retry-After says when to retry)", body = ErrorBody),
        (status = 503, description = "`degraded`: a motion job while the run cannot be recorded or audited (the reasons named; `refuse_motion_when_degraded`)", body = ErrorBody),
    )
)]
async fn submit(
    caller: Caller,
    State(state): State<AppState>,
    headers: HeaderMap,
    body: Result<ApiJson<Submit>, ApiError>,
) -> Result<(StatusCode, Json<JobRow>), ApiError> {
    caller
        .require(&state, Role::Scheduler, "job.submit", "submit jobs")
        .await?;
    let ApiJson(req) = body?;
    let params = req.params.unwrap_or_else(|| json!({}));
    // An object only: serde would read a struct from an array too, and the stored job's
    // `params` is documented as an object.
    let checked = if params.is_object() {
        crate::docking::jobs::validate(&state.runtime, &req.kind, &params)
            .map(|_| ())
            .map_err(|e| e.to_string())
    } else {
        Err(format!(
            "params: must be an object (got {})",
            crate::store::audit_queue::truncate(&params.to_string(), 200)
        ))
    };
    if let Err(message) = checked {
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
    // Keys are the caller's own (token names cannot hold ':'), and stand for one request.
    let key = key.map(|k| format!("{}:{k}", caller.name));
    let fingerprint = key
        .as_ref()
        .map(|_| crate::store::tokens::hash_token(&format!("{}\n{}", req.kind, params)));
    // A retry returns the first job, whatever the lease says now.
    if let Some(k) = key.clone() {
        let ttl_ms = state.idempotency_ttl_ms;
        let found = state
            .store
            .call(move |c| {
                let found = jobs::find_keyed(c, &k)?;
                match found {
                    Some(f) if crate::store::now_ms() - f.created_ms > ttl_ms => {
                        jobs::expire_key(c, &k)?;
                        Ok(None)
                    }
                    other => Ok(other),
                }
            })
            .await?;
        if let Some(first) = found {
            if first.fingerprint != fingerprint {
                let e = ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "idempotency_key_reused",
                    format!(
                        "this Idempotency-Key was used for another request (job {}); a retry must repeat the same kind and params, a new request needs a new key",
                        first.job.id
                    ),
                );
                return Err(refuse(&state, caller.actor(), "job.submit", e).await);
            }
            return Ok((StatusCode::ACCEPTED, Json(first.job)));
        }
    }
    // While the run cannot be recorded or audited, no new motion (configurable).
    if lease::moves_arm(&req.kind)
        && let Some(why) = state.runtime.health.motion_refusal()
    {
        return Err(refuse(
            &state,
            caller.actor(),
            "job.submit",
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "degraded", why),
        )
        .await);
    }
    let gate = state.lease.gate().await;
    let first_state = if caller.role == Role::Scheduler {
        if state.scheduler_needs_acceptance {
            "waiting_for_operator"
        } else {
            // Without acceptance a scheduler's job still runs only under an operator's lease.
            state.lease.expire_due().await;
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
    // The job, its first event and its audit row in one transaction: one trip to the
    // database, and nothing half-applied.
    let (kind, who) = (req.kind.clone(), caller.name.clone());
    let actor = caller.actor();
    let waiting_message = "waiting for an operator holding the control lease to accept it";
    let (job, created) = state
        .store
        .call(move |c| {
            let tx =
                rusqlite::Transaction::new_unchecked(c, rusqlite::TransactionBehavior::Immediate)?;
            let (job, created) = jobs::insert_in_state(
                &tx,
                &jobs::NewJob {
                    kind: &kind,
                    params: &params,
                    submitted_by: &who,
                    idempotency_key: key.as_deref(),
                    idempotency_fingerprint: fingerprint.as_deref(),
                    scenario_seed: None,
                    state: first_state,
                },
            )?;
            if created {
                crate::store::audit::record(
                    &tx,
                    &crate::store::audit::AuditEntry {
                        actor: &actor,
                        action: "job.submit",
                        target: Some(&format!("job/{}", job.id)),
                        outcome: "ok",
                        details: json!({"kind": job.kind, "params": params, "state": job.state}),
                    },
                )?;
                if job.state != JobState::Queued {
                    jobs::add_event(&tx, job.id, "submitted", waiting_message, &json!({}))?;
                }
            }
            tx.commit().map_err(crate::store::StoreError::from)?;
            Ok((job, created))
        })
        .await?;
    if created {
        if job.state == JobState::Queued {
            state.runtime.queue_job(&job);
        } else {
            state.runtime.job_waiting(&job, waiting_message);
        }
    }
    drop(gate);
    Ok((StatusCode::ACCEPTED, Json(job)))
}

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Only jobs in this state.
    #[param(value_type = Option<JobState>)]
    state: Option<String>,
    /// Only jobs of this kind.
    kind: Option<String>,
    /// Only jobs created at or after this time, ms since the epoch.
    since_ms: Option<i64>,
    /// Only jobs created before this time, ms since the epoch.
    until_ms: Option<i64>,
    /// Cursor from a previous page's `next_cursor`.
    cursor: Option<i64>,
    /// Page size, 1..500 (default 50).
    #[param(minimum = 1, maximum = 500)]
    limit: Option<usize>,
}

/// Lists jobs, newest first, with filters and cursor pagination.
#[utoipa::path(
    get,
    path = "/jobs",
    operation_id = "list_jobs",
    tag = "jobs",
    params(ListQuery),
    responses(
        (status = 200, description = "A page of jobs", body = JobList),
        (status = 400, description = "An unknown or unreadable query parameter", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 422, description = "An unknown state or a limit out of range", body = ErrorBody),
    )
)]
async fn list(
    _caller: Caller,
    State(state): State<AppState>,
    q: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<JobList>, ApiError> {
    let Query(q) = q?;
    if let Some(s) = &q.state
        && s.parse::<JobState>().is_err()
    {
        let known: Vec<&str> = JobState::ALL.iter().map(|s| s.as_str()).collect();
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!("state: unknown state {s:?} (known: {})", known.join(", ")),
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
    let journal = state.runtime.journal.clone();
    let rows = state
        .store
        .read(move |c| {
            let mut rows = jobs::list(c, &query)?;
            // Writes the database refused are kept in memory: show them.
            for row in &mut rows {
                journal.overlay(c, row, None);
            }
            Ok(rows)
        })
        .await?;
    let next = (rows.len() == limit)
        .then(|| rows.last().map(|r| r.id))
        .flatten();
    Ok(Json(JobList {
        jobs: rows,
        next_cursor: next,
    }))
}

/// One job with its reason, model version and every event.
#[utoipa::path(
    get,
    path = "/jobs/{id}",
    operation_id = "show_job",
    tag = "jobs",
    params(("id" = i64, Path, description = "The job's id", example = 1)),
    responses(
        (status = 200, description = "The job", body = JobDetail),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "No such job", body = ErrorBody),
    )
)]
async fn show(
    _caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<JobDetail>, ApiError> {
    let Path(id) = id?;
    let journal = state.runtime.journal.clone();
    let found = state
        .store
        .read(move |c| {
            let Some(mut job) = jobs::get(c, id)? else {
                return Ok(None);
            };
            let mut events = jobs::events(c, id)?;
            // Writes the database refused are kept in memory (events with id 0): show them.
            journal.overlay(c, &mut job, Some(&mut events));
            Ok(Some((job, events)))
        })
        .await?;
    let Some((job, events)) = found else {
        return Err(ApiError::not_found(format!("no job {id}")));
    };
    Ok(Json(JobDetail { job, events }))
}

/// Cancels a job: one not started is cancelled now; a running one stops the arm at the next
/// control step. Any scheduler or operator may cancel, lease or not (stopping is always safe).
#[utoipa::path(
    post,
    path = "/jobs/{id}/cancel",
    operation_id = "cancel_job",
    tag = "jobs",
    params(("id" = i64, Path, description = "The job's id", example = 1)),
    responses(
        (status = 200, description = "Cancelled, or the stop requested", body = CancelAnswer),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the scheduler role", body = ErrorBody),
        (status = 404, description = "No such job", body = ErrorBody),
        (status = 409, description = "The job has ended already", body = ErrorBody),
    )
)]
async fn cancel(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<CancelAnswer>, ApiError> {
    caller
        .require(&state, Role::Scheduler, "job.cancel", "cancel jobs")
        .await?;
    let Path(id) = id?;
    let (was, cancel) = match state
        .runtime
        .cancel_job(&state.store, id, &caller.name)
        .await
    {
        Ok(Cancelled::Done { was }) => (was, "done"),
        Ok(Cancelled::Requested { was }) => (was, "requested"),
        Err(CancelRefusal::NoSuchJob(_)) => {
            return Err(ApiError::not_found(format!("no job {id}")));
        }
        Err(e @ CancelRefusal::Ended { .. }) => {
            let e = ApiError::new(StatusCode::CONFLICT, "conflict", e.to_string());
            return Err(refuse(&state, caller.actor(), "job.cancel", e).await);
        }
        Err(CancelRefusal::Store(e)) => return Err(e.into()),
    };
    audit_ok(
        &state,
        &caller,
        "job.cancel",
        format!("job/{id}"),
        json!({"was": was}),
    )
    .await;
    Ok(Json(CancelAnswer {
        id,
        cancel: cancel.to_string(),
    }))
}

/// Accepts a scheduler's job waiting for an operator: it is queued under the caller's control
/// lease (taken if free; 409 if someone else holds it).
#[utoipa::path(
    post,
    path = "/jobs/{id}/accept",
    operation_id = "accept_job",
    tag = "jobs",
    params(("id" = i64, Path, description = "The job's id", example = 1)),
    responses(
        (status = 200, description = "Accepted: the job, queued", body = JobRow),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
        (status = 404, description = "No such job", body = ErrorBody),
        (status = 409, description = "The job is not waiting for acceptance, or someone else holds the lease", body = ErrorBody),
    )
)]
async fn accept(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<JobRow>, ApiError> {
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
    if job.state != JobState::WaitingForOperator || job.started.is_some() {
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
    .await;
    state.runtime.job_accepted(&accepted, &caller.name);
    Ok(Json(accepted))
}

/// Whether the e-stop is latched, and by whom.
#[utoipa::path(
    get,
    path = "/estop",
    tag = "jobs",
    responses(
        (status = 200, description = "The latch", body = EstopState),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn estop_state(_caller: Caller, State(state): State<AppState>) -> Json<EstopState> {
    let by = state.runtime.estopped_by();
    Json(EstopState {
        latched: by.is_some(),
        by,
    })
}

/// E-stop: the arm stops now, the running job fails with the reason, and motion is refused
/// until an operator resets it. Every operator may press it, lease or not.
#[utoipa::path(
    post,
    path = "/estop",
    tag = "jobs",
    responses(
        (status = 200, description = "Latched", body = EstopPressed),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
    )
)]
async fn estop(
    caller: Caller,
    State(state): State<AppState>,
) -> Result<Json<EstopPressed>, ApiError> {
    caller
        .require(&state, Role::Operator, "estop", "press e-stop")
        .await?;
    // The stop owns nothing it can wait on: the arm stops from memory, the audit row is
    // queued (written when the database takes it, never lost) and not waited for.
    let job = state.runtime.current_job();
    state.runtime.estop(&caller.name);
    super::auth::audit_later(
        &state,
        &caller.actor(),
        "estop",
        Some("arm"),
        json!({"running_job": job}),
    );
    Ok(Json(EstopPressed {
        estop: "latched".into(),
        by: caller.name,
        running_job: job,
    }))
}

/// Resets the e-stop so that motion is accepted again; refused while someone else holds the
/// control lease.
#[utoipa::path(
    delete,
    path = "/estop",
    tag = "jobs",
    responses(
        (status = 200, description = "Clear", body = EstopCleared),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
        (status = 409, description = "Someone else holds the control lease", body = ErrorBody),
    )
)]
async fn reset_estop(
    caller: Caller,
    State(state): State<AppState>,
) -> Result<Json<EstopCleared>, ApiError> {
    caller
        .require(&state, Role::Operator, "estop.reset", "reset the e-stop")
        .await?;
    // Resetting re-enables motion: not while someone else holds the lease.
    state.lease.expire_now().await;
    lease::check_not_held_by_other(&state, &caller, "estop.reset").await?;
    let was = state.runtime.reset_estop(&caller.name);
    audit_ok(
        &state,
        &caller,
        "estop.reset",
        "arm".into(),
        json!({"was_latched": was}),
    )
    .await;
    Ok(Json(EstopCleared {
        estop: "clear".into(),
        was_latched: was,
    }))
}

/// A reply to a job's prompt.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Answer {
    /// `true` accepts the prompt, `false` rejects it.
    pub accept: bool,
}

/// What an answer did.
#[derive(Debug, Serialize, ToSchema)]
pub struct AnswerResult {
    pub id: i64,
    pub accepted: bool,
}

/// Replies to the job's open operator prompt (a running job in `waiting_for_operator`, e.g.
/// the calibrate job's "start?" and "accept the result?").
#[utoipa::path(
    post,
    path = "/jobs/{id}/answer",
    operation_id = "answer_job_prompt",
    tag = "jobs",
    params(("id" = i64, Path, description = "The job's id", example = 1)),
    request_body = Answer,
    responses(
        (status = 200, description = "The answer reached the job", body = AnswerResult),
        (status = 400, description = "The id is not an integer, or the body is not JSON", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the operator role", body = ErrorBody),
        (status = 409, description = "The job has no open prompt, or the caller does not hold the control lease", body = ErrorBody),
        (status = 413, description = "The body is too large", body = ErrorBody),
        (status = 415, description = "The body is not JSON", body = ErrorBody),
        (status = 422, description = "A field of the wrong type, missing or unknown", body = ErrorBody),
    )
)]
async fn answer(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
    body: ApiJson<Answer>,
) -> Result<Json<AnswerResult>, ApiError> {
    let Path(id) = id?;
    let ApiJson(a) = body;
    caller
        .require(
            &state,
            Role::Operator,
            "job.answer",
            "answer a job's prompt",
        )
        .await?;
    // An answer moves the arm (or makes a calibration active): only the lease holder's.
    state.lease.expire_now().await;
    let holder = state.lease.lock().holder().map(|h| h.name.clone());
    if holder.as_deref() != Some(caller.name.as_str()) {
        let message = match holder {
            Some(h) => format!(
                "job {id}'s prompt is answered by the control lease's holder ({h}), not {}",
                caller.name
            ),
            None => format!(
                "job {id}'s prompt is answered by the control lease's holder, and nobody holds it: take the lease first (POST /api/v1/lease)"
            ),
        };
        let e = ApiError::new(StatusCode::CONFLICT, "lease_held", message);
        return Err(refuse(&state, caller.actor(), "job.answer", e).await);
    }
    if !state.runtime.answer_prompt(id, a.accept, &caller.name) {
        let e = ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            format!("job {id} has no open prompt"),
        );
        return Err(refuse(&state, caller.actor(), "job.answer", e).await);
    }
    audit_ok(
        &state,
        &caller,
        "job.answer",
        format!("job/{id}"),
        json!({"accept": a.accept}),
    )
    .await;
    Ok(Json(AnswerResult {
        id,
        accepted: a.accept,
    }))
}
