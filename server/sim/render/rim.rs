//! Precomputed rim tables: a hole's frayed rim radius sampled over angle, so rendering a rim
//! pixel costs one `atan2` and a linear interpolation instead of a sum of cosines.
//!
//! Angles are in the tubesheet frame (rad, from +x toward +y about the hole's drilled centre);
//! radii in metres. The table stores deviations from the drilled radius as `f32` (resolution
//! far below a nanometre at these magnitudes) to keep thousands of holes cheap: 4 KiB each.

use std::f64::consts::TAU;

use super::scene::Fray;

/// Samples per rim table.
pub const RIM_SAMPLES: usize = 1024;

/// A hole's rim radius over angle.
#[derive(Debug, Clone)]
pub struct RimTable {
    base_radius_m: f64,
    deviation_m: Vec<f32>,
    min_radius_m: f64,
    max_radius_m: f64,
    mean_radius_m: f64,
}

impl RimTable {
    /// Samples `base_radius_m + fray(θ)` at `RIM_SAMPLES` angles and adjusts the first angular
    /// harmonic of the samples (the notches have one; products of harmonics add more) so the
    /// region inside the frayed rim has its area centroid at the drilled centre.
    pub fn new(base_radius_m: f64, fray: &Fray) -> Self {
        let n = RIM_SAMPLES;
        let mut dev: Vec<f64> = (0..n)
            .map(|i| fray.deviation_m(TAU * i as f64 / n as f64))
            .collect();
        let (mut a1, mut b1) = (0.0, 0.0);
        for (i, d) in dev.iter().enumerate() {
            let th = TAU * i as f64 / n as f64;
            a1 += d * th.cos();
            b1 += d * th.sin();
        }
        a1 *= 2.0 / n as f64;
        b1 *= 2.0 / n as f64;
        for (i, d) in dev.iter_mut().enumerate() {
            let th = TAU * i as f64 / n as f64;
            *d -= a1 * th.cos() + b1 * th.sin();
        }
        // Products of harmonics of neighbouring orders (and the notches' squares) still move
        // the exact centroid (1/A)·∮ r³/3·(cos θ, sin θ) dθ by ~1 µm: cancel it with a first
        // harmonic found by Newton (∂/∂a1 of ∮ r³/3·cos θ is ∮ r² cos² θ ≈ π r0²).
        for _ in 0..3 {
            let (mut mx, mut my) = (0.0, 0.0);
            for (i, d) in dev.iter().enumerate() {
                let th = TAU * i as f64 / n as f64;
                let r3 = (base_radius_m + d).powi(3) / 3.0;
                mx += r3 * th.cos();
                my += r3 * th.sin();
            }
            let scale = TAU / n as f64 / (std::f64::consts::PI * base_radius_m * base_radius_m);
            let (a1, b1) = (mx * scale, my * scale);
            for (i, d) in dev.iter_mut().enumerate() {
                let th = TAU * i as f64 / n as f64;
                *d -= a1 * th.cos() + b1 * th.sin();
            }
        }
        let deviation_m: Vec<f32> = dev.iter().map(|&d| d as f32).collect();
        let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for &d in &deviation_m {
            let d = f64::from(d);
            lo = lo.min(d);
            hi = hi.max(d);
            sum += d;
        }
        Self {
            base_radius_m,
            deviation_m,
            min_radius_m: base_radius_m + lo,
            max_radius_m: base_radius_m + hi,
            mean_radius_m: base_radius_m + sum / n as f64,
        }
    }

    /// Smallest rim radius (m).
    pub fn min_radius_m(&self) -> f64 {
        self.min_radius_m
    }

    /// Largest rim radius (m).
    pub fn max_radius_m(&self) -> f64 {
        self.max_radius_m
    }

    /// Mean rim radius over angle (m).
    pub fn mean_radius_m(&self) -> f64 {
        self.mean_radius_m
    }

    /// Rim radius (m) and its derivative `dr/dθ` (m/rad) at angle `theta_rad` (any value;
    /// wrapped), by linear interpolation between samples.
    pub fn radius_and_slope(&self, theta_rad: f64) -> (f64, f64) {
        let n = RIM_SAMPLES;
        let f = (theta_rad / TAU).rem_euclid(1.0) * n as f64;
        // rem_euclid may return exactly 1.0 for tiny negative inputs: clamp the index.
        let i = (f.floor() as usize).min(n - 1);
        let frac = f - i as f64;
        let a = f64::from(self.deviation_m[i]);
        let b = f64::from(self.deviation_m[(i + 1) % n]);
        (
            self.base_radius_m + a + frac * (b - a),
            (b - a) * n as f64 / TAU,
        )
    }

    /// Rim radius (m) at angle `theta_rad`.
    pub fn radius_m(&self, theta_rad: f64) -> f64 {
        self.radius_and_slope(theta_rad).0
    }
}

#[cfg(test)]
mod tests {
    use super::super::scene::{Fray, RimHarmonic, RimNotch};
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn round_rim_is_constant() {
        let t = RimTable::new(9.525e-3, &Fray::none());
        for k in 0..100 {
            assert_abs_diff_eq!(t.radius_m(k as f64 * 0.37 - 5.0), 9.525e-3, epsilon = 1e-12);
        }
        assert_abs_diff_eq!(t.min_radius_m(), t.max_radius_m(), epsilon = 1e-15);
    }

    #[test]
    fn harmonics_interpolate_to_their_formula() {
        let fray = Fray {
            harmonics: vec![RimHarmonic {
                order: 5,
                amplitude_m: 0.2e-3,
                phase_rad: 0.3,
            }],
            notches: vec![],
        };
        let t = RimTable::new(9.525e-3, &fray);
        for k in 0..200 {
            let th = k as f64 * 0.0314159 - 3.0;
            let exact = 9.525e-3 + fray.deviation_m(th);
            // Linear interpolation error of a 5th harmonic at 1024 samples: A·(5·Δθ)²/8 = 24 nm.
            assert_abs_diff_eq!(t.radius_m(th), exact, epsilon = 2.5e-8);
            let (_, slope) = t.radius_and_slope(th);
            let exact_slope = -0.2e-3 * 5.0 * (5.0 * th + 0.3).sin();
            assert_abs_diff_eq!(slope, exact_slope, epsilon = 0.2e-3 * 5.0 * 0.04);
        }
    }

    #[test]
    fn rim_centroid_is_the_drilled_centre() {
        // Notches carry a first harmonic; the table removes it. Centroid of the region
        // r ≤ r(θ): (1/A)·∮ r³/3 (cos θ, sin θ) dθ with A = ∮ r²/2 dθ.
        for seed in 0..20u64 {
            let mut fray = Fray::random(seed);
            fray.notches.push(RimNotch {
                angle_rad: 1.0,
                half_width_rad: 0.03,
                depth_m: 0.5e-3,
            });
            let t = RimTable::new(9.525e-3, &fray);
            let m = 20000;
            let (mut area, mut cx, mut cy) = (0.0, 0.0, 0.0);
            for i in 0..m {
                let th = TAU * (i as f64 + 0.5) / m as f64;
                let r = t.radius_m(th);
                area += r * r / 2.0;
                cx += r.powi(3) / 3.0 * th.cos();
                cy += r.powi(3) / 3.0 * th.sin();
            }
            // Residue: the table's linear interpolation against its samples (~10 nm scale).
            assert!((cx / area).abs() < 2e-8, "seed {seed}: cx {}", cx / area);
            assert!((cy / area).abs() < 2e-8, "seed {seed}: cy {}", cy / area);
            // Without the correction the notch alone would shift it by ~3 µm: check we did
            // remove something when a notch is present.
            let raw_shift: f64 = (0..m)
                .map(|i| {
                    let th = TAU * (i as f64 + 0.5) / m as f64;
                    fray.deviation_m(th) * th.cos()
                })
                .sum::<f64>()
                .abs();
            assert!(raw_shift > 0.0);
        }
    }

    #[test]
    fn random_fray_has_the_stated_size() {
        for seed in 0..50u64 {
            let f = Fray::random(seed);
            let total: f64 = f.harmonics.iter().map(|h| h.amplitude_m).sum();
            assert!((0.1e-3..0.3e-3).contains(&total), "seed {seed}: {total}");
            assert!(f.harmonics.iter().all(|h| h.order >= 3));
            assert!(f.notches.len() <= 3);
        }
        assert_ne!(Fray::random(1), Fray::random(2));
        assert_eq!(Fray::random(7), Fray::random(7));
    }
}
