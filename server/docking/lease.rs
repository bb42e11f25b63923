//! The control lease: one operator (or admin) at a time commands motion; everyone else may
//! watch, and every operator may press e-stop. The state, the policy and the watcher live here,
//! next to the job runner; `api::lease` only translates HTTP to these calls and back.
//!
//! Rules (the "one operator holds it"):
//! - A motion command (submitting a job of a kind that moves the arm, accepting a scheduler's
//!   job) from an operator takes the lease when nobody holds it, renews it when the caller
//!   holds it, and is refused naming the holder otherwise. E-stop needs no lease; resetting it
//!   is refused while someone else holds the lease.
//! - *Connection.* The holder is connected while at least one stream authenticated with its
//!   token (same token name) is open ([`Lease::presence`]); revoking the token ends the lease at
//!   once. Without one, the lease lives on for the configured timeout (`lease_timeout_s`,
//!   default 10 s) after the later of the holder's last stream closing and its last renewing
//!   call. The lease belongs to a token, not to a browser tab: two consoles on one token share
//!   it.
//! - When the lease ends other than by release (it expires, it is taken over, its token is
//!   revoked), the jobs queued under it are cancelled and the job running under it is stopped
//!   (the arm stops at the next control step) and failed with the reason. Release is refused
//!   while its jobs are unfinished.
//! - Jobs leave the lease when they end: [`crate::docking::Runtime::publish_job_event`], the one
//!   place every job's end passes, tells the lease ([`Lease::job_finished`]).
//!
//! [`LeaseState`] is the pure state machine (plain values, an explicit clock); [`Lease`] wraps
//! it for the cell (a short lock for the state and an async gate that serialises every sequence
//! that checks the lease and then changes jobs, so that a take-over can never land between a
//! submission's check and its queueing); [`LeaseControl`] is the policy over the cell's jobs,
//! their records and the audit trail.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::json;

use crate::docking::Runtime;
use crate::docking::jobs::{JobStop, Withdrawal};
use crate::protocol::{Event, LeaseChange};
use crate::store::Store;
use crate::store::audit::{Actor, AuditEntry};
use crate::store::audit_queue::AuditQueue;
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

/// The lease as the cell shares it.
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

    /// Forgets a job that ended (told by the runtime as the job's end is published).
    pub fn job_finished(&self, id: i64) {
        self.lock().job_finished(id);
    }

    /// Counts a stream of `name` as its connection until the guard drops.
    pub fn presence(self: &Arc<Self>, name: &str) -> StreamPresence {
        self.lock().stream_opened(name);
        StreamPresence {
            lease: self.clone(),
            name: name.to_string(),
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

/// The kinds that do not move the arm (no lease needed). Every kind the runner knows today
/// moves it; a kind added here is submitted without the lease.
pub const NON_MOTION_KINDS: &[&str] = &[];

/// Whether a job of `kind` moves the arm.
pub fn moves_arm(kind: &str) -> bool {
    !NON_MOTION_KINDS.contains(&kind)
}

/// What ending a lease did to its jobs.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Ended {
    pub cancelled: Vec<i64>,
    pub stopped: Option<i64>,
}

/// Why giving the lease back was refused.
#[derive(Debug)]
pub enum ReleaseRefusal {
    /// Someone else holds it.
    HeldBy(Holder),
    /// These jobs are queued or running under it.
    Busy(Vec<i64>),
    /// Whether its jobs are finished could not be read.
    Store(crate::store::StoreError),
}

/// How long a lease change waits for its audit row before going on (it is kept in memory and
/// written later when the database does not take it in time).
const AUDIT_WAIT: Duration = Duration::from_secs(1);

/// The lease's policy over the cell: its jobs (the runtime), their records (the store) and the
/// audit trail. Cheap to clone; one per server.
#[derive(Debug, Clone)]
pub struct LeaseControl {
    runtime: Arc<Runtime>,
    store: Store,
    audit: AuditQueue,
}

impl LeaseControl {
    pub fn new(runtime: Arc<Runtime>, store: Store, audit: AuditQueue) -> LeaseControl {
        LeaseControl {
            runtime,
            store,
            audit,
        }
    }

    /// The lease itself (its state and gate).
    pub fn lease(&self) -> &Arc<Lease> {
        &self.runtime.lease
    }

    /// The state, locked briefly (never across an await).
    pub fn lock(&self) -> MutexGuard<'_, LeaseState> {
        self.runtime.lease.lock()
    }

    /// Serialises the check-then-change sequences (claims, queueing, expiry).
    pub async fn gate(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.runtime.lease.gate().await
    }

    /// Counts a stream of `name` as its connection until the guard drops.
    pub fn presence(&self, name: &str) -> StreamPresence {
        self.runtime.lease.presence(name)
    }

    async fn audit(&self, actor: &Actor, action: &str, details: serde_json::Value) {
        let ticket = self.audit.push(&AuditEntry {
            actor,
            action,
            target: Some("lease"),
            outcome: "ok",
            details,
        });
        if !ticket.written(AUDIT_WAIT).await {
            tracing::warn!(
                action,
                "a lease change is audited in memory; its row is written when the database takes it"
            );
        }
    }

    fn publish(&self, event: LeaseChange, by: &str) {
        let holder = self.lock().holder().map(|h| h.name.clone());
        self.runtime
            .hub
            .publish(Event::Lease(crate::protocol::Lease {
                event,
                by: by.to_string(),
                holder,
            }));
    }

    /// Cancels the jobs queued under an ended lease and stops the one running, each with
    /// `reason`. Call with the gate held. Never waits on the runner: a job is either the
    /// runner's (stopped through its flag, the arm at once) or withdrawn from it while its
    /// cancellation is written ([`Runtime::withdraw`]).
    pub async fn end(&self, holder: &Holder, reason: &str) -> Ended {
        let mut ended = Ended::default();
        // The stops first, from memory: the running job's arm stops before anything is written.
        let mut held_back = Vec::new();
        for &id in &holder.jobs {
            match self
                .runtime
                .withdraw(id, JobStop::Abort(format!("stopped: {reason}")))
            {
                Withdrawal::Stopping => ended.stopped = Some(id),
                Withdrawal::HeldBack(guard) => held_back.push((id, guard)),
            }
        }
        for (id, guard) in held_back {
            let why = format!("cancelled: {reason}");
            let cancelled = self
                .store
                .call(move |c| jobs::cancel_unstarted(c, id, &why))
                .await;
            drop(guard);
            match cancelled {
                Ok(Some(job)) => {
                    self.runtime
                        .publish_job_row(&job, "finished", job.reason.as_deref());
                    ended.cancelled.push(id);
                }
                // Ended already (it finishes as it is published, which forgets it).
                Ok(None) => {}
                Err(e) => tracing::error!(job = id, error = %e, "could not cancel a job"),
            }
        }
        ended
    }

    /// Ends a lease that is due (its holder gone for the timeout). Call with the gate held.
    pub async fn expire_due(&self) -> Option<(Holder, Ended)> {
        let holder = self.lock().expire(Instant::now())?;
        let timeout_s = self.lock().timeout().as_secs_f64();
        let reason = format!(
            "the control lease of {} expired: no stream open and no renewal for {timeout_s:.1} s",
            holder.name
        );
        let ended = self.end(&holder, &reason).await;
        self.audit(
            &Actor::system(),
            "lease.expire",
            json!({"holder": holder.name, "role": holder.role.as_str(), "timeout_s": timeout_s,
                   "cancelled": ended.cancelled, "stopped": ended.stopped}),
        )
        .await;
        tracing::warn!(holder = %holder.name, stopped = ?ended.stopped, "control lease expired");
        self.publish(LeaseChange::Expire, "system");
        Some((holder, ended))
    }

    /// Expires a due lease, taking the gate for it.
    pub async fn expire_now(&self) {
        let _gate = self.gate().await;
        self.expire_due().await;
    }

    /// Lets `actor` (of `role`) command motion now: takes the lease when it is free, renews it
    /// when the actor holds it; `Err` is the other holder. `action` names the command in the
    /// audit row of an acquisition. Call with the gate held, and register the queued job with
    /// [`LeaseState::add_job`] before releasing it.
    pub async fn claim_for_motion(
        &self,
        actor: &Actor,
        role: Role,
        action: &str,
    ) -> Result<(), Holder> {
        self.expire_due().await;
        let claimed = self.lock().claim(
            &actor.name,
            role,
            false,
            Instant::now(),
            crate::store::now_ms(),
        );
        match claimed? {
            Claim::Acquired => {
                self.audit(
                    actor,
                    "lease.acquire",
                    json!({"by": "motion command", "action": action}),
                )
                .await;
                self.publish(LeaseChange::Acquire, &actor.name);
            }
            Claim::Renewed | Claim::TookOver(_) => {}
        }
        Ok(())
    }

    /// The holder, when it is someone other than `name`.
    pub fn held_by_other(&self, name: &str) -> Option<Holder> {
        self.lock().holder().filter(|h| h.name != name).cloned()
    }

    /// Takes the lease, or renews it; with `take_over`, takes it from another holder, whose
    /// queued jobs are cancelled and whose running job is stopped (audited `lease.take_over`).
    /// `Err` is the other holder when `take_over` is false.
    pub async fn take(&self, actor: &Actor, role: Role, take_over: bool) -> Result<Claim, Holder> {
        let _gate = self.gate().await;
        self.expire_due().await;
        let claimed = self.lock().claim(
            &actor.name,
            role,
            take_over,
            Instant::now(),
            crate::store::now_ms(),
        )?;
        match &claimed {
            Claim::Acquired => {
                self.audit(actor, "lease.acquire", json!({})).await;
                self.publish(LeaseChange::Acquire, &actor.name);
            }
            Claim::Renewed => {}
            Claim::TookOver(previous) => {
                let reason = format!(
                    "the control lease of {} was taken over by {}",
                    previous.name, actor.name
                );
                let ended = self.end(previous, &reason).await;
                self.audit(
                    actor,
                    "lease.take_over",
                    json!({"previous": previous.name, "previous_role": previous.role.as_str(),
                           "cancelled": ended.cancelled, "stopped": ended.stopped}),
                )
                .await;
                tracing::warn!(from = %previous.name, to = %actor.name, "control lease taken over");
                self.publish(LeaseChange::TakeOver, &actor.name);
            }
        }
        Ok(claimed)
    }

    /// Gives the lease back: `Ok(true)` released, `Ok(false)` nobody held it; refused while
    /// someone else holds it or its jobs are unfinished.
    pub async fn release(&self, actor: &Actor) -> Result<bool, ReleaseRefusal> {
        let _gate = self.gate().await;
        self.expire_due().await;
        let holder = self.lock().holder().cloned();
        let ids: Vec<i64> = match holder {
            Some(h) if h.name == actor.name => h.jobs.iter().copied().collect(),
            Some(h) => return Err(ReleaseRefusal::HeldBy(h)),
            None => return Ok(false),
        };
        // Read, not assumed: a job the lease still lists may have ended a moment ago.
        let unfinished = self
            .store
            .call(move |c| jobs::unfinished(c, &ids))
            .await
            .map_err(ReleaseRefusal::Store)?;
        if !unfinished.is_empty() {
            return Err(ReleaseRefusal::Busy(unfinished));
        }
        let released = matches!(self.lock().release(&actor.name), Ok(Some(_)));
        if released {
            self.audit(actor, "lease.release", json!({})).await;
            self.publish(LeaseChange::Release, &actor.name);
        }
        Ok(released)
    }

    /// Ends the lease of `name` at once because its token was revoked (its jobs stopped and
    /// cancelled, audited `lease.revoked`). Call with the gate held.
    async fn revoke_holder(&self, name: &str) {
        let holder = self.lock().release(name).ok().flatten();
        let Some(holder) = holder else {
            return;
        };
        let reason = format!("the token of {name}, who held the control lease, was revoked");
        let ended = self.end(&holder, &reason).await;
        tracing::warn!(holder = %name, stopped = ?ended.stopped, "control lease ended: its token was revoked");
        self.audit(
            &Actor::system(),
            "lease.revoked",
            json!({"holder": name, "cancelled": ended.cancelled, "stopped": ended.stopped}),
        )
        .await;
        self.publish(LeaseChange::Revoked, "system");
    }

    /// Expires the lease when its holder has been gone for the timeout, and ends it when its
    /// holder's token is revoked: `tokens` announces every change to the active tokens and
    /// `is_active` says whether a name still has one. One task per server, for as long as it
    /// runs.
    pub fn spawn_watcher(
        &self,
        mut tokens: tokio::sync::watch::Receiver<u64>,
        is_active: impl Fn(&str) -> bool + Send + 'static,
    ) -> tokio::task::JoinHandle<()> {
        let me = self.clone();
        tokio::spawn(async move {
            let tick = (me.lock().timeout() / 10)
                .clamp(Duration::from_millis(10), Duration::from_millis(250));
            let mut interval = tokio::time::interval(tick);
            interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            // Without announcements (their sender gone) the expiry still runs.
            let mut announced = true;
            loop {
                tokio::select! {
                    _ = interval.tick() => {
                        if me.lock().expires_in(Instant::now()) == Some(Duration::ZERO) {
                            me.expire_now().await;
                        }
                    }
                    changed = tokens.changed(), if announced => {
                        if changed.is_err() {
                            announced = false;
                            continue;
                        }
                        let holder = me.lock().holder().map(|h| h.name.clone());
                        if let Some(name) = holder
                            && !is_active(&name)
                        {
                            let _gate = me.gate().await;
                            me.revoke_holder(&name).await;
                        }
                    }
                }
            }
        })
    }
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
