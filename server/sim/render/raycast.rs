//! Ray casting: pixel rays through Tsai's model, ray–face intersection (Newton on the sag),
//! and analytic pixel coverage of an edge.
//!
//! Pixel rays follow `TsaiIntrinsics::pixel_ray` (pixel → distorted → undistorted sensor
//! mm → direction with camera-frame z = 1; Tsai 1987 as used in the report, section 6.3),
//! with the per-column and per-row parts precomputed once per frame. Rays are then expressed
//! in the scene frame (tubesheet or target) by the caller's rotation and origin, in metres.

use std::cmp::Ordering;

use nalgebra::{Matrix3, Vector3};

use super::scene::PreparedFace;
use crate::engine::camera::TsaiIntrinsics;

/// Per-frame precomputed distorted sensor coordinates of every column and row, with one extra
/// column and row so neighbouring pixels (for footprints) are available at the last ones.
#[derive(Debug, Clone)]
pub struct PixelRays {
    xd_mm: Vec<f64>,
    yd_mm: Vec<f64>,
    kappa1: f64,
    kappa2: f64,
    inv_f_mm: f64,
}

impl PixelRays {
    /// Precomputes for an image of the intrinsics' size; intrinsics must be validated.
    pub fn new(intrinsics: &TsaiIntrinsics) -> Self {
        let [w, h] = intrinsics.image_size;
        let xd_mm = (0..=w)
            .map(|u| {
                (f64::from(u) - intrinsics.center_px[0]) * intrinsics.pixel_size_mm[0]
                    / intrinsics.sx
            })
            .collect();
        let yd_mm = (0..=h)
            .map(|v| (f64::from(v) - intrinsics.center_px[1]) * intrinsics.pixel_size_mm[1])
            .collect();
        Self {
            xd_mm,
            yd_mm,
            kappa1: intrinsics.kappa1,
            kappa2: intrinsics.kappa2,
            inv_f_mm: 1.0 / intrinsics.f_mm,
        }
    }

    /// Camera-frame direction (z = 1) of the ray through pixel centre `(u, v)`, for
    /// `u ≤ width`, `v ≤ height`. Same formula as `TsaiIntrinsics::pixel_ray`.
    #[inline]
    pub fn direction_in_camera(&self, u: usize, v: usize) -> Vector3<f64> {
        let (xd, yd) = (self.xd_mm[u], self.yd_mm[v]);
        let r2 = xd * xd + yd * yd;
        let k = (1.0 + self.kappa1 * r2 + self.kappa2 * r2 * r2) * self.inv_f_mm;
        Vector3::new(xd * k, yd * k, 1.0)
    }
}

/// A ray in a scene frame: `origin + t·direction`, `t > 0`, metres.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    /// Origin (the camera centre), scene frame, m.
    pub origin: Vector3<f64>,
    /// Direction (not unit: camera-frame z component 1), scene frame.
    pub direction: Vector3<f64>,
}

impl Ray {
    /// The ray of a camera-frame direction, given `scene_from_camera` as rotation + origin.
    #[inline]
    pub fn from_camera(
        rotation: &Matrix3<f64>,
        origin: &Vector3<f64>,
        dir_cam: &Vector3<f64>,
    ) -> Self {
        Self {
            origin: *origin,
            direction: rotation * dir_cam,
        }
    }

    /// Point at parameter `t`.
    #[inline]
    pub fn at(&self, t: f64) -> Vector3<f64> {
        self.origin + self.direction * t
    }
}

/// Where a ray meets the face.
#[derive(Debug, Clone, Copy)]
pub struct FaceHit {
    /// Ray parameter.
    pub t: f64,
    /// Hit point, tubesheet frame, m (on the ray; on the face to within 0.1 nm).
    pub point: Vector3<f64>,
}

/// Newton's tolerance on the predicted error after a step (m).
const NEWTON_TOLERANCE_M: f64 = 1e-10;
/// Iteration cap; convergence from the plane z = 0 takes 2–3 iterations for realistic bows.
const NEWTON_MAX_ITERATIONS: usize = 8;

/// Intersects a ray with the face `z = sag(x, y)` from its front (camera) side.
///
/// Flat face: `t = −o_z / d_z` in closed form. Bowed face: Newton's method on
/// `g(t) = o_z + t·d_z − sag(o_xy + t·d_xy)`, started from `t_start` when given (the renderer
/// passes the ray's hit on the tangent plane where the optical axis meets the face: one
/// iteration then suffices over a view-sized patch) or else from the plane z = 0 (2–3
/// iterations), stopping when the quadratic error bound `κ·|d_xy|²·step²/(2 g′)` of the new
/// iterate is below 0.1 nm. The hit is the point on the ray at the final parameter.
///
/// Returns `None` (the pixel renders black, never NaN) when the ray is parallel to the face or
/// meets it from behind (`g′ ≤ 0`), when the hit is behind the camera, when the ray leaves the
/// bow sphere's reach, or when Newton does not converge within 8 iterations.
#[inline]
pub fn intersect_face(face: &PreparedFace, ray: &Ray, t_start: Option<f64>) -> Option<FaceHit> {
    let (o, d) = (ray.origin, ray.direction);
    // A cheap relative scale of the direction (no square root per pixel).
    let d_norm = d.x.abs() + d.y.abs() + d.z.abs();
    // Parallel or receding ray.
    if (face.is_flat() || t_start.is_none()) && d.z <= 1e-12 * d_norm {
        return None;
    }
    let PreparedFace::Sphere {
        center_xy_m,
        radius_abs_m,
        radius2_m2,
        sign,
        sag_at_origin_m,
    } = *face
    else {
        let t = -o.z / d.z;
        if t <= 0.0 {
            return None;
        }
        let mut point = ray.at(t);
        point.z = 0.0;
        return Some(FaceHit { t, point });
    };
    let mut t = t_start.unwrap_or(-o.z / d.z);
    let dxy2 = d.x * d.x + d.y * d.y;
    for _ in 0..NEWTON_MAX_ITERATIONS {
        let (ex, ey) = (
            o.x + t * d.x - center_xy_m[0],
            o.y + t * d.y - center_xy_m[1],
        );
        let w2 = radius2_m2 - (ex * ex + ey * ey);
        if w2.partial_cmp(&(1e-12 * radius2_m2)) != Some(Ordering::Greater) {
            return None; // outside the bow sphere's reach
        }
        // sag = sign·(|r| − w), w = √(r² − ρ²); ∇sag = sign·e/w. Scaling g′ by w keeps one
        // division per iteration: step = g·w / (g′·w).
        let w = w2.sqrt();
        let g = o.z + t * d.z - (sign * (radius_abs_m - w) - sag_at_origin_m);
        let dg_w = d.z * w - sign * (ex * d.x + ey * d.y);
        if dg_w.partial_cmp(&(1e-12 * d_norm * w)) != Some(Ordering::Greater) {
            return None; // grazing, or the face seen from behind
        }
        let step = g * w / dg_w;
        t -= step;
        // Next error ≈ κ·|d_xy|²·step²/(2 g′) with κ = r²/w³ (largest principal curvature).
        if radius2_m2 * dxy2 * step * step < 2.0 * dg_w * w2 * NEWTON_TOLERANCE_M {
            if !(t > 0.0 && t.is_finite()) {
                return None;
            }
            return Some(FaceHit {
                t,
                point: ray.at(t),
            });
        }
    }
    None
}

/// Intersects a ray with the plane `z = z0` of a scene frame, hit from the +z side (the
/// target's planes face the camera along +z). `None` when parallel, from behind or behind
/// the camera.
#[inline]
pub fn intersect_plane_from_above(ray: &Ray, z0: f64) -> Option<f64> {
    let d = ray.direction;
    if d.z >= -1e-12 * d.norm() {
        return None;
    }
    let t = (z0 - ray.origin.z) / d.z;
    (t > 0.0).then_some(t)
}

/// Where the ray `ray` meets the plane through `point` with normal `normal` (not necessarily
/// unit): the first-order position of a neighbouring pixel's hit, for footprints. `None` when
/// the ray is parallel to the plane.
#[inline]
pub fn intersect_tangent_plane(
    ray: &Ray,
    point: &Vector3<f64>,
    normal: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    let den = normal.dot(&ray.direction);
    if den.abs() <= 1e-12 * normal.norm() * ray.direction.norm() {
        return None;
    }
    let t = normal.dot(&(point - ray.origin)) / den;
    Some(ray.at(t))
}

/// Fraction of a unit-square pixel (box filter) where an edge's signed distance is negative
/// ("inside"), for a straight edge at signed distance `s_px` (pixels, positive outside) from
/// the pixel centre with unit pixel-space normal `(nx, ny)`.
///
/// The projection of a uniform unit square on the normal is the sum of two uniform variables
/// of widths `|nx|` and `|ny|`, whose CDF at `−s_px` is the covered area: quadratic in the
/// corners, linear between. It is exactly 0.5 at `s_px = 0`, so the 50 % grey level falls on
/// the true edge to first order in the edge's curvature.
#[inline]
pub fn box_coverage(s_px: f64, nx: f64, ny: f64) -> f64 {
    let (ax, ay) = (nx.abs(), ny.abs());
    let (a, b) = if ax >= ay { (ax, ay) } else { (ay, ax) };
    let c = -s_px;
    let half_sum = 0.5 * (a + b);
    if c <= -half_sum {
        return 0.0;
    }
    if c >= half_sum {
        return 1.0;
    }
    let half_diff = 0.5 * (a - b);
    if b < 1e-9 || c.abs() <= half_diff {
        return (0.5 + c / a).clamp(0.0, 1.0);
    }
    let corner = |c: f64| (c + half_sum) * (c + half_sum) / (2.0 * a * b);
    if c < 0.0 { corner(c) } else { 1.0 - corner(-c) }
}

#[cfg(test)]
mod tests {
    use super::super::scene::TrueFace;
    use super::*;
    use crate::engine::camera::TsaiIntrinsics;
    use approx::assert_abs_diff_eq;
    use nalgebra::Point2;

    #[test]
    fn pixel_rays_match_the_camera_model() {
        let mut intr = TsaiIntrinsics::nominal();
        intr.sx = 1.013;
        intr.kappa2 = -3e-5;
        let rays = PixelRays::new(&intr);
        for (u, v) in [(0usize, 0usize), (640, 480), (17, 300), (319, 239)] {
            let a = rays.direction_in_camera(u, v);
            let b = intr.pixel_ray(Point2::new(u as f64, v as f64));
            assert_abs_diff_eq!(a, b, epsilon = 1e-14);
        }
    }

    #[test]
    fn box_coverage_matches_supersampling() {
        for &(s, ang) in &[
            (0.0, 0.3),
            (0.2, 0.0),
            (-0.4, 0.7),
            (0.55, 0.785),
            (-0.66, 1.2),
            (0.1, 2.5),
            (0.9, 0.4),
        ] {
            let (nx, ny) = (f64::cos(ang), f64::sin(ang));
            let n = 400;
            let mut inside = 0usize;
            for i in 0..n {
                for j in 0..n {
                    let dx = (i as f64 + 0.5) / n as f64 - 0.5;
                    let dy = (j as f64 + 0.5) / n as f64 - 0.5;
                    if s + nx * dx + ny * dy < 0.0 {
                        inside += 1;
                    }
                }
            }
            let ss = inside as f64 / (n * n) as f64;
            assert_abs_diff_eq!(box_coverage(s, nx, ny), ss, epsilon = 4e-3);
        }
        assert_eq!(box_coverage(0.0, 0.6, 0.8), 0.5);
    }

    #[test]
    fn newton_matches_exact_sphere_intersection() {
        // Exact: |o + t d − C|² = R² with C = (cx, cy, zc) the sphere centre; the face is the
        // cap nearest the camera for a positive radius (centre on the far side, +z).
        let face = TrueFace::bowed([0.3, -0.2], 2f64.to_radians(), 0.6).unwrap();
        let b = face.bow.unwrap();
        let r = b.radius_m;
        let c2 = b.center_xy_m[0].powi(2) + b.center_xy_m[1].powi(2);
        let s0 = r - (r * r - c2).sqrt();
        let centre = Vector3::new(b.center_xy_m[0], b.center_xy_m[1], r - s0);
        for k in 0..200 {
            let fx = (k % 20) as f64 / 19.0 - 0.5;
            let fy = (k / 20) as f64 / 9.0 - 0.5;
            let ray = Ray {
                origin: Vector3::new(0.5 + 0.1 * fx, 0.4 * fy, -0.15),
                direction: Vector3::new(0.4 * fx, 0.3 * fy, 1.0),
            };
            let hit = intersect_face(&face.prepare(), &ray, None).expect("hit");
            let (o, d) = (ray.origin - centre, ray.direction);
            let (qa, qb, qc) = (d.dot(&d), 2.0 * o.dot(&d), o.dot(&o) - r * r);
            let t_exact = (-qb - (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
            assert_abs_diff_eq!(hit.t, t_exact, epsilon = 1e-9);
            // A warm start from a nearby parameter converges to the same hit.
            let warm = intersect_face(&face.prepare(), &ray, Some(t_exact * 1.001)).unwrap();
            assert_abs_diff_eq!(warm.t, t_exact, epsilon = 1e-9);
            assert_abs_diff_eq!(
                hit.point.z,
                face.sag(hit.point.x, hit.point.y).unwrap(),
                epsilon = 1e-10
            );
        }
    }

    #[test]
    fn misses_never_give_nan() {
        let face = TrueFace::bowed([0.0, 0.0], 2f64.to_radians(), 0.6).unwrap();
        let flat = TrueFace::flat();
        let rays = [
            // Parallel to the face.
            Ray {
                origin: Vector3::new(0.0, 0.0, -0.15),
                direction: Vector3::new(1.0, 0.0, 0.0),
            },
            // Pointing away.
            Ray {
                origin: Vector3::new(0.0, 0.0, -0.15),
                direction: Vector3::new(0.0, 0.0, -1.0),
            },
            // Behind the face, looking into the tubes.
            Ray {
                origin: Vector3::new(0.0, 0.0, 0.15),
                direction: Vector3::new(0.0, 0.0, 1.0),
            },
            // Leaves the sphere's reach.
            Ray {
                origin: Vector3::new(0.0, 0.0, -0.15),
                direction: Vector3::new(1e4, 0.0, 1.0),
            },
        ];
        for ray in &rays {
            assert!(intersect_face(&face.prepare(), ray, None).is_none());
            if let Some(h) = intersect_face(&flat.prepare(), ray, None) {
                assert!(h.t.is_finite() && h.t > 0.0);
            }
        }
        assert!(intersect_face(&flat.prepare(), &rays[0], None).is_none());
        assert!(intersect_face(&flat.prepare(), &rays[2], None).is_none());
    }
}
