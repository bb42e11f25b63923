//! The calibration target of the report (section 6.3: "two planes of twelve points each"):
//! two white plates, each with twelve dark dots, one plate raised toward the camera.
//!
//! Frame: `target` — z toward the camera; plate A at z = 0, plate B at z = +20 mm. Units:
//! metres. The plates are rectangles with no side walls (a raised plate is a floating
//! rectangle); the nearest surface along a ray wins.

use serde::{Deserialize, Serialize};

use super::RenderError;

/// One white plate of the target: the rectangle `x_range_m × y_range_m` at height `z_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TargetPlate {
    /// Height along the target z axis (toward the camera), m.
    pub z_m: f64,
    /// `[min, max]` along target x, m.
    pub x_range_m: [f64; 2],
    /// `[min, max]` along target y, m.
    pub y_range_m: [f64; 2],
}

/// One dot: a dark disc on plate `plate` (0 = A, 1 = B) centred at `xy_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TargetDot {
    /// Index of the plate it is printed on.
    pub plate: usize,
    /// Centre in target x, y (m); its z is the plate's.
    pub xy_m: [f64; 2],
}

/// The two-plane calibration target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwoPlaneTarget {
    /// The plates (A, B).
    pub plates: [TargetPlate; 2],
    /// The dots, in the order their truth is reported.
    pub dots: Vec<TargetDot>,
    /// Dot diameter, m.
    pub dot_diameter_m: f64,
    /// Plate reflectance (0–1).
    pub plate_albedo: f64,
    /// Dot reflectance (0–1).
    pub dot_albedo: f64,
}

impl TwoPlaneTarget {
    /// The target the simulator uses by default — the calibration's own target
    /// ([`crate::engine::calibration::TwoPlaneTarget::report_default`], the one source of its
    /// geometry): plate A (z = 0) spans x ∈ [−45, 0] mm and plate B (z = +20 mm) x ∈ [0, 45] mm,
    /// both y ∈ [−20, 20] mm (90 × 40 mm together), with 4 mm dots at the calibration's 24
    /// points, listed in the calibration's order (plate A first, then by y, then by x), so dot
    /// `i` here is world point `i` there.
    pub fn report_default() -> Self {
        let mm = 1e-3;
        let spec = crate::engine::calibration::TwoPlaneTarget::report_default();
        let dots = spec
            .points_mm()
            .iter()
            .map(|p| TargetDot {
                plate: usize::from(p.z != spec.plane_a_z_mm),
                xy_m: [p.x * mm, p.y * mm],
            })
            .collect();
        Self {
            plates: [
                TargetPlate {
                    z_m: spec.plane_a_z_mm * mm,
                    x_range_m: [-45.0 * mm, 0.0],
                    y_range_m: [-20.0 * mm, 20.0 * mm],
                },
                TargetPlate {
                    z_m: spec.plane_b_z_mm * mm,
                    x_range_m: [0.0, 45.0 * mm],
                    y_range_m: [-20.0 * mm, 20.0 * mm],
                },
            ],
            dots,
            dot_diameter_m: spec.dot_diameter_mm * mm,
            plate_albedo: 0.9,
            dot_albedo: 0.08,
        }
    }

    /// The 3-D centre of dot `i` in the target frame (m).
    pub fn dot_center_in_target_m(&self, i: usize) -> Option<[f64; 3]> {
        let d = self.dots.get(i)?;
        Some([d.xy_m[0], d.xy_m[1], self.plates.get(d.plate)?.z_m])
    }

    /// Checks finite numbers, ordered ranges, a positive dot size, albedos in [0, 1] and that
    /// every dot lies wholly on its plate.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |field: &'static str, value: f64| RenderError::BadTarget { field, value };
        for p in &self.plates {
            if !p.z_m.is_finite() {
                return Err(bad("plates.z_m", p.z_m));
            }
            for (field, r) in [
                ("plates.x_range_m", p.x_range_m),
                ("plates.y_range_m", p.y_range_m),
            ] {
                if !(r[0].is_finite() && r[1].is_finite()) {
                    return Err(bad(field, if r[0].is_finite() { r[1] } else { r[0] }));
                }
                if r[1] <= r[0] {
                    return Err(bad(field, r[1] - r[0]));
                }
            }
        }
        if !(self.dot_diameter_m.is_finite() && self.dot_diameter_m > 0.0) {
            return Err(bad("dot_diameter_m", self.dot_diameter_m));
        }
        for (field, value) in [
            ("plate_albedo", self.plate_albedo),
            ("dot_albedo", self.dot_albedo),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(bad(field, value));
            }
        }
        let r = 0.5 * self.dot_diameter_m;
        // Dots on one plate at least 2 mm apart edge to edge, so a pixel belongs to one dot.
        for (i, a) in self.dots.iter().enumerate() {
            for b in &self.dots[..i] {
                let dist = (a.xy_m[0] - b.xy_m[0]).hypot(a.xy_m[1] - b.xy_m[1]);
                if a.plate == b.plate && dist < self.dot_diameter_m + 2e-3 {
                    return Err(bad(
                        "dots.xy_m (closer than 2 mm edge to edge; distance m)",
                        dist,
                    ));
                }
            }
        }
        for d in &self.dots {
            let Some(p) = self.plates.get(d.plate) else {
                return Err(bad("dots.plate", d.plate as f64));
            };
            for (k, (field, range)) in
                [("dots.xy_m[0]", p.x_range_m), ("dots.xy_m[1]", p.y_range_m)]
                    .into_iter()
                    .enumerate()
            {
                let v = d.xy_m[k];
                if !(v.is_finite() && v - r >= range[0] && v + r <= range[1]) {
                    return Err(bad(field, v));
                }
            }
        }
        Ok(())
    }
}
