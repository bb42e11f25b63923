//! [`CellIo`] for the job runner: the procedures run on a blocking thread and reach the async
//! drivers through the runtime's handle; every step goes to the store and the hub at once;
//! cancel and e-stop are seen before every device call and when a motion stops.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::{Value, json};
use tokio::runtime::Handle;

use super::Runtime;
use super::journal::{JobWrite, Written};
use super::procedure::{CellIo, Image, Stop};
use crate::drivers::{DriverError, MotionOutcome};
use crate::engine::collision::TrajectoryCheck;
use crate::engine::geometry::TubesheetModel;
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::protocol::scene::TubesheetScene;
use crate::protocol::{
    Beam, BeamStatus, Event, JobEvent, JobState, ModelUpdate, RangeReading, Trajectory,
};
use crate::store::{Store, models};

/// How long a prompt waits for an answer before the job fails.
pub const PROMPT_TIMEOUT: Duration = Duration::from_secs(30 * 60);

/// How the arm ended a motion short of its end, as the driver said (the `move` job words its
/// reason from it).
#[derive(Debug, Clone, PartialEq)]
pub enum MotionEnd {
    /// Stopped part-way (e-stop, cancel or abort), at `joints`, `t_s` on the arm's clock.
    Stopped { joints: Joints, t_s: f64 },
    /// The driver failed the motion: the arm refused it before it began, or the device failed
    /// during it (its line lost, a fault it reported).
    Refused(DriverError),
}

pub struct JobIo {
    pub runtime: Arc<Runtime>,
    pub store: Store,
    pub handle: Handle,
    pub id: i64,
    pub kind: String,
    pub cancel: Arc<AtomicBool>,
    /// Answer prompts without asking (`params.auto_accept`).
    pub auto_accept: bool,
    /// Who answered the last prompt.
    pub answered_by: Option<String>,
    /// How the last motion the arm was given ended, when it did not complete.
    pub motion_end: Option<MotionEnd>,
    prompts: usize,
}

impl JobIo {
    pub fn new(
        runtime: Arc<Runtime>,
        store: Store,
        handle: Handle,
        (id, kind): (i64, &str),
        cancel: Arc<AtomicBool>,
        auto_accept: bool,
    ) -> JobIo {
        JobIo {
            runtime,
            store,
            handle,
            id,
            kind: kind.to_string(),
            cancel,
            auto_accept,
            answered_by: None,
            motion_end: None,
            prompts: 0,
        }
    }

    fn stopped(&self) -> Option<Stop> {
        if let Some(who) = self.runtime.estopped_by() {
            return Some(Stop::Estop(format!("e-stop latched by {who}")));
        }
        if self.cancel.load(Ordering::SeqCst) {
            return Some(Stop::Cancelled("the job was cancelled".into()));
        }
        None
    }

    fn check(&self) -> Result<(), Stop> {
        self.stopped().map_or(Ok(()), Err)
    }

    fn publish_event(&self, state: JobState, phase: &str, message: &str, data: Value) {
        // Through the journal: a step the database refuses is kept, in order, and the job is
        // stopped (a job whose state cannot be written does not go on).
        let written = self.runtime.journal.write(
            &self.store,
            JobWrite::Event {
                id: self.id,
                phase: phase.to_string(),
                message: message.to_string(),
                data: data.clone(),
                t_ms: crate::store::now_ms(),
            },
        );
        self.runtime.stop_unrecorded(self.id, &written);
        self.runtime.publish_job_event(JobEvent::step(
            (self.id, &self.kind),
            state,
            phase,
            message,
            data,
        ));
    }
}

impl CellIo for JobIo {
    fn joints(&mut self) -> Result<Joints, Stop> {
        self.check()?;
        Ok(self.runtime.hardware.arm.state().joints)
    }

    fn limits(&mut self) -> (Joints, Joints) {
        self.runtime.hardware.arm.limits()
    }

    fn follow(&mut self, trajectory: &TimedTrajectory) -> Result<Joints, Stop> {
        self.check()?;
        let arm = self.runtime.hardware.arm.clone();
        let outcome = self.handle.block_on(arm.follow(trajectory.clone()));
        match outcome {
            Ok(MotionOutcome::Completed { joints }) => Ok(joints),
            Ok(MotionOutcome::Stopped { joints, t_s }) => {
                self.motion_end = Some(MotionEnd::Stopped { joints, t_s });
                Err(self.stopped().unwrap_or_else(|| {
                    Stop::Device(format!(
                        "the arm stopped at {t_s:.2} s before the end of the motion, at {:?} deg",
                        joints.map(|q| (q.to_degrees() * 100.0).round() / 100.0)
                    ))
                }))
            }
            Err(e) => {
                let stop = Stop::Device(match &e {
                    DriverError::Refused(_) => format!("the arm refused the motion: {e}"),
                    _ => format!("the arm's motion failed: {e}"),
                });
                self.motion_end = Some(MotionEnd::Refused(e));
                Err(stop)
            }
        }
    }

    fn read_triad(&mut self) -> Result<[Option<f64>; 3], Stop> {
        self.check()?;
        let triad = self.runtime.hardware.triad.clone();
        let raw = self
            .handle
            .block_on(triad.read())
            .map_err(|e| Stop::Device(format!("range triad: {e}")))?;
        let beams = (0u8..)
            .zip(raw.ranges_m.iter())
            .map(|(sensor, r)| Beam {
                sensor,
                range_m: *r,
                status: if r.is_some() {
                    BeamStatus::Reading
                } else {
                    BeamStatus::Dropout
                },
                why: if r.is_some() {
                    "as read; the filter's verdict is in the job log"
                } else {
                    "no echo"
                }
                .into(),
            })
            .collect();
        self.runtime.hub.publish(Event::RangeReading(RangeReading {
            t_s: raw.t_s,
            job_id: self.id,
            beams,
        }));
        Ok(raw.ranges_m)
    }

    fn capture(&mut self) -> Result<Image, Stop> {
        self.check()?;
        let camera = self.runtime.hardware.camera.clone();
        let img = self
            .handle
            .block_on(camera.capture())
            .map_err(|e| Stop::Device(format!("camera: {e}")))?;
        Ok(Image {
            width: img.width,
            height: img.height,
            pixels: img.pixels,
        })
    }

    fn event(&mut self, phase: &str, message: &str, data: Value) {
        self.publish_event(JobState::Running, phase, message, data);
    }

    fn trajectory(&mut self, purpose: &str, trajectory: &TimedTrajectory, check: &TrajectoryCheck) {
        self.runtime.hub.publish(Event::Trajectory(Trajectory::of(
            self.id,
            Some(purpose),
            trajectory,
            check,
        )));
    }

    fn model_changed(&mut self, model: &TubesheetModel, change: &ModelChange) {
        let sigma = self.runtime.cell.scenario.prior_hole_sigma_m;
        if let Err(e) = self
            .store
            .with_conn(|c| models::insert(c, model, change, sigma))
        {
            tracing::error!(job = self.id, error = %e, "could not store a model version");
        }
        {
            let mut m = self
                .runtime
                .model
                .write()
                .unwrap_or_else(|p| p.into_inner());
            *m = model.clone();
        }
        self.runtime.hub.publish(Event::ModelUpdate(ModelUpdate {
            version: model.version,
            scene_tubesheet: TubesheetScene::of(&self.runtime.cell.scenario, model),
        }));
    }

    fn confirm(&mut self, prompt: &str, data: Value) -> Result<bool, Stop> {
        self.check()?;
        if self.auto_accept {
            self.publish_event(
                JobState::Running,
                "prompt",
                &format!("{prompt} (accepted automatically: auto_accept)"),
                data,
            );
            return Ok(true);
        }
        self.prompts += 1;
        let prompt_id = format!("p{}", self.prompts);
        let rx = self.runtime.open_prompt(self.id);
        let id = self.id;
        let written = self
            .runtime
            .journal
            .write(&self.store, JobWrite::Waiting { id, waiting: true });
        if let Written::Kept(e) | Written::Dropped(e) = &written {
            self.runtime.close_prompt(id);
            self.runtime.stop_unrecorded(id, &written);
            return Err(Stop::Device(format!("could not record the prompt: {e}")));
        }
        let mut d = data;
        d["prompt"] = json!({"id": prompt_id, "text": prompt, "choices": ["confirm", "cancel"]});
        let prompt_json = d["prompt"].clone();
        self.publish_event(JobState::WaitingForOperator, "prompt", prompt, d);
        let started = std::time::Instant::now();
        let answer = loop {
            if let Some(s) = self.stopped() {
                break Err(s);
            }
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok((a, who)) => {
                    self.answered_by = Some(who);
                    break Ok(a);
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    if started.elapsed() > PROMPT_TIMEOUT {
                        break Err(Stop::Cancelled(format!(
                            "no answer to the prompt within {} min",
                            PROMPT_TIMEOUT.as_secs() / 60
                        )));
                    }
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    break Err(Stop::Cancelled("the prompt was withdrawn".into()));
                }
            }
        };
        self.runtime.close_prompt(self.id);
        let written = self
            .runtime
            .journal
            .write(&self.store, JobWrite::Waiting { id, waiting: false });
        self.runtime.stop_unrecorded(id, &written);
        let accepted = answer?;
        self.publish_event(
            JobState::Running,
            "prompt",
            &format!(
                "operator {} the prompt",
                if accepted { "accepted" } else { "rejected" }
            ),
            json!({"prompt": prompt_json, "accepted": accepted}),
        );
        Ok(accepted)
    }
}
