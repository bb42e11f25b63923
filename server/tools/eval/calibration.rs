//! `tubedock bench calibration --trials N --noise-px S --seed K`: Tsai's calibration judged
//! on seeded synthetic two-plane targets at about 6 in, whose true camera is known
//! ([`crate::sim::synth::calibration::draw_synthetic_camera`]). Units: mm for the world, px for
//! the image. No timings: every figure is the same for the same seed.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::engine::calibration::{CalibrationOptions, TwoPlaneTarget, calibrate};
use crate::sim::synth::calibration::{draw_synthetic_camera, synthesize_scene};
use crate::tools::Report;

/// `tubedock bench calibration`'s document (the issue's fields plus the noise floor).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationBench {
    pub trials: usize,
    pub noise_px: f64,
    /// Mean over trials of the fit's RMS reprojection error, px.
    pub rms_px_mean: f64,
    /// Mean of |f̂ − f|/f.
    pub f_rel_err_mean: f64,
    /// Mean over trials of the fit points' mean object-space error, mm.
    pub object_err_mm_mean: f64,
    /// 95th percentile of all fit points' object-space errors, mm.
    pub object_err_mm_p95: f64,
    /// Mean over all held-out points of all trials, mm.
    pub heldout_err_mm_mean: f64,
    /// The held-out points' object-space error when their noisy pixels are back-projected
    /// through the TRUE camera, mm: what no calibration can beat.
    pub noise_floor_heldout_mm_mean: f64,
    /// Trials whose calibration failed (only when some did; the means are then over the
    /// successful trials).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failures: Option<usize>,
}

impl Report for CalibrationBench {}

/// Linear-interpolated percentile of sorted values (`q` in [0, 1]).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn mean(values: &[f64]) -> f64 {
    if values.is_empty() {
        0.0
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    }
}

/// Runs `tubedock bench calibration`: `trials` seeded synthetic two-plane scenes (camera drawn
/// by [`draw_synthetic_camera`] with tilts up to 6°, pixel noise σ = `noise_px`; a negative
/// or non-finite σ counts as 0), each calibrated with the default options (centre refined
/// when supported). Zero trials give zero means.
pub fn bench_calibration(trials: usize, noise_px: f64, seed: u64) -> CalibrationBench {
    let target = TwoPlaneTarget::report_default();
    let dots = target.points_mm();
    let held = target.held_out_points_mm();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = if noise_px.is_finite() {
        noise_px.max(0.0)
    } else {
        0.0
    };
    let (mut rms, mut f_rel, mut obj_means, mut obj_all, mut held_all, mut floor_all) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut failures = 0usize;
    for _ in 0..trials {
        let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
        let scene = synthesize_scene(&cam, &dots, &held, noise, &mut rng);
        match calibrate(&scene.input, &CalibrationOptions::default()) {
            Ok(cal) => {
                rms.push(cal.residuals.rms_px);
                f_rel.push(
                    (cal.intrinsics.f_mm - cam.truth.intrinsics.f_mm).abs()
                        / cam.truth.intrinsics.f_mm,
                );
                obj_means.push(cal.residuals.object_err_mm.mean);
                obj_all.extend(
                    cal.residuals
                        .per_point
                        .iter()
                        .filter_map(|p| p.object_err_mm),
                );
                if let Some(h) = &cal.held_out {
                    held_all.extend(h.per_point.iter().filter_map(|p| p.object_err_mm));
                }
                floor_all.extend(scene.noise_floor_heldout_mm.iter().copied());
            }
            Err(_) => failures += 1,
        }
    }
    obj_all.sort_by(f64::total_cmp);
    CalibrationBench {
        trials,
        noise_px,
        rms_px_mean: mean(&rms),
        f_rel_err_mean: mean(&f_rel),
        object_err_mm_mean: mean(&obj_means),
        object_err_mm_p95: percentile(&obj_all, 0.95),
        heldout_err_mm_mean: mean(&held_all),
        noise_floor_heldout_mm_mean: mean(&floor_all),
        failures: (failures > 0).then_some(failures),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_returns_the_issue_json_plus_the_floor() {
        let out = bench_calibration(4, 0.25, 3);
        let doc = out.document().unwrap();
        assert_eq!(
            crate::tools::keys(&doc),
            [
                "f_rel_err_mean",
                "heldout_err_mm_mean",
                "noise_floor_heldout_mm_mean",
                "noise_px",
                "object_err_mm_mean",
                "object_err_mm_p95",
                "rms_px_mean",
                "trials"
            ]
        );
        let held = out.heldout_err_mm_mean;
        let floor = out.noise_floor_heldout_mm_mean;
        assert!(held > 0.0 && floor > 0.0 && held < 2.0 * floor, "{doc}");
        // Same seed, same figures.
        assert_eq!(out, bench_calibration(4, 0.25, 3));
    }
}
