//! Paden–Kahan subproblems: rotations about one axis that carry a vector to a target, to a
//! given distance from a point, or onto a plane (Murray, Li & Sastry, *A Mathematical
//! Introduction to Robotic Manipulation*, 1994, section 3.3.2).
//!
//! All vectors are taken relative to a point on the rotation axis; the axis `w` is a unit
//! vector. Angles are radians in (−π, π]. Degenerate geometry returns an explicit variant,
//! never NaN.

use nalgebra::Vector3;

/// Outcome of a one-axis subproblem with up to two solutions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Angles {
    /// No angle satisfies the condition.
    None,
    /// Every angle satisfies it (degenerate geometry).
    Any,
    /// One angle (a double root, or a unique solution).
    One(f64),
    /// Two distinct angles.
    Two(f64, f64),
}

fn perp(w: &Vector3<f64>, u: &Vector3<f64>) -> Vector3<f64> {
    u - w * w.dot(u)
}

/// Subproblem 1: the angle θ about `w` that best carries `u` onto `v` (exact when
/// `w·u = w·v` and `|u⊥| = |v⊥|`). Returns `None` when `u` or `v` lies on the axis
/// (|component ⊥ w| ≤ `tol`): then every angle is equivalent.
pub(super) fn rotation_onto(
    w: &Vector3<f64>,
    u: &Vector3<f64>,
    v: &Vector3<f64>,
    tol: f64,
) -> Option<f64> {
    let up = perp(w, u);
    let vp = perp(w, v);
    if up.norm() <= tol || vp.norm() <= tol {
        return None;
    }
    Some(w.dot(&up.cross(&vp)).atan2(up.dot(&vp)))
}

/// Solves `a cos θ + b sin θ = c`. `tol` is the absolute tolerance on `c` used to decide
/// degenerate (`a = b = 0`) and tangent cases; within it the root is snapped.
pub(super) fn solve_trig(a: f64, b: f64, c: f64, tol: f64) -> Angles {
    let rho = a.hypot(b);
    if rho <= tol {
        return if c.abs() <= tol {
            Angles::Any
        } else {
            Angles::None
        };
    }
    let base = b.atan2(a);
    let ratio = c / rho;
    if ratio.abs() > 1.0 + tol / rho {
        return Angles::None;
    }
    let half = ratio.clamp(-1.0, 1.0).acos();
    if half <= 1e-12 {
        return Angles::One(wrap(base));
    }
    Angles::Two(wrap(base + half), wrap(base - half))
}

/// Subproblem 3: angles θ about `w` with `|R(θ) u − v| = delta` (`u`, `v` relative to a point
/// on the axis). `None` when `u` or `v` lies on the axis (the distance does not depend on θ),
/// then the caller decides.
pub(super) fn rotation_to_distance(
    w: &Vector3<f64>,
    u: &Vector3<f64>,
    v: &Vector3<f64>,
    delta: f64,
    tol: f64,
) -> Option<Angles> {
    let up = perp(w, u);
    let vp = perp(w, v);
    let (nu, nv) = (up.norm(), vp.norm());
    if nu <= tol || nv <= tol {
        return None;
    }
    let along = w.dot(&(u - v));
    let delta_p2 = delta * delta - along * along;
    // |R u' − v'|² = nu² + nv² − 2 nu nv cos(θ − θ0): solve cos(θ − θ0) = k.
    let theta0 = w.dot(&up.cross(&vp)).atan2(up.dot(&vp));
    let k_num = nu * nu + nv * nv - delta_p2;
    let k_den = 2.0 * nu * nv;
    // In cos form: k_den·cos(θ−θ0) = k_num.
    Some(match solve_trig(k_den, 0.0, k_num, tol * (nu + nv)) {
        Angles::One(d) => Angles::One(wrap(theta0 + d)),
        Angles::Two(d1, d2) => Angles::Two(wrap(theta0 + d1), wrap(theta0 + d2)),
        other => other,
    })
}

/// Rotation onto a plane: angles θ about `w` with `n · (R(θ) u) = d` (`u` relative to a point
/// on the axis). `Any` when the condition does not depend on θ and holds; `None` when it
/// cannot hold.
pub(super) fn rotation_to_plane(
    w: &Vector3<f64>,
    u: &Vector3<f64>,
    n: &Vector3<f64>,
    d: f64,
    tol: f64,
) -> Angles {
    let up = perp(w, u);
    let a = n.dot(&up);
    let b = n.dot(&w.cross(u));
    let c = d - n.dot(&(w * w.dot(u)));
    solve_trig(a, b, c, tol)
}

/// Wraps an angle into (−π, π].
pub(super) fn wrap(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;
    use nalgebra::{Unit, UnitQuaternion};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            if v.norm() > 0.1 && v.norm() < 1.0 {
                return v.normalize();
            }
        }
    }

    fn rot(w: &Vector3<f64>, t: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(*w), t)
    }

    #[test]
    fn subproblems_recover_random_angles() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let w = rand_unit(&mut rng);
            let u = rand_unit(&mut rng) * rng.random_range(0.2..2.0);
            let t = rng.random_range(-3.1..3.1);
            let v = rot(&w, t) * u;
            let got = rotation_onto(&w, &u, &v, 1e-12).expect("generic");
            assert_abs_diff_eq!(wrap(got - t), 0.0, epsilon = 1e-9);

            let c = rand_unit(&mut rng) * 0.7;
            let delta = (v - c).norm();
            let found = match rotation_to_distance(&w, &u, &c, delta, 1e-12).expect("generic") {
                Angles::One(a) => vec![a],
                Angles::Two(a, b) => vec![a, b],
                other => panic!("unexpected {other:?}"),
            };
            assert!(
                found.iter().any(|a| wrap(a - t).abs() < 1e-6),
                "{found:?} vs {t}"
            );
            for a in &found {
                assert_abs_diff_eq!(((rot(&w, *a) * u) - c).norm(), delta, epsilon = 1e-9);
            }

            let n = rand_unit(&mut rng);
            let d = n.dot(&v);
            let found = match rotation_to_plane(&w, &u, &n, d, 1e-12) {
                Angles::One(a) => vec![a],
                Angles::Two(a, b) => vec![a, b],
                other => panic!("unexpected {other:?}"),
            };
            assert!(
                found.iter().any(|a| wrap(a - t).abs() < 1e-6),
                "{found:?} vs {t}"
            );
        }
    }

    #[test]
    fn degenerate_cases_are_explicit() {
        let z = Vector3::z();
        assert_eq!(rotation_onto(&z, &(z * 2.0), &Vector3::x(), 1e-12), None);
        assert_eq!(solve_trig(0.0, 0.0, 0.0, 1e-12), Angles::Any);
        assert_eq!(solve_trig(0.0, 0.0, 1.0, 1e-12), Angles::None);
        assert_eq!(solve_trig(1.0, 0.0, 2.0, 1e-12), Angles::None);
        assert_eq!(solve_trig(1.0, 0.0, 1.0, 1e-12), Angles::One(0.0));
        assert_eq!(
            rotation_to_distance(&z, &z, &Vector3::x(), 1.0, 1e-12),
            None
        );
    }
}
