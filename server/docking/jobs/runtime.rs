//! The cell's controls over its jobs ([`JobControl`]) and the [`Runtime`]'s methods on them:
//! queueing, the running job, cancel and abort, the e-stop latch, operator prompts, and the
//! active camera calibration.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::mpsc;

use crate::docking::Runtime;
use crate::docking::procedure::{CameraCalibration, SceneCache};
use crate::protocol::{Estop, Event};
use crate::store::{Store, calibrations};

/// What the runner keeps between jobs, for the cell to control them with: the queue, the job
/// running now and its cancel flag, the e-stop latch, an abort's reason, the collision scenes and
/// the open prompts.
pub struct JobControl {
    pub(super) tx: mpsc::UnboundedSender<i64>,
    pub(super) rx: Mutex<Option<mpsc::UnboundedReceiver<i64>>>,
    pub(super) current: Mutex<Option<(i64, Arc<AtomicBool>)>>,
    /// Who pressed e-stop, while it is latched.
    pub(super) estop: Mutex<Option<String>>,
    /// Why the running job was aborted ([`Runtime::abort`]), with its id.
    pub(super) abort: Mutex<Option<(i64, String)>>,
    /// The collision scene of the model's version, shared by every job's procedure.
    pub(super) scenes: Arc<SceneCache>,
    /// Open operator prompts: job id → where the answer goes.
    pub(super) prompts: Mutex<HashMap<i64, std::sync::mpsc::Sender<(bool, String)>>>,
}

impl JobControl {
    pub fn new() -> JobControl {
        let (tx, rx) = mpsc::unbounded_channel();
        JobControl {
            tx,
            rx: Mutex::new(Some(rx)),
            current: Mutex::new(None),
            estop: Mutex::new(None),
            abort: Mutex::new(None),
            scenes: Arc::new(SceneCache::default()),
            prompts: Mutex::new(HashMap::new()),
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

    /// The id of the job running now.
    pub fn current_job(&self) -> Option<i64> {
        lock(&self.jobs.current).as_ref().map(|(id, _)| *id)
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

    /// Asks a job to stop: a queued job is cancelled when its turn comes, a running one stops
    /// the arm at the next control step. Returns whether the job was running.
    pub fn cancel(&self, id: i64) -> bool {
        if let Some((running, flag)) = lock(&self.jobs.current).as_ref()
            && *running == id
        {
            flag.store(true, Ordering::SeqCst);
            self.hardware.arm.stop();
            return true;
        }
        false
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
    /// whether it was running. The API's control lease uses it when motion loses its operator.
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
