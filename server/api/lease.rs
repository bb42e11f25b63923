//! The control lease: one operator (or admin) at a time commands motion; everyone else may
//! watch, and every operator may press e-stop. `GET /lease` (who holds it), `POST /lease`
//! (take or renew it; `{"take_over": true}` takes it from another operator, audited),
//! `DELETE /lease` (give it back).
//!
//! Rules (the "one operator holds it"):
//! - A motion command (`POST /jobs` of a kind that moves the arm, `POST /jobs/{id}/accept`)
//!   from an operator takes the lease when nobody holds it, renews it when the caller holds it,
//!   and is refused 409 naming the holder otherwise. E-stop needs no lease; resetting it is
//!   refused while someone else holds the lease.
//! - *Connection.* The holder is connected while at least one WebSocket stream authenticated
//!   with its token (same token name) is open and answering (the stream pings its client and
//!   closes one that stops answering or reading, `api::stream`); revoking the token ends the
//!   lease at once. Without one, the lease lives on for the
//!   configured timeout (`lease_timeout_s`, default 10 s) after the later of the holder's last
//!   stream closing and its last renewing call (`POST /lease` or a motion command). A REST-only
//!   holder keeps the lease by calling `POST /lease` more often than the timeout. The lease
//!   belongs to a token, not to a browser tab: two consoles on one token share it.
//! - When the lease ends other than by release (it expires, or it is taken over), the jobs
//!   queued under it are cancelled and the job running under it is stopped (the arm stops at
//!   the next control step) and failed with the reason. Release is refused while its jobs are
//!   unfinished.
//!
//! [`LeaseState`] is the pure state machine (plain values, an explicit clock); [`Lease`] wraps
//! it for the server: a short lock for the state and an async gate that serialises every
//! sequence that checks the lease and then changes jobs, so that a take-over can never land
//! between a submission's check and its queueing.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use axum::Json;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::{Caller, refuse};
use super::openapi::ErrorBody;
use super::{ApiError, AppState};
use crate::protocol::{Event, LeaseChange};
use crate::store::audit::Actor;
use crate::store::jobs;
use crate::store::tokens::Role;

/// Who holds the lease, and the jobs queued or running under it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Holder {
    pub name: String,
    pub role: Role,
    /// When the holder took the lease, ms since the epoch.
    pub since_ms: i64,
    /// The holder's last renewing call, or its last stream closing.
    last_seen: Instant,
    /// Jobs queued or running under this lease (finished ones are pruned as they finish).
    pub jobs: BTreeSet<i64>,
}

/// What a claim did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Claim {
    /// Nobody held the lease; now the caller does.
    Acquired,
    /// The caller held it already; its deadline moved.
    Renewed,
    /// The caller took it from this previous holder.
    TookOver(Holder),
}

/// The lease as plain state. Times are passed in, so every rule is testable without a clock.
#[derive(Debug, Clone)]
pub struct LeaseState {
    holder: Option<Holder>,
    /// Open, authenticated streams per token name.
    streams: HashMap<String, usize>,
    timeout: Duration,
}

impl LeaseState {
    pub fn new(timeout: Duration) -> LeaseState {
        LeaseState {
            holder: None,
            streams: HashMap::new(),
            timeout,
        }
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    pub fn holder(&self) -> Option<&Holder> {
        self.holder.as_ref()
    }

    /// Whether `name` has a stream open.
    pub fn is_connected(&self, name: &str) -> bool {
        self.streams.get(name).is_some_and(|n| *n > 0)
    }

    /// Takes or renews the lease for `name`; with `take_over`, takes it from another holder.
    /// `Err` is the other holder, when the lease is theirs and `take_over` is false. The caller
    /// must have checked the role (operator or admin) and expired a stale lease first.
    pub fn claim(
        &mut self,
        name: &str,
        role: Role,
        take_over: bool,
        now: Instant,
        now_ms: i64,
    ) -> Result<Claim, Holder> {
        let fresh = || Holder {
            name: name.to_string(),
            role,
            since_ms: now_ms,
            last_seen: now,
            jobs: BTreeSet::new(),
        };
        match self.holder.as_mut() {
            None => {
                self.holder = Some(fresh());
                Ok(Claim::Acquired)
            }
            Some(h) if h.name == name => {
                h.last_seen = now;
                h.role = role;
                Ok(Claim::Renewed)
            }
            Some(h) if !take_over => Err(h.clone()),
            Some(_) => {
                let previous = self.holder.replace(fresh());
                Ok(Claim::TookOver(previous.unwrap_or_else(fresh)))
            }
        }
    }

    /// Gives the lease back. `Ok(None)`: nobody held it; `Err`: someone else does.
    pub fn release(&mut self, name: &str) -> Result<Option<Holder>, Holder> {
        match &self.holder {
            None => Ok(None),
            Some(h) if h.name == name => Ok(self.holder.take()),
            Some(h) => Err(h.clone()),
        }
    }

    /// Records a job queued under the current lease.
    pub fn add_job(&mut self, id: i64) {
        if let Some(h) = self.holder.as_mut() {
            h.jobs.insert(id);
        }
    }

    /// Forgets a job that finished.
    pub fn job_finished(&mut self, id: i64) {
        if let Some(h) = self.holder.as_mut() {
            h.jobs.remove(&id);
        }
    }

    pub fn stream_opened(&mut self, name: &str) {
        *self.streams.entry(name.to_string()).or_default() += 1;
    }

    /// A stream closed; when it was the holder's last, the timeout starts now.
    pub fn stream_closed(&mut self, name: &str, now: Instant) {
        let left = match self.streams.get_mut(name) {
            Some(n) => {
                *n = n.saturating_sub(1);
                *n
            }
            None => return,
        };
        if left == 0 {
            self.streams.remove(name);
            if let Some(h) = self.holder.as_mut()
                && h.name == name
            {
                h.last_seen = now;
            }
        }
    }

    /// Time left before the lease expires: `None` while nobody holds it or its holder is
    /// connected; zero when it is due.
    pub fn expires_in(&self, now: Instant) -> Option<Duration> {
        let h = self.holder.as_ref()?;
        if self.is_connected(&h.name) {
            return None;
        }
        Some(
            self.timeout
                .saturating_sub(now.saturating_duration_since(h.last_seen)),
        )
    }

    /// Ends the lease if it is due; returns the holder it had.
    pub fn expire(&mut self, now: Instant) -> Option<Holder> {
        if self.expires_in(now) == Some(Duration::ZERO) {
            self.holder.take()
        } else {
            None
        }
    }
}

/// The lease as the server shares it.
#[derive(Debug)]
pub struct Lease {
    state: Mutex<LeaseState>,
    gate: tokio::sync::Mutex<()>,
}

impl Lease {
    pub fn new(timeout: Duration) -> Lease {
        Lease {
            state: Mutex::new(LeaseState::new(timeout)),
            gate: tokio::sync::Mutex::new(()),
        }
    }

    /// The state, locked briefly (never across an await).
    pub fn lock(&self) -> MutexGuard<'_, LeaseState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Serialises the check-then-change sequences (claims, queueing, expiry).
    pub async fn gate(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.gate.lock().await
    }

    /// Counts a stream of `name` as its connection until the guard drops.
    pub fn presence(self: &Arc<Self>, name: &str) -> StreamPresence {
        self.lock().stream_opened(name);
        StreamPresence {
            lease: self.clone(),
            name: name.to_string(),
        }
    }

    /// The lease as `GET /lease` shows it.
    pub fn view(&self, now: Instant) -> LeaseView {
        let s = self.lock();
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
}

/// An open stream, counted as its token's connection while it lives.
#[derive(Debug)]
pub struct StreamPresence {
    lease: Arc<Lease>,
    name: String,
}

impl Drop for StreamPresence {
    fn drop(&mut self) {
        self.lease.lock().stream_closed(&self.name, Instant::now());
    }
}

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

/// The kinds that do not move the arm (no lease needed). Every kind the runner knows today
/// moves it; a kind added here is submitted without the lease.
pub const NON_MOTION_KINDS: &[&str] = &[];

/// Whether a job of `kind` moves the arm.
pub fn moves_arm(kind: &str) -> bool {
    !NON_MOTION_KINDS.contains(&kind)
}

fn held_message(h: &Holder) -> String {
    format!(
        "the control lease is held by {} ({}); motion commands from anyone else are refused \
         (an operator can take it over with POST /api/v1/lease {{\"take_over\": true}})",
        h.name,
        h.role.as_str()
    )
}

fn held_error(h: &Holder) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "lease_held", held_message(h))
}

async fn audit_as(state: &AppState, actor: Actor, action: &str, details: serde_json::Value) {
    super::auth::record_audit(
        state,
        actor,
        action,
        Some("lease".into()),
        "ok",
        details,
        "a lease change",
    )
    .await;
}

fn publish(state: &AppState, event: LeaseChange, by: &str) {
    let holder = state.lease.lock().holder().map(|h| h.name.clone());
    state
        .runtime
        .hub
        .publish(Event::Lease(crate::protocol::Lease {
            event,
            by: by.to_string(),
            holder,
        }));
}

/// What ending a lease did to its jobs.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Ended {
    pub cancelled: Vec<i64>,
    pub stopped: Option<i64>,
}

/// Cancels the jobs queued under an ended lease and stops the one running, each with
/// `reason`. Call with the gate held.
pub async fn end_lease(state: &AppState, holder: &Holder, reason: &str) -> Ended {
    let mut ended = Ended::default();
    // The stop first, from memory: the running job's arm stops before anything is written.
    for &id in &holder.jobs {
        if state.runtime.abort(id, format!("stopped: {reason}")) {
            ended.stopped = Some(id);
        }
    }
    for &id in &holder.jobs {
        if ended.stopped == Some(id) {
            continue;
        }
        let why = reason.to_string();
        let cancelled = state
            .store
            .call(move |c| jobs::cancel_unstarted(c, id, &format!("cancelled: {why}")))
            .await;
        match cancelled {
            Ok(Some(job)) => {
                state
                    .runtime
                    .publish_job_row(&job, "finished", job.reason.as_deref());
                ended.cancelled.push(id);
                continue;
            }
            Ok(None) => {}
            Err(e) => tracing::error!(job = id, error = %e, "could not cancel a job"),
        }
        // Not queued: running (perhaps just starting), or finished.
        if stop_running(state, id, reason).await {
            ended.stopped = Some(id);
        }
    }
    ended
}

/// Stops job `id` if it is running, waiting out the moment between the runner marking it
/// running and taking it as its current job. Returns whether it was stopped.
async fn stop_running(state: &AppState, id: i64, reason: &str) -> bool {
    let reason = format!("stopped: {reason}");
    for _ in 0..400 {
        if state.runtime.abort(id, reason.clone()) {
            return true;
        }
        let job = state.store.call(move |c| jobs::get(c, id)).await;
        match job {
            Ok(Some(j)) if j.state == crate::protocol::JobState::Running => {}
            _ => return false,
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    tracing::error!(
        job = id,
        "a job marked running never became the runner's current job"
    );
    false
}

/// Ends a lease that is due (its holder gone for the timeout). Call with the gate held.
pub async fn expire_due(state: &AppState) -> Option<(Holder, Ended)> {
    let holder = state.lease.lock().expire(Instant::now())?;
    let timeout_s = state.lease.lock().timeout().as_secs_f64();
    let reason = format!(
        "the control lease of {} expired: no stream open and no renewal for {timeout_s:.1} s",
        holder.name
    );
    let ended = end_lease(state, &holder, &reason).await;
    audit_as(
        state,
        Actor::system(),
        "lease.expire",
        json!({"holder": holder.name, "role": holder.role.as_str(), "timeout_s": timeout_s,
               "cancelled": ended.cancelled, "stopped": ended.stopped}),
    )
    .await;
    tracing::warn!(holder = %holder.name, stopped = ?ended.stopped, "control lease expired");
    publish(state, LeaseChange::Expire, "system");
    Some((holder, ended))
}

/// Lets `caller` command motion now: takes the lease when it is free, renews it when the caller
/// holds it, refuses 409 (audited as `action`) when someone else does. Call with the gate held,
/// and register the queued job with [`LeaseState::add_job`] before releasing it.
pub async fn claim_for_motion(
    state: &AppState,
    caller: &Caller,
    action: &str,
) -> Result<(), ApiError> {
    expire_due(state).await;
    let claimed = state.lease.lock().claim(
        &caller.name,
        caller.role,
        false,
        Instant::now(),
        crate::store::now_ms(),
    );
    match claimed {
        Ok(Claim::Acquired) => {
            audit_as(
                state,
                caller.actor(),
                "lease.acquire",
                json!({"by": "motion command", "action": action}),
            )
            .await;
            publish(state, LeaseChange::Acquire, &caller.name);
            Ok(())
        }
        Ok(_) => Ok(()),
        Err(h) => Err(refuse(state, caller.actor(), action, held_error(&h)).await),
    }
}

/// Refuses (409, audited) when someone other than `caller` holds the lease.
pub async fn check_not_held_by_other(
    state: &AppState,
    caller: &Caller,
    action: &str,
) -> Result<(), ApiError> {
    let other = state
        .lease
        .lock()
        .holder()
        .filter(|h| h.name != caller.name)
        .cloned();
    match other {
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
    let _gate = state.lease.gate().await;
    expire_due(&state).await;
    Json(state.lease.view(Instant::now()))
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
    let _gate = state.lease.gate().await;
    expire_due(&state).await;
    let claimed = state.lease.lock().claim(
        &caller.name,
        caller.role,
        req.take_over,
        Instant::now(),
        crate::store::now_ms(),
    );
    match claimed {
        Ok(Claim::Acquired) => {
            audit_as(&state, caller.actor(), "lease.acquire", json!({})).await;
            publish(&state, LeaseChange::Acquire, &caller.name);
        }
        Ok(Claim::Renewed) => {}
        Ok(Claim::TookOver(previous)) => {
            let reason = format!(
                "the control lease of {} was taken over by {}",
                previous.name, caller.name
            );
            let ended = end_lease(&state, &previous, &reason).await;
            audit_as(
                &state,
                caller.actor(),
                "lease.take_over",
                json!({"previous": previous.name, "previous_role": previous.role.as_str(),
                       "cancelled": ended.cancelled, "stopped": ended.stopped}),
            )
            .await;
            tracing::warn!(from = %previous.name, to = %caller.name, "control lease taken over");
            publish(&state, LeaseChange::TakeOver, &caller.name);
        }
        Err(h) => {
            return Err(refuse(&state, caller.actor(), "lease.acquire", held_error(&h)).await);
        }
    }
    Ok(Json(state.lease.view(Instant::now())))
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
    let _gate = state.lease.gate().await;
    expire_due(&state).await;
    let holder = state.lease.lock().holder().cloned();
    let ids: Vec<i64> = match holder {
        Some(h) if h.name == caller.name => h.jobs.iter().copied().collect(),
        Some(h) => {
            return Err(refuse(&state, caller.actor(), "lease.release", held_error(&h)).await);
        }
        None => return Ok(Json(Released { released: false })),
    };
    let unfinished = state.store.call(move |c| jobs::unfinished(c, &ids)).await?;
    if !unfinished.is_empty() {
        let e = ApiError::new(
            StatusCode::CONFLICT,
            "lease_busy",
            format!(
                "jobs {unfinished:?} are queued or running under your lease: cancel them or let them \
                 finish before releasing it"
            ),
        );
        return Err(refuse(&state, caller.actor(), "lease.release", e).await);
    }
    let released = state.lease.lock().release(&caller.name);
    if let Ok(Some(_)) = released {
        audit_as(&state, caller.actor(), "lease.release", json!({})).await;
        publish(&state, LeaseChange::Release, &caller.name);
    }
    Ok(Json(Released {
        released: matches!(released, Ok(Some(_))),
    }))
}

/// Ends the lease of `name` at once because its token was revoked (its jobs stopped and
/// cancelled, audited `lease.revoked`). Call with the gate held.
async fn revoke_holder(state: &AppState, name: &str) {
    let holder = state.lease.lock().release(name).ok().flatten();
    let Some(holder) = holder else {
        return;
    };
    let reason = format!("the token of {name}, who held the control lease, was revoked");
    let ended = end_lease(state, &holder, &reason).await;
    tracing::warn!(holder = %name, stopped = ?ended.stopped, "control lease ended: its token was revoked");
    audit_as(
        state,
        Actor::system(),
        "lease.revoked",
        json!({"holder": name, "cancelled": ended.cancelled, "stopped": ended.stopped}),
    )
    .await;
    publish(state, LeaseChange::Revoked, "system");
}

/// Expires the lease when its holder has been gone for the timeout, and forgets jobs as they
/// finish. One task per server, for as long as it runs.
pub fn spawn_watcher(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut rx = state.runtime.hub.subscribe();
        let mut tokens = state.tokens.changes();
        let tick = (state.lease.lock().timeout() / 10)
            .clamp(Duration::from_millis(10), Duration::from_millis(250));
        let mut interval = tokio::time::interval(tick);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = interval.tick() => {
                    if state.lease.lock().expires_in(Instant::now()) == Some(Duration::ZERO) {
                        let _gate = state.lease.gate().await;
                        expire_due(&state).await;
                    }
                }
                changed = tokens.changed() => {
                    if changed.is_err() {
                        continue;
                    }
                    let holder = state.lease.lock().holder().map(|h| h.name.clone());
                    if let Some(name) = holder
                        && !state.tokens.is_active(&name)
                    {
                        let _gate = state.lease.gate().await;
                        revoke_holder(&state, &name).await;
                    }
                }
                message = rx.recv() => match message {
                    Ok(m) => {
                        if let Event::JobEvent(e) = &m.event
                            && e.state.is_final()
                        {
                            state.lease.lock().job_finished(e.job_id);
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                },
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t0() -> Instant {
        Instant::now()
    }

    #[test]
    fn the_first_operator_takes_it_and_others_are_refused() {
        let now = t0();
        let mut s = LeaseState::new(Duration::from_secs(10));
        assert_eq!(
            s.claim("alice", Role::Operator, false, now, 1),
            Ok(Claim::Acquired)
        );
        assert_eq!(
            s.claim("alice", Role::Operator, false, now, 2),
            Ok(Claim::Renewed)
        );
        let refused = s.claim("bob", Role::Operator, false, now, 3).unwrap_err();
        assert_eq!(refused.name, "alice");
        assert_eq!(s.holder().unwrap().since_ms, 1, "a renewal keeps the start");
        s.add_job(7);
        match s.claim("bob", Role::Admin, true, now, 4) {
            Ok(Claim::TookOver(prev)) => {
                assert_eq!(prev.name, "alice");
                assert_eq!(prev.jobs.iter().copied().collect::<Vec<_>>(), vec![7]);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(s.holder().unwrap().name, "bob");
        assert!(
            s.holder().unwrap().jobs.is_empty(),
            "jobs stay with the old lease"
        );
        assert_eq!(s.release("alice").unwrap_err().name, "bob");
        assert!(s.release("bob").unwrap().is_some());
        assert_eq!(s.release("bob"), Ok(None));
    }

    #[test]
    fn it_expires_only_after_the_holder_has_been_gone_for_the_timeout() {
        let now = t0();
        let timeout = Duration::from_secs(10);
        let mut s = LeaseState::new(timeout);
        s.claim("alice", Role::Operator, false, now, 0).unwrap();
        s.stream_opened("alice");
        s.stream_opened("alice");
        // Connected: never due, however long.
        assert_eq!(s.expires_in(now + Duration::from_secs(3600)), None);
        assert_eq!(s.expire(now + Duration::from_secs(3600)), None);
        // One of two streams closes: still connected.
        s.stream_closed("alice", now + Duration::from_secs(1));
        assert_eq!(s.expires_in(now + Duration::from_secs(100)), None);
        // The last closes at 20 s: due at 30 s, not before.
        let gone = now + Duration::from_secs(20);
        s.stream_closed("alice", gone);
        assert_eq!(
            s.expires_in(gone + Duration::from_secs(4)),
            Some(Duration::from_secs(6))
        );
        assert_eq!(s.expire(gone + Duration::from_millis(9_999)), None);
        // A renewal moves the deadline.
        s.claim(
            "alice",
            Role::Operator,
            false,
            gone + Duration::from_secs(5),
            0,
        )
        .unwrap();
        assert_eq!(s.expire(gone + Duration::from_secs(12)), None);
        let expired = s.expire(gone + Duration::from_secs(15)).unwrap();
        assert_eq!(expired.name, "alice");
        assert!(s.holder().is_none());
        assert_eq!(s.expires_in(gone + Duration::from_secs(99)), None);
    }

    #[test]
    fn other_streams_do_not_keep_the_holder_connected() {
        let now = t0();
        let mut s = LeaseState::new(Duration::from_secs(1));
        s.claim("alice", Role::Operator, false, now, 0).unwrap();
        s.stream_opened("bob");
        assert!(!s.is_connected("alice"));
        assert_eq!(
            s.expire(now + Duration::from_secs(2)).map(|h| h.name),
            Some("alice".to_string())
        );
        // A close without an open (a bug elsewhere) changes nothing.
        s.stream_closed("carol", now);
        assert!(!s.is_connected("carol"));
    }

    #[test]
    fn finished_jobs_are_forgotten() {
        let now = t0();
        let mut s = LeaseState::new(Duration::from_secs(1));
        s.add_job(1); // nobody holds it: nothing to record
        s.claim("alice", Role::Operator, false, now, 0).unwrap();
        s.add_job(2);
        s.add_job(3);
        s.job_finished(2);
        assert_eq!(
            s.holder().unwrap().jobs.iter().copied().collect::<Vec<_>>(),
            vec![3]
        );
    }
}
