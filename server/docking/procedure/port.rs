//! The procedures' I/O port: what a procedure needs of the cell ([`CellIo`]), the images it
//! receives ([`Image`]) and how the cell stops it from outside ([`Stop`]). The job runner
//! implements it over the async drivers (`docking::job_io`), `tubedock trial` over the
//! simulator's truth.

use serde_json::Value;

use crate::engine::collision::TrajectoryCheck;
use crate::engine::geometry::TubesheetModel;
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;

/// How the cell stopped a procedure from outside: the procedure ends at once.
#[derive(Debug, Clone, PartialEq)]
pub enum Stop {
    /// The operator (or the lease) cancelled; the arm stopped where it was.
    Cancelled(String),
    /// E-stop.
    Estop(String),
    /// A device failed.
    Device(String),
}

/// An image as the camera delivered it (8-bit grey, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// What a procedure needs of the cell. Every call may block (hardware); the procedure's own
/// compute time is measured without them.
pub trait CellIo {
    /// The joints the arm reports now.
    fn joints(&mut self) -> Result<Joints, Stop>;
    /// The arm's velocity and acceleration limits (rad/s, rad/s²).
    fn limits(&mut self) -> (Joints, Joints);
    /// Executes a checked trajectory; returns the joints reported at its end.
    fn follow(&mut self, trajectory: &TimedTrajectory) -> Result<Joints, Stop>;
    /// One triad reading (`None` = no echo).
    fn read_triad(&mut self) -> Result<[Option<f64>; 3], Stop>;
    /// One image.
    fn capture(&mut self) -> Result<Image, Stop>;
    /// A step of the procedure, for the job log and the viewer.
    fn event(&mut self, phase: &str, message: &str, data: Value);
    /// A planned trajectory and its check, before it runs (or instead, when it fails).
    fn trajectory(&mut self, purpose: &str, trajectory: &TimedTrajectory, check: &TrajectoryCheck);
    /// A new model version (persist it, publish it).
    fn model_changed(&mut self, model: &TubesheetModel, change: &ModelChange);
    /// An operator prompt; `Ok(true)` to go on.
    fn confirm(&mut self, prompt: &str, data: Value) -> Result<bool, Stop>;
}
