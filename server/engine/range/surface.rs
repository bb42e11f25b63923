//! The filter's surface model and the predicted range along a beam.
//!
//! State `x = (h, roll, pitch, k_uu, k_uv, k_vv)`: `(h, roll, pitch)` is the plane tangent
//! to the face at the docking site (see [`super::plane`] for the exact meaning), the `k`s
//! the face's second-order bow there (1/m). With `s` the tangent plane's point above the
//! docking site's base-frame `(x_s, y_s)`, and `e_u, e_v, n` the columns of
//! `Rx(roll)·Ry(pitch)`, the face is the graph
//! `X(a, b) = s + a e_u + b e_v + w(a, b) n`, `w = ½(k_uu a² + 2 k_uv a b + k_vv b²)`.
//! A sphere of radius ρ is `k_uu = k_vv = ±1/ρ`, `k_uv = 0` to fourth order in `d/ρ`.
//!
//! The predicted range `t` solves `F(t) = n·X(t) − h n_z − w(a(t), b(t)) = 0` along the ray
//! `X(t) = o + t u` (`a = e_u·(X−s)`, `b = e_v·(X−s)`), by Newton from the ray–plane
//! intersection. Its Jacobians follow from the implicit-function theorem,
//! `∂t/∂ξ = −(∂F/∂ξ)/(∂F/∂t)` with `∂F/∂t = g·u`, `g = n − w_a e_u − w_b e_v`; all tested
//! against finite differences. Units: metres, radians, 1/m.

use super::plane::rotation_and_derivatives;
use super::{RangeError, SensorBeam};
use nalgebra::{Point2, Point3, RowSVector, SVector, Vector3};

/// Number of filter states.
pub const STATE_DIM: usize = 6;

/// Smallest accepted `∂F/∂t = g·u` (cos of the beam's angle to the surface normal).
pub const MIN_COS_SURFACE: f64 = 0.2;

/// The predicted range along one beam and its linearisation.
#[derive(Debug, Clone, PartialEq)]
pub struct BeamPrediction {
    /// Predicted range (m).
    pub range_m: f64,
    /// ∂range/∂x (1×6).
    pub d_range_d_state: RowSVector<f64, STATE_DIM>,
    /// ∂range/∂origin (1×3).
    pub d_range_d_origin: RowSVector<f64, 3>,
    /// ∂range/∂direction (1×3).
    pub d_range_d_direction: RowSVector<f64, 3>,
    /// Footprint centre on the modelled face (base frame, m).
    pub footprint_in_base: Point3<f64>,
    /// Distance of the footprint from the docking site in the tangent plane (m).
    pub distance_from_site_m: f64,
    /// Cosine of the angle between the beam and the local surface normal.
    pub cos_incidence: f64,
}

struct Geometry {
    e_u: Vector3<f64>,
    e_v: Vector3<f64>,
    n: Vector3<f64>,
    d_e_u: [Vector3<f64>; 2],
    d_e_v: [Vector3<f64>; 2],
    d_n: [Vector3<f64>; 2],
    site: Point3<f64>,
    d_site_z: [f64; 3],
}

fn geometry(x: &SVector<f64, STATE_DIM>, site_xy: &Point2<f64>) -> Geometry {
    let [r, dr, dp] = rotation_and_derivatives(x[1], x[2]);
    let col = |m: &nalgebra::Matrix3<f64>, j: usize| m.column(j).into_owned();
    let n = col(&r, 2);
    let d_n = [col(&dr, 2), col(&dp, 2)];
    // s_z = h − (n_x x_s + n_y y_s)/n_z.
    let lat = n.x * site_xy.x + n.y * site_xy.y;
    let s_z = x[0] - lat / n.z;
    let mut d_site_z = [1.0, 0.0, 0.0];
    for j in 0..2 {
        let dlat = d_n[j].x * site_xy.x + d_n[j].y * site_xy.y;
        d_site_z[j + 1] = -(dlat * n.z - lat * d_n[j].z) / (n.z * n.z);
    }
    Geometry {
        e_u: col(&r, 0),
        e_v: col(&r, 1),
        n,
        d_e_u: [col(&dr, 0), col(&dp, 0)],
        d_e_v: [col(&dr, 1), col(&dp, 1)],
        d_n,
        site: Point3::new(site_xy.x, site_xy.y, s_z),
        d_site_z,
    }
}

/// Predicted range along `beam` for the surface state `x` and docking site `site_xy`
/// (base-frame horizontal coordinates, m), with its Jacobians.
///
/// Errors: `BeamAwayFromPlane` when the beam meets the surface at more than ~78°
/// (`cos < MIN_COS_SURFACE`) or points away from it; `SurfaceBehindSensor` when the
/// intersection lies behind the sensor; `NotConverged` if Newton does not settle (it takes
/// 2–3 steps for the bows of interest). `sensor` is used only to name the beam in errors.
pub fn predict_range(
    x: &SVector<f64, STATE_DIM>,
    site_xy: &Point2<f64>,
    beam: &SensorBeam,
    sensor: usize,
) -> Result<BeamPrediction, RangeError> {
    let g = geometry(x, site_xy);
    let (k_uu, k_uv, k_vv) = (x[3], x[4], x[5]);
    let o = beam.origin_in_base;
    let u = beam.direction_in_base;
    let h_nz = x[0] * g.n.z;
    let n_u = g.n.dot(&u);
    if n_u.is_nan() || n_u < MIN_COS_SURFACE {
        return Err(RangeError::BeamAwayFromPlane {
            sensor,
            cos_incidence: n_u,
            min_cos: MIN_COS_SURFACE,
        });
    }
    let mut t = (h_nz - g.n.dot(&o.coords)) / n_u;
    let eval = |t: f64| {
        let rel = o + u * t - g.site;
        let a = g.e_u.dot(&rel);
        let b = g.e_v.dot(&rel);
        let w = 0.5 * (k_uu * a * a + 2.0 * k_uv * a * b + k_vv * b * b);
        let w_a = k_uu * a + k_uv * b;
        let w_b = k_uv * a + k_vv * b;
        let f = g.n.dot(&rel) - w;
        let grad = g.n - g.e_u * w_a - g.e_v * w_b;
        (f, grad, a, b, w_a, w_b, rel)
    };
    let mut converged = false;
    let mut step = f64::INFINITY;
    for _ in 0..30 {
        let (f, grad, ..) = eval(t);
        let ft = grad.dot(&u);
        if ft.is_nan() || ft < MIN_COS_SURFACE {
            return Err(RangeError::BeamAwayFromPlane {
                sensor,
                cos_incidence: ft,
                min_cos: MIN_COS_SURFACE,
            });
        }
        step = f / ft;
        t -= step;
        if step.abs() <= 1e-14 * (1.0 + t.abs()) {
            converged = true;
            break;
        }
    }
    if !converged || !t.is_finite() {
        return Err(RangeError::NotConverged {
            what: format!("ray–surface intersection for sensor {sensor}"),
            iterations: 30,
            step,
        });
    }
    if t <= 0.0 {
        return Err(RangeError::SurfaceBehindSensor { sensor, range_m: t });
    }
    let (_, grad, a, b, w_a, w_b, rel) = eval(t);
    let ft = grad.dot(&u);
    let gn = grad.norm();
    let mut d_state = RowSVector::<f64, STATE_DIM>::zeros();
    // ∂F/∂h: −n_z − w_a ∂a/∂h − w_b ∂b/∂h with ∂a/∂h = −e_u·∂s/∂h = −e_u,z.
    let df_dh = -g.n.z + w_a * g.e_u.z * g.d_site_z[0] + w_b * g.e_v.z * g.d_site_z[0];
    d_state[0] = -df_dh / ft;
    let x_abs = o + u * t;
    for j in 0..2 {
        let ds = Vector3::new(0.0, 0.0, g.d_site_z[j + 1]);
        let da = g.d_e_u[j].dot(&rel) - g.e_u.dot(&ds);
        let db = g.d_e_v[j].dot(&rel) - g.e_v.dot(&ds);
        let df = g.d_n[j].dot(&x_abs.coords) - x[0] * g.d_n[j].z - (w_a * da + w_b * db);
        d_state[j + 1] = -df / ft;
    }
    d_state[3] = 0.5 * a * a / ft;
    d_state[4] = a * b / ft;
    d_state[5] = 0.5 * b * b / ft;
    Ok(BeamPrediction {
        range_m: t,
        d_range_d_state: d_state,
        d_range_d_origin: -grad.transpose() / ft,
        d_range_d_direction: -grad.transpose() * (t / ft),
        footprint_in_base: x_abs,
        distance_from_site_m: (a * a + b * b).sqrt(),
        cos_incidence: ft / gn,
    })
}

#[cfg(test)]
mod tests {
    use super::super::plane::PlaneState;
    use super::super::plane::tests::exact_triad;
    use super::*;

    fn state() -> SVector<f64, STATE_DIM> {
        SVector::<f64, STATE_DIM>::from_column_slice(&[1.21, 0.03, -0.04, 0.07, -0.02, 0.05])
    }

    #[test]
    fn flat_state_gives_ray_plane_distance() {
        let plane = PlaneState {
            height_m: 1.2,
            roll_rad: -0.02,
            pitch_rad: 0.035,
        };
        let reading = exact_triad(&plane, 0.3, 0.2, 0.2, 0.5, 0.01);
        let mut x = SVector::<f64, STATE_DIM>::zeros();
        x[0] = plane.height_m;
        x[1] = plane.roll_rad;
        x[2] = plane.pitch_rad;
        for i in 0..3 {
            let p = predict_range(&x, &Point2::new(0.25, 0.1), &reading.pose.beams[i], i).unwrap();
            assert!((p.range_m - reading.ranges_m[i].unwrap()).abs() < 1e-13);
        }
    }

    #[test]
    fn footprint_lies_on_the_quadric() {
        let x = state();
        let site = Point2::new(0.3, 0.1);
        let plane = PlaneState {
            height_m: x[0],
            roll_rad: x[1],
            pitch_rad: x[2],
        };
        let reading = exact_triad(&plane, 0.35, 0.05, 0.2, 1.1, 0.02);
        let g = geometry(&x, &site);
        for (i, beam) in reading.pose.beams.iter().enumerate() {
            let p = predict_range(&x, &site, beam, i).unwrap();
            let rel = p.footprint_in_base - g.site;
            let (a, b, c) = (g.e_u.dot(&rel), g.e_v.dot(&rel), g.n.dot(&rel));
            let w = 0.5 * (x[3] * a * a + 2.0 * x[4] * a * b + x[5] * b * b);
            assert!((c - w).abs() < 1e-14, "sensor {i}: c {c} w {w}");
            assert!(p.distance_from_site_m > 0.0);
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let x = state();
        let site = Point2::new(0.3, 0.1);
        let plane = PlaneState {
            height_m: x[0],
            roll_rad: x[1],
            pitch_rad: x[2],
        };
        let reading = exact_triad(&plane, 0.45, -0.05, 0.2, 2.1, 0.04);
        let eps = 1e-6;
        for (i, beam) in reading.pose.beams.iter().enumerate() {
            let p = predict_range(&x, &site, beam, i).unwrap();
            for j in 0..STATE_DIM {
                let mut xp = x;
                xp[j] += eps;
                let mut xm = x;
                xm[j] -= eps;
                let fd = (predict_range(&xp, &site, beam, i).unwrap().range_m
                    - predict_range(&xm, &site, beam, i).unwrap().range_m)
                    / (2.0 * eps);
                assert!(
                    (p.d_range_d_state[j] - fd).abs() < 1e-7 * (1.0 + fd.abs()),
                    "sensor {i} state {j}: analytic {} fd {fd}",
                    p.d_range_d_state[j]
                );
            }
            for k in 0..3 {
                let mut bp = beam.clone();
                bp.origin_in_base[k] += eps;
                let mut bm = beam.clone();
                bm.origin_in_base[k] -= eps;
                let fd = (predict_range(&x, &site, &bp, i).unwrap().range_m
                    - predict_range(&x, &site, &bm, i).unwrap().range_m)
                    / (2.0 * eps);
                assert!((p.d_range_d_origin[k] - fd).abs() < 1e-7 * (1.0 + fd.abs()));
                let mut bp = beam.clone();
                bp.direction_in_base[k] += eps;
                let mut bm = beam.clone();
                bm.direction_in_base[k] -= eps;
                let fd = (predict_range(&x, &site, &bp, i).unwrap().range_m
                    - predict_range(&x, &site, &bm, i).unwrap().range_m)
                    / (2.0 * eps);
                assert!((p.d_range_d_direction[k] - fd).abs() < 1e-7 * (1.0 + fd.abs()));
            }
        }
    }

    #[test]
    fn beam_pointing_away_is_an_error() {
        let x = state();
        let plane = PlaneState {
            height_m: x[0],
            roll_rad: x[1],
            pitch_rad: x[2],
        };
        let mut reading = exact_triad(&plane, 0.3, 0.0, 0.2, 0.0, 0.0);
        reading.pose.beams[0].direction_in_base = -reading.pose.beams[0].direction_in_base;
        assert!(matches!(
            predict_range(&x, &Point2::new(0.3, 0.0), &reading.pose.beams[0], 0),
            Err(RangeError::BeamAwayFromPlane { sensor: 0, .. })
        ));
    }
}
