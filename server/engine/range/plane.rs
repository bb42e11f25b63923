//! The tubesheet plane's parametrisation `(h, roll, pitch)` and the single-triad solution
//! (report §6.1, Fig. 4: "the rotations of the sheet about the X and Y axis are calculated
//! from the tubesheet normal, and transformed to RPY notation").
//!
//! Frames: everything in the base frame. `base_from_tubesheet` rotation = `Rx(roll)·Ry(pitch)`,
//! normal `n = (sin p, −sin r cos p, cos r cos p)`, plane `{X : n·X = h·n_z}` (it contains
//! `(0, 0, h)`). Inverse: `pitch = asin(n_x)`, `roll = atan2(−n_y, n_z)`, `h = (n·X)/n_z`.
//!
//! Error propagation is first order (Smith & Cheeseman 1986; report §6.1.1,
//! `Λ_j = J Λ_i Jᵀ`): range variances and the joint repeatability pushed through the
//! manipulator Jacobian to the footprints, then through the analytic Jacobian of
//! footprints → `(h, roll, pitch)`.

use super::{
    M_PER_IN, RANGE_MAX_M, RANGE_MIN_M, RangeError, SENSOR_COUNT, TriadReading, check_finite,
};
use nalgebra::{Matrix3, Point3, SMatrix, SVector, Vector3};
use serde::Serialize;

/// Largest accepted footprint condition number `sqrt(λ1/λ2)` of the footprints' scatter.
pub const MAX_FOOTPRINT_CONDITION: f64 = 100.0;
/// Smallest accepted `cos` of the angle between a beam and the plane normal (60°).
pub const MIN_COS_INCIDENCE: f64 = 0.5;
/// Smallest accepted normal z component (the face must be within ~84° of horizontal).
pub const MIN_NORMAL_Z: f64 = 0.1;

/// The plane `(h, roll, pitch)`: see the module docs for the exact meaning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlaneState {
    /// Height where the plane crosses the base z axis (m).
    pub height_m: f64,
    /// Rotation about base x (rad), applied first (outermost) in `Rx(roll)·Ry(pitch)`.
    pub roll_rad: f64,
    /// Rotation about the once-rotated y (rad).
    pub pitch_rad: f64,
}

/// `Rx(roll)·Ry(pitch)` and its partial derivatives with respect to roll and pitch.
pub fn rotation_and_derivatives(roll_rad: f64, pitch_rad: f64) -> [Matrix3<f64>; 3] {
    let (sr, cr) = roll_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cr, -sr, 0.0, sr, cr);
    let drx = Matrix3::new(0.0, 0.0, 0.0, 0.0, -sr, -cr, 0.0, cr, -sr);
    let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
    let dry = Matrix3::new(-sp, 0.0, cp, 0.0, 0.0, 0.0, -cp, 0.0, -sp);
    [rx * ry, drx * ry, rx * dry]
}

impl PlaneState {
    /// Unit normal `Rx(roll)·Ry(pitch)·ẑ` in the base frame (points up, into the tubes).
    pub fn normal_in_base(&self) -> Vector3<f64> {
        let (sr, cr) = self.roll_rad.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        Vector3::new(sp, -sr * cp, cr * cp)
    }

    /// Height (base z, m) of the plane above the base-frame horizontal point `(x, y)`, and its
    /// gradient with respect to `(h, roll, pitch)`. From `n·X = h n_z`:
    /// `z = h − (n_x x + n_y y)/n_z = h − x tan p / cos r + y tan r`.
    pub fn height_at_xy(&self, x_m: f64, y_m: f64) -> (f64, SVector<f64, 3>) {
        let (sr, cr) = self.roll_rad.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        let tp = sp / cp;
        let tr = sr / cr;
        let z = self.height_m - x_m * tp / cr + y_m * tr;
        // d/dr(−x tp / cr) = −x tp sr / cr²; d/dr(y tr) = y / cr²; d/dp(−x tp/cr) = −x /(cp² cr).
        let grad = SVector::<f64, 3>::new(
            1.0,
            -x_m * tp * sr / (cr * cr) + y_m / (cr * cr),
            -x_m / (cp * cp * cr),
        );
        (z, grad)
    }

    /// `(h, roll, pitch)` of the plane with unit normal `n` (n_z > 0) through `point`.
    /// Returns an error when `n_z < MIN_NORMAL_Z`.
    pub fn from_normal_and_point(
        normal: &Vector3<f64>,
        point: &Point3<f64>,
    ) -> Result<Self, RangeError> {
        if normal.z.is_nan() || normal.z < MIN_NORMAL_Z {
            return Err(RangeError::AttitudeOutOfRange {
                normal_z: normal.z,
                min: MIN_NORMAL_Z,
            });
        }
        Ok(Self {
            height_m: normal.dot(&point.coords) / normal.z,
            roll_rad: (-normal.y).atan2(normal.z),
            pitch_rad: normal.x.clamp(-1.0, 1.0).asin(),
        })
    }

    pub fn as_vector(&self) -> SVector<f64, 3> {
        SVector::<f64, 3>::new(self.height_m, self.roll_rad, self.pitch_rad)
    }
}

/// One triad's plane with its first-order covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneEstimate {
    pub plane: PlaneState,
    /// Covariance of `(h [m], roll [rad], pitch [rad])` from range variances and joint
    /// repeatability.
    pub covariance: Matrix3<f64>,
    /// The part of `covariance` due to range noise alone.
    pub covariance_from_ranges: Matrix3<f64>,
    /// The part due to the arm's joint repeatability alone.
    pub covariance_from_joints: Matrix3<f64>,
    pub normal_in_base: Vector3<f64>,
    /// Footprint centres `origin + range·direction` (m, base frame).
    pub footprints_in_base: [Point3<f64>; 3],
    /// `sqrt(λ1/λ2)` of the footprints' scatter matrix (≈ 1.15 for an equilateral triangle).
    pub condition: f64,
}

/// Footprint condition number `sqrt(λ1/λ2)` of three points' scatter (∞ when degenerate).
pub fn footprint_condition(points: &[Point3<f64>; 3]) -> f64 {
    let c = (points[0].coords + points[1].coords + points[2].coords) / 3.0;
    let mut scatter = Matrix3::zeros();
    for p in points {
        let d = p.coords - c;
        scatter += d * d.transpose();
    }
    let mut ev: Vec<f64> = scatter.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    if ev[1] > 0.0 && ev[0].is_finite() {
        (ev[0] / ev[1]).sqrt()
    } else {
        f64::INFINITY
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Plane `(h, roll, pitch)` through three points and its 3×9 Jacobian with respect to
/// `(p0, p1, p2)` stacked. The normal's sign is chosen with `n_z > 0`.
///
/// `m = (p1−p0)×(p2−p0)`, `∂m/∂p_i = [p_{i+2} − p_{i+1}]×` (indices mod 3); `n = m/|m|`,
/// `∂n/∂m = (I − nnᵀ)/|m|`; `d = n·c` (c the centroid); `h = d/n_z`;
/// `pitch = asin n_x`; `roll = atan2(−n_y, n_z)`.
/// Errors: degenerate (zero-area) triangle → `CollinearFootprints { condition: ∞ }`;
/// `n_z < MIN_NORMAL_Z` → `AttitudeOutOfRange`.
pub fn plane_from_points(
    points: &[Point3<f64>; 3],
) -> Result<(PlaneState, Vector3<f64>, SMatrix<f64, 3, 9>), RangeError> {
    let a = points[1] - points[0];
    let b = points[2] - points[0];
    let m = a.cross(&b);
    let m_norm = m.norm();
    if !(m_norm > 0.0 && m_norm.is_finite()) {
        return Err(RangeError::CollinearFootprints {
            condition: f64::INFINITY,
            limit: MAX_FOOTPRINT_CONDITION,
        });
    }
    let sign = if m.z >= 0.0 { 1.0 } else { -1.0 };
    let n = m * (sign / m_norm);
    let centroid = Point3::from((points[0].coords + points[1].coords + points[2].coords) / 3.0);
    let plane = PlaneState::from_normal_and_point(&n, &centroid)?;

    let dn_dm = (Matrix3::identity() - n * n.transpose()) * (sign / m_norm);
    let d = n.dot(&centroid.coords);
    let nz = n.z;
    let ryz = n.y * n.y + n.z * n.z;
    let cos_pitch = ryz.sqrt();
    // Rows: ∂h/∂n (at fixed d), ∂roll/∂n, ∂pitch/∂n.
    let dh_dn = Vector3::new(0.0, 0.0, -d / (nz * nz)) + centroid.coords / nz;
    let droll_dn = Vector3::new(0.0, -nz / ryz, n.y / ryz);
    let dpitch_dn = Vector3::new(1.0 / cos_pitch, 0.0, 0.0);
    let mut jac = SMatrix::<f64, 3, 9>::zeros();
    for i in 0..3 {
        let dm_dpi = skew(&(points[(i + 2) % 3] - points[(i + 1) % 3]));
        let dn_dpi = dn_dm * dm_dpi;
        // h also depends on p_i through the centroid: ∂d/∂p_i = n/3.
        let dh = dn_dpi.transpose() * dh_dn + n / (3.0 * nz);
        let dr = dn_dpi.transpose() * droll_dn;
        let dp = dn_dpi.transpose() * dpitch_dn;
        for k in 0..3 {
            jac[(0, 3 * i + k)] = dh[k];
            jac[(1, 3 * i + k)] = dr[k];
            jac[(2, 3 * i + k)] = dp[k];
        }
    }
    Ok((plane, n, jac))
}

/// Footprints `p_i = o_i + r_i u_i` and their Jacobians: with respect to the ranges
/// (9×3, `∂p_i/∂r_i = u_i`) and to the joints (9×6, `∂p_i/∂q = J_o,i + r_i J_u,i`).
pub fn footprints_and_jacobians(
    reading: &TriadReading,
    ranges_m: &[f64; 3],
) -> ([Point3<f64>; 3], SMatrix<f64, 9, 3>, SMatrix<f64, 9, 6>) {
    let mut pts = [Point3::origin(); 3];
    let mut j_r = SMatrix::<f64, 9, 3>::zeros();
    let mut j_q = SMatrix::<f64, 9, 6>::zeros();
    for (i, beam) in reading.pose.beams.iter().enumerate() {
        pts[i] = beam.origin_in_base + beam.direction_in_base * ranges_m[i];
        j_r.fixed_view_mut::<3, 1>(3 * i, i)
            .copy_from(&beam.direction_in_base);
        j_q.fixed_view_mut::<3, 6>(3 * i, 0)
            .copy_from(&(beam.origin_jacobian + beam.direction_jacobian * ranges_m[i]));
    }
    (pts, j_r, j_q)
}

/// Tubesheet plane from one triad (report §6.1) with its covariance (§6.1.1).
///
/// Inputs: the three beams in the base frame (from forward kinematics), their ranges, range
/// σs and the joint repeatability. Errors (each naming the value): any number NaN/∞, a
/// direction not unit, a missing range (`MissingRange`), a range outside 4–24 in, footprints
/// with condition number above [`MAX_FOOTPRINT_CONDITION`], a beam whose angle to the
/// normal exceeds 60° or that points away from the face, a normal more than ~84° from
/// vertical.
pub fn plane_from_triad(reading: &TriadReading) -> Result<PlaneEstimate, RangeError> {
    reading.pose.validate()?;
    let mut ranges = [0.0; SENSOR_COUNT];
    for (i, slot) in ranges.iter_mut().enumerate() {
        let r = reading.ranges_m[i].ok_or(RangeError::MissingRange { sensor: i })?;
        check_finite(|| format!("ranges_m[{i}]"), r)?;
        if !(RANGE_MIN_M..=RANGE_MAX_M).contains(&r) {
            return Err(RangeError::RangeOutOfLimits {
                sensor: i,
                range_m: r,
                range_in: r / M_PER_IN,
            });
        }
        *slot = r;
    }
    let (pts, j_r, j_q) = footprints_and_jacobians(reading, &ranges);
    let condition = footprint_condition(&pts);
    if condition.is_nan() || condition > MAX_FOOTPRINT_CONDITION {
        return Err(RangeError::CollinearFootprints {
            condition,
            limit: MAX_FOOTPRINT_CONDITION,
        });
    }
    let (plane, n, j_plane) = plane_from_points(&pts)?;
    for (i, beam) in reading.pose.beams.iter().enumerate() {
        let cos_inc = beam.direction_in_base.dot(&n);
        if cos_inc.is_nan() || cos_inc < MIN_COS_INCIDENCE {
            return Err(RangeError::BeamAwayFromPlane {
                sensor: i,
                cos_incidence: cos_inc,
                min_cos: MIN_COS_INCIDENCE,
            });
        }
    }
    let sigma_r = SMatrix::<f64, 3, 3>::from_diagonal(&Vector3::from_fn(|i, _| {
        reading.pose.beams[i].range_sigma_m.powi(2)
    }));
    let sigma_q = SMatrix::<f64, 6, 6>::from_diagonal(&SVector::<f64, 6>::from_fn(|k, _| {
        reading.pose.joint_sigma_rad[k].powi(2)
    }));
    let j_plane_r = j_plane * j_r;
    let j_plane_q = j_plane * j_q;
    let cov_r = j_plane_r * sigma_r * j_plane_r.transpose();
    let cov_q = j_plane_q * sigma_q * j_plane_q.transpose();
    Ok(PlaneEstimate {
        plane,
        covariance: cov_r + cov_q,
        covariance_from_ranges: cov_r,
        covariance_from_joints: cov_q,
        normal_in_base: n,
        footprints_in_base: pts,
        condition,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::{RANGE_SIGMA_DEFAULT_M, SensorBeam, TriadPose};
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Matrix3x6, Rotation3, Unit};

    /// A triad under `plane`: plate centre at `(cx, cy)`, `standoff_m` below the plane,
    /// yawed, tilted by `tilt_rad` about x; returns the exact reading.
    pub(crate) fn exact_triad(
        plane: &PlaneState,
        cx: f64,
        cy: f64,
        standoff_m: f64,
        yaw_rad: f64,
        tilt_rad: f64,
    ) -> TriadReading {
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_rad);
        let (zc, _) = plane.height_at_xy(cx, cy);
        let centre = Point3::new(cx, cy, zc - standoff_m);
        let n = plane.normal_in_base();
        let mut beams = Vec::new();
        let mut ranges = [None; 3];
        for (i, range) in ranges.iter_mut().enumerate() {
            let ang = std::f64::consts::FRAC_PI_2 + i as f64 * 2.0 * std::f64::consts::PI / 3.0;
            let off = rot * Vector3::new(0.15 * ang.cos(), 0.15 * ang.sin(), 0.0);
            let o = centre + off;
            let u = rot * Vector3::z();
            let t = (plane.height_m * n.z - n.dot(&o.coords)) / n.dot(&u);
            *range = Some(t);
            // Joint Jacobian of a made-up arm: axis k through the base with direction a_k.
            let mut jo = Matrix3x6::zeros();
            let mut ju = Matrix3x6::zeros();
            for k in 0..6 {
                let axis = Unit::new_normalize(Vector3::new(
                    (k as f64 * 1.3).sin(),
                    (k as f64 * 0.7).cos(),
                    0.5 + k as f64 * 0.1,
                ));
                let c = Point3::new(0.1 * k as f64, -0.05 * k as f64, 0.2 * k as f64);
                jo.set_column(k, &axis.cross(&(o - c)));
                ju.set_column(k, &axis.cross(&u));
            }
            beams.push(SensorBeam::without_consider(
                o,
                u,
                jo,
                ju,
                RANGE_SIGMA_DEFAULT_M,
            ));
        }
        TriadReading {
            pose: TriadPose {
                beams: [beams[0].clone(), beams[1].clone(), beams[2].clone()],
                joint_sigma_rad: [2e-4; 6],
            },
            ranges_m: ranges,
        }
    }

    fn truth() -> PlaneState {
        PlaneState {
            height_m: 1.213,
            roll_rad: 0.031,
            pitch_rad: -0.044,
        }
    }

    #[test]
    fn exact_triad_recovers_plane_to_1e12() {
        let truth = truth();
        for (k, &(cx, cy, yaw, tilt)) in [
            (0.3, 0.1, 0.2, 0.0),
            (-0.2, 0.4, 2.0, 0.03),
            (0.0, 0.0, -1.0, -0.05),
        ]
        .iter()
        .enumerate()
        {
            let reading = exact_triad(&truth, cx, cy, 0.2, yaw, tilt);
            let est = plane_from_triad(&reading).unwrap_or_else(|e| panic!("case {k}: {e}"));
            assert!((est.plane.height_m - truth.height_m).abs() < 1e-12);
            assert!((est.plane.roll_rad - truth.roll_rad).abs() < 1e-12);
            assert!((est.plane.pitch_rad - truth.pitch_rad).abs() < 1e-12);
        }
    }

    #[test]
    fn height_at_xy_lies_on_plane_and_gradient_matches_fd() {
        let p = truth();
        let (x, y) = (0.31, -0.27);
        let (z, g) = p.height_at_xy(x, y);
        let n = p.normal_in_base();
        assert_relative_eq!(
            n.dot(&Vector3::new(x, y, z)),
            p.height_m * n.z,
            epsilon = 1e-14
        );
        let eps = 1e-7;
        for k in 0..3 {
            let mut v = p.as_vector();
            v[k] += eps;
            let pp = PlaneState {
                height_m: v[0],
                roll_rad: v[1],
                pitch_rad: v[2],
            };
            v[k] -= 2.0 * eps;
            let pm = PlaneState {
                height_m: v[0],
                roll_rad: v[1],
                pitch_rad: v[2],
            };
            let fd = (pp.height_at_xy(x, y).0 - pm.height_at_xy(x, y).0) / (2.0 * eps);
            assert_relative_eq!(g[k], fd, epsilon = 1e-8);
        }
    }

    #[test]
    fn rotation_derivatives_match_fd() {
        let (r, p) = (0.3, -0.2);
        let [_, dr, dp] = rotation_and_derivatives(r, p);
        let eps = 1e-7;
        let fd_r = (rotation_and_derivatives(r + eps, p)[0]
            - rotation_and_derivatives(r - eps, p)[0])
            / (2.0 * eps);
        let fd_p = (rotation_and_derivatives(r, p + eps)[0]
            - rotation_and_derivatives(r, p - eps)[0])
            / (2.0 * eps);
        assert_relative_eq!(dr, fd_r, epsilon = 1e-8);
        assert_relative_eq!(dp, fd_p, epsilon = 1e-8);
        let n = rotation_and_derivatives(r, p)[0] * Vector3::z();
        let s = PlaneState {
            height_m: 0.0,
            roll_rad: r,
            pitch_rad: p,
        };
        assert_relative_eq!(n, s.normal_in_base(), epsilon = 1e-15);
    }

    #[test]
    fn plane_jacobian_matches_fd() {
        let reading = exact_triad(&truth(), 0.25, -0.1, 0.18, 0.7, 0.02);
        let ranges = reading.ranges_m.map(|r| r.unwrap());
        let (pts, j_r, j_q) = footprints_and_jacobians(&reading, &ranges);
        let (_, _, jac) = plane_from_points(&pts).unwrap();
        let eps = 1e-7;
        let f = |pts: &[Point3<f64>; 3]| plane_from_points(pts).unwrap().0.as_vector();
        for c in 0..9 {
            let mut pp = pts;
            pp[c / 3][c % 3] += eps;
            let mut pm = pts;
            pm[c / 3][c % 3] -= eps;
            let fd = (f(&pp) - f(&pm)) / (2.0 * eps);
            for r in 0..3 {
                assert!(
                    (jac[(r, c)] - fd[r]).abs() < 1e-6 * (1.0 + fd[r].abs()),
                    "∂{r}/∂p{c}: analytic {} fd {}",
                    jac[(r, c)],
                    fd[r]
                );
            }
        }
        // Ranges: perturb r_i, recompute footprints.
        let jpr = jac * j_r;
        for i in 0..3 {
            let mut rp = ranges;
            rp[i] += eps;
            let mut rm = ranges;
            rm[i] -= eps;
            let fd = (f(&footprints_and_jacobians(&reading, &rp).0)
                - f(&footprints_and_jacobians(&reading, &rm).0))
                / (2.0 * eps);
            for r in 0..3 {
                assert!((jpr[(r, i)] - fd[r]).abs() < 1e-6 * (1.0 + fd[r].abs()));
            }
        }
        // Joints: move each origin/direction along its Jacobian column.
        let jpq = jac * j_q;
        for k in 0..6 {
            let moved = |s: f64| {
                let mut rd = reading.clone();
                for b in rd.pose.beams.iter_mut() {
                    b.origin_in_base += b.origin_jacobian.column(k) * s;
                    b.direction_in_base += b.direction_jacobian.column(k) * s;
                }
                f(&footprints_and_jacobians(&rd, &ranges).0)
            };
            let fd = (moved(eps) - moved(-eps)) / (2.0 * eps);
            for r in 0..3 {
                assert!((jpq[(r, k)] - fd[r]).abs() < 1e-6 * (1.0 + fd[r].abs()));
            }
        }
    }

    #[test]
    fn covariance_matches_monte_carlo_of_exact_triads() {
        // Cross-check of the propagated range covariance against sampling (seeded).
        use rand::{RngExt, SeedableRng};
        let reading = exact_triad(&truth(), 0.2, 0.1, 0.2, 0.4, 0.0);
        let est = plane_from_triad(&reading).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = 4000;
        let mut acc = Matrix3::zeros();
        for _ in 0..n {
            let mut rd = reading.clone();
            for r in rd.ranges_m.iter_mut() {
                // Box–Muller
                let u1: f64 = rng.random::<f64>().max(1e-300);
                let u2: f64 = rng.random();
                let g = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
                *r = Some(r.unwrap() + g * RANGE_SIGMA_DEFAULT_M);
            }
            let e = plane_from_triad(&rd).unwrap().plane.as_vector() - est.plane.as_vector();
            acc += e * e.transpose();
        }
        acc /= n as f64;
        for k in 0..3 {
            let ratio = acc[(k, k)] / est.covariance_from_ranges[(k, k)];
            assert!((ratio - 1.0).abs() < 0.1, "component {k}: ratio {ratio}");
        }
    }

    #[test]
    fn bad_inputs_name_the_value() {
        let good = exact_triad(&truth(), 0.2, 0.1, 0.2, 0.4, 0.0);
        let mut r = good.clone();
        r.ranges_m[1] = Some(0.05);
        match plane_from_triad(&r) {
            Err(RangeError::RangeOutOfLimits {
                sensor: 1, range_m, ..
            }) => {
                assert_eq!(range_m, 0.05)
            }
            other => panic!("{other:?}"),
        }
        let mut r = good.clone();
        r.ranges_m[2] = Some(0.7);
        assert!(matches!(
            plane_from_triad(&r),
            Err(RangeError::RangeOutOfLimits { sensor: 2, .. })
        ));
        let mut r = good.clone();
        r.ranges_m[0] = Some(f64::NAN);
        let e = plane_from_triad(&r).unwrap_err();
        assert!(e.to_string().contains("ranges_m[0]"), "{e}");
        let mut r = good.clone();
        r.pose.beams[1].origin_in_base.y = f64::INFINITY;
        let e = plane_from_triad(&r).unwrap_err();
        assert!(e.to_string().contains("beams[1].origin_in_base[1]"), "{e}");
        let mut r = good.clone();
        r.ranges_m[2] = None;
        assert_eq!(
            plane_from_triad(&r),
            Err(RangeError::MissingRange { sensor: 2 })
        );
        let mut r = good.clone();
        r.pose.beams[0].direction_in_base *= 1.1;
        assert!(matches!(
            plane_from_triad(&r),
            Err(RangeError::DirectionNotUnit { sensor: 0, .. })
        ));
        let mut r = good.clone();
        r.pose.beams[0].range_sigma_m = -1.0;
        assert!(
            plane_from_triad(&r)
                .unwrap_err()
                .to_string()
                .contains("range_sigma_m")
        );
        // Collinear: put sensor 2 on the line through 0 and 1.
        let mut r = good.clone();
        let o0 = r.pose.beams[0].origin_in_base;
        let o1 = r.pose.beams[1].origin_in_base;
        r.pose.beams[2].origin_in_base = o0 + (o1 - o0) * 2.0 + Vector3::new(0.0, 0.0, 1e-6);
        r.ranges_m[1] = r.ranges_m[0];
        r.ranges_m[2] = r.ranges_m[0];
        match plane_from_triad(&r) {
            Err(RangeError::CollinearFootprints { condition, .. }) => {
                assert!(condition > MAX_FOOTPRINT_CONDITION)
            }
            other => panic!("{other:?}"),
        }
        // Pointing away: the beams point down, away from the face above.
        let mut r = good.clone();
        for b in r.pose.beams.iter_mut() {
            b.direction_in_base = -b.direction_in_base;
            b.direction_jacobian = -b.direction_jacobian;
        }
        match plane_from_triad(&r) {
            Err(RangeError::BeamAwayFromPlane {
                sensor: 0,
                cos_incidence,
                ..
            }) => {
                assert!(cos_incidence < 0.0)
            }
            other => panic!("{other:?}"),
        }
    }
}
