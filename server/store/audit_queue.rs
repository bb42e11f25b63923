//! The audit writer: audit entries are handed to a queue in memory and written by a thread of
//! their own, in order, in batches, retried until the database takes them. Handing an entry
//! over never blocks and never fails, so a stop path (e-stop, a lease ending, a job stopped)
//! stops the arm first and audits after, whatever the database is doing; an entry is kept in
//! memory until it is written, never lost while the process lives (at shutdown the queue is
//! drained before the database closes).
//!
//! Refused calls are bounded, so that nobody can fill the disk by being refused: each row's
//! action and message are truncated, bodies are never stored, and within an interval
//! ([`REFUSAL_INTERVAL`]) only the first [`IMMEDIATE_PER_SOURCE`] refusals of a source (and
//! [`SOURCES_PER_INTERVAL`] times that in all; both configurable) are written one row each; the rest are counted per
//! (source, caller, outcome, action) and written as one summary row per key at the interval's
//! end (`details.repeated`, `first_ms`, `last_ms`), with at most [`SUMMARY_KEYS`] keys (the rest
//! folded into one key per outcome).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use super::audit::{self, Actor, AuditEntry};
use super::{Store, StoreError, now_ms};

/// How long refusals are counted before their summary rows are written.
pub const REFUSAL_INTERVAL: Duration = Duration::from_secs(60);
/// Refusals of one source written one row each per interval, by default.
pub const IMMEDIATE_PER_SOURCE: u32 = 20;
/// Refusals written one row each per interval, all sources together: this many times the
/// per-source budget.
pub const SOURCES_PER_INTERVAL: u32 = 10;
/// Distinct summary keys per interval; further keys fold into one per outcome.
pub const SUMMARY_KEYS: usize = 200;
/// Longest action (usually `METHOD /path`) stored for a refusal, bytes.
pub const MAX_ACTION_BYTES: usize = 256;
/// Longest refusal message stored, bytes.
pub const MAX_MESSAGE_BYTES: usize = 512;
/// Most entries written in one transaction.
const BATCH: usize = 500;

/// One entry waiting to be written, with the time it happened.
#[derive(Debug, Clone)]
pub struct QueuedEntry {
    pub t_ms: i64,
    pub actor: Actor,
    pub action: String,
    pub target: Option<String>,
    pub outcome: String,
    pub details: Value,
}

/// Where the writer stands, for health reporting.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QueueStatus {
    /// Entries in memory, not yet written.
    pub pending: usize,
    /// The last write error, while writes fail: (since ms, message).
    pub failing: Option<(i64, String)>,
    /// Entries written since start.
    pub written: u64,
}

type StatusHook = Box<dyn Fn(&QueueStatus) + Send + Sync>;

/// (source, caller's name, caller's role, outcome, action).
type RefusalKey = (String, String, Option<String>, String, String);

#[derive(Default)]
struct Refusals {
    started: Option<Instant>,
    per_source: HashMap<String, u32>,
    immediate: u32,
    /// (source, actor name, role, outcome, action) -> (count, first_ms, last_ms).
    counted: HashMap<RefusalKey, (u64, i64, i64)>,
}

struct Inner {
    rows: VecDeque<(u64, QueuedEntry)>,
    next_seq: u64,
    /// Every entry with a sequence number below this is written.
    written_below: u64,
    refusals: Refusals,
    status: QueueStatus,
    stopping: bool,
}

struct Shared {
    inner: Mutex<Inner>,
    /// Wakes the writer (new rows, stop).
    work: Condvar,
    /// Wakes waiters for a write.
    done: Condvar,
    store: Store,
    /// Refusals of one source written one row each per interval.
    per_source: u32,
    hook: Mutex<Option<StatusHook>>,
    /// Held while a batch is written, so the writer and a shutdown never write one twice.
    write_lock: Mutex<()>,
}

/// The queue; cheap to clone. The writer thread ends when [`AuditQueue::shutdown`] is called
/// or every handle is dropped.
#[derive(Clone)]
pub struct AuditQueue {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for AuditQueue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AuditQueue")
            .field("status", &self.status())
            .finish()
    }
}

fn lock(m: &Mutex<Inner>) -> MutexGuard<'_, Inner> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Cuts `s` to at most `max` bytes at a character boundary, marking the cut.
pub fn truncate(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes)", &s[..end], s.len())
}

impl AuditQueue {
    /// Starts the writer thread on `store`, with the default refusal budget.
    pub fn start(store: Store) -> AuditQueue {
        AuditQueue::start_with(store, IMMEDIATE_PER_SOURCE)
    }

    /// Starts the writer thread; `per_source` refusals of one source are written one row each
    /// per interval ([`SOURCES_PER_INTERVAL`] times that in all), the rest counted.
    pub fn start_with(store: Store, per_source: u32) -> AuditQueue {
        let shared = Arc::new(Shared {
            inner: Mutex::new(Inner {
                rows: VecDeque::new(),
                next_seq: 0,
                written_below: 0,
                refusals: Refusals::default(),
                status: QueueStatus::default(),
                stopping: false,
            }),
            work: Condvar::new(),
            done: Condvar::new(),
            store,
            per_source,
            hook: Mutex::new(None),
            write_lock: Mutex::new(()),
        });
        let weak = Arc::downgrade(&shared);
        let spawned = std::thread::Builder::new()
            .name("audit-writer".into())
            .spawn(move || writer_loop(weak));
        if let Err(e) = spawned {
            // Without the thread, entries stay queued; shutdown writes them.
            tracing::error!(error = %e, "cannot start the audit writer thread");
        }
        AuditQueue { shared }
    }

    /// Calls `hook` whenever the writer's status changes (pending count crossing zero, a write
    /// failing or recovering). Health reporting uses it.
    pub fn on_status(&self, hook: impl Fn(&QueueStatus) + Send + Sync + 'static) {
        *self.shared.hook.lock().unwrap_or_else(|p| p.into_inner()) = Some(Box::new(hook));
    }

    pub fn status(&self) -> QueueStatus {
        let inner = lock(&self.shared.inner);
        let mut s = inner.status.clone();
        s.pending = inner.rows.len();
        s
    }

    /// Queues an entry that happened now; returns its ticket. Never blocks on the database.
    pub fn push(&self, entry: &AuditEntry<'_>) -> Ticket {
        self.push_owned(QueuedEntry {
            t_ms: now_ms(),
            actor: entry.actor.clone(),
            action: entry.action.to_string(),
            target: entry.target.map(str::to_string),
            outcome: entry.outcome.to_string(),
            details: entry.details.clone(),
        })
    }

    fn push_owned(&self, entry: QueuedEntry) -> Ticket {
        let mut inner = lock(&self.shared.inner);
        let seq = inner.next_seq;
        inner.next_seq += 1;
        inner.rows.push_back((seq, entry));
        drop(inner);
        self.shared.work.notify_one();
        Ticket {
            shared: self.shared.clone(),
            seq: Some(seq),
        }
    }

    /// Queues a refused call from `source` (an address, or `"unknown"`), bounded as the module
    /// says. The returned ticket has nothing to wait for when the refusal was only counted.
    pub fn refused(
        &self,
        source: &str,
        actor: Actor,
        action: &str,
        outcome: &str,
        message: Option<&str>,
    ) -> Ticket {
        let now = now_ms();
        let action = truncate(action, MAX_ACTION_BYTES);
        let mut inner = lock(&self.shared.inner);
        let r = &mut inner.refusals;
        if r.started.is_none() {
            r.started = Some(Instant::now());
        }
        let from_source = r.per_source.entry(source.to_string()).or_default();
        let per_source = self.shared.per_source;
        if *from_source < per_source
            && r.immediate < per_source.saturating_mul(SOURCES_PER_INTERVAL)
        {
            *from_source += 1;
            r.immediate += 1;
            drop(inner);
            let mut details = json!({"source": source});
            if let Some(m) = message {
                details["message"] = Value::String(truncate(m, MAX_MESSAGE_BYTES));
            }
            return self.push_owned(QueuedEntry {
                t_ms: now,
                actor,
                action,
                target: None,
                outcome: outcome.to_string(),
                details,
            });
        }
        let mut key = (
            source.to_string(),
            actor.name,
            actor.role,
            outcome.to_string(),
            action,
        );
        if !r.counted.contains_key(&key) && r.counted.len() >= SUMMARY_KEYS {
            // Folded: one key per caller and outcome, whatever the source and action.
            key.0 = "(various)".into();
            key.4 = "(various)".into();
        }
        let slot = r.counted.entry(key).or_insert((0, now, now));
        slot.0 += 1;
        slot.2 = now;
        Ticket {
            shared: self.shared.clone(),
            seq: None,
        }
    }

    /// Writes every queued entry (summaries of counted refusals too) and stops the writer;
    /// waits at most `timeout` for the database. Returns how many entries could not be written
    /// (logged with their content, so they are not lost silently).
    pub fn shutdown(&self, timeout: Duration) -> usize {
        {
            let mut inner = lock(&self.shared.inner);
            let summaries = take_summaries(&mut inner.refusals);
            for s in summaries {
                let seq = inner.next_seq;
                inner.next_seq += 1;
                inner.rows.push_back((seq, s));
            }
            inner.stopping = true;
        }
        self.shared.work.notify_all();
        let deadline = Instant::now() + timeout;
        let mut inner = lock(&self.shared.inner);
        while !inner.rows.is_empty() && Instant::now() < deadline {
            inner = self
                .shared
                .done
                .wait_timeout(inner, Duration::from_millis(50))
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
            if !inner.rows.is_empty() {
                // The writer may be gone (its thread could not start): write here.
                drop(inner);
                write_batch(&self.shared);
                inner = lock(&self.shared.inner);
            }
        }
        for (_, e) in &inner.rows {
            tracing::error!(actor = %e.actor.name, action = %e.action, outcome = %e.outcome,
                details = %e.details, t_ms = e.t_ms, "audit entry not written at shutdown");
        }
        inner.rows.len()
    }
}

/// A queued entry; [`Ticket::written`] waits until it is in the database.
pub struct Ticket {
    shared: Arc<Shared>,
    seq: Option<u64>,
}

impl Ticket {
    /// Waits (on the blocking pool) at most `timeout` for the entry to be written; `true` when
    /// it was (or there was nothing to write). Callers on a stop path never wait.
    pub async fn written(self, timeout: Duration) -> bool {
        let Some(seq) = self.seq else {
            return true;
        };
        let shared = self.shared;
        tokio::task::spawn_blocking(move || {
            let deadline = Instant::now() + timeout;
            let mut inner = lock(&shared.inner);
            while inner.written_below <= seq {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() || inner.status.failing.is_some() {
                    return false;
                }
                inner = shared
                    .done
                    .wait_timeout(inner, left.min(Duration::from_millis(50)))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
            }
            true
        })
        .await
        .unwrap_or(false)
    }
}

fn take_summaries(r: &mut Refusals) -> Vec<QueuedEntry> {
    let counted = std::mem::take(&mut r.counted);
    r.per_source.clear();
    r.immediate = 0;
    r.started = None;
    counted
        .into_iter()
        .map(
            |((source, name, role, outcome, action), (n, first, last))| QueuedEntry {
                t_ms: last,
                actor: Actor { name, role },
                action,
                target: None,
                outcome,
                details: json!({"source": source, "repeated": n, "first_ms": first, "last_ms": last,
                    "note": format!("refused {n} more time(s) like this within {} s, counted", REFUSAL_INTERVAL.as_secs())}),
            },
        )
        .collect()
}

fn writer_loop(weak: std::sync::Weak<Shared>) {
    let mut backoff = Duration::from_millis(100);
    loop {
        let Some(shared) = weak.upgrade() else {
            return;
        };
        {
            let mut inner = lock(&shared.inner);
            let due = inner
                .refusals
                .started
                .is_some_and(|t| t.elapsed() >= REFUSAL_INTERVAL);
            if due {
                for s in take_summaries(&mut inner.refusals) {
                    let seq = inner.next_seq;
                    inner.next_seq += 1;
                    inner.rows.push_back((seq, s));
                }
            }
            if inner.rows.is_empty() {
                if inner.stopping {
                    return;
                }
                // Short waits, so a dropped queue (tests start many servers) ends the thread.
                let _ = shared.work.wait_timeout(inner, Duration::from_millis(250));
                continue;
            }
        }
        if write_batch(&shared) {
            backoff = Duration::from_millis(100);
        } else {
            drop(shared);
            std::thread::sleep(backoff);
            backoff = (backoff * 2).min(Duration::from_secs(2));
        }
    }
}

/// Writes the oldest entries in one transaction; `false` when the database refused.
fn write_batch(shared: &Shared) -> bool {
    let _writing = shared.write_lock.lock().unwrap_or_else(|p| p.into_inner());
    let batch: Vec<(u64, QueuedEntry)> = {
        let inner = lock(&shared.inner);
        inner.rows.iter().take(BATCH).cloned().collect()
    };
    if batch.is_empty() {
        return true;
    }
    let result = shared.store.with_conn(|c| {
        let tx = rusqlite::Transaction::new_unchecked(c, rusqlite::TransactionBehavior::Immediate)?;
        for (_, e) in &batch {
            audit::record_at(
                &tx,
                &AuditEntry {
                    actor: &e.actor,
                    action: &e.action,
                    target: e.target.as_deref(),
                    outcome: &e.outcome,
                    details: e.details.clone(),
                },
                e.t_ms,
            )?;
        }
        tx.commit().map_err(StoreError::from)
    });
    let mut inner = lock(&shared.inner);
    let changed;
    match result {
        Ok(()) => {
            let last = batch.last().map(|(s, _)| *s).unwrap_or(0);
            while inner.rows.front().is_some_and(|(s, _)| *s <= last) {
                inner.rows.pop_front();
            }
            inner.written_below = last + 1;
            inner.status.written += batch.len() as u64;
            changed = inner.status.failing.take().is_some() || inner.rows.is_empty();
            if changed {
                tracing::info!("audit entries are written again");
            }
        }
        Err(e) => {
            let first = inner.status.failing.is_none();
            if first {
                tracing::error!(error = %e, pending = inner.rows.len(),
                    "cannot write the audit log; entries are kept in memory and retried");
                inner.status.failing = Some((now_ms(), e.to_string()));
            }
            changed = first;
        }
    }
    let mut status = inner.status.clone();
    status.pending = inner.rows.len();
    let ok = status.failing.is_none();
    drop(inner);
    shared.done.notify_all();
    if changed
        && let Some(hook) = shared
            .hook
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
    {
        hook(&status);
    }
    ok
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry<'a>(actor: &'a Actor, action: &'a str) -> AuditEntry<'a> {
        AuditEntry {
            actor,
            action,
            target: None,
            outcome: "ok",
            details: json!({}),
        }
    }

    #[test]
    fn truncation_keeps_char_boundaries_and_says_how_long() {
        let s = "é".repeat(300);
        let t = truncate(&s, 5);
        assert!(t.starts_with("éé") && t.ends_with("(600 bytes)"), "{t}");
        assert_eq!(truncate("short", 10), "short");
    }

    #[tokio::test]
    async fn entries_are_written_in_order_and_kept_while_the_database_refuses() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("q.db");
        let store = Store::open(&path).unwrap();
        let queue = AuditQueue::start(store.clone());
        let a = Actor::system();
        assert!(
            queue
                .push(&entry(&a, "one"))
                .written(Duration::from_secs(5))
                .await
        );
        // Another connection holds the write lock: entries wait in memory, nothing blocks.
        let other = rusqlite::Connection::open(&path).unwrap();
        other.execute_batch("BEGIN IMMEDIATE;").unwrap();
        let started = Instant::now();
        let _t2 = queue.push(&entry(&a, "two"));
        let _t3 = queue.push(&entry(&a, "three"));
        assert!(started.elapsed() < Duration::from_millis(50));
        std::thread::sleep(Duration::from_millis(300));
        assert!(queue.status().pending >= 2);
        other.execute_batch("COMMIT;").unwrap();
        let t4 = queue.push(&entry(&a, "four"));
        assert!(t4.written(Duration::from_secs(15)).await);
        let actions: Vec<String> = store
            .with_conn(|c| {
                let mut s = c.prepare("SELECT action FROM audit_log ORDER BY id")?;
                let r = s.query_map([], |r| r.get(0))?;
                Ok(r.collect::<Result<Vec<String>, _>>()?)
            })
            .unwrap();
        assert_eq!(actions, ["one", "two", "three", "four"]);
        assert_eq!(queue.shutdown(Duration::from_secs(1)), 0);
    }

    #[tokio::test]
    async fn refusals_beyond_the_budget_are_counted_not_written() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("q.db")).unwrap();
        let queue = AuditQueue::start(store.clone());
        let anon = Actor {
            name: "anonymous".into(),
            role: None,
        };
        let long = format!("GET /{}", "x".repeat(8000));
        for _ in 0..1000 {
            queue.refused("10.0.0.1", anon.clone(), &long, "401 no token", None);
        }
        assert_eq!(queue.shutdown(Duration::from_secs(10)), 0);
        let rows = store
            .with_conn(|c| {
                audit::query(
                    c,
                    &audit::AuditQuery {
                        limit: 10_000,
                        ..Default::default()
                    },
                )
            })
            .unwrap();
        assert_eq!(rows.len(), IMMEDIATE_PER_SOURCE as usize + 1);
        let summary = rows.last().unwrap();
        assert_eq!(
            summary.details["repeated"],
            1000 - IMMEDIATE_PER_SOURCE as u64
        );
        assert!(rows.iter().all(|r| r.action.len() < MAX_ACTION_BYTES + 32));
    }
}
