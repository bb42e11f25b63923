//! Tests of the simulated camera through its public API: truth against pixels, determinism,
//! noise statistics, plug / sleeve looks, partial holes at the border, sub-pixel edge
//! positions, the calibration target, occlusion and bad inputs.

use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector3};

use super::*;
use crate::engine::camera::TsaiIntrinsics;

const PITCH_M: f64 = 0.03175;
const RADIUS_M: f64 = 0.5 * 0.01905;
const STANDOFF_M: f64 = 0.15;

/// The nominal camera at half resolution (same field of view): quick in debug builds.
fn half_res_camera() -> TsaiIntrinsics {
    let mut c = TsaiIntrinsics::nominal();
    c.image_size = [320, 240];
    c.center_px = [159.5, 119.5];
    c.pixel_size_mm = [0.0148, 0.0148];
    c
}

/// A camera looking along tubesheet +z from `standoff` below the point `(x, y)`, optical axis
/// tilted by `tilt_rad` about `tilt_axis` (tubesheet frame) and rolled by `roll_rad` about it.
fn camera_at(
    x: f64,
    y: f64,
    tilt_axis: Vector3<f64>,
    tilt_rad: f64,
    roll_rad: f64,
) -> Isometry3<f64> {
    let tilt = UnitQuaternion::from_scaled_axis(tilt_axis.normalize() * tilt_rad);
    let roll = UnitQuaternion::from_scaled_axis(Vector3::z() * roll_rad);
    Isometry3::from_parts(Translation3::new(x, y, -STANDOFF_M), tilt * roll)
}

/// The nominal camera without distortion, cropped to `size` px with the principal point at
/// `center`: the same rays as the full image for the pixels kept, fewer pixels to render.
fn undistorted_crop(size: [u32; 2], center: [f64; 2]) -> TsaiIntrinsics {
    let mut c = TsaiIntrinsics::nominal();
    c.kappa1 = 0.0;
    c.image_size = size;
    c.center_px = center;
    c
}

fn mock_up(bowed: bool, frayed: bool, seed: u64) -> CameraRenderer {
    let holes = square_grid(12, 12, PITCH_M, RADIUS_M, frayed, seed);
    let face = if bowed {
        TrueFace::bowed([5.5 * PITCH_M, 5.5 * PITCH_M], 2f64.to_radians(), 0.2).unwrap()
    } else {
        TrueFace::flat()
    };
    CameraRenderer::new(holes, face, Lighting::random(seed), Materials::default()).unwrap()
}

/// Darkness-weighted centroid `Σ (bright − I)·p / Σ (bright − I)` over pixels within
/// `radius` of `(x, y)`, counting only pixels darker than `bright`.
fn dark_centroid(frame: &Frame, x: f64, y: f64, radius: f64, bright: f64) -> (f64, f64) {
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    let r = radius.ceil() as i64;
    for v in (y.round() as i64 - r)..=(y.round() as i64 + r) {
        for u in (x.round() as i64 - r)..=(x.round() as i64 + r) {
            if (u as f64 - x).hypot(v as f64 - y) > radius {
                continue;
            }
            let Some(g) = frame.pixel(u as u32, v as u32) else {
                continue;
            };
            let w = (bright - f64::from(g)).max(0.0);
            sw += w;
            sx += w * u as f64;
            sy += w * v as f64;
        }
    }
    (sx / sw, sy / sw)
}

fn grey(frame: &Frame, x: f64, y: f64) -> Option<u8> {
    let (u, v) = (x.round(), y.round());
    if u < 0.0 || v < 0.0 {
        return None;
    }
    frame.pixel(u as u32, v as u32)
}

#[test]
fn every_hole_centre_is_dark_and_the_plate_around_it_bright() {
    let cam = half_res_camera();
    let cases = [
        (false, Vector3::x(), 0.0, 0.0),
        (true, Vector3::x(), 0.0, 0.3),
        (true, Vector3::new(1.0, 0.4, 0.0), 12f64.to_radians(), 0.0),
        (true, Vector3::y(), -8f64.to_radians(), 1.2),
    ];
    for (k, &(bowed, axis, tilt, roll)) in cases.iter().enumerate() {
        let scene = mock_up(bowed, true, 11 + k as u64);
        let pose = camera_at(3.3 * PITCH_M, 4.6 * PITCH_M, axis, tilt, roll);
        let frame = scene.render(&cam, &pose, 5).unwrap();
        let full: Vec<_> = frame.truth.iter().filter(|h| !h.partial).collect();
        assert!(full.len() >= 2, "case {k}: {} full holes", full.len());
        for h in &frame.truth {
            if let Some(g) = grey(&frame, h.x_px, h.y_px) {
                assert!(
                    g < 40,
                    "case {k}: hole ({}, {}) centre grey {g}",
                    h.row,
                    h.col
                );
            }
        }
        for h in &full {
            for j in 0..8 {
                let a = j as f64 * std::f64::consts::FRAC_PI_4;
                let (x, y) = (
                    h.x_px + 1.5 * h.r_px * a.cos(),
                    h.y_px + 1.5 * h.r_px * a.sin(),
                );
                // Skip points that fall in a neighbouring hole or off the image.
                let near_other = frame.truth.iter().any(|o| {
                    (o.row, o.col) != (h.row, h.col)
                        && (o.x_px - x).hypot(o.y_px - y) < 1.3 * o.r_px
                });
                if near_other {
                    continue;
                }
                if let Some(g) = grey(&frame, x, y) {
                    assert!(
                        g > 70,
                        "case {k}: plate beside ({}, {}) grey {g}",
                        h.row,
                        h.col
                    );
                }
            }
        }
    }
}

#[test]
fn same_seed_same_pixels_different_seed_different_noise() {
    let scene = mock_up(true, true, 3);
    let cam = half_res_camera();
    let pose = camera_at(2.0 * PITCH_M, 2.0 * PITCH_M, Vector3::x(), 0.05, 0.1);
    let a = scene.render(&cam, &pose, 99).unwrap();
    let b = scene.render(&cam, &pose, 99).unwrap();
    let c = scene.render(&cam, &pose, 100).unwrap();
    assert_eq!(a, b);
    let differing = a
        .pixels
        .iter()
        .zip(&c.pixels)
        .filter(|(p, q)| p != q)
        .count();
    assert!(
        differing > a.pixels.len() / 2,
        "only {differing} pixels differ"
    );
    assert_eq!(a.truth, c.truth);
    // The scene itself is deterministic in its seed too.
    let again = mock_up(true, true, 3).render(&cam, &pose, 99).unwrap();
    assert_eq!(a, again);
}

#[test]
fn noise_has_the_stated_sigma_and_lighting_the_stated_level() {
    let mut light = Lighting::even(200.0);
    light.noise_sigma_grey = 2.5;
    let scene = CameraRenderer::new(vec![], TrueFace::flat(), light, Materials::default()).unwrap();
    let frame = scene
        .render(
            &half_res_camera(),
            &camera_at(0.0, 0.0, Vector3::x(), 0.0, 0.0),
            1,
        )
        .unwrap();
    let n = frame.pixels.len() as f64;
    let mean = frame.pixels.iter().map(|&p| f64::from(p)).sum::<f64>() / n;
    let var = frame
        .pixels
        .iter()
        .map(|&p| (f64::from(p) - mean).powi(2))
        .sum::<f64>()
        / n;
    // 0.85·200 = 170; rounding adds 1/12 to the variance.
    assert!((mean - 170.0).abs() < 0.05, "mean {mean}");
    let sigma = (var - 1.0 / 12.0).sqrt();
    assert!((sigma - 2.5).abs() < 0.05, "sigma {sigma}");

    // Uneven light: the hot spot is brighter than the corners by about the falloff.
    let mut uneven = Lighting::even(200.0);
    uneven.falloff = 0.3;
    let scene =
        CameraRenderer::new(vec![], TrueFace::flat(), uneven, Materials::default()).unwrap();
    let frame = scene
        .render(
            &half_res_camera(),
            &camera_at(0.0, 0.0, Vector3::x(), 0.0, 0.0),
            1,
        )
        .unwrap();
    let centre = f64::from(frame.pixel(160, 120).unwrap());
    let corner = f64::from(frame.pixel(0, 0).unwrap());
    assert!((centre - 170.0).abs() <= 1.0, "centre {centre}");
    assert!((corner - 170.0 * 0.7).abs() <= 2.0, "corner {corner}");
}

#[test]
fn plugged_and_sleeved_holes_look_as_specified() {
    let m = Materials::default();
    let mut holes = square_grid(1, 3, PITCH_M, RADIUS_M, false, 0);
    holes[1].status = HoleStatus::Plugged;
    holes[2].status = HoleStatus::Sleeved;
    let scene = CameraRenderer::new(holes, TrueFace::flat(), Lighting::even(200.0), m).unwrap();
    let cam = undistorted_crop([200, 180], [89.5, 89.5]);
    let px_per_m = cam.f_mm / cam.pixel_size_mm[0] / STANDOFF_M;
    let level = |albedo: f64| albedo * 200.0;
    for (col, status) in [
        (1u32, HoleStatus::Open),
        (2, HoleStatus::Plugged),
        (3, HoleStatus::Sleeved),
    ] {
        let x = f64::from(col - 1) * PITCH_M;
        let frame = scene
            .render(&cam, &camera_at(x, 0.0, Vector3::x(), 0.0, 0.0), 0)
            .unwrap();
        // Grey level at a radius (m) from the hole centre, along +x.
        let at = |r_m: f64| f64::from(grey(&frame, 89.5 + r_m * px_per_m, 89.0).unwrap());
        let near = |g: f64, albedo: f64| (g - level(albedo)).abs() <= 1.0;
        assert!(near(at(1.5 * RADIUS_M), m.plate_albedo), "{status:?} plate");
        match status {
            HoleStatus::Open => {
                assert!(near(at(0.0), m.hole_albedo));
                assert!(near(at(RADIUS_M - 1e-3), m.hole_albedo));
            }
            HoleStatus::Plugged => {
                assert!(near(at(0.0), m.plug_albedo), "plug centre {}", at(0.0));
                assert!(near(at(0.5 * RADIUS_M), m.plug_albedo));
                assert!(
                    near(at(RADIUS_M - 0.5 * m.plug_gap_m), m.hole_albedo),
                    "dark ring"
                );
            }
            HoleStatus::Sleeved => {
                assert!(near(at(0.0), m.hole_albedo), "sleeve centre");
                let wall = RADIUS_M - m.sleeve_gap_m - 0.5 * m.sleeve_wall_m;
                assert!(near(at(wall), m.sleeve_albedo), "sleeve wall {}", at(wall));
                assert!(
                    near(at(RADIUS_M - 0.5 * m.sleeve_gap_m), m.hole_albedo),
                    "sleeve gap"
                );
                assert!(
                    near(at(wall - m.sleeve_wall_m), m.hole_albedo),
                    "inside the sleeve"
                );
            }
        }
    }
}

#[test]
fn partial_flag_flips_exactly_at_the_image_border() {
    // Undistorted camera so the rim's leftmost pixel is known in closed form:
    // u = cx + (f/dx)·(−r − X0)/Z for a camera at X0 looking along +z.
    // Cropped to the left part of the image: the left border is the same.
    let cam = undistorted_crop([200, 160], [319.5, 79.5]);
    let scene = CameraRenderer::new(
        square_grid(1, 1, PITCH_M, RADIUS_M, false, 0),
        TrueFace::flat(),
        Lighting::even(200.0),
        Materials::default(),
    )
    .unwrap();
    let k = cam.f_mm / cam.pixel_size_mm[0] / STANDOFF_M;
    for (left_px, partial) in [
        (1.5, false),
        (0.5, false),
        (-0.4, false),
        (-0.6, true),
        (-2.0, true),
    ] {
        let x0 = -RADIUS_M - (left_px - cam.center_px[0]) / k;
        let frame = scene
            .render(&cam, &camera_at(x0, 0.0, Vector3::x(), 0.0, 0.0), 0)
            .unwrap();
        assert_eq!(frame.truth.len(), 1);
        let h = frame.truth[0];
        assert_eq!(h.partial, partial, "rim at u = {left_px}");
        assert!((h.x_px - RADIUS_M * k - left_px).abs() < 1e-6);
        // Column 0 on the hole's row: dark exactly when the rim is left of the pixel centre.
        let g = frame.pixel(0, 80).unwrap();
        if left_px < -0.6 {
            assert!(g < 40, "rim at {left_px}: column 0 grey {g}");
        }
        if left_px > 0.9 {
            assert!(g > 160, "rim at {left_px}: column 0 grey {g}");
        }
    }
}

/// Sub-pixel edge position along a line of pixels `line(i)` (grey levels), `i = a..=b`, from
/// plate (`bright`) at `a` to hole (`dark`) at `b`, by area: box-filtered pixels sum the
/// covered length exactly, so the plate extends `Σ (I − dark)/(bright − dark)` px from the
/// outer side of pixel `a`. Returns the position in the same index units.
fn edge_by_area(line: impl Fn(i64) -> f64, a: i64, b: i64, bright: f64, dark: f64) -> f64 {
    let step = (b - a).signum();
    let mut sum = 0.0;
    let mut i = a;
    loop {
        sum += (line(i) - dark) / (bright - dark);
        if i == b {
            break;
        }
        i += step;
    }
    a as f64 - 0.5 * step as f64 + step as f64 * sum
}

#[test]
fn anti_aliasing_puts_edges_at_their_sub_pixel_positions() {
    // A round hole, head-on, no distortion, no noise: the hole's edges along the centre rows
    // and columns must sit at cx ± (f/dx)·half-chord for camera offsets that put them at
    // arbitrary sub-pixel phases. Box-filter coverage makes the area estimate exact for a
    // straight edge; 8-bit rounding adds ≤ 0.5/158 px per ramp pixel.
    let cam = undistorted_crop([180, 180], [89.5, 89.5]);
    let scene = CameraRenderer::new(
        square_grid(1, 1, PITCH_M, RADIUS_M, false, 0),
        TrueFace::flat(),
        Lighting::even(200.0),
        Materials::default(),
    )
    .unwrap();
    let m = Materials::default();
    let (bright, dark) = (m.plate_albedo * 200.0, m.hole_albedo * 200.0);
    let k = cam.f_mm / cam.pixel_size_mm[0] / STANDOFF_M;
    let r_px = RADIUS_M * k;
    let mut worst = 0.0f64;
    for i in 0..6 {
        let phase = [0.17 * i as f64 + 0.03, 0.11 * i as f64 - 0.31];
        let pose = camera_at(-phase[0] / k, -phase[1] / k, Vector3::x(), 0.0, 0.0);
        let frame = scene.render(&cam, &pose, 0).unwrap();
        let centre = [cam.center_px[0] + phase[0], cam.center_px[1] + phase[1]];
        let g = |u: i64, v: i64| f64::from(frame.pixel(u as u32, v as u32).unwrap());
        // Rows and columns next to the centre; expected edge: the chord at that line.
        for axis in 0..2 {
            let across = centre[1 - axis].round() as i64;
            for line_at in [across - 1, across, across + 1] {
                let offset = line_at as f64 - centre[1 - axis];
                let half_chord = (r_px * r_px - offset * offset).sqrt();
                let c = centre[axis].round() as i64;
                let line = |i: i64| {
                    if axis == 0 {
                        g(i, line_at)
                    } else {
                        g(line_at, i)
                    }
                };
                let lo = (centre[axis] - half_chord).round() as i64;
                let hi = (centre[axis] + half_chord).round() as i64;
                let low_edge = edge_by_area(line, lo - 4, c, bright, dark);
                let high_edge = edge_by_area(line, hi + 4, c, bright, dark);
                worst = worst.max((low_edge - (centre[axis] - half_chord)).abs());
                worst = worst.max((high_edge - (centre[axis] + half_chord)).abs());
            }
        }
    }
    assert!(worst < 0.01, "worst edge error {worst} px");
}

#[test]
fn hole_image_centroid_matches_the_ellipse_truth_and_perspective_shifts_it() {
    // Round holes, no noise, even light: the darkness centroid of a hole is the centroid of
    // its image, which the truth reports as `ellipse_*`; it differs from the projection of
    // the centre by ≈ (f/dx)·(r/Z)²·sinθcosθ for a tilt θ (derived in the `HoleInView` docs).
    let cam = half_res_camera();
    let m = Materials::default();
    let scene = CameraRenderer::new(
        square_grid(6, 6, PITCH_M, RADIUS_M, false, 0),
        TrueFace::flat(),
        Lighting::even(200.0),
        m,
    )
    .unwrap();
    let bright = m.plate_albedo * 200.0;
    for (tilt_deg, roll) in [(0.0, 0.0), (10.0, 0.4), (20.0, 0.0)] {
        let pose = camera_at(
            2.3 * PITCH_M,
            2.4 * PITCH_M,
            Vector3::y(),
            f64::to_radians(tilt_deg),
            roll,
        );
        let frame = scene.render(&cam, &pose, 0).unwrap();
        let mut checked = 0;
        for h in frame.truth.iter().filter(|h| !h.partial) {
            // Skip holes whose 1.4 r window touches the image border or another hole.
            let (cx, cy) =
                dark_centroid(&frame, h.ellipse_x_px, h.ellipse_y_px, 1.4 * h.r_px, bright);
            let err = (cx - h.ellipse_x_px).hypot(cy - h.ellipse_y_px);
            assert!(
                err < 0.03,
                "tilt {tilt_deg}: hole ({}, {}) centroid off by {err} px",
                h.row,
                h.col
            );
            checked += 1;
        }
        assert!(checked >= 2);
    }
    // Head-on at the image centre the two coincide; tilted they differ as predicted.
    let hole = |frame: &Frame| {
        *frame
            .truth
            .iter()
            .find(|h| (h.row, h.col) == (1, 1))
            .unwrap()
    };
    let plain = undistorted_crop([200, 200], [99.5, 99.5]);
    let head_on = scene
        .render(&plain, &camera_at(0.0, 0.0, Vector3::x(), 0.0, 0.0), 0)
        .unwrap();
    let h = hole(&head_on);
    assert!((h.ellipse_x_px - h.x_px).hypot(h.ellipse_y_px - h.y_px) < 1e-3);
    // Tilt the camera about its own y axis around the hole centre, keeping the distance.
    let theta = 10f64.to_radians();
    let rot = UnitQuaternion::from_scaled_axis(Vector3::y() * theta);
    let pose = Isometry3::from_parts(
        Translation3::from(rot * Vector3::new(0.0, 0.0, -STANDOFF_M)),
        rot,
    );
    let h = hole(&scene.render(&plain, &pose, 0).unwrap());
    let predicted = plain.f_mm / plain.pixel_size_mm[0]
        * (RADIUS_M / STANDOFF_M).powi(2)
        * theta.sin()
        * theta.cos();
    let shift = (h.ellipse_x_px - h.x_px).hypot(h.ellipse_y_px - h.y_px);
    assert!(
        (shift - predicted).abs() < 0.05 * predicted,
        "shift {shift} vs {predicted}"
    );
}

#[test]
fn target_dots_appear_at_their_truth_pixels() {
    let target = TwoPlaneTarget::report_default();
    let cam = TsaiIntrinsics::nominal();
    let light = Lighting::even(200.0);
    let bright = target.plate_albedo * 200.0;
    // Camera 150 mm above the target (target z toward the camera), tilted 15°.
    for (tilt, axis) in [
        (0.0, Vector3::x()),
        (15f64.to_radians(), Vector3::new(1.0, 1.0, 0.0)),
    ] {
        let down = UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI);
        let tilt_q = UnitQuaternion::from_scaled_axis(axis.normalize() * tilt);
        let target_from_camera = Isometry3::from_parts(
            Translation3::from(tilt_q * Vector3::new(0.0, 0.0, STANDOFF_M)),
            tilt_q * down,
        );
        let camera_from_target = target_from_camera.inverse();
        let frame = render_target(&target, &cam, &camera_from_target, &light, 0).unwrap();
        let visible: Vec<_> = frame
            .dots
            .iter()
            .filter(|d| !d.partial && !d.occluded)
            .collect();
        assert!(
            visible.len() >= 20,
            "tilt {tilt}: {} dots visible",
            visible.len()
        );
        for d in &visible {
            assert!(grey(&frame, d.x_px, d.y_px).unwrap() < 40);
            // The dot's image centroid is the ellipse truth; the projected centre is within
            // a few hundredths of a pixel of it for 4 mm dots.
            let (cx, cy) =
                dark_centroid(&frame, d.ellipse_x_px, d.ellipse_y_px, 1.5 * d.r_px, bright);
            let err = (cx - d.ellipse_x_px).hypot(cy - d.ellipse_y_px);
            assert!(err < 0.03, "dot {}: centroid off by {err} px", d.index);
            assert!((cx - d.x_px).hypot(cy - d.y_px) < 0.1, "dot {}", d.index);
            // Re-project the 3-D centre independently.
            let p =
                camera_from_target * nalgebra::Point3::from(Vector3::from(d.center_in_target_m));
            let q: Point2<f64> = cam.project(&p).unwrap();
            assert!((q.x - d.x_px).abs() < 1e-9 && (q.y - d.y_px).abs() < 1e-9);
        }
        // Off the target, rays miss: black.
        assert!(frame.pixel(0, 0).unwrap() < 5);
    }
}

#[test]
fn the_target_occludes_the_face() {
    let scene = mock_up(false, true, 4);
    let cam = half_res_camera();
    let tubesheet_from_camera = camera_at(2.5 * PITCH_M, 2.5 * PITCH_M, Vector3::x(), 0.0, 0.0);
    // The target 60 mm in front of the camera, facing it, centred on the axis.
    let camera_from_target = Isometry3::from_parts(
        Translation3::new(0.045, 0.0, 0.06),
        UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI),
    );
    let target = TwoPlaneTarget::report_default();
    let frame = scene
        .render_with_target(
            &cam,
            &tubesheet_from_camera,
            &target,
            &camera_from_target,
            0,
        )
        .unwrap();
    let occluded: Vec<_> = frame.truth.iter().filter(|h| h.occluded).collect();
    assert!(!occluded.is_empty());
    for h in &occluded {
        // The target plate (or a dot) covers the hole centre: bright unless on a dot.
        let on_dot = frame
            .dots
            .iter()
            .any(|d| (d.x_px - h.x_px).hypot(d.y_px - h.y_px) < d.r_px + 1.0);
        if let (false, Some(g)) = (on_dot, grey(&frame, h.x_px, h.y_px)) {
            assert!(g > 120, "occluded hole ({}, {}): grey {g}", h.row, h.col);
        }
    }
    for h in frame.truth.iter().filter(|h| !h.occluded) {
        if let Some(g) = grey(&frame, h.x_px, h.y_px) {
            assert!(g < 40);
        }
    }
    let shown: Vec<_> = frame
        .dots
        .iter()
        .filter(|d| !d.partial && !d.occluded)
        .collect();
    assert!(!shown.is_empty());
    for d in shown {
        assert!(grey(&frame, d.x_px, d.y_px).unwrap() < 40);
    }
}

#[test]
fn bad_inputs_are_errors_naming_the_field() {
    let scene = mock_up(false, false, 1);
    let cam = half_res_camera();
    let good = camera_at(0.0, 0.0, Vector3::x(), 0.0, 0.0);
    let nan_pose = Isometry3::from_parts(
        Translation3::new(f64::NAN, 0.0, -0.15),
        UnitQuaternion::identity(),
    );
    assert!(matches!(
        scene.render(&cam, &nan_pose, 0),
        Err(RenderError::BadPose {
            pose: "tubesheet_from_camera",
            component: "translation",
            ..
        })
    ));
    let nan_rot = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, -0.15),
        UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0)),
    );
    assert!(matches!(
        scene.render(&cam, &nan_rot, 0),
        Err(RenderError::BadPose {
            component: "rotation",
            ..
        })
    ));
    let mut zero = cam;
    zero.image_size = [0, 480];
    assert_eq!(
        scene.render(&zero, &good, 0),
        Err(RenderError::BadImageSize {
            width: 0,
            height: 480
        })
    );
    let mut bad_f = cam;
    bad_f.f_mm = -8.0;
    assert!(matches!(
        scene.render(&bad_f, &good, 0),
        Err(RenderError::BadIntrinsics { field: "f_mm", .. })
    ));

    let mut holes = square_grid(2, 2, PITCH_M, RADIUS_M, false, 0);
    holes[3].radius_m = -0.001;
    let err = CameraRenderer::new(
        holes,
        TrueFace::flat(),
        Lighting::even(200.0),
        Materials::default(),
    )
    .unwrap_err();
    assert_eq!(
        err,
        RenderError::BadHole {
            row: 2,
            col: 2,
            field: "radius_m",
            value: -0.001
        }
    );
    assert!(err.to_string().contains("row 2 col 2"));

    let mut far = square_grid(1, 1, PITCH_M, RADIUS_M, false, 0);
    far[0].center_xy_m[1] = 1e300;
    assert!(matches!(
        CameraRenderer::new(
            far,
            TrueFace::flat(),
            Lighting::even(200.0),
            Materials::default()
        ),
        Err(RenderError::BadHole {
            field: "center_xy_m[1]",
            ..
        })
    ));
    let mut holes = square_grid(1, 1, 0.0, 1e-3, false, 0);
    holes[0].status = HoleStatus::Sleeved;
    assert!(matches!(
        CameraRenderer::new(
            holes,
            TrueFace::flat(),
            Lighting::even(200.0),
            Materials::default()
        ),
        Err(RenderError::BadHole {
            field: "radius_m (too small for its plug or sleeve)",
            ..
        })
    ));
    let mut light = Lighting::even(200.0);
    light.noise_sigma_grey = f64::NAN;
    assert!(matches!(
        CameraRenderer::new(vec![], TrueFace::flat(), light, Materials::default()),
        Err(RenderError::BadLighting {
            field: "noise_sigma_grey",
            ..
        })
    ));
    let face = TrueFace {
        bow: Some(Bow {
            center_xy_m: [0.0, 0.0],
            radius_m: 0.0,
        }),
    };
    assert!(matches!(
        CameraRenderer::new(vec![], face, Lighting::even(200.0), Materials::default()),
        Err(RenderError::BadFace {
            field: "bow.radius_m",
            ..
        })
    ));
    let mut target = TwoPlaneTarget::report_default();
    target.dots[3].xy_m[0] = 0.5;
    assert!(matches!(
        render_target(&target, &cam, &good, &Lighting::even(200.0), 0),
        Err(RenderError::BadTarget {
            field: "dots.xy_m[0]",
            ..
        })
    ));
}

#[test]
fn a_camera_behind_or_parallel_to_the_face_sees_black_without_nan() {
    let scene = mock_up(true, true, 2);
    let cam = half_res_camera();
    // Behind the face, looking into the tubes.
    let behind = Isometry3::from_parts(
        Translation3::new(0.05, 0.05, 0.1),
        UnitQuaternion::identity(),
    );
    let frame = scene.render(&cam, &behind, 0).unwrap();
    assert!(frame.truth.is_empty());
    assert!(frame.pixels.iter().all(|&p| p < 20));
    // Looking along the face: the lower half of the image sees it at grazing angles, the
    // upper half nothing.
    let along = Isometry3::from_parts(
        Translation3::new(0.05, 0.05, -0.01),
        UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::FRAC_PI_2),
    );
    let frame = scene.render(&cam, &along, 0).unwrap();
    assert_eq!(frame.pixels.len(), 320 * 240);
    for h in &frame.truth {
        assert!(h.x_px.is_finite() && h.y_px.is_finite() && h.r_px.is_finite());
    }
}

#[test]
fn block_classification_reproduces_per_pixel_shading_exactly() {
    // Scenes and poses that exercise every block case: plate, open interiors, plug and sleeve
    // regions, frayed rims, a bowed face, tilt, a close and a far camera, the face's horizon.
    let mut holes = square_grid(12, 12, PITCH_M, RADIUS_M, true, 8);
    for h in holes.iter_mut() {
        h.status = match (h.row + h.col) % 3 {
            0 => HoleStatus::Open,
            1 => HoleStatus::Plugged,
            _ => HoleStatus::Sleeved,
        };
    }
    let face = TrueFace::bowed([5.5 * PITCH_M, 5.5 * PITCH_M], 2f64.to_radians(), 0.2).unwrap();
    let scene =
        CameraRenderer::new(holes, face, Lighting::random(8), Materials::default()).unwrap();
    let cam = half_res_camera();
    let poses = [
        camera_at(3.3 * PITCH_M, 4.6 * PITCH_M, Vector3::x(), 0.0, 0.2),
        camera_at(
            5.0 * PITCH_M,
            5.0 * PITCH_M,
            Vector3::new(1.0, 0.3, 0.0),
            25f64.to_radians(),
            0.0,
        ),
        Isometry3::from_parts(
            Translation3::new(0.1, 0.12, -0.04),
            UnitQuaternion::identity(),
        ),
        Isometry3::from_parts(
            Translation3::new(0.15, 0.2, -0.9),
            UnitQuaternion::from_scaled_axis(Vector3::z() * 0.7),
        ),
        Isometry3::from_parts(
            Translation3::new(0.05, 0.05, -0.02),
            UnitQuaternion::from_scaled_axis(Vector3::x() * 1.3),
        ),
    ];
    for (k, pose) in poses.iter().enumerate() {
        let fast = scene.render(&cam, pose, 17).unwrap();
        let reference = scene.render_reference(&cam, pose, None, 17).unwrap();
        let differing = fast
            .pixels
            .iter()
            .zip(&reference.pixels)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differing, 0, "pose {k}: {differing} pixels differ");
        assert_eq!(fast, reference);
    }
}

#[test]
fn holes_closer_than_their_margins_are_rejected() {
    let mut holes = square_grid(1, 2, 0.021, RADIUS_M, false, 0);
    let err = CameraRenderer::new(
        holes.clone(),
        TrueFace::flat(),
        Lighting::even(200.0),
        Materials::default(),
    )
    .unwrap_err();
    assert!(
        matches!(err, RenderError::BadHole { row: 1, col: 1, .. }),
        "{err}"
    );
    holes[1].center_xy_m[0] = 0.0225;
    assert!(
        CameraRenderer::new(
            holes,
            TrueFace::flat(),
            Lighting::even(200.0),
            Materials::default()
        )
        .is_ok()
    );
}

#[test]
fn block_classification_reproduces_per_pixel_shading_with_the_target() {
    let target = TwoPlaneTarget::report_default();
    let cam = half_res_camera();
    let light = Lighting::random(2);
    let down = UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI);
    for (k, (tilt, dist)) in [(0.0, 0.15), (0.4, 0.12), (-0.25, 0.3)]
        .into_iter()
        .enumerate()
    {
        let tilt_q =
            UnitQuaternion::from_scaled_axis(Vector3::new(1.0, -0.5, 0.0).normalize() * tilt);
        let camera_from_target = Isometry3::from_parts(
            Translation3::from(tilt_q * Vector3::new(0.004, 0.0, dist)),
            tilt_q * down,
        )
        .inverse();
        let fast = render_target(&target, &cam, &camera_from_target, &light, 3).unwrap();
        let reference =
            super::renderer::render_target_reference(&target, &cam, &camera_from_target, &light, 3);
        assert_eq!(fast, reference, "target pose {k}");
    }
    // Target in front of the face, partly covering it.
    let scene = mock_up(true, true, 6);
    let tubesheet_from_camera = camera_at(2.5 * PITCH_M, 2.5 * PITCH_M, Vector3::x(), 0.1, 0.0);
    let camera_from_target = Isometry3::from_parts(
        Translation3::new(0.03, 0.01, 0.08),
        UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI),
    );
    let fast = scene
        .render_with_target(
            &cam,
            &tubesheet_from_camera,
            &target,
            &camera_from_target,
            4,
        )
        .unwrap();
    let reference = scene
        .render_reference(
            &cam,
            &tubesheet_from_camera,
            Some((&target, &camera_from_target)),
            4,
        )
        .unwrap();
    assert_eq!(fast, reference);
}
