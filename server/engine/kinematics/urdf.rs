//! Building the arm model from URDF (urdf-rs): parsing and validation of the serial chain root
//! -> tip, the link geometry, and the closed-form solver's structure check
//! ([`super::analytic`]).
//!
//! Frames: `base` = the URDF root link. Every URDF joint contributes
//! `parent_from_child = origin(xyz, rpy) * rotation(axis, q)` (URDF spec; rpy is fixed-axis
//! roll about x, then pitch about y, then yaw about z, i.e. `R = Rz(yaw) Ry(pitch) Rx(roll)`).
//! Units: metres, radians.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::JOINT_COUNT;
use super::analytic;
use super::error::KinematicsError;
use super::model::*;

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
}
