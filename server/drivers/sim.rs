//! The simulator behind the driver traits: the real arm (with its own kinematic errors and
//! joint-level repeatability noise), the triad and the camera, all reading the TRUE world.
//!
//! Time: simulated seconds advance with motion and sensing. [`SimClock::RealTime`] sleeps so
//! that simulated time runs at `speed` × wall time (serve); [`SimClock::AsFastAsPossible`]
//! never sleeps (trials, tests).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::watch;

use super::{
    Arm, BoxFuture, Camera, DeviceStatus, DriverError, GrayImage, Hardware, JointState,
    MotionOutcome, RangeTriad, TriadRaw,
};
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::sim::render::CameraRenderer;
use crate::sim::triad::{SimTriadReading, read_triad};
use crate::sim::world::TrueWorld;

/// How simulated time relates to wall time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimClock {
    RealTime { speed: f64 },
    AsFastAsPossible,
}

/// The simulated arm reaches full speed in half a second: its acceleration limit is this many
/// times its speed limit, per second.
pub const ACCEL_PER_SPEED_PER_S: f64 = 2.0;

/// Simulated seconds a triad reading and a camera frame take.
pub const TRIAD_READ_S: f64 = 0.05;
pub const CAMERA_CAPTURE_S: f64 = 0.1;

struct ArmState {
    t_s: f64,
    reported: Joints,
    /// Physical joints = reported + the repeatability error of the last motion.
    physical: Joints,
    error: Joints,
}

/// The simulated cell: truth, arm state and sensors, shared by the three drivers.
pub struct SimCell {
    pub world: Arc<TrueWorld>,
    renderer: CameraRenderer,
    /// The calibration target on its fixture (rendered where the camera sees it).
    target: crate::sim::render::TwoPlaneTarget,
    clock: SimClock,
    state: Mutex<ArmState>,
    states_tx: watch::Sender<JointState>,
    stop: AtomicBool,
    counter: AtomicU64,
    rng: Mutex<ChaCha8Rng>,
    /// Joint-state reporting rate while moving, Hz.
    pub rate_hz: f64,
    /// Every triad reading with its truth, for judging (never read by the engine).
    pub triad_log: Mutex<Vec<SimTriadReading>>,
    /// When the triad (0) and the camera (1) last reported, ms after `started` plus one
    /// (0: never), for [`crate::drivers::DeviceStatus`].
    seen: [AtomicU64; 2],
    started: std::time::Instant,
}

impl SimCell {
    /// A cell with the arm at `start` joints.
    pub fn new(
        world: TrueWorld,
        start: Joints,
        clock: SimClock,
    ) -> Result<Arc<SimCell>, crate::sim::render::RenderError> {
        let renderer = CameraRenderer::new(
            world.holes.clone(),
            world.face,
            world.lighting,
            crate::sim::render::Materials::default(),
        )?;
        let initial = JointState {
            t_s: 0.0,
            joints: start,
            moving: false,
        };
        let (states_tx, _) = watch::channel(initial);
        let seed = world.seed;
        Ok(Arc::new(SimCell {
            world: Arc::new(world),
            renderer,
            target: crate::sim::render::TwoPlaneTarget::report_default(),
            clock,
            state: Mutex::new(ArmState {
                t_s: 0.0,
                reported: start,
                physical: start,
                error: [0.0; 6],
            }),
            states_tx,
            stop: AtomicBool::new(false),
            counter: AtomicU64::new(0),
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed ^ 0x5349_4d41_524d)),
            rate_hz: 50.0,
            triad_log: Mutex::new(Vec::new()),
            seen: [AtomicU64::new(0), AtomicU64::new(0)],
            started: std::time::Instant::now(),
        }))
    }

    /// The drivers over this cell.
    pub fn hardware(self: &Arc<Self>) -> Hardware {
        Hardware {
            kind: "sim",
            arm: Arc::new(SimArm(self.clone())),
            triad: Arc::new(SimTriad(self.clone())),
            camera: Arc::new(SimCamera(self.clone())),
            faults: tokio::sync::broadcast::channel(16).0,
        }
    }

    fn saw(&self, device: usize) {
        let ms = self.started.elapsed().as_millis() as u64 + 1;
        self.seen[device].store(ms, Ordering::Relaxed);
    }

    /// A simulated device's link: always up; its age is since it last reported.
    fn status(&self, device: usize) -> DeviceStatus {
        let seen = self.seen[device].load(Ordering::Relaxed);
        let now = self.started.elapsed().as_millis() as u64 + 1;
        DeviceStatus::up((seen > 0).then(|| now.saturating_sub(seen)))
    }

    /// Simulated time now, s.
    pub fn now_s(&self) -> f64 {
        self.state.lock().map(|s| s.t_s).unwrap_or(0.0)
    }

    /// The arm's physical joints (truth).
    pub fn physical_joints(&self) -> Joints {
        self.state.lock().map(|s| s.physical).unwrap_or([0.0; 6])
    }

    /// The real arm's speed limits (URDF) and acceleration limits, rad/s and rad/s².
    pub fn limits(&self) -> (Joints, Joints) {
        let v = self.world.arm.velocity_limits_rad_s();
        (v, v.map(|x| ACCEL_PER_SPEED_PER_S * x))
    }

    /// Refuses a trajectory the real arm cannot follow: a waypoint past a joint limit, or a
    /// speed or acceleration above the arm's (checked at the control rate, 1 % slack for the
    /// difference quotients).
    fn check_limits(&self, trajectory: &TimedTrajectory) -> Result<(), String> {
        let joints = self.world.arm.joints();
        for (i, q) in trajectory.waypoints.iter().enumerate() {
            for (j, joint) in joints.iter().enumerate() {
                if q[j] < joint.lower_rad - 1e-9 || q[j] > joint.upper_rad + 1e-9 {
                    return Err(format!(
                        "waypoint {i}: {} at {:.2} deg is past its limits {:.1}..{:.1} deg",
                        joint.name,
                        q[j].to_degrees(),
                        joint.lower_rad.to_degrees(),
                        joint.upper_rad.to_degrees()
                    ));
                }
            }
        }
        let (v_max, a_max) = self.limits();
        let dt = 1.0 / self.rate_hz;
        let n = (trajectory.duration_s() / dt).ceil() as usize;
        let mut prev_v: Option<Joints> = None;
        for k in 1..=n {
            let (t0, t1) = ((k - 1) as f64 * dt, k as f64 * dt);
            let (q0, q1) = (trajectory.sample(t0), trajectory.sample(t1));
            let mut v = [0.0; 6];
            for j in 0..6 {
                v[j] = (q1[j] - q0[j]) / dt;
                if v[j].abs() > v_max[j] * 1.01 {
                    return Err(format!(
                        "{} would move at {:.1} deg/s, above its {:.1} deg/s",
                        joints[j].name,
                        v[j].abs().to_degrees(),
                        v_max[j].to_degrees()
                    ));
                }
                if let Some(p) = prev_v {
                    let a = (v[j] - p[j]) / dt;
                    if a.abs() > a_max[j] * 1.01 {
                        return Err(format!(
                            "{} would accelerate at {:.1} deg/s², above its {:.1} deg/s²",
                            joints[j].name,
                            a.abs().to_degrees(),
                            a_max[j].to_degrees()
                        ));
                    }
                }
            }
            prev_v = Some(v);
        }
        Ok(())
    }

    async fn wait(&self, sim_s: f64) {
        if let SimClock::RealTime { speed } = self.clock
            && speed > 0.0
        {
            tokio::time::sleep(std::time::Duration::from_secs_f64(sim_s / speed)).await;
        }
    }

    fn advance(&self, dt: f64) -> f64 {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.t_s += dt;
        s.t_s
    }

    fn next_seed(&self) -> u64 {
        self.world.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ self.counter.fetch_add(1, Ordering::Relaxed)
    }
}

struct SimArm(Arc<SimCell>);
struct SimTriad(Arc<SimCell>);
struct SimCamera(Arc<SimCell>);

impl Arm for SimArm {
    fn state(&self) -> JointState {
        *self.0.states_tx.borrow()
    }

    fn subscribe(&self) -> watch::Receiver<JointState> {
        self.0.states_tx.subscribe()
    }

    fn follow(
        &self,
        trajectory: TimedTrajectory,
    ) -> BoxFuture<'_, Result<MotionOutcome, DriverError>> {
        Box::pin(async move {
            let cell = &self.0;
            if cell.stop.load(Ordering::SeqCst) {
                return Err(DriverError::Refused(
                    "the arm is stopped (e-stop); reset it first".into(),
                ));
            }
            let start = cell.state.lock().map(|s| s.reported).unwrap_or([0.0; 6]);
            let first = trajectory.waypoints[0];
            let off = (0..6)
                .map(|j| (first[j] - start[j]).abs())
                .fold(0.0, f64::max);
            if off > 1e-6 {
                return Err(DriverError::Refused(format!(
                    "trajectory starts {off:.2e} rad away from the arm's joints"
                )));
            }
            cell.check_limits(&trajectory)
                .map_err(DriverError::Refused)?;
            // The repeatability error of this motion, reached progressively as it runs.
            let sigma = cell.world.scenario.arm.joint_repeatability_rad;
            let (old_error, new_error) = {
                let mut rng = cell.rng.lock().unwrap_or_else(|p| p.into_inner());
                let mut e = [0.0; 6];
                for v in e.iter_mut() {
                    let u1: f64 = rng.random::<f64>().max(1e-300);
                    let u2: f64 = rng.random();
                    *v = sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                }
                (cell.state.lock().map(|s| s.error).unwrap_or([0.0; 6]), e)
            };
            let duration = trajectory.duration_s();
            let dt = 1.0 / cell.rate_hz;
            let steps = (duration / dt).ceil().max(1.0) as usize;
            for k in 1..=steps {
                let t = (k as f64 * dt).min(duration);
                cell.wait(t - (k - 1) as f64 * dt).await;
                let stopped = cell.stop.load(Ordering::SeqCst);
                let q = trajectory.sample(t);
                let frac = if duration > 0.0 { t / duration } else { 1.0 };
                let now = {
                    let mut s = cell.state.lock().unwrap_or_else(|p| p.into_inner());
                    s.t_s += dt.min(duration);
                    s.reported = q;
                    for j in 0..6 {
                        s.error[j] = old_error[j] + frac * (new_error[j] - old_error[j]);
                        s.physical[j] = q[j] + s.error[j];
                    }
                    s.t_s
                };
                let moving = k < steps && !stopped;
                cell.states_tx.send_replace(JointState {
                    t_s: now,
                    joints: q,
                    moving,
                });
                if stopped {
                    return Ok(MotionOutcome::Stopped {
                        joints: q,
                        t_s: now,
                    });
                }
            }
            Ok(MotionOutcome::Completed {
                joints: trajectory.sample(duration),
            })
        })
    }

    fn stop(&self) {
        self.0.stop.store(true, Ordering::SeqCst);
    }

    fn reset_stop(&self) {
        self.0.stop.store(false, Ordering::SeqCst);
    }

    fn limits(&self) -> (Joints, Joints) {
        self.0.limits()
    }

    fn status(&self) -> DeviceStatus {
        // The simulated arm is in process: its state is always fresh.
        DeviceStatus::up(Some(0))
    }
}

impl RangeTriad for SimTriad {
    fn read(&self) -> BoxFuture<'_, Result<TriadRaw, DriverError>> {
        Box::pin(async move {
            let cell = &self.0;
            cell.wait(TRIAD_READ_S).await;
            let physical = cell.physical_joints();
            let flange = cell.world.base_from_flange(&physical);
            let reading = read_triad(&cell.world, &flange, cell.next_seed());
            let t_s = cell.advance(TRIAD_READ_S);
            let ranges_m = reading.ranges_m;
            cell.triad_log
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(reading);
            cell.saw(0);
            Ok(TriadRaw { t_s, ranges_m })
        })
    }

    fn status(&self) -> DeviceStatus {
        self.0.status(0)
    }
}

impl Camera for SimCamera {
    fn capture(&self) -> BoxFuture<'_, Result<GrayImage, DriverError>> {
        Box::pin(async move {
            let cell = &self.0;
            cell.wait(CAMERA_CAPTURE_S).await;
            let physical = cell.physical_joints();
            let frame = cell
                .world
                .capture(&cell.renderer, &cell.target, &physical, cell.next_seed())
                .map_err(|e| DriverError::Io(format!("simulated camera: {e}")))?;
            let t_s = cell.advance(CAMERA_CAPTURE_S);
            cell.saw(1);
            Ok(GrayImage {
                t_s,
                width: frame.width,
                height: frame.height,
                pixels: frame.pixels,
            })
        })
    }

    fn status(&self) -> DeviceStatus {
        self.0.status(1)
    }
}
