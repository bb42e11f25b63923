//! The cell's controls over its jobs ([`JobControl`]) and the [`Runtime`]'s methods on them:
//! queueing, the running job, cancel and abort, the e-stop latch, operator prompts, and the
//! active camera calibration.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::mpsc;

use crate::docking::Runtime;
use crate::docking::lease::moves_arm;
use crate::docking::procedure::{CameraCalibration, SceneCache};
use crate::protocol::JobState;
use crate::protocol::{Estop, Event};
use crate::store::jobs::JobRow;
use crate::store::{Store, StoreError, calibrations, jobs};

/// What the runner keeps between jobs, for the cell to control them with: the queue, the job
/// running now and its cancel flag, the e-stop latch, an abort's reason, the collision scenes and
/// the open prompts.
pub struct JobControl {
    pub(super) tx: mpsc::UnboundedSender<i64>,
    pub(super) rx: Mutex<Option<mpsc::UnboundedReceiver<i64>>>,
    pub(super) current: Mutex<Option<(i64, Arc<AtomicBool>)>>,
    /// The last job the runner ended, and when: what was running at a moment just past.
    pub(super) last_ended: Mutex<Option<(i64, std::time::Instant)>>,
    /// Who pressed e-stop, while it is latched.
    pub(super) estop: Mutex<Option<String>>,
    /// Why the running job was aborted ([`Runtime::abort`]), with its id.
    pub(super) abort: Mutex<Option<(i64, String)>>,
    /// The collision scene of the model's version, shared by every job's procedure.
    pub(super) scenes: Arc<SceneCache>,
    /// Open operator prompts: job id → where the answer goes.
    pub(super) prompts: Mutex<HashMap<i64, std::sync::mpsc::Sender<(bool, String)>>>,
    /// Jobs withdrawn from the runner while their cancellation is written
    /// ([`Runtime::withdraw`]): the runner does not begin them. Locked after `current`.
    pub(super) withdrawn: Mutex<HashSet<i64>>,
}

/// How [`Runtime::withdraw`] stops a job the runner has begun.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JobStop {
    /// A cancel: the job ends `cancelled`.
    Cancel,
    /// An abort with its reason (the control lease lost): the job ends `failed`.
    Abort(String),
}

/// What [`Runtime::withdraw`] did.
#[derive(Debug)]
pub enum Withdrawal<'a> {
    /// The runner has begun the job: it is stopping (the arm at once) and the runner ends it.
    Stopping,
    /// The runner has not begun it and will not while the guard lives: the caller writes its
    /// cancellation (a job queued or waiting) or finds it ended, then drops the guard.
    HeldBack(HeldBack<'a>),
}

/// What [`Runtime::cancel_job`] did.
#[derive(Debug)]
pub enum Cancelled {
    /// It had not started (it `was` queued or waiting): it is cancelled, and announced.
    Done { was: JobState },
    /// It runs (it `was` as read when asked): the arm stops at the next control step and the
    /// runner ends it `cancelled`.
    Requested { was: JobState },
}

/// Why [`Runtime::cancel_job`] did nothing.
#[derive(Debug, thiserror::Error)]
pub enum CancelRefusal {
    #[error("job {0} does not exist")]
    NoSuchJob(i64),
    #[error("job {id} is already {state}")]
    Ended { id: i64, state: JobState },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Keeps a job withdrawn from the runner until dropped.
pub struct HeldBack<'a> {
    control: &'a JobControl,
    id: i64,
}

impl std::fmt::Debug for HeldBack<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HeldBack").field("id", &self.id).finish()
    }
}

impl Drop for HeldBack<'_> {
    fn drop(&mut self) {
        lock(&self.control.withdrawn).remove(&self.id);
    }
}

impl JobControl {
    pub fn new() -> JobControl {
        let (tx, rx) = mpsc::unbounded_channel();
        JobControl {
            tx,
            rx: Mutex::new(Some(rx)),
            current: Mutex::new(None),
            last_ended: Mutex::new(None),
            estop: Mutex::new(None),
            abort: Mutex::new(None),
            scenes: Arc::new(SceneCache::default()),
            prompts: Mutex::new(HashMap::new()),
            withdrawn: Mutex::new(HashSet::new()),
        }
    }
}

impl Default for JobControl {
    fn default() -> Self {
        JobControl::new()
    }
}

pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Runtime {
    /// Queues a stored job.
    pub fn enqueue(&self, id: i64) {
        let _ = self.jobs.tx.send(id);
    }

    /// Hands a job stored `queued` to the runner, under the control lease when it moves the
    /// arm (call with the lease's gate held, after the lease was claimed for it).
    pub fn queue_job(&self, job: &JobRow) {
        if moves_arm(&job.kind) {
            self.lease.lock().add_job(job.id);
        }
        self.enqueue(job.id);
    }

    /// Announces a scheduler's job stored waiting for an operator to accept it.
    pub fn job_waiting(&self, job: &JobRow, message: &str) {
        self.publish_job_row(job, "submitted", Some(message));
    }

    /// Queues a scheduler's job an operator accepted ([`Runtime::queue_job`]) and announces it.
    pub fn job_accepted(&self, job: &JobRow, by: &str) {
        self.queue_job(job);
        self.publish_job_row(job, "accepted", Some(&format!("accepted by {by}")));
    }

    /// Cancels job `id` for `who`: one not started is cancelled now (in one statement, while
    /// it is withdrawn from the runner, so that it cannot start in between); one the runner has
    /// begun stops the arm at the next control step. Any scheduler or operator may cancel,
    /// lease or not: stopping is always safe.
    pub async fn cancel_job(
        &self,
        store: &Store,
        id: i64,
        who: &str,
    ) -> Result<Cancelled, CancelRefusal> {
        let Some(job) = store.call(move |c| jobs::get(c, id)).await? else {
            return Err(CancelRefusal::NoSuchJob(id));
        };
        let why = format!("cancelled by {who} before it started");
        let done = match self.withdraw(id, JobStop::Cancel) {
            Withdrawal::Stopping => return Ok(Cancelled::Requested { was: job.state }),
            Withdrawal::HeldBack(_held) => {
                store
                    .call(move |c| jobs::cancel_unstarted(c, id, &why))
                    .await?
            }
        };
        match done {
            Some(done) => {
                self.publish_job_row(&done, "finished", done.reason.as_deref());
                Ok(Cancelled::Done { was: job.state })
            }
            // Not queued or waiting, and not the runner's: it has ended.
            None => {
                let now = store.call(move |c| jobs::get(c, id)).await?;
                Err(CancelRefusal::Ended {
                    id,
                    state: now.map_or(job.state, |j| j.state),
                })
            }
        }
    }

    /// The id of the job running now.
    pub fn current_job(&self) -> Option<i64> {
        lock(&self.jobs.current).as_ref().map(|(id, _)| *id)
    }

    /// The id of the job that was running at `at` (a moment just past): the one running now,
    /// or the last one, if it ended after `at`.
    pub fn job_running_at(&self, at: std::time::Instant) -> Option<i64> {
        self.current_job().or_else(|| {
            lock(&self.jobs.last_ended)
                .filter(|(_, ended)| *ended >= at)
                .map(|(id, _)| id)
        })
    }

    /// Who latched the e-stop, if it is latched.
    pub fn estopped_by(&self) -> Option<String> {
        lock(&self.jobs.estop).clone()
    }

    /// E-stop: the arm stops now, the running job fails with the reason, and the latch holds
    /// until [`Runtime::reset_estop`].
    pub fn estop(&self, who: &str) {
        *lock(&self.jobs.estop) = Some(who.to_string());
        self.hardware.arm.stop();
        self.hub.publish(Event::Estop(Estop {
            latched: true,
            by: who.to_string(),
        }));
    }

    /// Clears the e-stop latch so that motion is accepted again.
    pub fn reset_estop(&self, who: &str) -> bool {
        let was = lock(&self.jobs.estop).take().is_some();
        self.hardware.arm.reset_stop();
        self.hub.publish(Event::Estop(Estop {
            latched: false,
            by: who.to_string(),
        }));
        was
    }

    /// Opens a prompt for a job; the answer arrives on the receiver.
    pub fn open_prompt(&self, id: i64) -> std::sync::mpsc::Receiver<(bool, String)> {
        let (tx, rx) = std::sync::mpsc::channel();
        lock(&self.jobs.prompts).insert(id, tx);
        rx
    }

    /// Closes a job's prompt.
    pub fn close_prompt(&self, id: i64) {
        lock(&self.jobs.prompts).remove(&id);
    }

    /// Answers a job's open prompt as `who`; `false` when the job has none.
    pub fn answer_prompt(&self, id: i64, accept: bool, who: &str) -> bool {
        match lock(&self.jobs.prompts).remove(&id) {
            Some(tx) => tx.send((accept, who.to_string())).is_ok(),
            None => false,
        }
    }

    /// Stops job `id` if it is the one running and fails it with `reason`: like a cancel (the
    /// arm stops at the next control step, no latch), but the job ends `failed`. Returns
    /// whether it was running.
    pub fn abort(&self, id: i64, reason: String) -> bool {
        let current = lock(&self.jobs.current);
        if let Some((running, flag)) = current.as_ref()
            && *running == id
        {
            *lock(&self.jobs.abort) = Some((id, reason));
            flag.store(true, Ordering::SeqCst);
            self.hardware.arm.stop();
            return true;
        }
        false
    }

    /// Stops job `id` if the runner has begun it (its cancel flag raised, the arm stopped at
    /// the next control step; an abort also records its reason), or withdraws it from the runner while the caller writes its cancellation: with
    /// the runner's `begin` under the same lock, there is no moment in which a job
    /// is neither, so the caller never waits on the runner and a cancelled job never starts.
    pub fn withdraw(&self, id: i64, stop: JobStop) -> Withdrawal<'_> {
        let current = lock(&self.jobs.current);
        if let Some((running, flag)) = current.as_ref()
            && *running == id
        {
            if let JobStop::Abort(reason) = stop {
                *lock(&self.jobs.abort) = Some((id, reason));
            }
            flag.store(true, Ordering::SeqCst);
            self.hardware.arm.stop();
            return Withdrawal::Stopping;
        }
        lock(&self.jobs.withdrawn).insert(id);
        Withdrawal::HeldBack(HeldBack {
            control: &self.jobs,
            id,
        })
    }

    /// Makes job `id` the runner's current one, with its cancel flag, unless it is withdrawn
    /// ([`Runtime::withdraw`]); the runner calls it before it reads the job.
    pub(super) fn begin(&self, id: i64, cancel: Arc<AtomicBool>) -> bool {
        let mut current = lock(&self.jobs.current);
        if lock(&self.jobs.withdrawn).contains(&id) {
            return false;
        }
        *current = Some((id, cancel));
        true
    }

    /// The abort reason recorded for job `id`, taken.
    pub(super) fn take_abort(&self, id: i64) -> Option<String> {
        let mut abort = lock(&self.jobs.abort);
        match abort.take() {
            Some((job, reason)) if job == id => Some(reason),
            other => {
                *abort = other;
                None
            }
        }
    }

    /// The active camera calibration (the scenario's nominal camera before any).
    pub fn camera(&self) -> CameraCalibration {
        self.camera
            .read()
            .map(|c| c.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }

    /// Switches the cell to a calibration.
    pub fn set_camera(&self, camera: CameraCalibration) {
        *self.camera.write().unwrap_or_else(|p| p.into_inner()) = camera;
    }

    /// Loads the active calibration from the store (the nominal camera when there is none).
    pub fn restore_camera(&self, store: &Store) -> Result<Option<i64>, crate::store::StoreError> {
        let Some(row) = store.with_conn(calibrations::active)? else {
            return Ok(None);
        };
        match CameraCalibration::from_stored(row.id, &row.params) {
            Some(c) => {
                self.set_camera(c);
                Ok(Some(row.id))
            }
            None => {
                tracing::warn!(
                    id = row.id,
                    "the active calibration does not read back; using the nominal camera"
                );
                Ok(None)
            }
        }
    }
}
