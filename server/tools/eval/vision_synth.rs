//! `tubedock bench vision --synthetic` and `tubedock bench vision-single`: the hole detector
//! judged on the seeded synthetic generator's views, whose true holes are known
//! ([`crate::sim::synth::vision`]), and timed on one 640×480 view. Counts and errors are
//! the same for the same seed; the `ms_*` fields are wall-clock timings.

use std::time::Instant;

use nalgebra::Point2;
use serde::Serialize;

use crate::engine::vision::{
    GrayImage, HoleStatus, ImageDetectParams, PlaneDetectParams, VisionError, Workspace,
    detect_holes_image_with, detect_holes_plane_with,
};
use crate::sim::synth::vision::{SynthKind, SynthOptions, SynthView, Visibility, render_view};
use crate::tools::Report;
use crate::tools::formats::images::round_to;

/// `tubedock bench vision --synthetic`'s document. Errors and biases are rounded (px to 1e-4,
/// mm to 1e-5, NEES to 1e-3) and `null` when there was nothing to measure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisionSynthBench {
    pub images: usize,
    pub seed: u64,
    /// Image mode on the small-tilt pinhole views: fully visible open holes, found, false.
    pub holes: usize,
    pub detected: usize,
    pub false_positives: usize,
    /// Against the projected true centre, px.
    pub center_err_px_mean: Option<f64>,
    pub center_err_px_p95: Option<f64>,
    pub center_err_px_max: Option<f64>,
    /// Against the centre of the rim's image, px.
    pub center_err_vs_image_circle_px_p95: Option<f64>,
    /// Rim image centre − projected true centre, px.
    pub projection_bias_px_p95: Option<f64>,
    pub image_mode_views: &'static str,
    pub image_nees_mean: Option<f64>,
    /// Fully visible plugged or sleeved holes, and those reported not open.
    pub not_open_truth: usize,
    pub not_open_flagged: usize,
    pub partial_reported: usize,
    /// Timings (wall-clock, ms) of one image-mode detection.
    pub ms_median: Option<f64>,
    pub ms_p95: Option<f64>,
    pub ms_min: Option<f64>,
    /// Plane mode on the scenario views (errors on the plane, mm).
    pub plane_holes: usize,
    pub plane_detected: usize,
    pub plane_false_positives: usize,
    pub plane_err_mm_mean: Option<f64>,
    pub plane_err_mm_p95: Option<f64>,
    pub plane_err_mm_max: Option<f64>,
    pub plane_nees_mean: Option<f64>,
    pub plane_not_open_truth: usize,
    pub plane_not_open_flagged: usize,
    /// Timing (wall-clock, ms) of one plane-mode detection.
    pub plane_ms_median: Option<f64>,
    /// Image mode on the scenario views (tilt ≤ 5°, nominal lens distortion).
    pub tilt5_image_holes: usize,
    pub tilt5_image_detected: usize,
    pub tilt5_image_false_positives: usize,
    pub tilt5_center_err_px_p95: Option<f64>,
    pub tilt5_projection_bias_px_p95: Option<f64>,
    pub tilt5_center_err_vs_image_circle_px_p95: Option<f64>,
}

impl Report for VisionSynthBench {}

/// `tubedock bench vision-single`'s document: hole counts and wall-clock timings (ms, rounded
/// to 0.001) of one view detected `iterations` times in each mode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisionSingleBench {
    pub width: usize,
    pub height: usize,
    pub iterations: usize,
    pub image_holes: usize,
    pub image_ms_min: Option<f64>,
    pub image_ms_median: Option<f64>,
    pub plane_holes: usize,
    pub plane_ms_min: Option<f64>,
    pub plane_ms_median: Option<f64>,
}

impl Report for VisionSingleBench {}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

/// `v` rounded to `digits` decimals; `None` (JSON `null`) when it is not finite.
fn num(v: f64, digits: i32) -> Option<f64> {
    v.is_finite().then(|| round_to(v, digits))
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
pub fn bench_vision_synthetic(images: usize, seed: u64) -> VisionSynthBench {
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
    VisionSynthBench {
        images,
        seed,
        holes: img_t.holes,
        detected: img_t.detected,
        false_positives: img_t.false_positives,
        center_err_px_mean: num(mean(&img_t.errors), 4),
        center_err_px_p95: num(percentile(&mut img_t.errors.clone(), 95.0), 4),
        center_err_px_max: num(percentile(&mut img_t.errors.clone(), 100.0), 4),
        center_err_vs_image_circle_px_p95: num(
            percentile(&mut img_t.errors_vs_image_circle.clone(), 95.0),
            4,
        ),
        projection_bias_px_p95: num(percentile(&mut img_t.bias.clone(), 95.0), 4),
        image_mode_views: "pinhole, tilt <= 0.5 deg",
        image_nees_mean: num(mean(&img_t.nees), 3),
        not_open_truth: img_t.not_open_truth,
        not_open_flagged: img_t.not_open_flagged,
        partial_reported: img_t.partial_reported,
        ms_median: num(percentile(&mut img_t.ms.clone(), 50.0), 3),
        ms_p95: num(percentile(&mut img_t.ms.clone(), 95.0), 3),
        ms_min: num(percentile(&mut img_t.ms.clone(), 0.0), 3),
        plane_holes: plane_t.holes,
        plane_detected: plane_t.detected,
        plane_false_positives: plane_t.false_positives,
        plane_err_mm_mean: num(mean(&plane_mm), 5),
        plane_err_mm_p95: num(percentile(&mut plane_mm.clone(), 95.0), 5),
        plane_err_mm_max: num(percentile(&mut plane_mm.clone(), 100.0), 5),
        plane_nees_mean: num(mean(&plane_t.nees), 3),
        plane_not_open_truth: plane_t.not_open_truth,
        plane_not_open_flagged: plane_t.not_open_flagged,
        plane_ms_median: num(percentile(&mut plane_t.ms.clone(), 50.0), 3),
        tilt5_image_holes: img_wide_t.holes,
        tilt5_image_detected: img_wide_t.detected,
        tilt5_image_false_positives: img_wide_t.false_positives,
        tilt5_center_err_px_p95: num(percentile(&mut img_wide_t.errors.clone(), 95.0), 4),
        tilt5_projection_bias_px_p95: num(percentile(&mut img_wide_t.bias.clone(), 95.0), 4),
        tilt5_center_err_vs_image_circle_px_p95: num(
            percentile(&mut img_wide_t.errors_vs_image_circle.clone(), 95.0),
            4,
        ),
    }
}

/// Times one 640×480 detection (the criterion-style figure): renders one scenario view
/// (seed `seed`) and runs image mode and plane mode `iterations` times each with a reused
/// [`Workspace`]; returns min and median wall-clock milliseconds and the hole count.
pub fn bench_vision_single(iterations: usize, seed: u64) -> Result<VisionSingleBench, VisionError> {
    let view = render_view(&SynthOptions::default(), seed);
    let gray = GrayImage::new(view.width, view.height, &view.pixels)?;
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
    Ok(VisionSingleBench {
        width: view.width,
        height: view.height,
        iterations: n,
        image_holes: holes_i,
        image_ms_min: num(percentile(&mut ti.clone(), 0.0), 3),
        image_ms_median: num(percentile(&mut ti, 50.0), 3),
        plane_holes: holes_p,
        plane_ms_min: num(percentile(&mut tp.clone(), 0.0), 3),
        plane_ms_median: num(percentile(&mut tp, 50.0), 3),
    })
}
