//! The scene document the viewer draws (`GET /api/v1/scene`, and `scene` in every `snapshot`):
//! the tubesheet model (every hole, columnar for thousands), the channel head, the end effector
//! and the arm (its URDF is served beside it), and in simulation the truth for the model-error
//! overlay. Base frame, metres, radians; a pose is `a_from_b` (maps b-coordinates into a).

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::engine::geometry::{Scenario, TubesheetModel, tubesheet::HoleStatus as ModelStatus};
use crate::engine::kinematics::ArmModel;

/// A rigid transform: translation (m) and unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Pose {
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

impl Pose {
    pub fn of(iso: &Isometry3<f64>) -> Pose {
        let t = iso.translation.vector;
        let q = iso.rotation.quaternion();
        Pose {
            translation: [t.x, t.y, t.z],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
        }
    }
}

/// What is known of a hole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HoleStatus {
    Unknown,
    Open,
    Plugged,
    Sleeved,
}

impl From<ModelStatus> for HoleStatus {
    fn from(s: ModelStatus) -> HoleStatus {
        match s {
            ModelStatus::Unknown => HoleStatus::Unknown,
            ModelStatus::Open => HoleStatus::Open,
            ModelStatus::Plugged => HoleStatus::Plugged,
            ModelStatus::Sleeved => HoleStatus::Sleeved,
        }
    }
}

/// The model's holes, columnar (all arrays of one length): row, col, centre in the tubesheet
/// frame (m), diameter (m), status, and the larger σ of the centre's covariance (m).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
pub struct Holes {
    pub row: Vec<u16>,
    pub col: Vec<u16>,
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
    pub diameter_m: Vec<f64>,
    pub status: Vec<HoleStatus>,
    pub sigma_m: Vec<f64>,
}

/// The fitted plane: height (m), roll and pitch (rad), and their 3×3 covariance, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Plane {
    pub height_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub covariance: Vec<f64>,
}

/// The tubesheet's outline disc (tubesheet frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Outline {
    pub center_xy_m: [f64; 2],
    pub radius_m: f64,
}

/// A hole by row and column (1-based), shown `R<row>C<col>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct HoleRef {
    pub row: u16,
    pub col: u16,
}

/// The tubesheet model. Tubesheet frame: origin at hole R1C1 on the face, z along the face
/// normal into the tubes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TubesheetScene {
    pub base_from_tubesheet: Pose,
    pub plane: Plane,
    pub pitch_m: f64,
    pub thickness_m: f64,
    pub rows: u16,
    pub cols: u16,
    pub outline: Outline,
    /// The divider's line on the face (tubesheet y, m); the holes are on its +y side.
    pub divider_y_m: f64,
    pub holes: Holes,
    /// The four holes the pegs go into by default.
    pub docking_site: Vec<HoleRef>,
}

/// The channel head's bowl: the hemisphere below `center`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Bowl {
    pub center: [f64; 3],
    pub radius_m: f64,
}

/// The divider plate's plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Divider {
    pub point: [f64; 3],
    pub normal: [f64; 3],
}

/// The manway opening.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Manway {
    pub center: [f64; 3],
    pub diameter_m: f64,
}

/// A box obstacle in the channel head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Obstacle {
    pub name: String,
    pub base_from_box: Pose,
    pub half_extents_m: [f64; 3],
}

/// The channel head around the arm (base frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Environment {
    pub bowl: Option<Bowl>,
    pub divider: Option<Divider>,
    pub manway: Option<Manway>,
    pub obstacles: Vec<Obstacle>,
}

/// The camera's nominal intrinsics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CameraSpec {
    /// Width, height (px).
    pub image_size: [u32; 2],
    pub f_mm: f64,
    pub pixel_size_mm: [f64; 2],
}

/// The end effector, attached to `arm.tip_link`: the plate's face at `flange_from_plate` (the
/// plate extends along −z behind it); pegs along +z at `pegs_m` (plate x, y) with the radius
/// profile `peg_profile_m` = `[[distance from the tip, radius], ...]`, tip first; range sensors
/// on the face at `range_sensors_m` with beams along +z (cone full angle `range_beam_rad`); the
/// camera at `plate_from_camera` looking along its +z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EndEffectorScene {
    pub flange_from_plate: Pose,
    pub plate_size_m: [f64; 2],
    pub plate_thickness_m: f64,
    pub pegs_m: Vec<[f64; 2]>,
    pub peg_profile_m: Vec<[f64; 2]>,
    pub range_sensors_m: Vec<[f64; 2]>,
    pub range_beam_rad: f64,
    pub plate_from_camera: Pose,
    pub camera: CameraSpec,
}

/// The arm: its URDF's address, tip link, joint names and limits, and the joints now.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArmScene {
    pub urdf_url: String,
    pub tip_link: String,
    pub joint_names: Vec<String>,
    pub lower_rad: Vec<f64>,
    pub upper_rad: Vec<f64>,
    pub joints_rad: [f64; 6],
}

/// The face's true bow: a spherical cap of signed radius `radius_m` centred at `center_xy_m`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Bow {
    pub center_xy_m: [f64; 2],
    pub radius_m: f64,
}

/// The true hole centres (tubesheet frame, m), the same holes in the same order as the model's.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
pub struct TrueHoles {
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
}

/// The simulator's truth for the model-error overlay (simulation only): a plain value the
/// simulator builds at start-up. The true face is `z = sag(x, y) − sag(0, 0)` with
/// `sag = sign(R)·ρ²/(|R| + √(R² − ρ²))`, ρ the distance from the bow centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TruthOverlay {
    pub base_from_tubesheet: Pose,
    pub bow: Option<Bow>,
    pub holes: TrueHoles,
}

/// The whole scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Scene {
    pub model_version: u64,
    pub tubesheet: TubesheetScene,
    pub environment: Environment,
    pub end_effector: EndEffectorScene,
    pub arm: ArmScene,
    /// `null` unless the hardware is simulated.
    pub truth: Option<TruthOverlay>,
}

/// A length rounded to 0.1 µm (the scene's hole centres).
pub fn round_um(v: f64) -> f64 {
    (v * 1e7).round() / 1e7
}

impl Holes {
    /// The model's holes, in the grid's order.
    pub fn of(model: &TubesheetModel) -> Holes {
        let g = &model.grid;
        let n = g.hole_count();
        let mut h = Holes {
            row: Vec::with_capacity(n),
            col: Vec::with_capacity(n),
            x_m: Vec::with_capacity(n),
            y_m: Vec::with_capacity(n),
            diameter_m: Vec::with_capacity(n),
            status: Vec::with_capacity(n),
            sigma_m: Vec::with_capacity(n),
        };
        for id in g.holes() {
            let (Some(c), Some(e)) = (model.hole_center_in_tubesheet(id), model.hole(id)) else {
                continue;
            };
            h.row.push(id.row);
            h.col.push(id.col);
            h.x_m.push(round_um(c.x));
            h.y_m.push(round_um(c.y));
            h.diameter_m.push(g.diameter(id));
            h.status.push(e.status.into());
            let eig = e.covariance.symmetric_eigenvalues();
            h.sigma_m.push(eig.max().max(0.0).sqrt());
        }
        h
    }
}

impl TubesheetScene {
    pub fn of(scenario: &Scenario, model: &TubesheetModel) -> TubesheetScene {
        let g = &model.grid;
        let p = &model.plane;
        TubesheetScene {
            base_from_tubesheet: Pose::of(&model.base_from_tubesheet()),
            plane: Plane {
                height_m: p.height_m,
                roll_rad: p.roll_rad,
                pitch_rad: p.pitch_rad,
                covariance: p.covariance.as_slice().to_vec(),
            },
            pitch_m: g.spec.pitch_m,
            thickness_m: g.spec.thickness_m,
            rows: g.rows,
            cols: g.cols,
            outline: Outline {
                center_xy_m: [g.outline_center.x, g.outline_center.y],
                radius_m: g.spec.outline_radius_m,
            },
            divider_y_m: -g.spec.divider_to_row1_m,
            holes: Holes::of(model),
            docking_site: scenario
                .docking
                .site
                .iter()
                .map(|h| HoleRef {
                    row: h.row,
                    col: h.col,
                })
                .collect(),
        }
    }
}

impl Scene {
    /// The scene of `model` with the arm at `joints`, with the simulator's truth when given.
    pub fn of(
        scenario: &Scenario,
        arm: &ArmModel,
        model: &TubesheetModel,
        joints: &[f64; 6],
        truth: Option<&TruthOverlay>,
    ) -> Scene {
        let env = &scenario.environment;
        let ee = &scenario.end_effector;
        Scene {
            model_version: model.version,
            tubesheet: TubesheetScene::of(scenario, model),
            environment: Environment {
                bowl: env.bowl.map(|(c, r)| Bowl {
                    center: [c.x, c.y, c.z],
                    radius_m: r,
                }),
                divider: env.divider.map(|(p, n)| Divider {
                    point: [p.x, p.y, p.z],
                    normal: [n.x, n.y, n.z],
                }),
                manway: env.manway.map(|(c, d)| Manway {
                    center: [c.x, c.y, c.z],
                    diameter_m: d,
                }),
                obstacles: env
                    .obstacles
                    .iter()
                    .map(|o| Obstacle {
                        name: o.name.clone(),
                        base_from_box: Pose::of(&o.base_from_box),
                        half_extents_m: [
                            o.half_extents_m.x,
                            o.half_extents_m.y,
                            o.half_extents_m.z,
                        ],
                    })
                    .collect(),
            },
            end_effector: EndEffectorScene {
                flange_from_plate: Pose::of(&ee.flange_from_plate),
                plate_size_m: ee.plate_size_m,
                plate_thickness_m: ee.plate_thickness_m,
                pegs_m: ee.pegs.iter().map(|p| [p.x, p.y]).collect(),
                peg_profile_m: ee.peg.corners().iter().map(|(s, r)| [*s, *r]).collect(),
                range_sensors_m: ee.range_sensors.iter().map(|p| [p.x, p.y]).collect(),
                range_beam_rad: scenario.range.beam_rad,
                plate_from_camera: Pose::of(&ee.plate_from_camera),
                camera: CameraSpec {
                    image_size: scenario.camera.image_size,
                    f_mm: scenario.camera.f_mm,
                    pixel_size_mm: scenario.camera.pixel_size_mm,
                },
            },
            arm: ArmScene {
                urdf_url: "/api/v1/arm.urdf".into(),
                tip_link: arm.tip_link().to_string(),
                joint_names: arm.joints().iter().map(|j| j.name.clone()).collect(),
                lower_rad: arm.lower_limits_rad().to_vec(),
                upper_rad: arm.upper_limits_rad().to_vec(),
                joints_rad: *joints,
            },
            truth: truth.cloned(),
        }
    }
}
