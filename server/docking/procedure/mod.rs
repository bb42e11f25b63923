//! The docking procedures of the source report (§8) — calibrate, autodock, dock, undock —
//! written once, synchronously, against the [`CellIo`] trait: the job runner implements it
//! over the async drivers (and the store and hub), `tubedock trial` over the simulator's truth
//! directly. The procedures see only what the cell reports (joints, ranges, images) and the
//! model; never the truth.
//!
//! Every motion is a guarded move ([`Procedure::guarded_move`]): timed within the arm's
//! limits, checked for collision in the model at its current version (continuous check,
//! [`CollisionScene::check_trajectory`]), published, and only then executed. A check that
//! fails aborts the procedure before the arm moves.
//!
//! The procedures live in submodules, over the shared core here ([`Procedure`], [`Failure`],
//! the guarded move, [`Stats`]): [`port`] is the I/O port ([`CellIo`], [`Image`], [`Stop`]),
//! [`dock`] the range sensing, hole imaging, insertion, autodock, dock and undock, and
//! [`calibrate`] the camera's calibration and its result ([`CameraCalibration`]).
//!
//! Frames and units: base frame, metres, radians, except where a name says mm or px.

use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use serde::Serialize;
use serde_json::Value;

use crate::engine::collision::{CollisionScene, DEFAULT_TOLERANCE_M, TrajectoryCheck};
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::geometry::{Scenario, TubesheetModel};
use crate::engine::kinematics::{ArmModel, Joints};
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::engine::vision::Workspace;

/// Why a procedure ended without success.
#[derive(Debug, Clone, PartialEq)]
pub enum Failure {
    /// The system saw a problem and stopped, saying why (phase, reason).
    Abort {
        phase: String,
        reason: String,
    },
    Stopped(Stop),
}

impl Failure {
    fn abort(phase: &str, reason: impl Into<String>) -> Failure {
        Failure::Abort {
            phase: phase.into(),
            reason: reason.into(),
        }
    }

    /// One line for the job's `reason`.
    pub fn reason(&self) -> String {
        match self {
            Failure::Abort { phase, reason } => format!("aborted in {phase}: {reason}"),
            Failure::Stopped(Stop::Cancelled(r)) => format!("cancelled: {r}"),
            Failure::Stopped(Stop::Estop(r)) => format!("stopped by e-stop: {r}"),
            Failure::Stopped(Stop::Device(r)) => format!("device failure: {r}"),
        }
    }
}

impl From<Stop> for Failure {
    fn from(s: Stop) -> Failure {
        Failure::Stopped(s)
    }
}

/// Counters of one procedure run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    pub readings: usize,
    pub images: usize,
    pub moves: usize,
    /// Arm motion time of the executed trajectories, s.
    pub motion_s: f64,
    /// The engine's own time (everything but the cell's calls), ms.
    pub compute_ms: f64,
}

/// A procedure with its cell, model and camera.
pub struct Procedure<'a, I: CellIo> {
    pub scenario: &'a Scenario,
    pub arm: &'a ArmModel,
    pub model: TubesheetModel,
    pub camera: CameraCalibration,
    pub stats: Stats,
    io: &'a mut I,
    io_time: Duration,
    started: Instant,
    scene: Option<(u64, CollisionScene)>,
    ws: Workspace,
}

/// Calls the cell, counting the time outside the engine.
macro_rules! io {
    ($self:ident . $call:ident ( $($arg:expr),* )) => {{
        let t0 = std::time::Instant::now();
        let r = $self.io.$call($($arg),*);
        $self.io_time += t0.elapsed();
        r
    }};
}

pub mod calibrate;
pub mod dock;
pub mod port;

pub use calibrate::{
    CalibrationReport, CalibrationView, CameraCalibration, MAX_HAND_EYE_CHI2, MAX_MOUNT_OFFSET_M,
    MAX_MOUNT_TURN_RAD, MAX_TARGET_DISAGREEMENT_M, MAX_VIEW_RMS_PX, MIN_VIEW_RMS_LIMIT_PX,
    VIEW_RMS_OVER_MEDIAN, iso_from_json, iso_json, nominal_intrinsics, view_pose,
};
pub use dock::{DockReport, INSERTION_STEP_M, MAX_RADIUS_ERROR, VERIFY_LIMIT_M};
pub use port::{CellIo, Image, Stop};

impl<'a, I: CellIo> Procedure<'a, I> {
    pub fn new(
        scenario: &'a Scenario,
        arm: &'a ArmModel,
        model: TubesheetModel,
        camera: CameraCalibration,
        io: &'a mut I,
    ) -> Self {
        Procedure {
            scenario,
            arm,
            model,
            camera,
            stats: Stats::default(),
            io,
            io_time: Duration::ZERO,
            started: Instant::now(),
            scene: None,
            ws: Workspace::default(),
        }
    }

    fn finish_stats(&mut self) -> Stats {
        let mut s = self.stats.clone();
        s.compute_ms = (self.started.elapsed().saturating_sub(self.io_time)).as_secs_f64() * 1e3;
        s
    }

    fn event(&mut self, phase: &str, message: &str, data: Value) {
        io!(self.event(phase, message, data));
    }

    fn apply(&mut self, change: ModelChange) {
        self.model = self.model.apply(&change);
        io!(self.model_changed(&self.model, &change));
    }

    /// Checks a joint path in the model and, when it is free, executes it. Returns the
    /// joints reported at its end.
    pub fn guarded_move(&mut self, path: &[Joints], purpose: &str) -> Result<Joints, Failure> {
        let (v, a) = io!(self.limits());
        let trajectory = TimedTrajectory::new(path, &v, &a)
            .map_err(|e| Failure::abort(purpose, format!("cannot time the motion: {e}")))?;
        let version = self.model.version;
        if self.scene.as_ref().map(|(v, _)| *v) != Some(version) {
            let s = self.scenario;
            self.scene = Some((
                version,
                CollisionScene::new(self.arm, &s.end_effector, &s.environment, &self.model),
            ));
        }
        let Some((_, scene)) = self.scene.as_ref() else {
            return Err(Failure::abort(purpose, "no collision scene"));
        };
        let check = scene
            .check_trajectory(
                &trajectory.waypoints,
                Some(&trajectory.times_s),
                DEFAULT_TOLERANCE_M,
            )
            .map_err(|e| {
                Failure::abort(
                    purpose,
                    format!("the collision check could not be computed: {e}"),
                )
            })?;
        io!(self.trajectory(purpose, &trajectory, &check));
        if let TrajectoryCheck::Collision { collision, t, .. } = &check {
            return Err(Failure::abort(
                purpose,
                format!(
                    "collision check failed: {} would touch {} at t = {:.2} s (depth {:.1} mm); the arm did not move",
                    collision.link,
                    collision.obstacle,
                    t,
                    collision.depth_m * 1e3
                ),
            ));
        }
        let end = io!(self.follow(&trajectory))?;
        self.stats.moves += 1;
        self.stats.motion_s += trajectory.duration_s();
        Ok(end)
    }

    /// A joint-space move from where the arm is to `target`.
    fn move_to(&mut self, target: Joints, purpose: &str) -> Result<Joints, Failure> {
        let from = io!(self.joints())?;
        self.guarded_move(&[from, target], purpose)
    }

    fn solve(&mut self, pose: &Isometry3<f64>, phase: &str, what: &str) -> Result<Joints, Failure> {
        let from = io!(self.joints())?;
        self.arm
            .inverse_nearest(pose, &from)
            .map_err(|e| Failure::abort(phase, format!("inverse kinematics for {what}: {e}")))?
            .ok_or_else(|| Failure::abort(phase, format!("the arm cannot reach {what}")))
    }
}
