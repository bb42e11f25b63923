//! The report's calibration target: two planes of twelve dark dots each on white (source
//! report §6.3, "two planes of twelve points each"), and a denser grid of held-out points on the
//! same planes for evaluation.
//!
//! Target frame (mm): z toward the camera; plane A at z = 0 with dot centres
//! x ∈ {−35, −25, −15, −5}, y ∈ {−10, 0, 10}; plane B at z = +20 with x ∈ {5, 15, 25, 35},
//! same y; dot diameter 4 mm. The simulator renders exactly this; the calibration uses it as
//! its world frame.

use nalgebra::Point3;

/// Geometry of a two-plane dot target, mm, in the target frame (z toward the camera).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TwoPlaneTarget {
    /// z of plane A, mm.
    pub plane_a_z_mm: f64,
    /// z of plane B, mm.
    pub plane_b_z_mm: f64,
    /// Dot-centre x values on plane A, mm.
    pub plane_a_x_mm: [f64; 4],
    /// Dot-centre x values on plane B, mm.
    pub plane_b_x_mm: [f64; 4],
    /// Dot-centre y values on both planes, mm.
    pub y_mm: [f64; 3],
    /// Dot diameter, mm.
    pub dot_diameter_mm: f64,
}

/// The report's target, as a constant.
pub const REPORT_TWO_PLANE_TARGET: TwoPlaneTarget = TwoPlaneTarget {
    plane_a_z_mm: 0.0,
    plane_b_z_mm: 20.0,
    plane_a_x_mm: [-35.0, -25.0, -15.0, -5.0],
    plane_b_x_mm: [5.0, 15.0, 25.0, 35.0],
    y_mm: [-10.0, 0.0, 10.0],
    dot_diameter_mm: 4.0,
};

/// Spacing of the held-out grid, mm.
const HELD_OUT_PITCH_MM: f64 = 5.0;

impl TwoPlaneTarget {
    /// The report's target (see the module doc).
    pub const fn report_default() -> Self {
        REPORT_TWO_PLANE_TARGET
    }

    /// The 24 dot centres in the target frame, mm: plane A first, then plane B; within a
    /// plane row by row (y ascending), x ascending.
    pub fn points_mm(&self) -> Vec<Point3<f64>> {
        let mut out = Vec::with_capacity(24);
        for (xs, z) in [
            (&self.plane_a_x_mm, self.plane_a_z_mm),
            (&self.plane_b_x_mm, self.plane_b_z_mm),
        ] {
            for &y in &self.y_mm {
                for &x in xs {
                    out.push(Point3::new(x, y, z));
                }
            }
        }
        out
    }

    /// Held-out evaluation points: a 5 mm grid over each plane's dot area (dot rows and
    /// columns included), less the dot centres themselves — 23 per plane for the report's
    /// target. They are never used in a fit.
    pub fn held_out_points_mm(&self) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        let dots = self.points_mm();
        for (xs, z) in [
            (&self.plane_a_x_mm, self.plane_a_z_mm),
            (&self.plane_b_x_mm, self.plane_b_z_mm),
        ] {
            let (x0, x1) = span(xs);
            let (y0, y1) = span(&self.y_mm);
            let nx = ((x1 - x0) / HELD_OUT_PITCH_MM).round() as usize;
            let ny = ((y1 - y0) / HELD_OUT_PITCH_MM).round() as usize;
            for iy in 0..=ny {
                for ix in 0..=nx {
                    let p = Point3::new(
                        x0 + ix as f64 * HELD_OUT_PITCH_MM,
                        y0 + iy as f64 * HELD_OUT_PITCH_MM,
                        z,
                    );
                    if dots.iter().all(|d| (d - p).norm() > 1e-9) {
                        out.push(p);
                    }
                }
            }
        }
        out
    }
}

fn span(values: &[f64]) -> (f64, f64) {
    values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_target_has_24_dots_and_46_held_out_points() {
        let t = TwoPlaneTarget::report_default();
        let dots = t.points_mm();
        assert_eq!(dots.len(), 24);
        assert_eq!(dots.iter().filter(|p| p.z == 0.0).count(), 12);
        assert_eq!(dots.iter().filter(|p| p.z == 20.0).count(), 12);
        let held = t.held_out_points_mm();
        assert_eq!(held.len(), 46);
        assert!(
            held.iter()
                .all(|h| dots.iter().all(|d| (d - h).norm() > 1.0))
        );
    }
}
