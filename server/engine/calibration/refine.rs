//! Joint nonlinear refinement of the camera (Levenberg–Marquardt on pixel residuals), the
//! parameter covariance from the final Jacobian, and the conditioning measure that decides
//! which optional parameters the data supports.
//!
//! Residuals are `projected − observed` pixels (px), two per point. The Jacobian is the analytic
//! one of [`super::model::CameraParams::project_with_jacobian`], restricted to the free
//! parameters. Steps are solved on the Jacobi-scaled normal equations (Marquardt 1963; the
//! scaling `D = sqrt(diag JᵀJ)` is MINPACK's), so `|D·Δ|` is the step's effect on the
//! predicted pixels and the tolerances below are in pixels.

use nalgebra::{DMatrix, DVector, Point2, Point3};

use super::CalibrationError;
use super::model::{CameraParams, NPARAM};

/// Residual vector (px) and Jacobian over the free parameters; `None` if a point falls behind
/// the camera or outside the invertible distortion range, or a number is not finite.
pub(super) fn evaluate(
    params: &CameraParams,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
    free: &[usize],
) -> Option<(DVector<f64>, DMatrix<f64>)> {
    let m = 2 * world_mm.len();
    let mut r = DVector::zeros(m);
    let mut j = DMatrix::zeros(m, free.len());
    for (i, (w, obs)) in world_mm.iter().zip(pixels).enumerate() {
        let (px, jac) = params.project_with_jacobian(w)?;
        r[2 * i] = px.x - obs.x;
        r[2 * i + 1] = px.y - obs.y;
        for (c, &p) in free.iter().enumerate() {
            j[(2 * i, c)] = jac[(0, p)];
            j[(2 * i + 1, c)] = jac[(1, p)];
        }
    }
    (r.iter().all(|v| v.is_finite()) && j.iter().all(|v| v.is_finite())).then_some((r, j))
}

/// Residual vector only (px).
fn residuals(
    params: &CameraParams,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Option<DVector<f64>> {
    let mut r = DVector::zeros(2 * world_mm.len());
    for (i, (w, obs)) in world_mm.iter().zip(pixels).enumerate() {
        let px = params.project(w)?;
        r[2 * i] = px.x - obs.x;
        r[2 * i + 1] = px.y - obs.y;
    }
    r.iter().all(|v| v.is_finite()).then_some(r)
}

/// Jacobi-scaled normal matrix `D⁻¹·JᵀJ·D⁻¹` (unit diagonal) and the scales `D`; `None` when
/// a column is zero (a parameter with no effect on any pixel).
pub(super) fn scaled_normal(j: &DMatrix<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let a = j.transpose() * j;
    let d = DVector::from_iterator(a.nrows(), (0..a.nrows()).map(|i| a[(i, i)].sqrt()));
    if d.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return None;
    }
    let mut s = a;
    for r in 0..s.nrows() {
        for c in 0..s.ncols() {
            s[(r, c)] /= d[r] * d[c];
        }
    }
    Some((s, d))
}

/// Variance inflation factors of the free parameters: the diagonal of the inverse of the
/// Jacobi-scaled normal matrix, i.e. how many times each parameter's variance grows through its
/// correlation with the others (1 = uncorrelated). `None` when the matrix is singular.
pub(super) fn variance_inflation(j: &DMatrix<f64>) -> Option<DVector<f64>> {
    let (s, _) = scaled_normal(j)?;
    let inv = s.cholesky()?.inverse();
    let vif = inv.diagonal();
    vif.iter().all(|v| v.is_finite() && *v > 0.0).then_some(vif)
}

/// Covariance of all twelve parameters (zero rows and columns for fixed ones):
/// `σ²·(JᵀJ)⁻¹` over the free parameters with `σ² = |r|²/(2N − p)` (the residual variance
/// per pixel coordinate). Returns `(covariance, σ_px)`; `None` when there is no degree of
/// freedom left or the normal matrix is singular.
pub(super) fn covariance(
    params: &CameraParams,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
    free: &[usize],
) -> Option<([[f64; NPARAM]; NPARAM], f64)> {
    let (r, j) = evaluate(params, world_mm, pixels, free)?;
    let dof = r.len().checked_sub(free.len()).filter(|d| *d > 0)?;
    let sigma2 = r.norm_squared() / dof as f64;
    let (s, d) = scaled_normal(&j)?;
    let inv = s.cholesky()?.inverse();
    let mut cov = [[0.0; NPARAM]; NPARAM];
    for (a, &pa) in free.iter().enumerate() {
        for (b, &pb) in free.iter().enumerate() {
            cov[pa][pb] = sigma2 * inv[(a, b)] / (d[a] * d[b]);
        }
    }
    Some((cov, sigma2.sqrt()))
}

/// Result of a refinement.
#[derive(Debug, Clone)]
pub(super) struct LmOutcome {
    pub params: CameraParams,
    pub iterations: usize,
    /// Sum of squared pixel residuals, px².
    pub cost: f64,
}

/// Step tolerance: the step moves the predicted pixels by less than this RMS (px), or by less
/// than `XTOL_REL` of the residual RMS.
const XTOL_PX: f64 = 1e-10;
const XTOL_REL: f64 = 1e-10;
/// Gradient tolerance (MINPACK's gtol): largest cosine between the residual and a Jacobian
/// column.
const GTOL: f64 = 1e-8;
/// Gradient tolerance accepted when no step at any damping lowers the cost (rounding in the
/// residuals then limits how small the gradient can be made).
const GTOL_STALLED: f64 = 1e-5;

/// Levenberg–Marquardt over the free parameters (indices into the twelve).
///
/// Converges when a step moves the predictions by less than 1e-10 px RMS (or 1e-10 of the
/// residual RMS), or when the gradient is orthogonal to the residual to 1e-8. Fails with
/// `NotConverged` (carrying the iteration count, the RMS residual and the last step) when
/// `max_iterations` pass first or damping cannot find a descent step away from a stationary
/// point, and with `BehindCamera` when the start itself cannot be evaluated.
pub(super) fn levenberg_marquardt(
    start: &CameraParams,
    world_mm: &[Point3<f64>],
    pixels: &[Point2<f64>],
    free: &[usize],
    max_iterations: usize,
) -> Result<LmOutcome, CalibrationError> {
    let m = (2 * world_mm.len()) as f64;
    let mut params = *start;
    let (mut r, mut j) =
        evaluate(&params, world_mm, pixels, free).ok_or(CalibrationError::StartNotEvaluable)?;
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut nu = 2.0;
    let mut last_step_px = f64::INFINITY;
    for iteration in 1..=max_iterations {
        if cost == 0.0 {
            return Ok(LmOutcome {
                params,
                iterations: iteration - 1,
                cost,
            });
        }
        let (s, d) = scaled_normal(&j).ok_or(CalibrationError::Degenerate {
            stage: "refinement: a parameter has no effect on any pixel",
            condition: f64::INFINITY,
        })?;
        let g = DVector::from_iterator(free.len(), (0..free.len()).map(|c| j.column(c).dot(&r)))
            .component_div(&d);
        let rnorm = cost.sqrt();
        if g.amax() <= GTOL * rnorm {
            return Ok(LmOutcome {
                params,
                iterations: iteration - 1,
                cost,
            });
        }
        loop {
            let mut damped = s.clone();
            for i in 0..damped.nrows() {
                damped[(i, i)] *= 1.0 + lambda;
            }
            let accepted = damped.cholesky().and_then(|ch| {
                let y = -ch.solve(&g);
                let mut step = [0.0; NPARAM];
                for (c, &p) in free.iter().enumerate() {
                    step[p] = y[c] / d[c];
                }
                let trial = params.stepped(&step);
                if !trial.is_finite() {
                    return None;
                }
                let tr = residuals(&trial, world_mm, pixels)?;
                // Reduction of |r|² predicted by the linear model |r + J·Δ|².
                let predicted = -(2.0 * g.dot(&y) + (&s * &y).dot(&y));
                Some((trial, tr.norm_squared(), y.norm(), predicted))
            });
            match accepted {
                Some((trial, tcost, ynorm, predicted)) if tcost < cost && predicted > 0.0 => {
                    // Nielsen's (1999) damping update from the gain ratio: a step that
                    // achieves little of its predicted reduction (a curved, ill-conditioned
                    // valley) raises the damping instead of letting Gauss–Newton zigzag.
                    let rho = (cost - tcost) / predicted;
                    lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    lambda = lambda.max(1e-15);
                    nu = 2.0;
                    params = trial;
                    cost = tcost;
                    last_step_px = ynorm / m.sqrt();
                    let (nr, nj) = evaluate(&params, world_mm, pixels, free)
                        .ok_or(CalibrationError::StartNotEvaluable)?;
                    r = nr;
                    j = nj;
                    if last_step_px <= XTOL_PX || ynorm <= XTOL_REL * cost.sqrt() {
                        return Ok(LmOutcome {
                            params,
                            iterations: iteration,
                            cost,
                        });
                    }
                    break;
                }
                _ => {
                    lambda *= nu;
                    nu *= 2.0;
                    if lambda > 1e16 {
                        // No descent step at any damping: the cost cannot be lowered in
                        // floating point, so this is a minimum to working precision — unless
                        // the gradient says otherwise.
                        let rms = (cost / m).sqrt();
                        if rms < 1e-9 || g.amax() <= GTOL_STALLED * rnorm {
                            return Ok(LmOutcome {
                                params,
                                iterations: iteration,
                                cost,
                            });
                        }
                        return Err(CalibrationError::NotConverged {
                            iterations: iteration,
                            rms_px: rms,
                            last_step_px,
                        });
                    }
                }
            }
        }
    }
    Err(CalibrationError::NotConverged {
        iterations: max_iterations,
        rms_px: (cost / m).sqrt(),
        last_step_px,
    })
}
