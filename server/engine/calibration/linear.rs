//! Tsai's linear stages (Tsai 1987, §III.D–E): the radial alignment constraint (RAC) gives the
//! rotation, `Tx`, `Ty` and (non-coplanar targets only) `sx`; a second linear system gives `f`
//! and `Tz` with the distortion still at zero.
//!
//! Frames and units: world points in mm in the caller's world (target) frame; distorted sensor
//! coordinates in mm from the given image centre and element size. The RAC is solved here in
//! its homogeneous form (null vector of the stacked constraints, by SVD) instead of Tsai's
//! division by `Ty`, so a world origin on the optical axis (`Ty ≈ 0`, as with a target centred
//! in view) is not a singular case. World points are centred and scaled first for conditioning.

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Point2, Point3, Rotation3, Vector3};

use super::CalibrationError;
use super::model::CameraParams;
use crate::engine::camera::TsaiIntrinsics;

/// The pose and intrinsics (κ1 = κ2 = 0) from the linear stages, plus what the parallel-plane
/// test needs.
#[derive(Debug, Clone)]
pub(super) struct LinearEstimate {
    /// Candidate starting points for the refinement (the coplanar case has Tsai's two-fold
    /// sign ambiguity of `r3, r6`; both are kept when both give `f > 0`).
    pub candidates: Vec<CameraParams>,
}

/// Centring and scaling of world points: `p = centre + scale·p′`.
struct Normalisation {
    centre: Vector3<f64>,
    scale: f64,
}

impl Normalisation {
    fn of(points: &[Point3<f64>]) -> Self {
        let n = points.len() as f64;
        let centre = points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
        let rms = (points
            .iter()
            .map(|p| (p.coords - centre).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        Self {
            centre,
            scale: if rms > 0.0 { rms } else { 1.0 },
        }
    }

    fn apply(&self, p: &Point3<f64>) -> Vector3<f64> {
        (p.coords - self.centre) / self.scale
    }

    /// Camera translation in the original world frame from the one found for normalised
    /// points: `Pc/scale = R·p′ + T′` with `p = centre + scale·p′` gives `T = scale·T′ − R·centre`.
    fn denormalise_t(&self, rotation: &Rotation3<f64>, t_norm: &Vector3<f64>) -> Vector3<f64> {
        t_norm * self.scale - rotation * self.centre
    }
}

/// Nearest rotation (Frobenius) to a 3×3 matrix; `None` if the SVD fails or the matrix is
/// rank-deficient.
pub(super) fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    if svd.singular_values.min() <= 1e-12 * svd.singular_values.max() {
        return None;
    }
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Some(Rotation3::from_matrix_unchecked(u * d * vt))
}

/// Null vector (unit) of a tall matrix by SVD, with its conditioning check: the smallest
/// singular value must stand clear of the next one, else the constraint leaves more than one
/// direction free.
fn null_vector(m: &DMatrix<f64>, stage: &'static str) -> Result<DVector<f64>, CalibrationError> {
    // Column scaling: the null vector of M·S⁻¹ is S·v.
    let ncols = m.ncols();
    // A thin SVD of a matrix with fewer rows than columns lists only `nrows` singular values
    // and misses the null space: pad with zero rows (e.g. exactly 7 points for 8 unknowns).
    let m = if m.nrows() < ncols {
        m.clone().resize_vertically(ncols, 0.0)
    } else {
        m.clone()
    };
    let scales: Vec<f64> = (0..ncols)
        .map(|c| {
            let s = m.column(c).norm();
            if s > 0.0 { s } else { 1.0 }
        })
        .collect();
    let mut ms = m;
    for (c, s) in scales.iter().enumerate() {
        ms.column_mut(c).scale_mut(1.0 / s);
    }
    let svd = ms.svd(false, true);
    let vt = svd.v_t.ok_or(CalibrationError::Degenerate {
        stage,
        condition: f64::INFINITY,
    })?;
    let sv = &svd.singular_values;
    let mut order: Vec<usize> = (0..sv.len()).collect();
    order.sort_by(|&a, &b| sv[a].total_cmp(&sv[b]));
    let (smallest, second) = (order[0], order[1]);
    let largest = sv.max();
    let condition = largest / sv[second];
    if !(condition.is_finite() && condition < 1e12) {
        return Err(CalibrationError::Degenerate { stage, condition });
    }
    let mut v = DVector::from_iterator(ncols, vt.row(smallest).iter().copied());
    for (c, s) in scales.iter().enumerate() {
        v[c] /= s;
    }
    Ok(v)
}

/// Distorted sensor coordinates (mm) of each pixel with the given centre and `sx = 1`.
fn sensor_coords(intrinsics: &TsaiIntrinsics, pixels: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let mut k = *intrinsics;
    k.sx = 1.0;
    pixels.iter().map(|p| k.pixel_to_distorted_mm(*p)).collect()
}

/// Tsai's second linear stage: `f·xi − Xd·Tz = Xd·wi` and `f·yi − Yd·Tz = Yd·wi` (κ = 0), with
/// `xi, yi, wi` the camera-frame coordinates without `Tz`. Returns `(f, Tz)`.
fn solve_f_tz(
    rotation: &Rotation3<f64>,
    tx: f64,
    ty: f64,
    sx: f64,
    world: &[Vector3<f64>],
    sensor: &[Point2<f64>],
) -> Result<(f64, f64), CalibrationError> {
    let mut ata = Matrix2::zeros();
    let mut atb = nalgebra::Vector2::zeros();
    for (p, d) in world.iter().zip(sensor) {
        let q = rotation * p;
        let xd = d.x / sx;
        for (a, b) in [
            (nalgebra::Vector2::new(q.x + tx, -xd), xd * q.z),
            (nalgebra::Vector2::new(q.y + ty, -d.y), d.y * q.z),
        ] {
            ata += a * a.transpose();
            atb += a * b;
        }
    }
    let scale = Matrix2::from_diagonal(&nalgebra::Vector2::new(
        1.0 / ata[(0, 0)].sqrt().max(1e-300),
        1.0 / ata[(1, 1)].sqrt().max(1e-300),
    ));
    let scaled = scale * ata * scale;
    let eig = scaled.symmetric_eigenvalues();
    let condition = eig.max() / eig.min();
    if !(condition.is_finite() && condition > 0.0 && condition < 1e12) {
        return Err(CalibrationError::Degenerate {
            stage: "f and Tz (Tsai stage 2)",
            condition,
        });
    }
    let sol = scale
        * scaled.try_inverse().ok_or(CalibrationError::Degenerate {
            stage: "f and Tz (Tsai stage 2)",
            condition,
        })?
        * scale
        * atb;
    Ok((sol[0], sol[1]))
}

/// Sign of the RAC scale: the true solution puts `(Xc, Yc)` on the same side of the axis as
/// `(Xd, Yd)` for (nearly) every point; summed over all points for robustness.
fn rac_sign(xc_yc: impl Iterator<Item = (f64, f64)>, sensor: &[Point2<f64>]) -> f64 {
    let s: f64 = xc_yc.zip(sensor).map(|((x, y), d)| x * d.x + y * d.y).sum();
    if s >= 0.0 { 1.0 } else { -1.0 }
}

/// Non-coplanar variant (≥ 7 points in general position). Unknown vector of the homogeneous
/// RAC `Yd·(sx·Xc′) − Xd′·Yc = 0`: `k·(sx r1, sx r2, sx r3, sx Tx, r4, r5, r6, Ty)`.
pub(super) fn linear_non_coplanar(
    intrinsics: &TsaiIntrinsics,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Result<LinearEstimate, CalibrationError> {
    let norm = Normalisation::of(world_mm);
    let world: Vec<Vector3<f64>> = world_mm.iter().map(|p| norm.apply(p)).collect();
    let sensor = sensor_coords(intrinsics, pixels);
    let mut m = DMatrix::zeros(world.len(), 8);
    for (i, (p, d)) in world.iter().zip(&sensor).enumerate() {
        let row = [
            d.y * p.x,
            d.y * p.y,
            d.y * p.z,
            d.y,
            -d.x * p.x,
            -d.x * p.y,
            -d.x * p.z,
            -d.x,
        ];
        for (c, v) in row.iter().enumerate() {
            m[(i, c)] = *v;
        }
    }
    let v = null_vector(&m, "radial alignment constraint (non-coplanar)")?;
    let k_abs = Vector3::new(v[4], v[5], v[6]).norm();
    let sx_k = Vector3::new(v[0], v[1], v[2]).norm();
    if !(k_abs > 0.0 && sx_k > 0.0) {
        return Err(CalibrationError::Degenerate {
            stage: "radial alignment constraint (non-coplanar)",
            condition: f64::INFINITY,
        });
    }
    let sx = sx_k / k_abs;
    let row1 = Vector3::new(v[0], v[1], v[2]) / sx_k;
    let row2 = Vector3::new(v[4], v[5], v[6]) / k_abs;
    let tx0 = v[3] / sx_k;
    let ty0 = v[7] / k_abs;
    let sign = rac_sign(
        world.iter().map(|p| (row1.dot(p) + tx0, row2.dot(p) + ty0)),
        &sensor,
    );
    let (row1, row2, tx, ty) = (row1 * sign, row2 * sign, tx0 * sign, ty0 * sign);
    let rotation = nearest_rotation(&Matrix3::from_rows(&[
        row1.transpose(),
        row2.transpose(),
        row1.cross(&row2).transpose(),
    ]))
    .ok_or(CalibrationError::Degenerate {
        stage: "rotation from the radial alignment constraint",
        condition: f64::INFINITY,
    })?;
    let (f, tz) = solve_f_tz(&rotation, tx, ty, sx, &world, &sensor)?;
    if f.is_nan() || f <= 0.0 {
        return Err(CalibrationError::Degenerate {
            stage: "f and Tz (Tsai stage 2): f ≤ 0, the world frame may be left-handed",
            condition: f,
        });
    }
    let mut k = *intrinsics;
    k.f_mm = f;
    k.sx = sx;
    k.kappa1 = 0.0;
    k.kappa2 = 0.0;
    let t_norm = Vector3::new(tx, ty, tz);
    Ok(LinearEstimate {
        candidates: vec![CameraParams {
            rotation,
            t_mm: norm.denormalise_t(&rotation, &t_norm),
            intrinsics: k,
        }],
    })
}

/// Coplanar variant (≥ 5 points on the plane `z = 0` of `plane_from_world`; `sx` is taken as
/// given, 1 unless the caller's intrinsics say otherwise). Unknown vector of the homogeneous
/// RAC: `k·(r1, r2, Tx, r4, r5, Ty)`. The scale is the larger singular value of
/// `k·[[r1, r2], [r4, r5]]` (a 2×2 block of a rotation has singular values 1 and `|r9|`), and
/// `|r9| = cos(tilt)` gives the tilt between the target plane and the image plane.
///
/// Refuses (`TargetParallelToImage`) when that tilt is below `min_tilt_rad`: there `wi ≈ 0`
/// for every point and stage 2 only fixes the ratio `f/Tz` (Tsai 1987, §III.E).
pub(super) fn linear_coplanar(
    intrinsics: &TsaiIntrinsics,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
    plane_from_world: &nalgebra::Isometry3<f64>,
    min_tilt_rad: f64,
) -> Result<LinearEstimate, CalibrationError> {
    let in_plane: Vec<Point3<f64>> = world_mm.iter().map(|p| plane_from_world * p).collect();
    let norm = Normalisation::of(&in_plane);
    // Keep the plane at z' = 0: centre only in x, y (the centroid's z is 0 up to rounding).
    let norm = Normalisation {
        centre: Vector3::new(norm.centre.x, norm.centre.y, 0.0),
        scale: norm.scale,
    };
    let world: Vec<Vector3<f64>> = in_plane
        .iter()
        .map(|p| {
            let mut v = norm.apply(p);
            v.z = 0.0;
            v
        })
        .collect();
    let mut k = *intrinsics;
    let sensor: Vec<Point2<f64>> = pixels.iter().map(|p| k.pixel_to_distorted_mm(*p)).collect();
    let mut m = DMatrix::zeros(world.len(), 6);
    for (i, (p, d)) in world.iter().zip(&sensor).enumerate() {
        let row = [d.y * p.x, d.y * p.y, d.y, -d.x * p.x, -d.x * p.y, -d.x];
        for (c, v) in row.iter().enumerate() {
            m[(i, c)] = *v;
        }
    }
    let v = null_vector(&m, "radial alignment constraint (coplanar)")?;
    let c = Matrix2::new(v[0], v[1], v[3], v[4]);
    let sv = c.singular_values();
    let (smax, smin) = (sv.max(), sv.min());
    if smax.is_nan() || smax <= 0.0 {
        return Err(CalibrationError::Degenerate {
            stage: "radial alignment constraint (coplanar)",
            condition: f64::INFINITY,
        });
    }
    let cos_tilt = (smin / smax).clamp(0.0, 1.0);
    let tilt_rad = cos_tilt.acos();
    if tilt_rad < min_tilt_rad {
        return Err(CalibrationError::TargetParallelToImage {
            tilt_deg: tilt_rad.to_degrees(),
            min_tilt_deg: min_tilt_rad.to_degrees(),
        });
    }
    let a = c / smax;
    let (tx0, ty0) = (v[2] / smax, v[5] / smax);
    let sign = rac_sign(
        world.iter().map(|p| {
            (
                a[(0, 0)] * p.x + a[(0, 1)] * p.y + tx0,
                a[(1, 0)] * p.x + a[(1, 1)] * p.y + ty0,
            )
        }),
        &sensor,
    );
    let a = a * sign;
    let (tx, ty) = (tx0 * sign, ty0 * sign);
    let (r1, r2, r4, r5) = (a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]);
    let r3 = (1.0 - r1 * r1 - r2 * r2).max(0.0).sqrt();
    let dot = r1 * r4 + r2 * r5;
    let r6_mag = (1.0 - r4 * r4 - r5 * r5).max(0.0).sqrt();
    let r6 = if dot > 0.0 { -r6_mag } else { r6_mag };

    let mut candidates = Vec::new();
    let mut best_err: Option<CalibrationError> = None;
    for flip in [1.0, -1.0] {
        let row1 = Vector3::new(r1, r2, flip * r3);
        let row2 = Vector3::new(r4, r5, flip * r6);
        let Some(rotation) = nearest_rotation(&Matrix3::from_rows(&[
            row1.transpose(),
            row2.transpose(),
            row1.cross(&row2).transpose(),
        ])) else {
            continue;
        };
        match solve_f_tz(&rotation, tx, ty, k.sx, &world, &sensor) {
            Ok((f, tz)) if f > 0.0 && tz > 0.0 => {
                k.f_mm = f;
                k.kappa1 = 0.0;
                k.kappa2 = 0.0;
                let t_norm = Vector3::new(tx, ty, tz);
                // camera_from_world = camera_from_plane · plane_from_world.
                let t_plane = norm.denormalise_t(&rotation, &t_norm);
                let r_world = rotation * plane_from_world.rotation.to_rotation_matrix();
                let t_world = rotation * plane_from_world.translation.vector + t_plane;
                candidates.push(CameraParams {
                    rotation: r_world,
                    t_mm: t_world,
                    intrinsics: k,
                });
            }
            Ok((f, _)) => {
                best_err.get_or_insert(CalibrationError::Degenerate {
                    stage: "f and Tz (Tsai stage 2): f ≤ 0 or Tz ≤ 0 for both signs of r3, r6",
                    condition: f,
                });
            }
            Err(e) => {
                best_err.get_or_insert(e);
            }
        }
    }
    if candidates.is_empty() {
        return Err(best_err.unwrap_or(CalibrationError::Degenerate {
            stage: "coplanar rotation",
            condition: f64::INFINITY,
        }));
    }
    Ok(LinearEstimate { candidates })
}
