//! Inverse kinematics front end: input validation, the choice between the closed form and the
//! damped least-squares fallback, the 2π multiples of each joint allowed by its limits, limit
//! filtering, de-duplication and ordering by distance from the current joints.
//!
//! Frames: targets are `base_from_tip`. Units: metres, radians. Distances between joint
//! vectors are Euclidean in radians.
//!
//! "No solution" (unreachable, or reachable only outside the joint limits) is `Ok(vec![])` /
//! `Ok(None)`; invalid input (NaN, a non-unit quaternion) is an error.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::Serialize;
use std::f64::consts::TAU;

use super::analytic;
use super::error::KinematicsError;
use super::model::ArmModel;
use super::numeric;
use super::subproblems::wrap;
use super::{JOINT_COUNT, Joints};

/// Which inverse-kinematics method the model uses.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum IkMethod {
    /// Closed form (spherical wrist, parallel joints 2 and 3): all solutions.
    Analytic,
    /// Damped least squares from `q_near` and a fixed set of other starts: the solutions those
    /// starts reach, which need not be all of them.
    DampedLeastSquares {
        /// Why the closed form does not apply, naming the joints.
        reason: String,
    },
}

/// Iteration budget of one fallback run.
const DLS_ITERATIONS: usize = 200;
/// Iteration budget of the polish of a closed-form candidate.
const POLISH_ITERATIONS: usize = 8;
/// Deterministic extra starts of the fallback (Halton points inside the limits).
const DLS_EXTRA_STARTS: usize = 16;
/// Two solutions closer than this in every joint are one, radians.
const DUPLICATE_RAD: f64 = 1e-9;

/// Position (metres) and orientation (radians) difference of two poses: `|t_a − t_b|` and the
/// angle of `R_aᵀ R_b`.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

fn halton(mut index: usize, base: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while index > 0 {
        f /= base as f64;
        r += f * (index % base) as f64;
        index /= base;
    }
    r
}

fn distance(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

impl ArmModel {
    /// The inverse-kinematics method detected for this arm at construction.
    pub fn ik_method(&self) -> IkMethod {
        match &self.analytic {
            Ok(_) => IkMethod::Analytic,
            Err(reason) => IkMethod::DampedLeastSquares {
                reason: reason.clone(),
            },
        }
    }

    /// Wrist centre of a spherical-wrist arm at zero joints (base frame, metres), or `None`
    /// when the arm has no spherical wrist.
    pub fn wrist_center_at_zero(&self) -> Option<Point3<f64>> {
        self.analytic.as_ref().ok().map(|p| p.wrist_center)
    }

    fn check_target(&self, target: &Isometry3<f64>) -> Result<Isometry3<f64>, KinematicsError> {
        let t = target.translation.vector;
        if !t.iter().all(|x| x.is_finite()) {
            return Err(KinematicsError::NonFiniteInput {
                argument: "target".into(),
                detail: format!("translation {:?}", [t.x, t.y, t.z]),
            });
        }
        let q = target.rotation.quaternion().coords;
        let n = q.norm();
        if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
            return Err(KinematicsError::NonFiniteInput {
                argument: "target".into(),
                detail: format!(
                    "rotation quaternion {:?} has norm {n}, not 1",
                    [q.x, q.y, q.z, q.w]
                ),
            });
        }
        let mut clean = *target;
        clean.rotation.renormalize();
        Ok(clean)
    }

    /// Every joint vector within the limits with `forward(q) = target`, nearest `q_near`
    /// first (Euclidean distance in joint space). Each joint's 2π multiples allowed by its
    /// limits are listed as separate solutions.
    ///
    /// Analytic arms: all solutions (up to 8 branches: shoulder left/right, elbow up/down,
    /// wrist flip), each polished by Newton steps to 1e-12 m / 1e-12 rad when the closed form
    /// leaves more. At a wrist singularity one solution per branch, with θ4/θ6 split nearest
    /// `q_near`; at a shoulder singularity θ1 = `q_near[0]`.
    /// Fallback arms: the distinct solutions reached by damped least squares from `q_near`
    /// and 16 fixed starts; an empty list then means none converged.
    ///
    /// Errors: `q_near` or `target` not finite, or `target`'s quaternion not unit.
    pub fn inverse(
        &self,
        target: &Isometry3<f64>,
        q_near: &Joints,
    ) -> Result<Vec<Joints>, KinematicsError> {
        self.check_joints("q_near", q_near)?;
        let target = self.check_target(target)?;
        let candidates: Vec<(Joints, bool)> = match &self.analytic {
            Ok(params) => analytic::solve(self, params, &target, q_near)
                .into_iter()
                .map(|c| (self.polish(&target, c.q), c.wrist_singular))
                .collect(),
            Err(_) => self
                .numeric_starts(q_near)
                .iter()
                .map(|s| numeric::solve(self, &target, s, DLS_ITERATIONS, true))
                .filter(|run| run.converged)
                .map(|run| (run.q, false))
                .collect(),
        };
        Ok(self.expand_and_sort(&candidates, q_near))
    }

    /// The solution nearest `q_near`, or `None` when there is none within the limits.
    /// Analytic arms: `inverse(..)[0]`. Fallback arms: the solution damped least squares
    /// reaches from `q_near` (nearest by continuity) or, when that run fails, the nearest of
    /// [`ArmModel::inverse`].
    pub fn inverse_nearest(
        &self,
        target: &Isometry3<f64>,
        q_near: &Joints,
    ) -> Result<Option<Joints>, KinematicsError> {
        if self.analytic.is_err() {
            self.check_joints("q_near", q_near)?;
            let target = self.check_target(target)?;
            let run = numeric::solve(self, &target, q_near, DLS_ITERATIONS, true);
            if run.converged {
                return Ok(self
                    .expand_and_sort(&[(run.q, false)], q_near)
                    .first()
                    .copied());
            }
        }
        Ok(self.inverse(target, q_near)?.first().copied())
    }

    /// One damped least-squares run from `q_start`, joints kept within limits, for any arm
    /// (e.g. small corrections where the nearest branch is known). `None` when it does not
    /// converge to 1e-12 m / 1e-12 rad within 200 iterations.
    pub fn inverse_numeric(
        &self,
        target: &Isometry3<f64>,
        q_start: &Joints,
    ) -> Result<Option<Joints>, KinematicsError> {
        self.check_joints("q_start", q_start)?;
        let target = self.check_target(target)?;
        let run = numeric::solve(self, &target, q_start, DLS_ITERATIONS, true);
        Ok(run.converged.then_some(run.q))
    }

    fn polish(&self, target: &Isometry3<f64>, q: Joints) -> Joints {
        let (ep, er) = pose_error(target, &self.forward(&q));
        if ep <= numeric::TOL_M && er <= numeric::TOL_RAD {
            return q;
        }
        let run = numeric::solve(self, target, &q, POLISH_ITERATIONS, false);
        if run.position_error_m + run.orientation_error_rad < ep + er {
            run.q
        } else {
            q
        }
    }

    fn numeric_starts(&self, q_near: &Joints) -> Vec<Joints> {
        const PRIMES: [usize; JOINT_COUNT] = [2, 3, 5, 7, 11, 13];
        let mut starts = vec![*q_near];
        for k in 1..=DLS_EXTRA_STARTS {
            starts.push(std::array::from_fn(|i| {
                let j = &self.joints[i];
                j.lower_rad + (j.upper_rad - j.lower_rad) * halton(k, PRIMES[i])
            }));
        }
        starts
    }

    /// Lists every 2π variant within limits of each candidate, drops duplicates, sorts by
    /// distance from `q_near`. Joints 4 and 6 of a wrist-singular candidate are kept as split.
    fn expand_and_sort(&self, candidates: &[(Joints, bool)], q_near: &Joints) -> Vec<Joints> {
        let mut out: Vec<Joints> = Vec::new();
        for (q, wrist_singular) in candidates {
            let mut options: Vec<Vec<f64>> = Vec::with_capacity(JOINT_COUNT);
            for (i, j) in self.joints.iter().enumerate() {
                let mut values = Vec::new();
                if *wrist_singular && (i == 3 || i == 5) {
                    if q[i] >= j.lower_rad && q[i] <= j.upper_rad {
                        values.push(q[i]);
                    }
                } else {
                    let base = wrap(q[i]);
                    let k_lo = ((j.lower_rad - base) / TAU).ceil() as i64;
                    let k_hi = ((j.upper_rad - base) / TAU).floor() as i64;
                    for k in k_lo..=k_hi {
                        let v = base + TAU * k as f64;
                        if v >= j.lower_rad && v <= j.upper_rad {
                            values.push(v);
                        }
                    }
                }
                if values.is_empty() {
                    break;
                }
                options.push(values);
            }
            if options.len() < JOINT_COUNT {
                continue;
            }
            let mut idx = [0usize; JOINT_COUNT];
            'product: loop {
                out.push(std::array::from_fn(|i| options[i][idx[i]]));
                for i in 0..JOINT_COUNT {
                    idx[i] += 1;
                    if idx[i] < options[i].len() {
                        continue 'product;
                    }
                    idx[i] = 0;
                }
                break;
            }
        }
        out.sort_by(|a, b| distance(a, q_near).total_cmp(&distance(b, q_near)));
        let mut unique: Vec<Joints> = Vec::with_capacity(out.len());
        for q in out {
            let is_duplicate = unique.iter().any(|u| {
                u.iter()
                    .zip(&q)
                    .all(|(a, b)| (a - b).abs() <= DUPLICATE_RAD)
            });
            if !is_duplicate {
                unique.push(q);
            }
        }
        unique
    }

    /// Sine of the angle between the current axes of joints 4 and 6 (0 at the wrist
    /// singularity of a spherical wrist), and the smallest singular value of the wrist-centre
    /// position Jacobian with respect to joints 1–3, metres per radian (0 at shoulder and elbow
    /// singularities). `None` for arms without a spherical wrist.
    pub fn singularity_measures(&self, q: &Joints) -> Option<(f64, f64)> {
        let params = self.analytic.as_ref().ok()?;
        let (axes, points, _) = self.screw_axes(q);
        let wrist_sin = axes[3].cross(&axes[5]).norm();
        // The wrist centre moves with joints 1-3 only; it lies on the current axis 4.
        let base_from_tip = self.forward(q);
        let c = base_from_tip * (params.tip_from_base_zero * params.wrist_center);
        let mut jw = nalgebra::Matrix3::zeros();
        for i in 0..3 {
            let col: Vector3<f64> = axes[i].cross(&(c - points[i]));
            jw.set_column(i, &col);
        }
        let sigma_min = jw.singular_values().min();
        Some((wrist_sin, sigma_min))
    }
}
