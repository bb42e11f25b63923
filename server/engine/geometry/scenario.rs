//! The scenario: everything a real cell knows about itself — tubesheet spec and placement,
//! channel-head environment, end effector, arm, sensors, calibration fixture — read from TOML.
//!
//! The shipped default (`server/scenarios/mockup.toml`, embedded) reproduces the source
//! report's mock-up. A user's file is laid over it key by key ([`overlay_on_mockup`]), so it
//! names only what it changes; unknown keys and impossible values are errors naming the key.
//! The file is in millimetres and degrees; [`Scenario`] holds SI values. Parsing is pure: the
//! caller reads the file (and the URDF it names).
//!
//! The same file carries a `[truth]` table: the simulator's deviations of the true world from
//! this nominal one. It is not the cell's business: [`Scenario`] skips it, and the simulator
//! reads it from the same text with its own parser, which shares this module's overlay and
//! field checks ([`positive`], [`non_negative`], [`fraction`], [`invalid`]) so that its errors
//! read like these.

use std::sync::Arc;

use nalgebra::{Isometry3, Matrix3, Point2, Translation3, Vector2, Vector3};
use serde::Deserialize;

use super::frames::attitude_rotation;
use super::tubesheet::{HoleGrid, HoleId, Placement, PlaneEstimate, TubesheetModel, TubesheetSpec};

/// The embedded default scenario (the report's mock-up).
pub const MOCKUP_TOML: &str = include_str!("../../scenarios/mockup.toml");

const MM: f64 = 1e-3;

/// Why a scenario was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    #[error("scenario is not valid TOML: {0}")]
    Toml(String),
    #[error("scenario: {0}")]
    Schema(String),
    #[error("scenario: {field} {problem} (got {value})")]
    Invalid {
        field: String,
        problem: String,
        value: String,
    },
}

/// The error for a field whose value is impossible: names the field, the reason and the value.
pub fn invalid(field: &str, problem: &str, value: impl std::fmt::Debug) -> ScenarioError {
    ScenarioError::Invalid {
        field: field.to_string(),
        problem: problem.to_string(),
        value: format!("{value:?}"),
    }
}

// ---- The file's shape (mm, degrees) --------------------------------------------------------

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    tubesheet: RawTubesheet,
    docking: RawDocking,
    environment: RawEnvironment,
    end_effector: RawEndEffector,
    arm: RawArm,
    sensors: RawSensors,
    calibration: RawCalibration,
    /// The simulator's `[truth]` table: skipped here (see the module's doc), so that the file
    /// may carry it and a misspelt top-level table is still refused.
    #[serde(default, rename = "truth")]
    _truth: serde::de::IgnoredAny,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCalibration {
    target_position_mm: [f64; 3],
    target_rpy_deg: [f64; 3],
    camera_standoff_mm: f64,
    poses: usize,
    tilt_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTubesheet {
    pitch_mm: f64,
    hole_diameter_mm: f64,
    drilled_diameter_mm: f64,
    drilled_holes: Vec<[u16; 2]>,
    outline_radius_mm: f64,
    edge_margin_mm: f64,
    divider_to_row1_mm: f64,
    thickness_mm: f64,
    placement: RawPlacement,
    prior: RawPrior,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlacement {
    reference_hole: [u16; 2],
    reference_base_xy_mm: [f64; 2],
    height_mm: f64,
    yaw_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPrior {
    height_sigma_mm: f64,
    attitude_sigma_deg: f64,
    hole_position_sigma_mm: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDocking {
    site: Vec<[u16; 2]>,
    camera_standoff_mm: f64,
    approach_mm: f64,
    insertion_depth_mm: f64,
    ranging_standoff_mm: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEnvironment {
    bowl: bool,
    divider: bool,
    manway_diameter_mm: f64,
    manway_azimuth_deg: f64,
    manway_elevation_deg: f64,
    obstacles: Vec<RawObstacle>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawObstacle {
    name: String,
    center_mm: [f64; 3],
    half_extents_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEndEffector {
    plate_size_mm: [f64; 2],
    plate_thickness_mm: f64,
    flange_to_plate_mm: f64,
    pegs_mm: Vec<[f64; 2]>,
    range_sensors_mm: Vec<[f64; 2]>,
    camera_position_mm: [f64; 3],
    camera_rpy_deg: [f64; 3],
    peg: RawPeg,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPeg {
    length_mm: f64,
    taper_length_mm: f64,
    taper_deg: f64,
    max_diameter_mm: f64,
    chamfer_deg: f64,
    tip_diameter_mm: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    urdf: String,
    tip_link: String,
    home_deg: [f64; 6],
    joint_repeatability_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSensors {
    range: RawRange,
    camera: RawCamera,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRange {
    beam_deg: f64,
    min_mm: f64,
    max_mm: f64,
    sigma_mm: f64,
    gross_overlap: f64,
    dropout_probability: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    image_size: [u32; 2],
    pixel_size_mm: [f64; 2],
    center_px: [f64; 2],
    f_mm: f64,
    kappa1: f64,
    kappa2: f64,
    sx: f64,
    noise_grey: f64,
}

// ---- The engine's view (SI) ----------------------------------------------------------------

/// A box obstacle in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxObstacle {
    pub name: String,
    pub base_from_box: Isometry3<f64>,
    pub half_extents_m: Vector3<f64>,
}

/// The channel head around the arm.
#[derive(Debug, Clone, PartialEq)]
pub struct Environment {
    /// Centre of the hemispherical bowl (on the face plane, at the outline's centre) and its
    /// radius; `None` when the scenario has no bowl.
    pub bowl: Option<(nalgebra::Point3<f64>, f64)>,
    /// The divider wall: a point on it and its normal pointing into the arm's side.
    pub divider: Option<(nalgebra::Point3<f64>, Vector3<f64>)>,
    /// Manway: centre on the bowl and diameter (drawn by the viewer; an opening, not an
    /// obstacle).
    pub manway: Option<(nalgebra::Point3<f64>, f64)>,
    pub obstacles: Vec<BoxObstacle>,
}

/// The camlock peg's profile, from the tip: a blunt tip, a chamfer, the 2° taper, then the
/// full diameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PegProfile {
    pub length_m: f64,
    pub tip_radius_m: f64,
    /// Distance from the tip to the end of the chamfer, m.
    pub chamfer_length_m: f64,
    /// Radius at the end of the chamfer, m.
    pub chamfer_end_radius_m: f64,
    /// Distance from the tip to the end of the taper, m.
    pub taper_length_m: f64,
    pub max_radius_m: f64,
}

impl PegProfile {
    /// The profile's corners `(distance from tip, radius)`, tip first: the radius is linear
    /// between them.
    pub fn corners(&self) -> [(f64, f64); 4] {
        [
            (0.0, self.tip_radius_m),
            (self.chamfer_length_m, self.chamfer_end_radius_m),
            (self.taper_length_m, self.max_radius_m),
            (self.length_m, self.max_radius_m),
        ]
    }

    /// Radius at a distance `s_m` from the tip (0 outside the peg).
    pub fn radius_at(&self, s_m: f64) -> f64 {
        if !(0.0..=self.length_m).contains(&s_m) {
            return 0.0;
        }
        let c = self.corners();
        for w in c.windows(2) {
            let ((s0, r0), (s1, r1)) = (w[0], w[1]);
            if s_m <= s1 {
                let t = if s1 > s0 { (s_m - s0) / (s1 - s0) } else { 1.0 };
                return r0 + t * (r1 - r0);
            }
        }
        self.max_radius_m
    }
}

/// The end effector: a plate on the flange with four pegs, three range sensors, one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct EndEffector {
    pub flange_from_plate: Isometry3<f64>,
    pub plate_size_m: [f64; 2],
    pub plate_thickness_m: f64,
    /// Peg base centres on the plate face (plate frame, z = 0); the pegs point along +z.
    pub pegs: [Point2<f64>; 4],
    pub peg: PegProfile,
    /// Range sensor origins on the plate face (plate frame); beams along +z.
    pub range_sensors: [Point2<f64>; 3],
    pub plate_from_camera: Isometry3<f64>,
}

impl EndEffector {
    /// `flange_from_range_i` for each sensor: origin on the plate face, z along the beam.
    pub fn flange_from_range(&self, i: usize) -> Isometry3<f64> {
        let p = self.range_sensors[i];
        self.flange_from_plate * Isometry3::translation(p.x, p.y, 0.0)
    }

    /// `flange_from_camera`, nominal.
    pub fn flange_from_camera(&self) -> Isometry3<f64> {
        self.flange_from_plate * self.plate_from_camera
    }
}

/// Range sensor characteristics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSpec {
    /// Full cone angle of the beam, rad.
    pub beam_rad: f64,
    pub min_m: f64,
    pub max_m: f64,
    pub sigma_m: f64,
    pub gross_overlap: f64,
    pub dropout_probability: f64,
}

/// The nominal camera and its image noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSpec {
    pub image_size: [u32; 2],
    pub pixel_size_mm: [f64; 2],
    pub center_px: [f64; 2],
    pub f_mm: f64,
    pub kappa1: f64,
    pub kappa2: f64,
    pub sx: f64,
    pub noise_grey: f64,
}

/// Where the arm comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmSpec {
    /// `builtin:merlin` or a path (relative to the scenario file); the caller loads it.
    pub urdf: String,
    pub tip_link: String,
    pub home_rad: [f64; 6],
    pub joint_repeatability_rad: f64,
}

/// Docking defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct DockingSpec {
    pub site: [HoleId; 4],
    pub camera_standoff_m: f64,
    pub approach_m: f64,
    pub insertion_depth_m: f64,
    pub ranging_standoff_m: f64,
}

/// The calibration fixture and the calibrate procedure's views of it.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSpec {
    /// Nominal `base_from_target` (target frame: z toward the camera), m.
    pub base_from_target: Isometry3<f64>,
    /// Camera to target (plane A) distance of the views, m.
    pub camera_standoff_m: f64,
    /// Number of views (≥ 3 for the hand–eye solution).
    pub poses: usize,
    /// Largest tilt of a view from the target's normal, rad.
    pub tilt_rad: f64,
}

/// A validated scenario in SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub grid: Arc<HoleGrid>,
    pub placement: Placement,
    pub nominal_height_m: f64,
    pub prior_height_sigma_m: f64,
    pub prior_attitude_sigma_rad: f64,
    pub prior_hole_sigma_m: f64,
    pub docking: DockingSpec,
    pub calibration: CalibrationSpec,
    pub environment: Environment,
    pub end_effector: EndEffector,
    pub arm: ArmSpec,
    pub range: RangeSpec,
    pub camera: CameraSpec,
}

impl Scenario {
    /// The report's mock-up.
    pub fn mockup() -> Scenario {
        // The embedded file is tested to parse; failing here is a build defect, not input.
        Scenario::from_toml_str("").expect("the embedded mock-up scenario is valid")
    }

    /// Parses a scenario file laid over the mock-up defaults, and validates it. The file's
    /// `[truth]` table is skipped (the simulator reads and checks it).
    pub fn from_toml_str(text: &str) -> Result<Scenario, ScenarioError> {
        let raw: RawScenario = overlay_on_mockup(text)?;
        raw.validate()
    }

    /// The nominal tubesheet model (version 1) with the scenario's prior.
    pub fn nominal_model(&self) -> TubesheetModel {
        let sa = self.prior_attitude_sigma_rad;
        let plane = PlaneEstimate {
            height_m: self.nominal_height_m,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            covariance: Matrix3::from_diagonal(&Vector3::new(
                self.prior_height_sigma_m.powi(2),
                sa * sa,
                sa * sa,
            )),
        };
        TubesheetModel::nominal(
            self.grid.clone(),
            self.placement.clone(),
            plane,
            self.prior_hole_sigma_m,
        )
    }
}

/// Lays a scenario file over the mock-up defaults and reads the tables `T` describes (serde:
/// a `T` without `deny_unknown_fields` skips the tables it does not name). A syntax error is
/// [`ScenarioError::Toml`]; a misspelt key or a value of the wrong type is
/// [`ScenarioError::Schema`], naming the key's path.
pub fn overlay_on_mockup<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, ScenarioError> {
    let mut base: toml::Table =
        toml::from_str(MOCKUP_TOML).map_err(|e| ScenarioError::Toml(e.to_string()))?;
    let user: toml::Table =
        toml::from_str(text).map_err(|e| ScenarioError::Toml(one_line(&e.to_string())))?;
    merge(&mut base, user);
    toml::Value::Table(base)
        .try_into()
        .map_err(|e: toml::de::Error| ScenarioError::Schema(one_line(&e.to_string())))
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Lays `over` onto `base`: tables merge key by key, everything else is replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

/// `v` when it is a finite positive number, else the error naming `field`.
pub fn positive(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid(field, "must be a positive number", v))
    }
}

/// `v` when it is finite and not negative, else the error naming `field`.
pub fn non_negative(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(invalid(field, "must be zero or positive", v))
    }
}

fn finite(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(field, "must be a finite number", v))
    }
}

/// `v` when it lies in [0, 1], else the error naming `field`.
pub fn fraction(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(invalid(field, "must be between 0 and 1", v))
    }
}

impl RawScenario {
    fn validate(self) -> Result<Scenario, ScenarioError> {
        let t = &self.tubesheet;
        let spec = TubesheetSpec {
            pitch_m: positive("tubesheet.pitch_mm", t.pitch_mm)? * MM,
            hole_diameter_m: positive("tubesheet.hole_diameter_mm", t.hole_diameter_mm)? * MM,
            drilled_holes: t
                .drilled_holes
                .iter()
                .map(|&[r, c]| HoleId::new(r, c))
                .collect(),
            drilled_diameter_m: positive("tubesheet.drilled_diameter_mm", t.drilled_diameter_mm)?
                * MM,
            outline_radius_m: positive("tubesheet.outline_radius_mm", t.outline_radius_mm)? * MM,
            edge_margin_m: non_negative("tubesheet.edge_margin_mm", t.edge_margin_mm)? * MM,
            divider_to_row1_m: non_negative("tubesheet.divider_to_row1_mm", t.divider_to_row1_mm)?
                * MM,
            thickness_m: positive("tubesheet.thickness_mm", t.thickness_mm)? * MM,
        };
        if spec.hole_diameter_m >= spec.pitch_m {
            return Err(invalid(
                "tubesheet.hole_diameter_mm",
                "must be smaller than the pitch (holes would overlap)",
                t.hole_diameter_mm,
            ));
        }
        if spec.drilled_diameter_m >= spec.pitch_m || spec.drilled_diameter_m < spec.hole_diameter_m
        {
            return Err(invalid(
                "tubesheet.drilled_diameter_mm",
                "must be at least the hole diameter and below the pitch",
                t.drilled_diameter_mm,
            ));
        }
        if spec.outline_radius_m <= spec.edge_margin_m + spec.divider_to_row1_m + spec.pitch_m {
            return Err(invalid(
                "tubesheet.outline_radius_mm",
                "leaves no room for holes after the edge margin and divider lane",
                t.outline_radius_mm,
            ));
        }
        let grid = Arc::new(HoleGrid::new(spec));
        for &[r, c] in &t.drilled_holes {
            if !grid.contains(HoleId::new(r, c)) {
                return Err(invalid(
                    "tubesheet.drilled_holes",
                    "names a hole that is not on the sheet",
                    [r, c],
                ));
            }
        }
        let p = &t.placement;
        let reference_hole = HoleId::new(p.reference_hole[0], p.reference_hole[1]);
        if !grid.contains(reference_hole) {
            return Err(invalid(
                "tubesheet.placement.reference_hole",
                "is not on the sheet",
                p.reference_hole,
            ));
        }
        let placement = Placement {
            reference_hole,
            reference_base_xy_m: [
                finite(
                    "tubesheet.placement.reference_base_xy_mm",
                    p.reference_base_xy_mm[0],
                )? * MM,
                finite(
                    "tubesheet.placement.reference_base_xy_mm",
                    p.reference_base_xy_mm[1],
                )? * MM,
            ],
            yaw_rad: finite("tubesheet.placement.yaw_deg", p.yaw_deg)?.to_radians(),
        };
        let nominal_height_m = positive("tubesheet.placement.height_mm", p.height_mm)? * MM;

        let ee = self.end_effector.validate(&grid)?;
        let docking = self.docking.validate(&grid, &ee)?;
        let environment = self
            .environment
            .validate(&grid, &placement, nominal_height_m)?;

        let a = &self.arm;
        if a.urdf.trim().is_empty() {
            return Err(invalid(
                "arm.urdf",
                "must name a URDF file or builtin:merlin",
                &a.urdf,
            ));
        }
        let mut home_rad = [0.0; 6];
        for (i, d) in a.home_deg.iter().enumerate() {
            home_rad[i] = finite("arm.home_deg", *d)?.to_radians();
        }
        let arm = ArmSpec {
            urdf: a.urdf.clone(),
            tip_link: a.tip_link.clone(),
            home_rad,
            joint_repeatability_rad: non_negative(
                "arm.joint_repeatability_deg",
                a.joint_repeatability_deg,
            )?
            .to_radians(),
        };

        let r = &self.sensors.range;
        let range = RangeSpec {
            beam_rad: positive("sensors.range.beam_deg", r.beam_deg)?.to_radians(),
            min_m: positive("sensors.range.min_mm", r.min_mm)? * MM,
            max_m: positive("sensors.range.max_mm", r.max_mm)? * MM,
            sigma_m: positive("sensors.range.sigma_mm", r.sigma_mm)? * MM,
            gross_overlap: fraction("sensors.range.gross_overlap", r.gross_overlap)?,
            dropout_probability: fraction(
                "sensors.range.dropout_probability",
                r.dropout_probability,
            )?,
        };
        if range.min_m >= range.max_m {
            return Err(invalid(
                "sensors.range.min_mm",
                "must be below sensors.range.max_mm",
                r.min_mm,
            ));
        }
        let c = &self.sensors.camera;
        if c.image_size[0] == 0
            || c.image_size[1] == 0
            || c.image_size[0] > 8192
            || c.image_size[1] > 8192
        {
            return Err(invalid(
                "sensors.camera.image_size",
                "must be 1..8192 pixels each",
                c.image_size,
            ));
        }
        let camera = CameraSpec {
            image_size: c.image_size,
            pixel_size_mm: [
                positive("sensors.camera.pixel_size_mm", c.pixel_size_mm[0])?,
                positive("sensors.camera.pixel_size_mm", c.pixel_size_mm[1])?,
            ],
            center_px: [
                finite("sensors.camera.center_px", c.center_px[0])?,
                finite("sensors.camera.center_px", c.center_px[1])?,
            ],
            f_mm: positive("sensors.camera.f_mm", c.f_mm)?,
            kappa1: finite("sensors.camera.kappa1", c.kappa1)?,
            kappa2: finite("sensors.camera.kappa2", c.kappa2)?,
            sx: positive("sensors.camera.sx", c.sx)?,
            noise_grey: non_negative("sensors.camera.noise_grey", c.noise_grey)?,
        };
        if docking.ranging_standoff_m < range.min_m || docking.ranging_standoff_m > range.max_m {
            return Err(invalid(
                "docking.ranging_standoff_mm",
                "must lie within the range sensors' span (sensors.range.min_mm..max_mm)",
                docking.ranging_standoff_m / MM,
            ));
        }
        let c = &self.calibration;
        let mut target_xyz = [0.0; 3];
        let mut target_rpy = [0.0; 3];
        for i in 0..3 {
            target_xyz[i] = finite("calibration.target_position_mm", c.target_position_mm[i])? * MM;
            target_rpy[i] = finite("calibration.target_rpy_deg", c.target_rpy_deg[i])?.to_radians();
        }
        if !(3..=40).contains(&c.poses) {
            return Err(invalid("calibration.poses", "must be 3..=40", c.poses));
        }
        let tilt = non_negative("calibration.tilt_deg", c.tilt_deg)?;
        if tilt > 20.0 {
            return Err(invalid("calibration.tilt_deg", "must be at most 20", tilt));
        }
        let calibration = CalibrationSpec {
            base_from_target: Isometry3::from_parts(
                Translation3::new(target_xyz[0], target_xyz[1], target_xyz[2]),
                nalgebra::UnitQuaternion::from_euler_angles(
                    target_rpy[0],
                    target_rpy[1],
                    target_rpy[2],
                ),
            ),
            camera_standoff_m: positive("calibration.camera_standoff_mm", c.camera_standoff_mm)?
                * MM,
            poses: c.poses,
            tilt_rad: tilt.to_radians(),
        };
        // The fixture is in the cell for good: an obstacle like any other, from the target's
        // near plate (B, 20 mm toward the camera) up to the face (target z points down).
        let mut environment = environment;
        let face_gap_m = (calibration.base_from_target.translation.z - nominal_height_m).abs();
        let near_m = 0.020;
        environment.obstacles.push(BoxObstacle {
            name: "calibration target".into(),
            base_from_box: calibration.base_from_target
                * Isometry3::translation(0.0, 0.0, (near_m - face_gap_m) / 2.0),
            half_extents_m: Vector3::new(0.045, 0.020, (near_m + face_gap_m) / 2.0),
        });
        let tp = &t.prior;
        Ok(Scenario {
            grid,
            placement,
            nominal_height_m,
            prior_height_sigma_m: positive("tubesheet.prior.height_sigma_mm", tp.height_sigma_mm)?
                * MM,
            prior_attitude_sigma_rad: positive(
                "tubesheet.prior.attitude_sigma_deg",
                tp.attitude_sigma_deg,
            )?
            .to_radians(),
            prior_hole_sigma_m: positive(
                "tubesheet.prior.hole_position_sigma_mm",
                tp.hole_position_sigma_mm,
            )? * MM,
            docking,
            calibration,
            environment,
            end_effector: ee,
            arm,
            range,
            camera,
        })
    }
}

impl RawEndEffector {
    fn validate(&self, grid: &HoleGrid) -> Result<EndEffector, ScenarioError> {
        let w = positive("end_effector.plate_size_mm", self.plate_size_mm[0])? * MM;
        let h = positive("end_effector.plate_size_mm", self.plate_size_mm[1])? * MM;
        let inside = |x: f64, y: f64| x.abs() <= w / 2.0 && y.abs() <= h / 2.0;
        if self.pegs_mm.len() != 4 {
            return Err(invalid(
                "end_effector.pegs_mm",
                "must list exactly 4 pegs",
                self.pegs_mm.len(),
            ));
        }
        let pegs: Vec<Point2<f64>> = self
            .pegs_mm
            .iter()
            .map(|p| Point2::new(p[0] * MM, p[1] * MM))
            .collect();
        let pitch = grid.spec.pitch_m;
        for (i, p) in pegs.iter().enumerate() {
            if !p.x.is_finite() || !p.y.is_finite() || !inside(p.x, p.y) {
                return Err(invalid(
                    "end_effector.pegs_mm",
                    &format!("peg {} must lie on the plate", i + 1),
                    self.pegs_mm[i],
                ));
            }
            // Pegs fit the grid: every peg offset from peg 1 is a whole number of pitches.
            let d = (p - pegs[0]) / pitch;
            let off = (d.x - d.x.round()).abs().max((d.y - d.y.round()).abs()) * pitch;
            if off > 0.2e-3 {
                return Err(invalid(
                    "end_effector.pegs_mm",
                    &format!(
                        "do not fit the hole grid: peg {} is {:.2} mm off a whole number of pitches from peg 1",
                        i + 1,
                        off / MM
                    ),
                    self.pegs_mm[i],
                ));
            }
            for (j, q) in pegs.iter().enumerate().take(i) {
                if (p - q).norm() < pitch / 2.0 {
                    return Err(invalid(
                        "end_effector.pegs_mm",
                        &format!("pegs {} and {} share a hole", j + 1, i + 1),
                        self.pegs_mm[i],
                    ));
                }
            }
        }
        let pk = &self.peg;
        let length = positive("end_effector.peg.length_mm", pk.length_mm)? * MM;
        let taper_length = positive("end_effector.peg.taper_length_mm", pk.taper_length_mm)? * MM;
        let taper = non_negative("end_effector.peg.taper_deg", pk.taper_deg)?.to_radians();
        let max_radius =
            positive("end_effector.peg.max_diameter_mm", pk.max_diameter_mm)? * MM / 2.0;
        let chamfer = positive("end_effector.peg.chamfer_deg", pk.chamfer_deg)?.to_radians();
        let tip_radius =
            positive("end_effector.peg.tip_diameter_mm", pk.tip_diameter_mm)? * MM / 2.0;
        if taper_length > length {
            return Err(invalid(
                "end_effector.peg.taper_length_mm",
                "must not exceed the peg length",
                pk.taper_length_mm,
            ));
        }
        if chamfer >= std::f64::consts::FRAC_PI_2 {
            return Err(invalid(
                "end_effector.peg.chamfer_deg",
                "must be below 90 degrees",
                pk.chamfer_deg,
            ));
        }
        // The chamfer meets the taper where r_taper(s) = tip + s·tan(chamfer).
        let taper_tip_radius = max_radius - taper_length * taper.tan();
        if tip_radius >= taper_tip_radius {
            return Err(invalid(
                "end_effector.peg.tip_diameter_mm",
                "must be smaller than the tapered end's diameter",
                pk.tip_diameter_mm,
            ));
        }
        let chamfer_length = (taper_tip_radius - tip_radius) / (chamfer.tan() - taper.tan());
        if !(chamfer_length > 0.0 && chamfer_length < taper_length) {
            return Err(invalid(
                "end_effector.peg",
                "chamfer does not fit within the taper",
                pk.chamfer_deg,
            ));
        }
        let peg = PegProfile {
            length_m: length,
            tip_radius_m: tip_radius,
            chamfer_length_m: chamfer_length,
            chamfer_end_radius_m: tip_radius + chamfer_length * chamfer.tan(),
            taper_length_m: taper_length,
            max_radius_m: max_radius,
        };
        if 2.0 * max_radius >= grid.spec.drilled_diameter_m {
            return Err(invalid(
                "end_effector.peg.max_diameter_mm",
                "must be smaller than the docking holes (tubesheet.drilled_diameter_mm)",
                pk.max_diameter_mm,
            ));
        }
        if self.range_sensors_mm.len() != 3 {
            return Err(invalid(
                "end_effector.range_sensors_mm",
                "must list exactly 3 sensors",
                self.range_sensors_mm.len(),
            ));
        }
        let sensors: Vec<Point2<f64>> = self
            .range_sensors_mm
            .iter()
            .map(|p| Point2::new(p[0] * MM, p[1] * MM))
            .collect();
        for (i, s) in sensors.iter().enumerate() {
            if !s.x.is_finite() || !s.y.is_finite() || !inside(s.x, s.y) {
                return Err(invalid(
                    "end_effector.range_sensors_mm",
                    &format!("sensor {} must lie on the plate", i + 1),
                    self.range_sensors_mm[i],
                ));
            }
        }
        let e1 = sensors[1] - sensors[0];
        let e2 = sensors[2] - sensors[0];
        let area = 0.5 * (e1.x * e2.y - e1.y * e2.x).abs();
        if area < 1e-4 {
            return Err(invalid(
                "end_effector.range_sensors_mm",
                "are (nearly) collinear: the triad cannot measure attitude",
                format!("triangle area {:.1} mm²", area / (MM * MM)),
            ));
        }
        let flange_to_plate =
            positive("end_effector.flange_to_plate_mm", self.flange_to_plate_mm)? * MM;
        let cp = self.camera_position_mm;
        let cr = self.camera_rpy_deg;
        for v in cp.iter().chain(cr.iter()) {
            finite("end_effector.camera_position_mm / camera_rpy_deg", *v)?;
        }
        Ok(EndEffector {
            flange_from_plate: Isometry3::translation(0.0, 0.0, flange_to_plate),
            plate_size_m: [w, h],
            plate_thickness_m: positive(
                "end_effector.plate_thickness_mm",
                self.plate_thickness_mm,
            )? * MM,
            pegs: [pegs[0], pegs[1], pegs[2], pegs[3]],
            peg,
            range_sensors: [sensors[0], sensors[1], sensors[2]],
            plate_from_camera: Isometry3::from_parts(
                Translation3::new(cp[0] * MM, cp[1] * MM, cp[2] * MM),
                attitude_rotation(cr[0].to_radians(), cr[1].to_radians(), cr[2].to_radians()),
            ),
        })
    }
}

impl RawDocking {
    fn validate(&self, grid: &HoleGrid, ee: &EndEffector) -> Result<DockingSpec, ScenarioError> {
        if self.site.len() != 4 {
            return Err(invalid(
                "docking.site",
                "must list 4 holes (peg 1..4)",
                self.site.len(),
            ));
        }
        let site: Vec<HoleId> = self.site.iter().map(|&[r, c]| HoleId::new(r, c)).collect();
        for (i, h) in site.iter().enumerate() {
            if !grid.contains(*h) {
                return Err(invalid(
                    "docking.site",
                    &format!("hole {} is not on the sheet", i + 1),
                    self.site[i],
                ));
            }
        }
        // The site's pattern must be the pegs' pattern (same offsets from peg 1, any of the
        // four right-angle yaws of the plate).
        let pitch = grid.spec.pitch_m;
        let site_offsets: Vec<Vector2<f64>> = site
            .iter()
            .map(|h| {
                Vector2::new(
                    (h.col as f64 - site[0].col as f64) * pitch,
                    (h.row as f64 - site[0].row as f64) * pitch,
                )
            })
            .collect();
        let fits = (0..4).any(|k| {
            let rot = super::frames::rot_z(k as f64 * std::f64::consts::FRAC_PI_2);
            (0..4).all(|i| {
                let peg = ee.pegs[i] - ee.pegs[0];
                let p = rot * nalgebra::Vector3::new(peg.x, peg.y, 0.0);
                (Vector2::new(p.x, p.y) - site_offsets[i]).norm() < 0.2e-3
            })
        });
        if !fits {
            return Err(invalid(
                "docking.site",
                "does not match the pegs' pattern",
                &self.site,
            ));
        }
        Ok(DockingSpec {
            site: [site[0], site[1], site[2], site[3]],
            camera_standoff_m: positive("docking.camera_standoff_mm", self.camera_standoff_mm)?
                * MM,
            approach_m: positive("docking.approach_mm", self.approach_mm)? * MM,
            insertion_depth_m: positive("docking.insertion_depth_mm", self.insertion_depth_mm)?
                * MM,
            ranging_standoff_m: positive("docking.ranging_standoff_mm", self.ranging_standoff_mm)?
                * MM,
        })
    }
}

impl RawEnvironment {
    fn validate(
        &self,
        grid: &HoleGrid,
        placement: &Placement,
        height_m: f64,
    ) -> Result<Environment, ScenarioError> {
        // The nominal base_from_tubesheet, for placing the bowl and divider.
        let reference = grid.nominal(placement.reference_hole).unwrap_or_default();
        let [bx, by] = placement.reference_base_xy_m;
        let base_from_ts = Isometry3::from_parts(
            Translation3::new(bx, by, height_m),
            attitude_rotation(0.0, 0.0, placement.yaw_rad),
        ) * Isometry3::translation(-reference.x, -reference.y, 0.0);
        let c = grid.outline_center;
        let bowl_center = base_from_ts * nalgebra::Point3::new(c.x, c.y, 0.0);
        let radius = grid.spec.outline_radius_m;
        let bowl = self.bowl.then_some((bowl_center, radius));
        let divider = self.divider.then(|| {
            let p = base_from_ts * nalgebra::Point3::new(c.x, c.y, 0.0);
            (p, base_from_ts * Vector3::y())
        });
        let az = finite("environment.manway_azimuth_deg", self.manway_azimuth_deg)?.to_radians();
        let el = finite(
            "environment.manway_elevation_deg",
            self.manway_elevation_deg,
        )?
        .to_radians();
        let dir_ts = Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), -el.sin());
        let manway = Some((
            bowl_center + base_from_ts.rotation * dir_ts * radius,
            positive("environment.manway_diameter_mm", self.manway_diameter_mm)? * MM,
        ));
        let mut obstacles = Vec::new();
        for (i, o) in self.obstacles.iter().enumerate() {
            let field = format!("environment.obstacles[{i}]");
            for v in o.center_mm.iter().chain(o.rpy_deg.iter()) {
                finite(&format!("{field}.center_mm / rpy_deg"), *v)?;
            }
            for v in o.half_extents_mm {
                positive(&format!("{field}.half_extents_mm"), v)?;
            }
            obstacles.push(BoxObstacle {
                name: if o.name.is_empty() {
                    format!("obstacle {}", i + 1)
                } else {
                    o.name.clone()
                },
                base_from_box: Isometry3::from_parts(
                    Translation3::new(
                        o.center_mm[0] * MM,
                        o.center_mm[1] * MM,
                        o.center_mm[2] * MM,
                    ),
                    attitude_rotation(
                        o.rpy_deg[0].to_radians(),
                        o.rpy_deg[1].to_radians(),
                        o.rpy_deg[2].to_radians(),
                    ),
                ),
                half_extents_m: Vector3::new(
                    o.half_extents_mm[0],
                    o.half_extents_mm[1],
                    o.half_extents_mm[2],
                ) * MM,
            });
        }
        Ok(Environment {
            bowl,
            divider,
            manway,
            obstacles,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mockup_parses_with_report_geometry() {
        let s = Scenario::mockup();
        assert!((s.grid.spec.pitch_m - 1.25 * 0.0254).abs() < 1e-12);
        assert!((s.grid.spec.hole_diameter_m - 0.75 * 0.0254).abs() < 1e-12);
        assert!((s.grid.spec.drilled_diameter_m - 0.8125 * 0.0254).abs() < 1e-12);
        assert!(s.grid.hole_count() >= 3000);
        assert!((s.end_effector.peg.max_radius_m * 2.0 - 0.70 * 0.0254).abs() < 1e-12);
        assert!(
            (s.range.min_m - 4.0 * 0.0254).abs() < 1e-12
                && (s.range.max_m - 24.0 * 0.0254).abs() < 1e-12
        );
        let clearance =
            (s.grid.spec.drilled_diameter_m - 2.0 * s.end_effector.peg.max_radius_m) / 2.0;
        assert!((clearance - 1.43e-3).abs() < 0.01e-3, "{clearance}");
        // The default site is drilled.
        for h in s.docking.site {
            assert_eq!(s.grid.diameter(h), s.grid.spec.drilled_diameter_m);
        }
    }

    #[test]
    fn peg_profile_is_continuous_and_monotone() {
        let p = Scenario::mockup().end_effector.peg;
        let mut last = 0.0;
        for i in 0..=1000 {
            let s = p.length_m * i as f64 / 1000.0;
            let r = p.radius_at(s);
            assert!(r >= last - 1e-15, "radius decreases at {s}");
            last = r;
        }
        assert!((p.radius_at(0.0) - p.tip_radius_m).abs() < 1e-15);
        assert!((p.radius_at(p.length_m) - p.max_radius_m).abs() < 1e-15);
    }

    /// The `[truth]` table is the simulator's: the cell's scenario is the same with or without
    /// it, and a misspelt top-level table is still refused.
    #[test]
    fn truth_table_is_skipped() {
        let s = Scenario::from_toml_str("[truth]\nbow_deg = 3.0\n").unwrap();
        assert_eq!(s, Scenario::mockup());
        assert!(err("[truthx]\nbow_deg = 1.0\n").contains("unknown field `truthx`"));
    }

    fn err(text: &str) -> String {
        Scenario::from_toml_str(text).unwrap_err().to_string()
    }

    #[test]
    fn bad_scenarios_name_the_field() {
        assert!(err("[tubesheet]\npitch_mm = -3.0\n").contains("tubesheet.pitch_mm"));
        assert!(err("[tubesheet]\npitchmm = 3.0\n").contains("pitchmm"));
        assert!(err("[tubesheet]\npitch_mm = \"wide\"\n").contains("pitch_mm"));
        assert!(err("[tubesheet]\nhole_diameter_mm = 40.0\n").contains("hole_diameter_mm"));
        assert!(
            err("[end_effector]\npegs_mm = [[0.0, 0.0], [40.0, 0.0], [0.0, 63.5], [63.5, 63.5]]\n")
                .contains("do not fit the hole grid")
        );
        assert!(
            err("[end_effector]\nrange_sensors_mm = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]]\n")
                .contains("collinear")
        );
        assert!(
            err("[docking]\nsite = [[8, 45], [8, 48], [12, 45], [12, 49]]\n")
                .contains("pegs' pattern")
        );
        assert!(
            err("[docking]\nsite = [[8, 45], [8, 49], [12, 45], [900, 49]]\n")
                .contains("not on the sheet")
        );
        assert!(err("[sensors.range]\nmin_mm = 700.0\n").contains("sensors.range.min_mm"));
        assert!(err("not toml at all").contains("TOML"));
        assert!(err("[end_effector.peg]\nmax_diameter_mm = 25.0\n").contains("max_diameter_mm"));
    }

    #[test]
    fn environment_places_the_bowl_around_the_arm() {
        let s = Scenario::mockup();
        let (c, r) = s.environment.bowl.unwrap();
        // The arm's base (origin) is inside the bowl with room to spare.
        assert!(c.coords.norm() < r - 0.1, "{} vs {r}", c.coords.norm());
        let (p, n) = s.environment.divider.unwrap();
        assert!(
            (nalgebra::Point3::origin() - p).dot(&n) > 0.1,
            "base on the arm's side of the divider"
        );
    }
}
