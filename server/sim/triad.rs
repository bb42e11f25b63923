//! The simulated range triad: three piezo sensors on the plate reading the TRUE face.
//!
//! The piezo model (source report, section 6.1): a 10° beam, 4–24 in span, σ ≈ 0.01 in. A
//! reading is the distance along the beam's axis to the true (bowed) face. When the beam's
//! footprint (the cone's disc on the face) lies more than `gross_overlap` (about 50 %) on open
//! holes the reading is gross: the echo goes up the tube, so the sensor either hears nothing or
//! hears something deep inside the tube. Occasional dropouts give no echo anywhere. Readings
//! beyond the span give no echo.

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::render::HoleStatus as TrueStatus;
use super::world::TrueWorld;
use crate::engine::range::disc_overlap_area_m2;

/// What the simulator did to one beam (kept for judging, never shown to the engine).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BeamTruth {
    /// A good reading of the face.
    Valid,
    /// Footprint on a hole: no echo.
    GrossNoEcho,
    /// Footprint on a hole: an echo from inside the tube.
    GrossThroughHole,
    /// A random dropout.
    Dropout,
    /// The face is out of the sensor's span (or not hit at all).
    OutOfRange,
}

/// One simulated triad reading.
#[derive(Debug, Clone, PartialEq)]
pub struct SimTriadReading {
    /// Range per sensor, m; `None` = no echo.
    pub ranges_m: [Option<f64>; 3],
    /// What really happened per beam.
    pub truth: [BeamTruth; 3],
    /// Fraction of each footprint that lay on open holes.
    pub overlap: [f64; 3],
    /// The true distance along each beam to the face, m (NaN when it does not hit).
    pub true_ranges_m: [f64; 3],
}

/// Where a ray (tubesheet frame) meets the true face: Newton's method on the sag from the flat
/// plane's intersection. `None` when it points away or does not converge.
pub fn intersect_true_face(
    world: &TrueWorld,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
) -> Option<f64> {
    if dir.z <= 1e-9 {
        return None;
    }
    let mut t = -origin.z / dir.z;
    for _ in 0..20 {
        let p = origin + dir * t;
        let (sag, g, _) = world.face.sag_and_gradient(p.x, p.y)?;
        let f = p.z - sag;
        let df = dir.z - g[0] * dir.x - g[1] * dir.y;
        if df.abs() < 1e-12 {
            return None;
        }
        let step = f / df;
        t -= step;
        if step.abs() < 1e-13 {
            return (t > 0.0).then_some(t);
        }
    }
    None
}

/// Reads the triad. `base_from_flange` is the TRUE flange pose (the real arm's), and the
/// sensors sit where the scenario's end effector puts them.
pub fn read_triad(
    world: &TrueWorld,
    base_from_flange: &Isometry3<f64>,
    seed: u64,
) -> SimTriadReading {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = &world.scenario;
    let spec = s.range;
    let ts_from_base = world.base_from_tubesheet.inverse();
    let mut out = SimTriadReading {
        ranges_m: [None; 3],
        truth: [BeamTruth::OutOfRange; 3],
        overlap: [0.0; 3],
        true_ranges_m: [f64::NAN; 3],
    };
    let half_beam_tan = (spec.beam_rad / 2.0).tan();
    for i in 0..3 {
        let base_from_range = base_from_flange * s.end_effector.flange_from_range(i);
        let ts_from_range = ts_from_base * base_from_range;
        let origin = ts_from_range * Point3::origin();
        let dir = ts_from_range * Vector3::z();
        // Draw every random number whatever the branch, so one beam's fate does not shift the
        // next beam's noise.
        let noise: f64 = {
            let u1: f64 = rng.random::<f64>().max(1e-300);
            let u2: f64 = rng.random();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        let dropout = rng.random::<f64>() < spec.dropout_probability;
        let gross_kind: f64 = rng.random();
        let through_depth = rng.random_range(0.02..0.25);
        let Some(t) = intersect_true_face(world, &origin, &dir) else {
            continue;
        };
        out.true_ranges_m[i] = t;
        let hit = origin + dir * t;
        let footprint_r = t * half_beam_tan;
        let mut area = 0.0;
        let pitch = s.grid.spec.pitch_m;
        for id in s
            .grid
            .holes_near(nalgebra::Vector2::new(hit.x, hit.y), footprint_r + pitch)
        {
            if let Some(h) = world.hole(id)
                && h.status == TrueStatus::Open
            {
                let d = ((h.center_xy_m[0] - hit.x).powi(2) + (h.center_xy_m[1] - hit.y).powi(2))
                    .sqrt();
                area += disc_overlap_area_m2(footprint_r, h.radius_m, d);
            }
        }
        let overlap = area / (std::f64::consts::PI * footprint_r * footprint_r);
        out.overlap[i] = overlap;
        let (range, truth) = if dropout {
            (None, BeamTruth::Dropout)
        } else if overlap > spec.gross_overlap {
            if gross_kind < 0.5 {
                (None, BeamTruth::GrossNoEcho)
            } else {
                (Some(t + through_depth), BeamTruth::GrossThroughHole)
            }
        } else {
            (Some(t + noise * spec.sigma_m), BeamTruth::Valid)
        };
        match range {
            Some(r) if r >= spec.min_m && r <= spec.max_m => {
                out.ranges_m[i] = Some(r);
                out.truth[i] = truth;
            }
            Some(_) => out.truth[i] = BeamTruth::OutOfRange,
            None => out.truth[i] = truth,
        }
    }
    out
}
