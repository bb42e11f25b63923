//! Camera calibration by Tsai's method (source report §6.3; R. Y. Tsai, "A versatile camera
//! calibration technique for high-accuracy 3D machine vision metrology using off-the-shelf TV
//! cameras and lenses", IEEE J. Robotics and Automation RA-3(4), 1987), refined jointly by
//! Levenberg–Marquardt, with residuals, parameter covariance, hand–eye calibration and the
//! detection of the calibration target's dots.
//!
//! The camera model (as in [`crate::engine::camera`]): world point `Pw` (mm) → camera
//! `Pc = R·Pw + T`; undistorted image plane `Xu = f·Xc/Zc, Yu = f·Yc/Zc`; radial distortion
//! `Xu = Xd·(1 + κ1·r² + κ2·r⁴)`, `Yu = Yd·(1 + κ1·r² + κ2·r⁴)`, `r² = Xd² + Yd²` (mm on the
//! sensor); pixels `u = sx·Xd/dx + Cx`, `v = Yd/dy + Cy`, with `(Cx, Cy)` the given image centre
//! and `(dx, dy)` the given sensor element size. Unknowns: R, T (6 extrinsic), f, κ1, κ2, sx
//! (intrinsic); the centre is refined too when the data supports it (see
//! [`CalibrationOptions::max_variance_inflation`]).
//!
//! Frames and units: `camera_from_world` maps the world (calibration target) frame into the
//! camera frame (x right, y down, z forward), lengths in mm as Tsai and the formats use;
//! pixels with (0,0) the centre of the top-left pixel. The hand–eye stage works in metres (SI,
//! as kinematics). Where it meets others: the guided *calibrate* job (the lead's) detects the
//! target with [`detect_target_points`], calls [`calibrate`] and stores a [`TsaiCalibration`];
//! vision uses its intrinsics and the hand–eye `flange_from_camera`.
//!
//! Pure: no I/O, no clock, randomness only from seeds passed in.

mod detect;
mod hand_eye;
mod linear;
pub(crate) mod model;
mod multiview;
mod refine;
mod target;
#[cfg(test)]
pub(crate) mod test_support;

pub use detect::{
    DarkBlob, DetectError, DetectOptions, dark_blobs, detect_target_points,
    detect_target_points_with,
};
pub use hand_eye::{HandEyeCalibration, HandEyeObservation, solve_hand_eye, solve_hand_eye_near};
pub use model::{CameraParams, NPARAM, P_K2, PARAMETER_NAMES};
pub use multiview::{MultiViewCalibration, SharedIntrinsics, ViewPoints, ViewPose, refine_views};
pub use target::TwoPlaneTarget;

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::engine::camera::TsaiIntrinsics;
use model::{P_CX, P_CY, P_F, P_K1, P_ROT, P_SX, P_T};

/// Errors of the calibration area; each carries the numbers that explain it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Fewer points than the variant's linear stage needs.
    #[error("{variant} calibration needs at least {required} points, got {count}")]
    TooFewPoints {
        variant: TargetVariant,
        count: usize,
        required: usize,
    },
    /// A NaN or infinite input value.
    #[error("{field} is not a finite number ({value})")]
    NonFinite { field: String, value: f64 },
    /// An input value out of its domain.
    #[error("{field} = {value} is invalid: {reason}")]
    InvalidInput {
        field: String,
        value: f64,
        reason: &'static str,
    },
    /// An image point outside the image.
    #[error("points[{index}].image_px = ({u}, {v}) lies outside the {width}×{height} image")]
    PointOutsideImage {
        index: usize,
        u: f64,
        v: f64,
        width: u32,
        height: u32,
    },
    /// The world points lie on a line (ratio of the second to the first principal spread).
    #[error("the world points are collinear (spread ratio {spread_ratio:.3e})")]
    CollinearWorldPoints { spread_ratio: f64 },
    /// The image points lie on a line (a target plane seen edge-on).
    #[error("the image points are collinear (spread ratio {spread_ratio:.3e})")]
    CollinearImagePoints { spread_ratio: f64 },
    /// A coplanar target (nearly) parallel to the image plane: Tsai's method is singular there,
    /// `f` and `Tz` cannot be separated.
    #[error(
        "the coplanar target is within {tilt_deg:.3}° of parallel to the image plane (Tsai's \
         method needs at least {min_tilt_deg:.3}°): tilt the target or use two planes"
    )]
    TargetParallelToImage { tilt_deg: f64, min_tilt_deg: f64 },
    /// A linear system without a unique solution.
    #[error("degenerate point configuration in {stage} (condition {condition:.3e})")]
    Degenerate { stage: &'static str, condition: f64 },
    /// The starting camera puts a point behind itself or outside the distortion's range.
    #[error("the linear estimate puts a point behind the camera or outside the distortion range")]
    StartNotEvaluable,
    /// The refinement did not converge.
    #[error(
        "refinement did not converge after {iterations} iterations (RMS residual {rms_px:.4} px, \
         last step {last_step_px:.3e} px)"
    )]
    NotConverged {
        iterations: usize,
        rms_px: f64,
        last_step_px: f64,
    },
    /// Hand–eye calibration with too few arm poses.
    #[error("hand-eye calibration needs at least {required} arm poses, got {count}")]
    HandEyeTooFewPoses { count: usize, required: usize },
    /// Hand–eye poses that do not determine the transform.
    #[error("hand-eye poses are degenerate: {reason} ({value:.3e})")]
    HandEyeDegenerate { reason: &'static str, value: f64 },
}

/// Which of Tsai's two variants the points call for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetVariant {
    /// All points on one plane (≥ 5 points).
    Coplanar,
    /// Points spanning 3-D, e.g. the report's two planes of twelve (≥ 7 points).
    NonCoplanar,
}

impl TargetVariant {
    /// Minimum number of points of the variant's linear stage (Tsai 1987).
    pub fn required_points(self) -> usize {
        match self {
            TargetVariant::Coplanar => 5,
            TargetVariant::NonCoplanar => 7,
        }
    }
}

impl std::fmt::Display for TargetVariant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TargetVariant::Coplanar => "coplanar",
            TargetVariant::NonCoplanar => "non-coplanar",
        })
    }
}

/// One correspondence: a known target point and where it was seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationPoint {
    /// Point in the world (target) frame, mm.
    pub world_mm: Point3<f64>,
    /// Its image, px.
    pub image_px: Point2<f64>,
}

/// Everything a calibration is computed from.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationInput {
    /// Image size (width, height), px.
    pub image_size: [u32; 2],
    /// The given (manufacturer's) image centre, px.
    pub center_px: [f64; 2],
    /// Sensor element size (dx, dy), mm.
    pub pixel_size_mm: [f64; 2],
    /// Points used in the fit.
    pub points: Vec<CalibrationPoint>,
    /// Points not used in the fit, only evaluated (may be empty).
    pub held_out: Vec<CalibrationPoint>,
}

/// Tuning of [`calibrate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationOptions {
    /// Keep the image centre at the given value (`--fixed-center`).
    pub fixed_center: bool,
    /// Iteration limit of each Levenberg–Marquardt run.
    pub max_iterations: usize,
    /// The conditioning test that decides whether the data supports an optional parameter
    /// (κ2, the centre `(Cx, Cy)` as a pair, and `sx` for coplanar targets). Its variance
    /// inflation factor (VIF) — its entry on the diagonal of the inverse of the Jacobi-scaled
    /// normal matrix `D⁻¹JᵀJD⁻¹` (`D = √diag JᵀJ`) over all free parameters, evaluated at the
    /// fit without the optional ones — says how many times its variance grows through its
    /// correlation with the others. Optional parameters are added together; while the largest
    /// VIF among them exceeds this bound, the worst one is fixed at its given value and the
    /// test repeated. The default, 5·10⁵ (standard error inflated ≈ 700-fold), sits between
    /// measured values: the report's two-plane target at 152 mm with tilts ≤ 6° gives a
    /// centre VIF of at most 2.6·10⁵ over 300 seeded cameras (refined); a single plane tilted
    /// 5–40° gives 0.9–2.3·10⁶ (kept fixed — refining it there worsens the held-out error,
    /// 1.098 vs 1.074 × the noise floor, and can run off along the f–Tz valley). The VIF
    /// depends on the geometry and the current estimate only, not on the noise level.
    pub max_variance_inflation: f64,
    /// Smallest tilt (rad) between a coplanar target and the image plane that is accepted.
    pub min_coplanar_tilt_rad: f64,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            fixed_center: false,
            max_iterations: 200,
            max_variance_inflation: 5e5,
            min_coplanar_tilt_rad: 1f64.to_radians(),
        }
    }
}

/// Mean and maximum of a set of errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    /// Mean, in the unit of the field holding it.
    pub mean: f64,
    /// Maximum, same unit.
    pub max: f64,
}

impl ErrorStats {
    fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self {
                mean: 0.0,
                max: 0.0,
            };
        }
        Self {
            mean: values.iter().sum::<f64>() / values.len() as f64,
            max: values.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// Residuals of one point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PointResidual {
    /// Projected minus observed pixel, px (`None` if the point does not project).
    pub residual_px: Option<[f64; 2]>,
    /// Distance between the pixel back-projected onto the point's plane and the point, mm
    /// (`None` if the ray misses the plane).
    pub object_err_mm: Option<f64>,
}

/// Residuals of a set of points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResidualSet {
    /// RMS over points of the Euclidean reprojection error, px.
    pub rms_px: f64,
    /// Object-space error over the points whose ray meets their plane, mm.
    pub object_err_mm: ErrorStats,
    /// Per point, in input order.
    pub per_point: Vec<PointResidual>,
}

/// How the decision on one optional parameter was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterSupport {
    /// Parameter name(s), from [`PARAMETER_NAMES`].
    pub names: Vec<String>,
    /// This parameter's variance inflation factor when it was last considered (the largest
    /// over its components); `None` when it was never considered or the normal matrix was
    /// singular.
    pub variance_inflation: Option<f64>,
    /// Whether it was refined.
    pub refined: bool,
    /// Why not, when not.
    pub reason: Option<String>,
}

/// A finished calibration: parameters, covariance, residuals and how it was reached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TsaiCalibration {
    /// Which variant of Tsai's linear stage was used.
    pub variant: TargetVariant,
    /// The camera's intrinsics (centre as refined, or as given).
    pub intrinsics: TsaiIntrinsics,
    /// Rotation of `camera_from_world`, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation of `camera_from_world`, mm.
    pub t_mm: [f64; 3],
    /// Which of the twelve parameters (order of [`PARAMETER_NAMES`]) were refined.
    pub refined: [bool; NPARAM],
    /// Covariance of the twelve parameters (zero rows/columns for fixed ones), units of
    /// [`PARAMETER_NAMES`]; the rotation block is that of a left rotation increment in camera
    /// axes. `None` when no degree of freedom is left.
    pub covariance: Option<[[f64; NPARAM]; NPARAM]>,
    /// Residual standard deviation per pixel coordinate, px (`√(|r|²/(2N − p))`).
    pub sigma_px: Option<f64>,
    /// Residuals of the fitted points.
    pub residuals: ResidualSet,
    /// Residuals of the held-out points, if any were given.
    pub held_out: Option<ResidualSet>,
    /// Decisions on the optional parameters.
    pub support: Vec<ParameterSupport>,
    /// Levenberg–Marquardt iterations, all runs together.
    pub iterations: usize,
}

impl TsaiCalibration {
    /// The fitted camera as [`CameraParams`].
    pub fn camera(&self) -> CameraParams {
        let m = Matrix3::from_fn(|r, c| self.rotation[r][c]);
        CameraParams {
            rotation: Rotation3::from_matrix_unchecked(m),
            t_mm: Vector3::from(self.t_mm),
            intrinsics: self.intrinsics,
        }
    }

    /// `camera_from_world` with the translation in mm.
    pub fn camera_from_world_mm(&self) -> Isometry3<f64> {
        let c = self.camera();
        Isometry3::from_parts(
            Translation3::from(c.t_mm),
            UnitQuaternion::from_rotation_matrix(&c.rotation),
        )
    }

    /// `camera_from_world` with the translation in metres (for hand–eye and kinematics).
    pub fn camera_from_world_m(&self) -> Isometry3<f64> {
        let mut iso = self.camera_from_world_mm();
        iso.translation.vector *= 1e-3;
        iso
    }

    /// Covariance of the pose `(δ rot rad, T m)` of `camera_from_world`, as
    /// [`HandEyeObservation::camera_pose_covariance`] takes it; `None` without covariance.
    pub fn pose_covariance_m(&self) -> Option<Matrix6<f64>> {
        let cov = self.covariance?;
        let scale = |i: usize| if i < 3 { 1.0 } else { 1e-3 };
        Some(Matrix6::from_fn(|r, c| {
            cov[P_ROT + r][P_ROT + c] * scale(r) * scale(c)
        }))
    }

    /// Standard deviation of a parameter (index into [`PARAMETER_NAMES`]); 0 for fixed ones.
    pub fn sigma(&self, index: usize) -> Option<f64> {
        let cov = self.covariance?;
        cov.get(index).map(|row| row[index].max(0.0).sqrt())
    }
}

/// Relative spread below which points count as collinear (second/first principal spread).
const COLLINEAR_RATIO: f64 = 1e-6;
/// Relative thickness below which points count as coplanar (third/first principal spread).
const COPLANAR_RATIO: f64 = 1e-6;

/// Principal spreads (singular values of the centred points, descending) and the principal
/// axes as columns.
fn principal_axes(points: &[Point3<f64>]) -> (Vector3<f64>, Matrix3<f64>, Vector3<f64>) {
    let n = points.len() as f64;
    let centre = points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - centre;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let spreads = Vector3::from_fn(|i, _| eig.eigenvalues[order[i]].max(0.0).sqrt());
    let axes = Matrix3::from_columns(&[
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
        eig.eigenvectors.column(order[2]).into_owned(),
    ]);
    (spreads, axes, centre)
}

fn check_finite(field: String, value: f64) -> Result<(), CalibrationError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(CalibrationError::NonFinite { field, value })
    }
}

fn validate(input: &CalibrationInput) -> Result<(), CalibrationError> {
    for (i, &s) in input.image_size.iter().enumerate() {
        if s == 0 {
            return Err(CalibrationError::InvalidInput {
                field: format!("image_size[{i}]"),
                value: 0.0,
                reason: "must be positive",
            });
        }
    }
    for (i, &c) in input.center_px.iter().enumerate() {
        check_finite(format!("center_px[{i}]"), c)?;
    }
    for (i, &d) in input.pixel_size_mm.iter().enumerate() {
        check_finite(format!("pixel_size_mm[{i}]"), d)?;
        if d <= 0.0 {
            return Err(CalibrationError::InvalidInput {
                field: format!("pixel_size_mm[{i}]"),
                value: d,
                reason: "must be positive",
            });
        }
    }
    let [w, h] = input.image_size;
    for (list, name) in [(&input.points, "points"), (&input.held_out, "held_out")] {
        for (i, p) in list.iter().enumerate() {
            for (k, v) in p.world_mm.iter().enumerate() {
                check_finite(format!("{name}[{i}].world_mm[{k}]"), *v)?;
            }
            for (k, v) in p.image_px.iter().enumerate() {
                check_finite(format!("{name}[{i}].image_px[{k}]"), *v)?;
            }
            let (u, v) = (p.image_px.x, p.image_px.y);
            if name == "points"
                && !(u >= -0.5 && u <= w as f64 - 0.5 && v >= -0.5 && v <= h as f64 - 0.5)
            {
                return Err(CalibrationError::PointOutsideImage {
                    index: i,
                    u,
                    v,
                    width: w,
                    height: h,
                });
            }
        }
    }
    Ok(())
}

/// The plane each point is measured on for the object-space error: for a coplanar target its
/// plane; for a non-coplanar one the plane `z = const` of the world frame through the point
/// (the report's target is two such planes).
fn point_plane_normal(variant: TargetVariant, plane_normal: &Vector3<f64>) -> Vector3<f64> {
    match variant {
        TargetVariant::Coplanar => *plane_normal,
        TargetVariant::NonCoplanar => Vector3::z(),
    }
}

/// Reprojection and object-space residuals of points through a camera. Object-space error:
/// the observed pixel back-projected onto the point's plane (see [`calibrate`]) vs the point.
pub fn residual_set(
    camera: &CameraParams,
    points: &[CalibrationPoint],
    plane_normal_in_world: &Vector3<f64>,
) -> ResidualSet {
    let mut per_point = Vec::with_capacity(points.len());
    let mut sq = 0.0;
    let mut projected = 0usize;
    let mut obj = Vec::with_capacity(points.len());
    for p in points {
        let res = camera
            .project(&p.world_mm)
            .map(|px| [px.x - p.image_px.x, px.y - p.image_px.y]);
        if let Some(r) = res {
            sq += r[0] * r[0] + r[1] * r[1];
            projected += 1;
        }
        let err = camera
            .back_project_to_plane(p.image_px, &p.world_mm, plane_normal_in_world)
            .map(|b| (b - p.world_mm).norm());
        if let Some(e) = err {
            obj.push(e);
        }
        per_point.push(PointResidual {
            residual_px: res,
            object_err_mm: err,
        });
    }
    let rms_px = if projected == 0 {
        0.0
    } else {
        (sq / projected as f64).sqrt()
    };
    ResidualSet {
        rms_px,
        object_err_mm: ErrorStats::of(&obj),
        per_point,
    }
}

/// Calibrates a camera from point correspondences by Tsai's method and a joint
/// Levenberg–Marquardt refinement (Tsai 1987; source report §6.3).
///
/// 1. Validation and classification: collinear world or image points are refused; points
///    whose third principal spread is below 1e-6 of the first are coplanar (≥ 5 needed),
///    others non-coplanar (≥ 7 needed).
/// 2. Tsai's linear stages at the given centre, κ = 0 (see `linear`); a coplanar target
///    within `min_coplanar_tilt_rad` of the image plane is refused.
/// 3. Levenberg–Marquardt on the pixel residuals over R (left rotation increment), T, f, κ1
///    (and sx for non-coplanar targets), from each linear candidate; the best is kept.
/// 4. The optional parameters — κ2, sx (coplanar), the centre (unless `fixed_center`) — are
///    added while the conditioning test of [`CalibrationOptions::max_variance_inflation`]
///    passes and at least one degree of freedom is left; then a second refinement.
/// 5. Covariance `σ²(JᵀJ)⁻¹` at the solution, reprojection and object-space residuals, and
///    the held-out points' residuals.
pub fn calibrate(
    input: &CalibrationInput,
    options: &CalibrationOptions,
) -> Result<TsaiCalibration, CalibrationError> {
    validate(input)?;
    let world: Vec<Point3<f64>> = input.points.iter().map(|p| p.world_mm).collect();
    let pixels: Vec<Point2<f64>> = input.points.iter().map(|p| p.image_px).collect();
    if world.len() < 3 {
        return Err(CalibrationError::TooFewPoints {
            variant: TargetVariant::Coplanar,
            count: world.len(),
            required: TargetVariant::Coplanar.required_points(),
        });
    }
    let (spreads, axes, centre) = principal_axes(&world);
    let collinear = spreads[1] / spreads[0];
    if !(spreads[0] > 0.0 && collinear >= COLLINEAR_RATIO) {
        return Err(CalibrationError::CollinearWorldPoints {
            spread_ratio: if spreads[0] > 0.0 { collinear } else { 0.0 },
        });
    }
    let image_as_3d: Vec<Point3<f64>> = pixels.iter().map(|p| Point3::new(p.x, p.y, 0.0)).collect();
    let (ispreads, _, _) = principal_axes(&image_as_3d);
    let icollinear = ispreads[1] / ispreads[0];
    if !(ispreads[0] > 0.0 && icollinear >= COLLINEAR_RATIO) {
        return Err(CalibrationError::CollinearImagePoints {
            spread_ratio: if ispreads[0] > 0.0 { icollinear } else { 0.0 },
        });
    }
    let variant = if spreads[2] / spreads[0] < COPLANAR_RATIO {
        TargetVariant::Coplanar
    } else {
        TargetVariant::NonCoplanar
    };
    if world.len() < variant.required_points() {
        return Err(CalibrationError::TooFewPoints {
            variant,
            count: world.len(),
            required: variant.required_points(),
        });
    }
    for (name, value) in [
        ("max_variance_inflation", options.max_variance_inflation),
        ("min_coplanar_tilt_rad", options.min_coplanar_tilt_rad),
    ] {
        check_finite(format!("options.{name}"), value)?;
    }

    let given = TsaiIntrinsics {
        f_mm: 1.0,
        kappa1: 0.0,
        kappa2: 0.0,
        sx: 1.0,
        center_px: input.center_px,
        pixel_size_mm: input.pixel_size_mm,
        image_size: input.image_size,
    };
    // Plane of a coplanar target: normal = least principal axis, oriented toward +z of the
    // world where possible; `plane_from_world` puts it at z = 0.
    let mut normal = axes.column(2).into_owned();
    if normal.z < 0.0 {
        normal = -normal;
    }
    let estimate = match variant {
        TargetVariant::NonCoplanar => linear::linear_non_coplanar(&given, &world, &pixels)?,
        TargetVariant::Coplanar => {
            let e1 = axes.column(0).into_owned();
            let e2 = normal.cross(&e1);
            let world_from_plane_rot =
                Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[e1, e2, normal]));
            let world_from_plane = Isometry3::from_parts(
                Translation3::from(centre),
                UnitQuaternion::from_rotation_matrix(&world_from_plane_rot),
            );
            linear::linear_coplanar(
                &given,
                &world,
                &pixels,
                &world_from_plane.inverse(),
                options.min_coplanar_tilt_rad,
            )?
        }
    };

    let mut base: Vec<usize> = (P_ROT..P_ROT + 3).chain(P_T..P_T + 3).collect();
    base.extend([P_F, P_K1]);
    if variant == TargetVariant::NonCoplanar {
        base.push(P_SX);
    }
    let mut best: Option<refine::LmOutcome> = None;
    let mut first_err = None;
    for start in &estimate.candidates {
        match refine::levenberg_marquardt(start, &world, &pixels, &base, options.max_iterations) {
            Ok(out) => {
                if best.as_ref().is_none_or(|b| out.cost < b.cost) {
                    best = Some(out);
                }
            }
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    let Some(fit0) = best else {
        return Err(first_err.unwrap_or(CalibrationError::StartNotEvaluable));
    };

    // Optional parameter groups, in the order they are dropped when the data cannot carry
    // them all: the one with the largest variance inflation goes first.
    let mut groups: Vec<Vec<usize>> = vec![vec![P_K2]];
    if variant == TargetVariant::Coplanar {
        groups.push(vec![P_SX]);
    }
    let mut support: Vec<ParameterSupport> = Vec::new();
    if !options.fixed_center {
        groups.push(vec![P_CX, P_CY]);
    }
    let mut vif_seen: Vec<Option<f64>> = vec![None; groups.len()];
    let mut active: Vec<bool> = vec![true; groups.len()];
    let mut dropped_reason: Vec<Option<String>> = vec![None; groups.len()];
    loop {
        let mut free = base.clone();
        for (g, on) in groups.iter().zip(&active) {
            if *on {
                free.extend(g);
            }
        }
        if free.len() == base.len() {
            break;
        }
        if free.len() >= 2 * world.len() {
            // No degree of freedom left: drop the last active group.
            if let Some(last) = active.iter().rposition(|a| *a) {
                active[last] = false;
                dropped_reason[last] = Some(format!(
                    "{} parameters would leave no degree of freedom with {} residuals",
                    free.len(),
                    2 * world.len()
                ));
            }
            continue;
        }
        let vif = refine::evaluate(&fit0.params, &world, &pixels, &free)
            .and_then(|(_, j)| refine::variance_inflation(&j));
        // Largest VIF within each active group (infinite when the matrix is singular).
        let mut group_vif: Vec<(usize, f64)> = Vec::new();
        for (gi, g) in groups.iter().enumerate() {
            if !active[gi] {
                continue;
            }
            let v = vif.as_ref().map_or(f64::INFINITY, |v| {
                g.iter()
                    .filter_map(|p| free.iter().position(|q| q == p).map(|i| v[i]))
                    .fold(0.0, f64::max)
            });
            vif_seen[gi] = Some(v);
            group_vif.push((gi, v));
        }
        let Some((drop, v)) = group_vif.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1)) else {
            break;
        };
        if v <= options.max_variance_inflation {
            break;
        }
        active[drop] = false;
        dropped_reason[drop] = Some(format!(
            "variance inflation {v:.3e} exceeds {:.3e}: too entangled with the other parameters",
            options.max_variance_inflation
        ));
    }
    let mut free = base.clone();
    for (gi, g) in groups.iter().enumerate() {
        if active[gi] {
            free.extend(g);
        }
        support.push(ParameterSupport {
            names: g.iter().map(|p| PARAMETER_NAMES[*p].to_string()).collect(),
            variance_inflation: vif_seen[gi].filter(|v| v.is_finite()),
            refined: active[gi],
            reason: dropped_reason[gi].clone(),
        });
    }
    if options.fixed_center {
        support.push(ParameterSupport {
            names: vec![PARAMETER_NAMES[P_CX].into(), PARAMETER_NAMES[P_CY].into()],
            variance_inflation: None,
            refined: false,
            reason: Some("fixed_center requested".into()),
        });
    }
    let fit = if free.len() > base.len() {
        let out = refine::levenberg_marquardt(
            &fit0.params,
            &world,
            &pixels,
            &free,
            options.max_iterations,
        )?;
        refine::LmOutcome {
            iterations: out.iterations + fit0.iterations,
            ..out
        }
    } else {
        fit0
    };
    let camera = fit.params;
    let cov = refine::covariance(&camera, &world, &pixels, &free);
    let mut refined = [false; NPARAM];
    for &p in &free {
        refined[p] = true;
    }
    let plane_normal = point_plane_normal(variant, &normal);
    let residuals = residual_set(&camera, &input.points, &plane_normal);
    let held_out =
        (!input.held_out.is_empty()).then(|| residual_set(&camera, &input.held_out, &plane_normal));
    let m = camera.rotation.matrix();
    Ok(TsaiCalibration {
        variant,
        intrinsics: camera.intrinsics,
        rotation: [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ],
        t_mm: [camera.t_mm.x, camera.t_mm.y, camera.t_mm.z],
        refined,
        covariance: cov.map(|c| c.0),
        sigma_px: cov.map(|c| c.1),
        residuals,
        held_out,
        support,
        iterations: fit.iterations,
    })
}

#[cfg(test)]
mod tests;
