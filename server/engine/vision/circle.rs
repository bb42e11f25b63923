//! Robust least-squares circle fit with a centre covariance (the refinement the report's
//! section 6.2 did not have), in any 2-D working frame (image pixels or plane metres).
//!
//! Geometric fit: minimises Σ wᵢ·ρ(|pᵢ − c| − r) by iteratively re-weighted Gauss–Newton with
//! Huber weights (P. J. Huber, "Robust Statistics", 1981; the IRLS scheme of Holland &
//! Welsch 1977), started from the algebraic fit of Kåsa ("A circle fitting procedure and its
//! error analysis", IEEE Trans. Instrum. Meas. 25, 1976). The covariance is the sandwich
//! `σ²·H⁻¹·M·H⁻¹` of weighted least squares (H = JᵀWJ, M = JᵀW²J), with σ from the robust
//! scale (1.4826·MAD) of the residuals and inflated by the number of edge points that share one independent error (the
//! Gaussian smoothing correlates neighbouring edge points).

use nalgebra::{Matrix2, Matrix3, Vector3};

/// A point with a weight for the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FitPoint {
    pub x: f64,
    pub y: f64,
    pub weight: f64,
}

/// Result of a circle fit, working units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CircleFit {
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
    /// Covariance of (cx, cy), working units squared.
    pub centre_cov: Matrix2<f64>,
    /// Robust scale of the residuals (1.4826·MAD), working units.
    pub scale: f64,
    /// Weighted RMS residual, working units.
    pub rms: f64,
}

/// Arc-length weight of an edge point from its image gradient direction: sub-pixel
/// non-maximum suppression along the dominant axis yields one point per column (or row) a
/// curve crosses, i.e. `max(|nx|, |ny|)` points per pixel of arc length; weighting by the
/// inverse makes the fit an integral over arc length, so radius ripples of order ≥ 3 (frayed
/// rims) cannot leak into the centre through the 4-fold density pattern.
pub(crate) fn density_weight(nx: f64, ny: f64) -> f64 {
    1.0 / nx.abs().max(ny.abs()).max(0.5)
}

/// Kåsa's algebraic fit: minimises Σ w (x² + y² + D x + E y + F)². `None` when degenerate
/// (fewer than 3 points, collinear points, non-finite result).
pub(crate) fn fit_kasa(points: &[FitPoint]) -> Option<(f64, f64, f64)> {
    if points.len() < 3 {
        return None;
    }
    // Centre the data for conditioning.
    let sw: f64 = points.iter().map(|p| p.weight).sum();
    if sw <= 0.0 {
        return None;
    }
    let mx = points.iter().map(|p| p.weight * p.x).sum::<f64>() / sw;
    let my = points.iter().map(|p| p.weight * p.y).sum::<f64>() / sw;
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::<f64>::zeros();
    for p in points {
        let (x, y) = (p.x - mx, p.y - my);
        let row = Vector3::new(x, y, 1.0);
        let z = -(x * x + y * y);
        a += p.weight * row * row.transpose();
        b += p.weight * z * row;
    }
    let sol = a.lu().solve(&b)?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    if r2.is_nan() || r2 <= 0.0 || !cx.is_finite() || !cy.is_finite() {
        return None;
    }
    Some((cx + mx, cy + my, r2.sqrt()))
}

/// Median (upper median for even lengths); 0 for an empty slice.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 2;
    *v.select_nth_unstable_by(k, |a, b| a.total_cmp(b)).1
}

/// Robust geometric circle fit from an initial circle. `huber_k` is the Huber threshold in
/// units of the robust scale, `scale_floor` the smallest scale used (working units, so a
/// noise-free input does not make every point an outlier; the iteration stops when a step is
/// below a thousandth of it), `corr_points` the covariance
/// inflation (edge points per independent error). `None` when the problem is degenerate
/// (fewer than 5 points, singular normal equations, non-finite or negative radius).
pub(crate) fn fit_circle_robust(
    points: &[FitPoint],
    init: (f64, f64, f64),
    huber_k: f64,
    scale_floor: f64,
    corr_points: f64,
) -> Option<CircleFit> {
    if points.len() < 5 {
        return None;
    }
    let (mut cx, mut cy, mut r) = init;
    let mut res = vec![0.0; points.len()];
    let mut scale = scale_floor;
    let mut abs = vec![0.0; points.len()];
    for iter in 0..20 {
        for (e, p) in res.iter_mut().zip(points) {
            *e = ((p.x - cx).powi(2) + (p.y - cy).powi(2)).sqrt() - r;
        }
        // The scale settles within a few iterations; re-estimating it later only costs time.
        if iter < 4 {
            for (a, e) in abs.iter_mut().zip(&res) {
                *a = e.abs();
            }
            scale = (1.4826 * median(&mut abs)).max(scale_floor);
        }
        let c = huber_k * scale;
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for (p, &e) in points.iter().zip(&res) {
            let d = ((p.x - cx).powi(2) + (p.y - cy).powi(2)).sqrt();
            if d <= 0.0 {
                continue;
            }
            let hw = if e.abs() <= c { 1.0 } else { c / e.abs() };
            let w = p.weight * hw;
            let j = Vector3::new(-(p.x - cx) / d, -(p.y - cy) / d, -1.0);
            h += w * j * j.transpose();
            g += w * e * j;
        }
        let step = h.lu().solve(&(-g))?;
        cx += step[0];
        cy += step[1];
        r += step[2];
        if !(cx.is_finite() && cy.is_finite() && r.is_finite() && r > 0.0) {
            return None;
        }
        if iter >= 4 && step.norm() < 1e-3 * scale_floor {
            break;
        }
    }
    // Final weights, covariance.
    let c = huber_k * scale;
    let mut h = Matrix3::<f64>::zeros();
    let mut m = Matrix3::<f64>::zeros();
    let (mut swe2, mut sw) = (0.0, 0.0);
    for p in points {
        let d = ((p.x - cx).powi(2) + (p.y - cy).powi(2)).sqrt();
        if d <= 0.0 {
            continue;
        }
        let e = d - r;
        let hw = if e.abs() <= c { 1.0 } else { c / e.abs() };
        let w = p.weight * hw;
        let j = Vector3::new(-(p.x - cx) / d, -(p.y - cy) / d, -1.0);
        h += w * j * j.transpose();
        m += w * w * j * j.transpose();
        swe2 += w * e * e;
        sw += w;
    }
    let n = points.len() as f64;
    if sw <= 0.0 {
        return None;
    }
    // Residual variance from the robust scale: the weighted mean square would let the
    // down-weighted outliers (weight c/|e|, contribution c·|e|) inflate it.
    let sigma2 = scale * scale * n / (n - 3.0);
    let hinv = h.try_inverse()?;
    let cov3 = hinv * m * hinv * sigma2 * corr_points.max(1.0);
    let centre_cov = Matrix2::new(cov3[(0, 0)], cov3[(0, 1)], cov3[(1, 0)], cov3[(1, 1)]);
    if !centre_cov.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(CircleFit {
        cx,
        cy,
        r,
        centre_cov,
        scale,
        rms: (swe2 / sw).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn kasa_exact_on_exact_points() {
        let pts: Vec<FitPoint> = (0..40)
            .map(|i| {
                let a = i as f64 * 0.157;
                FitPoint {
                    x: 3.0 + 5.0 * a.cos(),
                    y: -2.0 + 5.0 * a.sin(),
                    weight: 1.0,
                }
            })
            .collect();
        let (cx, cy, r) = fit_kasa(&pts).unwrap();
        approx::assert_abs_diff_eq!(cx, 3.0, epsilon = 1e-9);
        approx::assert_abs_diff_eq!(cy, -2.0, epsilon = 1e-9);
        approx::assert_abs_diff_eq!(r, 5.0, epsilon = 1e-9);
    }

    #[test]
    fn robust_fit_ignores_outliers_and_covariance_matches_scatter() {
        // Seeded Monte Carlo: 60 px circle, 0.2 px noise, 10 % gross outliers.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut errs = Vec::new();
        let mut nees = 0.0;
        let trials = 200;
        for _ in 0..trials {
            let pts: Vec<FitPoint> = (0..300)
                .map(|i| {
                    let a = i as f64 / 300.0 * std::f64::consts::TAU;
                    let mut rr = 60.0 + 0.2 * gauss(&mut rng);
                    if rng.random::<f64>() < 0.1 {
                        rr += 3.0 + 5.0 * rng.random::<f64>();
                    }
                    FitPoint {
                        x: 100.0 + rr * a.cos(),
                        y: 80.0 + rr * a.sin(),
                        weight: 1.0,
                    }
                })
                .collect();
            let f = fit_circle_robust(&pts, (101.0, 79.0, 58.0), 2.0, 1e-3, 1.0).unwrap();
            let e = nalgebra::Vector2::new(f.cx - 100.0, f.cy - 80.0);
            errs.push(e.norm());
            nees += (e.transpose() * f.centre_cov.try_inverse().unwrap() * e)[0];
        }
        errs.sort_by(|a, b| a.total_cmp(b));
        // σ per axis ≈ 0.2·√(2/300) ≈ 0.016 px; p95 of the radial error ≈ 2.45 σ ≈ 0.04 px.
        assert!(
            errs[trials * 95 / 100] < 0.08,
            "p95 {}",
            errs[trials * 95 / 100]
        );
        let mean_nees = nees / trials as f64;
        // χ²(2) has mean 2; Huber down-weighting makes the sandwich slightly conservative.
        assert!((1.0..3.5).contains(&mean_nees), "NEES {mean_nees}");
    }

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let line: Vec<FitPoint> = (0..10)
            .map(|i| FitPoint {
                x: i as f64,
                y: 0.0,
                weight: 1.0,
            })
            .collect();
        assert!(fit_kasa(&line).is_none());
        assert!(fit_circle_robust(&line[..3], (0.0, 0.0, 1.0), 2.0, 0.1, 1.0).is_none());
    }
}
