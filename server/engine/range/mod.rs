//! Range sensing (source report §6.1 and §6.1.1): the tubesheet's height and attitude from
//! triads of piezo ranges, first-order error propagation, Kalman fusion of many triads,
//! gross-error rejection and the stop rule ("law of diminishing returns", report §4.0).
//!
//! # What this module owns
//! - [`plane`]: the plane parametrisation (height, roll, pitch) and one triad → plane with
//!   its covariance ([`plane_from_triad`]).
//! - [`surface`]: the filter's surface model (local plane at the docking site plus a
//!   second-order bow) and the predicted range along a beam with its analytic Jacobians.
//! - [`footprint`]: the beam-cone footprint and its overlap with predicted holes.
//! - [`filter`]: the iterated EKF over the surface state, per-beam gating and reports.
//! - [`stop`]: the stop rule and its logged numbers.
//!
//! # Frames and units
//! SI throughout (metres, radians); inches appear only in [`RANGE_MIN_M`]/[`RANGE_MAX_M`]
//! documentation and in error messages.
//! - `base`: the arm base, z up. The tubesheet face is roughly horizontal above the arm,
//!   about 1.2 m up, facing down.
//! - `tubesheet` plane: `base_from_tubesheet` rotation is `Rx(roll) · Ry(pitch)` (yaw, the
//!   in-plane rotation, would be applied last as `· Rz(yaw)`; it cannot be seen by ranges
//!   and does not change the normal). The normal `n = Rx(roll)·Ry(pitch)·ẑ =
//!   (sin p, −sin r cos p, cos r cos p)` points from the face into the tubes, i.e. up, away
//!   from the arm. **Height `h`** is where the plane crosses the base z axis: the plane is
//!   `{X : n·X = h·n_z}`, so it contains the base-frame point `(0, 0, h)`. "Height and RPY"
//!   in reports and in the benchmark always mean this `(h, roll, pitch)`. Note this order
//!   is *not* nalgebra's `from_euler_angles` (`Rz·Ry·Rx`): putting yaw last keeps
//!   `(roll, pitch)` independent of the yaw vision measures later.
//! - Hole centres for the footprint test are given as base-frame horizontal `(x, y)`
//!   coordinates (the model's prediction); footprints are compared in that projection (the
//!   face is within a few degrees of horizontal, so the projection distorts by < 0.2 %).
//!
//! # Where it meets other modules
//! The caller (docking procedure) computes each sensor's origin and beam direction in the
//! base frame by forward kinematics, and their Jacobians with respect to the six joint
//! angles (kinematics area); it passes the joint repeatability σ, and — when the filter has
//! consider parameters (the arm's calibration errors) — each beam's Jacobians with respect
//! to those ([`SensorBeam::consider_origin_jacobian`]). The stop decision and
//! the per-beam reports are serialisable for the job log. When a configuration's beams
//! are gross, [`filter::TriadReport::needs_new_configuration`] flags it for the
//! configuration-space planner (report §7.0).

pub mod filter;
pub mod footprint;
pub mod plane;
pub mod stop;
pub mod surface;

pub use filter::{
    BeamOutcome, FilterConfig, GrossReason, RangeFilter, RangePrior, STATE_DIM, TriadReport,
};
pub use footprint::{FootprintCheck, HoleMap, disc_overlap_area_m2, footprint_overlap};
pub use plane::{PlaneEstimate, PlaneState, plane_from_triad};
pub use stop::{StopDecision, StopReason, StopRule, decide_stop, repeatability_along_normal_m};
pub use surface::{BeamPrediction, predict_range};

use nalgebra::{Matrix3x6, Matrix3xX, Point3, Vector3};
use thiserror::Error;

/// Metres per inch (exact).
pub const M_PER_IN: f64 = 0.0254;
/// Shortest range the piezo sensors report: 4 in (report §6.1).
pub const RANGE_MIN_M: f64 = 4.0 * M_PER_IN;
/// Longest range the piezo sensors report: 24 in (report §6.1).
pub const RANGE_MAX_M: f64 = 24.0 * M_PER_IN;
/// The sensors' stated accuracy, 0.01 in (report §6.1), used as the default range σ.
pub const RANGE_SIGMA_DEFAULT_M: f64 = 0.01 * M_PER_IN;
/// Half-angle of the 10° beam cone (report §6.1: "fairly narrow beam (10 deg.)").
pub const BEAM_HALF_ANGLE_DEFAULT_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// Tolerance on `|direction| = 1` for beam directions passed in.
pub const UNIT_TOLERANCE: f64 = 1e-6;

/// Errors of the range area. Every variant carries the value that explains it.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RangeError {
    /// A value that must be finite is NaN or infinite.
    #[error("{field} is not finite ({value})")]
    NonFinite { field: String, value: f64 },
    /// A range outside the sensor's 4–24 in window.
    #[error(
        "sensor {sensor}: range {range_m} m ({range_in:.3} in) is outside the sensor's 4–24 in window"
    )]
    RangeOutOfLimits {
        sensor: usize,
        range_m: f64,
        range_in: f64,
    },
    /// `plane_from_triad` needs all three ranges.
    #[error("sensor {sensor}: no range (dropout); a single-triad plane needs all three")]
    MissingRange { sensor: usize },
    /// A beam direction that is not a unit vector.
    #[error("sensor {sensor}: beam direction has norm {norm}, expected 1")]
    DirectionNotUnit { sensor: usize, norm: f64 },
    /// A standard deviation (or other positive parameter) that is not usable.
    #[error("{field} must be positive and finite, got {value}")]
    NotPositive { field: String, value: f64 },
    /// A parameter outside its meaningful interval.
    #[error("{field} = {value} is outside [{min}, {max}]")]
    OutOfInterval {
        field: String,
        value: f64,
        min: f64,
        max: f64,
    },
    /// The three footprints are (nearly) collinear: the normal is ill-determined.
    #[error(
        "footprints are nearly collinear: condition number {condition:.3e} exceeds {limit:.1e}"
    )]
    CollinearFootprints { condition: f64, limit: f64 },
    /// A beam that points away from the face (or grazes it).
    #[error(
        "sensor {sensor}: beam points away from the plane (cos incidence {cos_incidence:.4}, need ≥ {min_cos:.3})"
    )]
    BeamAwayFromPlane {
        sensor: usize,
        cos_incidence: f64,
        min_cos: f64,
    },
    /// The surface lies behind the sensor (intersection at a negative range).
    #[error("sensor {sensor}: the surface is behind the sensor (intersection at {range_m} m)")]
    SurfaceBehindSensor { sensor: usize, range_m: f64 },
    /// The computed normal is too far from vertical for (roll, pitch) to describe it.
    #[error("plane normal z component {normal_z:.4} is below {min:.3}: attitude out of range")]
    AttitudeOutOfRange { normal_z: f64, min: f64 },
    /// A matrix that must be positive definite is not (singular innovation or covariance).
    #[error("{what} is not positive definite")]
    NotPositiveDefinite { what: String },
    /// A beam's consider Jacobians do not match the filter's consider parameters.
    #[error(
        "beams[{sensor}]: consider Jacobians have {origin_columns} (origin) and {direction_columns} (direction) columns; the filter has {expected} consider parameters"
    )]
    ConsiderMismatch {
        sensor: usize,
        origin_columns: usize,
        direction_columns: usize,
        expected: usize,
    },
    /// An iteration that did not converge.
    #[error("{what} did not converge in {iterations} iterations (last step {step:.3e})")]
    NotConverged {
        what: String,
        iterations: usize,
        step: f64,
    },
}

/// Sensor index helper for messages: sensors are numbered 0, 1, 2.
pub const SENSOR_COUNT: usize = 3;

/// One range sensor's beam at one arm pose, all in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorBeam {
    /// Transducer face centre in the base frame (m), from forward kinematics.
    pub origin_in_base: Point3<f64>,
    /// Unit beam axis in the base frame (the plate normal for this sensor).
    pub direction_in_base: Vector3<f64>,
    /// ∂origin/∂q (m/rad), 3×6, the positional rows of the manipulator Jacobian moved to the
    /// sensor origin.
    pub origin_jacobian: Matrix3x6<f64>,
    /// ∂direction/∂q (1/rad), 3×6: column k is `ω_k × direction` for revolute joint k.
    pub direction_jacobian: Matrix3x6<f64>,
    /// ∂origin/∂c, 3×p: the origin's sensitivity to the filter's *consider* parameters `c`
    /// (errors the same at every reading, e.g. the arm's calibration; see
    /// [`filter::RangeFilter::with_consider_parameters`]). Zero columns when the filter has
    /// none ([`SensorBeam::without_consider`]).
    pub consider_origin_jacobian: Matrix3xX<f64>,
    /// ∂direction/∂c, 3×p, as `consider_origin_jacobian`.
    pub consider_direction_jacobian: Matrix3xX<f64>,
    /// σ of the measured range (m); the report's 0.01 in is [`RANGE_SIGMA_DEFAULT_M`].
    pub range_sigma_m: f64,
}

impl SensorBeam {
    /// A beam with no consider parameters (empty consider Jacobians).
    pub fn without_consider(
        origin_in_base: Point3<f64>,
        direction_in_base: Vector3<f64>,
        origin_jacobian: Matrix3x6<f64>,
        direction_jacobian: Matrix3x6<f64>,
        range_sigma_m: f64,
    ) -> Self {
        Self {
            origin_in_base,
            direction_in_base,
            origin_jacobian,
            direction_jacobian,
            consider_origin_jacobian: Matrix3xX::zeros(0),
            consider_direction_jacobian: Matrix3xX::zeros(0),
            range_sigma_m,
        }
    }

    /// Number of consider parameters this beam's Jacobians are for.
    pub fn consider_count(&self) -> usize {
        self.consider_origin_jacobian.ncols()
    }
}

/// The three beams at one arm pose, and the arm's joint repeatability there.
#[derive(Debug, Clone, PartialEq)]
pub struct TriadPose {
    pub beams: [SensorBeam; 3],
    /// 1-σ repeatability of each joint (rad); joints independent (Smith & Cheeseman 1986).
    pub joint_sigma_rad: [f64; 6],
}

/// A triad of ranges taken at one pose. `None` = no echo (dropout).
#[derive(Debug, Clone, PartialEq)]
pub struct TriadReading {
    pub pose: TriadPose,
    pub ranges_m: [Option<f64>; 3],
}

fn check_finite(field: impl FnOnce() -> String, value: f64) -> Result<(), RangeError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(RangeError::NonFinite {
            field: field(),
            value,
        })
    }
}

fn check_positive(field: impl FnOnce() -> String, value: f64) -> Result<(), RangeError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(RangeError::NotPositive {
            field: field(),
            value,
        })
    }
}

impl TriadPose {
    /// Checks every number: finite origins, unit directions, finite Jacobians, positive
    /// range σ, non-negative finite joint σ. Names the offending field.
    pub fn validate(&self) -> Result<(), RangeError> {
        for (i, beam) in self.beams.iter().enumerate() {
            for k in 0..3 {
                check_finite(
                    || format!("beams[{i}].origin_in_base[{k}]"),
                    beam.origin_in_base[k],
                )?;
                check_finite(
                    || format!("beams[{i}].direction_in_base[{k}]"),
                    beam.direction_in_base[k],
                )?;
            }
            let norm = beam.direction_in_base.norm();
            if (norm - 1.0).abs() > UNIT_TOLERANCE {
                return Err(RangeError::DirectionNotUnit { sensor: i, norm });
            }
            for (k, v) in beam.origin_jacobian.iter().enumerate() {
                check_finite(|| format!("beams[{i}].origin_jacobian[{k}]"), *v)?;
            }
            for (k, v) in beam.direction_jacobian.iter().enumerate() {
                check_finite(|| format!("beams[{i}].direction_jacobian[{k}]"), *v)?;
            }
            for (k, v) in beam.consider_origin_jacobian.iter().enumerate() {
                check_finite(|| format!("beams[{i}].consider_origin_jacobian[{k}]"), *v)?;
            }
            for (k, v) in beam.consider_direction_jacobian.iter().enumerate() {
                check_finite(
                    || format!("beams[{i}].consider_direction_jacobian[{k}]"),
                    *v,
                )?;
            }
            if beam.consider_direction_jacobian.ncols() != beam.consider_count() {
                return Err(RangeError::ConsiderMismatch {
                    sensor: i,
                    origin_columns: beam.consider_count(),
                    direction_columns: beam.consider_direction_jacobian.ncols(),
                    expected: beam.consider_count(),
                });
            }
            check_positive(|| format!("beams[{i}].range_sigma_m"), beam.range_sigma_m)?;
        }
        for (k, s) in self.joint_sigma_rad.iter().enumerate() {
            if !(s.is_finite() && *s >= 0.0) {
                return Err(RangeError::NotPositive {
                    field: format!("joint_sigma_rad[{k}] (must be ≥ 0)"),
                    value: *s,
                });
            }
        }
        Ok(())
    }
}

impl TriadReading {
    /// [`TriadPose::validate`] plus: every present range finite and inside 4–24 in.
    pub fn validate(&self) -> Result<(), RangeError> {
        self.pose.validate()?;
        for (i, r) in self.ranges_m.iter().enumerate() {
            if let Some(r) = *r {
                check_finite(|| format!("ranges_m[{i}]"), r)?;
                if !(RANGE_MIN_M..=RANGE_MAX_M).contains(&r) {
                    return Err(RangeError::RangeOutOfLimits {
                        sensor: i,
                        range_m: r,
                        range_in: r / M_PER_IN,
                    });
                }
            }
        }
        Ok(())
    }
}
