//! The docking procedures of the source report (§8) — calibrate, autodock, dock, undock —
//! written once, synchronously, against the [`CellIo`] trait: the job runner implements it
//! over the async drivers (and the store and hub), `tubedock trial` over the simulator's truth
//! directly. The procedures see only what the cell reports (joints, ranges, images) and the
//! model; never the truth.
//!
//! Every motion is a guarded move ([`Procedure::guarded_move`]): timed within the arm's
//! limits, checked for collision in the model at its current version (continuous check,
//! [`CollisionScene::check_trajectory`]), published, and only then executed. A check that
//! fails aborts the procedure before the arm moves ([`MoveRefusal`]). The job runner's `move`
//! job is the same guarded move ([`Procedure::move_to_joints`]), and the collision scene of a
//! model version is built once for the whole cell ([`SceneCache`]).
//!
//! The procedures live in submodules, over the shared core here ([`Procedure`], [`Failure`],
//! the guarded move, [`Stats`]): [`port`] is the I/O port ([`CellIo`], [`Image`], [`Stop`]),
//! [`dock`] the range sensing, hole imaging, insertion, autodock, dock and undock, and
//! [`calibrate`] the camera's calibration and its result ([`CameraCalibration`]).
//!
//! Frames and units: base frame, metres, radians, except where a name says mm or px.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use serde_json::{Value, json};

use crate::engine::collision::{
    Collision, CollisionError, CollisionScene, DEFAULT_TOLERANCE_M, TrajectoryCheck,
};
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::geometry::{Scenario, TubesheetModel};
use crate::engine::kinematics::{ArmModel, Joints};
use crate::engine::planning::trajectory::{TimedTrajectory, TrajectoryError};
use crate::engine::vision::Workspace;

/// Why a procedure ended without success.
#[derive(Debug, Clone, PartialEq)]
pub enum Failure {
    /// The system saw a problem and stopped, saying why (phase, reason).
    Abort {
        phase: String,
        reason: String,
    },
    /// A guarded move refused its path before the arm moved (in `phase`, the move's purpose).
    Refused {
        phase: String,
        refusal: MoveRefusal,
    },
    Stopped(Stop),
}

/// Why a guarded move refused its path; the arm did not move.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MoveRefusal {
    /// The path cannot be timed within the arm's limits.
    #[error("cannot time the motion: {0}")]
    Untimed(TrajectoryError),
    /// The collision check could not be computed.
    #[error("the collision check could not be computed: {0}")]
    Unchecked(CollisionError),
    /// The path touches something in the model: its first contact, `t_s` into the motion.
    #[error(
        "collision check failed: {} would touch {} at t = {:.2} s (depth {:.1} mm); the arm did not move",
        .collision.link, .collision.obstacle, .t_s, .collision.depth_m * 1e3
    )]
    Collision { collision: Collision, t_s: f64 },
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
            Failure::Refused { phase, refusal } => format!("aborted in {phase}: {refusal}"),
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

/// Counters of one procedure run (the wire's type: a job's result carries them).
pub use crate::protocol::job::Stats;

/// The collision scene of a model version, built when a version is first checked against and
/// kept until the next one: the cell's procedures (and so its jobs) share one
/// ([`Procedure::with_scenes`]); a procedure on its own keeps its own.
#[derive(Default)]
pub struct SceneCache {
    latest: Mutex<Option<(u64, Arc<CollisionScene>)>>,
}

impl SceneCache {
    /// The collision scene of `model` (arm, end effector and environment from the scenario),
    /// from the cache when it holds `model`'s version.
    pub fn scene(
        &self,
        scenario: &Scenario,
        arm: &ArmModel,
        model: &TubesheetModel,
    ) -> Arc<CollisionScene> {
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((version, scene)) = latest.as_ref()
            && *version == model.version
        {
            return scene.clone();
        }
        let scene = Arc::new(CollisionScene::new(
            arm,
            &scenario.end_effector,
            &scenario.environment,
            model,
        ));
        *latest = Some((model.version, scene.clone()));
        scene
    }
}

/// How a guarded move reports itself, beyond its `trajectory` message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MoveSteps {
    /// As one motion of a procedure, whose own steps say what it is for.
    Quiet,
    /// As a job of its own (the `move` job): the check's verdict (`check`) and the motion
    /// (`motion`) are its steps.
    Logged,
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
    scenes: Arc<SceneCache>,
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
            scenes: Arc::new(SceneCache::default()),
            ws: Workspace::default(),
        }
    }

    /// Takes its collision scenes from `scenes` (the cell's, shared with every other job) in
    /// place of its own.
    pub fn with_scenes(mut self, scenes: Arc<SceneCache>) -> Self {
        self.scenes = scenes;
        self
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
        self.guarded(path, purpose, MoveSteps::Quiet)
    }

    /// The `move` job: a guarded move from where the arm is to `target` (purpose `move`), with
    /// the check's verdict and the motion logged as the job's `check` and `motion` steps.
    pub fn move_to_joints(&mut self, target: Joints) -> Result<Joints, Failure> {
        let from = io!(self.joints())?;
        self.guarded(&[from, target], "move", MoveSteps::Logged)
    }

    /// The guarded move (module docs): times `path`, checks it in the model, publishes it with
    /// its verdict and executes it only when it is free.
    fn guarded(
        &mut self,
        path: &[Joints],
        purpose: &str,
        steps: MoveSteps,
    ) -> Result<Joints, Failure> {
        let refused = |refusal| Failure::Refused {
            phase: purpose.into(),
            refusal,
        };
        let (v, a) = io!(self.limits());
        let trajectory =
            TimedTrajectory::new(path, &v, &a).map_err(|e| refused(MoveRefusal::Untimed(e)))?;
        let scene = self.scenes.scene(self.scenario, self.arm, &self.model);
        let check = scene
            .check_trajectory(
                &trajectory.waypoints,
                Some(&trajectory.times_s),
                DEFAULT_TOLERANCE_M,
            )
            .map_err(|e| refused(MoveRefusal::Unchecked(e)))?;
        io!(self.trajectory(purpose, &trajectory, &check));
        let verdict = match &check {
            TrajectoryCheck::Collision { collision, t, .. } => Err(MoveRefusal::Collision {
                collision: collision.clone(),
                t_s: *t,
            }),
            TrajectoryCheck::Free { .. } => Ok(()),
        };
        if steps == MoveSteps::Logged {
            let message = match &verdict {
                Err(refusal) => refusal.to_string(),
                Ok(()) => "collision check passed".into(),
            };
            self.event("check", &message, json!({"check": check, "progress": 0.1}));
        }
        verdict.map_err(refused)?;
        if steps == MoveSteps::Logged {
            let duration_s = trajectory.duration_s();
            self.event(
                "motion",
                &format!("moving for {duration_s:.2} s"),
                json!({"duration_s": duration_s, "progress": 0.2}),
            );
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::geometry::scenario::BoxObstacle;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A cell that reports the joints it was last moved to and records what it was told.
    struct RecordingCell {
        joints: Joints,
        limits: (Joints, Joints),
        events: Vec<(String, String, Value)>,
        trajectories: Vec<(String, TrajectoryCheck)>,
        follows: usize,
    }

    impl RecordingCell {
        fn at(joints: Joints) -> RecordingCell {
            RecordingCell {
                joints,
                limits: ([1.0; 6], [2.0; 6]),
                events: Vec::new(),
                trajectories: Vec::new(),
                follows: 0,
            }
        }
    }

    impl CellIo for RecordingCell {
        fn joints(&mut self) -> Result<Joints, Stop> {
            Ok(self.joints)
        }
        fn limits(&mut self) -> (Joints, Joints) {
            self.limits
        }
        fn follow(&mut self, trajectory: &TimedTrajectory) -> Result<Joints, Stop> {
            self.follows += 1;
            self.joints = *trajectory
                .waypoints
                .last()
                .ok_or(Stop::Device("empty".into()))?;
            Ok(self.joints)
        }
        fn read_triad(&mut self) -> Result<[Option<f64>; 3], Stop> {
            Err(Stop::Device("no triad in this cell".into()))
        }
        fn capture(&mut self) -> Result<Image, Stop> {
            Err(Stop::Device("no camera in this cell".into()))
        }
        fn event(&mut self, phase: &str, message: &str, data: Value) {
            self.events.push((phase.into(), message.into(), data));
        }
        fn trajectory(&mut self, purpose: &str, _: &TimedTrajectory, check: &TrajectoryCheck) {
            self.trajectories.push((purpose.into(), check.clone()));
        }
        fn model_changed(&mut self, _: &TubesheetModel, _: &ModelChange) {}
        fn confirm(&mut self, _: &str, _: Value) -> Result<bool, Stop> {
            Ok(false)
        }
    }

    fn cell() -> crate::setup::Cell {
        crate::setup::load_cell(None).expect("the built-in mock-up loads")
    }

    /// Joint 1 turned by `deg` from home.
    fn turned(s: &Scenario, deg: f64) -> Joints {
        let mut q = s.arm.home_rad;
        q[0] += deg.to_radians();
        q
    }

    #[test]
    fn the_move_job_logs_its_check_and_its_motion_then_moves() {
        let cell = cell();
        let s = &cell.scenario;
        let target = turned(s, 20.0);
        let mut io = RecordingCell::at(s.arm.home_rad);
        let camera = CameraCalibration::nominal(s);
        let mut p = Procedure::new(s, &cell.arm, s.nominal_model(), camera, &mut io);
        assert_eq!(p.move_to_joints(target), Ok(target));
        assert_eq!(p.stats.moves, 1);
        let phases: Vec<&str> = io.events.iter().map(|(p, _, _)| p.as_str()).collect();
        assert_eq!(phases, ["check", "motion"]);
        assert_eq!(io.events[0].1, "collision check passed");
        assert_eq!(io.events[0].2["check"]["result"], "free");
        assert_eq!(io.events[0].2["progress"], 0.1);
        assert!(
            io.events[1].1.starts_with("moving for "),
            "{:?}",
            io.events[1]
        );
        assert!(io.events[1].2["duration_s"].as_f64().unwrap() > 0.0);
        assert_eq!(io.trajectories.len(), 1);
        assert_eq!(io.trajectories[0].0, "move");
        assert_eq!(io.follows, 1);
    }

    #[test]
    fn a_procedure_s_guarded_move_adds_no_steps_of_its_own() {
        let cell = cell();
        let s = &cell.scenario;
        let mut io = RecordingCell::at(s.arm.home_rad);
        let camera = CameraCalibration::nominal(s);
        let mut p = Procedure::new(s, &cell.arm, s.nominal_model(), camera, &mut io);
        let path = [s.arm.home_rad, turned(s, 20.0)];
        assert_eq!(p.guarded_move(&path, "ranging"), Ok(path[1]));
        assert!(io.events.is_empty(), "{:?}", io.events);
        assert_eq!(io.trajectories.len(), 1);
        assert_eq!(io.trajectories[0].0, "ranging");
    }

    /// A 2 mm wall across joint 1's sweep: the move is refused with the contact, logged as the
    /// job's `check` step, and the arm is never given the motion.
    #[test]
    fn a_move_across_a_wall_is_refused_before_the_arm_is_given_it() {
        let cell = cell();
        let mut s = (*cell.scenario).clone();
        let mid = turned(&s, 25.0);
        let p_mid = cell.arm.forward(&mid).translation.vector;
        let radial = Vector3::new(p_mid.x, p_mid.y, 0.0).normalize();
        let rot = UnitQuaternion::rotation_between(&Vector3::x(), &radial).unwrap();
        s.environment.obstacles.push(BoxObstacle {
            name: "thin wall".into(),
            base_from_box: Isometry3::from_parts(p_mid.into(), rot),
            half_extents_m: Vector3::new(0.05, 0.001, 0.05),
        });
        let mut io = RecordingCell::at(s.arm.home_rad);
        let camera = CameraCalibration::nominal(&s);
        let mut p = Procedure::new(&s, &cell.arm, s.nominal_model(), camera, &mut io);
        let failure = p.move_to_joints(turned(&s, 50.0)).unwrap_err();
        let Failure::Refused {
            phase,
            refusal: MoveRefusal::Collision { collision, t_s },
        } = &failure
        else {
            panic!("expected a collision refusal, got {failure:?}");
        };
        assert_eq!(phase, "move");
        assert_eq!(collision.obstacle, "thin wall");
        assert!(*t_s > 0.0, "{t_s}");
        assert_eq!(io.follows, 0, "the arm was given the motion");
        let refusal = MoveRefusal::Collision {
            collision: collision.clone(),
            t_s: *t_s,
        };
        assert!(refusal.to_string().ends_with("the arm did not move"));
        assert_eq!(
            failure.reason(),
            format!("aborted in move: {refusal}"),
            "the reason a procedure's abort has always had"
        );
        assert_eq!(io.events.len(), 1, "{:?}", io.events);
        assert_eq!(
            (io.events[0].0.as_str(), io.events[0].1.clone()),
            ("check", refusal.to_string())
        );
        assert!(!io.trajectories[0].1.is_free());
    }

    #[test]
    fn a_path_the_arm_cannot_time_is_refused_untimed() {
        let cell = cell();
        let s = &cell.scenario;
        let mut io = RecordingCell::at(s.arm.home_rad);
        io.limits = ([0.0; 6], [0.0; 6]);
        let camera = CameraCalibration::nominal(s);
        let mut p = Procedure::new(s, &cell.arm, s.nominal_model(), camera, &mut io);
        match p.move_to_joints(turned(s, 20.0)) {
            Err(Failure::Refused {
                refusal: MoveRefusal::Untimed(_),
                ..
            }) => {}
            other => panic!("expected an untimed refusal, got {other:?}"),
        }
        assert_eq!(io.follows, 0);
        assert!(io.trajectories.is_empty());
    }

    #[test]
    fn the_scene_cache_builds_once_per_model_version() {
        let cell = cell();
        let s = &cell.scenario;
        let cache = SceneCache::default();
        let mut model = s.nominal_model();
        let first = cache.scene(s, &cell.arm, &model);
        assert!(Arc::ptr_eq(&first, &cache.scene(s, &cell.arm, &model)));
        model.version += 1;
        let next = cache.scene(s, &cell.arm, &model);
        assert!(!Arc::ptr_eq(&first, &next), "a new version, a new scene");
        assert!(Arc::ptr_eq(&next, &cache.scene(s, &cell.arm, &model)));
    }
}
