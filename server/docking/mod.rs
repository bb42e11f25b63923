//! The running cell: the scenario, the arm model, the hardware behind the driver traits, the
//! current tubesheet model, and the tasks that publish what the hardware reports to the hub.
//! The one place that owns these tasks and channels (docking procedures will run here).
//! The procedures' sans-I/O cores live in submodules: [`ranging`] (range sensing, report §6.1).
//! Degraded operation: [`health`] (named reasons, the motion policy, the free-space watcher)
//! and [`journal`] (job writes the database refused, kept in order and reconciled).

pub mod devices;
pub mod health;
pub mod job_io;
pub mod jobs;
pub mod journal;
pub mod lease;
pub mod procedure;
pub mod ranging;

use std::sync::{Arc, Mutex, RwLock};

use crate::drivers::Hardware;
use crate::engine::geometry::TubesheetModel;
use crate::hub::Hub;
use crate::protocol::scene::{Scene, TruthOverlay};
use crate::protocol::{Event, JobEvent, JobState, JointState, Snapshot};
use crate::setup::Cell;

/// The cell as the server runs it.
pub struct Runtime {
    pub cell: Cell,
    pub hardware: Hardware,
    pub hub: Hub,
    pub model: RwLock<TubesheetModel>,
    /// The simulator's truth, when the hardware is simulated (for the viewer's overlay): a
    /// plain value the simulator built at start-up.
    pub truth: Option<TruthOverlay>,
    /// The job queue, the job running now, the e-stop latch, the collision scene cache.
    pub jobs: jobs::JobControl,
    /// The active camera calibration.
    pub camera: RwLock<procedure::CameraCalibration>,
    /// Why the server is degraded, if it is (`health::Health::set` / `clear`).
    pub health: health::Health,
    /// Every job write, in order; the ones the database refused are kept until it takes them.
    pub journal: Arc<journal::JobJournal>,
    /// The latest `job_event` of a job that has not ended (the snapshot's `job`).
    active_job: Mutex<Option<JobEvent>>,
    /// The control lease: who may command motion, and the jobs queued or running under it.
    pub lease: Arc<lease::Lease>,
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime")
            .field("hardware", &self.hardware.kind)
            .finish()
    }
}

impl Runtime {
    pub fn new(
        cell: Cell,
        hardware: Hardware,
        hub: Hub,
        truth: Option<TruthOverlay>,
        lease_timeout: std::time::Duration,
    ) -> Arc<Runtime> {
        let model = cell.scenario.nominal_model();
        let camera = procedure::CameraCalibration::nominal(&cell.scenario);
        let health = health::Health::new();
        Arc::new(Runtime {
            cell,
            hardware,
            hub,
            model: RwLock::new(model),
            truth,
            jobs: jobs::JobControl::new(),
            camera: RwLock::new(camera),
            journal: Arc::new(journal::JobJournal::new(health.clone())),
            health,
            active_job: Mutex::new(None),
            lease: Arc::new(lease::Lease::new(lease_timeout)),
        })
    }

    /// Loads the newest stored model version, or stores the nominal model as version 1 on a
    /// new database, so that every version the server works with is in `model_versions`.
    pub fn restore_or_persist_model(
        &self,
        store: &crate::store::Store,
    ) -> Result<u64, crate::store::StoreError> {
        use crate::engine::geometry::TubesheetModel;
        use crate::engine::geometry::tubesheet::ModelChange;
        use crate::store::models;
        let scenario = &self.cell.scenario;
        let sigma = scenario.prior_hole_sigma_m;
        let restored = store.with_conn(|c| match models::latest(c)? {
            Some(v) => models::load(c, v),
            None => {
                let nominal = scenario.nominal_model();
                models::insert(c, &nominal, &ModelChange::Nominal, sigma)?;
                Ok(None)
            }
        })?;
        let mut model = self.model.write().unwrap_or_else(|p| p.into_inner());
        if let Some(snapshot) = restored {
            *model = TubesheetModel::from_snapshot(
                scenario.grid.clone(),
                scenario.placement.clone(),
                &snapshot,
            );
            tracing::info!(version = model.version, "restored the tubesheet model");
        }
        Ok(model.version)
    }

    /// The current model (a cheap clone: the hole table is shared).
    pub fn model(&self) -> TubesheetModel {
        self.model
            .read()
            .map(|m| m.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }

    /// The viewer's scene document for the current model and joints.
    pub fn scene(&self) -> Scene {
        let joints = self.hardware.arm.state().joints;
        Scene::of(
            &self.cell.scenario,
            &self.cell.arm,
            &self.model(),
            &joints,
            self.truth.as_ref(),
        )
    }

    /// The stream's first message to a new client.
    pub fn snapshot(&self) -> Event {
        let state = self.hardware.arm.state();
        let job = self
            .active_job
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        Event::Snapshot(Box::new(Snapshot {
            scene: self.scene(),
            joints_rad: state.joints.to_vec(),
            t_s: state.t_s,
            job,
        }))
    }

    /// Publishes a change of a job (every `job_event` goes through here), keeping the latest
    /// of a job that has not ended for the snapshot.
    pub fn publish_job_event(&self, event: JobEvent) {
        {
            let mut active = self.active_job.lock().unwrap_or_else(|p| p.into_inner());
            if !event.state.is_final() {
                *active = Some(event.clone());
            } else if active.as_ref().is_some_and(|a| a.job_id == event.job_id) {
                *active = None;
            }
        }
        // Every job's end passes here (the runner's and a cancellation before it ran): the
        // lease forgets the job.
        if event.state.is_final() {
            self.lease.job_finished(event.job_id);
        }
        self.hub.publish(Event::JobEvent(event));
    }

    /// Publishes a job's change that the API made (submitted, accepted, cancelled before it
    /// ran) as the runner publishes its own.
    pub fn publish_job_row(
        &self,
        job: &crate::store::jobs::JobRow,
        phase: &str,
        message: Option<&str>,
    ) {
        let progress = match job.state {
            JobState::Queued | JobState::WaitingForOperator => 0.0,
            _ => 1.0,
        };
        self.publish_job_event(JobEvent {
            job_id: job.id,
            kind: job.kind.clone(),
            state: job.state,
            phase: phase.to_string(),
            message: message.unwrap_or("").to_string(),
            progress: Some(progress),
            prompt: None,
            data: serde_json::json!({}),
        });
    }

    /// Publishes every joint state the arm reports, until the arm's channel closes.
    pub fn spawn_joint_publisher(self: &Arc<Self>) -> tokio::task::JoinHandle<()> {
        let me = self.clone();
        tokio::spawn(async move {
            let mut rx = me.hardware.arm.subscribe();
            while rx.changed().await.is_ok() {
                let s = *rx.borrow_and_update();
                me.hub.publish(Event::JointState(JointState {
                    t_s: s.t_s,
                    joints_rad: s.joints.to_vec(),
                    moving: s.moving,
                }));
            }
        })
    }
}
