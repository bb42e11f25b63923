//! A copy of an arm with kinematic errors: joint zero offsets and link length errors, as a real
//! arm has and its nominal model does not (the simulator's true arm). Also the chain lookups
//! the collision checker needs.

use nalgebra::UnitQuaternion;

use super::error::KinematicsError;
use super::model::{ArmModel, Motion};
use super::{JOINT_COUNT, Joints};

impl ArmModel {
    /// This arm with errors: joint `i`'s zero is turned by `joint_zero_offsets_rad[i]` (so the
    /// arm that reports `q` really stands at `q + offset`), and each URDF joint origin's offset
    /// from its parent is lengthened by `segment_length_errors_m[k]` along itself (segments in
    /// chain order; missing entries count as 0). Offsets of a few hundredths of a degree and
    /// lengths of tenths of a millimetre are what a calibrated industrial arm carries.
    pub fn with_errors(
        &self,
        joint_zero_offsets_rad: &Joints,
        segment_length_errors_m: &[f64],
    ) -> Result<ArmModel, KinematicsError> {
        let mut arm = self.clone();
        for (k, s) in arm.segments.iter_mut().enumerate() {
            let t = s.parent_from_joint.translation.vector;
            if let Some(&e) = segment_length_errors_m.get(k)
                && let Some(dir) = t.try_normalize(1e-9)
            {
                s.parent_from_joint.translation.vector = t + dir * e;
            }
            if let Motion::Revolute { index, axis } = s.motion {
                s.parent_from_joint *=
                    UnitQuaternion::from_axis_angle(&axis, joint_zero_offsets_rad[index]);
            }
        }
        arm.length_scale_m = arm
            .segments
            .iter()
            .map(|s| s.parent_from_joint.translation.vector.norm())
            .sum::<f64>()
            .max(1e-3);
        let (axes, points, tip) = arm.screw_axes(&[0.0; JOINT_COUNT]);
        arm.axes_in_base = axes;
        arm.axis_points_in_base = points;
        arm.base_from_tip_zero = tip;
        arm.analytic = super::analytic::detect(&arm);
        Ok(arm)
    }

    /// For each joint, the index (in [`ArmModel::links`]) of the link it moves.
    pub fn joint_child_links(&self) -> [usize; JOINT_COUNT] {
        let mut out = [0; JOINT_COUNT];
        for (k, s) in self.segments.iter().enumerate() {
            if let Motion::Revolute { index, .. } = s.motion {
                out[index] = k + 1;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> ArmModel {
        ArmModel::from_urdf_str(include_str!("../../assets/merlin.urdf"), "flange").unwrap()
    }

    #[test]
    fn zero_errors_change_nothing_and_errors_move_the_tip() {
        let a = arm();
        let q = [0.3, -0.4, 0.9, 0.2, 0.7, -0.5];
        let same = a.with_errors(&[0.0; 6], &[]).unwrap();
        assert!(
            (same.forward(&q).translation.vector - a.forward(&q).translation.vector).norm() < 1e-15
        );
        let mut off = [0.0; 6];
        off[1] = 0.03f64.to_radians();
        let bent = a.with_errors(&off, &[0.0003; 16]).unwrap();
        let d = (bent.forward(&q).translation.vector - a.forward(&q).translation.vector).norm();
        // 0.03° at about a metre of reach is about half a millimetre, plus the lengths.
        assert!(d > 1e-4 && d < 5e-3, "{d}");
        // A zero offset is the same as commanding q + offset on the nominal arm.
        let mut q2 = q;
        q2[1] += off[1];
        let a_off = a.with_errors(&off, &[]).unwrap();
        assert!(
            (a_off.forward(&q).translation.vector - a.forward(&q2).translation.vector).norm()
                < 1e-12
        );
    }

    #[test]
    fn joint_child_links_are_increasing() {
        let l = arm().joint_child_links();
        assert!(l.windows(2).all(|w| w[0] < w[1]), "{l:?}");
    }
}
