//! The arm model: the serial chain root -> tip, forward kinematics, geometric Jacobians, joint
//! limits and the link geometry primitives (built from URDF by [`super::urdf`]).
//!
//! Frames: `base` = the URDF root link. Every URDF joint contributes
//! `parent_from_child = origin(xyz, rpy) * rotation(axis, q)` (URDF spec; rpy is fixed-axis
//! roll about x, then pitch about y, then yaw about z, i.e. `R = Rz(yaw) Ry(pitch) Rx(roll)`).
//! Units: metres, radians.

use nalgebra::{Isometry3, Matrix6, Point3, Unit, UnitQuaternion, Vector3};
use serde::Serialize;

use super::error::KinematicsError;
use super::{JOINT_COUNT, Joints};

/// One revolute joint of the arm, with its limits as read from the URDF.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RevoluteJoint {
    /// URDF joint name.
    pub name: String,
    /// Lower position limit, rad.
    pub lower_rad: f64,
    /// Upper position limit, rad.
    pub upper_rad: f64,
    /// Velocity limit, rad/s.
    pub velocity_rad_s: f64,
    /// Effort limit, N·m (0 when the URDF leaves it out).
    pub effort_n_m: f64,
}

/// A convex collision or visual primitive in its own shape frame.
///
/// Conventions follow URDF: a box is centred on the shape frame's origin; a cylinder is
/// centred on the origin with its axis along the shape frame's **z** axis (parry's
/// `Cylinder` is along its y axis: place it with
/// `link_from_shape * Rotation(x, +90 deg)`, see [`LinkShape::link_from_y_axis_shape`]);
/// a sphere is centred on the origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Primitive {
    /// A box with these half extents along the shape frame's x, y, z, metres.
    Box {
        /// Half extents, metres.
        half_extents_m: Vector3<f64>,
    },
    /// A cylinder along the shape frame's z axis.
    Cylinder {
        /// Radius, metres.
        radius_m: f64,
        /// Half of the length along z, metres.
        half_length_m: f64,
    },
    /// A sphere.
    Sphere {
        /// Radius, metres.
        radius_m: f64,
    },
}

/// A primitive placed in a link frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkShape {
    /// The primitive, in its shape frame.
    pub primitive: Primitive,
    /// Maps shape-frame coordinates into link-frame coordinates.
    pub link_from_shape: Isometry3<f64>,
}

impl LinkShape {
    /// `link_from_shape` for a shape library whose cylinders run along their **y** axis (parry):
    /// `link_from_shape * Rx(+90 deg)`, which takes y onto z. Boxes and spheres are returned
    /// unchanged (their half extents stay in the URDF shape frame).
    pub fn link_from_y_axis_shape(&self) -> Isometry3<f64> {
        match self.primitive {
            Primitive::Cylinder { .. } => {
                self.link_from_shape
                    * UnitQuaternion::from_axis_angle(
                        &Vector3::x_axis(),
                        std::f64::consts::FRAC_PI_2,
                    )
            }
            _ => self.link_from_shape,
        }
    }
}

/// One link of the chain with its geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmLink {
    /// URDF link name.
    pub name: String,
    /// Collision primitives in the link frame.
    pub collision: Vec<LinkShape>,
    /// Visual primitives in the link frame.
    pub visual: Vec<LinkShape>,
}

/// How a chain segment moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Motion {
    Fixed,
    Revolute {
        /// Index of the joint in chain order (0..6).
        index: usize,
        /// Unit axis in the joint frame.
        axis: Unit<Vector3<f64>>,
    },
}

/// The URDF joint between `links[i]` and `links[i + 1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Segment {
    pub parent_from_joint: Isometry3<f64>,
    pub motion: Motion,
}

/// Parameters of the closed-form solver, derived from the URDF.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct AnalyticParams {
    /// Wrist centre at zero joints, base frame, metres.
    pub wrist_center: Point3<f64>,
    /// `M⁻¹ = tip_from_base` at zero joints.
    pub tip_from_base_zero: Isometry3<f64>,
    /// Point on axis 2 in the plane through the wrist centre perpendicular to axis 2.
    pub shoulder_ref: Point3<f64>,
    /// Absolute length tolerance, metres.
    pub tol_m: f64,
}

/// A six-revolute-joint serial arm read from URDF. Immutable once built; cheap to share.
#[derive(Debug, Clone)]
pub struct ArmModel {
    pub(super) links: Vec<ArmLink>,
    pub(super) segments: Vec<Segment>,
    pub(super) joints: Vec<RevoluteJoint>,
    /// Product-of-exponentials data at zero joints: unit axis of each joint, base frame.
    pub(super) axes_in_base: [Vector3<f64>; JOINT_COUNT],
    /// A point on each joint axis (the joint frame origin), base frame, metres.
    pub(super) axis_points_in_base: [Point3<f64>; JOINT_COUNT],
    /// `base_from_tip` at zero joints.
    pub(super) base_from_tip_zero: Isometry3<f64>,
    /// Sum of the segment translation lengths, metres: the arm's length scale.
    pub(super) length_scale_m: f64,
    /// Closed-form solver parameters, or why the arm has none.
    pub(super) analytic: Result<AnalyticParams, String>,
}

impl ArmModel {
    /// Joint axes (unit, base frame), joint frame origins (base frame) and `base_from_tip`
    /// at `q`: one pass down the chain.
    pub(super) fn screw_axes(
        &self,
        q: &Joints,
    ) -> (
        [Vector3<f64>; JOINT_COUNT],
        [Point3<f64>; JOINT_COUNT],
        Isometry3<f64>,
    ) {
        let mut axes = [Vector3::zeros(); JOINT_COUNT];
        let mut points = [Point3::origin(); JOINT_COUNT];
        let mut pose = Isometry3::identity();
        for s in &self.segments {
            pose *= s.parent_from_joint;
            if let Motion::Revolute { index, axis } = s.motion {
                axes[index] = pose.rotation * axis.into_inner();
                points[index] = Point3::from(pose.translation.vector);
                pose *= UnitQuaternion::from_axis_angle(&axis, q[index]);
            }
        }
        (axes, points, pose)
    }

    /// Name of the root (base) link.
    pub fn root_link(&self) -> &str {
        &self.links[0].name
    }

    /// Name of the tip link.
    pub fn tip_link(&self) -> &str {
        &self.links[self.links.len() - 1].name
    }

    /// The links of the chain, root first, tip last, in the order of [`ArmModel::link_poses`].
    pub fn links(&self) -> &[ArmLink] {
        &self.links
    }

    /// Names of the chain links, in the order of [`ArmModel::link_poses`].
    pub fn link_names(&self) -> Vec<&str> {
        self.links.iter().map(|l| l.name.as_str()).collect()
    }

    /// The six revolute joints in chain order.
    pub fn joints(&self) -> &[RevoluteJoint] {
        &self.joints
    }

    /// Lower position limits, rad.
    pub fn lower_limits_rad(&self) -> Joints {
        std::array::from_fn(|i| self.joints[i].lower_rad)
    }

    /// Upper position limits, rad.
    pub fn upper_limits_rad(&self) -> Joints {
        std::array::from_fn(|i| self.joints[i].upper_rad)
    }

    /// Velocity limits, rad/s.
    pub fn velocity_limits_rad_s(&self) -> Joints {
        std::array::from_fn(|i| self.joints[i].velocity_rad_s)
    }

    /// True when every joint lies within `[lower, upper]` (inclusive). False for NaN.
    pub fn within_limits(&self, q: &Joints) -> bool {
        q.iter()
            .zip(&self.joints)
            .all(|(x, j)| *x >= j.lower_rad && *x <= j.upper_rad)
    }

    /// Smallest distance of any joint to its nearer limit, rad, and that joint's index;
    /// negative when a joint is outside its range.
    pub fn limit_margin_rad(&self, q: &Joints) -> (f64, usize) {
        let mut best = (f64::INFINITY, 0);
        for (i, (x, j)) in q.iter().zip(&self.joints).enumerate() {
            let m = (x - j.lower_rad).min(j.upper_rad - x);
            if m < best.0 {
                best = (m, i);
            }
        }
        best
    }

    /// Checks that a joint vector is finite; the error names the argument and joint.
    pub fn check_joints(&self, argument: &str, q: &Joints) -> Result<(), KinematicsError> {
        match q.iter().position(|x| !x.is_finite()) {
            None => Ok(()),
            Some(index) => Err(KinematicsError::NonFiniteJoints {
                argument: argument.to_string(),
                index,
                joint: self.joints[index].name.clone(),
                value: q[index],
            }),
        }
    }

    /// `base_from_tip` at joints `q` (rad). Non-finite `q` gives a non-finite pose: validate
    /// outside data with [`ArmModel::check_joints`] first.
    pub fn forward(&self, q: &Joints) -> Isometry3<f64> {
        let mut pose = Isometry3::identity();
        for s in &self.segments {
            pose *= s.parent_from_joint;
            if let Motion::Revolute { index, axis } = s.motion {
                pose *= UnitQuaternion::from_axis_angle(&axis, q[index]);
            }
        }
        pose
    }

    /// `base_from_link` for every link of the chain at `q`, in the order of
    /// [`ArmModel::links`] (root first, so element 0 is the identity).
    pub fn link_poses(&self, q: &Joints) -> Vec<Isometry3<f64>> {
        let mut poses = Vec::with_capacity(self.links.len());
        let mut pose = Isometry3::identity();
        poses.push(pose);
        for s in &self.segments {
            pose *= s.parent_from_joint;
            if let Motion::Revolute { index, axis } = s.motion {
                pose *= UnitQuaternion::from_axis_angle(&axis, q[index]);
            }
            poses.push(pose);
        }
        poses
    }

    /// Geometric Jacobian at the tip frame origin, base frame.
    ///
    /// Convention: `[v; ω] = J(q) q̇`, rows 0..3 the linear velocity (m/s) of the tip origin,
    /// rows 3..6 the angular velocity (rad/s) of the tip frame, both expressed in base
    /// coordinates; column i is `[z_i × (p_tip − p_i); z_i]` with `z_i` the unit axis of joint i
    /// and `p_i` a point on it, both in base (Murray, Li & Sastry 1994, section 3.4, the
    /// "spatial" form shifted to the tip point).
    pub fn jacobian(&self, q: &Joints) -> Matrix6<f64> {
        self.jacobian_at_point(q, &Point3::origin())
    }

    /// Geometric Jacobian at a point rigidly attached to the tip, given in tip coordinates
    /// (e.g. a range sensor on the end-effector plate: `flange_from_sensor` translation).
    /// Same convention as [`ArmModel::jacobian`]; the angular rows are those of the tip.
    pub fn jacobian_at_point(&self, q: &Joints, point_in_tip: &Point3<f64>) -> Matrix6<f64> {
        let (axes, points, base_from_tip) = self.screw_axes(q);
        let p = base_from_tip * point_in_tip;
        let mut j = Matrix6::zeros();
        for i in 0..JOINT_COUNT {
            let lin = axes[i].cross(&(p - points[i]));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&axes[i]);
        }
        j
    }

    /// Length scale of the arm (sum of the URDF joint offsets), metres.
    pub fn length_scale_m(&self) -> f64 {
        self.length_scale_m
    }
}
