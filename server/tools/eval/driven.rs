//! Trials through the drivers (`trial --hardware sim|emulated`): the simulated cell behind the
//! driver traits, in process (`sim`, as `serve` runs it), or behind the wire (`emulated`: the
//! arm controller and the range-sensor box emulated on pseudo-terminals, the camera at an HTTP
//! snapshot URL, read by the serial and network drivers, as `serve --hardware serial` against
//! `tubedock emulate cell` runs). The same seed gives the same true world, the same draws and so
//! the same outcome either way: the wire adds latency, not error (binary64 on the wire, PNG
//! lossless).
//!
//! Judged as the direct trial is: every motion executed is checked against the truth (the path
//! through the commanded waypoints from where the true arm was to where it landed), and the
//! pegs against their true holes at the end.

use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;

use super::trial::{
    JudgedIo, TrialError, TrialHardware, TrialRun, check_truth, run_on, run_trial, truth_model,
};
use crate::docking::procedure::{CellIo, Image, Stop};
use crate::drivers::serial::arm::SerialArm;
use crate::drivers::serial::line::Opener;
use crate::drivers::serial::triad::SerialTriad;
use crate::drivers::sim::{SimCell, SimClock};
use crate::drivers::{Hardware, MotionOutcome};
use crate::engine::collision::{CollisionScene, TrajectoryCheck};
use crate::engine::geometry::TubesheetModel;
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::setup::Cell;
use crate::sim::emulator::cell::{EmulateOptions, EmulatedCell};
use crate::sim::world::TrueWorld;

/// How long the drivers have to find the emulated devices.
const CONNECT: Duration = Duration::from_secs(5);

/// The cell of one run, reached through its drivers.
struct DriverIo {
    sim: Arc<SimCell>,
    hardware: Hardware,
    runtime: tokio::runtime::Handle,
    truth_scene: CollisionScene,
    contact: Option<String>,
}

fn device(e: crate::drivers::DriverError, what: &str) -> Stop {
    Stop::Device(format!("{what}: {e}"))
}

impl CellIo for DriverIo {
    fn joints(&mut self) -> Result<Joints, Stop> {
        Ok(self.hardware.arm.state().joints)
    }

    fn limits(&mut self) -> (Joints, Joints) {
        self.hardware.arm.limits()
    }

    fn follow(&mut self, trajectory: &TimedTrajectory) -> Result<Joints, Stop> {
        let start = self.sim.physical_joints();
        let outcome = self
            .runtime
            .block_on(self.hardware.arm.follow(trajectory.clone()))
            .map_err(|e| device(e, "the arm's motion failed"))?;
        let end = match outcome {
            MotionOutcome::Completed { joints } => joints,
            MotionOutcome::Stopped { t_s, .. } => {
                return Err(Stop::Device(format!(
                    "the arm stopped at {t_s:.2} s before the end of the motion"
                )));
            }
        };
        let mut path = trajectory.waypoints.clone();
        path[0] = start;
        if let Some(last) = path.last_mut() {
            *last = self.sim.physical_joints();
        }
        check_truth(&self.truth_scene, &path, &mut self.contact)?;
        Ok(end)
    }

    fn read_triad(&mut self) -> Result<[Option<f64>; 3], Stop> {
        let raw = self
            .runtime
            .block_on(self.hardware.triad.read())
            .map_err(|e| device(e, "range triad"))?;
        Ok(raw.ranges_m)
    }

    fn capture(&mut self) -> Result<Image, Stop> {
        let img = self
            .runtime
            .block_on(self.hardware.camera.capture())
            .map_err(|e| device(e, "camera"))?;
        Ok(Image {
            width: img.width,
            height: img.height,
            pixels: img.pixels,
        })
    }

    fn event(&mut self, _phase: &str, _message: &str, _data: Value) {}

    fn trajectory(&mut self, _: &str, _: &TimedTrajectory, _: &TrajectoryCheck) {}

    fn model_changed(&mut self, _: &TubesheetModel, _: &ModelChange) {}

    fn confirm(&mut self, _prompt: &str, _data: Value) -> Result<bool, Stop> {
        Ok(true)
    }
}

impl JudgedIo for DriverIo {
    fn sim_s(&self) -> f64 {
        self.sim.now_s()
    }
    fn physical(&self) -> Joints {
        self.sim.physical_joints()
    }
    fn take_contact(&mut self) -> Option<String> {
        self.contact.take()
    }
}

/// How a run is played on `hardware` (for [`super::trial::bench_trial`]).
pub fn runner(
    hardware: TrialHardware,
) -> impl Fn(&Cell, u64, Option<f64>) -> Result<TrialRun, TrialError> + Sync {
    move |cell, seed, bow_deg| match hardware {
        TrialHardware::Direct => run_trial(cell, seed, bow_deg),
        driven => run_driven(cell, seed, bow_deg, driven),
    }
}

/// One run through the drivers: `Sim` or `Emulated`.
pub fn run_driven(
    cell: &Cell,
    seed: u64,
    bow_deg: Option<f64>,
    hardware: TrialHardware,
) -> Result<TrialRun, TrialError> {
    let world = TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, seed, bow_deg)?;
    let mut ee = world.scenario.end_effector.clone();
    ee.plate_from_camera = world.plate_from_camera;
    let truth_scene = CollisionScene::new(
        &world.arm,
        &ee,
        &world.scenario.environment,
        &truth_model(&world)?,
    );
    let home = world.scenario.arm.home_rad;
    let sim = SimCell::new(world, home, SimClock::AsFastAsPossible)?;
    // One worker keeps the drivers' lines served (heartbeats, answers) while the procedure
    // computes on this thread.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| TrialError::Hardware(format!("cannot start a runtime: {e}")))?;
    let (hardware, emulator) = match hardware {
        TrialHardware::Direct | TrialHardware::Sim => (sim.hardware(), None),
        TrialHardware::Emulated => runtime.block_on(wire(&sim))?,
    };
    let mut io = DriverIo {
        sim: sim.clone(),
        hardware,
        runtime: runtime.handle().clone(),
        truth_scene,
        contact: None,
    };
    let world = sim.world.clone();
    let run = run_on(cell, &world, &mut io);
    drop(io);
    drop(emulator);
    runtime.shutdown_timeout(Duration::from_secs(1));
    run
}

/// The emulated devices on `sim`, and the drivers connected to them.
async fn wire(sim: &Arc<SimCell>) -> Result<(Hardware, Option<EmulatedCell>), TrialError> {
    let failed = |e: String| TrialError::Hardware(e);
    let emulator = EmulatedCell::start(
        sim,
        EmulateOptions {
            arm: true,
            triad: true,
            camera: true,
            ..EmulateOptions::default()
        },
    )
    .await
    .map_err(|e| failed(format!("cannot start the emulated cell: {e}")))?;
    let a = &emulator.announcement;
    let (Some(arm), Some(triad), Some(url)) = (&a.arm, &a.triad, &a.camera_url) else {
        return Err(failed("the emulated cell lacks a device".into()));
    };
    let faults = tokio::sync::broadcast::channel(16).0;
    let path = |p: &std::path::Path, baud| Opener::Path {
        path: p.to_path_buf(),
        baud,
    };
    let arm = SerialArm::open(path(arm, crate::config::DEFAULT_ARM_BAUD), faults.clone());
    let triad = SerialTriad::open(
        path(triad, crate::config::DEFAULT_TRIAD_BAUD),
        faults.clone(),
    );
    let camera = crate::drivers::http_camera::HttpCamera::new(url, Duration::from_secs(30))
        .map_err(|e| failed(e.to_string()))?;
    arm.wait_ready(CONNECT)
        .await
        .map_err(|e| failed(format!("the emulated arm: {e}")))?;
    triad
        .wait_ready(CONNECT)
        .await
        .map_err(|e| failed(format!("the emulated triad: {e}")))?;
    Ok((
        Hardware {
            kind: "serial",
            arm: Arc::new(arm),
            triad: Arc::new(triad),
            camera: Arc::new(camera),
            faults,
        },
        Some(emulator),
    ))
}
