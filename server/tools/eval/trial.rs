//! `tubedock trial`: full autodocks on randomised true worlds, judged against the truth.
//!
//! Each run draws its own true world ([`TrueWorld::draw`]: the sheet's height, attitude and
//! bow, every hole's position, status and frayed rim, the camera's intrinsics and mounting,
//! the arm's zero offsets and link lengths, the calibration fixture's placement). The cell is
//! played here, synchronously and as fast as the machine allows: the arm lands at the
//! commanded joints plus its repeatability (`N(0, σ²)` per joint) and reports the commanded
//! ones; the TRUE arm's kinematics place the sensors; the triad reads the true face; the camera
//! renders the truth with the true camera. The engine ([`Procedure`]) sees only those readings.
//!
//! A run: the calibrate procedure (prompts accepted), then autodock with that calibration on
//! the scenario's nominal model.
//!
//! # Judging (the truth)
//! - Every executed motion is checked against the truth with the same continuous checker
//!   ([`CollisionScene`]) built from the TRUE arm and a model of the true sheet: the true
//!   local plane at the site (the bowed face replaced by its tangent plane there, which it
//!   leaves by at most about 0.3 mm at the pegs' holes on the report's 2° bow), the true hole
//!   positions and statuses near the site, tolerance 0.1 mm. Any contact is a truth
//!   **collision**, and the run ends there.
//! - At full depth, for each peg and its hole (true entry point and true axis, the face
//!   normal there): the lateral error of the peg's axis from the hole's axis at the entry
//!   (`lateral_err_mm`, must be within the chamfer's capture, hole radius − tip radius) and at
//!   the peg tip's depth (must be within the radial clearance, hole radius − peg radius).
//! - `docked`: the procedure finished, no contact, every peg within both limits. `aborted`:
//!   the procedure stopped and said why (grouped by reason, digits replaced by `#`).
//! - `camera_mount_err_mm`: for each calibrated run, how far the calibrated mount puts the
//!   point on the camera's axis at the docking standoff from where the true mount puts it
//!   (the calibration's own error, before vision and the arm add theirs).
//!
//! Times: `sim_cycle_s` is the dock's simulated time (motion + sensor reads, calibration
//! excluded), `compute_ms` the engine's own time in the dock (everything outside the cell's
//! calls: sensing, estimation, vision, planning, collision checks; rendering and the truth
//! checks excluded); both are timings that differ from run to run (`compute_ms*` and
//! `calibration_compute_ms_mean` are wall-clock), everything else is the same for the same
//! seed. Units in the report: mm, s, ms.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::{Point3, Vector2, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_json::Value;

use crate::docking::procedure::{CameraCalibration, CellIo, Failure, Image, Procedure, Stop};
use crate::drivers::sim::{ACCEL_PER_SPEED_PER_S, CAMERA_CAPTURE_S, TRIAD_READ_S};
use crate::engine::collision::{CollisionScene, TrajectoryCheck};
use crate::engine::geometry::tubesheet::{HoleEstimate, HoleUpdate, ModelChange, PlaneEstimate};
use crate::engine::geometry::{HoleId, Scenario, TubesheetModel};
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::TimedTrajectory;
use crate::setup::Cell;
use crate::sim::render::{CameraRenderer, Materials, RenderError, TwoPlaneTarget};
use crate::sim::triad::read_triad;
use crate::sim::world::{TrueWorld, WorldError, model_status};
use crate::tools::Report;
use crate::tools::eval::range_sim::gaussian;
use crate::tools::eval::{ArgumentError, check_count_and_bow};

/// Why a trial could not be run or judged (a run that aborts or collides is an outcome, not
/// an error).
#[derive(Debug, thiserror::Error)]
pub enum TrialError {
    #[error(transparent)]
    Argument(#[from] ArgumentError),
    #[error(transparent)]
    World(#[from] WorldError),
    /// The simulated camera could not be set up.
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error("the true face has no local plane at the site")]
    NoLocalPlane,
    #[error("{0} is not on the true sheet")]
    HoleNotOnSheet(HoleId),
    /// A peg's axis lies in the face's plane: no lateral error can be measured.
    #[error("peg parallel to the face")]
    PegParallel,
    #[error("a trial thread panicked")]
    ThreadPanicked,
    #[error("run {0} did not finish")]
    Unfinished(usize),
    /// The drivers or the emulated devices could not be set up.
    #[error("{0}")]
    Hardware(String),
}

/// Tolerance of the truth's continuous check, m.
const TRUTH_TOLERANCE_M: f64 = 0.1e-3;

/// A model of the true sheet for the truth's collision check (module docs).
pub(crate) fn truth_model(world: &TrueWorld) -> Result<TubesheetModel, TrialError> {
    let s = &world.scenario;
    let site = s.docking.site;
    let (h, roll, pitch) = world
        .local_plane_at_site(&site)
        .ok_or(TrialError::NoLocalPlane)?;
    let nominal = s.nominal_model();
    let planed = nominal.apply(&ModelChange::Plane {
        plane: PlaneEstimate {
            height_m: h,
            roll_rad: roll,
            pitch_rad: pitch,
            covariance: nalgebra::Matrix3::identity() * 1e-12,
        },
        source: "truth".into(),
    });
    let ts_from_base = planed.base_from_tubesheet().inverse();
    let centre = site
        .iter()
        .filter_map(|id| s.grid.nominal(*id))
        .fold(Vector2::zeros(), |a, p| a + p / 4.0);
    let mut updates = Vec::new();
    for id in s.grid.holes_near(centre, 0.3) {
        let (Some((entry, _)), Some(th), Some(n)) = (
            world.hole_entry_in_base(id),
            world.hole(id),
            s.grid.nominal(id),
        ) else {
            continue;
        };
        let p = ts_from_base * entry;
        updates.push(HoleUpdate {
            hole: id,
            estimate: HoleEstimate {
                offset_m: Vector2::new(p.x, p.y) - n,
                covariance: nalgebra::Matrix2::identity() * 1e-12,
                status: model_status(th.status),
            },
        });
    }
    Ok(planed.apply(&ModelChange::Holes {
        updates,
        source: "truth".into(),
    }))
}

/// The simulated cell of one run, played synchronously.
struct TrialIo<'w> {
    world: &'w TrueWorld,
    renderer: CameraRenderer,
    target: TwoPlaneTarget,
    truth_scene: CollisionScene,
    reported: Joints,
    physical: Joints,
    rng: ChaCha8Rng,
    sigma: f64,
    sim_s: f64,
    contact: Option<String>,
}

impl<'w> TrialIo<'w> {
    fn new(world: &'w TrueWorld, seed: u64) -> Result<Self, TrialError> {
        let s = &world.scenario;
        let renderer = CameraRenderer::new(
            world.holes.clone(),
            world.face,
            world.lighting,
            Materials::default(),
        )?;
        let mut ee = s.end_effector.clone();
        ee.plate_from_camera = world.plate_from_camera;
        let truth_scene =
            CollisionScene::new(&world.arm, &ee, &s.environment, &truth_model(world)?);
        Ok(TrialIo {
            world,
            renderer,
            target: TwoPlaneTarget::report_default(),
            truth_scene,
            reported: s.arm.home_rad,
            physical: s.arm.home_rad,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7472_6961_6c73),
            sigma: s.arm.joint_repeatability_rad,
            sim_s: 0.0,
            contact: None,
        })
    }
}

impl CellIo for TrialIo<'_> {
    fn joints(&mut self) -> Result<Joints, Stop> {
        Ok(self.reported)
    }

    fn limits(&mut self) -> (Joints, Joints) {
        let v = self.world.arm.velocity_limits_rad_s();
        (v, v.map(|x| ACCEL_PER_SPEED_PER_S * x))
    }

    fn follow(&mut self, trajectory: &TimedTrajectory) -> Result<Joints, Stop> {
        let end = *trajectory
            .waypoints
            .last()
            .ok_or(Stop::Device("empty trajectory".into()))?;
        let mut physical_end = end;
        for q in physical_end.iter_mut() {
            *q += self.sigma * gaussian(&mut self.rng);
        }
        // The true arm along the path: from where it physically is, through the commanded
        // waypoints, to where it physically lands.
        let mut path = trajectory.waypoints.clone();
        path[0] = self.physical;
        if let Some(last) = path.last_mut() {
            *last = physical_end;
        }
        check_truth(&self.truth_scene, &path, &mut self.contact)?;
        self.sim_s += trajectory.duration_s();
        self.reported = end;
        self.physical = physical_end;
        Ok(end)
    }

    fn read_triad(&mut self) -> Result<[Option<f64>; 3], Stop> {
        self.sim_s += TRIAD_READ_S;
        let flange = self.world.base_from_flange(&self.physical);
        Ok(read_triad(self.world, &flange, self.rng.random()).ranges_m)
    }

    fn capture(&mut self) -> Result<Image, Stop> {
        self.sim_s += CAMERA_CAPTURE_S;
        let frame = self
            .world
            .capture(
                &self.renderer,
                &self.target,
                &self.physical,
                self.rng.random(),
            )
            .map_err(|e| Stop::Device(format!("simulated camera: {e}")))?;
        Ok(Image {
            width: frame.width,
            height: frame.height,
            pixels: frame.pixels,
        })
    }

    fn event(&mut self, _phase: &str, _message: &str, _data: Value) {}

    fn trajectory(&mut self, _: &str, _: &TimedTrajectory, _: &TrajectoryCheck) {}

    fn model_changed(&mut self, _: &TubesheetModel, _: &ModelChange) {}

    fn confirm(&mut self, _prompt: &str, _data: Value) -> Result<bool, Stop> {
        Ok(true)
    }
}

/// Checks an executed path (the true arm's) against the truth; a contact is kept in `contact`
/// and ends the run.
pub(crate) fn check_truth(
    scene: &CollisionScene,
    path: &[Joints],
    contact: &mut Option<String>,
) -> Result<(), Stop> {
    match scene.check_trajectory(path, None, TRUTH_TOLERANCE_M) {
        Ok(TrajectoryCheck::Free { .. }) => Ok(()),
        Ok(TrajectoryCheck::Collision { collision, .. }) => {
            let what = format!(
                "{} touched {} ({:.2} mm deep)",
                collision.link,
                collision.obstacle,
                collision.depth_m * 1e3
            );
            *contact = Some(what.clone());
            Err(Stop::Device(format!("truth collision: {what}")))
        }
        Err(e) => {
            *contact = Some(format!("truth check failed: {e}"));
            Err(Stop::Device(format!("truth check failed: {e}")))
        }
    }
}

/// One run's outcome.
#[derive(Debug, Clone, Default)]
pub struct TrialRun {
    pub docked: bool,
    pub collision: Option<String>,
    pub abort: Option<String>,
    /// Largest over the pegs of the lateral error at the hole entry, m.
    pub lateral_err_m: Option<f64>,
    /// Largest over the pegs of the lateral error at the peg tip's depth, m.
    pub depth_err_m: Option<f64>,
    pub readings: usize,
    pub images: usize,
    pub sim_cycle_s: f64,
    pub compute_ms: f64,
    pub calibration_compute_ms: f64,
    /// How far the calibrated camera puts the point on its optical axis at the docking
    /// standoff from where the true camera's is (intrinsics aside: the mount alone), m.
    pub mount_err_m: Option<f64>,
    /// Simulated time of the calibrate procedure, s (0 when it did not finish).
    pub calibration_sim_s: f64,
}

/// Lateral error of a peg axis (point `o`, unit direction `d`) from a hole axis (entry `p`,
/// unit axis `n`) in the plane through `p + depth·n` normal to `n`.
fn lateral_error(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    p: &Point3<f64>,
    n: &Vector3<f64>,
    depth: f64,
) -> Option<f64> {
    let q = p + n * depth;
    let denom = d.dot(n);
    if denom.abs() < 1e-9 {
        return None;
    }
    let t = (q - o).dot(n) / denom;
    let x = o + d * t;
    let e = x - q;
    Some((e - n * e.dot(n)).norm())
}

/// Judges the docked pose against the truth: (entry error, depth error), worst peg each.
fn judge(world: &TrueWorld, physical: &Joints) -> Result<(f64, f64), TrialError> {
    let s = &world.scenario;
    let ee = &s.end_effector;
    let base_from_plate = world.base_from_flange(physical) * ee.flange_from_plate;
    let axis = base_from_plate * Vector3::z();
    let mut worst = (0.0f64, 0.0f64);
    for (i, id) in s.docking.site.iter().enumerate() {
        let origin = base_from_plate * Point3::new(ee.pegs[i].x, ee.pegs[i].y, 0.0);
        let (p, n) = world
            .hole_entry_in_base(*id)
            .ok_or(TrialError::HoleNotOnSheet(*id))?;
        // The hole axis points into the sheet, as the pegs do.
        let n = if n.dot(&axis) < 0.0 { -n } else { n };
        let entry = lateral_error(&origin, &axis, &p, &n, 0.0).ok_or(TrialError::PegParallel)?;
        let depth = s.docking.insertion_depth_m;
        let deep = lateral_error(&origin, &axis, &p, &n, depth).ok_or(TrialError::PegParallel)?;
        worst = (worst.0.max(entry), worst.1.max(deep));
    }
    Ok(worst)
}

/// Runs one trial on the world drawn from `seed`.
pub fn run_trial(cell: &Cell, seed: u64, bow_deg: Option<f64>) -> Result<TrialRun, TrialError> {
    let world = TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, seed, bow_deg)?;
    let mut io = TrialIo::new(&world, seed)?;
    run_on(cell, &world, &mut io)
}

/// A cell a run is played on, and what the judge reads of it.
pub(crate) trait JudgedIo: CellIo {
    /// Simulated seconds so far.
    fn sim_s(&self) -> f64;
    /// Where the true arm is.
    fn physical(&self) -> Joints;
    /// The truth collision that ended the run, if one did.
    fn take_contact(&mut self) -> Option<String>;
}

impl JudgedIo for TrialIo<'_> {
    fn sim_s(&self) -> f64 {
        self.sim_s
    }
    fn physical(&self) -> Joints {
        self.physical
    }
    fn take_contact(&mut self) -> Option<String> {
        self.contact.take()
    }
}

/// One run on `io`: calibrate, then autodock with that calibration, judged on `world`.
pub(crate) fn run_on<I: JudgedIo>(
    cell: &Cell,
    world: &TrueWorld,
    io: &mut I,
) -> Result<TrialRun, TrialError> {
    let s: &Scenario = &cell.scenario;
    let mut run = TrialRun::default();
    let outcome = (|| -> Result<_, Failure> {
        let camera = {
            let mut p = Procedure::new(
                s,
                &cell.arm,
                s.nominal_model(),
                CameraCalibration::nominal(s),
                &mut *io,
            );
            let report = p.calibrate()?;
            run.calibration_compute_ms = report.stats.compute_ms;
            let truth = s.end_effector.flange_from_plate * world.plate_from_camera;
            let on_axis = Point3::new(0.0, 0.0, s.docking.camera_standoff_m);
            run.mount_err_m =
                Some((report.camera.flange_from_camera * on_axis - truth * on_axis).norm());
            report.camera
        };
        let t0 = io.sim_s();
        run.calibration_sim_s = t0;
        let mut p = Procedure::new(s, &cell.arm, s.nominal_model(), camera, &mut *io);
        let r = p.autodock(s.docking.site);
        let stats = p.stats.clone();
        run.readings = stats.readings;
        run.images = stats.images;
        let report = r?;
        run.compute_ms = report.stats.compute_ms;
        run.sim_cycle_s = io.sim_s() - t0;
        Ok(report)
    })();
    match outcome {
        Ok(_) => {
            let (entry, deep) = judge(world, &io.physical())?;
            run.lateral_err_m = Some(entry);
            run.depth_err_m = Some(deep);
            let grid = &s.grid;
            let hole_r = grid.spec.drilled_diameter_m / 2.0;
            let peg = &s.end_effector.peg;
            let capture = hole_r - peg.tip_radius_m;
            let clearance = hole_r - peg.max_radius_m;
            if entry > capture || deep > clearance {
                run.collision = Some(format!(
                    "peg outside its hole: {:.2} mm at the entry, {:.2} mm at depth",
                    entry * 1e3,
                    deep * 1e3
                ));
            } else {
                run.docked = true;
            }
        }
        Err(f) => {
            if let Some(c) = io.take_contact() {
                run.collision = Some(c);
            } else {
                run.abort = Some(f.reason());
            }
        }
    }
    Ok(run)
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn reason_class(r: &str) -> String {
    let mut out = String::new();
    let mut last_hash = false;
    for c in r.chars() {
        if c.is_ascii_digit() || (last_hash && (c == '.' || c == '-')) {
            if !last_hash {
                out.push('#');
            }
            last_hash = true;
        } else {
            out.push(c);
            last_hash = false;
        }
    }
    out
}

/// 50th and 99th percentiles and the largest value over the runs that had one (`null` for
/// none).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Spread {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Spread {
    fn of(v: &[f64]) -> Spread {
        Spread {
            p50: percentile(v, 0.5),
            p99: percentile(v, 0.99),
            max: v.iter().cloned().fold(f64::NAN, f64::max),
        }
    }
}

/// A run that touched the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CollisionNote {
    pub run: usize,
    pub what: String,
}

/// A run the procedure aborted.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AbortNote {
    pub run: usize,
    pub reason: String,
}

/// `tubedock trial`'s document (module docs for each judgement).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrialReport {
    pub runs: usize,
    pub docked: usize,
    pub aborted: usize,
    pub truth_collisions: usize,
    /// Aborts by reason, digits replaced by `#`.
    pub abort_reasons: BTreeMap<String, u64>,
    /// Over the pegs of each docked run (and runs judged outside their holes), mm.
    pub lateral_err_mm: Spread,
    pub depth_err_mm: Spread,
    /// Over the calibrated runs, mm.
    pub camera_mount_err_mm: Spread,
    pub readings_mean: f64,
    pub images_mean: f64,
    /// Docked runs' simulated cycle time, s.
    pub sim_cycle_s_mean: f64,
    /// Docked runs' engine time, ms (wall-clock: a timing).
    pub compute_ms_mean: f64,
    pub compute_ms_p99: f64,
    /// The calibrate procedure's engine time, ms (wall-clock: a timing).
    pub calibration_compute_ms_mean: f64,
    /// The calibrate procedure's simulated time, s.
    pub calibration_sim_s_mean: f64,
    pub collisions: Vec<CollisionNote>,
    /// The first ten aborts.
    pub abort_examples: Vec<AbortNote>,
    /// Each run's outcome, in run order (for comparing trials run for run).
    pub per_run: Vec<RunOutcome>,
    pub threads: usize,
    pub bow_deg: f64,
    pub seed: u64,
    /// What the cell was played on (`direct`, `sim`, `emulated`).
    pub hardware: TrialHardware,
}

/// One run's outcome in the report: what happened and the pegs' errors, mm.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunOutcome {
    /// `docked`, `aborted` or `collision`.
    pub outcome: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub why: Option<String>,
    pub lateral_err_mm: Option<f64>,
    pub depth_err_mm: Option<f64>,
}

impl Report for TrialReport {}

/// What the cell of a trial is played on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrialHardware {
    /// The trial's own synchronous cell (the fastest; its draws are its own).
    #[default]
    Direct,
    /// The simulator behind the driver traits, in process.
    Sim,
    /// The simulator behind the wire: emulated devices, serial and HTTP drivers.
    Emulated,
}

/// One run of a trial: the cell, the run's seed, the bow.
pub type RunOne = dyn Fn(&Cell, u64, Option<f64>) -> Result<TrialRun, TrialError> + Sync;

/// The benchmark: `runs` trials from `seed` on `threads` threads, each played by `run_one` on
/// `hardware`; progress on `progress`.
#[allow(clippy::too_many_arguments)]
pub fn bench_trial(
    cell: &Cell,
    runs: usize,
    seed: u64,
    bow_deg: Option<f64>,
    threads: usize,
    hardware: TrialHardware,
    run_one: &RunOne,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<TrialReport, TrialError> {
    check_count_and_bow("runs", runs, bow_deg)?;
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<TrialRun, TrialError>>>> =
        Mutex::new((0..runs).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= runs {
                        break;
                    }
                    let run_seed = seed.wrapping_mul(1_000_003).wrapping_add(i as u64);
                    let r = run_one(cell, run_seed, bow_deg);
                    if let Ok(mut v) = results.lock() {
                        v[i] = Some(r);
                    }
                    let d = done.fetch_add(1, Ordering::SeqCst) + 1;
                    progress(d, runs);
                }
            });
        }
    });
    let results = results
        .into_inner()
        .map_err(|_| TrialError::ThreadPanicked)?;
    let mut docked = 0;
    let mut aborted = 0;
    let mut collisions = Vec::new();
    let mut reasons = BTreeMap::<String, u64>::new();
    let mut examples = Vec::new();
    let mut lateral = Vec::new();
    let mut depth = Vec::new();
    let mut mount = Vec::new();
    let mut cal_s = Vec::new();
    let (mut readings, mut images, mut cycle, mut compute, mut cal_ms) =
        (0.0, 0.0, Vec::new(), Vec::new(), Vec::new());
    let mut per_run = Vec::with_capacity(runs);
    for (i, r) in results.into_iter().enumerate() {
        let r = r.ok_or(TrialError::Unfinished(i))??;
        per_run.push(RunOutcome {
            outcome: if r.docked {
                "docked"
            } else if r.collision.is_some() {
                "collision"
            } else {
                "aborted"
            },
            why: r.collision.clone().or(r.abort.clone()),
            lateral_err_mm: r.lateral_err_m.map(|e| e * 1e3),
            depth_err_mm: r.depth_err_m.map(|e| e * 1e3),
        });
        readings += r.readings as f64;
        images += r.images as f64;
        cal_ms.push(r.calibration_compute_ms);
        if r.calibration_sim_s > 0.0 {
            cal_s.push(r.calibration_sim_s);
        }
        if let Some(e) = r.lateral_err_m {
            lateral.push(e * 1e3);
        }
        if let Some(e) = r.depth_err_m {
            depth.push(e * 1e3);
        }
        if let Some(e) = r.mount_err_m {
            mount.push(e * 1e3);
        }
        if r.docked {
            docked += 1;
            cycle.push(r.sim_cycle_s);
            compute.push(r.compute_ms);
        } else if let Some(c) = r.collision {
            collisions.push(CollisionNote { run: i, what: c });
        } else if let Some(a) = r.abort {
            aborted += 1;
            if examples.len() < 10 {
                examples.push(AbortNote {
                    run: i,
                    reason: a.clone(),
                });
            }
            *reasons.entry(reason_class(&a)).or_default() += 1;
        }
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let n = runs as f64;
    Ok(TrialReport {
        runs,
        docked,
        aborted,
        truth_collisions: collisions.len(),
        abort_reasons: reasons,
        lateral_err_mm: Spread::of(&lateral),
        depth_err_mm: Spread::of(&depth),
        camera_mount_err_mm: Spread::of(&mount),
        readings_mean: readings / n,
        images_mean: images / n,
        sim_cycle_s_mean: mean(&cycle),
        compute_ms_mean: mean(&compute),
        compute_ms_p99: percentile(&compute, 0.99),
        calibration_compute_ms_mean: mean(&cal_ms),
        calibration_sim_s_mean: mean(&cal_s),
        collisions,
        abort_examples: examples,
        per_run,
        threads,
        bow_deg: bow_deg.unwrap_or(cell.truth.bow_deg),
        seed,
        hardware,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lateral_error_of_a_tilted_axis_grows_with_depth() {
        let o = Point3::new(0.001, 0.0, -0.1);
        let d = Vector3::z();
        let p = Point3::origin();
        let n = Vector3::new(0.01, 0.0, 1.0).normalize();
        let e0 = lateral_error(&o, &d, &p, &n, 0.0).unwrap();
        let e1 = lateral_error(&o, &d, &p, &n, 0.06).unwrap();
        assert!((e0 - 0.001).abs() < 1e-5, "{e0}");
        // The hole axis drifts 0.6 mm toward the peg over 60 mm.
        assert!((e1 - 0.0004).abs() < 2e-5, "{e1}");
    }

    #[test]
    fn reason_classes_hide_the_numbers() {
        assert_eq!(
            reason_class("aborted in vision: R8C45 is 0.62 mm off"),
            "aborted in vision: R#C# is # mm off"
        );
    }

    /// Calibrate and autodock on one world; then the truth's first docking hole moves 3 mm
    /// (the sheet shifted, a model gone stale) and `dock` must catch it in its verification
    /// image and abort, with no contact; on the unchanged world `dock` succeeds.
    #[test]
    fn dock_catches_a_drifted_hole_and_aborts() {
        let cell = crate::setup::load_cell(None).unwrap();
        let s = &cell.scenario;
        let mut world =
            TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, 3, None).unwrap();
        let (camera, model) = {
            let mut io = TrialIo::new(&world, 3).unwrap();
            let camera = {
                let mut p = Procedure::new(
                    s,
                    &cell.arm,
                    s.nominal_model(),
                    CameraCalibration::nominal(s),
                    &mut io,
                );
                p.calibrate().unwrap().camera
            };
            let mut p = Procedure::new(s, &cell.arm, s.nominal_model(), camera.clone(), &mut io);
            p.autodock(s.docking.site).unwrap();
            p.undock().unwrap();
            let model = p.model.clone();
            // Still good: dock on the model works.
            let mut p = Procedure::new(s, &cell.arm, model.clone(), camera.clone(), &mut io);
            p.dock(s.docking.site).unwrap();
            assert!(io.contact.is_none());
            (camera, model)
        };
        let first = s.docking.site[0];
        let slot = world
            .holes
            .iter()
            .position(|h| h.row == first.row as u32 && h.col == first.col as u32)
            .unwrap();
        world.holes[slot].center_xy_m[0] += 3e-3;
        let mut io = TrialIo::new(&world, 4).unwrap();
        let mut p = Procedure::new(s, &cell.arm, model, camera, &mut io);
        match p.dock(s.docking.site) {
            Err(Failure::Abort { phase, reason }) => {
                assert_eq!(phase, "verification", "{reason}");
                assert!(reason.contains("drifted"), "{reason}");
            }
            other => panic!("expected an abort, got {:?}", other.map(|r| r.plate)),
        }
        assert!(io.contact.is_none(), "{:?}", io.contact);
    }
}
