//! Hardware drivers: the traits the docking procedures talk to, and their implementations —
//! the simulator ([`sim`]), the serial devices ([`serial`]: the arm controller and the
//! range-sensor box) and the network camera ([`http_camera`]). Nothing above this module knows
//! which it talks to; each reports its link ([`DeviceStatus`]) and its faults ([`DeviceFault`]).
//!
//! Units: joints in radians, ranges in metres, time in seconds of the hardware's clock (for the
//! simulator, simulated time).

pub mod http_camera;
pub mod serial;
pub mod sim;

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use serde::Serialize;
use tokio::sync::{broadcast, watch};

use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
pub use crate::protocol::{DeviceStatus, Devices, LinkState};

/// A boxed future, so the traits stay object-safe.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// A driver could not do what it was asked.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error("the device did not answer within {seconds} s")]
    Timeout { seconds: f64 },
    #[error("device I/O failed: {0}")]
    Io(String),
    #[error("device sent something unexpected: {0}")]
    Protocol(String),
    #[error("the device refused: {0}")]
    Refused(String),
}

/// The arm's reported joint state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointState {
    /// Hardware clock, s.
    pub t_s: f64,
    pub joints: Joints,
    pub moving: bool,
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum MotionOutcome {
    Completed {
        joints: Joints,
    },
    /// Stopped before the end (e-stop or cancel), at these joints.
    Stopped {
        joints: Joints,
        t_s: f64,
    },
}

/// The six-axis arm.
pub trait Arm: Send + Sync {
    /// The latest reported state.
    fn state(&self) -> JointState;
    /// Joint states as they are reported (at the driver's fixed rate while moving).
    fn subscribe(&self) -> watch::Receiver<JointState>;
    /// Follows a timed trajectory that starts at the current joints; resolves when it ends or
    /// is stopped.
    fn follow(
        &self,
        trajectory: TimedTrajectory,
    ) -> BoxFuture<'_, Result<MotionOutcome, DriverError>>;
    /// Stops now (e-stop): the motion in progress ends at the next control step.
    fn stop(&self);
    /// Clears a stop so that motions are accepted again.
    fn reset_stop(&self);
    /// Speed and acceleration limits per joint (rad/s, rad/s²) that `follow` accepts.
    fn limits(&self) -> (Joints, Joints);
    /// The link to the controller.
    fn status(&self) -> DeviceStatus;
}

/// One reading of the three range sensors: metres, `None` = no echo.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TriadRaw {
    pub t_s: f64,
    pub ranges_m: [Option<f64>; 3],
}

/// The triad of range sensors.
pub trait RangeTriad: Send + Sync {
    fn read(&self) -> BoxFuture<'_, Result<TriadRaw, DriverError>>;
    /// The link to the sensor box.
    fn status(&self) -> DeviceStatus;
}

/// An 8-bit grayscale image, row-major; pixel (0,0) top-left.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub t_s: f64,
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// The camera on the plate.
pub trait Camera: Send + Sync {
    fn capture(&self) -> BoxFuture<'_, Result<GrayImage, DriverError>>;
    /// The link to the camera.
    fn status(&self) -> DeviceStatus;
}

/// A device that failed on its own (its line lost, a fault it reported), as a driver tells
/// the runtime, which stops the cell for it (e-stop latched, audited).
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceFault {
    /// `arm`, `triad` or `camera`.
    pub device: &'static str,
    pub reason: String,
    /// When the driver saw it (before it failed the call waiting on the device).
    pub at: std::time::Instant,
}

/// The hardware a server or trial runs with.
#[derive(Clone)]
pub struct Hardware {
    pub kind: &'static str,
    pub arm: Arc<dyn Arm>,
    pub triad: Arc<dyn RangeTriad>,
    pub camera: Arc<dyn Camera>,
    /// Faults the drivers report (none from the simulator).
    pub faults: broadcast::Sender<DeviceFault>,
}

impl Hardware {
    /// Each device's link state.
    pub fn devices(&self) -> Devices {
        Devices {
            arm: self.arm.status(),
            triad: self.triad.status(),
            camera: self.camera.status(),
        }
    }
}

impl DeviceStatus {
    /// A link that is up, nothing counted.
    pub fn up(last_frame_age_ms: Option<u64>) -> DeviceStatus {
        DeviceStatus {
            link: LinkState::Up,
            why: None,
            last_frame_age_ms,
            errors: Default::default(),
        }
    }
}
