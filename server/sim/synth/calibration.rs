//! Seeded synthetic calibration scenes: a camera drawn around [`TsaiIntrinsics::nominal`]
//! viewing the two-plane target at about 6 in (152 mm), with Gaussian pixel noise. Used by the
//! tests and the calibration benchmark; pure (randomness only from the generator passed in).
//!
//! Frames and units as in [`crate::engine::calibration`]: `camera_from_world` with world =
//! target frame, mm; pixels px.

use nalgebra::{Point2, Point3, Rotation3, Unit, Vector3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::engine::calibration::{
    CalibrationInput, CalibrationPoint, CameraParams, TwoPlaneTarget,
};
use crate::engine::camera::TsaiIntrinsics;

/// A drawn camera: the truth, and the nominal centre a calibration is given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticCamera {
    /// True pose and intrinsics.
    pub truth: CameraParams,
    /// The centre handed to the calibration (the nominal one), px.
    pub given_center_px: [f64; 2],
}

/// A synthetic scene: the calibration input (noisy pixels) and the truth behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScene {
    /// Input to [`crate::engine::calibration::calibrate`], held-out points included.
    pub input: CalibrationInput,
    /// Noise-free pixels of the fit points.
    pub true_pixels: Vec<Point2<f64>>,
    /// Object-space error of each held-out point when its noisy pixel is back-projected
    /// through the TRUE camera onto its plane, mm: the floor the pixel noise alone sets.
    pub noise_floor_heldout_mm: Vec<f64>,
}

/// One standard normal deviate (Box–Muller).
pub fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Draws a camera around the nominal one: f ±5 %, κ1 ∈ [1.5, 2.5]·10⁻³ /mm², κ2 ∈ ±5·10⁻⁵
/// /mm⁴, sx ±1 %, centre ±5 px from nominal; the target centre (0, 0, 10) mm about 152 mm
/// (±5) ahead, ±3 mm off axis, tilted by up to `max_tilt_rad` about a random axis in the
/// image plane and rolled by up to ±3°. Redraws (up to 100 times) until every dot and
/// held-out point of the target lies at least 10 px inside the image.
pub fn draw_synthetic_camera(
    rng: &mut ChaCha8Rng,
    target: &TwoPlaneTarget,
    max_tilt_rad: f64,
) -> SyntheticCamera {
    let nominal = TsaiIntrinsics::nominal();
    let mut last = None;
    for _ in 0..100 {
        let mut k = nominal;
        k.f_mm = nominal.f_mm * (1.0 + rng.random_range(-0.05..0.05));
        k.kappa1 = rng.random_range(1.5e-3..2.5e-3);
        k.kappa2 = rng.random_range(-5e-5..5e-5);
        k.sx = 1.0 + rng.random_range(-0.01..0.01);
        k.center_px = [
            nominal.center_px[0] + rng.random_range(-5.0..5.0),
            nominal.center_px[1] + rng.random_range(-5.0..5.0),
        ];
        let axis_angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let tilt = rng.random_range(0.0..=max_tilt_rad.max(0.0));
        let roll = rng.random_range(-3f64..3.0).to_radians();
        let axis = Unit::new_normalize(Vector3::new(axis_angle.cos(), axis_angle.sin(), 0.0));
        // Target z toward the camera: a half turn about x maps it to −z of the camera.
        let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
            * Rotation3::from_axis_angle(&axis, tilt)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let centre_in_camera = Vector3::new(
            rng.random_range(-3.0..3.0),
            rng.random_range(-3.0..3.0),
            152.0 + rng.random_range(-5.0..5.0),
        );
        let t_mm = centre_in_camera - rotation * Vector3::new(0.0, 0.0, 10.0);
        let cam = SyntheticCamera {
            truth: CameraParams {
                rotation,
                t_mm,
                intrinsics: k,
            },
            given_center_px: nominal.center_px,
        };
        let inside = target
            .points_mm()
            .iter()
            .chain(target.held_out_points_mm().iter())
            .all(|p| {
                cam.truth.project(p).is_some_and(|px| {
                    px.x >= 10.0
                        && px.y >= 10.0
                        && px.x <= k.image_size[0] as f64 - 10.0
                        && px.y <= k.image_size[1] as f64 - 10.0
                })
            });
        if inside {
            return cam;
        }
        last = Some(cam);
    }
    last.unwrap_or(SyntheticCamera {
        truth: CameraParams {
            rotation: Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            t_mm: Vector3::new(0.0, 0.0, 162.0),
            intrinsics: nominal,
        },
        given_center_px: nominal.center_px,
    })
}

/// Projects the fit points and the held-out points through the true camera, adds Gaussian
/// noise of `noise_px` per pixel coordinate, and computes the held-out noise floor. A point
/// that does not project is left out (none does for cameras from [`draw_synthetic_camera`]).
pub fn synthesize_scene(
    camera: &SyntheticCamera,
    fit_points_mm: &[Point3<f64>],
    held_out_mm: &[Point3<f64>],
    noise_px: f64,
    rng: &mut ChaCha8Rng,
) -> SyntheticScene {
    let truth = &camera.truth;
    let mut noisy = |p: &Point3<f64>| -> Option<(Point2<f64>, Point2<f64>)> {
        let px = truth.project(p)?;
        let n = Point2::new(
            px.x + noise_px * gaussian(rng),
            px.y + noise_px * gaussian(rng),
        );
        Some((px, n))
    };
    let mut points = Vec::new();
    let mut true_pixels = Vec::new();
    for p in fit_points_mm {
        if let Some((t, n)) = noisy(p) {
            points.push(CalibrationPoint {
                world_mm: *p,
                image_px: n,
            });
            true_pixels.push(t);
        }
    }
    let mut held_out = Vec::new();
    let mut floor = Vec::new();
    for p in held_out_mm {
        if let Some((_, n)) = noisy(p) {
            held_out.push(CalibrationPoint {
                world_mm: *p,
                image_px: n,
            });
            if let Some(b) = truth.back_project_to_plane(n, p, &Vector3::z()) {
                floor.push((b - p).norm());
            }
        }
    }
    let k = truth.intrinsics;
    SyntheticScene {
        input: CalibrationInput {
            image_size: k.image_size,
            center_px: camera.given_center_px,
            pixel_size_mm: k.pixel_size_mm,
            points,
            held_out,
        },
        true_pixels,
        noise_floor_heldout_mm: floor,
    }
}
