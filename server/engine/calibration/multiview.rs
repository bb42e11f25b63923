//! Several views of the target by one camera, refined together: one set of intrinsics shared
//! by every view, a pose of its own per view (Levenberg–Marquardt on all the pixel residuals).
//!
//! A single view determines its focal length only together with its distance (the f–Tz
//! valley of Tsai's method): each view's own calibration moves `f` and `Tz` together by an
//! amount its noise decides. Tied to one `f`, the views fix it between them, and with it each
//! view's distance — which is what the hand–eye stage needs from them. The poses stay free
//! (not tied to the arm's kinematics), so the arm's own errors do not enter here.
//!
//! Parameters, in this order: view 0's pose `(δ, T)`, view 1's, …, then the refined
//! intrinsics among `f, κ1, κ2, sx, Cx, Cy` (as [`super::model`] numbers them; the others keep
//! their starting values). Units as [`super::model`]: mm, rad, px.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Translation3, UnitQuaternion};

use super::model::{CameraParams, NPARAM, P_CX, P_CY, P_F, P_K1, P_K2, P_SX};
use super::refine::scaled_normal;
use super::{CalibrationError, CalibrationPoint};
use crate::engine::camera::TsaiIntrinsics;

/// One view: its points and a starting pose (and intrinsics: only the first view's are used).
#[derive(Debug, Clone)]
pub struct ViewPoints {
    pub start: CameraParams,
    pub points: Vec<CalibrationPoint>,
}

/// One view's refined pose.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewPose {
    /// `camera_from_world`, translation in m.
    pub camera_from_world: Isometry3<f64>,
    /// Marginal covariance of `(δ rad, T m)` (the shared intrinsics' uncertainty included).
    pub covariance: Matrix6<f64>,
    /// RMS reprojection error of this view's points, px.
    pub rms_px: f64,
}

/// The joint result.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiViewCalibration {
    pub intrinsics: TsaiIntrinsics,
    pub views: Vec<ViewPose>,
    /// RMS reprojection error over every point, px.
    pub rms_px: f64,
    /// Residual standard deviation per pixel coordinate, px.
    pub sigma_px: f64,
    /// Standard deviation of `f`, mm.
    pub f_sigma_mm: f64,
    pub iterations: usize,
}

/// Iteration limit.
const MAX_ITERATIONS: usize = 100;

struct Problem<'a> {
    views: &'a [ViewPoints],
    /// Indices (into the twelve) of the refined intrinsics.
    intrinsic: &'a [usize],
}

impl Problem<'_> {
    fn nparam(&self) -> usize {
        6 * self.views.len() + self.intrinsic.len()
    }

    fn npoints(&self) -> usize {
        self.views.iter().map(|v| v.points.len()).sum()
    }

    /// Residuals (px) and the Jacobian over all parameters; `None` where a point does not
    /// project.
    fn evaluate(&self, cams: &[CameraParams]) -> Option<(DVector<f64>, DMatrix<f64>)> {
        let m = 2 * self.npoints();
        let mut r = DVector::zeros(m);
        let mut j = DMatrix::zeros(m, self.nparam());
        let base = 6 * self.views.len();
        let mut row = 0;
        for (v, (view, cam)) in self.views.iter().zip(cams).enumerate() {
            for p in &view.points {
                let (px, jac) = cam.project_with_jacobian(&p.world_mm)?;
                r[row] = px.x - p.image_px.x;
                r[row + 1] = px.y - p.image_px.y;
                for k in 0..2 {
                    for c in 0..6 {
                        j[(row + k, 6 * v + c)] = jac[(k, c)];
                    }
                    for (c, &pi) in self.intrinsic.iter().enumerate() {
                        j[(row + k, base + c)] = jac[(k, pi)];
                    }
                }
                row += 2;
            }
        }
        (r.iter().all(|x| x.is_finite()) && j.iter().all(|x| x.is_finite())).then_some((r, j))
    }

    fn stepped(&self, cams: &[CameraParams], y: &DVector<f64>) -> Vec<CameraParams> {
        let base = 6 * self.views.len();
        cams.iter()
            .enumerate()
            .map(|(v, cam)| {
                let mut step = [0.0; NPARAM];
                step[..6].copy_from_slice(&y.as_slice()[6 * v..6 * v + 6]);
                for (c, &pi) in self.intrinsic.iter().enumerate() {
                    step[pi] = y[base + c];
                }
                cam.stepped(&step)
            })
            .collect()
    }
}

/// Which intrinsics are refined besides `f` and `κ1` (always refined); the others keep the
/// first view's starting values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SharedIntrinsics {
    pub kappa2: bool,
    pub sx: bool,
    /// `(Cx, Cy)` as a pair.
    pub center: bool,
}

impl SharedIntrinsics {
    fn indices(&self) -> Vec<usize> {
        let mut v = vec![P_F, P_K1];
        if self.kappa2 {
            v.push(P_K2);
        }
        if self.sx {
            v.push(P_SX);
        }
        if self.center {
            v.extend([P_CX, P_CY]);
        }
        v
    }
}

/// Refines the views together (module docs), starting from each view's pose and the first
/// view's intrinsics. Fails when there are fewer than two views, a view has fewer than six
/// points, a start does not project, or it does not converge.
pub fn refine_views(
    views: &[ViewPoints],
    free: SharedIntrinsics,
) -> Result<MultiViewCalibration, CalibrationError> {
    let intrinsic = &free.indices()[..];
    if views.len() < 2 {
        return Err(CalibrationError::Degenerate {
            stage: "multi-view refinement: needs at least two views",
            condition: views.len() as f64,
        });
    }
    if let Some(v) = views.iter().find(|v| v.points.len() < 6) {
        return Err(CalibrationError::TooFewPoints {
            count: v.points.len(),
            required: 6,
            variant: super::TargetVariant::NonCoplanar,
        });
    }
    let problem = Problem { views, intrinsic };
    let shared = views[0].start.intrinsics;
    let mut cams: Vec<CameraParams> = views
        .iter()
        .map(|v| CameraParams {
            intrinsics: shared,
            ..v.start
        })
        .collect();
    let (mut r, mut j) = problem
        .evaluate(&cams)
        .ok_or(CalibrationError::StartNotEvaluable)?;
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let n = problem.nparam();
    loop {
        iterations += 1;
        if iterations > MAX_ITERATIONS {
            return Err(CalibrationError::NotConverged {
                iterations: MAX_ITERATIONS,
                rms_px: (cost / r.len() as f64).sqrt(),
                last_step_px: f64::NAN,
            });
        }
        let (s, d) = scaled_normal(&j).ok_or(CalibrationError::Degenerate {
            stage: "multi-view refinement: a parameter has no effect on any pixel",
            condition: f64::INFINITY,
        })?;
        let g = (j.transpose() * &r).component_div(&d);
        if g.amax() <= 1e-9 * cost.sqrt().max(1e-12) {
            break;
        }
        let mut improved = false;
        while lambda < 1e12 {
            let mut damped = s.clone();
            for i in 0..n {
                damped[(i, i)] *= 1.0 + lambda;
            }
            let Some(ch) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let y = -ch.solve(&g).component_div(&d);
            let trial = problem.stepped(&cams, &y);
            match problem.evaluate(&trial) {
                Some((tr, tj)) if tr.norm_squared() < cost => {
                    let drop = cost - tr.norm_squared();
                    cams = trial;
                    r = tr;
                    j = tj;
                    cost = r.norm_squared();
                    lambda = (lambda / 10.0).max(1e-12);
                    improved = drop > 1e-14 * cost.max(1e-30);
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    let m = r.len();
    let dof = m
        .checked_sub(n)
        .filter(|d| *d > 0)
        .ok_or(CalibrationError::TooFewPoints {
            count: problem.npoints(),
            required: n / 2 + 1,
            variant: super::TargetVariant::NonCoplanar,
        })?;
    let sigma2 = cost / dof as f64;
    let singular = CalibrationError::Degenerate {
        stage: "multi-view refinement: singular normal matrix at the solution",
        condition: f64::INFINITY,
    };
    let (s, d) = scaled_normal(&j).ok_or(singular.clone())?;
    let inv = s.cholesky().ok_or(singular)?.inverse();
    let cov = |a: usize, b: usize| sigma2 * inv[(a, b)] / (d[a] * d[b]);
    let mut out = Vec::with_capacity(views.len());
    let mut row = 0;
    for (v, (view, cam)) in views.iter().zip(&cams).enumerate() {
        let k = view.points.len();
        let rms = (r.rows(row, 2 * k).norm_squared() / k as f64).sqrt();
        row += 2 * k;
        let scale = |i: usize| if i < 3 { 1.0 } else { 1e-3 };
        let covariance = Matrix6::from_fn(|a, b| cov(6 * v + a, 6 * v + b) * scale(a) * scale(b));
        out.push(ViewPose {
            camera_from_world: Isometry3::from_parts(
                Translation3::from(cam.t_mm * 1e-3),
                UnitQuaternion::from_rotation_matrix(&cam.rotation),
            ),
            covariance,
            rms_px: rms,
        });
    }
    let f_index = 6 * views.len() + intrinsic.iter().position(|&i| i == P_F).unwrap_or(0);
    Ok(MultiViewCalibration {
        intrinsics: cams[0].intrinsics,
        views: out,
        rms_px: (cost / problem.npoints() as f64).sqrt(),
        sigma_px: sigma2.sqrt(),
        f_sigma_mm: cov(f_index, f_index).max(0.0).sqrt(),
        iterations,
    })
}
