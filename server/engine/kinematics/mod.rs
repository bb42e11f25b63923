//! Arm kinematics: the URDF arm model, forward kinematics, geometric Jacobians, joint limits
//! and inverse kinematics (analytic for spherical-wrist arms, damped least squares otherwise).
//!
//! Owns: [`ArmModel`] (built once from URDF text by [`ArmModel::from_urdf_str`]), the per-link
//! collision and visual primitives read from the URDF ([`LinkShape`], [`Primitive`]), and the
//! reachability survey of a docking region ([`survey_region`]).
//!
//! Frames: `base` is the URDF root link's frame (z up for the shipped arm); every pose returned
//! is `base_from_<link>`, an `Isometry3<f64>` that maps link coordinates into base coordinates.
//! The chain runs from the root link to the tip link named at construction (normally
//! `flange`); `link_poses` lists every link of that chain in order, root first.
//!
//! Units: metres, radians, seconds (`velocity_rad_s`), newton-metres (`effort_n_m`).
//!
//! Meets other modules: the collision checker turns [`LinkShape`]s into parry shapes and places
//! them with `link_poses`; the planner and docking procedures call `inverse_nearest`; the range
//! filter propagates covariances with `jacobian_at_point` (source report, section 6.1.1).
//!
//! Method: the chain is converted to product-of-exponentials form at zero joints (Murray, Li &
//! Sastry, *A Mathematical Introduction to Robotic Manipulation*, 1994, section 3.2); inverse
//! kinematics of arms whose joints 2 and 3 are parallel and whose last three axes meet in one
//! point is solved in closed form with the Paden–Kahan subproblems (same book, section 3.3);
//! other arms fall back to damped least squares (Wampler 1986; Nakamura & Hanafusa 1986).

mod analytic;
mod error;
mod ik;
mod model;
mod numeric;
mod perturb;
mod subproblems;
mod survey;
#[cfg(test)]
mod tests;
mod urdf;

pub use error::KinematicsError;
pub use ik::{IkMethod, pose_error};
pub use model::{ArmLink, ArmModel, LinkShape, Primitive, RevoluteJoint};
pub use survey::{RegionSpec, RegionSurvey, SampleMargins, survey_region};

/// Number of revolute joints the arm model requires.
pub const JOINT_COUNT: usize = 6;

/// A joint vector in chain order, radians.
pub type Joints = [f64; JOINT_COUNT];
