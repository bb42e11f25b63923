//! Damped least-squares (Levenberg–Marquardt) inverse kinematics on the geometric Jacobian:
//! the fallback for arms without the closed-form structure, and the polish step that takes a
//! closed-form answer to full precision (Wampler, "Manipulator inverse kinematic solutions
//! based on vector formulations and damped least-squares methods", IEEE SMC 1986; Nakamura &
//! Hanafusa, ASME J. Dyn. Sys. 1986).
//!
//! Error twist (base frame): `e = [p_target − p; rotvec(R_target Rᵀ)]`, metres and radians.
//! Step: `(JᵀJ + λI) Δq = Jᵀe`, λ adapted (lowered on success, raised on failure), the step
//! capped at [`MAX_STEP_RAD`] per joint and the joints clamped into their limits.

use nalgebra::{Isometry3, Matrix6, Vector6};

use super::Joints;
use super::model::ArmModel;

/// Convergence tolerance on the position error, metres.
pub(super) const TOL_M: f64 = 1e-12;
/// Convergence tolerance on the orientation error, radians.
pub(super) const TOL_RAD: f64 = 1e-12;
/// Largest change of any joint in one step, radians.
const MAX_STEP_RAD: f64 = 0.3;

/// Result of one damped least-squares run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct DlsRun {
    pub q: Joints,
    pub converged: bool,
    pub iterations: usize,
    pub position_error_m: f64,
    pub orientation_error_rad: f64,
}

fn error_twist(target: &Isometry3<f64>, pose: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - pose.translation.vector;
    let dr = (target.rotation * pose.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

fn clamp_to_limits(model: &ArmModel, q: &mut Joints) {
    for (x, j) in q.iter_mut().zip(&model.joints) {
        *x = x.clamp(j.lower_rad, j.upper_rad);
    }
}

/// Runs damped least squares from `q_start` for at most `max_iterations` Jacobian
/// evaluations; with `respect_limits` the start and every iterate are clamped into the joint
/// limits (the fallback solver), without it they are left free (the polish of a closed-form
/// candidate, whose limits and 2π multiples are dealt with afterwards). Never returns NaN: a
/// step whose linear system fails raises the damping instead.
pub(super) fn solve(
    model: &ArmModel,
    target: &Isometry3<f64>,
    q_start: &Joints,
    max_iterations: usize,
    respect_limits: bool,
) -> DlsRun {
    let mut q = *q_start;
    if respect_limits {
        clamp_to_limits(model, &mut q);
    }
    let mut e = error_twist(target, &model.forward(&q));
    let mut cost = e.norm_squared();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let done = |e: &Vector6<f64>| {
        e.fixed_rows::<3>(0).norm() <= TOL_M && e.fixed_rows::<3>(3).norm() <= TOL_RAD
    };
    while !done(&e) && iterations < max_iterations {
        iterations += 1;
        let j = model.jacobian(&q);
        let jt = j.transpose();
        let a: Matrix6<f64> = jt * j + Matrix6::identity() * lambda;
        let g = jt * e;
        let Some(step) = a.cholesky().map(|c| c.solve(&g)) else {
            lambda *= 10.0;
            continue;
        };
        let largest = step.amax();
        let scale = if largest > MAX_STEP_RAD {
            MAX_STEP_RAD / largest
        } else {
            1.0
        };
        let mut q_new = q;
        for (x, s) in q_new.iter_mut().zip(step.iter()) {
            *x += s * scale;
        }
        if respect_limits {
            clamp_to_limits(model, &mut q_new);
        }
        let e_new = error_twist(target, &model.forward(&q_new));
        let cost_new = e_new.norm_squared();
        if cost_new.is_finite() && cost_new < cost {
            q = q_new;
            e = e_new;
            cost = cost_new;
            lambda = (lambda * 0.1).max(1e-15);
        } else {
            lambda *= 10.0;
            if lambda > 1e10 {
                break;
            }
        }
    }
    DlsRun {
        q,
        converged: done(&e),
        iterations,
        position_error_m: e.fixed_rows::<3>(0).norm(),
        orientation_error_rad: e.fixed_rows::<3>(3).norm(),
    }
}
