//! Foxglove messages derived from hub messages, so recordings open with a 3-D scene, a log and
//! a camera view in Foxglove-compatible viewers. Pure: values in, JSON bytes out.
//!
//! Frames (DESIGN.md): `base` (arm base), `flange`, `plate`, `camera`, `tubesheet`, and the
//! arm's URDF links (`base_link`, `link1`..`link6`, `flange`), so a viewer given the URDF can
//! draw the arm. A `foxglove.FrameTransform` with parent `a` and child `b` carries `a_from_b`.
//! From each `joint_state` the arm model's forward kinematics give every link in its parent
//! (`base_link`→`link1`→…→`flange`; composed, `base_from_flange`); `base`→`base_link`
//! (identity), the end effector's `flange_from_plate` and `plate_from_camera` and the model's
//! `base_from_tubesheet` are written at the start of every file, and `base_from_tubesheet`
//! again on every `model_update`.

use nalgebra::Isometry3;
use serde::Serialize;
use serde_json::Value;

use crate::engine::geometry::EndEffector;
use crate::engine::kinematics::{ArmModel, JOINT_COUNT, Joints};

/// Which derived channel a message belongs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Derived {
    /// `/tf`, `foxglove.FrameTransform`.
    Transform,
    /// `/camera/image`, `foxglove.CompressedImage`.
    Image,
}

#[derive(Serialize)]
struct Time {
    sec: u64,
    nsec: u64,
}

fn time(t_ns: u64) -> Time {
    Time {
        sec: t_ns / 1_000_000_000,
        nsec: t_ns % 1_000_000_000,
    }
}

#[derive(Serialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct Xyzw {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct FrameTransform<'a> {
    timestamp: Time,
    parent_frame_id: &'a str,
    child_frame_id: &'a str,
    translation: Xyz,
    rotation: Xyzw,
}

#[derive(Serialize)]
struct CompressedImage<'a> {
    timestamp: Time,
    frame_id: &'a str,
    data: &'a str,
    format: &'a str,
}

/// A `foxglove.FrameTransform` for `parent_from_child`, as JSON bytes.
pub fn transform_json(
    t_ns: u64,
    parent: &str,
    child: &str,
    parent_from_child: &Isometry3<f64>,
) -> Vec<u8> {
    let t = parent_from_child.translation.vector;
    let q = parent_from_child.rotation.coords; // x, y, z, w
    let message = FrameTransform {
        timestamp: time(t_ns),
        parent_frame_id: parent,
        child_frame_id: child,
        translation: Xyz {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        rotation: Xyzw {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        },
    };
    serde_json::to_vec(&message).unwrap_or_default()
}

/// The frames tubedock publishes, with what they need from the cell.
#[derive(Debug, Clone)]
pub struct Frames {
    arm: ArmModel,
    /// The URDF link names, root first.
    links: Vec<String>,
    flange_from_plate: Isometry3<f64>,
    plate_from_camera: Isometry3<f64>,
}

impl Frames {
    pub fn new(arm: ArmModel, end_effector: &EndEffector) -> Frames {
        Frames {
            links: arm.links().iter().map(|l| l.name.clone()).collect(),
            arm,
            flange_from_plate: end_effector.flange_from_plate,
            plate_from_camera: end_effector.plate_from_camera,
        }
    }

    /// Transforms written per joint state (one per link below the root).
    pub fn per_joint_state(&self) -> usize {
        self.links.len().saturating_sub(1)
    }

    /// The transforms that do not follow the joints, stamped `t_ns`.
    pub fn static_transforms(
        &self,
        t_ns: u64,
        base_from_tubesheet: &Isometry3<f64>,
    ) -> Vec<Vec<u8>> {
        let root = self
            .links
            .first()
            .map(String::as_str)
            .unwrap_or("base_link");
        vec![
            transform_json(t_ns, "base", root, &Isometry3::identity()),
            transform_json(t_ns, "flange", "plate", &self.flange_from_plate),
            transform_json(t_ns, "plate", "camera", &self.plate_from_camera),
            transform_json(t_ns, "base", "tubesheet", base_from_tubesheet),
        ]
    }

    /// The Foxglove messages one hub message gives (none for most types, and none for a
    /// message whose fields do not have the documented shape: the raw message is recorded
    /// either way).
    pub fn derive(&self, message: &Value, t_ns: u64) -> Vec<(Derived, Vec<u8>)> {
        match message["type"].as_str() {
            Some("joint_state") => match joints_of(&message["joints_rad"]) {
                Some(q) => {
                    let base_from_link = self.arm.link_poses(&q);
                    (1..base_from_link.len().min(self.links.len()))
                        .map(|i| {
                            let parent_from_child =
                                base_from_link[i - 1].inverse() * base_from_link[i];
                            (
                                Derived::Transform,
                                transform_json(
                                    t_ns,
                                    &self.links[i - 1],
                                    &self.links[i],
                                    &parent_from_child,
                                ),
                            )
                        })
                        .collect()
                }
                None => Vec::new(),
            },
            Some("model_update") => {
                match pose_of(&message["scene_tubesheet"]["base_from_tubesheet"]) {
                    Some(pose) => vec![(
                        Derived::Transform,
                        transform_json(t_ns, "base", "tubesheet", &pose),
                    )],
                    None => Vec::new(),
                }
            }
            Some("camera_frame") => match message["png_base64"].as_str() {
                Some(data) => {
                    let image = CompressedImage {
                        timestamp: time(t_ns),
                        frame_id: "camera",
                        data,
                        format: "png",
                    };
                    vec![(
                        Derived::Image,
                        serde_json::to_vec(&image).unwrap_or_default(),
                    )]
                }
                None => Vec::new(),
            },
            _ => Vec::new(),
        }
    }
}

/// Six finite joint angles, or `None`.
fn joints_of(v: &Value) -> Option<Joints> {
    let a = v.as_array()?;
    if a.len() != JOINT_COUNT {
        return None;
    }
    let mut q = [0.0; JOINT_COUNT];
    for (slot, x) in q.iter_mut().zip(a) {
        *slot = x.as_f64().filter(|x| x.is_finite())?;
    }
    Some(q)
}

/// A PROTOCOL pose `{"translation":[x,y,z],"rotation_xyzw":[x,y,z,w]}`, or `None` when it is
/// malformed or its quaternion cannot be normalised.
fn pose_of(v: &Value) -> Option<Isometry3<f64>> {
    let t = v["translation"].as_array()?;
    let r = v["rotation_xyzw"].as_array()?;
    if t.len() != 3 || r.len() != 4 {
        return None;
    }
    let f = |x: &Value| x.as_f64().filter(|x| x.is_finite());
    let translation = nalgebra::Translation3::new(f(&t[0])?, f(&t[1])?, f(&t[2])?);
    let q = nalgebra::Quaternion::new(f(&r[3])?, f(&r[0])?, f(&r[1])?, f(&r[2])?);
    let rotation = nalgebra::UnitQuaternion::try_new(q, 1e-12)?;
    Some(Isometry3::from_parts(translation, rotation))
}

/// A `foxglove.Log` message.
pub fn log_json(line: &super::log::LogLine) -> Vec<u8> {
    #[derive(Serialize)]
    struct Log<'a> {
        timestamp: Time,
        level: u8,
        message: &'a str,
        name: &'a str,
        file: &'a str,
        line: u32,
    }
    serde_json::to_vec(&Log {
        timestamp: time(line.t_ns),
        level: line.level,
        message: &line.message,
        name: &line.target,
        file: line.file.as_deref().unwrap_or(""),
        line: line.line.unwrap_or(0),
    })
    .unwrap_or_default()
}

/// The `foxglove.FrameTransform` JSON as a value (for tests and tools).
pub fn parse_transform(bytes: &[u8]) -> Option<(String, String, Isometry3<f64>)> {
    let v: Value = serde_json::from_slice(bytes).ok()?;
    let t = &v["translation"];
    let r = &v["rotation"];
    let pose = pose_of(&serde_json::json!({
        "translation": [t["x"], t["y"], t["z"]],
        "rotation_xyzw": [r["x"], r["y"], r["z"], r["w"]],
    }))?;
    Some((
        v["parent_frame_id"].as_str()?.to_string(),
        v["child_frame_id"].as_str()?.to_string(),
        pose,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn frames() -> Frames {
        let cell = crate::setup::load_cell(None).unwrap();
        Frames::new(cell.arm.clone(), &cell.scenario.end_effector)
    }

    #[test]
    fn a_joint_states_link_chain_composes_to_forward_kinematics() {
        let f = frames();
        let q = [0.1, -0.5, 1.0, 0.2, 0.9, -0.3];
        let out = f.derive(
            &serde_json::json!({"type": "joint_state", "t_s": 1.0, "joints_rad": q, "moving": true}),
            5_000_000_123,
        );
        assert_eq!(out.len(), f.per_joint_state());
        assert_eq!(out.len(), 7, "link1..link6 and the flange");
        // Walk the chain from the root: each transform's parent is the previous child.
        let mut frame = "base_link".to_string();
        let mut base_from = Isometry3::identity();
        for (which, bytes) in &out {
            assert_eq!(*which, Derived::Transform);
            let (parent, child, pose) = parse_transform(bytes).unwrap();
            assert_eq!(parent, frame);
            base_from *= pose;
            frame = child;
        }
        assert_eq!(frame, "flange");
        let expected = f.arm.forward(&q);
        assert_relative_eq!(
            base_from.translation.vector,
            expected.translation.vector,
            epsilon = 1e-12
        );
        assert!(base_from.rotation.angle_to(&expected.rotation) < 1e-9);
        let v: Value = serde_json::from_slice(&out[0].1).unwrap();
        assert_eq!(v["timestamp"], serde_json::json!({"sec": 5, "nsec": 123}));
    }

    #[test]
    fn malformed_joint_states_derive_nothing() {
        let f = frames();
        for bad in [
            serde_json::json!({"type": "joint_state", "joints_rad": [0.0, 1.0]}),
            serde_json::json!({"type": "joint_state", "joints_rad": [0, 0, 0, 0, 0, "x"]}),
            serde_json::json!({"type": "joint_state"}),
        ] {
            assert!(f.derive(&bad, 1).is_empty(), "{bad}");
        }
    }

    #[test]
    fn a_camera_frame_becomes_a_compressed_png_image() {
        let f = frames();
        let out = f.derive(
            &serde_json::json!({"type": "camera_frame", "png_base64": "iVBORw0KGgo=", "width": 1, "height": 1}),
            7,
        );
        assert_eq!(out[0].0, Derived::Image);
        let v: Value = serde_json::from_slice(&out[0].1).unwrap();
        assert_eq!(v["format"], "png");
        assert_eq!(v["data"], "iVBORw0KGgo=");
        assert_eq!(v["frame_id"], "camera");
    }

    #[test]
    fn a_model_update_moves_the_tubesheet_frame_and_a_zero_quaternion_is_refused() {
        let f = frames();
        let good = serde_json::json!({"type": "model_update", "scene_tubesheet": {
            "base_from_tubesheet": {"translation": [1.0, 2.0, 3.0], "rotation_xyzw": [0.0, 0.0, 0.0, 2.0]}}});
        let out = f.derive(&good, 1);
        let (_, child, pose) = parse_transform(&out[0].1).unwrap();
        assert_eq!(child, "tubesheet");
        assert_relative_eq!(pose.translation.vector.z, 3.0);
        assert_relative_eq!(pose.rotation.w, 1.0);
        let zero = serde_json::json!({"type": "model_update", "scene_tubesheet": {
            "base_from_tubesheet": {"translation": [1.0, 2.0, 3.0], "rotation_xyzw": [0.0, 0.0, 0.0, 0.0]}}});
        assert!(f.derive(&zero, 1).is_empty());
    }
}
