//! Seeded Monte Carlo benchmark of the range filter on a toy truth (`tubedock bench range
//! --toy`), judged against that truth; the default benchmark runs the docking phase on the
//! simulator ([`super::range_sim`]). No timings: same seed, same figures.
//!
//! Not engine code: it owns a deliberately simple, self-contained truth ([`SimpleTruth`],
//! behind the [`RangeTruth`] trait so the real simulator can replace it) and scores the
//! engine's [`RangeFilter`] against it. Frames and units as in [`crate::engine::range`]: base frame
//! z up, metres and radians inside; the report gives mm and degrees as its field names say.
//!
//! Truth model (one random world per trial):
//! - plane: height `1.2 m ± 25 mm`, roll and pitch `± 3°` (uniform), optionally bowed into
//!   a sphere whose normal turns by `bow_deg` over 0.5 m (radius `0.5 m / bow_rad`), bow
//!   centre uniform within 0.3 m of the docking site, convex or concave at random;
//! - holes: 19.05 mm on a 31.75 mm square grid at a random yaw and offset; the model's hole
//!   map is the truth plus 0.3 mm (σ, per axis) of error;
//! - arm: a plausible elbow manipulator's six joint axes at each pose (geometric Jacobian);
//!   the arm lands with joint errors `N(0, (3e-4 rad)²)` applied exactly
//!   (product of exponentials), while the filter is given the nominal pose;
//! - sensors: three on a 0.15 m circumradius triangle, beams along the plate normal, plate
//!   centre uniform within 0.15 m of the site, random yaw, tilt ≤ 2°, 0.14–0.27 m below the
//!   *nominal* face; range noise `N(0, (0.01 in)²)`; no echo outside 4–24 in;
//! - gross errors (when enabled): a beam whose true footprint (radius `t·tan 5°`) lies over
//!   holes by more than 50 % gives no echo (half the time) or reads 10–300 mm long.

use crate::engine::range::{
    BeamOutcome, FilterConfig, GrossReason, HoleMap, PlaneState, RANGE_MAX_M, RANGE_MIN_M,
    RANGE_SIGMA_DEFAULT_M, RangeError, RangeFilter, RangePrior, SensorBeam, StopReason, StopRule,
    TriadPose, TriadReading, decide_stop, footprint_overlap, repeatability_along_normal_m,
};
use nalgebra::{Matrix3x6, Point2, Point3, Rotation3, Unit, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{ArgumentError, check_count_and_bow};
use crate::tools::Report;

/// Why one toy trial could not be scored.
#[derive(Debug, thiserror::Error)]
pub enum ToyTrialError {
    /// The filter refused its prior or the stop rule its inputs.
    #[error(transparent)]
    Range(#[from] RangeError),
    #[error("final covariance not positive definite")]
    CovarianceNotPositiveDefinite,
}

/// Why the toy benchmark stopped.
#[derive(Debug, thiserror::Error)]
pub enum RangeToyError {
    #[error(transparent)]
    Argument(#[from] ArgumentError),
    #[error("trial {trial}: {source}")]
    Trial {
        trial: usize,
        #[source]
        source: ToyTrialError,
    },
}

const NOMINAL_HEIGHT_M: f64 = 1.2;
const HOLE_DIAMETER_M: f64 = 0.01905;
const HOLE_PITCH_M: f64 = 0.03175;
const HOLE_MAP_SIGMA_M: f64 = 0.0003;
const JOINT_SIGMA_RAD: f64 = 3e-4;
const SENSOR_CIRCUMRADIUS_M: f64 = 0.15;
const BOW_SPAN_M: f64 = 0.5;
const MIN_TRIADS: usize = 3;
const MAX_TRIADS: usize = 40;
const MAX_POSE_ATTEMPTS: usize = 200;

/// A world the harness can score the filter against. The real simulator implements this
/// in place of [`SimpleTruth`].
pub trait RangeTruth {
    /// Where the docking needs the local plane (base-frame horizontal, m).
    fn docking_site_xy(&self) -> Point2<f64>;
    /// The four docking holes (base-frame horizontal, m) for the stop rule.
    fn docking_holes_xy(&self) -> Vec<Point2<f64>>;
    /// The model's predicted holes (None when the face has no holes to fear).
    fn hole_map(&self) -> Option<HoleMap>;
    /// The true local plane at the docking site (scoring only; never shown to the filter).
    fn local_plane_at_site(&self) -> PlaneState;
    /// The arm's 1-σ repeatability along the face normal at the docking pose (m).
    fn docking_repeatability_m(&self) -> f64;
    /// Next nominal (forward-kinematics) pose the procedure would take.
    fn next_pose(&mut self, rng: &mut ChaCha8Rng) -> TriadPose;
    /// The reading actually obtained at that pose, and which beams were gross by the truth.
    fn read(&mut self, pose: &TriadPose, rng: &mut ChaCha8Rng) -> (TriadReading, [bool; 3]);
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller; u1 in (0, 1].
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn uniform_in_disc(rng: &mut ChaCha8Rng, radius: f64) -> Vector3<f64> {
    let r = radius * rng.random::<f64>().sqrt();
    let a = rng.random_range(0.0..std::f64::consts::TAU);
    Vector3::new(r * a.cos(), r * a.sin(), 0.0)
}

/// Joint axes `(ω_k, point on axis)` of a plausible elbow manipulator reaching the plate
/// centre `plate` with tool axis `tool` (harness stand-in for the kinematics area).
fn arm_axes(plate: &Point3<f64>, tool: &Vector3<f64>) -> [(Unit<Vector3<f64>>, Point3<f64>); 6] {
    let shoulder = Point3::new(0.0, 0.0, 0.4);
    let wrist = plate - tool * 0.10;
    let phi = wrist.y.atan2(wrist.x);
    let dir_h = Vector3::new(phi.cos(), phi.sin(), 0.0);
    let a_h = Unit::new_normalize(Vector3::new(-phi.sin(), phi.cos(), 0.0));
    let (l1, l2) = (0.7, 0.7);
    let rho = (wrist.x * wrist.x + wrist.y * wrist.y).sqrt();
    let zw = wrist.z - shoulder.z;
    let d = (rho * rho + zw * zw).sqrt().clamp(0.05, l1 + l2 - 1e-6);
    let gamma = zw.atan2(rho);
    let beta = ((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d))
        .clamp(-1.0, 1.0)
        .acos();
    let theta = gamma + beta;
    let elbow = shoulder + (dir_h * theta.cos() + Vector3::z() * theta.sin()) * l1;
    let forearm = Unit::try_new(wrist - elbow, 1e-9).unwrap_or(Vector3::z_axis());
    [
        (Vector3::z_axis(), Point3::origin()),
        (a_h, shoulder),
        (a_h, elbow),
        (forearm, elbow),
        (a_h, wrist),
        (Unit::new_normalize(*tool), wrist),
    ]
}

fn jacobians(
    axes: &[(Unit<Vector3<f64>>, Point3<f64>); 6],
    point: &Point3<f64>,
    dir: &Vector3<f64>,
) -> (Matrix3x6<f64>, Matrix3x6<f64>) {
    let mut jo = Matrix3x6::zeros();
    let mut ju = Matrix3x6::zeros();
    for (k, (w, c)) in axes.iter().enumerate() {
        jo.set_column(k, &w.cross(&(point - c)));
        ju.set_column(k, &w.cross(dir));
    }
    (jo, ju)
}

/// The harness's own simple world (module docs).
#[derive(Debug, Clone)]
pub struct SimpleTruth {
    plane: PlaneState,
    /// `(centre, radius, sign)`: sign +1 = centre above the face (face convex towards the arm).
    sphere: Option<(Point3<f64>, f64, f64)>,
    site_xy: Point2<f64>,
    docking_holes: Vec<Point2<f64>>,
    true_holes: Option<HoleMap>,
    model_holes: Option<HoleMap>,
    tan_half_angle: f64,
}

impl SimpleTruth {
    /// A random world; `bow_deg` 0 = flat; `gross` = simulate holes and their gross errors.
    pub fn random(rng: &mut ChaCha8Rng, bow_deg: f64, gross: bool) -> Self {
        let deg = std::f64::consts::PI / 180.0;
        let plane = PlaneState {
            height_m: NOMINAL_HEIGHT_M + rng.random_range(-0.025..0.025),
            roll_rad: rng.random_range(-3.0..3.0) * deg,
            pitch_rad: rng.random_range(-3.0..3.0) * deg,
        };
        let site_xy = Point2::new(0.30, 0.15);
        let n = plane.normal_in_base();
        let sphere = (bow_deg > 0.0).then(|| {
            let off = uniform_in_disc(rng, 0.3);
            let bx = site_xy.x + off.x;
            let by = site_xy.y + off.y;
            let b = Point3::new(bx, by, plane.height_at_xy(bx, by).0);
            let radius = BOW_SPAN_M / (bow_deg * deg);
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            (b + n * (sign * radius), radius, sign)
        });
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        let grid_origin = Vector3::new(site_xy.x, site_xy.y, 0.0)
            + rot
                * Vector3::new(
                    rng.random_range(0.0..HOLE_PITCH_M),
                    rng.random_range(0.0..HOLE_PITCH_M),
                    0.0,
                );
        let node = |i: i32, j: i32| {
            let v = grid_origin + rot * Vector3::new(i as f64, j as f64, 0.0) * HOLE_PITCH_M;
            Point2::new(v.x, v.y)
        };
        let docking_holes = vec![node(-2, -2), node(2, -2), node(-2, 2), node(2, 2)];
        let (true_holes, model_holes) = if gross {
            let mut t = Vec::new();
            let mut m = Vec::new();
            for i in -20..=20 {
                for j in -20..=20 {
                    let c = node(i, j);
                    if (c - site_xy).norm() < 0.6 {
                        t.push(c);
                        m.push(Point2::new(
                            c.x + HOLE_MAP_SIGMA_M * gaussian(rng),
                            c.y + HOLE_MAP_SIGMA_M * gaussian(rng),
                        ));
                    }
                }
            }
            let map = |centres| HoleMap {
                centres_xy_in_base_m: centres,
                radius_m: HOLE_DIAMETER_M / 2.0,
                centre_sigma_m: HOLE_MAP_SIGMA_M,
            };
            (Some(map(t)), Some(map(m)))
        } else {
            (None, None)
        };
        Self {
            plane,
            sphere,
            site_xy,
            docking_holes,
            true_holes,
            model_holes,
            tan_half_angle: crate::engine::range::BEAM_HALF_ANGLE_DEFAULT_RAD.tan(),
        }
    }

    /// True range along a ray (None if the ray misses the face).
    fn true_range(&self, o: &Point3<f64>, u: &Vector3<f64>) -> Option<f64> {
        match self.sphere {
            None => {
                let n = self.plane.normal_in_base();
                let t = (self.plane.height_m * n.z - n.dot(&o.coords)) / n.dot(u);
                (t > 0.0).then_some(t)
            }
            Some((c, radius, sign)) => {
                let oc = o - c;
                let b = u.dot(&oc);
                let disc = b * b - (oc.norm_squared() - radius * radius);
                if disc < 0.0 {
                    return None;
                }
                let t = if sign > 0.0 {
                    -b - disc.sqrt()
                } else {
                    -b + disc.sqrt()
                };
                (t > 0.0).then_some(t)
            }
        }
    }
}

impl RangeTruth for SimpleTruth {
    fn docking_site_xy(&self) -> Point2<f64> {
        self.site_xy
    }

    fn docking_holes_xy(&self) -> Vec<Point2<f64>> {
        self.docking_holes.clone()
    }

    fn hole_map(&self) -> Option<HoleMap> {
        self.model_holes.clone()
    }

    fn local_plane_at_site(&self) -> PlaneState {
        match self.sphere {
            None => self.plane,
            Some((c, radius, sign)) => {
                let (x, y) = (self.site_xy.x, self.site_xy.y);
                let r2 = (x - c.x).powi(2) + (y - c.y).powi(2);
                let z = c.z - sign * (radius * radius - r2).sqrt();
                let s = Point3::new(x, y, z);
                let n = (c - s) * (sign / radius);
                PlaneState::from_normal_and_point(&n, &s).expect("bowed face stays near level")
            }
        }
    }

    fn docking_repeatability_m(&self) -> f64 {
        let (z, _) = self.plane.height_at_xy(self.site_xy.x, self.site_xy.y);
        let p = Point3::new(self.site_xy.x, self.site_xy.y, z - 0.01);
        let axes = arm_axes(&p, &Vector3::z());
        let (jo, _) = jacobians(&axes, &p, &Vector3::z());
        repeatability_along_normal_m(&jo, &[JOINT_SIGMA_RAD; 6], &Vector3::z())
    }

    fn next_pose(&mut self, rng: &mut ChaCha8Rng) -> TriadPose {
        let off = uniform_in_disc(rng, 0.15);
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        let tilt_dir = rng.random_range(0.0..std::f64::consts::TAU);
        let tilt = rng.random_range(0.0..2.0f64).to_radians();
        let tilt_axis = Unit::new_normalize(Vector3::new(tilt_dir.cos(), tilt_dir.sin(), 0.0));
        let rot = Rotation3::from_axis_angle(&tilt_axis, tilt)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        let standoff = rng.random_range(0.14..0.27);
        let centre = Point3::new(
            self.site_xy.x + off.x,
            self.site_xy.y + off.y,
            NOMINAL_HEIGHT_M - standoff,
        );
        let tool = rot * Vector3::z();
        let axes = arm_axes(&centre, &tool);
        let beams = [0usize, 1, 2].map(|i| {
            let a = std::f64::consts::FRAC_PI_2 + i as f64 * std::f64::consts::TAU / 3.0;
            let o = centre + rot * Vector3::new(a.cos(), a.sin(), 0.0) * SENSOR_CIRCUMRADIUS_M;
            let (jo, ju) = jacobians(&axes, &o, &tool);
            SensorBeam::without_consider(o, tool, jo, ju, RANGE_SIGMA_DEFAULT_M)
        });
        TriadPose {
            beams,
            joint_sigma_rad: [JOINT_SIGMA_RAD; 6],
        }
    }

    fn read(&mut self, pose: &TriadPose, rng: &mut ChaCha8Rng) -> (TriadReading, [bool; 3]) {
        let centre = Point3::from(
            pose.beams
                .iter()
                .map(|b| b.origin_in_base.coords)
                .sum::<Vector3<f64>>()
                / 3.0,
        );
        let tool = pose.beams[0].direction_in_base;
        let axes = arm_axes(&centre, &tool);
        let dq: Vec<f64> = (0..6)
            .map(|k| pose.joint_sigma_rad[k] * gaussian(rng))
            .collect();
        // Product of exponentials with the nominal-configuration axes: joint 6 innermost.
        let move_point = |p: Point3<f64>| {
            let mut p = p;
            for k in (0..6).rev() {
                let (w, c) = &axes[k];
                p = c + Rotation3::from_axis_angle(w, dq[k]) * (p - c);
            }
            p
        };
        let move_dir = |v: Vector3<f64>| {
            let mut v = v;
            for k in (0..6).rev() {
                v = Rotation3::from_axis_angle(&axes[k].0, dq[k]) * v;
            }
            v
        };
        let mut ranges = [None; 3];
        let mut gross = [false; 3];
        for (i, beam) in pose.beams.iter().enumerate() {
            let o = move_point(beam.origin_in_base);
            let u = move_dir(beam.direction_in_base);
            let Some(t) = self.true_range(&o, &u) else {
                continue;
            };
            if let Some(holes) = &self.true_holes {
                let fp = o + u * t;
                let overlap =
                    footprint_overlap(holes, &Point2::new(fp.x, fp.y), t * self.tan_half_angle);
                if overlap > 0.5 {
                    gross[i] = true;
                    if rng.random::<bool>() {
                        continue; // no echo
                    }
                    let long = t + rng.random_range(0.01..0.30);
                    ranges[i] = (long <= RANGE_MAX_M).then_some(long);
                    continue;
                }
            }
            let r = t + beam.range_sigma_m * gaussian(rng);
            ranges[i] = (RANGE_MIN_M..=RANGE_MAX_M).contains(&r).then_some(r);
        }
        (
            TriadReading {
                pose: pose.clone(),
                ranges_m: ranges,
            },
            gross,
        )
    }
}

/// The filter's prior from the nominal model: 1.2 m level face, σ 25 mm and 3°, bow σ
/// 0.1 1/m per curvature component.
pub fn nominal_prior() -> RangePrior {
    RangePrior {
        plane: PlaneState {
            height_m: NOMINAL_HEIGHT_M,
            roll_rad: 0.0,
            pitch_rad: 0.0,
        },
        height_sigma_m: 0.025,
        roll_sigma_rad: 3f64.to_radians(),
        pitch_sigma_rad: 3f64.to_radians(),
        curvature_sigma_per_m: 0.1,
    }
}

/// The harness's stop rule: 40 µm at the docking holes, the arm's own repeatability there,
/// or a predicted gain below 1 µm.
pub fn harness_stop_rule(arm_floor_sigma_m: f64) -> StopRule {
    StopRule {
        target_sigma_m: 40e-6,
        arm_floor_sigma_m,
        min_gain_m: 1e-6,
    }
}

#[derive(Default)]
struct Tally {
    trials: usize,
    triads: usize,
    beams_fused: usize,
    dropouts: usize,
    rejected_footprint: usize,
    rejected_gate: usize,
    good_rejected: usize,
    gross_injected: usize,
    gross_rejected: usize,
    gross_accepted: usize,
    update_errors: usize,
    stop_target: usize,
    stop_arm: usize,
    stop_gain: usize,
    stop_cap: usize,
    unusable_candidates: usize,
    nees_sum: f64,
    nees_count: usize,
    sq_err: [f64; 4],
    var_sum: [f64; 4],
}

/// One trial on `truth`: prior, readings until the stop rule says stop, score.
pub fn run_trial(
    truth: &mut dyn RangeTruth,
    rng: &mut ChaCha8Rng,
) -> Result<TrialResult, ToyTrialError> {
    let site = truth.docking_site_xy();
    let holes = truth.hole_map();
    let dock = truth.docking_holes_xy();
    // Below a third of the arm's repeatability the plane's share of the docking error (in
    // quadrature) is under 5 %: that is the floor.
    let rule = harness_stop_rule(truth.docking_repeatability_m() / 3.0);
    let mut filter = RangeFilter::new(&nominal_prior(), FilterConfig::new(site))?;
    let mut res = TrialResult::default();
    let mut attempts = 0;
    while res.triads < MAX_TRIADS && attempts < MAX_POSE_ATTEMPTS {
        attempts += 1;
        let pose = truth.next_pose(rng);
        let decision = decide_stop(&filter, Some(&pose), holes.as_ref(), &dock, &rule)?;
        // A procedure would ask the planner for a clear configuration; the harness draws
        // another pose.
        if matches!(
            decision.reason,
            StopReason::CandidateUnusable | StopReason::CandidatePartial
        ) {
            res.unusable_candidates += 1;
            continue;
        }
        if decision.stop && res.triads >= MIN_TRIADS {
            res.stop = Some(decision.reason);
            break;
        }
        let (reading, gross) = truth.read(&pose, rng);
        let report = match filter.update(&reading, holes.as_ref()) {
            Ok(r) => r,
            Err(_) => {
                res.update_errors += 1;
                continue;
            }
        };
        res.triads += 1;
        for (i, b) in report.beams.iter().enumerate() {
            match b {
                BeamOutcome::Fused { .. } => res.beams_fused += 1,
                BeamOutcome::Dropout { .. } => res.dropouts += 1,
                BeamOutcome::Gross {
                    reason: GrossReason::FootprintOnHole { .. },
                    ..
                } => res.rejected_footprint += 1,
                BeamOutcome::Gross {
                    reason: GrossReason::Innovation { .. },
                    ..
                } => res.rejected_gate += 1,
            }
            if gross[i] {
                res.gross_injected += 1;
                if b.is_fused() {
                    res.gross_accepted += 1;
                } else {
                    res.gross_rejected += 1;
                }
            } else if matches!(b, BeamOutcome::Gross { .. }) && reading.ranges_m[i].is_some() {
                res.good_rejected += 1;
            }
        }
    }
    let est = filter.plane();
    let truth_plane = truth.local_plane_at_site();
    let e = est.as_vector() - truth_plane.as_vector();
    let p3 = filter.plane_covariance();
    let nees = p3
        .cholesky()
        .map(|c| e.dot(&c.solve(&e)))
        .ok_or(ToyTrialError::CovarianceNotPositiveDefinite)?;
    let (z_est, grad) = est.height_at_xy(site.x, site.y);
    let (z_true, _) = truth_plane.height_at_xy(site.x, site.y);
    res.errors = [e[0], e[1], e[2], z_est - z_true];
    res.variances = [
        p3[(0, 0)],
        p3[(1, 1)],
        p3[(2, 2)],
        (grad.transpose() * p3 * grad)[(0, 0)],
    ];
    res.nees = nees;
    Ok(res)
}

/// What one trial produced.
#[derive(Debug, Clone, Default)]
pub struct TrialResult {
    pub triads: usize,
    pub beams_fused: usize,
    pub dropouts: usize,
    pub rejected_footprint: usize,
    pub rejected_gate: usize,
    pub good_rejected: usize,
    pub gross_injected: usize,
    pub gross_rejected: usize,
    pub gross_accepted: usize,
    pub update_errors: usize,
    pub unusable_candidates: usize,
    pub stop: Option<StopReason>,
    /// `(h, roll, pitch, height at site)` errors (m, rad, rad, m).
    pub errors: [f64; 4],
    pub variances: [f64; 4],
    pub nees: f64,
}

/// Stop reasons over the trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToyStopReasons {
    pub target_reached: usize,
    pub arm_repeatability_limit: usize,
    pub diminishing_returns: usize,
    /// Stopped by the triad cap or the pose attempts, not the rule.
    pub triad_cap: usize,
}

/// `tubedock bench range --toy`'s document: errors of the final plane against the toy truth
/// (h mm, roll and pitch degrees, the height at the site mm), the filter's predicted σ, the
/// mean NEES (χ²(3): 3 when consistent) and how the beams fared.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToyRangeBench {
    pub trials: usize,
    pub seed: u64,
    pub bow_deg: f64,
    pub gross: bool,
    pub readings_mean: f64,
    pub beams_fused_mean: f64,
    pub height_rmse_mm: f64,
    pub roll_rmse_deg: f64,
    pub pitch_rmse_deg: f64,
    pub site_height_rmse_mm: f64,
    pub predicted_height_sigma_mm: f64,
    pub predicted_roll_sigma_deg: f64,
    pub predicted_pitch_sigma_deg: f64,
    pub predicted_site_height_sigma_mm: f64,
    pub nees_mean: f64,
    /// The 95 % interval of the mean NEES of `trials` consistent trials.
    pub nees_95_interval: [f64; 2],
    pub gross_injected: usize,
    pub gross_rejected: usize,
    pub gross_accepted: usize,
    pub dropouts: usize,
    pub rejected_by_footprint: usize,
    pub rejected_by_gate: usize,
    pub good_beams_rejected: usize,
    pub unusable_candidates: usize,
    pub update_errors: usize,
    pub stop_reasons: ToyStopReasons,
}

impl Report for ToyRangeBench {}

/// The benchmark: `trials` seeded worlds (`SimpleTruth`) with the face bowed `bow_deg`
/// (0–10°) and, with `gross`, holes and their gross errors.
pub fn bench_range_toy(
    trials: usize,
    seed: u64,
    bow_deg: f64,
    gross: bool,
) -> Result<ToyRangeBench, RangeToyError> {
    check_count_and_bow("trials", trials, Some(bow_deg))?;
    let mut t = Tally::default();
    for k in 0..trials {
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut truth = SimpleTruth::random(&mut rng, bow_deg, gross);
        let r = run_trial(&mut truth, &mut rng)
            .map_err(|source| RangeToyError::Trial { trial: k, source })?;
        t.trials += 1;
        t.triads += r.triads;
        t.beams_fused += r.beams_fused;
        t.dropouts += r.dropouts;
        t.rejected_footprint += r.rejected_footprint;
        t.rejected_gate += r.rejected_gate;
        t.good_rejected += r.good_rejected;
        t.gross_injected += r.gross_injected;
        t.gross_rejected += r.gross_rejected;
        t.gross_accepted += r.gross_accepted;
        t.update_errors += r.update_errors;
        t.unusable_candidates += r.unusable_candidates;
        match r.stop {
            Some(StopReason::TargetReached) => t.stop_target += 1,
            Some(StopReason::ArmRepeatabilityLimit) => t.stop_arm += 1,
            Some(StopReason::DiminishingReturns) => t.stop_gain += 1,
            _ => t.stop_cap += 1,
        }
        t.nees_sum += r.nees;
        t.nees_count += 1;
        for i in 0..4 {
            t.sq_err[i] += r.errors[i] * r.errors[i];
            t.var_sum[i] += r.variances[i];
        }
    }
    let n = t.trials as f64;
    let rms = |i: usize| (t.sq_err[i] / n).sqrt();
    let pred = |i: usize| (t.var_sum[i] / n).sqrt();
    let deg = 180.0 / std::f64::consts::PI;
    let half = 1.96 * (6.0 / n).sqrt();
    Ok(ToyRangeBench {
        trials: t.trials,
        seed,
        bow_deg,
        gross,
        readings_mean: t.triads as f64 / n,
        beams_fused_mean: t.beams_fused as f64 / n,
        height_rmse_mm: rms(0) * 1e3,
        roll_rmse_deg: rms(1) * deg,
        pitch_rmse_deg: rms(2) * deg,
        site_height_rmse_mm: rms(3) * 1e3,
        predicted_height_sigma_mm: pred(0) * 1e3,
        predicted_roll_sigma_deg: pred(1) * deg,
        predicted_pitch_sigma_deg: pred(2) * deg,
        predicted_site_height_sigma_mm: pred(3) * 1e3,
        nees_mean: t.nees_sum / t.nees_count as f64,
        nees_95_interval: [3.0 - half, 3.0 + half],
        gross_injected: t.gross_injected,
        gross_rejected: t.gross_rejected,
        gross_accepted: t.gross_accepted,
        dropouts: t.dropouts,
        rejected_by_footprint: t.rejected_footprint,
        rejected_by_gate: t.rejected_gate,
        good_beams_rejected: t.good_rejected,
        unusable_candidates: t.unusable_candidates,
        update_errors: t.update_errors,
        stop_reasons: ToyStopReasons {
            target_reached: t.stop_target,
            arm_repeatability_limit: t.stop_arm,
            diminishing_returns: t.stop_gain,
            triad_cap: t.stop_cap,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_truth_is_consistent_seeded() {
        // 200 trials: 95 % interval of the mean of χ²(3) is 3 ± 0.34; allow 3 ± 0.5.
        let v = bench_range_toy(200, 11, 0.0, false).unwrap();
        assert!((2.5..=3.5).contains(&v.nees_mean), "{v:?}");
        for (what, rmse, sigma) in [
            ("height", v.height_rmse_mm, v.predicted_height_sigma_mm),
            ("roll", v.roll_rmse_deg, v.predicted_roll_sigma_deg),
            ("pitch", v.pitch_rmse_deg, v.predicted_pitch_sigma_deg),
        ] {
            let ratio = rmse / sigma;
            assert!(
                (0.8..=1.2).contains(&ratio),
                "{what}: rmse/sigma = {ratio}: {v:?}"
            );
        }
        assert_eq!(v.update_errors, 0);
    }

    #[test]
    fn gross_errors_are_never_accepted_seeded() {
        let v = bench_range_toy(40, 5, 2.0, true).unwrap();
        assert!(v.gross_injected > 0, "{v:?}");
        assert_eq!(v.gross_accepted, 0, "{v:?}");
        assert_eq!(v.gross_injected, v.gross_rejected);
    }

    #[test]
    fn same_seed_same_result() {
        assert_eq!(
            bench_range_toy(5, 3, 2.0, true).unwrap(),
            bench_range_toy(5, 3, 2.0, true).unwrap()
        );
    }

    #[test]
    fn bad_arguments_are_errors() {
        assert!(bench_range_toy(0, 1, 0.0, false).is_err());
        assert!(
            bench_range_toy(1, 1, f64::NAN, false)
                .unwrap_err()
                .to_string()
                .contains("NaN")
        );
    }

    #[test]
    fn truth_local_plane_is_tangent_to_the_sphere() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let t = SimpleTruth::random(&mut rng, 2.0, false);
        let lp = t.local_plane_at_site();
        // Vertical rays near the site: the surface departs from the tangent plane by ~d²/2ρ.
        let (c, radius, _) = t.sphere.unwrap();
        let _ = c;
        for d in [0.0, 0.01, 0.1] {
            let x = t.site_xy.x + d;
            let o = Point3::new(x, t.site_xy.y, 1.0);
            let tr = t.true_range(&o, &Vector3::z()).unwrap();
            let (zp, _) = lp.height_at_xy(x, t.site_xy.y);
            let dev = (1.0 + tr - zp).abs();
            assert!(dev <= d * d / (2.0 * radius) * 1.1 + 1e-12, "d {d}: {dev}");
        }
    }
}
