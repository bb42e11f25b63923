//! The edges of the calibration area for the CLI: `tubedock calibrate --points FILE.json
//! [--fixed-center] [--json]` and `tubedock bench calibration --trials N --noise-px S --seed K`.
//! Not engine code: it parses JSON text and builds JSON values; it prints nothing and reads no
//! file (the caller passes the file's text).
//!
//! Units as in the issue's formats: mm for the world and the sensor, px for the image.

use nalgebra::{Point2, Point3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use serde_json::{Value, json};

use crate::engine::calibration::{
    CalibrationInput, CalibrationOptions, CalibrationPoint, TwoPlaneTarget, calibrate,
};
use crate::sim::synth::calibration::{draw_synthetic_camera, synthesize_scene};

/// The issue's input format.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PointsFile {
    image_size: [u32; 2],
    center_px: [f64; 2],
    pixel_size_mm: [f64; 2],
    points: Vec<PointEntry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PointEntry {
    world_mm: [f64; 3],
    image_px: [f64; 2],
}

/// Runs `tubedock calibrate`: parses the points file (the issue's format), calibrates, and
/// returns the issue's output JSON. Errors name the problem (malformed JSON with its line and
/// column, too few points, collinear points, a coplanar target parallel to the image plane,
/// non-finite values, non-convergence).
pub fn run_calibrate(points_json: &str, fixed_center: bool) -> Result<Value, String> {
    let file: PointsFile =
        serde_json::from_str(points_json).map_err(|e| format!("malformed points file: {e}"))?;
    let input = CalibrationInput {
        image_size: file.image_size,
        center_px: file.center_px,
        pixel_size_mm: file.pixel_size_mm,
        points: file
            .points
            .iter()
            .map(|p| CalibrationPoint {
                world_mm: Point3::from(p.world_mm),
                image_px: Point2::from(p.image_px),
            })
            .collect(),
        held_out: Vec::new(),
    };
    let options = CalibrationOptions {
        fixed_center,
        ..CalibrationOptions::default()
    };
    let cal = calibrate(&input, &options).map_err(|e| format!("calibration failed: {e}"))?;
    let k = cal.intrinsics;
    Ok(json!({
        "model": "tsai",
        "f_mm": k.f_mm,
        "kappa1": k.kappa1,
        "kappa2": k.kappa2,
        "sx": k.sx,
        "center_px": k.center_px,
        "pixel_size_mm": k.pixel_size_mm,
        "R": cal.rotation,
        "T_mm": cal.t_mm,
        "rms_px": cal.residuals.rms_px,
        "object_err_mm": {
            "mean": cal.residuals.object_err_mm.mean,
            "max": cal.residuals.object_err_mm.max,
        },
        "iterations": cal.iterations,
    }))
}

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
/// by [`draw_synthetic_camera`] with tilts up to 6°, pixel noise σ = `noise_px`), each
/// calibrated with the default options (centre refined when supported). Returns the issue's
/// JSON plus `noise_floor_heldout_mm_mean` — the held-out points' object-space error when
/// their noisy pixels are back-projected through the TRUE camera — and, only if some trial's
/// calibration failed, `failures` (the means are then over the successful trials).
///
/// `rms_px_mean`: mean over trials of the fit's RMS reprojection error; `f_rel_err_mean`: mean
/// of |f̂ − f|/f; `object_err_mm_mean`: mean over trials of the fit points' mean object-space
/// error; `object_err_mm_p95`: 95th percentile of all fit points' object-space errors;
/// `heldout_err_mm_mean`: mean over all held-out points of all trials.
pub fn bench_calibration(trials: usize, noise_px: f64, seed: u64) -> Value {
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
    let mut out = json!({
        "trials": trials,
        "noise_px": noise_px,
        "rms_px_mean": mean(&rms),
        "f_rel_err_mean": mean(&f_rel),
        "object_err_mm_mean": mean(&obj_means),
        "object_err_mm_p95": percentile(&obj_all, 0.95),
        "heldout_err_mm_mean": mean(&held_all),
        "noise_floor_heldout_mm_mean": mean(&floor_all),
    });
    if failures > 0 {
        out["failures"] = json!(failures);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene_json(
        seed: u64,
        noise_px: f64,
    ) -> (String, crate::sim::synth::calibration::SyntheticCamera) {
        let target = TwoPlaneTarget::report_default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
        let scene = synthesize_scene(&cam, &target.points_mm(), &[], noise_px, &mut rng);
        let points: Vec<Value> = scene
            .input
            .points
            .iter()
            .map(|p| {
                json!({"world_mm": [p.world_mm.x, p.world_mm.y, p.world_mm.z],
                       "image_px": [p.image_px.x, p.image_px.y]})
            })
            .collect();
        let doc = json!({
            "image_size": scene.input.image_size,
            "center_px": scene.input.center_px,
            "pixel_size_mm": scene.input.pixel_size_mm,
            "points": points,
        });
        (doc.to_string(), cam)
    }

    #[test]
    fn calibrate_returns_the_issue_json() {
        let (text, cam) = scene_json(5, 0.0);
        let out = run_calibrate(&text, false).unwrap();
        let mut keys: Vec<&str> = out
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "R",
                "T_mm",
                "center_px",
                "f_mm",
                "iterations",
                "kappa1",
                "kappa2",
                "model",
                "object_err_mm",
                "pixel_size_mm",
                "rms_px",
                "sx"
            ]
        );
        assert_eq!(out["model"], "tsai");
        let f = out["f_mm"].as_f64().unwrap();
        assert!((f - cam.truth.intrinsics.f_mm).abs() < 1e-6 * f);
        assert_eq!(out["R"].as_array().unwrap().len(), 3);
        assert!(out["object_err_mm"]["max"].as_f64().unwrap() < 1e-8);
        assert!(out["iterations"].as_u64().unwrap() > 0);

        let fixed = run_calibrate(&text, true).unwrap();
        assert_eq!(fixed["center_px"], json!(cam.given_center_px));
    }

    #[test]
    fn calibrate_names_what_is_wrong() {
        let err = run_calibrate("{\"image_size\":[640,480]", false).unwrap_err();
        assert!(err.contains("malformed"), "{err}");
        let err = run_calibrate(
            r#"{"image_size":[640,480],"center_px":[320.0,240.0],"pixel_size_mm":[0.0074,0.0074],"pionts":[]}"#,
            false,
        )
        .unwrap_err();
        assert!(err.contains("pionts"), "{err}");
        // JSON has no NaN; an overflowing number is refused by the parser.
        let (text, _) = scene_json(5, 0.0);
        let bad = text.replacen("\"image_px\":[", "\"image_px\":[1e999,", 1);
        assert!(run_calibrate(&bad, false).is_err());
        // Too few points.
        let v: Value = serde_json::from_str(&text).unwrap();
        let mut few = v.clone();
        let pts = v["points"].as_array().unwrap();
        few["points"] = json!(
            [0usize, 1, 5, 13, 18]
                .iter()
                .map(|&i| pts[i].clone())
                .collect::<Vec<_>>()
        );
        let err = run_calibrate(&few.to_string(), false).unwrap_err();
        assert!(
            err.contains("non-coplanar calibration needs at least 7 points, got 5"),
            "{err}"
        );
    }

    #[test]
    fn bench_returns_the_issue_json_plus_the_floor() {
        let out = bench_calibration(4, 0.25, 3);
        let mut keys: Vec<&str> = out
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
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
        let held = out["heldout_err_mm_mean"].as_f64().unwrap();
        let floor = out["noise_floor_heldout_mm_mean"].as_f64().unwrap();
        assert!(held > 0.0 && floor > 0.0 && held < 2.0 * floor, "{out}");
        // Same seed, same figures.
        assert_eq!(out, bench_calibration(4, 0.25, 3));
    }
}
