//! Beam footprints and their overlap with the tubesheet's holes (report §7.0: "Gross range
//! errors occur when a range sensor is aligned with a hole; i.e. the 'footprint' of a
//! sensor overlaps a hole").
//!
//! The footprint is the disc where the beam cone (half-angle α, 5° for the report's 10°
//! beam) meets the face: centre the predicted footprint, radius `t·tan α` at range `t`.
//! Holes and footprints are compared in base-frame horizontal `(x, y)` (the face is within
//! a few degrees of horizontal). The overlap is the fraction of the footprint's area lying
//! over holes (holes are disjoint discs, so the areas add).
//!
//! The a-priori test is conservative: the footprint centre is moved up to `k·σ` towards the
//! nearest hole (σ from the state covariance, the arm's repeatability and the hole map's own
//! σ) and its radius is varied by `±k·σ_radius`; the worst overlap is compared with the limit.

use super::RangeError;
use nalgebra::Point2;
use serde::Serialize;

/// The model's predicted holes near the working area.
#[derive(Debug, Clone, PartialEq)]
pub struct HoleMap {
    /// Hole centres, base-frame horizontal coordinates (m).
    pub centres_xy_in_base_m: Vec<Point2<f64>>,
    /// Hole radius (m); the report's holes are 0.75 in (19.05 mm) in diameter.
    pub radius_m: f64,
    /// 1-σ uncertainty of each predicted centre (m), per axis.
    pub centre_sigma_m: f64,
}

impl HoleMap {
    /// Checks that every number is finite and the radius positive.
    pub fn validate(&self) -> Result<(), RangeError> {
        if !(self.radius_m.is_finite() && self.radius_m > 0.0) {
            return Err(RangeError::NotPositive {
                field: "holes.radius_m".into(),
                value: self.radius_m,
            });
        }
        if !(self.centre_sigma_m.is_finite() && self.centre_sigma_m >= 0.0) {
            return Err(RangeError::NotPositive {
                field: "holes.centre_sigma_m (must be ≥ 0)".into(),
                value: self.centre_sigma_m,
            });
        }
        for (i, c) in self.centres_xy_in_base_m.iter().enumerate() {
            for k in 0..2 {
                if !c[k].is_finite() {
                    return Err(RangeError::NonFinite {
                        field: format!("holes.centres_xy_in_base_m[{i}][{k}]"),
                        value: c[k],
                    });
                }
            }
        }
        Ok(())
    }
}

/// Area (m²) of the intersection of two discs with radii `r1`, `r2` whose centres are `d`
/// apart (the circular lens formula; 0 for disjoint discs, `π min(r)²` for nested ones).
pub fn disc_overlap_area_m2(r1: f64, r2: f64, d: f64) -> f64 {
    if d >= r1 + r2 {
        return 0.0;
    }
    if d <= (r1 - r2).abs() {
        let r = r1.min(r2);
        return std::f64::consts::PI * r * r;
    }
    let c1 = ((d * d + r1 * r1 - r2 * r2) / (2.0 * d * r1)).clamp(-1.0, 1.0);
    let c2 = ((d * d + r2 * r2 - r1 * r1) / (2.0 * d * r2)).clamp(-1.0, 1.0);
    let k = ((-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)).max(0.0);
    r1 * r1 * c1.acos() + r2 * r2 * c2.acos() - 0.5 * k.sqrt()
}

/// Fraction (0–1) of the footprint disc (`centre`, `radius_m`) lying over the holes.
pub fn footprint_overlap(holes: &HoleMap, centre: &Point2<f64>, radius_m: f64) -> f64 {
    overlap_of(
        &holes.centres_xy_in_base_m,
        holes.radius_m,
        centre.x,
        centre.y,
        radius_m,
    )
}

fn overlap_of(centres: &[Point2<f64>], hole_r: f64, cx: f64, cy: f64, radius_m: f64) -> f64 {
    if radius_m.is_nan() || radius_m <= 0.0 {
        // A point footprint: 1 inside a hole, 0 outside.
        let inside = centres
            .iter()
            .any(|h| (h.x - cx).powi(2) + (h.y - cy).powi(2) < hole_r * hole_r);
        return if inside { 1.0 } else { 0.0 };
    }
    let reach = radius_m + hole_r;
    let mut area = 0.0;
    for h in centres {
        let dx = (h.x - cx).abs();
        let dy = (h.y - cy).abs();
        if dx >= reach || dy >= reach {
            continue;
        }
        area += disc_overlap_area_m2(radius_m, hole_r, (dx * dx + dy * dy).sqrt());
    }
    (area / (std::f64::consts::PI * radius_m * radius_m)).min(1.0)
}

/// Result of the a-priori footprint test for one beam.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FootprintCheck {
    /// Overlap at the predicted centre and radius.
    pub nominal_overlap: f64,
    /// Worst overlap over the centre shifted up to `k σ_lateral` towards the nearest hole
    /// and the radius varied by `± k σ_radius`; this is what is compared with the limit.
    pub worst_overlap: f64,
    pub radius_m: f64,
    pub lateral_sigma_m: f64,
}

/// The conservative footprint test (module docs). `lateral_sigma_m` is the 1-σ of the
/// footprint centre relative to the holes (per axis), `radius_sigma_m` that of the radius,
/// `k_sigma` the margin in σ.
pub fn check_footprint(
    holes: &HoleMap,
    centre: &Point2<f64>,
    radius_m: f64,
    lateral_sigma_m: f64,
    radius_sigma_m: f64,
    k_sigma: f64,
) -> FootprintCheck {
    let shift = k_sigma * lateral_sigma_m;
    let dr = k_sigma * radius_sigma_m;
    // Only holes within reach of any footprint considered below matter.
    let reach = radius_m + dr + shift + holes.radius_m;
    let (cx, cy) = (centre.x, centre.y);
    let near: Vec<Point2<f64>> = holes
        .centres_xy_in_base_m
        .iter()
        .filter(|h| (h.x - cx).abs() < reach && (h.y - cy).abs() < reach)
        .copied()
        .collect();
    let nominal = overlap_of(&near, holes.radius_m, cx, cy, radius_m);
    let nearest = near.iter().min_by(|a, b| {
        let da = (a.x - cx).powi(2) + (a.y - cy).powi(2);
        let db = (b.x - cx).powi(2) + (b.y - cy).powi(2);
        da.total_cmp(&db)
    });
    let mut centres = vec![(cx, cy)];
    if let Some(h) = nearest {
        let (tx, ty) = (h.x - cx, h.y - cy);
        let dist = (tx * tx + ty * ty).sqrt();
        if dist > 0.0 {
            let f = shift.min(dist) / dist;
            centres.push((cx + tx * f, cy + ty * f));
        }
    }
    let mut worst = nominal;
    for &(x, y) in &centres {
        for f in [-1.0, -0.5, 0.0, 0.5, 1.0] {
            let r = (radius_m + f * dr).max(0.0);
            worst = worst.max(overlap_of(&near, holes.radius_m, x, y, r));
        }
    }
    FootprintCheck {
        nominal_overlap: nominal,
        worst_overlap: worst,
        radius_m,
        lateral_sigma_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn lens_area_matches_grid_count() {
        // Brute force: count grid cells inside both discs.
        for &(r1, r2, d) in &[
            (1.0f64, 0.8f64, 0.5f64),
            (1.0, 1.0, 1.7),
            (0.5, 1.2, 0.9),
            (1.0, 0.3, 0.2),
        ] {
            let n = 1200;
            let (x0, x1) = (-r1, d + r2);
            let (y0, y1) = (-r1.max(r2), r1.max(r2));
            let (dx, dy) = ((x1 - x0) / n as f64, (y1 - y0) / n as f64);
            let mut count = 0usize;
            for i in 0..n {
                for j in 0..n {
                    let x = x0 + (i as f64 + 0.5) * dx;
                    let y = y0 + (j as f64 + 0.5) * dy;
                    if x * x + y * y <= r1 * r1 && (x - d) * (x - d) + y * y <= r2 * r2 {
                        count += 1;
                    }
                }
            }
            let brute = count as f64 * dx * dy;
            assert_relative_eq!(disc_overlap_area_m2(r1, r2, d), brute, max_relative = 5e-3);
        }
        assert_eq!(disc_overlap_area_m2(1.0, 1.0, 2.5), 0.0);
        assert_relative_eq!(
            disc_overlap_area_m2(1.0, 0.3, 0.1),
            std::f64::consts::PI * 0.09,
            epsilon = 1e-15
        );
    }

    #[test]
    fn footprint_on_and_between_holes() {
        let pitch = 0.03175;
        let mut centres = Vec::new();
        for i in -5..=5 {
            for j in -5..=5 {
                centres.push(Point2::new(i as f64 * pitch, j as f64 * pitch));
            }
        }
        let holes = HoleMap {
            centres_xy_in_base_m: centres,
            radius_m: 0.009525,
            centre_sigma_m: 0.0,
        };
        // Small footprint centred in a hole: fully over it.
        assert_relative_eq!(footprint_overlap(&holes, &Point2::origin(), 0.008), 1.0);
        // Centred between four holes: clear of them.
        let mid = Point2::new(pitch / 2.0, pitch / 2.0);
        assert_eq!(footprint_overlap(&holes, &mid, 0.01), 0.0);
        // A big footprint averages to the hole area fraction π r²/pitch².
        let frac = std::f64::consts::PI * 0.009525f64.powi(2) / (pitch * pitch);
        let big = footprint_overlap(&holes, &Point2::new(0.004, -0.007), 0.1);
        assert!((big - frac).abs() < 0.03, "{big} vs {frac}");
        // The margin makes the test worse, never better.
        let c = check_footprint(&holes, &Point2::new(0.012, 0.0), 0.009, 0.001, 0.0005, 3.0);
        assert!(c.worst_overlap >= c.nominal_overlap);
        assert!(c.worst_overlap > c.nominal_overlap + 0.05);
    }
}
