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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::calibration::synth::gaussian;
    use crate::engine::calibration::{TwoPlaneTarget, draw_synthetic_camera};
    use nalgebra::{Point2, Rotation3, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const FREE: SharedIntrinsics = SharedIntrinsics {
        kappa2: true,
        sx: true,
        center: true,
    };

    /// `n` views of the report's target by one camera (each view's pose drawn as
    /// [`draw_synthetic_camera`] draws it, tilted up to 15°), pixels with noise `sigma_px`;
    /// starts perturbed from the truth (poses by ~0.5°/1 mm, f by 1 %, centre by 3 px).
    fn views(seed: u64, n: usize, sigma_px: f64) -> (Vec<CameraParams>, Vec<ViewPoints>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let target = TwoPlaneTarget::report_default();
        let first = draw_synthetic_camera(&mut rng, &target, 15f64.to_radians()).truth;
        let mut truths = Vec::new();
        let mut out = Vec::new();
        for v in 0..n {
            let mut cam = if v == 0 {
                first
            } else {
                draw_synthetic_camera(&mut rng, &target, 15f64.to_radians()).truth
            };
            cam.intrinsics = first.intrinsics;
            let points = target
                .points_mm()
                .into_iter()
                .map(|w| {
                    let px = cam.project(&w).unwrap();
                    CalibrationPoint {
                        world_mm: w,
                        image_px: Point2::new(
                            px.x + sigma_px * gaussian(&mut rng),
                            px.y + sigma_px * gaussian(&mut rng),
                        ),
                    }
                })
                .collect();
            let mut start = cam;
            start.rotation = Rotation3::new(Vector3::new(0.008, -0.006, 0.004)) * cam.rotation;
            start.t_mm += Vector3::new(1.0, -0.7, 0.8);
            start.intrinsics.f_mm *= 1.01;
            start.intrinsics.center_px[0] += 3.0;
            start.intrinsics.center_px[1] -= 2.0;
            start.intrinsics.kappa2 = 0.0;
            truths.push(cam);
            out.push(ViewPoints { start, points });
        }
        (truths, out)
    }

    #[test]
    fn noise_free_views_recover_the_camera_and_every_pose() {
        for seed in 0..5 {
            let (truths, input) = views(seed, 8, 0.0);
            let r = refine_views(&input, FREE).unwrap();
            let (k, t) = (r.intrinsics, truths[0].intrinsics);
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
            assert!(
                rel(k.f_mm, t.f_mm) < 1e-6,
                "seed {seed}: f {} vs {}",
                k.f_mm,
                t.f_mm
            );
            assert!(rel(k.kappa1, t.kappa1) < 1e-6, "seed {seed}: κ1");
            assert!(rel(k.sx, t.sx) < 1e-6, "seed {seed}: sx");
            assert!((k.kappa2 - t.kappa2).abs() < 1e-9, "seed {seed}: κ2");
            for c in 0..2 {
                assert!(
                    (k.center_px[c] - t.center_px[c]).abs() < 1e-6,
                    "seed {seed}: centre"
                );
            }
            for (v, truth) in r.views.iter().zip(&truths) {
                let dt = (v.camera_from_world.translation.vector * 1e3 - truth.t_mm).norm();
                let rot = v.camera_from_world.rotation.to_rotation_matrix();
                let dr = (rot.matrix() - truth.rotation.matrix()).norm();
                assert!(
                    dt < 1e-6 && dr < 1e-9,
                    "seed {seed}: pose off by {dt} mm, {dr}"
                );
                assert!(v.rms_px < 1e-8);
            }
        }
    }

    /// The reported σ of f and of each pose is what the spread over noisy repetitions shows,
    /// and the joint f is several times tighter than one view's (the f–Tz valley closed).
    #[test]
    fn covariance_matches_the_spread_over_noisy_repetitions() {
        let sigma_px = 0.1;
        let (truths, clean) = views(7, 8, 0.0);
        let t = truths[0].intrinsics;
        let (mut f_sq, mut f_var, mut tz_sq, mut tz_var) = (0.0, 0.0, 0.0, 0.0);
        let runs = 60;
        for run in 0..runs {
            // Same cameras, fresh noise per run.
            let mut input = clean.clone();
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + run);
            for view in &mut input {
                for p in &mut view.points {
                    p.image_px.x += sigma_px * gaussian(&mut rng);
                    p.image_px.y += sigma_px * gaussian(&mut rng);
                }
            }
            let r = refine_views(&input, FREE).unwrap();
            f_sq += (r.intrinsics.f_mm - t.f_mm).powi(2);
            f_var += r.f_sigma_mm.powi(2);
            let v = &r.views[3];
            tz_sq += (v.camera_from_world.translation.z - truths[3].t_mm.z * 1e-3).powi(2);
            tz_var += v.covariance[(5, 5)];
            assert!(
                (r.sigma_px / sigma_px - 1.0).abs() < 0.2,
                "σ {}",
                r.sigma_px
            );
        }
        let f_ratio = (f_sq / f_var).sqrt();
        let tz_ratio = (tz_sq / tz_var).sqrt();
        assert!((0.7..1.4).contains(&f_ratio), "f error / σ = {f_ratio}");
        assert!((0.7..1.4).contains(&tz_ratio), "Tz error / σ = {tz_ratio}");
        // One view alone, same noise: its own calibration's σ of f.
        let (_, one) = views(7, 1, sigma_px);
        let single = crate::engine::calibration::calibrate(
            &crate::engine::calibration::CalibrationInput {
                image_size: t.image_size,
                center_px: crate::engine::camera::TsaiIntrinsics::nominal().center_px,
                pixel_size_mm: t.pixel_size_mm,
                points: one[0].points.clone(),
                held_out: Vec::new(),
            },
            &crate::engine::calibration::CalibrationOptions::default(),
        )
        .unwrap();
        let single_sigma = single.sigma(super::P_F).unwrap();
        let joint_sigma = (f_var / runs as f64).sqrt();
        assert!(
            joint_sigma * 2.0 < single_sigma,
            "joint σf {joint_sigma} vs one view's {single_sigma}"
        );
    }

    #[test]
    fn too_few_views_or_points_are_refused() {
        let (_, input) = views(1, 3, 0.0);
        assert!(matches!(
            refine_views(&input[..1], FREE),
            Err(CalibrationError::Degenerate { .. })
        ));
        let mut short = input.clone();
        short[1].points.truncate(5);
        assert!(matches!(
            refine_views(&short, FREE),
            Err(CalibrationError::TooFewPoints { count: 5, .. })
        ));
        let mut behind = input;
        behind[2].start.t_mm.z = -200.0;
        assert_eq!(
            refine_views(&behind, FREE),
            Err(CalibrationError::StartNotEvaluable)
        );
    }
}
