//! The parametrised camera the refinement works on, its forward projection and the analytic
//! Jacobian of a pixel with respect to all twelve parameters.
//!
//! Frames: `camera_from_world` maps world (target) points in mm into the camera frame
//! (x right, y down, z forward); the model is the one of [`crate::engine::camera`] (Tsai 1987).
//! Parameter vector, in this order (see [`PARAMETER_NAMES`]): a rotation increment `δ` (rad,
//! applied on the left: `R ← exp([δ]×)·R`), `T` (mm), `f` (mm), `κ1` (1/mm²), `κ2` (1/mm⁴),
//! `sx`, `Cx`, `Cy` (px). The increment parametrisation is minimal and regular everywhere; the
//! covariance of the rotation is therefore that of a small left rotation vector about the
//! estimate, in rad, in camera axes.

use nalgebra::{Matrix2, Point2, Point3, Rotation3, SMatrix, Vector2, Vector3};

use crate::engine::camera::TsaiIntrinsics;

/// Number of parameters of the full model.
pub const NPARAM: usize = 12;
/// Index of the first rotation-increment component.
pub const P_ROT: usize = 0;
/// Index of the first translation component.
pub const P_T: usize = 3;
/// Index of `f`.
pub const P_F: usize = 6;
/// Index of `κ1`.
pub const P_K1: usize = 7;
/// Index of `κ2`.
pub const P_K2: usize = 8;
/// Index of `sx`.
pub const P_SX: usize = 9;
/// Index of `Cx`.
pub const P_CX: usize = 10;
/// Index of `Cy`.
pub const P_CY: usize = 11;

/// Names (with units) of the twelve parameters, in the order of the covariance matrix.
pub const PARAMETER_NAMES: [&str; NPARAM] = [
    "rot_x_rad",
    "rot_y_rad",
    "rot_z_rad",
    "tx_mm",
    "ty_mm",
    "tz_mm",
    "f_mm",
    "kappa1_per_mm2",
    "kappa2_per_mm4",
    "sx",
    "cx_px",
    "cy_px",
];

/// A full camera: pose `camera_from_world` (rotation, translation in mm) and intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraParams {
    /// Rotation part of `camera_from_world`.
    pub rotation: Rotation3<f64>,
    /// Translation part of `camera_from_world`, mm.
    pub t_mm: Vector3<f64>,
    /// Intrinsics (Tsai's model).
    pub intrinsics: TsaiIntrinsics,
}

/// 2×12 Jacobian of a pixel with respect to the parameter vector.
pub type PixelJacobian = SMatrix<f64, 2, NPARAM>;

impl CameraParams {
    /// The point in the camera frame (mm).
    pub fn to_camera(&self, world_mm: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * world_mm.coords + self.t_mm)
    }

    /// Pixel of a world point; `None` behind the camera or where the distortion cannot be
    /// inverted (see [`TsaiIntrinsics::distort_mm`]).
    pub fn project(&self, world_mm: &Point3<f64>) -> Option<Point2<f64>> {
        self.intrinsics.project(&self.to_camera(world_mm))
    }

    /// Pixel of a world point and its analytic Jacobian with respect to the twelve parameters.
    ///
    /// Derivation: `Pc = R·Pw + T`, `∂Pc/∂δ = −[R·Pw]×`; `xu = f·(Xc, Yc)/Zc`; the distortion
    /// `xu = xd·D(r²)` with `D = 1 + κ1 r² + κ2 r⁴` is differentiated implicitly:
    /// `∂xu/∂xd = D·I + 2 D′ xd xdᵀ` (`D′ = κ1 + 2 κ2 r²`), `∂xu/∂κ1 = xd r²`, `∂xu/∂κ2 = xd r⁴`,
    /// so `dxd = (∂xu/∂xd)⁻¹ (dxu − xd r² dκ1 − xd r⁴ dκ2)`; then `u = sx·Xd/dx + Cx`,
    /// `v = Yd/dy + Cy`. Returns `None` where [`Self::project`] does, or where `∂xu/∂xd` is
    /// singular (the radial map folds over).
    pub fn project_with_jacobian(
        &self,
        world_mm: &Point3<f64>,
    ) -> Option<(Point2<f64>, PixelJacobian)> {
        let k = &self.intrinsics;
        let q = self.rotation * world_mm.coords;
        let pc = q + self.t_mm;
        if pc.z <= 0.0 {
            return None;
        }
        let inv_z = 1.0 / pc.z;
        let xn = Vector2::new(pc.x * inv_z, pc.y * inv_z);
        let xu = xn * k.f_mm;
        let xd = k.distort_mm(Point2::from(xu))?.coords;
        let r2 = xd.norm_squared();
        let d = 1.0 + k.kappa1 * r2 + k.kappa2 * r2 * r2;
        let dprime = k.kappa1 + 2.0 * k.kappa2 * r2;
        // Inverse of D·I + a·xd·xdᵀ (a = 2D′): (I − a/(D + a r²)·xd·xdᵀ)/D.
        let a = 2.0 * dprime;
        let denom = d + a * r2;
        if d.abs() < 1e-12 || denom.abs() < 1e-12 {
            return None;
        }
        let j_du: Matrix2<f64> = (Matrix2::identity() - xd * xd.transpose() * (a / denom)) / d;

        // ∂xu/∂Pc (2×3).
        let dxu_dpc = SMatrix::<f64, 2, 3>::new(
            k.f_mm * inv_z,
            0.0,
            -k.f_mm * pc.x * inv_z * inv_z,
            0.0,
            k.f_mm * inv_z,
            -k.f_mm * pc.y * inv_z * inv_z,
        );
        let dpc_drot = -q.cross_matrix();
        let mut dxu = SMatrix::<f64, 2, NPARAM>::zeros();
        dxu.fixed_view_mut::<2, 3>(0, P_ROT)
            .copy_from(&(dxu_dpc * dpc_drot));
        dxu.fixed_view_mut::<2, 3>(0, P_T).copy_from(&dxu_dpc);
        dxu.fixed_view_mut::<2, 1>(0, P_F).copy_from(&xn);
        // Distortion parameters enter as −∂xu/∂κ at fixed xu.
        dxu.fixed_view_mut::<2, 1>(0, P_K1).copy_from(&(-xd * r2));
        dxu.fixed_view_mut::<2, 1>(0, P_K2)
            .copy_from(&(-xd * r2 * r2));
        let dxd = j_du * dxu;

        let (dx, dy) = (k.pixel_size_mm[0], k.pixel_size_mm[1]);
        let mut jac = PixelJacobian::zeros();
        for c in 0..NPARAM {
            jac[(0, c)] = k.sx * dxd[(0, c)] / dx;
            jac[(1, c)] = dxd[(1, c)] / dy;
        }
        jac[(0, P_SX)] = xd.x / dx;
        jac[(0, P_CX)] = 1.0;
        jac[(1, P_CY)] = 1.0;
        let px = k.distorted_mm_to_pixel(Point2::from(xd));
        Some((px, jac))
    }

    /// The parameters moved by a step in the parameter vector (rotation increment on the left).
    pub fn stepped(&self, step: &[f64; NPARAM]) -> Self {
        let mut out = *self;
        let delta = Vector3::new(step[P_ROT], step[P_ROT + 1], step[P_ROT + 2]);
        out.rotation = Rotation3::new(delta) * self.rotation;
        out.rotation.renormalize();
        out.t_mm += Vector3::new(step[P_T], step[P_T + 1], step[P_T + 2]);
        out.intrinsics.f_mm += step[P_F];
        out.intrinsics.kappa1 += step[P_K1];
        out.intrinsics.kappa2 += step[P_K2];
        out.intrinsics.sx += step[P_SX];
        out.intrinsics.center_px[0] += step[P_CX];
        out.intrinsics.center_px[1] += step[P_CY];
        out
    }

    /// Whether every number in the parameters is finite.
    pub fn is_finite(&self) -> bool {
        let k = &self.intrinsics;
        self.rotation.matrix().iter().all(|v| v.is_finite())
            && self.t_mm.iter().all(|v| v.is_finite())
            && [
                k.f_mm,
                k.kappa1,
                k.kappa2,
                k.sx,
                k.center_px[0],
                k.center_px[1],
            ]
            .iter()
            .all(|v| v.is_finite())
    }

    /// Back-projects a pixel onto the world plane through `point_on_plane_mm` with normal
    /// `normal_in_world`: the ray through the pixel (undistorted in closed form, Tsai's model)
    /// from the camera centre `−Rᵀ·T`, intersected with the plane. `None` when the ray is
    /// parallel to the plane or the plane lies behind the camera.
    pub fn back_project_to_plane(
        &self,
        px: Point2<f64>,
        point_on_plane_mm: &Point3<f64>,
        normal_in_world: &Vector3<f64>,
    ) -> Option<Point3<f64>> {
        let ray_in_camera = self.intrinsics.pixel_ray(px);
        let rt = self.rotation.inverse();
        let centre = -(rt * self.t_mm);
        let dir = rt * ray_in_camera;
        let denom = normal_in_world.dot(&dir);
        if denom.abs() < 1e-12 * dir.norm() * normal_in_world.norm() {
            return None;
        }
        let s = normal_in_world.dot(&(point_on_plane_mm.coords - centre)) / denom;
        if !(s.is_finite() && s > 0.0) {
            return None;
        }
        Some(Point3::from(centre + dir * s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_params() -> CameraParams {
        let mut intrinsics = TsaiIntrinsics::nominal();
        intrinsics.kappa1 = 2.3e-3;
        intrinsics.kappa2 = 4.0e-5;
        intrinsics.sx = 1.006;
        intrinsics.center_px = [322.0, 236.5];
        CameraParams {
            rotation: Rotation3::from_euler_angles(std::f64::consts::PI + 0.05, -0.04, 0.1),
            t_mm: Vector3::new(2.0, -3.0, 150.0),
            intrinsics,
        }
    }

    /// Analytic Jacobian vs central finite differences, every parameter, several points
    /// including ones far off axis (where distortion matters most).
    #[test]
    fn jacobian_matches_central_differences() {
        let params = sample_params();
        let points = [
            Point3::new(-35.0, -10.0, 0.0),
            Point3::new(35.0, 10.0, 20.0),
            Point3::new(0.0, 0.0, 10.0),
            Point3::new(-5.0, 10.0, 0.0),
            Point3::new(25.0, -10.0, 20.0),
        ];
        // Steps sized to each parameter's scale.
        let steps = [
            1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5, 1e-6, 1e-6, 1e-6, 1e-7, 1e-4, 1e-4,
        ];
        for p in &points {
            let (_, jac) = params.project_with_jacobian(p).unwrap();
            for c in 0..NPARAM {
                let mut plus = [0.0; NPARAM];
                plus[c] = steps[c];
                let mut minus = [0.0; NPARAM];
                minus[c] = -steps[c];
                let up = params.stepped(&plus).project(p).unwrap();
                let um = params.stepped(&minus).project(p).unwrap();
                let fd = (up - um) / (2.0 * steps[c]);
                for row in 0..2 {
                    let scale = jac.column(c).norm().max(1e-3);
                    let diff = (fd[row] - jac[(row, c)]).abs() / scale;
                    assert!(
                        diff < 1e-6,
                        "param {} row {row}: analytic {} fd {} (point {p:?})",
                        PARAMETER_NAMES[c],
                        jac[(row, c)],
                        fd[row]
                    );
                }
            }
        }
    }

    /// Project, then back-project onto the point's plane: the world point comes back.
    #[test]
    fn project_back_project_round_trip() {
        let params = sample_params();
        let normal = Vector3::z();
        for p in [
            Point3::new(-35.0, 10.0, 0.0),
            Point3::new(15.0, -10.0, 20.0),
        ] {
            let px = params.project(&p).unwrap();
            let back = params.back_project_to_plane(px, &p, &normal).unwrap();
            assert!((back - p).norm() < 1e-9, "{back:?} vs {p:?}");
        }
    }
}
