//! The job runner: jobs are persisted (`jobs`, `job_events`), queued, and run one at a time
//! (every job kind here moves the arm). Each step is an event, written to the store and
//! published on the hub at once. Cancel stops the arm at the next control step (the moves
//! here have no pegs in holes, so anywhere on the path is a safe point); e-stop stops it now,
//! fails the running job, and latches until an operator resets it.
//!
//! Job kinds (params are validated at submission, so nothing half-applied is ever queued):
//! - `move`: a guarded move to joint angles — `{"joints_deg":[6]}` or `{"joints_rad":[6]}`.
//!   The path is timed within the arm's limits, checked for collision in the model
//!   (continuous check, the report's "run the proposed motion in kinematic simulation"), the
//!   verdict is published as a `trajectory` message, and only a free path is executed.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::Deserialize;
use serde_json::{Value, json};
use tokio::sync::mpsc;

use super::Runtime;
use crate::drivers::MotionOutcome;
use crate::engine::collision::{CollisionScene, DEFAULT_TOLERANCE_M, TrajectoryCheck};
use crate::engine::geometry::HoleId;
use crate::engine::geometry::frames::rot_z;
use crate::engine::geometry::poses::plate_for_site;
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::protocol::{self, Estop, Event, JobEvent, Trajectory};
use crate::store::{Store, calibrations, jobs};

use super::job_io::JobIo;
use super::journal::{JobWrite, Written};
use super::procedure::{CalibrationReport, CameraCalibration, Failure, Procedure, Stop};
use std::collections::HashMap;

/// The kinds this runner knows.
pub const KINDS: &[&str] = &["move", "autodock", "dock", "undock", "calibrate"];

/// A validated job.
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    Move { joints_rad: Joints },
    Autodock { site: [HoleId; 4] },
    Dock { site: [HoleId; 4] },
    Undock,
    Calibrate { auto_accept: bool },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SiteParams {
    /// Four holes `[row, col]`, peg 1..4.
    site: Option<Vec<[u16; 2]>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrateParams {
    #[serde(default)]
    auto_accept: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}

/// A docking site from the params, or the scenario's default: four holes on the sheet whose
/// nominal centres the plate's pegs fit within 1 mm.
fn site_from(runtime: &Runtime, params: &Value) -> Result<[HoleId; 4], String> {
    let p: SiteParams = if params.is_null() {
        SiteParams { site: None }
    } else {
        serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?
    };
    let s = &runtime.cell.scenario;
    let Some(v) = p.site else {
        return Ok(s.docking.site);
    };
    if v.len() != 4 {
        return Err(format!(
            "params.site: needs 4 holes [row, col], got {}",
            v.len()
        ));
    }
    let site = [
        HoleId::new(v[0][0], v[0][1]),
        HoleId::new(v[1][0], v[1][1]),
        HoleId::new(v[2][0], v[2][1]),
        HoleId::new(v[3][0], v[3][1]),
    ];
    for (i, h) in site.iter().enumerate() {
        if !s.grid.contains(*h) {
            return Err(format!("params.site[{i}]: {h} is not on the sheet"));
        }
    }
    let nominal = s.nominal_model();
    let ee = &s.end_effector;
    let (x, y, yaw) =
        plate_for_site(&nominal, ee, &site).ok_or("params.site: a hole is not on the sheet")?;
    for (i, h) in site.iter().enumerate() {
        let peg = ee.pegs[i];
        let r = rot_z(yaw) * nalgebra::Vector3::new(peg.x, peg.y, 0.0);
        let c = nominal
            .hole_center_in_tubesheet(*h)
            .ok_or("params.site: hole")?;
        let miss = ((x + r.x - c.x).powi(2) + (y + r.y - c.y).powi(2)).sqrt();
        if miss > 1e-3 {
            return Err(format!(
                "params.site: the holes do not match the pegs' pattern (peg {} misses {h} by {:.1} mm)",
                i + 1,
                miss * 1e3
            ));
        }
    }
    Ok(site)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MoveParams {
    joints_deg: Option<Vec<f64>>,
    joints_rad: Option<Vec<f64>>,
}

/// Checks a submission: the kind is known and its params are complete and in range. The error
/// names the field.
pub fn validate(runtime: &Runtime, kind: &str, params: &Value) -> Result<JobSpec, String> {
    match kind {
        "move" => {
            let p: MoveParams =
                serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?;
            let (values, field, to_rad) = match (&p.joints_deg, &p.joints_rad) {
                (Some(v), None) => (v, "params.joints_deg", true),
                (None, Some(v)) => (v, "params.joints_rad", false),
                _ => {
                    return Err(
                        "params: give exactly one of joints_deg or joints_rad (6 values)".into(),
                    );
                }
            };
            if values.len() != 6 {
                return Err(format!("{field}: needs 6 values, got {}", values.len()));
            }
            let mut q = [0.0; 6];
            for (j, joint) in runtime.cell.arm.joints().iter().enumerate() {
                let v = values[j];
                if !v.is_finite() {
                    return Err(format!("{field}[{j}] ({}) is not a number", joint.name));
                }
                q[j] = if to_rad { v.to_radians() } else { v };
                if q[j] < joint.lower_rad || q[j] > joint.upper_rad {
                    return Err(format!(
                        "{field}[{j}]: {} = {v} is past its limits {:.1}..{:.1} deg",
                        joint.name,
                        joint.lower_rad.to_degrees(),
                        joint.upper_rad.to_degrees()
                    ));
                }
            }
            Ok(JobSpec::Move { joints_rad: q })
        }
        "autodock" => Ok(JobSpec::Autodock {
            site: site_from(runtime, params)?,
        }),
        "dock" => Ok(JobSpec::Dock {
            site: site_from(runtime, params)?,
        }),
        "undock" => {
            if !params.is_null() {
                serde_json::from_value::<NoParams>(params.clone())
                    .map_err(|e| format!("params: {e}"))?;
            }
            Ok(JobSpec::Undock)
        }
        "calibrate" => {
            let p: CalibrateParams = if params.is_null() {
                CalibrateParams { auto_accept: false }
            } else {
                serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?
            };
            Ok(JobSpec::Calibrate {
                auto_accept: p.auto_accept,
            })
        }
        other => Err(format!(
            "kind: unknown job kind {other:?} (known: {})",
            KINDS.join(", ")
        )),
    }
}

/// What the runner keeps between jobs.
pub struct JobState {
    tx: mpsc::UnboundedSender<i64>,
    rx: Mutex<Option<mpsc::UnboundedReceiver<i64>>>,
    current: Mutex<Option<(i64, Arc<AtomicBool>)>>,
    /// Who pressed e-stop, while it is latched.
    estop: Mutex<Option<String>>,
    /// Why the running job was aborted ([`Runtime::abort`]), with its id.
    abort: Mutex<Option<(i64, String)>>,
    scene: Mutex<Option<(u64, Arc<CollisionScene>)>>,
    /// Open operator prompts: job id → where the answer goes.
    prompts: Mutex<HashMap<i64, std::sync::mpsc::Sender<(bool, String)>>>,
}

impl JobState {
    pub fn new() -> JobState {
        let (tx, rx) = mpsc::unbounded_channel();
        JobState {
            tx,
            rx: Mutex::new(Some(rx)),
            current: Mutex::new(None),
            estop: Mutex::new(None),
            abort: Mutex::new(None),
            scene: Mutex::new(None),
            prompts: Mutex::new(HashMap::new()),
        }
    }
}

impl Default for JobState {
    fn default() -> Self {
        JobState::new()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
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
    fn take_abort(&self, id: i64) -> Option<String> {
        let mut abort = lock(&self.jobs.abort);
        match abort.take() {
            Some((job, reason)) if job == id => Some(reason),
            other => {
                *abort = other;
                None
            }
        }
    }

    /// The collision scene of the current model version (built once per version).
    pub fn collision_scene(&self) -> Arc<CollisionScene> {
        let model = self.model();
        let mut cache = lock(&self.jobs.scene);
        if let Some((v, scene)) = cache.as_ref()
            && *v == model.version
        {
            return scene.clone();
        }
        let s = &self.cell.scenario;
        let scene = Arc::new(CollisionScene::new(
            &self.cell.arm,
            &s.end_effector,
            &s.environment,
            &model,
        ));
        *cache = Some((model.version, scene.clone()));
        scene
    }

    /// Runs queued jobs one at a time, for as long as the server runs.
    pub fn spawn_job_runner(self: &Arc<Self>, store: Store) -> tokio::task::JoinHandle<()> {
        let me = self.clone();
        let rx = lock(&self.jobs.rx).take();
        tokio::spawn(async move {
            let Some(mut rx) = rx else { return };
            while let Some(id) = rx.recv().await {
                if let Err(e) = me.run_job(&store, id).await {
                    tracing::error!(job = id, error = %e, "job runner could not record a job");
                }
            }
        })
    }

    /// Writes a step (through the journal: kept in memory, in order, when the database
    /// refuses it; the job is then stopped) and publishes it.
    async fn event(
        &self,
        store: &Store,
        (id, kind): (i64, &str),
        state: &str,
        phase: &str,
        message: String,
        data: Value,
    ) {
        let write = JobWrite::Event {
            id,
            phase: phase.to_string(),
            message: message.clone(),
            data: data.clone(),
            t_ms: crate::store::now_ms(),
        };
        let written = self.journal.write_async(store, write).await;
        self.publish_event((id, kind), state, phase, &message, data);
        self.stop_unrecorded(id, &written);
    }

    /// A job whose state could not be written is not allowed to go on: the running job `id`
    /// is stopped (the arm at once) and fails with the reason, unless it is stopping already.
    pub(crate) fn stop_unrecorded(&self, id: i64, written: &Written) {
        let why = match written {
            Written::Stored => return,
            Written::Kept(why) | Written::Dropped(why) => why,
        };
        let aborting = lock(&self.jobs.abort)
            .as_ref()
            .is_some_and(|(job, _)| *job == id);
        if !aborting {
            self.abort(
                id,
                format!(
                    "stopped: the job's state could not be written to the database ({why}); \
                     its record is kept in memory and written when the database takes writes again"
                ),
            );
        }
    }

    fn publish_event(
        &self,
        (id, kind): (i64, &str),
        state: &str,
        phase: &str,
        message: &str,
        data: Value,
    ) {
        // The runner's states are its own constants; one that is not a state would be a bug,
        // reported as a failure rather than a state the protocol does not have.
        let state = state.parse().unwrap_or(protocol::JobState::Failed);
        self.publish_job_event(JobEvent::step((id, kind), state, phase, message, data));
    }

    /// Ends a job: its final state and its `finished` event in one transaction, so that a
    /// reader who sees the state also sees the event (through the journal: kept in memory when
    /// the database refuses it, and published either way, so the lease and viewers learn the
    /// job ended).
    async fn finish(
        &self,
        store: &Store,
        id: i64,
        kind: &str,
        state: &str,
        reason: Option<String>,
        result: Option<Value>,
    ) {
        let message = reason.clone().unwrap_or_else(|| "done".into());
        let data = json!({"progress": 1.0, "result": result});
        let write = JobWrite::Finish {
            id,
            state: state.parse().unwrap_or(protocol::JobState::Failed),
            reason,
            result,
            message: message.clone(),
            data: data.clone(),
            t_ms: crate::store::now_ms(),
        };
        self.journal.write_async(store, write).await;
        self.publish_event((id, kind), state, "finished", &message, data);
    }

    async fn run_job(
        self: &Arc<Self>,
        store: &Store,
        id: i64,
    ) -> Result<(), crate::store::StoreError> {
        // A job that cannot be read is tried again; then it ends (kept in the journal and
        // published), so that it is not left queued with the lease unable to let go of it.
        let mut read = store.call(move |c| jobs::get(c, id)).await;
        for wait_ms in [250, 1000] {
            if read.is_ok() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(wait_ms)).await;
            read = store.call(move |c| jobs::get(c, id)).await;
        }
        let job = match read {
            Ok(Some(job)) => job,
            Ok(None) => return Ok(()),
            Err(e) => {
                let reason = format!(
                    "refused before any motion: the job could not be read from the database ({e})"
                );
                self.finish(store, id, "", "failed", Some(reason), None)
                    .await;
                return Err(e);
            }
        };
        if job.state != protocol::JobState::Queued {
            return Ok(());
        }
        let kind = job.kind.clone();
        let spec = match validate(self, &job.kind, &job.params) {
            Ok(s) => s,
            Err(reason) => {
                self.finish(store, id, &kind, "failed", Some(reason), None)
                    .await;
                return Ok(());
            }
        };
        if let Some(who) = self.estopped_by() {
            let reason = format!(
                "refused before any motion: the e-stop is latched (by {who}); reset it first"
            );
            self.finish(store, id, &kind, "failed", Some(reason), None)
                .await;
            return Ok(());
        }
        // Every kind moves the arm: none starts while the run cannot be recorded or audited.
        if let Some(why) = self.health.motion_refusal() {
            let reason = format!("refused before any motion: {why}");
            self.finish(store, id, &kind, "failed", Some(reason), None)
                .await;
            return Ok(());
        }
        let version = self.model().version;
        let cancel = Arc::new(AtomicBool::new(false));
        *lock(&self.jobs.current) = Some((id, cancel.clone()));
        let started = self
            .journal
            .write_async(
                store,
                JobWrite::Start {
                    id,
                    model_version: version,
                    t_ms: crate::store::now_ms(),
                },
            )
            .await;
        self.stop_unrecorded(id, &started);
        self.event(
            store,
            (id, &kind),
            "running",
            "start",
            format!("{kind} started on model version {version}"),
            json!({"progress": 0.0, "model_version": version}),
        )
        .await;
        let outcome = match spec {
            JobSpec::Move { joints_rad } => self.run_move(store, id, joints_rad, &cancel).await,
            other => {
                self.run_procedure(store, (id, &kind), other, cancel.clone())
                    .await
            }
        };
        *lock(&self.jobs.current) = None;
        // A cancel or abort that came after the motion ended still stopped the arm: clear it.
        if cancel.load(Ordering::SeqCst) && self.estopped_by().is_none() {
            self.hardware.arm.reset_stop();
        }
        let (state, reason, result) = match outcome {
            Ok(Ok(result)) => ("succeeded", None, Some(result)),
            Ok(Err((state, reason))) => (state, Some(reason), None),
            Err(e) => ("failed", Some(format!("internal error: {e}")), None),
        };
        self.finish(store, id, &kind, state, reason, result).await;
        Ok(())
    }

    /// A docking procedure ([`super::procedure`]) on a blocking thread.
    async fn run_procedure(
        self: &Arc<Self>,
        store: &Store,
        (id, kind): (i64, &str),
        spec: JobSpec,
        cancel: Arc<AtomicBool>,
    ) -> Result<Result<Value, (&'static str, String)>, crate::store::StoreError> {
        let camera = self.camera();
        let written = self
            .journal
            .write_async(
                store,
                JobWrite::Calibration {
                    id,
                    calibration_id: camera.id,
                },
            )
            .await;
        self.stop_unrecorded(id, &written);
        let me = self.clone();
        let store2 = store.clone();
        let handle = tokio::runtime::Handle::current();
        let auto = matches!(spec, JobSpec::Calibrate { auto_accept: true });
        let kind_s = kind.to_string();
        let joined = tokio::task::spawn_blocking(move || {
            let mut io = JobIo::new(
                me.clone(),
                store2.clone(),
                handle,
                (id, &kind_s),
                cancel,
                auto,
            );
            let s = &me.cell.scenario;
            let mut p = Procedure::new(s, &me.cell.arm, me.model(), camera, &mut io);
            let result: Result<Value, Failure> = match spec {
                JobSpec::Autodock { site } => p
                    .autodock(site)
                    .map(|r| serde_json::to_value(&r).unwrap_or(Value::Null)),
                JobSpec::Dock { site } => p
                    .dock(site)
                    .map(|r| serde_json::to_value(&r).unwrap_or(Value::Null)),
                JobSpec::Undock => p.undock().map(|q| json!({"joints_rad": q})),
                JobSpec::Calibrate { .. } => {
                    let r = p.calibrate();
                    drop(p);
                    let accepted_by = io.answered_by.clone();
                    r.and_then(|r| {
                        me.store_calibration(&store2, id, &r, accepted_by.as_deref())
                            .map_err(|e| Failure::Abort {
                                phase: "calibration".into(),
                                reason: format!("could not store the calibration: {e}"),
                            })
                    })
                }
                JobSpec::Move { .. } => Ok(Value::Null),
            };
            result
        })
        .await
        .map_err(|e| crate::store::StoreError::Worker(e.to_string()))?;
        if self.hardware.arm.state().moving {
            self.hardware.arm.stop();
        }
        // An abort (the control lease lost) also raised the cancel flag: it fails the job.
        if let Some(reason) = self.take_abort(id) {
            self.hardware.arm.reset_stop();
            return Ok(Err(("failed", reason)));
        }
        Ok(match joined {
            Ok(v) => Ok(v),
            Err(Failure::Stopped(Stop::Cancelled(r))) => {
                self.hardware.arm.reset_stop();
                Err((
                    "cancelled",
                    format!("cancelled: {r}; the arm stopped where it was"),
                ))
            }
            Err(f) => Err(("failed", f.reason())),
        })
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

    /// Stores an accepted calibration as the active one and switches to it (audited).
    fn store_calibration(
        &self,
        store: &Store,
        job: i64,
        r: &CalibrationReport,
        accepted_by: Option<&str>,
    ) -> Result<Value, crate::store::StoreError> {
        let params = json!({"intrinsics": r.camera.intrinsics,
            "flange_from_camera": super::procedure::iso_json(&r.camera.flange_from_camera)});
        let covariance = r.camera.flange_from_camera_covariance.map(|m| {
            json!(
                m.row_iter()
                    .map(|row| row.iter().cloned().collect::<Vec<f64>>())
                    .collect::<Vec<_>>()
            )
        });
        let residuals = json!({"views": r.views.iter().map(|v| json!({"joints_rad": v.joints_rad,
            "points_found": v.points_found, "rms_px": v.calibration.residuals.rms_px,
            "object_err_mm": v.calibration.residuals.object_err_mm,
            "intrinsics": v.calibration.intrinsics})).collect::<Vec<_>>(),
            "hand_eye_chi2_per_dof": r.hand_eye_chi2_per_dof,
            "hand_eye_rms_rotation_rad": r.hand_eye_rms_rotation_rad,
            "hand_eye_rms_translation_m": r.hand_eye_rms_translation_m});
        let points = json!(r.views.iter().map(|v| &v.points).collect::<Vec<_>>());
        let images = json!({"job": job, "views": r.views.len()});
        let who = store.with_conn(|c| {
            jobs::get(c, job).map(|j| j.map(|j| j.submitted_by).unwrap_or_default())
        })?;
        // Who accepted the result at the prompt (the submitter when auto_accept answered).
        let accepted = accepted_by
            .map(str::to_string)
            .unwrap_or_else(|| format!("{who} (auto_accept)"));
        let id = store.with_conn(|c| {
            let id = calibrations::insert_active(
                c,
                &calibrations::NewCalibration {
                    params: &params,
                    covariance: covariance.as_ref(),
                    residuals: &residuals,
                    points: &points,
                    images: &images,
                    created_by: &who,
                    accepted_by: &accepted,
                },
            )?;
            let target = format!("calibration/{id}");
            crate::store::audit::record(
                c,
                &crate::store::audit::AuditEntry {
                    actor: &crate::store::audit::Actor {
                        name: accepted.clone(),
                        role: None,
                    },
                    action: "calibration.activate",
                    target: Some(&target),
                    outcome: "ok",
                    details: json!({"job": job, "source": "calibrate job", "run_by": who, "accepted_by": accepted}),
                },
            )?;
            Ok(id)
        })?;
        let mut camera = r.camera.clone();
        camera.id = Some(id);
        self.set_camera(camera);
        Ok(json!({"calibration_id": id, "params": params, "residuals": residuals}))
    }

    /// A guarded move. `Ok(Err((state, reason)))` is a job that ended without success.
    async fn run_move(
        &self,
        store: &Store,
        id: i64,
        target: Joints,
        cancel: &AtomicBool,
    ) -> Result<Result<Value, (&'static str, String)>, crate::store::StoreError> {
        let start = self.hardware.arm.state().joints;
        let (v, a) = self.hardware.arm.limits();
        let trajectory = match TimedTrajectory::new(&[start, target], &v, &a) {
            Ok(t) => t,
            Err(e) => return Ok(Err(("failed", format!("cannot time the move: {e}")))),
        };
        let scene = self.collision_scene();
        let path = trajectory.waypoints.clone();
        let times = trajectory.times_s.clone();
        let check = tokio::task::spawn_blocking(move || {
            scene.check_trajectory(&path, Some(&times), DEFAULT_TOLERANCE_M)
        })
        .await
        .map_err(|e| crate::store::StoreError::Worker(e.to_string()))?;
        let check = match check {
            Ok(c) => c,
            Err(e) => {
                return Ok(Err((
                    "failed",
                    format!("the collision check could not be computed: {e}"),
                )));
            }
        };
        self.hub.publish(Event::Trajectory(Trajectory::of(
            id,
            None,
            &trajectory,
            &check,
        )));
        if let TrajectoryCheck::Collision { collision, t, .. } = &check {
            let reason = format!(
                "collision check failed: {} would touch {} at t = {:.2} s (depth {:.1} mm); the arm did not move",
                collision.link,
                collision.obstacle,
                t,
                collision.depth_m * 1e3
            );
            self.event(
                store,
                (id, "move"),
                "running",
                "check",
                reason.clone(),
                json!({"check": check, "progress": 0.1}),
            )
            .await;
            return Ok(Err(("failed", reason)));
        }
        self.event(
            store,
            (id, "move"),
            "running",
            "check",
            "collision check passed".into(),
            json!({"check": check, "progress": 0.1}),
        )
        .await;
        self.event(
            store,
            (id, "move"),
            "running",
            "motion",
            format!("moving for {:.2} s", trajectory.duration_s()),
            json!({"duration_s": trajectory.duration_s(), "progress": 0.2}),
        )
        .await;
        let outcome = self.hardware.arm.follow(trajectory).await;
        match outcome {
            Ok(MotionOutcome::Completed { joints }) => Ok(Ok(json!({"joints_rad": joints}))),
            Ok(MotionOutcome::Stopped { joints, t_s }) => {
                if let Some(who) = self.estopped_by() {
                    Ok(Err((
                        "failed",
                        format!(
                            "stopped by e-stop ({who}) at {:.2} s; the arm is stopped at {:?}",
                            t_s,
                            joints.map(|q| (q.to_degrees() * 100.0).round() / 100.0)
                        ),
                    )))
                } else if let Some(reason) = self.take_abort(id) {
                    self.hardware.arm.reset_stop();
                    Ok(Err((
                        "failed",
                        format!(
                            "{reason}; the arm stopped at {:.2} s at {:?} deg",
                            t_s,
                            joints.map(|q| (q.to_degrees() * 100.0).round() / 100.0)
                        ),
                    )))
                } else if cancel.load(Ordering::SeqCst) {
                    self.hardware.arm.reset_stop();
                    Ok(Err((
                        "cancelled",
                        "cancelled; the arm stopped where it was".to_string(),
                    )))
                } else {
                    Ok(Err((
                        "failed",
                        "the arm stopped before the end of the move".to_string(),
                    )))
                }
            }
            // Stopped before the motion began (a cancel or abort during the check).
            Err(_) if self.estopped_by().is_none() && cancel.load(Ordering::SeqCst) => {
                self.hardware.arm.reset_stop();
                Ok(Err(match self.take_abort(id) {
                    Some(reason) => ("failed", format!("{reason}; the arm did not move")),
                    None => ("cancelled", "cancelled before the arm moved".to_string()),
                }))
            }
            Err(e) => Ok(Err(("failed", format!("the arm refused the move: {e}")))),
        }
    }
}
