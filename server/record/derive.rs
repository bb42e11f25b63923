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
//!
//! The tubesheet as a 3-D scene: a `foxglove.SceneUpdate` (on `/scene`) in the `tubesheet`
//! frame — the face (the model's plane, z = 0: the outline disc cut at the divider, as the
//! viewer draws it) and one flat cylinder per hole at its estimated centre, coloured by status
//! — at the start of every file and again on every `model_update` (the entity is replaced).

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
    /// `/scene`, `foxglove.SceneUpdate`.
    Scene,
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
                let ts = &message["scene_tubesheet"];
                let mut out = Vec::new();
                if let Some(pose) = pose_of(&ts["base_from_tubesheet"]) {
                    out.push((
                        Derived::Transform,
                        transform_json(t_ns, "base", "tubesheet", &pose),
                    ));
                }
                if let Some(scene) = scene_update_json(t_ns, ts) {
                    out.push((Derived::Scene, scene));
                }
                out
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

/// Hole colours by status (the viewer's, `web/src/tubesheet.ts`), RGBA 0..1.
fn status_colour(status: &str) -> [f64; 4] {
    let rgb = match status {
        "open" => [0x2f, 0xbf, 0x71],
        "plugged" => [0xe5, 0x48, 0x4d],
        "sleeved" => [0x3b, 0x82, 0xf6],
        _ => [0x9a, 0xa3, 0xad],
    };
    [
        rgb[0] as f64 / 255.0,
        rgb[1] as f64 / 255.0,
        rgb[2] as f64 / 255.0,
        1.0,
    ]
}

fn colour_json(c: [f64; 4]) -> Value {
    serde_json::json!({"r": c[0], "g": c[1], "b": c[2], "a": c[3]})
}

fn pose_json(x: f64, y: f64, z: f64) -> Value {
    serde_json::json!({"position": {"x": x, "y": y, "z": z},
                       "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

/// Segments of the face's arc.
const FACE_SEGMENTS: usize = 96;
/// How thick a hole's disc is drawn, m (just below the face, so it shows from below).
const HOLE_DISC_M: f64 = 0.001;

/// A `foxglove.SceneUpdate` replacing the entity `tubesheet` (frame `tubesheet`, metres): the
/// face as triangles (a fan over the outline disc on the holes' side of the divider: arc from
/// asin((divider_y − cy)/r) to π minus that, closed by the chord, as the viewer draws it) and a
/// cylinder per hole (the estimate's centre, its diameter, coloured by status). `None` when
/// `scene_tubesheet` lacks the documented fields or the columns disagree in length.
pub fn scene_update_json(t_ns: u64, scene_tubesheet: &Value) -> Option<Vec<u8>> {
    let ts = scene_tubesheet;
    let f = |v: &Value| v.as_f64().filter(|x| x.is_finite());
    let centre = ts["outline"]["center_xy_m"].as_array()?;
    let (cx, cy) = (f(centre.first()?)?, f(centre.get(1)?)?);
    let r = f(&ts["outline"]["radius_m"])?.max(0.0);
    let divider = f(&ts["divider_y_m"])?;
    let holes = &ts["holes"];
    let column = |name: &str| holes[name].as_array();
    let (xs, ys, ds, st) = (
        column("x_m")?,
        column("y_m")?,
        column("diameter_m")?,
        column("status")?,
    );
    if ys.len() != xs.len() || ds.len() != xs.len() || st.len() != xs.len() {
        return None;
    }
    // The face: a triangle fan from the polygon's mean (inside: a disc cut by a line is convex).
    let s = if r > 0.0 {
        ((divider - cy) / r).clamp(-1.0, 1.0)
    } else {
        1.0
    };
    let a0 = s.asin();
    let polygon: Vec<(f64, f64)> = (0..=FACE_SEGMENTS)
        .map(|k| {
            let a = a0 + (std::f64::consts::PI - 2.0 * a0) * k as f64 / FACE_SEGMENTS as f64;
            (cx + r * a.cos(), cy + r * a.sin())
        })
        .collect();
    let n = polygon.len() as f64;
    let (mx, my) = polygon
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let point = |x: f64, y: f64| serde_json::json!({"x": x, "y": y, "z": 0.0});
    let mut points = Vec::with_capacity(3 * polygon.len());
    for k in 0..polygon.len() {
        let (p, q) = (polygon[k], polygon[(k + 1) % polygon.len()]);
        points.extend([point(mx, my), point(p.0, p.1), point(q.0, q.1)]);
    }
    let face = serde_json::json!({"pose": pose_json(0.0, 0.0, 0.0), "points": points,
        "color": colour_json([0.68, 0.71, 0.75, 1.0]), "colors": [], "indices": []});
    let mut cylinders = Vec::with_capacity(xs.len());
    for i in 0..xs.len() {
        let (x, y, d) = (f(&xs[i])?, f(&ys[i])?, f(&ds[i])?);
        cylinders.push(serde_json::json!({
            "pose": pose_json(x, y, -HOLE_DISC_M / 2.0),
            "size": {"x": d, "y": d, "z": HOLE_DISC_M},
            "bottom_scale": 1.0, "top_scale": 1.0,
            "color": colour_json(status_colour(st[i].as_str().unwrap_or("unknown"))),
        }));
    }
    let t = serde_json::json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000});
    let entity = serde_json::json!({
        "timestamp": t, "frame_id": "tubesheet", "id": "tubesheet",
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": true,
        "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": cylinders, "lines": [],
        "triangles": [face], "texts": [], "models": [],
    });
    serde_json::to_vec(&serde_json::json!({"deletions": [], "entities": [entity]})).ok()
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

    /// The mock-up's nominal model as the server sends it.
    fn model_update() -> Value {
        let cell = crate::setup::load_cell(None).unwrap();
        let model = cell.scenario.nominal_model();
        let home = cell.scenario.arm.home_rad;
        let scene =
            crate::protocol::scene::Scene::of(&cell.scenario, &cell.arm, &model, &home, None);
        crate::protocol::Event::ModelUpdate(crate::protocol::ModelUpdate {
            version: model.version,
            scene_tubesheet: scene.tubesheet,
        })
        .value()
    }

    #[test]
    fn a_joint_states_link_chain_composes_to_forward_kinematics() {
        let f = frames();
        let q = [0.1, -0.5, 1.0, 0.2, 0.9, -0.3];
        let out = f.derive(
            &crate::protocol::Event::JointState(crate::protocol::JointState {
                t_s: 1.0,
                joints_rad: q.to_vec(),
                moving: true,
            })
            .value(),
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
        // A joint state the server sends, bent: too few joints, a joint not a number, none.
        let good = crate::protocol::Event::JointState(crate::protocol::JointState {
            t_s: 1.0,
            joints_rad: vec![0.0; 6],
            moving: true,
        })
        .value();
        let mut short = good.clone();
        short["joints_rad"] = serde_json::json!([0.0, 1.0]);
        let mut text = good.clone();
        text["joints_rad"][5] = serde_json::json!("x");
        let mut none = good;
        none.as_object_mut().unwrap().remove("joints_rad");
        for bad in [short, text, none] {
            assert!(f.derive(&bad, 1).is_empty(), "{bad}");
        }
    }

    #[test]
    fn a_camera_frame_becomes_a_compressed_png_image() {
        let f = frames();
        let out = f.derive(
            &crate::protocol::Event::CameraFrame(crate::protocol::CameraFrame {
                png_base64: "iVBORw0KGgo=".into(),
                width: 1,
                height: 1,
                circles: vec![],
            })
            .value(),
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
        // The mock-up's model_update, its tubesheet placed (an unnormalised quaternion).
        let mut good = model_update();
        good["scene_tubesheet"]["base_from_tubesheet"] = serde_json::json!(
            {"translation": [1.0, 2.0, 3.0], "rotation_xyzw": [0.0, 0.0, 0.0, 2.0]});
        let out = f.derive(&good, 1);
        let (_, child, pose) = parse_transform(&out[0].1).unwrap();
        assert_eq!(child, "tubesheet");
        assert_relative_eq!(pose.translation.vector.z, 3.0);
        assert_relative_eq!(pose.rotation.w, 1.0);
        let mut zero = good;
        zero["scene_tubesheet"]["base_from_tubesheet"]["rotation_xyzw"] =
            serde_json::json!([0.0, 0.0, 0.0, 0.0]);
        // The face and holes are still drawn; the frame is not moved.
        let out = f.derive(&zero, 1);
        assert!(
            out.iter().all(|(d, _)| *d != Derived::Transform),
            "a zero quaternion moved the tubesheet frame"
        );
    }

    #[test]
    fn a_model_update_draws_the_tubesheet_face_and_every_hole_as_a_scene() {
        // The mock-up's scene, as the server sends it in every model_update.
        let message = model_update();
        let ts = &message["scene_tubesheet"];
        let f = frames();
        let out = f.derive(&message, 1_500_000_000_000_000_007);
        let scenes: Vec<&Vec<u8>> = out
            .iter()
            .filter(|(d, _)| *d == Derived::Scene)
            .map(|(_, b)| b)
            .collect();
        assert_eq!(scenes.len(), 1);
        let v: Value = serde_json::from_slice(scenes[0]).unwrap();
        let e = &v["entities"][0];
        assert_eq!(e["frame_id"], "tubesheet");
        assert_eq!(e["id"], "tubesheet");
        assert_eq!(e["timestamp"]["sec"], 1_500_000_000u64);
        assert_eq!(e["timestamp"]["nsec"], 7);
        // One cylinder per hole, at the estimate's centre, with its diameter and colour.
        let holes = &ts["holes"];
        let n = holes["x_m"].as_array().unwrap().len();
        assert!(n > 1000);
        let cyl = e["cylinders"].as_array().unwrap();
        assert_eq!(cyl.len(), n);
        for i in [0, n / 2, n - 1] {
            assert_eq!(cyl[i]["pose"]["position"]["x"], holes["x_m"][i]);
            assert_eq!(cyl[i]["pose"]["position"]["y"], holes["y_m"][i]);
            assert_eq!(cyl[i]["size"]["x"], holes["diameter_m"][i]);
            let c = status_colour(holes["status"][i].as_str().unwrap());
            assert_relative_eq!(
                cyl[i]["color"]["g"].as_f64().unwrap(),
                c[1],
                epsilon = 1e-12
            );
        }
        // The face: triangles inside the outline disc and on the holes' side of the divider,
        // and every hole centre inside the face's outline.
        let pts = e["triangles"][0]["points"].as_array().unwrap();
        assert_eq!(pts.len() % 3, 0);
        let c = ts["outline"]["center_xy_m"].as_array().unwrap();
        let (cx, cy) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
        let r = ts["outline"]["radius_m"].as_f64().unwrap();
        let divider = ts["divider_y_m"].as_f64().unwrap();
        for p in pts {
            let (x, y) = (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap());
            assert!((x - cx).hypot(y - cy) <= r + 1e-9);
            assert!(
                y >= divider - 1e-9,
                "face point below the divider: {y} < {divider}"
            );
            assert_eq!(p["z"], 0.0);
        }
        for i in 0..n {
            let (x, y) = (
                holes["x_m"][i].as_f64().unwrap(),
                holes["y_m"][i].as_f64().unwrap(),
            );
            assert!(
                (x - cx).hypot(y - cy) <= r && y >= divider,
                "hole {i} off the face"
            );
        }
        // Columns of different lengths: no scene (the raw message is still recorded).
        let mut bad = ts.clone();
        bad["holes"]["y_m"].as_array_mut().unwrap().pop();
        assert!(scene_update_json(1, &bad).is_none());
    }
}
