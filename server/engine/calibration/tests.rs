//! Tests of the calibration driver on synthetic data.

use super::*;
use nalgebra::{Point3, Rotation3, Vector3};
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

/// Garbage in (random correspondences, random point counts): an error or a result, never a
/// panic, and never a non-finite number in a result.
#[test]
fn random_input_never_panics() {
    use rand::RngExt;
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for _ in 0..40 {
        let n = rng.random_range(0..30);
        let points = (0..n)
            .map(|_| CalibrationPoint {
                world_mm: Point3::new(
                    rng.random_range(-50.0..50.0),
                    rng.random_range(-50.0..50.0),
                    if rng.random::<f64>() < 0.5 {
                        0.0
                    } else {
                        rng.random_range(-20.0..20.0)
                    },
                ),
                image_px: Point2::new(rng.random_range(0.0..639.0), rng.random_range(0.0..479.0)),
            })
            .collect();
        let input = CalibrationInput {
            image_size: [640, 480],
            center_px: [319.5, 239.5],
            pixel_size_mm: [0.0074, 0.0074],
            points,
            held_out: Vec::new(),
        };
        if let Ok(cal) = calibrate(&input, &CalibrationOptions::default()) {
            let k = cal.intrinsics;
            assert!(
                [k.f_mm, k.kappa1, k.kappa2, k.sx, cal.residuals.rms_px]
                    .iter()
                    .all(|v| v.is_finite())
            );
        }
    }
}
