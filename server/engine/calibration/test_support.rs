//! Seeded draws shared by the calibration tests, here and in the simulator's tests of its
//! synthetic scenes (compiled for tests only). Metres and radians.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// One standard normal deviate (Box–Muller), drawn as the simulator's synthetic scenes draw it.
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A random pose: rotation by up to `rot_rad` about a random axis, translation up to
/// `trans_m` along each axis.
pub(crate) fn random_iso(rng: &mut ChaCha8Rng, rot_rad: f64, trans_m: f64) -> Isometry3<f64> {
    let axis = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)).normalize();
    let angle = rng.random_range(-rot_rad..rot_rad);
    Isometry3::from_parts(
        Translation3::new(
            rng.random_range(-trans_m..trans_m),
            rng.random_range(-trans_m..trans_m),
            rng.random_range(-trans_m..trans_m),
        ),
        UnitQuaternion::from_scaled_axis(axis * angle),
    )
}

/// The error of pose `a` against `b`: rotation vector of `a·b⁻¹` (rad), then the translation
/// difference (m).
pub(crate) fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Vector6<f64> {
    let rot = (a.rotation * b.rotation.inverse()).scaled_axis();
    let t = a.translation.vector - b.translation.vector;
    Vector6::new(rot.x, rot.y, rot.z, t.x, t.y, t.z)
}
