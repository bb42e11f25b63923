//! The job journal: every write the job runner makes about a job (start, events, prompt
//! state, calibration, finish) goes through here, in order. A write the database refuses
//! (disk full, I/O error, the database closed) is kept in memory, in order, and every later
//! write queues behind it, so the database ends up with the same rows in the same order as if
//! it had never failed; the health reason `database` says so meanwhile, and the reconciler
//! ([`JobJournal::spawn_reconciler`]) writes the kept rows, with the times they happened, when
//! the database takes writes again (retried with backoff), then clears the reason.
//!
//! The runner stops a job whose write was kept ([`Written::is_stored`] false): a job whose
//! state cannot be written is not allowed to go on moving the arm. Readers of the API see the
//! kept state laid over the stored one ([`JobJournal::overlay`]).
//!
//! Locking: a write runs with the store's connection held, then takes the journal's lock
//! (always in that order); readers take only the journal's lock.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::Connection;
use serde_json::Value;

use super::health::Health;
use crate::protocol::JobState;
use crate::store::jobs::{self, EventRow, JobRow};
use crate::store::{Store, StoreError, iso_sql};

/// The health key the journal sets while it keeps writes.
pub const HEALTH_KEY: &str = "database";
/// First retry of kept writes, then doubling up to [`RETRY_MAX`].
pub const RETRY_FIRST: Duration = Duration::from_millis(250);
/// Longest wait between retries of kept writes.
pub const RETRY_MAX: Duration = Duration::from_secs(5);

/// One write about a job. Times are ms since the Unix epoch, when it happened.
#[derive(Debug, Clone, PartialEq)]
pub enum JobWrite {
    /// The job moved to `running` on a model version.
    Start {
        id: i64,
        model_version: u64,
        t_ms: i64,
    },
    /// The calibration the job works with.
    Calibration {
        id: i64,
        calibration_id: Option<i64>,
    },
    /// A prompt opened (`waiting_for_operator`) or was answered (`running`).
    Waiting { id: i64, waiting: bool },
    /// One step.
    Event {
        id: i64,
        phase: String,
        message: String,
        data: Value,
        t_ms: i64,
    },
    /// The final state with its `finished` event, in one transaction.
    Finish {
        id: i64,
        state: JobState,
        reason: Option<String>,
        result: Option<Value>,
        message: String,
        data: Value,
        t_ms: i64,
    },
}

impl JobWrite {
    /// The job it is about.
    pub fn job(&self) -> i64 {
        match self {
            JobWrite::Start { id, .. }
            | JobWrite::Calibration { id, .. }
            | JobWrite::Waiting { id, .. }
            | JobWrite::Event { id, .. }
            | JobWrite::Finish { id, .. } => *id,
        }
    }

    fn apply(&self, c: &Connection) -> Result<(), StoreError> {
        match self {
            JobWrite::Start {
                id,
                model_version,
                t_ms,
            } => jobs::start_at(c, *id, *model_version, *t_ms),
            JobWrite::Calibration { id, calibration_id } => {
                jobs::set_calibration(c, *id, *calibration_id)
            }
            JobWrite::Waiting { id, waiting } => jobs::set_waiting(c, *id, *waiting),
            JobWrite::Event {
                id,
                phase,
                message,
                data,
                t_ms,
            } => jobs::add_event_at(c, *id, phase, message, data, *t_ms),
            JobWrite::Finish {
                id,
                state,
                reason,
                result,
                message,
                data,
                t_ms,
            } => {
                let tx = c.unchecked_transaction()?;
                jobs::add_event_at(&tx, *id, "finished", message, data, *t_ms)?;
                jobs::finish_at(
                    &tx,
                    *id,
                    state.as_str(),
                    reason.as_deref(),
                    result.as_ref(),
                    *t_ms,
                )?;
                tx.commit()?;
                Ok(())
            }
        }
    }
}

/// What became of a write.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Written {
    /// In the database.
    Stored,
    /// Kept in memory, to be written when the database takes writes again; why.
    Kept(String),
    /// Refused for good (a constraint: the job's row is gone); why. Logged.
    Dropped(String),
}

impl Written {
    pub fn is_stored(&self) -> bool {
        matches!(self, Written::Stored)
    }
}

/// A refusal that retrying cannot fix.
fn is_permanent(e: &StoreError) -> bool {
    matches!(e, StoreError::Sql(rusqlite::Error::SqliteFailure(f, _))
        if f.code == rusqlite::ErrorCode::ConstraintViolation)
}

#[derive(Default)]
struct Inner {
    pending: VecDeque<JobWrite>,
    last_error: Option<String>,
}

/// The journal (one per runtime).
pub struct JobJournal {
    inner: Mutex<Inner>,
    health: Health,
    wake: tokio::sync::Notify,
}

impl std::fmt::Debug for JobJournal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JobJournal")
            .field("pending", &self.pending_len())
            .finish()
    }
}

impl JobJournal {
    pub fn new(health: Health) -> JobJournal {
        JobJournal {
            inner: Mutex::new(Inner::default()),
            health,
            wake: tokio::sync::Notify::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Writes kept in memory now.
    pub fn pending_len(&self) -> usize {
        self.lock().pending.len()
    }

    fn keep(&self, inner: &mut Inner, write: JobWrite, error: String) -> Written {
        tracing::error!(job = write.job(), error = %error, "a job write was refused; kept in memory until the database takes writes again");
        inner.pending.push_back(write);
        inner.last_error = Some(error.clone());
        self.health.set(HEALTH_KEY, health_message(inner));
        self.wake.notify_one();
        Written::Kept(error)
    }

    /// Writes `write` now, or keeps it behind the writes already kept (blocking: call it on a
    /// blocking thread, or use [`JobJournal::write_async`]).
    pub fn write(&self, store: &Store, write: JobWrite) -> Written {
        let mut slot = Some(write);
        let done = store.with_conn(|c| {
            let mut inner = self.lock();
            let Some(write) = slot.take() else {
                return Ok(Written::Stored);
            };
            if !inner.pending.is_empty() {
                let why = inner.last_error.clone().unwrap_or_default();
                inner.pending.push_back(write);
                self.health.set(HEALTH_KEY, health_message(&inner));
                return Ok(Written::Kept(why));
            }
            Ok(match write.apply(c) {
                Ok(()) => Written::Stored,
                Err(e) if is_permanent(&e) => {
                    tracing::error!(job = write.job(), error = %e, "a job write was refused for good");
                    Written::Dropped(e.to_string())
                }
                Err(e) => self.keep(&mut inner, write, e.to_string()),
            })
        });
        match done {
            Ok(w) => w,
            // The connection could not be had (closed, poisoned): keep the write.
            Err(e) => match slot.take() {
                Some(write) => {
                    let mut inner = self.lock();
                    self.keep(&mut inner, write, e.to_string())
                }
                None => Written::Kept(e.to_string()),
            },
        }
    }

    /// [`JobJournal::write`] from async code.
    pub async fn write_async(self: &Arc<Self>, store: &Store, write: JobWrite) -> Written {
        let (me, store) = (self.clone(), store.clone());
        let job = write.job();
        tokio::task::spawn_blocking(move || me.write(&store, write))
            .await
            .unwrap_or_else(|e| {
                tracing::error!(job, error = %e, "the journal's worker failed");
                Written::Dropped(e.to_string())
            })
    }

    /// Writes the kept writes in order, each in its own transaction, until one is refused.
    /// Returns how many are still kept (0: the reason `database` is cleared).
    pub fn flush(&self, store: &Store) -> usize {
        let drained = store.with_conn(|c| {
            let mut inner = self.lock();
            while let Some(write) = inner.pending.front() {
                match write.apply(c) {
                    Ok(()) => {}
                    Err(e) if is_permanent(&e) => {
                        tracing::error!(job = write.job(), error = %e, "a kept job write was refused for good; dropped");
                    }
                    Err(e) => {
                        inner.last_error = Some(e.to_string());
                        self.health.set(HEALTH_KEY, health_message(&inner));
                        return Ok(inner.pending.len());
                    }
                }
                inner.pending.pop_front();
            }
            inner.last_error = None;
            Ok(0)
        });
        match drained {
            Ok(0) => {
                if self.health.clear(HEALTH_KEY) {
                    tracing::info!("the job writes kept in memory are in the database");
                }
                0
            }
            Ok(n) => n,
            Err(e) => {
                let mut inner = self.lock();
                inner.last_error = Some(e.to_string());
                if !inner.pending.is_empty() {
                    self.health.set(HEALTH_KEY, health_message(&inner));
                }
                inner.pending.len()
            }
        }
    }

    /// Retries the kept writes with backoff ([`RETRY_FIRST`] doubling to [`RETRY_MAX`]) for as
    /// long as the server runs.
    pub fn spawn_reconciler(self: &Arc<Self>, store: Store) -> tokio::task::JoinHandle<()> {
        let me = self.clone();
        tokio::spawn(async move {
            let mut wait = RETRY_FIRST;
            loop {
                if me.pending_len() == 0 {
                    wait = RETRY_FIRST;
                    tokio::select! {
                        _ = me.wake.notified() => {}
                        _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    }
                    continue;
                }
                tokio::time::sleep(wait).await;
                let (j, s) = (me.clone(), store.clone());
                let left = tokio::task::spawn_blocking(move || j.flush(&s))
                    .await
                    .unwrap_or(usize::MAX);
                wait = if left == 0 {
                    RETRY_FIRST
                } else {
                    (wait * 2).min(RETRY_MAX)
                };
            }
        })
    }

    /// Lays the kept writes of `job` over its stored row (state, reason, result, times) and
    /// appends its kept events (id 0: not stored yet) to `events`.
    pub fn overlay(&self, c: &Connection, job: &mut JobRow, events: Option<&mut Vec<EventRow>>) {
        let kept: Vec<JobWrite> = {
            let inner = self.lock();
            if inner.pending.is_empty() {
                return;
            }
            inner
                .pending
                .iter()
                .filter(|w| w.job() == job.id)
                .cloned()
                .collect()
        };
        let iso = |t_ms: i64| -> String {
            c.query_row(&format!("SELECT {}", iso_sql("?1")), [t_ms], |r| r.get(0))
                .unwrap_or_default()
        };
        let mut extra = Vec::new();
        for write in kept {
            match write {
                JobWrite::Start {
                    model_version,
                    t_ms,
                    ..
                } => {
                    job.state = JobState::Running;
                    job.model_version = Some(model_version as i64);
                    job.started = Some(iso(t_ms));
                }
                JobWrite::Calibration { calibration_id, .. } => job.calibration_id = calibration_id,
                JobWrite::Waiting { waiting, .. } => {
                    if matches!(job.state, JobState::Running | JobState::WaitingForOperator) {
                        job.state = if waiting {
                            JobState::WaitingForOperator
                        } else {
                            JobState::Running
                        };
                    }
                }
                JobWrite::Event {
                    phase,
                    message,
                    data,
                    t_ms,
                    ..
                } => extra.push(EventRow {
                    id: 0,
                    time: iso(t_ms),
                    phase,
                    message,
                    data,
                }),
                JobWrite::Finish {
                    state,
                    reason,
                    result,
                    message,
                    data,
                    t_ms,
                    ..
                } => {
                    let time = iso(t_ms);
                    extra.push(EventRow {
                        id: 0,
                        time: time.clone(),
                        phase: "finished".into(),
                        message,
                        data,
                    });
                    job.state = state;
                    job.reason = reason;
                    job.result = result;
                    job.finished = Some(time);
                }
            }
        }
        if let Some(events) = events {
            events.extend(extra);
        }
    }
}

fn health_message(inner: &Inner) -> String {
    format!(
        "{} job writes are kept in memory and retried: the database refused them ({})",
        inner.pending.len(),
        inner.last_error.as_deref().unwrap_or("unknown error")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store() -> (tempfile::TempDir, Store, i64) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("t.db")).unwrap();
        let id = store
            .with_conn(|c| {
                Ok(
                    jobs::insert(c, "move", &serde_json::json!({}), "t", None, None)?
                        .0
                        .id,
                )
            })
            .unwrap();
        (dir, store, id)
    }

    fn event(id: i64, phase: &str, t_ms: i64) -> JobWrite {
        JobWrite::Event {
            id,
            phase: phase.into(),
            message: phase.into(),
            data: serde_json::json!({}),
            t_ms,
        }
    }

    #[test]
    fn refused_writes_are_kept_in_order_and_written_with_their_times() {
        let (_dir, store, id) = store();
        let health = Health::new();
        let journal = JobJournal::new(health.clone());
        assert_eq!(
            journal.write(&store, event(id, "a", 1_000)),
            Written::Stored
        );
        store
            .with_conn(|c| Ok(c.execute_batch("PRAGMA query_only = ON")?))
            .unwrap();
        assert!(!journal.write(&store, event(id, "b", 2_000)).is_stored());
        let finish = JobWrite::Finish {
            id,
            state: JobState::Succeeded,
            reason: None,
            result: None,
            message: "done".into(),
            data: serde_json::json!({}),
            t_ms: 3_000,
        };
        assert!(!journal.write(&store, finish).is_stored());
        assert!(health.get(HEALTH_KEY).is_some());
        assert_eq!(journal.flush(&store), 2);
        let mut job = store.with_conn(|c| Ok(jobs::get(c, id)?.unwrap())).unwrap();
        assert_eq!(job.state, JobState::Queued);
        store
            .with_conn(|c| {
                journal.overlay(c, &mut job, None);
                Ok(())
            })
            .unwrap();
        assert_eq!(job.state, JobState::Succeeded);
        store
            .with_conn(|c| Ok(c.execute_batch("PRAGMA query_only = OFF")?))
            .unwrap();
        assert_eq!(journal.flush(&store), 0);
        assert!(health.get(HEALTH_KEY).is_none());
        let rows: Vec<(String, i64)> = store
            .with_conn(|c| {
                let mut s =
                    c.prepare("SELECT phase, t_ms FROM job_events WHERE job_id = ?1 ORDER BY id")?;
                let rows = s
                    .query_map([id], |r| Ok((r.get(0)?, r.get(1)?)))?
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(rows)
            })
            .unwrap();
        assert_eq!(
            rows,
            vec![
                ("a".into(), 1_000),
                ("b".into(), 2_000),
                ("finished".into(), 3_000)
            ]
        );
        let job = store.with_conn(|c| Ok(jobs::get(c, id)?.unwrap())).unwrap();
        assert_eq!(job.state, JobState::Succeeded);
    }
}
