//! Tests of the whole vision pipeline on seeded synthetic tubesheet views with known truth
//! ([`super::vision`]): every open hole found, accurately, in image and plane mode; plugged and
//! sleeved holes not taken for open; partial holes flagged; bright polarity; determinism;
//! matching to the grid; rims near the border. Moved from the engine's vision tests with their
//! assertions unchanged (the engine may not use the simulator's generators).

use super::vision::{SynthKind, SynthOptions, SynthView, Visibility, render_view};
use crate::engine::vision::*;
use nalgebra::{Isometry3, Point2};

/// Scenario views shared by several tests (rendering is the slow part in debug builds).
fn scenario_view(seed: u64) -> &'static SynthView {
    use std::sync::OnceLock;
    static VIEWS: OnceLock<Vec<(u64, SynthView)>> = OnceLock::new();
    let views = VIEWS.get_or_init(|| {
        [1_000_003u64, 1_000_008, 1_000_058]
            .iter()
            .map(|&s| (s, render_view(&SynthOptions::default(), s)))
            .collect()
    });
    &views
        .iter()
        .find(|(s, _)| *s == seed)
        .expect("seed not cached")
        .1
}

fn p95(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * 0.95).round() as usize]
}

/// Scores one view in both modes; returns (image-mode errors vs the best image circle of the
/// true rim, px; plane-mode errors, m).
fn check_view(view: &SynthView) -> (Vec<f64>, Vec<f64>) {
    let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
    let ih = detect_holes_image(&g, &ImageDetectParams::default()).unwrap();
    let ph = detect_holes_plane(
        &g,
        &view.camera,
        &view.plane_from_camera,
        &PlaneDetectParams::default(),
    )
    .unwrap();
    let (mut ie, mut pe) = (Vec::new(), Vec::new());
    for t in &view.holes {
        let vis = view.visibility(t);
        let pc = view.projected_centre_px(t).unwrap();
        let di = ih.iter().find(|h| (h.centre_px - pc).norm() < 30.0);
        let dp = ph
            .iter()
            .find(|h| (h.centre_in_plane_m - t.centre_in_plane_m).norm() < 0.004);
        match (t.kind, vis) {
            (SynthKind::Open, Visibility::Full) => {
                let di = di.unwrap_or_else(|| panic!("image mode missed {t:?}"));
                let dp = dp.unwrap_or_else(|| panic!("plane mode missed {t:?}"));
                assert_eq!(di.status, HoleStatus::Open);
                assert_eq!(dp.status, HoleStatus::Open);
                assert!(!di.partial && !dp.partial);
                ie.push((di.centre_px - view.image_circle_centre_px(t).unwrap()).norm());
                pe.push((dp.centre_in_plane_m - t.centre_in_plane_m).norm());
            }
            (SynthKind::Plugged | SynthKind::Sleeved, _) => {
                let want = if t.kind == SynthKind::Plugged {
                    HoleStatus::Plugged
                } else {
                    HoleStatus::Sleeved
                };
                for s in [di.map(|h| h.status), dp.map(|h| h.status)]
                    .into_iter()
                    .flatten()
                {
                    assert_ne!(s, HoleStatus::Open, "{t:?}");
                    if vis == Visibility::Full {
                        assert_eq!(s, want, "{t:?}");
                    }
                }
            }
            (SynthKind::Open, _) => {
                // Cut by the border (or within the fray's reach of it): reported, if at all,
                // with at least half its rim in view.
                for arc in [di.map(|h| h.visible_arc_rad), dp.map(|h| h.visible_arc_rad)]
                    .into_iter()
                    .flatten()
                {
                    assert!(arc >= std::f64::consts::PI - 1e-9, "{t:?}");
                }
            }
        }
    }
    // No false positives: every detection is near a true hole.
    for h in &ih {
        assert!(
            view.holes
                .iter()
                .any(|t| (view.projected_centre_px(t).unwrap() - h.centre_px).norm() < 30.0),
            "image false positive {h:?}"
        );
    }
    for h in &ph {
        assert!(
            view.holes
                .iter()
                .any(|t| (t.centre_in_plane_m - h.centre_in_plane_m).norm() < 0.004),
            "plane false positive {h:?}"
        );
    }
    (ie, pe)
}

#[test]
fn scenario_views_every_open_hole_found_accurately() {
    let (mut ie, mut pe) = (Vec::new(), Vec::new());
    for seed in [1_000_003u64, 1_000_008, 1_000_058] {
        let (a, b) = check_view(scenario_view(seed));
        ie.extend(a);
        pe.extend(b);
    }
    assert!(ie.len() >= 5, "{} holes", ie.len());
    // Frayed, notched, noisy rims: image mode against the best image circle of the true rim
    // (the projection bias is a property of image mode, not of the detector), plane mode
    // against the true centre.
    let worst_px = ie.iter().cloned().fold(0.0, f64::max);
    let worst_mm = pe.iter().cloned().fold(0.0, f64::max) * 1e3;
    assert!(
        worst_px < 0.15,
        "image-mode worst {worst_px} px over {ie:?}"
    );
    assert!(
        worst_mm < 0.02,
        "plane-mode worst {worst_mm} mm over {pe:?}"
    );
}

#[test]
fn plugged_and_sleeved_holes_are_not_open() {
    let opt = SynthOptions {
        p_plugged: 0.5,
        p_sleeved: 0.5,
        ..SynthOptions::default()
    };
    let mut flagged = [0usize; 2];
    for seed in [21u64] {
        let view = render_view(&opt, seed);
        check_view(&view);
        let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
        for h in detect_holes_image(&g, &ImageDetectParams::default()).unwrap() {
            match h.status {
                HoleStatus::Plugged => flagged[0] += 1,
                HoleStatus::Sleeved => flagged[1] += 1,
                HoleStatus::Open => {}
            }
        }
    }
    assert!(flagged[0] >= 1 && flagged[1] >= 1, "{flagged:?}");
}

#[test]
fn partial_holes_flagged_with_enough_arc() {
    let view = scenario_view(1_000_008);
    let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
    let holes = detect_holes_image(&g, &ImageDetectParams::default()).unwrap();
    let partial: Vec<_> = holes.iter().filter(|h| h.partial).collect();
    assert!(!partial.is_empty());
    for h in &holes {
        let cut = h.centre_px.x - h.radius_px < 4.0
            || h.centre_px.y - h.radius_px < 4.0
            || h.centre_px.x + h.radius_px > 635.0
            || h.centre_px.y + h.radius_px > 475.0;
        assert_eq!(h.partial, cut, "{h:?}");
        if h.partial {
            assert!(h.visible_arc_rad >= std::f64::consts::PI - 1e-9);
            assert!(h.score < 1.0);
        }
    }
}

#[test]
fn bright_polarity_finds_the_inverted_holes() {
    let view = scenario_view(1_000_003);
    let inv: Vec<u8> = view.pixels.iter().map(|v| 255 - v).collect();
    let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
    let gi = GrayImage::new(view.width, view.height, &inv).unwrap();
    let dark = detect_holes_image(&g, &ImageDetectParams::default()).unwrap();
    let mut p = ImageDetectParams::default();
    p.search.polarity = Polarity::BrightHoles;
    let bright = detect_holes_image(&gi, &p).unwrap();
    assert!(!dark.is_empty());
    assert_eq!(dark.len(), bright.len());
    for (a, b) in dark.iter().zip(&bright) {
        assert!((a.centre_px - b.centre_px).norm() < 1e-3, "{a:?} {b:?}");
    }
    // Dark-hole search on the inverted image finds no open hole.
    let none = detect_holes_image(&gi, &ImageDetectParams::default()).unwrap();
    assert!(
        none.iter().all(|h| h.status != HoleStatus::Open),
        "{none:?}"
    );
}

#[test]
fn results_are_deterministic_and_workspace_independent() {
    let a = scenario_view(1_000_003);
    let b = render_view(&SynthOptions::default(), 1_000_003);
    assert_eq!(a.pixels, b.pixels);
    let other = scenario_view(1_000_058);
    let g = GrayImage::new(a.width, a.height, &a.pixels).unwrap();
    let go = GrayImage::new(other.width, other.height, &other.pixels).unwrap();
    let fresh = detect_holes_image(&g, &ImageDetectParams::default()).unwrap();
    // A workspace that held another image gives bit-identical results.
    let mut ws = Workspace::default();
    detect_holes_image_with(&mut ws, &go, &ImageDetectParams::default()).unwrap();
    let reused = detect_holes_image_with(&mut ws, &g, &ImageDetectParams::default()).unwrap();
    assert_eq!(fresh, reused);
    let p1 = detect_holes_plane(&g, &a.camera, &a.plane_from_camera, &Default::default()).unwrap();
    let p2 = detect_holes_plane_with(
        &mut ws,
        &g,
        &a.camera,
        &a.plane_from_camera,
        &Default::default(),
    )
    .unwrap();
    assert_eq!(p1, p2);
}

#[test]
fn plane_matching_of_detections_to_the_grid() {
    let view = scenario_view(1_000_058);
    let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
    let holes = detect_holes_plane(
        &g,
        &view.camera,
        &view.plane_from_camera,
        &Default::default(),
    )
    .unwrap();
    let pitch = 0.031_75;
    // Predictions: the true grid shifted by 3 mm (a model error well inside half a pitch).
    let preds: Vec<PredictedHole> = view
        .holes
        .iter()
        .map(|t| PredictedHole {
            row: t.row,
            col: t.col,
            centre: t.centre_in_plane_m + nalgebra::Vector2::new(0.003, -0.001),
        })
        .collect();
    let found: Vec<Point2<f64>> = holes.iter().map(|h| h.centre_in_plane_m).collect();
    let out = match_holes(&found, &preds, &MatchParams::for_pitch(pitch)).unwrap();
    assert_eq!(out.matches.len(), holes.len());
    for m in &out.matches {
        let t = view
            .holes
            .iter()
            .find(|t| t.row == m.row && t.col == m.col)
            .unwrap();
        assert!((m.found - t.centre_in_plane_m).norm() < 2e-5);
        assert!((m.residual - nalgebra::Vector2::new(-0.003, 0.001)).norm() < 2e-5);
    }
}

/// Seeded Monte Carlo of centre accuracy (heavier: run with `--ignored`, preferably in
/// release). Prints the p95 errors.
#[test]
#[ignore]
fn monte_carlo_centre_error_p95() {
    let (mut ie, mut pe) = (Vec::new(), Vec::new());
    for seed in 0..40u64 {
        let view = render_view(&SynthOptions::default(), 7_000 + seed);
        let (a, b) = check_view(&view);
        ie.extend(a);
        pe.extend(b);
    }
    let (pi, pp) = (p95(ie.clone()), p95(pe.clone()) * 1e3);
    eprintln!(
        "{} holes: image p95 {pi:.4} px, plane p95 {pp:.5} mm",
        ie.len()
    );
    assert!(pi < 0.1 && pp < 0.02);
}

/// Which image border a placed hole's rim is brought close to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Border {
    Left,
    Right,
    Top,
    Bottom,
}

/// Renders a 224×224 view (the nominal camera's lens and pixels, principal point at the image
/// centre; small, so that the test stays quick in debug builds), with the hole at row 3,
/// column 3 placed by Newton's method so that its nominal rim's extreme point towards
/// `border` lies `gap_px` pixels inside it (pixel-centre coordinates; negative: the border
/// cuts the rim) and its centre halfway along the border. The camera is yawed by 0.4 rad and
/// tilted by 2°, so the rim is an ellipse in the image. Returns the view and that hole's
/// index.
fn view_with_rim_near_border(
    opt: &SynthOptions,
    seed: u64,
    border: Border,
    gap_px: f64,
) -> (SynthView, usize) {
    use nalgebra::{Matrix2, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
    const SIDE: u32 = 224;
    let mut cam = opt.camera;
    cam.center_px = [0.5 * (SIDE as f64 - 1.0); 2];
    cam.image_size = [SIDE, SIDE];
    let opt = SynthOptions {
        camera: cam,
        ..*opt
    };
    let side = SIDE as f64;
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(0.6, 0.8, 0.0) * 2f64.to_radians())
        * UnitQuaternion::from_scaled_axis(Vector3::z() * 0.4);
    let centre = Point2::new(3.0 * opt.pitch_m, 3.0 * opt.pitch_m);
    let standoff = 0.5 * (opt.standoff_m.0 + opt.standoff_m.1);
    let pose = |o: Vector2<f64>| {
        let axis = rot * Vector3::z();
        let origin = Point3::new(o.x, o.y, 0.0) - axis * (standoff / axis.z);
        Isometry3::from_parts(Translation3::from(origin.coords), rot)
    };
    // (extreme rim coordinate across the border, centre coordinate along it), pixels.
    let measure = |o: Vector2<f64>| -> Vector2<f64> {
        let inv = pose(o).inverse();
        let px = |p: Point2<f64>| {
            cam.project(&(inv * Point3::new(p.x, p.y, 0.0)))
                .expect("in front of the camera")
        };
        let c = px(centre);
        let rim = (0..1440).map(|i| {
            let a = i as f64 / 1440.0 * std::f64::consts::TAU;
            px(centre + Vector2::new(a.cos(), a.sin()) * opt.hole_radius_m)
        });
        match border {
            Border::Left => Vector2::new(rim.map(|q| q.x).fold(f64::MAX, f64::min), c.y),
            Border::Right => Vector2::new(rim.map(|q| q.x).fold(f64::MIN, f64::max), c.y),
            Border::Top => Vector2::new(rim.map(|q| q.y).fold(f64::MAX, f64::min), c.x),
            Border::Bottom => Vector2::new(rim.map(|q| q.y).fold(f64::MIN, f64::max), c.x),
        }
    };
    let mid = 0.5 * (side - 1.0);
    let target = match border {
        Border::Left | Border::Top => Vector2::new(gap_px, mid),
        Border::Right | Border::Bottom => Vector2::new(side - 1.0 - gap_px, mid),
    };
    let mut o = centre.coords;
    for _ in 0..8 {
        let m = measure(o);
        let e = 1e-5;
        let jx = (measure(o + Vector2::new(e, 0.0)) - m) / e;
        let jy = (measure(o + Vector2::new(0.0, e)) - m) / e;
        let j = Matrix2::from_columns(&[jx, jy]).try_inverse().unwrap();
        o += j * (target - m);
    }
    assert!(
        (measure(o) - target).norm() < 1e-6,
        "placement did not converge"
    );
    let view = super::vision::render_view_at(&opt, seed, pose(o));
    let k = view
        .holes
        .iter()
        .position(|t| t.row == 3 && t.col == 3)
        .expect("placed hole in the scene");
    (view, k)
}

/// Regression: a hole whose rim came within 0–3 px of the image border, the whole rim still
/// inside the image, was not reported at all (3 of 1476 holes on the simulator's images;
/// the edge points within 2σ = 4 px of the border were dropped, taking the rim's arc there
/// with them, which pushed a frayed rim's RMS residual over the gate and flagged a clean one
/// as partial). Each border, rims 0, 1, 2, 3 and 5 px inside it and, as a control, 4 px
/// cut by it: every hole found in both modes, centre within the module's tolerance
/// (0.1 px against the best image circle of the true rim, 0.02 mm in the plane), `partial`
/// exactly when the border cuts the rim, no false positive.
#[test]
fn rim_within_3_px_of_border_found_and_not_partial() {
    let opt = SynthOptions {
        fray_amplitude_m: 0.0,
        notch_max_m: 0.0,
        p_plugged: 0.0,
        p_sleeved: 0.0,
        ..SynthOptions::default()
    };
    let borders = [Border::Left, Border::Right, Border::Top, Border::Bottom];
    for (bi, border) in borders.into_iter().enumerate() {
        for (gi, gap) in [0.0, 1.0, 2.0, 3.0, 5.0, -4.0].into_iter().enumerate() {
            let case = format!("{border:?} border, rim {gap} px inside");
            let seed = 40 + 10 * bi as u64 + gi as u64;
            let (view, k) = view_with_rim_near_border(&opt, seed, border, gap);
            let t = &view.holes[k];
            let truth_px = view.image_circle_centre_px(t).unwrap();
            let g = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
            let ih = detect_holes_image(&g, &ImageDetectParams::default()).unwrap();
            let ph = detect_holes_plane(
                &g,
                &view.camera,
                &view.plane_from_camera,
                &PlaneDetectParams::default(),
            )
            .unwrap();
            let di = ih
                .iter()
                .find(|h| (h.centre_px - truth_px).norm() < 30.0)
                .unwrap_or_else(|| panic!("{case}: image mode missed it; found {ih:?}"));
            let dp = ph
                .iter()
                .find(|h| (h.centre_in_plane_m - t.centre_in_plane_m).norm() < 0.004)
                .unwrap_or_else(|| panic!("{case}: plane mode missed it; found {ph:?}"));
            let cut = gap < 0.0;
            assert_eq!(di.partial, cut, "{case}: image mode {di:?}");
            assert_eq!(dp.partial, cut, "{case}: plane mode {dp:?}");
            assert_eq!(di.status, HoleStatus::Open, "{case}");
            assert_eq!(dp.status, HoleStatus::Open, "{case}");
            let err_px = (di.centre_px - truth_px).norm();
            let err_mm = (dp.centre_in_plane_m - t.centre_in_plane_m).norm() * 1e3;
            assert!(err_mm < 0.02, "{case}: plane error {err_mm} mm");
            if !cut {
                // Against the best circle of the whole image rim, which is what a whole rim
                // gives; a cut ellipse's best circle is another one (the perspective bias).
                assert!(err_px < 0.1, "{case}: image error {err_px} px");
            }
            for h in &ih {
                assert!(
                    view.holes.iter().any(|t| {
                        (view.projected_centre_px(t).unwrap() - h.centre_px).norm() < 30.0
                    }),
                    "{case}: image false positive {h:?}"
                );
            }
            for h in &ph {
                assert!(
                    view.holes
                        .iter()
                        .any(|t| (t.centre_in_plane_m - h.centre_in_plane_m).norm() < 0.004),
                    "{case}: plane false positive {h:?}"
                );
            }
        }
    }
}
