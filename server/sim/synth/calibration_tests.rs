//! Tests of the calibration on seeded synthetic scenes with known truth ([`super::calibration`]):
//! Tsai's calibration (non-coplanar and coplanar, minimum point counts, refusals, covariance,
//! held-out error, a rendered target detected and calibrated), the joint refinement of several
//! views, and hand–eye on real calibrations. Moved from the engine's calibration tests with
//! their assertions unchanged (the engine may not use the simulator's generators).

use super::calibration::{self as synth, *};
use crate::engine::calibration::model::P_F;
use crate::engine::calibration::*;
use nalgebra::{Point2, Point3, Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

#[test]
fn noise_free_non_coplanar_recovers_parameters() {
    let target = TwoPlaneTarget::report_default();
    for seed in 0..5u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
        let scene = synthesize_scene(
            &cam,
            &target.points_mm(),
            &target.held_out_points_mm(),
            0.0,
            &mut rng,
        );
        let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
        let t = cam.truth.intrinsics;
        let k = cal.intrinsics;
        assert!(rel(k.f_mm, t.f_mm) < 1e-6);
        assert!(rel(k.kappa1, t.kappa1) < 1e-6);
        assert!(rel(k.kappa2, t.kappa2) < 1e-6);
        assert!(rel(k.sx, t.sx) < 1e-6);
        assert!(cal.refined[model::P_CX] && cal.refined[model::P_CY]);
        for c in 0..2 {
            assert!((k.center_px[c] - t.center_px[c]).abs() < 1e-6, "centre {c}");
        }
        let r_err = (cal.camera().rotation.matrix() - cam.truth.rotation.matrix()).norm();
        assert!(r_err < 1e-9, "rotation error {r_err}");
        assert!((cal.camera().t_mm - cam.truth.t_mm).norm() < 1e-6 * cam.truth.t_mm.norm());
        assert!(cal.residuals.rms_px < 1e-8);
        assert!(cal.residuals.object_err_mm.max < 1e-8);
        assert!(cal.held_out.as_ref().unwrap().object_err_mm.max < 1e-8);
    }
}

/// The 24 dots of the report's target flattened onto z = 0 (a coplanar grid).
fn coplanar_points() -> Vec<Point3<f64>> {
    TwoPlaneTarget::report_default()
        .points_mm()
        .into_iter()
        .map(|p| Point3::new(p.x, p.y, 0.0))
        .collect()
}

/// A camera viewing the coplanar grid tilted by `tilt_deg` about a diagonal axis.
fn coplanar_camera(tilt_deg: f64, center_offset_px: [f64; 2], sx: f64) -> SyntheticCamera {
    let mut k = crate::engine::camera::TsaiIntrinsics::nominal();
    k.kappa1 = 2.2e-3;
    k.kappa2 = 2e-5;
    k.sx = sx;
    let given = k.center_px;
    k.center_px = [
        given[0] + center_offset_px[0],
        given[1] + center_offset_px[1],
    ];
    let axis = nalgebra::Unit::new_normalize(Vector3::new(1.0, 0.6, 0.0));
    let rotation = Rotation3::from_axis_angle(&axis, tilt_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    SyntheticCamera {
        truth: CameraParams {
            rotation,
            t_mm: Vector3::new(1.0, -2.0, 155.0),
            intrinsics: k,
        },
        given_center_px: given,
    }
}

#[test]
fn noise_free_coplanar_recovers_parameters() {
    let cam = coplanar_camera(20.0, [0.0, 0.0], 1.004);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let scene = synthesize_scene(&cam, &coplanar_points(), &[], 0.0, &mut rng);
    let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
    assert_eq!(cal.variant, TargetVariant::Coplanar);
    let t = cam.truth.intrinsics;
    let k = cal.intrinsics;
    assert!(rel(k.f_mm, t.f_mm) < 1e-6);
    assert!(rel(k.kappa1, t.kappa1) < 1e-6);
    assert!(rel(k.kappa2, t.kappa2) < 1e-6);
    assert!(rel(k.sx, t.sx) < 1e-6);
    // A single plane does not support the centre (see `max_variance_inflation`).
    assert!(!cal.refined[model::P_CX]);
    let centre = cal.support.last().unwrap();
    assert_eq!(centre.names, ["cx_px", "cy_px"]);
    assert!(centre.variance_inflation.unwrap() > 5e5);
    assert!(
        centre
            .reason
            .as_deref()
            .unwrap()
            .contains("variance inflation")
    );
    assert!(cal.refined[model::P_SX] && cal.refined[model::P_K2]);
    assert!((cal.camera().t_mm - cam.truth.t_mm).norm() < 1e-6 * cam.truth.t_mm.norm());
}

fn two_plane_scene(seed: u64, noise_px: f64) -> (SyntheticCamera, SyntheticScene) {
    let target = TwoPlaneTarget::report_default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
    let scene = synthesize_scene(
        &cam,
        &target.points_mm(),
        &target.held_out_points_mm(),
        noise_px,
        &mut rng,
    );
    (cam, scene)
}

#[test]
fn fixed_center_keeps_the_given_centre() {
    let (cam, scene) = two_plane_scene(3, 0.0);
    let options = CalibrationOptions {
        fixed_center: true,
        ..CalibrationOptions::default()
    };
    let cal = calibrate(&scene.input, &options).unwrap();
    assert_eq!(cal.intrinsics.center_px, cam.given_center_px);
    assert!(!cal.refined[model::P_CX] && !cal.refined[model::P_CY]);
    // The true centre is off by up to 5 px, so the fixed-centre fit cannot be exact.
    assert!(cal.residuals.rms_px > 1e-6);
    let cov = cal.covariance.unwrap();
    assert_eq!(cov[model::P_CX][model::P_CX], 0.0);
}

#[test]
fn too_few_points_are_refused_for_each_variant() {
    let (_, mut scene) = two_plane_scene(1, 0.0);
    // Six points, three on each plane, not all on one plane.
    let keep = [0usize, 3, 8, 13, 19, 22];
    scene.input.points = keep.iter().map(|&i| scene.input.points[i]).collect();
    assert_eq!(
        calibrate(&scene.input, &CalibrationOptions::default()),
        Err(CalibrationError::TooFewPoints {
            variant: TargetVariant::NonCoplanar,
            count: 6,
            required: 7
        })
    );
    let cam = coplanar_camera(20.0, [0.0, 0.0], 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pts = coplanar_points();
    let scene = synthesize_scene(
        &cam,
        &[pts[0], pts[3], pts[16], pts[23]],
        &[],
        0.0,
        &mut rng,
    );
    assert_eq!(
        calibrate(&scene.input, &CalibrationOptions::default()),
        Err(CalibrationError::TooFewPoints {
            variant: TargetVariant::Coplanar,
            count: 4,
            required: 5
        })
    );
}

#[test]
fn minimum_point_counts_calibrate() {
    // Seven non-coplanar points and five coplanar ones are enough (noise-free). Seven points
    // do not support the centre (VIF ≈ 8·10⁵), so the true centre is the given one here.
    let target = TwoPlaneTarget::report_default();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
    cam.truth.intrinsics.center_px = cam.given_center_px;
    let dots = target.points_mm();
    let seven: Vec<Point3<f64>> = [0usize, 3, 5, 10, 13, 17, 22]
        .iter()
        .map(|&i| dots[i])
        .collect();
    let scene = synthesize_scene(&cam, &seven, &[], 0.0, &mut rng);
    let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
    assert_eq!(cal.variant, TargetVariant::NonCoplanar);
    assert!(rel(cal.intrinsics.f_mm, cam.truth.intrinsics.f_mm) < 1e-6);
    assert!(rel(cal.intrinsics.kappa1, cam.truth.intrinsics.kappa1) < 1e-6);

    let cam = coplanar_camera(25.0, [0.0, 0.0], 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pts = coplanar_points();
    let five = [pts[0], pts[3], pts[9], pts[16], pts[23]];
    let scene = synthesize_scene(&cam, &five, &[], 0.0, &mut rng);
    let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
    assert!(rel(cal.intrinsics.f_mm, cam.truth.intrinsics.f_mm) < 1e-6);
}

#[test]
fn collinear_points_are_refused() {
    let (_, mut scene) = two_plane_scene(1, 0.0);
    for (i, p) in scene.input.points.iter_mut().enumerate() {
        p.world_mm = Point3::new(i as f64, 2.0 * i as f64, 0.5 * i as f64);
    }
    assert!(matches!(
        calibrate(&scene.input, &CalibrationOptions::default()),
        Err(CalibrationError::CollinearWorldPoints { .. })
    ));
    let (_, mut scene) = two_plane_scene(1, 0.0);
    for (i, p) in scene.input.points.iter_mut().enumerate() {
        p.image_px = Point2::new(100.0 + 10.0 * i as f64, 200.0 + 5.0 * i as f64);
    }
    assert!(matches!(
        calibrate(&scene.input, &CalibrationOptions::default()),
        Err(CalibrationError::CollinearImagePoints { .. })
    ));
}

#[test]
fn coplanar_target_parallel_to_the_image_plane_is_refused() {
    for tilt in [0.0, 0.5] {
        let cam = coplanar_camera(tilt, [0.0, 0.0], 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let scene = synthesize_scene(&cam, &coplanar_points(), &[], 0.0, &mut rng);
        match calibrate(&scene.input, &CalibrationOptions::default()) {
            Err(CalibrationError::TargetParallelToImage {
                tilt_deg,
                min_tilt_deg,
            }) => {
                assert!((tilt_deg - tilt).abs() < 0.05, "tilt {tilt_deg} vs {tilt}");
                assert_eq!(min_tilt_deg, 1.0);
            }
            other => panic!("tilt {tilt}: expected TargetParallelToImage, got {other:?}"),
        }
    }
    // Two planes parallel to the image plane are fine: depth comes from their separation.
    let target = TwoPlaneTarget::report_default();
    let mut cam = coplanar_camera(0.0, [0.0, 0.0], 1.0);
    cam.truth.t_mm.z = 150.0;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let scene = synthesize_scene(&cam, &target.points_mm(), &[], 0.0, &mut rng);
    let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
    assert!(rel(cal.intrinsics.f_mm, cam.truth.intrinsics.f_mm) < 1e-6);
}

#[test]
fn non_finite_and_invalid_input_is_refused() {
    let (_, scene) = two_plane_scene(1, 0.0);
    let mut bad = scene.input.clone();
    bad.points[3].world_mm.y = f64::NAN;
    match calibrate(&bad, &CalibrationOptions::default()) {
        Err(CalibrationError::NonFinite { field, .. }) => {
            assert_eq!(field, "points[3].world_mm[1]")
        }
        other => panic!("{other:?}"),
    }
    let mut bad = scene.input.clone();
    bad.points[0].image_px.x = f64::INFINITY;
    assert!(matches!(
        calibrate(&bad, &CalibrationOptions::default()),
        Err(CalibrationError::NonFinite { .. })
    ));
    let mut bad = scene.input.clone();
    bad.pixel_size_mm[1] = 0.0;
    assert!(matches!(
        calibrate(&bad, &CalibrationOptions::default()),
        Err(CalibrationError::InvalidInput { .. })
    ));
    let mut bad = scene.input.clone();
    bad.points[2].image_px.x = 700.0;
    assert!(matches!(
        calibrate(&bad, &CalibrationOptions::default()),
        Err(CalibrationError::PointOutsideImage { index: 2, .. })
    ));
}

#[test]
fn iteration_limit_reports_non_convergence_with_numbers() {
    let (_, scene) = two_plane_scene(1, 0.25);
    let options = CalibrationOptions {
        max_iterations: 1,
        ..CalibrationOptions::default()
    };
    match calibrate(&scene.input, &options) {
        Err(CalibrationError::NotConverged {
            iterations,
            rms_px,
            last_step_px,
        }) => {
            assert_eq!(iterations, 1);
            assert!(rms_px.is_finite() && rms_px > 0.0);
            assert!(last_step_px.is_finite() && last_step_px > 0.0);
        }
        other => panic!("expected NotConverged, got {other:?}"),
    }
}

/// Seeded Monte Carlo: one camera, 50 noise draws at σ = 0.25 px; the empirical spread of
/// f against the reported σ_f (and the pixel σ against the true one).
#[test]
fn covariance_matches_monte_carlo_spread_of_f() {
    let target = TwoPlaneTarget::report_default();
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
    let (mut fs, mut sigmas, mut sig_px) = (vec![], vec![], vec![]);
    for _ in 0..50 {
        let scene = synthesize_scene(&cam, &target.points_mm(), &[], 0.25, &mut rng);
        let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
        fs.push(cal.intrinsics.f_mm);
        sigmas.push(cal.sigma(model::P_F).unwrap());
        sig_px.push(cal.sigma_px.unwrap());
    }
    let n = fs.len() as f64;
    let mean_f = fs.iter().sum::<f64>() / n;
    let spread = (fs.iter().map(|f| (f - mean_f).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let reported = sigmas.iter().sum::<f64>() / n;
    let ratio = spread / reported;
    assert!(
        (1.0 / 1.5..1.5).contains(&ratio),
        "spread {spread} vs reported {reported}"
    );
    let mean_sig = sig_px.iter().sum::<f64>() / n;
    assert!((mean_sig - 0.25).abs() < 0.03, "σ_px estimate {mean_sig}");
    // Unbiased to within the Monte Carlo error (3 standard errors).
    let truth = cam.truth.intrinsics.f_mm;
    assert!((mean_f - truth).abs() < 3.0 * spread / n.sqrt() + 1e-3 * truth);
}

#[test]
fn held_out_error_is_near_the_noise_floor() {
    let (mut held, mut floor) = (0.0, 0.0);
    for seed in 0..10 {
        let (_, scene) = two_plane_scene(100 + seed, 0.25);
        let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
        let h = cal.held_out.unwrap();
        assert_eq!(h.per_point.len(), 46);
        held += h.object_err_mm.mean;
        floor += scene.noise_floor_heldout_mm.iter().sum::<f64>() / 46.0;
    }
    let ratio = held / floor;
    assert!((1.0..1.3).contains(&ratio), "held-out / floor = {ratio}");
}

/// Renders the two-plane target's dots through a camera (4×4 supersampling on each dot's rim,
/// white 215, black 35, noise σ = 2 grey levels), for the detection → calibration test.
fn render_target(cam: &CameraParams, target: &TwoPlaneTarget, rng: &mut ChaCha8Rng) -> Vec<u8> {
    let [w, h] = cam.intrinsics.image_size;
    let (w, h) = (w as usize, h as usize);
    let mut img = vec![215.0f64; w * h];
    let radius = 0.5 * target.dot_diameter_mm;
    let dots = target.points_mm();
    let normal = Vector3::z();
    for dot in &dots {
        let c = cam.project(dot).unwrap();
        // Image radii of the dot's rim: pixels clearly inside or outside skip supersampling.
        let rim: Vec<f64> = (0..16)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 16.0;
                let p = dot + Vector3::new(radius * a.cos(), radius * a.sin(), 0.0);
                (cam.project(&p).unwrap() - c).norm()
            })
            .collect();
        let r_min = rim.iter().copied().fold(f64::INFINITY, f64::min) - 1.5;
        let r_max = rim.iter().copied().fold(0.0, f64::max) + 1.5;
        let plane = Point3::new(0.0, 0.0, dot.z);
        for y in (c.y - r_max).max(0.0) as usize..((c.y + r_max) as usize + 2).min(h) {
            for x in (c.x - r_max).max(0.0) as usize..((c.x + r_max) as usize + 2).min(w) {
                let d = (Point2::new(x as f64, y as f64) - c).norm();
                let f = if d < r_min {
                    1.0
                } else if d > r_max {
                    0.0
                } else {
                    let mut dark = 0;
                    for sy in 0..4 {
                        for sx in 0..4 {
                            let px = Point2::new(
                                x as f64 - 0.5 + (sx as f64 + 0.5) / 4.0,
                                y as f64 - 0.5 + (sy as f64 + 0.5) / 4.0,
                            );
                            // Dots are far from the step between the planes, so only the
                            // dot's own plane matters here.
                            if let Some(p) = cam.back_project_to_plane(px, &plane, &normal)
                                && ((p.x - dot.x).powi(2) + (p.y - dot.y).powi(2)).sqrt() <= radius
                            {
                                dark += 1;
                            }
                        }
                    }
                    dark as f64 / 16.0
                };
                img[y * w + x] = 215.0 * (1.0 - f) + 35.0 * f;
            }
        }
    }
    img.iter()
        .map(|v| (v + 2.0 * synth::gaussian(rng)).round().clamp(0.0, 255.0) as u8)
        .collect()
}

#[test]
fn rendered_target_is_detected_and_calibrated() {
    let target = TwoPlaneTarget::report_default();
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
    let img = render_target(&cam.truth, &target, &mut rng);
    // Predictions from the nominal intrinsics at the true pose (what the guided job knows).
    let nominal = CameraParams {
        intrinsics: crate::engine::camera::TsaiIntrinsics::nominal(),
        ..cam.truth
    };
    let dots = target.points_mm();
    let predicted: Vec<Point2<f64>> = dots.iter().map(|p| nominal.project(p).unwrap()).collect();
    let [w, h] = cam.truth.intrinsics.image_size;
    let found = detect_target_points(w, h, &img, &predicted).unwrap();
    let mut points = Vec::new();
    for (p, f) in dots.iter().zip(&found) {
        let f = f.expect("every dot detected");
        let truth = cam.truth.project(p).unwrap();
        assert!((f - truth).norm() < 0.15, "centroid {f:?} vs {truth:?}");
        points.push(CalibrationPoint {
            world_mm: *p,
            image_px: f,
        });
    }
    let input = CalibrationInput {
        image_size: [w, h],
        center_px: cam.given_center_px,
        pixel_size_mm: cam.truth.intrinsics.pixel_size_mm,
        points,
        held_out: Vec::new(),
    };
    let cal = calibrate(&input, &CalibrationOptions::default()).unwrap();
    assert!(cal.residuals.rms_px < 0.15, "rms {}", cal.residuals.rms_px);
    let sigma_f = cal.sigma(model::P_F).unwrap();
    let err_f = (cal.intrinsics.f_mm - cam.truth.intrinsics.f_mm).abs();
    assert!(
        err_f < 4.0 * sigma_f + 1e-3,
        "f error {err_f} vs σ {sigma_f}"
    );
    assert!(cal.residuals.object_err_mm.mean < 0.03);
}

/// The joint refinement of several views ([`refine_views`]) on views drawn as
/// [`draw_synthetic_camera`] draws them (moved from `engine::calibration::multiview`).
mod multiview {
    use super::super::calibration::{draw_synthetic_camera, gaussian};
    use crate::engine::calibration::model::CameraParams;
    use crate::engine::calibration::*;
    use nalgebra::{Point2, Rotation3, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const FREE: SharedIntrinsics = SharedIntrinsics {
        kappa2: true,
        sx: true,
        center: true,
    };

    /// `n` views of the report's target by one camera (each view's pose drawn as
    /// [`draw_synthetic_camera`] draws it, tilted up to 15°), pixels with noise `sigma_px`;
    /// starts perturbed from the truth (poses by ~0.5°/1 mm, f by 1 %, centre by 3 px).
    fn views(seed: u64, n: usize, sigma_px: f64) -> (Vec<CameraParams>, Vec<ViewPoints>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let target = TwoPlaneTarget::report_default();
        let first = draw_synthetic_camera(&mut rng, &target, 15f64.to_radians()).truth;
        let mut truths = Vec::new();
        let mut out = Vec::new();
        for v in 0..n {
            let mut cam = if v == 0 {
                first
            } else {
                draw_synthetic_camera(&mut rng, &target, 15f64.to_radians()).truth
            };
            cam.intrinsics = first.intrinsics;
            let points = target
                .points_mm()
                .into_iter()
                .map(|w| {
                    let px = cam.project(&w).unwrap();
                    CalibrationPoint {
                        world_mm: w,
                        image_px: Point2::new(
                            px.x + sigma_px * gaussian(&mut rng),
                            px.y + sigma_px * gaussian(&mut rng),
                        ),
                    }
                })
                .collect();
            let mut start = cam;
            start.rotation = Rotation3::new(Vector3::new(0.008, -0.006, 0.004)) * cam.rotation;
            start.t_mm += Vector3::new(1.0, -0.7, 0.8);
            start.intrinsics.f_mm *= 1.01;
            start.intrinsics.center_px[0] += 3.0;
            start.intrinsics.center_px[1] -= 2.0;
            start.intrinsics.kappa2 = 0.0;
            truths.push(cam);
            out.push(ViewPoints { start, points });
        }
        (truths, out)
    }

    #[test]
    fn noise_free_views_recover_the_camera_and_every_pose() {
        for seed in 0..5 {
            let (truths, input) = views(seed, 8, 0.0);
            let r = refine_views(&input, FREE).unwrap();
            let (k, t) = (r.intrinsics, truths[0].intrinsics);
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
            assert!(
                rel(k.f_mm, t.f_mm) < 1e-6,
                "seed {seed}: f {} vs {}",
                k.f_mm,
                t.f_mm
            );
            assert!(rel(k.kappa1, t.kappa1) < 1e-6, "seed {seed}: κ1");
            assert!(rel(k.sx, t.sx) < 1e-6, "seed {seed}: sx");
            assert!((k.kappa2 - t.kappa2).abs() < 1e-9, "seed {seed}: κ2");
            for c in 0..2 {
                assert!(
                    (k.center_px[c] - t.center_px[c]).abs() < 1e-6,
                    "seed {seed}: centre"
                );
            }
            for (v, truth) in r.views.iter().zip(&truths) {
                let dt = (v.camera_from_world.translation.vector * 1e3 - truth.t_mm).norm();
                let rot = v.camera_from_world.rotation.to_rotation_matrix();
                let dr = (rot.matrix() - truth.rotation.matrix()).norm();
                assert!(
                    dt < 1e-6 && dr < 1e-9,
                    "seed {seed}: pose off by {dt} mm, {dr}"
                );
                assert!(v.rms_px < 1e-8);
            }
        }
    }

    /// The reported σ of f and of each pose is what the spread over noisy repetitions shows,
    /// and the joint f is several times tighter than one view's (the f–Tz valley closed).
    #[test]
    fn covariance_matches_the_spread_over_noisy_repetitions() {
        let sigma_px = 0.1;
        let (truths, clean) = views(7, 8, 0.0);
        let t = truths[0].intrinsics;
        let (mut f_sq, mut f_var, mut tz_sq, mut tz_var) = (0.0, 0.0, 0.0, 0.0);
        let runs = 60;
        for run in 0..runs {
            // Same cameras, fresh noise per run.
            let mut input = clean.clone();
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + run);
            for view in &mut input {
                for p in &mut view.points {
                    p.image_px.x += sigma_px * gaussian(&mut rng);
                    p.image_px.y += sigma_px * gaussian(&mut rng);
                }
            }
            let r = refine_views(&input, FREE).unwrap();
            f_sq += (r.intrinsics.f_mm - t.f_mm).powi(2);
            f_var += r.f_sigma_mm.powi(2);
            let v = &r.views[3];
            tz_sq += (v.camera_from_world.translation.z - truths[3].t_mm.z * 1e-3).powi(2);
            tz_var += v.covariance[(5, 5)];
            assert!(
                (r.sigma_px / sigma_px - 1.0).abs() < 0.2,
                "σ {}",
                r.sigma_px
            );
        }
        let f_ratio = (f_sq / f_var).sqrt();
        let tz_ratio = (tz_sq / tz_var).sqrt();
        assert!((0.7..1.4).contains(&f_ratio), "f error / σ = {f_ratio}");
        assert!((0.7..1.4).contains(&tz_ratio), "Tz error / σ = {tz_ratio}");
        // One view alone, same noise: its own calibration's σ of f.
        let (_, one) = views(7, 1, sigma_px);
        let single = crate::engine::calibration::calibrate(
            &crate::engine::calibration::CalibrationInput {
                image_size: t.image_size,
                center_px: crate::engine::camera::TsaiIntrinsics::nominal().center_px,
                pixel_size_mm: t.pixel_size_mm,
                points: one[0].points.clone(),
                held_out: Vec::new(),
            },
            &crate::engine::calibration::CalibrationOptions::default(),
        )
        .unwrap();
        let single_sigma = single.sigma(super::P_F).unwrap();
        let joint_sigma = (f_var / runs as f64).sqrt();
        assert!(
            joint_sigma * 2.0 < single_sigma,
            "joint σf {joint_sigma} vs one view's {single_sigma}"
        );
    }

    #[test]
    fn too_few_views_or_points_are_refused() {
        let (_, input) = views(1, 3, 0.0);
        assert!(matches!(
            refine_views(&input[..1], FREE),
            Err(CalibrationError::Degenerate { .. })
        ));
        let mut short = input.clone();
        short[1].points.truncate(5);
        assert!(matches!(
            refine_views(&short, FREE),
            Err(CalibrationError::TooFewPoints { count: 5, .. })
        ));
        let mut behind = input;
        behind[2].start.t_mm.z = -200.0;
        assert_eq!(
            refine_views(&behind, FREE),
            Err(CalibrationError::StartNotEvaluable)
        );
    }
}

/// Hand–eye on calibrations of synthetic scenes (moved from `engine::calibration::hand_eye`).
mod hand_eye {
    use crate::engine::calibration::test_support::{pose_error, random_iso};
    use crate::engine::calibration::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// End to end: the camera on the flange calibrated from noisy pixels at eight arm poses
    /// (the same camera each time), then hand–eye on those calibrations.
    #[test]
    fn recovers_flange_from_camera_from_real_calibrations() {
        use super::super::calibration::{draw_synthetic_camera, synthesize_scene};
        use crate::engine::calibration::{CalibrationOptions, TwoPlaneTarget, calibrate};
        let target = TwoPlaneTarget::report_default();
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        let flange_from_camera = random_iso(&mut rng, 0.3, 0.08);
        let base_from_world =
            Isometry3::translation(0.9, 0.0, 0.3) * random_iso(&mut rng, 3.0, 0.05);
        let first = draw_synthetic_camera(&mut rng, &target, 15f64.to_radians());
        let mut obs = Vec::new();
        for _ in 0..8 {
            let mut cam = draw_synthetic_camera(&mut rng, &target, 15f64.to_radians());
            cam.truth.intrinsics = first.truth.intrinsics;
            let scene = synthesize_scene(&cam, &target.points_mm(), &[], 0.25, &mut rng);
            let cal = calibrate(&scene.input, &CalibrationOptions::default()).unwrap();
            let camera_from_world_m = Isometry3::from_parts(
                Translation3::from(cam.truth.t_mm * 1e-3),
                UnitQuaternion::from_rotation_matrix(&cam.truth.rotation),
            );
            let base_from_flange =
                base_from_world * camera_from_world_m.inverse() * flange_from_camera.inverse();
            obs.push(HandEyeObservation::from_calibration(base_from_flange, &cal).unwrap());
        }
        let he = solve_hand_eye(&obs).unwrap();
        let e = pose_error(&he.flange_from_camera, &flange_from_camera);
        let info = he.flange_from_camera_covariance.try_inverse().unwrap();
        let nees = (e.transpose() * info * e)[(0, 0)];
        // χ²(6) 99.9 % point: 22.5.
        assert!(nees < 22.5, "NEES {nees}, error {e}");
        assert!(
            e.fixed_rows::<3>(3).norm() < 5e-3,
            "translation error {} m",
            e.fixed_rows::<3>(3).norm()
        );
        assert!(
            e.fixed_rows::<3>(0).norm() < 0.01,
            "rotation error {} rad",
            e.fixed_rows::<3>(0).norm()
        );
    }
}
