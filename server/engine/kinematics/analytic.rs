//! Closed-form inverse kinematics for six-revolute arms with a spherical wrist whose joints 2
//! and 3 are parallel (PUMA, Merlin and most industrial arms), by Paden–Kahan subproblems on the
//! product-of-exponentials form (Murray, Li & Sastry 1994, sections 3.2–3.3; Pieper 1968 for the
//! decoupling of wrist position and orientation).
//!
//! Every parameter is derived from the URDF at zero joints: joint axes `ω_i` and points `r_i`
//! in the base frame, `M = base_from_tip(0)`, and the wrist centre `c_w` where axes 4, 5, 6
//! meet. Nothing arm-specific is hard-coded.
//!
//! With `E_i(θ)` the rotation by θ about axis i, `E_1…E_6 M = T` (target `base_from_tip`):
//! 1. wrist centre `p = T M⁻¹ c_w = E_1 E_2 E_3 c_w` (axes 4–6 fix `c_w`);
//! 2. θ1: rotations about the parallel axes 2, 3 keep `ω_2·x`, so `ω_2·E_1(−θ1) p = ω_2·c_w`
//!    (rotation onto a plane: up to 2 roots; a shoulder singularity leaves θ1 free);
//! 3. θ3 from the distance of `E_1(−θ1) p` to axis 2 (subproblem 3: elbow up / down);
//! 4. θ2 from subproblem 1;
//! 5. θ4, θ5 from subproblem 2 on the direction of axis 6; θ6 from subproblem 1.
//!
//! Wrist singularity (axis 6 aligned with axis 4): only θ4 ± θ6 is determined; the split taken
//! is the one nearest `q_near` in joint space, clamped into the joint limits.
//! Frames: base. Units: metres, radians.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::model::{AnalyticParams, ArmModel};
use super::subproblems::{Angles, rotation_onto, rotation_to_distance, rotation_to_plane, wrap};
use super::{JOINT_COUNT, Joints};

/// Relative tolerance (of the arm's length scale, and in radians for directions) within which
/// the URDF must show the analytic structure. Small misalignments inside it are absorbed by the
/// Newton polish that follows the closed-form step.
const STRUCTURE_TOL: f64 = 1e-6;
/// Below this sine between two axes they count as parallel for the solver's purposes.
const DISTINCT_AXES_SIN: f64 = 1e-3;
/// Below this sine between the current axes 4 and 6 the wrist is treated as singular.
pub(super) const WRIST_SINGULAR_SIN: f64 = 1e-9;

/// A closed-form candidate before limits and 2π multiples are applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Candidate {
    pub q: Joints,
    /// True when θ4 and θ6 were split at a wrist singularity (they are then final values and
    /// must not be shifted by 2π independently).
    pub wrist_singular: bool,
}

fn line_distance(p: &Point3<f64>, r: &Point3<f64>, w: &Vector3<f64>) -> f64 {
    let d = p - r;
    (d - w * w.dot(&d)).norm()
}

/// Checks the URDF-derived screw axes for the structure the closed form needs; the error
/// string says which property is missing (shown by [`ArmModel::ik_method`]).
pub(super) fn detect(model: &ArmModel) -> Result<AnalyticParams, String> {
    let w = &model.axes_in_base;
    let r = &model.axis_points_in_base;
    let len = model.length_scale_m;
    let tol_m = STRUCTURE_TOL * len;
    let names: Vec<&str> = model.joints.iter().map(|j| j.name.as_str()).collect();
    if w[1].cross(&w[2]).norm() > STRUCTURE_TOL {
        return Err(format!(
            "axes of `{}` and `{}` are not parallel",
            names[1], names[2]
        ));
    }
    if w[0].cross(&w[1]).norm() < DISTINCT_AXES_SIN {
        return Err(format!(
            "axes of `{}` and `{}` are parallel",
            names[0], names[1]
        ));
    }
    if w[3].cross(&w[4]).norm() < DISTINCT_AXES_SIN || w[4].cross(&w[5]).norm() < DISTINCT_AXES_SIN
    {
        return Err(format!(
            "wrist axis `{}` is parallel to `{}` or `{}` at zero joints",
            names[4], names[3], names[5]
        ));
    }
    // Least-squares point nearest the three wrist axes.
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for i in 3..JOINT_COUNT {
        let p = Matrix3::identity() - w[i] * w[i].transpose();
        a += p;
        b += p * r[i].coords;
    }
    let Some(a_inv) = a.try_inverse() else {
        return Err("wrist axes do not determine a point".into());
    };
    let wrist_center = Point3::from(a_inv * b);
    for i in 3..JOINT_COUNT {
        let d = line_distance(&wrist_center, &r[i], &w[i]);
        if d > tol_m {
            return Err(format!(
                "wrist axes do not intersect: `{}` passes {d:.3e} m from their nearest point",
                names[i]
            ));
        }
    }
    if line_distance(&wrist_center, &r[2], &w[2]) < DISTINCT_AXES_SIN * len {
        return Err(format!("wrist centre lies on the axis of `{}`", names[2]));
    }
    let shoulder_ref = r[1] + w[1] * w[1].dot(&(wrist_center - r[1]));
    if line_distance(&shoulder_ref, &r[2], &w[2]) < DISTINCT_AXES_SIN * len {
        return Err(format!(
            "axes of `{}` and `{}` coincide",
            names[1], names[2]
        ));
    }
    Ok(AnalyticParams {
        wrist_center,
        tip_from_base_zero: model.base_from_tip_zero.inverse(),
        shoulder_ref,
        tol_m: 1e-10 * len,
    })
}

fn rotation(w: &Vector3<f64>, angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Unit::new_unchecked(*w), angle)
}

/// `E(θ)`: rotation by θ about the line through `r` along unit `w`, as a base-frame isometry.
fn screw(w: &Vector3<f64>, r: &Point3<f64>, angle: f64) -> Isometry3<f64> {
    let rot = rotation(w, angle);
    Isometry3::from_parts(Translation3::from(r.coords - rot * r.coords), rot)
}

fn angle_list(a: Angles, free: f64) -> Vec<f64> {
    match a {
        Angles::None => vec![],
        Angles::Any => vec![free],
        Angles::One(x) => vec![x],
        Angles::Two(x, y) => vec![x, y],
    }
}

/// All closed-form candidates for `base_from_tip = target` (up to 8, fewer at singularities),
/// ignoring joint limits. Free angles at singularities take their value from `q_near`.
pub(super) fn solve(
    model: &ArmModel,
    params: &AnalyticParams,
    target: &Isometry3<f64>,
    q_near: &Joints,
) -> Vec<Candidate> {
    let w = &model.axes_in_base;
    let r = &model.axis_points_in_base;
    let tol = params.tol_m;
    let cw = params.wrist_center;
    let target_m = target * params.tip_from_base_zero;
    let p = target_m * cw;

    let mut out = Vec::with_capacity(8);
    // Step 2: θ1, from E_1(φ) p on the plane ω2·x = ω2·c_w, with φ = −θ1.
    let phis = rotation_to_plane(&w[0], &(p - r[0]), &w[1], w[1].dot(&(cw - r[0])), tol);
    for phi in angle_list(phis, -q_near[0]) {
        let t1 = wrap(-phi);
        let e1 = screw(&w[0], &r[0], t1);
        let mut p1 = e1.inverse_transform_point(&p);
        p1 -= w[1] * w[1].dot(&(p1 - cw));
        // Step 3: θ3 from |E_3 c_w − s| = |p1 − s| with s the shoulder reference point.
        let delta = (p1 - params.shoulder_ref).norm();
        let Some(t3s) = rotation_to_distance(
            &w[2],
            &(cw - r[2]),
            &(params.shoulder_ref - r[2]),
            delta,
            tol,
        ) else {
            continue;
        };
        for t3 in angle_list(t3s, q_near[2]) {
            let e3 = screw(&w[2], &r[2], t3);
            let x = e3 * cw;
            // Step 4: θ2 carries E_3 c_w onto p1.
            let t2 = rotation_onto(&w[1], &(x - r[1]), &(p1 - r[1]), tol).unwrap_or(q_near[1]);
            let e123 = e1 * screw(&w[1], &r[1], t2) * e3;
            let g = e123.inverse() * target_m;
            solve_wrist(model, &g.rotation, [t1, t2, t3], q_near, &mut out);
        }
    }
    out
}

/// Step 5: θ4, θ5, θ6 with `R4 R5 R6 = rg` (all wrist axes pass through the wrist centre, so
/// only rotations matter). Subproblem 2 on the direction of axis 6, then subproblem 1.
fn solve_wrist(
    model: &ArmModel,
    rg: &UnitQuaternion<f64>,
    arm: [f64; 3],
    q_near: &Joints,
    out: &mut Vec<Candidate>,
) {
    let (w4, w5, w6) = (
        model.axes_in_base[3],
        model.axes_in_base[4],
        model.axes_in_base[5],
    );
    let u = w6;
    let v = rg * w6;
    let c = w4.dot(&w5);
    let den = 1.0 - c * c;
    let (a4v, a5u) = (w4.dot(&v), w5.dot(&u));
    let alpha = (a4v - c * a5u) / den;
    let beta = (a5u - c * a4v) / den;
    let cross = w4.cross(&w5);
    let gamma2 =
        (1.0 - alpha * alpha - beta * beta - 2.0 * alpha * beta * c) / cross.norm_squared();
    if gamma2 < -1e-10 {
        return;
    }
    let gamma = gamma2.max(0.0).sqrt();
    let zs: &[f64] = if gamma < 1e-12 { &[0.0] } else { &[1.0, -1.0] };
    // A unit direction perpendicular to axis 6, to fix θ6.
    let y6 = w6
        .cross(&w4)
        .try_normalize(1e-9)
        .unwrap_or_else(|| w6.cross(&w5).normalize());
    for sign in zs {
        let z = w4 * alpha + w5 * beta + cross * (sign * gamma);
        let Some(t5) = rotation_onto(&w5, &u, &z, 1e-12) else {
            continue;
        };
        let r5 = rotation(&w5, t5);
        let theta6 = |t4: f64| {
            let r45 = rotation(&w4, t4) * r5;
            let target_y = r45.inverse() * (rg * y6);
            rotation_onto(&w6, &y6, &target_y, 1e-12)
        };
        match rotation_onto(&w4, &z, &v, WRIST_SINGULAR_SIN) {
            Some(t4) => {
                let Some(t6) = theta6(t4) else { continue };
                out.push(Candidate {
                    q: [arm[0], arm[1], arm[2], t4, t5, t6],
                    wrist_singular: false,
                });
            }
            None => {
                let Some(t6_at_near) = theta6(q_near[3]) else {
                    continue;
                };
                let sigma = if w4.dot(&z) >= 0.0 { 1.0 } else { -1.0 };
                let (t4, t6) = split_singular(model, q_near, t6_at_near, sigma);
                out.push(Candidate {
                    q: [arm[0], arm[1], arm[2], t4, t5, t6],
                    wrist_singular: true,
                });
            }
        }
    }
}

/// At a wrist singularity the solutions form the family `θ4 = n4 + Δ`, `θ6 = θ6(n4) − σΔ`
/// (σ = +1 when axis 6 is aligned with axis 4, −1 when opposed). Picks Δ minimising
/// `(θ4 − n4)² + (θ6 − n6)²` over the 2π branches of θ6, clamped into both joints' limits;
/// when no branch fits the limits, the unconstrained optimum (rejected later by the limits).
fn split_singular(model: &ArmModel, q_near: &Joints, t6_at_near: f64, sigma: f64) -> (f64, f64) {
    use std::f64::consts::TAU;
    let (n4, n6) = (q_near[3], q_near[5]);
    let (j4, j6) = (&model.joints[3], &model.joints[5]);
    let base6 = n6 + wrap(t6_at_near - n6);
    let mut best: Option<(f64, f64, f64)> = None;
    for k in -2..=2 {
        let b6 = base6 + TAU * f64::from(k);
        let (lo6, hi6) = if sigma > 0.0 {
            (b6 - j6.upper_rad, b6 - j6.lower_rad)
        } else {
            (j6.lower_rad - b6, j6.upper_rad - b6)
        };
        let lo = lo6.max(j4.lower_rad - n4);
        let hi = hi6.min(j4.upper_rad - n4);
        if lo > hi {
            continue;
        }
        let delta = (sigma * (b6 - n6) / 2.0).clamp(lo, hi);
        let t6 = b6 - sigma * delta;
        let cost = delta * delta + (t6 - n6) * (t6 - n6);
        if best.is_none_or(|(c, _, _)| cost < c) {
            best = Some((cost, n4 + delta, t6));
        }
    }
    match best {
        Some((_, t4, t6)) => (t4, t6),
        None => {
            let delta = sigma * (base6 - n6) / 2.0;
            (n4 + delta, base6 - sigma * delta)
        }
    }
}
