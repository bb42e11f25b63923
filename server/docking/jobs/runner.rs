//! The job runner: the queue run one job at a time, each step written (through the journal)
//! and published; the `move` job and the docking procedures run on a blocking thread over the
//! job's [`JobIo`], and each ends with its state and reason in one write.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde_json::{Value, json};

use super::runtime::lock;
use super::spec::{JobSpec, validate};
use crate::docking::Runtime;
use crate::docking::job_io::{JobIo, MotionEnd};
use crate::docking::journal::{JobWrite, Written};
use crate::docking::procedure::{
    CalibrationReport, CameraCalibration, Failure, MoveRefusal, Procedure, Stop,
};
use crate::engine::kinematics::Joints;
use crate::protocol::job::{CalibrationResult, JointsResult};
use crate::protocol::{self, JobEvent};
use crate::store::{Store, calibrations, jobs};

/// How a job ended: its kind, final state, reason and result.
type Ending = (String, &'static str, Option<String>, Option<Value>);

impl Runtime {
    /// Runs queued jobs one at a time, for as long as the server runs.
    pub fn spawn_job_runner(self: &Arc<Self>, store: Store) -> tokio::task::JoinHandle<()> {
        let me = self.clone();
        let rx = lock(&self.jobs.rx).take();
        tokio::spawn(async move {
            let Some(mut rx) = rx else { return };
            while let Some(id) = rx.recv().await {
                me.run_job(&store, id).await;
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

    async fn run_job(self: &Arc<Self>, store: &Store, id: i64) {
        // The job is the runner's before it is read: from here a cancel or the lease's end
        // stops it through the flag, and before here it is withdrawn (a cancellation being
        // written, [`Runtime::withdraw`]) and not begun at all.
        let cancel = Arc::new(AtomicBool::new(false));
        if !self.begin(id, cancel.clone()) {
            return;
        }
        let ran = self.run_begun(store, id, &cancel).await;
        *lock(&self.jobs.current) = None;
        *lock(&self.jobs.last_ended) = Some((id, std::time::Instant::now()));
        // A cancel or abort that came after the motion ended (or before it began) still
        // stopped the arm: clear it, and forget an abort reason no path took.
        if cancel.load(Ordering::SeqCst) && self.estopped_by().is_none() {
            self.hardware.arm.reset_stop();
        }
        self.take_abort(id);
        if let Some((kind, state, reason, result)) = ran {
            self.finish(store, id, &kind, state, reason, result).await;
        }
    }

    /// [`Runtime::run_job`] once the job is the runner's: the job's kind and how it ended
    /// (`None`: there was nothing to run), to be written once it is no longer current.
    async fn run_begun(
        self: &Arc<Self>,
        store: &Store,
        id: i64,
        cancel: &Arc<AtomicBool>,
    ) -> Option<Ending> {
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
            Ok(None) => return None,
            Err(e) => {
                tracing::error!(job = id, error = %e, "job runner could not read a job");
                let reason = format!(
                    "refused before any motion: the job could not be read from the database ({e})"
                );
                return Some((String::new(), "failed", Some(reason), None));
            }
        };
        if job.state != protocol::JobState::Queued {
            return None;
        }
        let kind = job.kind.clone();
        let refused = |reason: String| Some((kind.clone(), "failed", Some(reason), None));
        let spec = match validate(self, &job.kind, &job.params) {
            Ok(s) => s,
            Err(e) => return refused(e.to_string()),
        };
        if let Some(who) = self.estopped_by() {
            return refused(format!(
                "refused before any motion: the e-stop is latched (by {who}); reset it first"
            ));
        }
        // Every kind moves the arm: none starts while the run cannot be recorded or audited.
        if let Some(why) = self.health.motion_refusal() {
            return refused(format!("refused before any motion: {why}"));
        }
        let version = self.model().version;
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
            JobSpec::Move { joints_rad } => {
                self.run_move(store, (id, &kind), joints_rad, cancel.clone())
                    .await
            }
            other => {
                self.run_procedure(store, (id, &kind), other, cancel.clone())
                    .await
            }
        };
        let (state, reason, result) = match outcome {
            Ok(Ok(result)) => ("succeeded", None, Some(result)),
            Ok(Err((state, reason))) => (state, Some(reason), None),
            Err(e) => ("failed", Some(format!("internal error: {e}")), None),
        };
        Some((kind, state, reason, result))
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
        let auto_accept = matches!(spec, JobSpec::Calibrate { auto_accept: true });
        let joined = self
            .on_job_io(
                store,
                (id, kind),
                cancel,
                auto_accept,
                move |me, store, io| {
                    let mut p = me.procedure(camera, io);
                    let result: Result<Value, Failure> = match spec {
                        JobSpec::Autodock { site } => p
                            .autodock(site)
                            .map(|r| serde_json::to_value(&r).unwrap_or(Value::Null)),
                        JobSpec::Dock { site } => p
                            .dock(site)
                            .map(|r| serde_json::to_value(&r).unwrap_or(Value::Null)),
                        JobSpec::Undock => p.undock().map(|joints_rad| {
                            serde_json::to_value(JointsResult { joints_rad }).unwrap_or(Value::Null)
                        }),
                        JobSpec::Calibrate { .. } => {
                            let r = p.calibrate();
                            drop(p);
                            let accepted_by = io.answered_by.clone();
                            r.and_then(|r| {
                                me.store_calibration(store, id, &r, accepted_by.as_deref())
                                    .map_err(|e| Failure::Abort {
                                        phase: "calibration".into(),
                                        reason: format!("could not store the calibration: {e}"),
                                    })
                            })
                        }
                        JobSpec::Move { .. } => Ok(Value::Null),
                    };
                    result
                },
            )
            .await?;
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

    /// Stores an accepted calibration as the active one and switches to it (audited).
    fn store_calibration(
        &self,
        store: &Store,
        job: i64,
        r: &CalibrationReport,
        accepted_by: Option<&str>,
    ) -> Result<Value, crate::store::StoreError> {
        let params = json!({"intrinsics": r.camera.intrinsics,
            "flange_from_camera": crate::docking::procedure::iso_json(&r.camera.flange_from_camera)});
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
        let result = CalibrationResult {
            calibration_id: id,
            params,
            residuals,
        };
        Ok(serde_json::to_value(result).unwrap_or(Value::Null))
    }

    /// Runs `f` on a blocking thread (the procedures are synchronous) with the job's
    /// [`JobIo`].
    async fn on_job_io<R: Send + 'static>(
        self: &Arc<Self>,
        store: &Store,
        (id, kind): (i64, &str),
        cancel: Arc<AtomicBool>,
        auto_accept: bool,
        f: impl FnOnce(&Arc<Runtime>, &Store, &mut JobIo) -> R + Send + 'static,
    ) -> Result<R, crate::store::StoreError> {
        let me = self.clone();
        let store = store.clone();
        let handle = tokio::runtime::Handle::current();
        let kind = kind.to_string();
        tokio::task::spawn_blocking(move || {
            let mut io = JobIo::new(
                me.clone(),
                store.clone(),
                handle,
                (id, &kind),
                cancel,
                auto_accept,
            );
            f(&me, &store, &mut io)
        })
        .await
        .map_err(|e| crate::store::StoreError::Worker(e.to_string()))
    }

    /// A procedure over the job's I/O, on the current model, sharing the cell's collision
    /// scenes.
    fn procedure<'a>(
        &'a self,
        camera: CameraCalibration,
        io: &'a mut JobIo,
    ) -> Procedure<'a, JobIo> {
        Procedure::new(
            &self.cell.scenario,
            &self.cell.arm,
            self.model(),
            camera,
            io,
        )
        .with_scenes(self.jobs.scenes.clone())
    }

    /// The `move` job: the procedures' guarded move ([`Procedure::move_to_joints`]).
    /// `Ok(Err((state, reason)))` is a job that ended without success.
    async fn run_move(
        self: &Arc<Self>,
        store: &Store,
        (id, kind): (i64, &str),
        target: Joints,
        cancel: Arc<AtomicBool>,
    ) -> Result<Result<Value, (&'static str, String)>, crate::store::StoreError> {
        let camera = self.camera();
        let flag = cancel.clone();
        let (moved, motion_end) = self
            .on_job_io(store, (id, kind), cancel, false, move |me, _, io| {
                let moved = me.procedure(camera, io).move_to_joints(target);
                (moved, io.motion_end.take())
            })
            .await?;
        Ok(self.move_outcome(id, moved, motion_end, &flag))
    }

    /// The `move` job's result, or its final state and reason: worded from how the arm ended
    /// the motion ([`MotionEnd`]) and who stopped it (e-stop, the lease's abort, a cancel).
    fn move_outcome(
        &self,
        id: i64,
        moved: Result<Joints, Failure>,
        motion_end: Option<MotionEnd>,
        cancel: &AtomicBool,
    ) -> Result<Value, (&'static str, String)> {
        let failure = match moved {
            Ok(joints_rad) => {
                return Ok(serde_json::to_value(JointsResult { joints_rad }).unwrap_or(Value::Null));
            }
            Err(f) => f,
        };
        match (failure, motion_end) {
            (
                Failure::Refused {
                    refusal: MoveRefusal::Untimed(e),
                    ..
                },
                _,
            ) => Err(("failed", format!("cannot time the move: {e}"))),
            (Failure::Refused { refusal, .. }, _) => Err(("failed", refusal.to_string())),
            (_, Some(MotionEnd::Stopped { joints, t_s })) => {
                let deg = joints.map(|q| (q.to_degrees() * 100.0).round() / 100.0);
                if let Some(who) = self.estopped_by() {
                    Err((
                        "failed",
                        format!(
                            "stopped by e-stop ({who}) at {t_s:.2} s; the arm is stopped at {deg:?}"
                        ),
                    ))
                } else if let Some(reason) = self.take_abort(id) {
                    self.hardware.arm.reset_stop();
                    Err((
                        "failed",
                        format!("{reason}; the arm stopped at {t_s:.2} s at {deg:?} deg"),
                    ))
                } else if cancel.load(Ordering::SeqCst) {
                    self.hardware.arm.reset_stop();
                    Err((
                        "cancelled",
                        "cancelled; the arm stopped where it was".to_string(),
                    ))
                } else {
                    Err((
                        "failed",
                        "the arm stopped before the end of the move".to_string(),
                    ))
                }
            }
            // Stopped before the motion began (a cancel or abort during the check).
            _ if self.estopped_by().is_none() && cancel.load(Ordering::SeqCst) => {
                self.hardware.arm.reset_stop();
                Err(match self.take_abort(id) {
                    Some(reason) => ("failed", format!("{reason}; the arm did not move")),
                    None => ("cancelled", "cancelled before the arm moved".to_string()),
                })
            }
            (_, Some(MotionEnd::Refused(e))) => Err((
                "failed",
                match e {
                    crate::drivers::DriverError::Refused(_) => {
                        format!("the arm refused the move: {e}")
                    }
                    _ => format!("the move failed: {e}"),
                },
            )),
            // The e-stop latched while the move was checked: it never reached the arm.
            (Failure::Stopped(Stop::Estop(_)), None) => Err((
                "failed",
                format!(
                    "stopped by e-stop ({}) before the arm moved",
                    self.estopped_by().unwrap_or_default()
                ),
            )),
            (f, None) => Err(("failed", f.reason())),
        }
    }
}
