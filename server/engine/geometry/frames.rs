//! Frame conventions shared by the engine.
//!
//! Transforms are `nalgebra::Isometry3<f64>` named `a_from_b`: they map coordinates in frame b
//! to frame a, so they chain right to left. Frames: `base` (arm base, z up), `flange`, `plate`
//! (end-effector plate: origin at the centre of its face, z along the face normal towards the
//! tubesheet), `camera` (x right, y down along image rows, z along the optical axis), `range_i`,
//! and `tubesheet` (origin on the face at hole row 1 column 1, z along the face normal pointing
//! into the tubes, x along the columns, y along the rows away from the divider).
//!
//! Attitude of the tubesheet: the report's RPY, restricted to the two observable angles. The
//! rotation `base_from_tubesheet` (without the nominal yaw) is `Rx(roll) · Ry(pitch)`, so the
//! face normal in the base frame is `n = Rx(roll)·Ry(pitch)·ẑ =
//! (sin pitch, −sin roll·cos pitch, cos roll·cos pitch)`.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

/// `Rx(roll) · Ry(pitch) · Rz(yaw)`: the attitude of the tubesheet in the base frame.
pub fn attitude_rotation(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), roll_rad)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch_rad)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

/// The face normal (base frame) for a roll and pitch, as in [`attitude_rotation`].
pub fn normal_from_rpy(roll_rad: f64, pitch_rad: f64) -> Vector3<f64> {
    Vector3::new(
        pitch_rad.sin(),
        -roll_rad.sin() * pitch_rad.cos(),
        roll_rad.cos() * pitch_rad.cos(),
    )
}

/// Roll and pitch of a face normal (the report's figure 4), inverse of [`normal_from_rpy`].
/// Returns `None` for a zero or non-finite vector, or one pointing down (z ≤ 0), for which the
/// convention does not apply.
pub fn rpy_from_normal(n: &Vector3<f64>) -> Option<(f64, f64)> {
    let n = n.try_normalize(1e-12)?;
    if !n.iter().all(|v| v.is_finite()) || n.z <= 0.0 {
        return None;
    }
    let pitch = n.x.clamp(-1.0, 1.0).asin();
    let roll = (-n.y).atan2(n.z);
    Some((roll, pitch))
}

/// Rotation about z by `yaw_rad` as a matrix (for in-plane layouts).
pub fn rot_z(yaw_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn normal_matches_rotation_and_round_trips() {
        for &(r, p) in &[(0.0, 0.0), (0.03, -0.02), (-0.05, 0.04), (0.5, 0.3)] {
            let n = normal_from_rpy(r, p);
            let n_rot = attitude_rotation(r, p, 0.7) * Vector3::z();
            assert_relative_eq!(n, n_rot, epsilon = 1e-14);
            let (r2, p2) = rpy_from_normal(&n).unwrap();
            assert_relative_eq!(r, r2, epsilon = 1e-14);
            assert_relative_eq!(p, p2, epsilon = 1e-14);
        }
    }

    #[test]
    fn degenerate_normals_have_no_rpy() {
        assert!(rpy_from_normal(&Vector3::zeros()).is_none());
        assert!(rpy_from_normal(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(rpy_from_normal(&Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
    }
}
