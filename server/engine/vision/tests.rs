//! Tests of the edge detector and the detectors' input checks on synthetic images with known
//! truth. The whole pipeline's tests on the simulator's synthetic tubesheet views live with
//! their generator (`sim::synth::vision_tests`).

use super::*;
use nalgebra::Isometry3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Anti-aliased image of `inside(x, y)` (dark 30) on bright 200, by 8×8 supersampling, plus
/// Gaussian noise of `noise` grey levels.
fn render(w: usize, h: usize, noise: f64, seed: u64, inside: impl Fn(f64, f64) -> bool) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut cov = 0.0;
            for sy in 0..8 {
                for sx in 0..8 {
                    let px = x as f64 + (sx as f64 + 0.5) / 8.0 - 0.5;
                    let py = y as f64 + (sy as f64 + 0.5) / 8.0 - 0.5;
                    if inside(px, py) {
                        cov += 1.0 / 64.0;
                    }
                }
            }
            let g = 200.0 - 170.0 * cov + noise * gauss(&mut rng);
            out[y * w + x] = g.round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

fn p95(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * 0.95).round() as usize]
}

#[test]
fn straight_steps_located_to_a_fifth_of_a_pixel() {
    // Lines through (60.3, 50.0) at several angles; dark on the side the normal points away
    // from. Distance of each edge point to the line, away from the image border.
    for (k, deg) in [0.0f64, 10.0, 30.0, 45.0, 63.0, 90.0].iter().enumerate() {
        let a = deg.to_radians();
        let (nx, ny) = (a.cos(), a.sin());
        let (x0, y0) = (60.3, 50.0);
        for noise in [0.0, 3.0] {
            let img = render(120, 100, noise, k as u64, |x, y| {
                (x - x0) * nx + (y - y0) * ny < 0.0
            });
            let g = GrayImage::new(120, 100, &img).unwrap();
            let (edges, _) = detect_edges(&g, &CannyParams::default(), false).unwrap();
            let errs: Vec<f64> = edges
                .iter()
                .filter(|e| inside(e.x_px, e.y_px, 120.0, 100.0, 10.0))
                .map(|e| ((e.x_px - x0) * nx + (e.y_px - y0) * ny).abs())
                .collect();
            assert!(
                errs.len() > 40,
                "angle {deg} noise {noise}: {} points",
                errs.len()
            );
            let worst = p95(errs.clone());
            let limit = if noise == 0.0 { 0.05 } else { 0.2 };
            assert!(
                worst < limit,
                "angle {deg} noise {noise}: p95 {worst} px over {} points",
                errs.len()
            );
            // Normals point from dark to bright.
            for e in &edges {
                if inside(e.x_px, e.y_px, 120.0, 100.0, 10.0) {
                    assert!(e.nx * nx + e.ny * ny > 0.95, "normal {e:?}");
                }
            }
        }
    }
}

#[test]
fn circle_edges_located_to_a_fifth_of_a_pixel() {
    let (cx, cy, r) = (80.3, 70.6, 40.5);
    for noise in [0.0, 3.0] {
        let img = render(160, 140, noise, 11, |x, y| (x - cx).hypot(y - cy) < r);
        let g = GrayImage::new(160, 140, &img).unwrap();
        let (edges, _) = detect_edges(&g, &CannyParams::default(), false).unwrap();
        let errs: Vec<f64> = edges
            .iter()
            .map(|e| ((e.x_px - cx).hypot(e.y_px - cy) - r).abs())
            .collect();
        assert!(errs.len() > 200, "{} points", errs.len());
        let worst = errs.iter().cloned().fold(0.0, f64::max);
        assert!(worst < 0.2, "noise {noise}: worst {worst} px");
    }
}

#[test]
fn noise_alone_gives_no_edges_and_no_holes() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (w, h) = (320, 240);
    // Plate with a lighting ramp and noise of σ = 4.
    let img: Vec<u8> = (0..w * h)
        .map(|i| {
            let x = (i % w) as f64;
            (150.0 + 0.1 * x + 4.0 * gauss(&mut rng)).round() as u8
        })
        .collect();
    let g = GrayImage::new(w, h, &img).unwrap();
    let (edges, stats) = detect_edges(&g, &CannyParams::default(), false).unwrap();
    assert!(edges.len() < 10, "{} edges, {stats:?}", edges.len());
    assert!(
        detect_holes_image(&g, &ImageDetectParams::default())
            .unwrap()
            .is_empty()
    );
    // A flat image: no edges, no holes, no error.
    let flat = vec![128u8; w * h];
    let g = GrayImage::new(w, h, &flat).unwrap();
    assert!(
        detect_holes_image(&g, &ImageDetectParams::default())
            .unwrap()
            .is_empty()
    );
}

#[test]
fn bad_inputs_are_errors() {
    let buf = vec![0u8; 100];
    assert!(matches!(
        GrayImage::new(0, 10, &buf),
        Err(VisionError::EmptyImage { .. })
    ));
    assert!(matches!(
        GrayImage::new(10, 11, &buf),
        Err(VisionError::BufferLength {
            len: 100,
            expected: 110,
            ..
        })
    ));
    let g = GrayImage::new(10, 10, &buf).unwrap();
    for (a, b) in [
        (50.0, 40.0),
        (-1.0, 10.0),
        (f64::NAN, 10.0),
        (1.0, f64::INFINITY),
        (1.0, 1e6),
    ] {
        let p = ImageDetectParams {
            radius_min_px: a,
            radius_max_px: b,
            ..Default::default()
        };
        assert!(
            matches!(
                detect_holes_image(&g, &p),
                Err(VisionError::RadiusRange { .. })
            ),
            "{a} {b}"
        );
    }
    let mut p = ImageDetectParams::default();
    p.search.canny.sigma_px = f64::NAN;
    assert!(matches!(
        detect_holes_image(&g, &p),
        Err(VisionError::BadParameter {
            name: "canny.sigma_px",
            ..
        })
    ));
    let mut p = ImageDetectParams::default();
    p.search.canny.window_px = Some(12);
    assert!(detect_holes_image(&g, &p).is_err());
    let mut p = ImageDetectParams::default();
    p.search.canny.thresholds = Thresholds::Fixed {
        low: 10.0,
        high: 5.0,
    };
    assert!(detect_holes_image(&g, &p).is_err());
    let mut p = ImageDetectParams::default();
    p.search.min_support = f64::NAN;
    assert!(detect_holes_image(&g, &p).is_err());
    // Plane mode: camera size mismatch, NaN camera, plane behind the camera, NaN pose.
    let cam = crate::engine::camera::TsaiIntrinsics::nominal();
    let pose = Isometry3::translation(0.0, 0.0, -0.15);
    let pp = PlaneDetectParams::default();
    assert!(matches!(
        detect_holes_plane(&g, &cam, &pose, &pp),
        Err(VisionError::CameraImageMismatch { .. })
    ));
    let big = vec![100u8; 640 * 480];
    let gb = GrayImage::new(640, 480, &big).unwrap();
    assert!(
        detect_holes_plane(&gb, &cam, &pose, &pp)
            .unwrap()
            .is_empty()
    );
    let mut bad_cam = cam;
    bad_cam.f_mm = f64::NAN;
    assert!(detect_holes_plane(&gb, &bad_cam, &pose, &pp).is_err());
    let behind = Isometry3::translation(0.0, 0.0, 0.15);
    assert!(matches!(
        detect_holes_plane(&gb, &cam, &behind, &pp),
        Err(VisionError::PlaneNotInView { .. })
    ));
    let nan_pose = Isometry3::translation(f64::NAN, 0.0, -0.15);
    assert!(detect_holes_plane(&gb, &cam, &nan_pose, &pp).is_err());
    let pr = PlaneDetectParams {
        radius_min_m: 0.01,
        radius_max_m: 0.005,
        ..Default::default()
    };
    assert!(matches!(
        detect_holes_plane(&gb, &cam, &pose, &pr),
        Err(VisionError::RadiusRange { .. })
    ));
}
