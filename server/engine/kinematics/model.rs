//! The arm model: URDF parsing and validation (urdf-rs), the serial chain root -> tip, forward
//! kinematics, geometric Jacobians, joint limits and the link geometry primitives.
//!
//! Frames: `base` = the URDF root link. Every URDF joint contributes
//! `parent_from_child = origin(xyz, rpy) * rotation(axis, q)` (URDF spec; rpy is fixed-axis
//! roll about x, then pitch about y, then yaw about z, i.e. `R = Rz(yaw) Ry(pitch) Rx(roll)`).
//! Units: metres, radians.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Serialize;

use super::analytic::{self, AnalyticParams};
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

fn parse_error(e: impl std::fmt::Display) -> KinematicsError {
    KinematicsError::UrdfParse {
        message: e.to_string(),
    }
}

fn check_finite3(joint: &str, field: &str, v: &[f64; 3]) -> Result<(), KinematicsError> {
    for (i, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(KinematicsError::NonFiniteJointField {
                joint: joint.to_string(),
                field: format!("{field}[{i}]"),
                value: *x,
            });
        }
    }
    Ok(())
}

fn pose_to_isometry(xyz: &[f64; 3], rpy: &[f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

fn geometry_error(link: &str, element: &str, field: &str, reason: String) -> KinematicsError {
    KinematicsError::InvalidGeometry {
        link: link.to_string(),
        element: element.to_string(),
        field: field.to_string(),
        reason,
    }
}

fn positive(link: &str, element: &str, field: &str, v: f64) -> Result<f64, KinematicsError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(geometry_error(
            link,
            element,
            field,
            format!("{v} must be positive and finite"),
        ))
    }
}

fn convert_shape(
    link: &str,
    element: &str,
    origin: &urdf_rs::Pose,
    geometry: &urdf_rs::Geometry,
) -> Result<LinkShape, KinematicsError> {
    for (name, v) in [("origin.xyz", &origin.xyz.0), ("origin.rpy", &origin.rpy.0)] {
        for (i, x) in v.iter().enumerate() {
            if !x.is_finite() {
                return Err(geometry_error(
                    link,
                    element,
                    &format!("{name}[{i}]"),
                    format!("{x} is not finite"),
                ));
            }
        }
    }
    let primitive = match geometry {
        urdf_rs::Geometry::Box { size } => {
            let sx = positive(link, element, "box.size[0]", size.0[0])?;
            let sy = positive(link, element, "box.size[1]", size.0[1])?;
            let sz = positive(link, element, "box.size[2]", size.0[2])?;
            Primitive::Box {
                half_extents_m: Vector3::new(sx, sy, sz) * 0.5,
            }
        }
        urdf_rs::Geometry::Cylinder { radius, length } => Primitive::Cylinder {
            radius_m: positive(link, element, "cylinder.radius", *radius)?,
            half_length_m: 0.5 * positive(link, element, "cylinder.length", *length)?,
        },
        urdf_rs::Geometry::Sphere { radius } => Primitive::Sphere {
            radius_m: positive(link, element, "sphere.radius", *radius)?,
        },
        urdf_rs::Geometry::Capsule { .. } => {
            return Err(geometry_error(
                link,
                element,
                "geometry",
                "capsule is not supported (use box, cylinder or sphere)".into(),
            ));
        }
        urdf_rs::Geometry::Mesh { filename, .. } => {
            return Err(geometry_error(
                link,
                element,
                "geometry",
                format!("mesh `{filename}` is not supported (use box, cylinder or sphere)"),
            ));
        }
    };
    Ok(LinkShape {
        primitive,
        link_from_shape: pose_to_isometry(&origin.xyz.0, &origin.rpy.0),
    })
}

fn joint_type_name(t: &urdf_rs::JointType) -> &'static str {
    match t {
        urdf_rs::JointType::Revolute => "revolute",
        urdf_rs::JointType::Continuous => "continuous",
        urdf_rs::JointType::Prismatic => "prismatic",
        urdf_rs::JointType::Fixed => "fixed",
        urdf_rs::JointType::Floating => "floating",
        urdf_rs::JointType::Planar => "planar",
        urdf_rs::JointType::Spherical => "spherical",
    }
}

impl ArmModel {
    /// Reads a URDF document and builds the serial chain from its root link to `tip_link`.
    ///
    /// Validates the chain: exactly six revolute joints (fixed joints may lie between them),
    /// every number finite, `limit.lower < limit.upper`, `limit.velocity > 0`, axes of non-zero
    /// length, and link geometry made of boxes, cylinders and spheres with positive sizes.
    /// Joints and links off the chain are ignored. Errors name the joint or link and field.
    ///
    /// Detects whether the closed-form inverse applies (see [`ArmModel::ik_method`]).
    pub fn from_urdf_str(xml: &str, tip_link: &str) -> Result<ArmModel, KinematicsError> {
        let robot = urdf_rs::read_from_string(xml).map_err(parse_error)?;
        let link_index = |name: &str| robot.links.iter().position(|l| l.name == name);
        if link_index(tip_link).is_none() {
            return Err(KinematicsError::UnknownTipLink {
                link: tip_link.to_string(),
            });
        }
        for j in &robot.joints {
            for (field, link) in [("parent", &j.parent.link), ("child", &j.child.link)] {
                if link_index(link).is_none() {
                    return Err(KinematicsError::UnknownLink {
                        joint: j.name.clone(),
                        field: field.to_string(),
                        link: link.clone(),
                    });
                }
            }
        }
        let roots: Vec<String> = robot
            .links
            .iter()
            .filter(|l| !robot.joints.iter().any(|j| j.child.link == l.name))
            .map(|l| l.name.clone())
            .collect();
        if roots.len() > 1 {
            return Err(KinematicsError::MultipleRoots { roots });
        }
        // Walk from the tip to the root through each link's unique parent joint.
        let mut chain_joints: Vec<&urdf_rs::Joint> = Vec::new();
        let mut current = tip_link.to_string();
        loop {
            let mut parents = robot.joints.iter().filter(|j| j.child.link == current);
            let Some(joint) = parents.next() else { break };
            if parents.next().is_some() || chain_joints.len() > robot.joints.len() {
                return Err(KinematicsError::NotATree { link: current });
            }
            chain_joints.push(joint);
            current = joint.parent.link.clone();
        }
        chain_joints.reverse();
        let root_link = current;

        let mut segments = Vec::with_capacity(chain_joints.len());
        let mut joints = Vec::new();
        let mut link_names = vec![root_link.clone()];
        for j in &chain_joints {
            check_finite3(&j.name, "origin.xyz", &j.origin.xyz.0)?;
            check_finite3(&j.name, "origin.rpy", &j.origin.rpy.0)?;
            let parent_from_joint = pose_to_isometry(&j.origin.xyz.0, &j.origin.rpy.0);
            let motion = match j.joint_type {
                urdf_rs::JointType::Fixed => Motion::Fixed,
                urdf_rs::JointType::Revolute => {
                    check_finite3(&j.name, "axis.xyz", &j.axis.xyz.0)?;
                    let a = Vector3::from(j.axis.xyz.0);
                    let axis = Unit::try_new(a, 1e-9).ok_or_else(|| KinematicsError::ZeroAxis {
                        joint: j.name.clone(),
                        axis: j.axis.xyz.0,
                    })?;
                    let l = &j.limit;
                    for (field, v) in [
                        ("limit.lower", l.lower),
                        ("limit.upper", l.upper),
                        ("limit.velocity", l.velocity),
                        ("limit.effort", l.effort),
                    ] {
                        if !v.is_finite() {
                            return Err(KinematicsError::NonFiniteJointField {
                                joint: j.name.clone(),
                                field: field.to_string(),
                                value: v,
                            });
                        }
                    }
                    if l.lower >= l.upper {
                        return Err(KinematicsError::InvalidLimits {
                            joint: j.name.clone(),
                            lower_rad: l.lower,
                            upper_rad: l.upper,
                        });
                    }
                    if l.velocity <= 0.0 {
                        return Err(KinematicsError::InvalidVelocity {
                            joint: j.name.clone(),
                            velocity_rad_s: l.velocity,
                        });
                    }
                    joints.push(RevoluteJoint {
                        name: j.name.clone(),
                        lower_rad: l.lower,
                        upper_rad: l.upper,
                        velocity_rad_s: l.velocity,
                        effort_n_m: l.effort,
                    });
                    Motion::Revolute {
                        index: joints.len() - 1,
                        axis,
                    }
                }
                ref other => {
                    return Err(KinematicsError::UnsupportedJointType {
                        joint: j.name.clone(),
                        joint_type: joint_type_name(other).to_string(),
                    });
                }
            };
            segments.push(Segment {
                parent_from_joint,
                motion,
            });
            link_names.push(j.child.link.clone());
        }
        if joints.len() != JOINT_COUNT {
            return Err(KinematicsError::WrongJointCount {
                root: root_link,
                tip: tip_link.to_string(),
                found: joints.len(),
                names: joints.into_iter().map(|j| j.name).collect(),
            });
        }

        let mut links = Vec::with_capacity(link_names.len());
        for name in &link_names {
            // Present: every chain link name was checked against robot.links above.
            let Some(l) = robot.links.iter().find(|l| &l.name == name) else {
                return Err(KinematicsError::UnknownTipLink { link: name.clone() });
            };
            let collision = l
                .collision
                .iter()
                .map(|c| convert_shape(name, "collision", &c.origin, &c.geometry))
                .collect::<Result<Vec<_>, _>>()?;
            let visual = l
                .visual
                .iter()
                .map(|v| convert_shape(name, "visual", &v.origin, &v.geometry))
                .collect::<Result<Vec<_>, _>>()?;
            links.push(ArmLink {
                name: name.clone(),
                collision,
                visual,
            });
        }

        let length_scale_m = segments
            .iter()
            .map(|s| s.parent_from_joint.translation.vector.norm())
            .sum::<f64>()
            .max(1e-3);
        let mut model = ArmModel {
            links,
            segments,
            joints,
            axes_in_base: [Vector3::zeros(); JOINT_COUNT],
            axis_points_in_base: [Point3::origin(); JOINT_COUNT],
            base_from_tip_zero: Isometry3::identity(),
            length_scale_m,
            analytic: Err("not analysed yet".into()),
        };
        let (axes, points, tip) = model.screw_axes(&[0.0; JOINT_COUNT]);
        model.axes_in_base = axes;
        model.axis_points_in_base = points;
        model.base_from_tip_zero = tip;
        model.analytic = analytic::detect(&model);
        Ok(model)
    }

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
