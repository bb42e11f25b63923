//! Tests of the calibration driver on random input. Its tests on synthetic scenes with known
//! truth live with their generator (`sim::synth::calibration_tests`).

use super::*;
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
