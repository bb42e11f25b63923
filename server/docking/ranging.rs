//! The range-sensing phase of docking (source report §6.1, §6.1.1 and §7.0), as a sans-I/O
//! state machine: [`RangePhase::next`] says where to put the arm (or that the phase is over),
//! [`RangePhase::feed`] takes the joints the arm reports there and the triad's three ranges.
//! No async, no clock, no I/O: the job runner is a short loop around it, and the simulator
//! benchmark (`tools::range_sim`) drives it with the true world.
//!
//! # What it does
//! 1. Plate poses around the docking site: the plate parallel to the MODEL's plane at the
//!    scenario's `docking.ranging_standoff_m`, centres on a sunflower pattern within
//!    [`RangeConfig::pattern_radius_m`] of the site's centre, yaws spread over
//!    ±[`RangeConfig::yaw_half_span_rad`] about the docking yaw, so footprints cover the
//!    site from many directions and the filter can see the bow.
//! 2. Each pose by [`ArmModel::inverse_nearest`] from the previous joints; each reading's
//!    beams from the NOMINAL arm's forward kinematics at the reported joints, with
//!    `jacobian_at_point` at each sensor for the joint repeatability
//!    (`scenario.arm.joint_repeatability_rad`, Smith & Cheeseman 1986).
//! 3. The model's hole map (open and unknown holes near the site, placed in the base frame
//!    by the current estimate) goes to the filter, which rejects footprints on holes a
//!    priori and gross ranges by innovation χ² ([`crate::engine::range::filter`]).
//! 4. A candidate whose footprints the hole test rejects, or a configuration whose readings
//!    were gross, goes to the configuration-space planner
//!    ([`planning::problem_from_model`] + [`planning::plan`], report §7) for the nearest
//!    configuration with every footprint clear; the arm moves there instead.
//! 5. The stop rule ([`decide_stop`], the report's "law of diminishing returns") before each
//!    move; its numbers go into the log.
//!
//! # What it returns
//! The local plane at the docking holes in the MODEL's convention
//! ([`PlaneEstimate`]: height where the plane crosses the vertical through the reference
//! hole's base `(x, y)`, roll, pitch, 3×3 covariance) and a [`ModelChange::Plane`]. The
//! filter's own height is where the plane crosses the base z axis
//! ([`crate::engine::range::plane`]); [`model_plane_from_range`] converts exactly, with its
//! analytic Jacobian. "Local plane at the docking holes" is, as the simulator's truth
//! defines it, the mean over the four docking holes of the face's tangent planes there; the
//! filter's surface state (site tangent plane + second-order bow) gives it exactly
//! ([`site_plane_from_state`]), and its covariance is propagated through that function's
//! Jacobian (central differences: the function is a smooth closed form).
//!
//! # The arm's kinematic errors
//! The filter models the arm's *repeatability* (random per motion). A real arm also carries
//! *calibration* errors — joint zero offsets, segment lengths — the same at every reading, so
//! they do not average out: every sensor pose is off by nearly the same rigid motion `E`
//! (`true = E · nominal` in the base frame), and the readings are those of the face moved by
//! `E⁻¹`. Added per reading as extra noise they would shrink as `1/√N` and lie. They are
//! modelled as what they are, a systematic error: the filter's *consider* parameters
//! (Schmidt 1966; [`crate::engine::range::filter`]), `c` = the six joint zero offsets and
//! every URDF segment's length error, `Σ_c` from [`ArmCalibration`]. Each reading's beams
//! carry their analytic sensitivity to `c` at the joints of that reading
//! ([`calibration_jacobian_at_point`]: a zero offset moves a sensor as its joint does, a
//! segment's length moves everything beyond it along the segment), and the filter carries
//! the estimate's sensitivity `S = ∂x̂/∂c` through its own gains, reading by reading. The
//! result's calibration covariance is `J S Σ_c Sᵀ Jᵀ` (`J` the site plane's Jacobian), the
//! random one `J P Jᵀ`. (An earlier version took the plane's sensitivity to the rigid error
//! `E` at one configuration, the first reading's: `E` changes over the poses and ±60° of
//! yaw the readings span, and the estimate, a weighted mean over them, averages part of it
//! out; it was conservative: `nees_mean` of `tubedock bench range` 2.80–2.96 on four of
//! flat seeds 1–5, against 3.015 now over seeds 1–15, README.) The result also gives both
//! parts apart: docking with the same arm at nearly the same configuration inherits the same
//! `E`, so the random part is what limits docking, and the stop rule's arm floor is the
//! repeatability.
//!
//! Frames and units: base frame (z up), tubesheet frame for plate poses and holes; metres and
//! radians.

use nalgebra::{Matrix3, Matrix3x6, Matrix3xX, Point2, Point3, SMatrix, SVector, Vector2, Vector3};
use serde::Serialize;

use crate::engine::geometry::frames::{rot_z, rpy_from_normal};
use crate::engine::geometry::poses::{flange_for_plate, plate_for_site};
use crate::engine::geometry::tubesheet::{
    HoleId, HoleStatus, ModelChange, PlaneEstimate, TubesheetModel,
};
use crate::engine::geometry::{EndEffector, Scenario};
use crate::engine::kinematics::{ArmModel, JOINT_COUNT, Joints};
use crate::engine::planning::{self, Configuration, Resolution};
use crate::engine::range::plane::rotation_and_derivatives;
use crate::engine::range::{
    FilterConfig, HoleMap, PlaneState, RangeError, RangeFilter, STATE_DIM, SensorBeam,
    StopDecision, StopReason, StopRule, TriadPose, TriadReading, TriadReport, decide_stop,
    repeatability_along_normal_m,
};

type Vec6 = SVector<f64, STATE_DIM>;
type Mat6 = SMatrix<f64, STATE_DIM, STATE_DIM>;

/// The arm's stated kinematic calibration accuracy (1 σ), which the filter does not model
/// per reading (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ArmCalibration {
    /// σ of each joint's zero offset (rad).
    pub joint_zero_sigma_rad: f64,
    /// σ of each URDF segment's length (m).
    pub segment_length_sigma_m: f64,
}

impl ArmCalibration {
    /// A calibrated industrial arm: zeros within ±0.03°, segment lengths within ±0.3 mm
    /// (the tolerances `ArmModel::with_errors` documents), read as uniform bounds, so
    /// σ = bound/√3.
    pub fn calibrated_industrial() -> Self {
        Self {
            joint_zero_sigma_rad: 0.03f64.to_radians() / 3f64.sqrt(),
            segment_length_sigma_m: 0.3e-3 / 3f64.sqrt(),
        }
    }

    /// σ of each calibration parameter of `arm`, in the order of
    /// [`calibration_jacobian_at_point`]: the six zero offsets, then one length per segment.
    pub fn sigmas(&self, arm: &ArmModel) -> Vec<f64> {
        let mut s = vec![self.joint_zero_sigma_rad; JOINT_COUNT];
        s.resize(
            calibration_parameter_count(arm),
            self.segment_length_sigma_m,
        );
        s
    }
}

/// Number of calibration parameters of `arm`: six joint zero offsets and one length per URDF
/// segment (joint origin), as [`ArmModel::with_errors`] takes them.
pub fn calibration_parameter_count(arm: &ArmModel) -> usize {
    JOINT_COUNT + arm.links().len().saturating_sub(1)
}

/// Sensitivity of a point rigidly attached to the tip (`point_in_tip`, tip coordinates) and
/// of a unit direction attached to it (`direction_in_base` at `q`) to the arm's calibration
/// parameters, at joints `q`: `(∂point/∂c, ∂direction/∂c)`, each
/// 3 × [`calibration_parameter_count`], base frame. Columns: the six joint zero offsets
/// (rad; [`ArmModel::with_errors`] turns joint k's zero, so the arm stands at
/// `q_k + offset`: the column is the manipulator Jacobian's, `ω_k × (p − p_k)` and
/// `ω_k × u`), then each segment's length (m; the segment's offset from its parent lengthens
/// along itself, moving everything beyond it by that unit vector — in the base frame
/// `(o_{k+1} − o_k)/|o_{k+1} − o_k|` from the link origins at `q` — and turning nothing). A
/// segment with no offset (under 1e-9 m, which `with_errors` leaves alone) has zero columns.
/// Exact to first order; tested against central differences of `with_errors`.
pub fn calibration_jacobian_at_point(
    arm: &ArmModel,
    q: &Joints,
    point_in_tip: &Point3<f64>,
    direction_in_base: &Vector3<f64>,
) -> (Matrix3xX<f64>, Matrix3xX<f64>) {
    let n = calibration_parameter_count(arm);
    let mut d_point = Matrix3xX::zeros(n);
    let mut d_direction = Matrix3xX::zeros(n);
    let j = arm.jacobian_at_point(q, point_in_tip);
    for k in 0..JOINT_COUNT {
        let w: Vector3<f64> = j.fixed_view::<3, 1>(3, k).into_owned();
        d_point.set_column(k, &j.fixed_view::<3, 1>(0, k));
        d_direction.set_column(k, &w.cross(direction_in_base));
    }
    let poses = arm.link_poses(q);
    for (k, pair) in poses.windows(2).enumerate() {
        let offset = pair[1].translation.vector - pair[0].translation.vector;
        if let Some(dir) = offset.try_normalize(1e-9) {
            d_point.set_column(JOINT_COUNT + k, &dir);
        }
    }
    (d_point, d_direction)
}

/// Tuning of the phase; [`RangeConfig::default`] gives the documented values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeConfig {
    /// Never stop before this many readings (3).
    pub min_readings: usize,
    /// Stop after this many readings whatever the rule says (40).
    pub max_readings: usize,
    /// Pattern poses tried at most (120); unreachable ones are skipped.
    pub max_candidates: usize,
    /// Plate centres lie within this of the site's centre (0.06 m): footprints then reach
    /// about 0.15 m out, enough to see the bow.
    pub pattern_radius_m: f64,
    /// Yaws spread over ± this about the docking yaw (60°: the triad repeats every 120°).
    pub yaw_half_span_rad: f64,
    /// Stop-rule target σ of the plane height at the docking holes (40 µm).
    pub target_sigma_m: f64,
    /// Stop-rule least worthwhile gain per reading (1 µm).
    pub min_gain_m: f64,
    /// The arm floor is this fraction of the arm's repeatability along the normal at the
    /// docking pose (1/3: below it the plane's share of the docking error, in quadrature, is
    /// under 5 %).
    pub floor_fraction: f64,
    /// Prior σ of each curvature component (0.1 1/m; the report's 2° bow over 0.5 m is 0.07).
    pub curvature_sigma_per_m: f64,
    /// Clearance the planner keeps beyond the hole radius (2 mm ≈ 3σ of the model's hole
    /// positions).
    pub planner_margin_m: f64,
    /// Planner grid cell in x and y (2 mm) …
    pub planner_xy_step_m: f64,
    /// … and in yaw (1°).
    pub planner_yaw_step_rad: f64,
    /// Planner search bounds: ± this in x and y about its start (0.04 m) …
    pub planner_xy_half_m: f64,
    /// … and ± this in yaw (30°).
    pub planner_yaw_half_rad: f64,
    /// Planner calls allowed in one phase (60).
    pub max_planner_calls: usize,
    /// Holes within this of the site's centre go into the filter's hole map (0.35 m).
    pub hole_map_radius_m: f64,
    /// The arm's calibration accuracy; `None` leaves the systematic term out.
    pub arm_calibration: Option<ArmCalibration>,
    /// Ask the planner *before* moving when a pattern pose's footprints fail the hole test
    /// (saves a motion). `false` (default) reads there anyway — the beams on holes are kept
    /// out a priori, the rest still count — and asks the planner after the gross reading,
    /// as report §7.0 describes.
    pub plan_before_moving: bool,
    /// Where to start instead of the pattern's first pose (e.g. where the arm already is).
    pub first_plate: Option<PlatePose>,
}

impl Default for RangeConfig {
    fn default() -> Self {
        Self {
            min_readings: 3,
            max_readings: 40,
            max_candidates: 120,
            pattern_radius_m: 0.06,
            yaw_half_span_rad: 60f64.to_radians(),
            target_sigma_m: 40e-6,
            min_gain_m: 1e-6,
            floor_fraction: 1.0 / 3.0,
            curvature_sigma_per_m: 0.1,
            planner_margin_m: 2e-3,
            planner_xy_step_m: 2e-3,
            planner_yaw_step_rad: 1f64.to_radians(),
            planner_xy_half_m: 0.04,
            planner_yaw_half_rad: 30f64.to_radians(),
            max_planner_calls: 60,
            hole_map_radius_m: 0.35,
            arm_calibration: Some(ArmCalibration::calibrated_industrial()),
            plan_before_moving: false,
            first_plate: None,
        }
    }
}

/// A plate pose in the tubesheet plane (m, rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlatePose {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

impl PlatePose {
    fn configuration(&self) -> Configuration {
        Configuration {
            x_m: self.x_m,
            y_m: self.y_m,
            yaw_rad: self.yaw_rad,
        }
    }
}

/// What the phase asks of the arm next.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Move to these joints (the plate at `plate` = (x, y, yaw) in the tubesheet plane) and
    /// read the triad there; then call [`RangePhase::feed`].
    MoveTo {
        joints: Joints,
        plate: (f64, f64, f64),
    },
    /// The phase is over.
    Done(Box<RangeResult>),
    /// The phase could not finish; the reason names the value.
    Failed(String),
}

/// Why the planner was asked.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PlanReason {
    /// The candidate pose's footprints fail the hole test before moving (`clear` beams of 3).
    FootprintOnHole { clear: usize },
    /// The readings at this configuration were gross (sensor indices).
    GrossReadings { sensors: [bool; 3] },
}

/// One entry of the phase's log (every decision, in order).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum RangeEvent {
    Start {
        site: [HoleId; 4],
        docking_site_xy_in_base_m: [f64; 2],
        prior_in_model_convention: PlaneEstimate,
        rule: StopRule,
        /// The arm's repeatability along the normal at the docking pose (m), before
        /// `floor_fraction`.
        docking_repeatability_m: f64,
        holes_in_map: usize,
    },
    /// A pattern pose with no inverse-kinematics solution within the limits.
    Unreachable { candidate: usize, plate: PlatePose },
    Planner {
        reason: PlanReason,
        start: PlatePose,
        goal: Option<PlatePose>,
        cost_m: Option<f64>,
        nodes_expanded: usize,
        error: Option<String>,
    },
    StopCheck {
        readings: usize,
        decision: StopDecision,
    },
    Move {
        plate: PlatePose,
        joints: Joints,
        /// Pattern index, or `None` for a planner goal.
        candidate: Option<usize>,
    },
    Reading {
        plate: PlatePose,
        joints_reported: Joints,
        ranges_m: [Option<f64>; 3],
        report: TriadReport,
        /// Filter state after the update, its convention (h at the base z axis).
        plane_after: PlaneState,
    },
    /// A reading the filter refused as a whole (bad value): the estimate is unchanged.
    ReadingRefused { plate: PlatePose, error: String },
    Finished {
        readings: usize,
        reason: StopReason,
        plane: PlaneEstimate,
        covariance_random: Matrix3<f64>,
        covariance_arm_calibration: Matrix3<f64>,
    },
}

/// What the phase produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeResult {
    /// The local plane at the docking holes, model convention, total covariance.
    pub plane: PlaneEstimate,
    /// The filter's part of the covariance (range noise, repeatability, prior).
    pub covariance_random: Matrix3<f64>,
    /// The arm-calibration part, `J S Σ_c Sᵀ Jᵀ` (module docs; zero when
    /// [`RangeConfig::arm_calibration`] is `None`).
    pub covariance_arm_calibration: Matrix3<f64>,
    /// Apply to the model.
    pub change: ModelChange,
    pub readings: usize,
    pub stop_reason: StopReason,
    /// The filter's final state `(h, roll, pitch, k_uu, k_uv, k_vv)` (its convention).
    pub filter_state: [f64; STATE_DIM],
    /// `∂(h, roll, pitch)/∂c` of the result (model convention), 3 × the arm's calibration
    /// parameters in the order of [`calibration_jacobian_at_point`] (no columns when
    /// [`RangeConfig::arm_calibration`] is `None`): the estimate's error due to calibration
    /// errors `c` is this times `c`, to first order.
    pub calibration_sensitivity: Matrix3xX<f64>,
    /// Joints of the first fused reading.
    pub calibration_joints: Option<Joints>,
}

/// Why a phase could not be set up or fed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RangePhaseError {
    #[error("docking site hole {hole} is not on the model's sheet")]
    UnknownHole { hole: HoleId },
    #[error("config.{field} = {value} is not usable")]
    BadConfig { field: &'static str, value: f64 },
    #[error("feed() called while no move was requested")]
    NotAwaitingReading,
    #[error("{0}")]
    Kinematics(String),
    #[error("{0}")]
    Range(#[from] RangeError),
}

/// `(h, roll, pitch)` in the model's convention (height at the reference base `(x, y)`) from
/// the range filter's (height where the plane crosses the base z axis), and its Jacobian
/// `∂(h_model, roll, pitch)/∂(h, roll, pitch)`. Exact: `h_model = h − x tan p / cos r +
/// y tan r` at `(x, y) = reference_xy_m` ([`PlaneState::height_at_xy`]); roll and pitch are the
/// same angles in both (`Rx(roll)·Ry(pitch)`).
pub fn model_plane_from_range(
    plane: &PlaneState,
    reference_xy_m: [f64; 2],
) -> (Vector3<f64>, Matrix3<f64>) {
    let (h, grad) = plane.height_at_xy(reference_xy_m[0], reference_xy_m[1]);
    let mut j = Matrix3::identity();
    j[(0, 1)] = grad[1];
    j[(0, 2)] = grad[2];
    (Vector3::new(h, plane.roll_rad, plane.pitch_rad), j)
}

/// The inverse of [`model_plane_from_range`], with its Jacobian.
pub fn range_plane_from_model(
    height_m: f64,
    roll_rad: f64,
    pitch_rad: f64,
    reference_xy_m: [f64; 2],
) -> (PlaneState, Matrix3<f64>) {
    // h_model = h + f(r, p) with f independent of h, so h = h_model − f(r, p).
    let zero = PlaneState {
        height_m: 0.0,
        roll_rad,
        pitch_rad,
    };
    let (f, grad) = zero.height_at_xy(reference_xy_m[0], reference_xy_m[1]);
    let mut j = Matrix3::identity();
    j[(0, 1)] = -grad[1];
    j[(0, 2)] = -grad[2];
    (
        PlaneState {
            height_m: height_m - f,
            roll_rad,
            pitch_rad,
        },
        j,
    )
}

/// The tangent plane of the filter's surface at tangent-plane offset `(a, b)` from the site
/// point, as `(normal, point)` in the base frame ([`crate::engine::range::surface`]).
fn tangent_plane_at(
    x: &Vec6,
    site_xy: &Point2<f64>,
    ab: &Vector2<f64>,
) -> (Vector3<f64>, Point3<f64>) {
    let [r, _, _] = rotation_and_derivatives(x[1], x[2]);
    let e_u: Vector3<f64> = r.column(0).into_owned();
    let e_v: Vector3<f64> = r.column(1).into_owned();
    let n: Vector3<f64> = r.column(2).into_owned();
    let s = Point3::new(
        site_xy.x,
        site_xy.y,
        x[0] - (n.x * site_xy.x + n.y * site_xy.y) / n.z,
    );
    let (a, b) = (ab.x, ab.y);
    let (k_uu, k_uv, k_vv) = (x[3], x[4], x[5]);
    let w = 0.5 * (k_uu * a * a + 2.0 * k_uv * a * b + k_vv * b * b);
    let w_a = k_uu * a + k_uv * b;
    let w_b = k_uv * a + k_vv * b;
    let p = s + e_u * a + e_v * b + n * w;
    // X_a × X_b = n − w_a e_u − w_b e_v.
    let m = n - e_u * w_a - e_v * w_b;
    (m / m.norm(), p)
}

/// The local plane at the docking holes in the model's convention: the mean over the holes
/// of the filter surface's tangent planes there (`(h at reference xy, roll, pitch)` each),
/// for the surface state `x` tangent at `site_xy` (base frame). `hole_offsets_ab` are the
/// holes' offsets from the site point along the tangent plane's `(e_u, e_v)` axes (m).
/// `None` if a tangent plane is too steep for the roll/pitch convention.
pub fn site_plane_from_state(
    x: &Vec6,
    site_xy: &Point2<f64>,
    hole_offsets_ab: &[Vector2<f64>],
    reference_xy_m: [f64; 2],
) -> Option<Vector3<f64>> {
    let mut sum = Vector3::zeros();
    for ab in hole_offsets_ab {
        let (m, p) = tangent_plane_at(x, site_xy, ab);
        let (roll, pitch) = rpy_from_normal(&m)?;
        let [bx, by] = reference_xy_m;
        let h = p.z - (m.x * (bx - p.x) + m.y * (by - p.y)) / m.z;
        sum += Vector3::new(h, roll, pitch);
    }
    Some(sum / hole_offsets_ab.len().max(1) as f64)
}

/// Steps of the central differences on the filter state (m, rad, rad, 1/m ×3): small
/// against every σ of interest, large against rounding (relative error ~1e-8).
const STATE_STEPS: [f64; STATE_DIM] = [1e-6, 1e-7, 1e-7, 1e-5, 1e-5, 1e-5];

/// [`site_plane_from_state`] and its 3×6 Jacobian (central differences).
pub fn site_plane_and_jacobian(
    x: &Vec6,
    site_xy: &Point2<f64>,
    hole_offsets_ab: &[Vector2<f64>],
    reference_xy_m: [f64; 2],
) -> Option<(Vector3<f64>, SMatrix<f64, 3, STATE_DIM>)> {
    let g = site_plane_from_state(x, site_xy, hole_offsets_ab, reference_xy_m)?;
    let mut j = SMatrix::<f64, 3, STATE_DIM>::zeros();
    for k in 0..STATE_DIM {
        let mut xp = *x;
        let mut xm = *x;
        xp[k] += STATE_STEPS[k];
        xm[k] -= STATE_STEPS[k];
        let gp = site_plane_from_state(&xp, site_xy, hole_offsets_ab, reference_xy_m)?;
        let gm = site_plane_from_state(&xm, site_xy, hole_offsets_ab, reference_xy_m)?;
        j.set_column(k, &((gp - gm) / (2.0 * STATE_STEPS[k])));
    }
    Some((g, j))
}

/// The beams of the triad at joints `q` by the NOMINAL arm, with the repeatability σ; with
/// `with_calibration`, each beam also carries its sensitivity to the arm's calibration
/// parameters ([`calibration_jacobian_at_point`]) for the filter's consider parameters.
pub fn triad_pose(
    arm: &ArmModel,
    ee: &EndEffector,
    q: &Joints,
    range_sigma_m: f64,
    joint_sigma_rad: f64,
    with_calibration: bool,
) -> TriadPose {
    let base_from_flange = arm.forward(q);
    let beams = [0usize, 1, 2].map(|i| {
        let flange_from_range = ee.flange_from_range(i);
        let base_from_range = base_from_flange * flange_from_range;
        let origin = base_from_range * Point3::origin();
        let dir = (base_from_range * Vector3::z()).normalize();
        let origin_in_tip = Point3::from(flange_from_range.translation.vector);
        let j = arm.jacobian_at_point(q, &origin_in_tip);
        let jo: Matrix3x6<f64> = j.fixed_view::<3, 6>(0, 0).into_owned();
        let mut ju = Matrix3x6::zeros();
        for k in 0..JOINT_COUNT {
            let w: Vector3<f64> = j.fixed_view::<3, 1>(3, k).into_owned();
            ju.set_column(k, &w.cross(&dir));
        }
        let mut beam = SensorBeam::without_consider(origin, dir, jo, ju, range_sigma_m);
        if with_calibration {
            let (d_origin, d_direction) =
                calibration_jacobian_at_point(arm, q, &origin_in_tip, &dir);
            beam.consider_origin_jacobian = d_origin;
            beam.consider_direction_jacobian = d_direction;
        }
        beam
    });
    TriadPose {
        beams,
        joint_sigma_rad: [joint_sigma_rad; JOINT_COUNT],
    }
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    joints: Joints,
    plate: PlatePose,
}

/// The range-sensing phase (module docs).
#[derive(Debug, Clone)]
pub struct RangePhase {
    ee: EndEffector,
    arm: ArmModel,
    model: TubesheetModel,
    site: [HoleId; 4],
    config: RangeConfig,
    standoff_m: f64,
    range_sigma_m: f64,
    joint_sigma_rad: f64,
    filter: RangeFilter,
    site_xy_in_base: Point2<f64>,
    site_centre_in_tubesheet: Vector2<f64>,
    docking_yaw_rad: f64,
    hole_offsets_ab: Vec<Vector2<f64>>,
    docking_holes_xy: Vec<Point2<f64>>,
    reference_xy_m: [f64; 2],
    /// Open or unknown holes near the site, tubesheet frame.
    map_holes_in_tubesheet: Vec<Point3<f64>>,
    hole_radius_m: f64,
    hole_sigma_m: f64,
    rule: StopRule,
    q_last: Joints,
    /// Joints of the first fused reading.
    q_central: Option<Joints>,
    next_candidate: usize,
    readings: usize,
    planner_calls: usize,
    pending: Option<Pending>,
    replan_from: Option<(PlatePose, [bool; 3])>,
    last_decision: Option<StopDecision>,
    outcome: Option<Request>,
    events: Vec<RangeEvent>,
}

/// Golden angle (rad): successive sunflower points never line up.
const GOLDEN_ANGLE_RAD: f64 = 2.399_963_229_728_653;
/// Fractional part of the golden ratio, for the yaw sequence.
const GOLDEN_FRACTION: f64 = 0.618_033_988_749_895;

impl RangePhase {
    /// A phase at the model's prior. `site` are the four docking holes (peg 1..4); the arm
    /// starts from `scenario.arm.home_rad`.
    pub fn new(
        scenario: &Scenario,
        arm: &ArmModel,
        model: &TubesheetModel,
        site: [HoleId; 4],
        config: RangeConfig,
    ) -> Result<Self, RangePhaseError> {
        for (field, v) in [
            ("pattern_radius_m", config.pattern_radius_m),
            ("target_sigma_m", config.target_sigma_m),
            ("min_gain_m", config.min_gain_m),
            ("floor_fraction", config.floor_fraction),
            ("curvature_sigma_per_m", config.curvature_sigma_per_m),
            ("planner_margin_m", config.planner_margin_m),
            ("planner_xy_half_m", config.planner_xy_half_m),
            ("planner_xy_step_m", config.planner_xy_step_m),
            ("planner_yaw_step_rad", config.planner_yaw_step_rad),
            ("planner_yaw_half_rad", config.planner_yaw_half_rad),
            ("hole_map_radius_m", config.hole_map_radius_m),
            ("yaw_half_span_rad", config.yaw_half_span_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(RangePhaseError::BadConfig { field, value: v });
            }
        }
        if config.max_readings < config.min_readings.max(1) {
            return Err(RangePhaseError::BadConfig {
                field: "max_readings",
                value: config.max_readings as f64,
            });
        }
        let ee = scenario.end_effector.clone();
        let mut centre = Vector2::zeros();
        let mut holes_ts = Vec::with_capacity(4);
        for h in site {
            let c = model
                .hole_center_in_tubesheet(h)
                .ok_or(RangePhaseError::UnknownHole { hole: h })?;
            centre += Vector2::new(c.x, c.y) / 4.0;
            holes_ts.push(c);
        }
        let yaw = model.placement.yaw_rad;
        let hole_offsets_ab: Vec<Vector2<f64>> = holes_ts
            .iter()
            .map(|c| {
                let d = rot_z(yaw) * Vector3::new(c.x - centre.x, c.y - centre.y, 0.0);
                Vector2::new(d.x, d.y)
            })
            .collect();
        let base_from_ts = model.base_from_tubesheet();
        let site_base = base_from_ts * Point3::new(centre.x, centre.y, 0.0);
        let site_xy_in_base = Point2::new(site_base.x, site_base.y);
        let docking_holes_xy = holes_ts
            .iter()
            .map(|c| {
                let p = base_from_ts * c;
                Point2::new(p.x, p.y)
            })
            .collect();
        let reference_xy_m = model.placement.reference_base_xy_m;

        // The prior: the model's plane, moved to the filter's height convention.
        let prior = &model.plane;
        let (plane_f, j_inv) = range_plane_from_model(
            prior.height_m,
            prior.roll_rad,
            prior.pitch_rad,
            reference_xy_m,
        );
        let cov_f = j_inv * prior.covariance * j_inv.transpose();
        let cov_f = (cov_f + cov_f.transpose()) * 0.5;
        let mut fconfig = FilterConfig::new(site_xy_in_base);
        fconfig.beam_half_angle_rad = scenario.range.beam_rad / 2.0;
        fconfig.footprint_overlap_limit = scenario.range.gross_overlap;
        let mut filter = RangeFilter::with_plane_covariance(
            &plane_f,
            &cov_f,
            config.curvature_sigma_per_m,
            fconfig,
        )?;
        if let Some(cal) = &config.arm_calibration {
            for (field, v) in [
                (
                    "arm_calibration.joint_zero_sigma_rad",
                    cal.joint_zero_sigma_rad,
                ),
                (
                    "arm_calibration.segment_length_sigma_m",
                    cal.segment_length_sigma_m,
                ),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(RangePhaseError::BadConfig { field, value: v });
                }
            }
            filter = filter.with_consider_parameters(&cal.sigmas(arm))?;
        }

        let grid = &model.grid;
        let mut hole_radius_m: f64 = grid.spec.hole_diameter_m / 2.0;
        let mut hole_sigma_m: f64 = 0.0;
        let mut map_holes = Vec::new();
        for id in grid.holes_near(centre, config.hole_map_radius_m) {
            let Some(e) = model.hole(id) else { continue };
            if matches!(e.status, HoleStatus::Plugged | HoleStatus::Sleeved) {
                continue;
            }
            if let Some(c) = model.hole_center_in_tubesheet(id) {
                map_holes.push(c);
                hole_radius_m = hole_radius_m.max(grid.diameter(id) / 2.0);
                hole_sigma_m = hole_sigma_m.max(e.covariance.symmetric_eigenvalues().max().sqrt());
            }
        }

        let joint_sigma_rad = scenario.arm.joint_repeatability_rad;
        let home = scenario.arm.home_rad;
        let (dock_x, dock_y, docking_yaw_rad) =
            plate_for_site(model, &ee, &site).unwrap_or((centre.x, centre.y, 0.0));
        // The docked plate: pegs in to the insertion depth.
        let docked_standoff = (ee.peg.length_m - scenario.docking.insertion_depth_m).max(0.0);
        let docking_target =
            flange_for_plate(model, &ee, dock_x, dock_y, docked_standoff, docking_yaw_rad);
        let docking_repeatability_m = match arm
            .inverse_nearest(&docking_target, &home)
            .map_err(|e| RangePhaseError::Kinematics(e.to_string()))?
        {
            Some(q) => {
                let j = arm
                    .jacobian_at_point(&q, &Point3::from(ee.flange_from_plate.translation.vector));
                let jp: Matrix3x6<f64> = j.fixed_view::<3, 6>(0, 0).into_owned();
                repeatability_along_normal_m(&jp, &[joint_sigma_rad; 6], &model.normal_in_base())
            }
            None => 0.0,
        };
        let rule = StopRule {
            target_sigma_m: config.target_sigma_m,
            arm_floor_sigma_m: docking_repeatability_m * config.floor_fraction,
            min_gain_m: config.min_gain_m,
        };
        let start = RangeEvent::Start {
            site,
            docking_site_xy_in_base_m: [site_xy_in_base.x, site_xy_in_base.y],
            prior_in_model_convention: *prior,
            rule,
            docking_repeatability_m,
            holes_in_map: map_holes.len(),
        };
        Ok(Self {
            ee,
            arm: arm.clone(),
            model: model.clone(),
            site,
            standoff_m: scenario.docking.ranging_standoff_m,
            range_sigma_m: scenario.range.sigma_m,
            joint_sigma_rad,
            filter,
            site_xy_in_base,
            site_centre_in_tubesheet: centre,
            docking_yaw_rad,
            hole_offsets_ab,
            docking_holes_xy,
            reference_xy_m,
            map_holes_in_tubesheet: map_holes,
            hole_radius_m,
            hole_sigma_m,
            rule,
            q_last: home,
            q_central: None,
            next_candidate: 0,
            readings: 0,
            planner_calls: 0,
            pending: None,
            replan_from: None,
            last_decision: None,
            outcome: None,
            events: vec![start],
            config,
        })
    }

    /// Every decision so far, in order.
    pub fn events(&self) -> &[RangeEvent] {
        &self.events
    }

    /// The filter (for inspection).
    pub fn filter(&self) -> &RangeFilter {
        &self.filter
    }

    /// Readings fused or refused so far.
    pub fn readings(&self) -> usize {
        self.readings
    }

    /// The plate pose of pattern candidate `k` ([`RangeConfig::first_plate`] for 0 if set).
    pub fn candidate_pose(&self, k: usize) -> PlatePose {
        if k == 0
            && let Some(p) = self.config.first_plate
        {
            return p;
        }
        let n = self.config.max_readings.max(1) as f64;
        let r = self.config.pattern_radius_m * (((k as f64) + 0.5) / n).min(1.0).sqrt();
        let a = k as f64 * GOLDEN_ANGLE_RAD;
        let f = (k as f64 * GOLDEN_FRACTION).fract();
        PlatePose {
            x_m: self.site_centre_in_tubesheet.x + r * a.cos(),
            y_m: self.site_centre_in_tubesheet.y + r * a.sin(),
            yaw_rad: self.docking_yaw_rad + (2.0 * f - 1.0) * self.config.yaw_half_span_rad,
        }
    }

    /// The model's holes in the base frame, placed by the current estimate.
    pub(crate) fn hole_map(&self) -> HoleMap {
        let (m, _) = model_plane_from_range(&self.filter.plane(), self.reference_xy_m);
        let mut plane = self.model.plane;
        plane.height_m = m[0];
        plane.roll_rad = m[1];
        plane.pitch_rad = m[2];
        let base_from_ts = self.model.base_from_tubesheet_for(&plane);
        HoleMap {
            centres_xy_in_base_m: self
                .map_holes_in_tubesheet
                .iter()
                .map(|c| {
                    let p = base_from_ts * c;
                    Point2::new(p.x, p.y)
                })
                .collect(),
            radius_m: self.hole_radius_m,
            centre_sigma_m: self.hole_sigma_m,
        }
    }

    fn solve(&self, plate: &PlatePose) -> Result<Option<Joints>, RangePhaseError> {
        let target = flange_for_plate(
            &self.model,
            &self.ee,
            plate.x_m,
            plate.y_m,
            self.standoff_m,
            plate.yaw_rad,
        );
        self.arm
            .inverse_nearest(&target, &self.q_last)
            .map_err(|e| RangePhaseError::Kinematics(e.to_string()))
    }

    pub(crate) fn pose_at(&self, q: &Joints) -> TriadPose {
        triad_pose(
            &self.arm,
            &self.ee,
            q,
            self.range_sigma_m,
            self.joint_sigma_rad,
            self.config.arm_calibration.is_some(),
        )
    }

    /// Beams whose footprints pass the filter's a-priori hole test at joints `q`.
    fn clear_beams(&self, q: &Joints, holes: &HoleMap) -> Result<usize, RangePhaseError> {
        Ok(self
            .filter
            .predicted_covariance(&self.pose_at(q), Some(holes))?
            .1)
    }

    /// Asks the planner for the nearest configuration with every footprint clear.
    fn plan_from(&mut self, start: PlatePose, reason: PlanReason) -> Option<PlatePose> {
        if self.planner_calls >= self.config.max_planner_calls {
            return None;
        }
        self.planner_calls += 1;
        let problem = planning::problem_from_model(
            &self.model,
            &self.ee,
            start.configuration(),
            self.config.planner_margin_m,
            Resolution {
                xy_m: self.config.planner_xy_step_m,
                yaw_rad: self.config.planner_yaw_step_rad,
            },
            self.config.planner_xy_half_m,
            self.config.planner_yaw_half_rad,
        );
        let (goal, cost_m, nodes_expanded, error) = match planning::plan(&problem) {
            Ok(report) => {
                let goal = report.plan.as_ref().map(|p| PlatePose {
                    x_m: p.goal.x_m,
                    y_m: p.goal.y_m,
                    yaw_rad: p.goal.yaw_rad,
                });
                (
                    goal,
                    report.plan.as_ref().map(|p| p.cost_m),
                    report.stats.nodes_expanded,
                    None,
                )
            }
            Err(e) => (None, None, 0, Some(e.to_string())),
        };
        self.events.push(RangeEvent::Planner {
            reason,
            start,
            goal,
            cost_m,
            nodes_expanded,
            error,
        });
        goal
    }

    fn finish(&mut self, reason: StopReason) -> Request {
        let req = match self.result(reason) {
            Ok(r) => {
                self.events.push(RangeEvent::Finished {
                    readings: r.readings,
                    reason,
                    plane: r.plane,
                    covariance_random: r.covariance_random,
                    covariance_arm_calibration: r.covariance_arm_calibration,
                });
                Request::Done(Box::new(r))
            }
            Err(e) => Request::Failed(e.to_string()),
        };
        self.outcome = Some(req.clone());
        req
    }

    fn fail(&mut self, reason: String) -> Request {
        let req = Request::Failed(reason);
        self.outcome = Some(req.clone());
        req
    }

    /// The estimate now (module docs), as the phase would return it.
    pub fn result(&self, stop_reason: StopReason) -> Result<RangeResult, RangePhaseError> {
        let x = self.filter.state();
        let p: Mat6 = self.filter.covariance();
        let (g, j) = site_plane_and_jacobian(
            &x,
            &self.site_xy_in_base,
            &self.hole_offsets_ab,
            self.reference_xy_m,
        )
        .ok_or(RangeError::AttitudeOutOfRange {
            normal_z: f64::NAN,
            min: crate::engine::range::plane::MIN_NORMAL_Z,
        })?;
        let cov_random = j * p * j.transpose();
        let cov_random = (cov_random + cov_random.transpose()) * 0.5;
        let calibration_sensitivity: Matrix3xX<f64> = j * self.filter.consider_sensitivity();
        let cov_cal = j * self.filter.consider_covariance() * j.transpose();
        let cov_cal = (cov_cal + cov_cal.transpose()) * 0.5;
        let plane = PlaneEstimate {
            height_m: g[0],
            roll_rad: g[1],
            pitch_rad: g[2],
            covariance: cov_random + cov_cal,
        };
        let mut filter_state = [0.0; STATE_DIM];
        filter_state.copy_from_slice(x.as_slice());
        Ok(RangeResult {
            plane,
            covariance_random: cov_random,
            covariance_arm_calibration: cov_cal,
            change: ModelChange::Plane {
                plane,
                source: format!(
                    "range sensing at {}..{}: {} readings, stop {:?}",
                    self.site[0], self.site[3], self.readings, stop_reason
                ),
            },
            readings: self.readings,
            stop_reason,
            filter_state,
            calibration_sensitivity,
            calibration_joints: self.q_central,
        })
    }

    fn request_move(
        &mut self,
        plate: PlatePose,
        joints: Joints,
        candidate: Option<usize>,
    ) -> Request {
        self.events.push(RangeEvent::Move {
            plate,
            joints,
            candidate,
        });
        self.pending = Some(Pending { joints, plate });
        Request::MoveTo {
            joints,
            plate: (plate.x_m, plate.y_m, plate.yaw_rad),
        }
    }

    /// The stop rule on a candidate; `Some(request)` when the phase ends here.
    fn check_stop(
        &mut self,
        q: &Joints,
        holes: &HoleMap,
    ) -> Result<Option<Request>, RangePhaseError> {
        let pose = self.pose_at(q);
        let d = decide_stop(
            &self.filter,
            Some(&pose),
            Some(holes),
            &self.docking_holes_xy,
            &self.rule,
        )?;
        let stop = d.stop && self.readings >= self.config.min_readings;
        let reason = d.reason;
        self.events.push(RangeEvent::StopCheck {
            readings: self.readings,
            decision: d.clone(),
        });
        self.last_decision = Some(d);
        Ok(stop.then(|| self.finish(reason)))
    }

    /// What to do next (module docs). Repeats the pending move until [`RangePhase::feed`],
    /// and the final `Done`/`Failed` for ever after.
    // Not an `Iterator`: it never runs out (the end repeats) and each call may depend on a
    // `feed` in between; `next` is the sans-I/O protocol's name for "poll".
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Request {
        if let Some(r) = &self.outcome {
            return r.clone();
        }
        if let Some(p) = self.pending {
            return Request::MoveTo {
                joints: p.joints,
                plate: (p.plate.x_m, p.plate.y_m, p.plate.yaw_rad),
            };
        }
        match self.choose() {
            Ok(r) => r,
            Err(e) => self.fail(e.to_string()),
        }
    }

    fn choose(&mut self) -> Result<Request, RangePhaseError> {
        if self.readings >= self.config.max_readings {
            let reason = self
                .last_decision
                .as_ref()
                .map_or(StopReason::Continue, |d| d.reason);
            return Ok(self.finish(reason));
        }
        let holes = self.hole_map();
        // Gross readings at the last configuration: the nearest valid one instead.
        if let Some((from, sensors)) = self.replan_from.take()
            && let Some(goal) = self.plan_from(from, PlanReason::GrossReadings { sensors })
            && goal != from
            && let Some(q) = self.solve(&goal)?
            && self.clear_beams(&q, &holes)? == 3
        {
            if let Some(done) = self.check_stop(&q, &holes)? {
                return Ok(done);
            }
            return Ok(self.request_move(goal, q, None));
        }
        while self.next_candidate < self.config.max_candidates {
            let k = self.next_candidate;
            self.next_candidate += 1;
            let mut plate = self.candidate_pose(k);
            let Some(mut q) = self.solve(&plate)? else {
                self.events.push(RangeEvent::Unreachable {
                    candidate: k,
                    plate,
                });
                continue;
            };
            let clear = self.clear_beams(&q, &holes)?;
            let mut candidate = Some(k);
            if clear < 3 && self.config.plan_before_moving {
                let Some(goal) = self.plan_from(plate, PlanReason::FootprintOnHole { clear })
                else {
                    continue;
                };
                let Some(q_goal) = self.solve(&goal)? else {
                    self.events.push(RangeEvent::Unreachable {
                        candidate: k,
                        plate: goal,
                    });
                    continue;
                };
                if self.clear_beams(&q_goal, &holes)? < 3 {
                    continue;
                }
                plate = goal;
                q = q_goal;
                candidate = None;
            }
            if let Some(done) = self.check_stop(&q, &holes)? {
                return Ok(done);
            }
            return Ok(self.request_move(plate, q, candidate));
        }
        if self.readings >= self.config.min_readings {
            let reason = self
                .last_decision
                .as_ref()
                .map_or(StopReason::Continue, |d| d.reason);
            Ok(self.finish(reason))
        } else {
            Ok(self.fail(format!(
                "only {} readings after {} candidate poses (need {})",
                self.readings, self.config.max_candidates, self.config.min_readings
            )))
        }
    }

    /// The arm's reported joints at the requested pose and the triad's ranges there (`None`
    /// = no echo). A reading the filter refuses (bad value) is logged and leaves the
    /// estimate unchanged. Errors: no move pending, or joints that are not finite.
    pub fn feed(
        &mut self,
        joints_reported: &Joints,
        ranges_m: [Option<f64>; 3],
    ) -> Result<(), RangePhaseError> {
        let Some(p) = self.pending else {
            return Err(RangePhaseError::NotAwaitingReading);
        };
        self.arm
            .check_joints("joints_reported", joints_reported)
            .map_err(|e| RangePhaseError::Kinematics(e.to_string()))?;
        self.pending = None;
        self.q_last = *joints_reported;
        let holes = self.hole_map();
        let reading = TriadReading {
            pose: self.pose_at(joints_reported),
            ranges_m,
        };
        self.readings += 1;
        match self.filter.update(&reading, Some(&holes)) {
            Ok(report) => {
                if self.q_central.is_none() {
                    self.q_central = Some(*joints_reported);
                }
                if report.needs_new_configuration {
                    let sensors = report
                        .beams
                        .map(|b| matches!(b, crate::engine::range::BeamOutcome::Gross { .. }));
                    self.replan_from = Some((p.plate, sensors));
                }
                self.events.push(RangeEvent::Reading {
                    plate: p.plate,
                    joints_reported: *joints_reported,
                    ranges_m,
                    report,
                    plane_after: self.filter.plane(),
                });
            }
            Err(e) => self.events.push(RangeEvent::ReadingRefused {
                plate: p.plate,
                error: e.to_string(),
            }),
        }
        Ok(())
    }
}
