//! Jobs and e-stop over REST: `POST /jobs` (202 with the queued job; an `Idempotency-Key`
//! header returns the first job on a retry), `GET /jobs` (filters, newest first, cursor
//! pagination), `GET /jobs/{id}` (with its events), `POST /jobs/{id}/cancel`, and
//! `POST`/`DELETE /estop` (latch and reset). Motion needs the operator role; every change and
//! every refusal is audited.

use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{Value, json};

use super::auth::Caller;
use super::{ApiError, ApiJson, AppState};
use crate::store::audit::{self, AuditEntry};
use crate::store::jobs::{self, JobQuery};
use crate::store::tokens::Role;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs", post(submit).get(list))
        .route("/jobs/{id}", get(show))
        .route("/jobs/{id}/cancel", post(cancel))
        .route("/jobs/{id}/answer", post(answer))
        .route("/estop", post(estop).delete(reset_estop))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Submit {
    kind: String,
    #[serde(default)]
    params: Option<Value>,
}

async fn audit_ok(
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

async fn submit(
    caller: Caller,
    State(state): State<AppState>,
    headers: HeaderMap,
    body: ApiJson<Submit>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let ApiJson(req) = body;
    // Every kind known today moves the arm.
    caller
        .require(&state, Role::Operator, "submit a job that moves the arm")
        .await?;
    let params = req.params.unwrap_or_else(|| json!({}));
    if let Err(message) = crate::docking::jobs::validate(&state.runtime, &req.kind, &params) {
        super::auth::audit_refusal(
            &state,
            caller.actor(),
            "job.submit",
            &format!("422 {message}"),
        )
        .await;
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            message,
        ));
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
    let (kind, who) = (req.kind.clone(), caller.name.clone());
    let p = params.clone();
    let (job, created) = state
        .store
        .call(move |c| jobs::insert(c, &kind, &p, &who, key.as_deref(), None))
        .await?;
    if created {
        audit_ok(
            &state,
            &caller,
            "job.submit",
            format!("job/{}", job.id),
            json!({"kind": job.kind, "params": params}),
        )
        .await?;
        state.runtime.enqueue(job.id);
    }
    Ok((
        StatusCode::ACCEPTED,
        Json(serde_json::to_value(&job).map_err(ApiError::internal)?),
    ))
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
    let Path(id) = id?;
    caller
        .require(&state, Role::Scheduler, "cancel a job")
        .await?;
    let Some(job) = state.store.call(move |c| jobs::get(c, id)).await? else {
        return Err(ApiError::not_found(format!("no job {id}")));
    };
    match job.state.as_str() {
        "queued" => {
            let who = caller.name.clone();
            state
                .store
                .call(move |c| {
                    jobs::finish(
                        c,
                        id,
                        "cancelled",
                        Some(&format!("cancelled by {who} before it started")),
                        None,
                    )?;
                    jobs::add_event(c, id, "finished", "cancelled before it started", &json!({}))
                })
                .await?;
        }
        "running" | "waiting_for_operator" => {
            state.runtime.cancel(id);
        }
        other => {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                format!("job {id} is already {other}"),
            ));
        }
    }
    audit_ok(
        &state,
        &caller,
        "job.cancel",
        format!("job/{id}"),
        json!({"was": job.state}),
    )
    .await?;
    Ok(Json(json!({"id": id, "cancel": "requested"})))
}

async fn estop(caller: Caller, State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    caller
        .require(&state, Role::Operator, "press e-stop")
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
        .require(&state, Role::Operator, "reset e-stop")
        .await?;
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

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Answer {
    /// `true` accepts the prompt, `false` rejects it.
    accept: bool,
}

/// `POST /jobs/{id}/answer`: replies to the job's open operator prompt (operator role).
async fn answer(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
    body: ApiJson<Answer>,
) -> Result<Json<Value>, ApiError> {
    let Path(id) = id?;
    let ApiJson(a) = body;
    caller
        .require(&state, Role::Operator, "answer a job's prompt")
        .await?;
    if !state.runtime.answer_prompt(id, a.accept) {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            format!("job {id} has no open prompt"),
        ));
    }
    audit_ok(
        &state,
        &caller,
        "job.answer",
        format!("job/{id}"),
        json!({"accept": a.accept}),
    )
    .await?;
    Ok(Json(json!({"id": id, "accepted": a.accept})))
}
