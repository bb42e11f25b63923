//! CLI-side functions of the vision area (not engine: file decoding, timing): the
//! `detect-holes` subcommand's per-image JSON line and the `bench vision` figures on the
//! seeded synthetic generator ([`crate::sim::synth::vision`]). Nothing here prints.

use std::time::Instant;

use nalgebra::Point2;
use serde_json::{Value, json};

use crate::engine::vision::{
    GrayImage, HoleStatus, ImageDetectParams, PlaneDetectParams, Polarity, Workspace,
    detect_holes_image, detect_holes_image_with, detect_holes_plane_with,
};
use crate::sim::synth::vision::{SynthKind, SynthOptions, SynthView, Visibility, render_view};

fn round_to(v: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (v * s).round() / s
}

/// Detects holes in one PNG/JPEG file (8-bit grey or RGB; colour is converted to luma) in
/// image mode and returns the `detect-holes --json` line: `{"image","width","height","holes":
/// [{"x","y","r","score","partial"}],"ms"}` with pixels (0,0) at the centre of the top-left
/// pixel and `ms` the detection time without decoding. Only open holes are listed (plugged
/// and sleeved holes are not hole centres). Errors name the file and the reason.
pub fn detect_holes_file(
    path: &str,
    min_r: Option<f64>,
    max_r: Option<f64>,
    polarity_bright: bool,
) -> Result<Value, String> {
    let img = image::ImageReader::open(path)
        .map_err(|e| format!("{path}: cannot open: {e}"))?
        .with_guessed_format()
        .map_err(|e| format!("{path}: cannot read: {e}"))?
        .decode()
        .map_err(|e| format!("{path}: not a decodable PNG/JPEG image: {e}"))?;
    let grey = img.to_luma8();
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    let mut params = ImageDetectParams::default();
    if let Some(r) = min_r {
        params.radius_min_px = r;
    }
    if let Some(r) = max_r {
        params.radius_max_px = r;
    }
    if min_r.is_some() != max_r.is_some() {
        // Keep a one-sided range sensible: the other end follows at a factor of two.
        if let Some(r) = min_r
            && params.radius_max_px <= r
        {
            params.radius_max_px = 2.0 * r;
        }
        if let Some(r) = max_r
            && params.radius_min_px >= r
        {
            params.radius_min_px = 0.5 * r;
        }
    }
    params.search.polarity = if polarity_bright {
        Polarity::BrightHoles
    } else {
        Polarity::DarkHoles
    };
    let raw = grey.as_raw();
    let t0 = Instant::now();
    let gray = GrayImage::new(w, h, raw).map_err(|e| format!("{path}: {e}"))?;
    let holes = detect_holes_image(&gray, &params).map_err(|e| format!("{path}: {e}"))?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let list: Vec<Value> = holes
        .iter()
        .filter(|h| h.status == HoleStatus::Open)
        .map(|h| {
            json!({
                "x": round_to(h.centre_px.x, 3),
                "y": round_to(h.centre_px.y, 3),
                "r": round_to(h.radius_px, 2),
                "score": round_to(h.score, 3),
                "partial": h.partial,
            })
        })
        .collect();
    Ok(json!({
        "image": path,
        "width": w,
        "height": h,
        "holes": list,
        "ms": round_to(ms, 3),
    }))
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

fn num(v: f64, digits: i32) -> Value {
    if v.is_finite() {
        json!(round_to(v, digits))
    } else {
        Value::Null
    }
}

/// Per-set tallies.
#[derive(Default)]
struct Tally {
    holes: usize,
    detected: usize,
    false_positives: usize,
    not_open_truth: usize,
    not_open_flagged: usize,
    partial_reported: usize,
    errors: Vec<f64>,
    errors_vs_image_circle: Vec<f64>,
    bias: Vec<f64>,
    ms: Vec<f64>,
    nees: Vec<f64>,
}

/// Scores detections (centres in the truth's frame) against a view. `truth_centre` maps a
/// true hole to the frame of the detections (pixels or plane metres); `gate` is the match
/// radius in that frame.
fn score_view(
    view: &SynthView,
    found: &[(Point2<f64>, HoleStatus, bool, nalgebra::Matrix2<f64>)],
    truth_centre: &dyn Fn(&crate::sim::synth::vision::SynthHole) -> Option<Point2<f64>>,
    gate: f64,
    tally: &mut Tally,
    errors_to: &mut dyn FnMut(f64, &crate::sim::synth::vision::SynthHole, Point2<f64>),
) {
    let mut used = vec![false; found.len()];
    for hole in &view.holes {
        let vis = view.visibility(hole);
        let Some(tc) = truth_centre(hole) else {
            continue;
        };
        let nearest = found
            .iter()
            .enumerate()
            .filter(|(_, f)| (f.0 - tc).norm() < gate)
            .min_by(|a, b| (a.1.0 - tc).norm().total_cmp(&(b.1.0 - tc).norm()));
        if let Some((i, _)) = nearest {
            used[i] = true;
        }
        match (hole.kind, vis) {
            (SynthKind::Open, Visibility::Full) => {
                tally.holes += 1;
                if let Some((_, f)) = nearest
                    && f.1 == HoleStatus::Open
                {
                    tally.detected += 1;
                    let e = f.0 - tc;
                    tally.errors.push(e.norm());
                    if let Some(inv) = f.3.try_inverse() {
                        tally.nees.push((e.transpose() * inv * e)[0]);
                    }
                    errors_to(e.norm(), hole, f.0);
                }
            }
            (SynthKind::Open, _) => {
                if let Some((_, f)) = nearest
                    && f.2
                {
                    tally.partial_reported += 1;
                }
            }
            (_, Visibility::Full) => {
                tally.not_open_truth += 1;
                match nearest {
                    Some((_, f)) if f.1 == HoleStatus::Open => tally.false_positives += 1,
                    Some(_) => tally.not_open_flagged += 1,
                    None => {}
                }
            }
            (_, _) => {
                if let Some((_, f)) = nearest
                    && f.1 == HoleStatus::Open
                {
                    tally.false_positives += 1;
                }
            }
        }
    }
    for (i, f) in found.iter().enumerate() {
        if !used[i] && f.1 == HoleStatus::Open {
            tally.false_positives += 1;
        }
    }
}

/// Renders `2·images` synthetic views and reports detection counts, accuracy and speed.
/// `holes`, `detected`, `false_positives`, `center_err_px_*`, `ms_*`: image mode on `images`
/// views (seeds `seed…`) from a pinhole camera tilted ≤ 0.5°, errors against the projected
/// true centre (the residual perspective bias there is `projection_bias_px_p95`).
/// `plane_*`: plane mode on `images` scenario views (seeds `seed + 1 000 000…`: nominal lens
/// distortion, tilt ≤ 5°), errors against the true centre on the plane. `tilt5_*`: image
/// mode on those scenario views, with the projection bias (perspective + distortion) of the
/// best image circle and the detector's error against that circle. A fully visible open hole
/// counts as detected when an open detection lies within 30 px / 4 mm; an open detection
/// of a plugged or sleeved hole, or of nothing, is a false positive. Times are wall-clock
/// milliseconds of one detection with a reused [`Workspace`] (rendering excluded).
pub fn bench_vision_synthetic(images: usize, seed: u64) -> Value {
    let scenario = SynthOptions::default();
    // Image-mode accuracy views: a pinhole camera (κ = 0) tilted at most 0.5°, where the
    // image of a hole is a circle to within ~0.02 px. With the nominal lens distortion the
    // best image circle of a hole sits up to ~0.5 px from the projected centre (reported
    // on the scenario views as `tilt5_projection_bias_px_p95`).
    let mut small_tilt = SynthOptions {
        tilt_max_rad: 0.5f64.to_radians(),
        ..scenario
    };
    small_tilt.camera.kappa1 = 0.0;
    small_tilt.camera.kappa2 = 0.0;
    let iparams = ImageDetectParams::default();
    let pparams = PlaneDetectParams::default();
    let mut img_t = Tally::default();
    let mut plane_t = Tally::default();
    let mut img_wide_t = Tally::default();
    let mut ws = Workspace::default();
    for i in 0..images {
        // Image mode on small-tilt views.
        let view = render_view(&small_tilt, seed.wrapping_add(i as u64));
        let Ok(gray) = GrayImage::new(view.width, view.height, &view.pixels) else {
            continue;
        };
        let t0 = Instant::now();
        let holes = detect_holes_image_with(&mut ws, &gray, &iparams).unwrap_or_default();
        img_t.ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let found: Vec<_> = holes
            .iter()
            .map(|h| (h.centre_px, h.status, h.partial, h.centre_cov_px2))
            .collect();
        let mut evs = Vec::new();
        let mut bias = Vec::new();
        score_view(
            &view,
            &found,
            &|h| view.projected_centre_px(h),
            30.0,
            &mut img_t,
            &mut |_, h, f| {
                if let (Some(ic), Some(pc)) =
                    (view.image_circle_centre_px(h), view.projected_centre_px(h))
                {
                    evs.push((f - ic).norm());
                    bias.push((ic - pc).norm());
                }
            },
        );
        img_t.errors_vs_image_circle.extend(evs);
        img_t.bias.extend(bias);

        // Plane mode (and image mode for counts) on scenario views.
        let view = render_view(&scenario, seed.wrapping_add(1_000_000 + i as u64));
        let Ok(gray) = GrayImage::new(view.width, view.height, &view.pixels) else {
            continue;
        };
        let t0 = Instant::now();
        let holes = detect_holes_plane_with(
            &mut ws,
            &gray,
            &view.camera,
            &view.plane_from_camera,
            &pparams,
        )
        .unwrap_or_default();
        plane_t.ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let found: Vec<_> = holes
            .iter()
            .map(|h| (h.centre_in_plane_m, h.status, h.partial, h.centre_cov_m2))
            .collect();
        score_view(
            &view,
            &found,
            &|h| Some(h.centre_in_plane_m),
            0.004,
            &mut plane_t,
            &mut |_, _, _| {},
        );
        let holes = detect_holes_image_with(&mut ws, &gray, &iparams).unwrap_or_default();
        let found: Vec<_> = holes
            .iter()
            .map(|h| (h.centre_px, h.status, h.partial, h.centre_cov_px2))
            .collect();
        let (mut bias, mut evs) = (Vec::new(), Vec::new());
        score_view(
            &view,
            &found,
            &|h| view.projected_centre_px(h),
            30.0,
            &mut img_wide_t,
            &mut |_, h, f| {
                if let (Some(ic), Some(pc)) =
                    (view.image_circle_centre_px(h), view.projected_centre_px(h))
                {
                    bias.push((ic - pc).norm());
                    evs.push((f - ic).norm());
                }
            },
        );
        img_wide_t.bias.extend(bias);
        img_wide_t.errors_vs_image_circle.extend(evs);
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let plane_mm: Vec<f64> = plane_t.errors.iter().map(|e| e * 1e3).collect();
    json!({
        "images": images,
        "seed": seed,
        "holes": img_t.holes,
        "detected": img_t.detected,
        "false_positives": img_t.false_positives,
        "center_err_px_mean": num(mean(&img_t.errors), 4),
        "center_err_px_p95": num(percentile(&mut img_t.errors.clone(), 95.0), 4),
        "center_err_px_max": num(percentile(&mut img_t.errors.clone(), 100.0), 4),
        "center_err_vs_image_circle_px_p95": num(percentile(&mut img_t.errors_vs_image_circle.clone(), 95.0), 4),
        "projection_bias_px_p95": num(percentile(&mut img_t.bias.clone(), 95.0), 4),
        "image_mode_views": "pinhole, tilt <= 0.5 deg",
        "image_nees_mean": num(mean(&img_t.nees), 3),
        "not_open_truth": img_t.not_open_truth,
        "not_open_flagged": img_t.not_open_flagged,
        "partial_reported": img_t.partial_reported,
        "ms_median": num(percentile(&mut img_t.ms.clone(), 50.0), 3),
        "ms_p95": num(percentile(&mut img_t.ms.clone(), 95.0), 3),
        "ms_min": num(percentile(&mut img_t.ms.clone(), 0.0), 3),
        "plane_holes": plane_t.holes,
        "plane_detected": plane_t.detected,
        "plane_false_positives": plane_t.false_positives,
        "plane_err_mm_mean": num(mean(&plane_mm), 5),
        "plane_err_mm_p95": num(percentile(&mut plane_mm.clone(), 95.0), 5),
        "plane_err_mm_max": num(percentile(&mut plane_mm.clone(), 100.0), 5),
        "plane_nees_mean": num(mean(&plane_t.nees), 3),
        "plane_not_open_truth": plane_t.not_open_truth,
        "plane_not_open_flagged": plane_t.not_open_flagged,
        "plane_ms_median": num(percentile(&mut plane_t.ms.clone(), 50.0), 3),
        "tilt5_image_holes": img_wide_t.holes,
        "tilt5_image_detected": img_wide_t.detected,
        "tilt5_image_false_positives": img_wide_t.false_positives,
        "tilt5_center_err_px_p95": num(percentile(&mut img_wide_t.errors.clone(), 95.0), 4),
        "tilt5_projection_bias_px_p95": num(percentile(&mut img_wide_t.bias.clone(), 95.0), 4),
        "tilt5_center_err_vs_image_circle_px_p95": num(percentile(&mut img_wide_t.errors_vs_image_circle.clone(), 95.0), 4),
    })
}

/// Times one 640×480 detection (the criterion-style figure): renders one scenario view
/// (seed `seed`) and runs image mode and plane mode `iterations` times each with a reused
/// [`Workspace`]; returns min and median wall-clock milliseconds and the hole count.
pub fn bench_vision_single(iterations: usize, seed: u64) -> Value {
    let view = render_view(&SynthOptions::default(), seed);
    let Ok(gray) = GrayImage::new(view.width, view.height, &view.pixels) else {
        return json!({"error": "synthetic image invalid"});
    };
    let mut ws = Workspace::default();
    let iparams = ImageDetectParams::default();
    let pparams = PlaneDetectParams::default();
    let n = iterations.max(1);
    let (mut ti, mut tp) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut holes_i, mut holes_p) = (0, 0);
    for _ in 0..n {
        let t0 = Instant::now();
        holes_i = detect_holes_image_with(&mut ws, &gray, &iparams).map_or(0, |h| h.len());
        ti.push(t0.elapsed().as_secs_f64() * 1e3);
        let t0 = Instant::now();
        holes_p = detect_holes_plane_with(
            &mut ws,
            &gray,
            &view.camera,
            &view.plane_from_camera,
            &pparams,
        )
        .map_or(0, |h| h.len());
        tp.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    json!({
        "width": view.width,
        "height": view.height,
        "iterations": n,
        "image_holes": holes_i,
        "image_ms_min": num(percentile(&mut ti.clone(), 0.0), 3),
        "image_ms_median": num(percentile(&mut ti, 50.0), 3),
        "plane_holes": holes_p,
        "plane_ms_min": num(percentile(&mut tp.clone(), 0.0), 3),
        "plane_ms_median": num(percentile(&mut tp, 50.0), 3),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detect_holes_file_writes_the_issue_format_and_refuses_non_images() {
        let view = render_view(&SynthOptions::default(), 1_000_003);
        let dir = std::env::temp_dir().join(format!("vision_cli_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // RGB PNG: the CLI converts to grey.
        let rgb: Vec<u8> = view.pixels.iter().flat_map(|&g| [g, g, g]).collect();
        let path = dir.join("view.png");
        image::RgbImage::from_raw(view.width as u32, view.height as u32, rgb)
            .unwrap()
            .save(&path)
            .unwrap();
        let p = path.to_str().unwrap();
        let v = detect_holes_file(p, None, None, false).unwrap();
        assert_eq!(v["image"], p);
        assert_eq!(v["width"], 640);
        assert_eq!(v["height"], 480);
        assert!(v["ms"].as_f64().unwrap() >= 0.0);
        let holes = v["holes"].as_array().unwrap();
        let gray = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
        let open = detect_holes_image(&gray, &ImageDetectParams::default())
            .unwrap()
            .into_iter()
            .filter(|h| h.status == HoleStatus::Open)
            .count();
        assert_eq!(holes.len(), open);
        for h in holes {
            for k in ["x", "y", "r", "score", "partial"] {
                assert!(h.get(k).is_some(), "{h}");
            }
        }
        // Not an image, missing file, bad radius range: errors naming the file.
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        let e = detect_holes_file(junk.to_str().unwrap(), None, None, false).unwrap_err();
        assert!(e.contains("junk.png"), "{e}");
        assert!(detect_holes_file("/nonexistent/x.png", None, None, false).is_err());
        assert!(detect_holes_file(p, Some(f64::NAN), None, false).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
