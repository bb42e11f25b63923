//! The ground truth: a true world drawn from the scenario's nominal one by seeded deviations,
//! each within its bound in the simulator's [`TruthSpec`].
//!
//! The truth is what the plant really is — the sheet's true height and attitude, its bow (a
//! curved face, not a plane), every hole's true position, status and frayed rim, the camera's
//! true intrinsics and mounting, the arm's own kinematic errors. The engine never reads it: it
//! only sees readings the simulated sensors make of it. Success is judged against it.
//!
//! Frames: the true `tubesheet` frame is placed by the same convention as the model's (the
//! reference hole at `(reference_base_xy, height)`, turned by `Rx(roll)·Ry(pitch)·Rz(yaw)`), with
//! the true height and attitude; the bowed face is `z = sag(x, y)` in it (see
//! [`super::render::TrueFace`]). The bow is anchored so that the true face passes through the
//! placed point at the reference hole (where height is defined); hole R1C1, far away, is where
//! the bowed face's sag is zero. Metres, radians.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::camera::TsaiIntrinsics;
use crate::engine::geometry::frames::{attitude_rotation, rpy_from_normal};
use crate::engine::geometry::{HoleId, HoleStatus, Scenario};
use crate::engine::kinematics::{ArmModel, Joints};

use super::render::{self, Fray, Lighting, TrueFace, TrueHole};
use super::truth::TruthSpec;

/// Why a true world could not be drawn.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorldError {
    #[error("the simulated face is invalid: {0}")]
    Face(String),
    #[error("the simulated arm is invalid: {0}")]
    Arm(String),
}

/// The truth of one simulated cell.
#[derive(Debug, Clone)]
pub struct TrueWorld {
    pub seed: u64,
    pub scenario: Arc<Scenario>,
    /// True height of the face's flat frame at the reference hole, and its roll and pitch.
    pub height_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub base_from_tubesheet: Isometry3<f64>,
    pub face: TrueFace,
    /// Every hole, in the grid's row-major order of existing holes.
    pub holes: Vec<TrueHole>,
    /// Dense grid index → position in `holes`.
    hole_slot: Vec<Option<u32>>,
    pub camera: TsaiIntrinsics,
    pub plate_from_camera: Isometry3<f64>,
    /// The arm as it really is (joint zero offsets and link length errors applied).
    pub arm: ArmModel,
    pub joint_zero_offsets_rad: Joints,
    pub lighting: Lighting,
    /// Where the calibration target really is (its fixture deviates from the scenario's).
    pub base_from_target: Isometry3<f64>,
}

fn uniform(rng: &mut ChaCha8Rng, half_width: f64) -> f64 {
    if half_width > 0.0 {
        rng.random_range(-half_width..=half_width)
    } else {
        0.0
    }
}

/// Converts the render crate's status into the model's.
pub fn model_status(s: render::HoleStatus) -> HoleStatus {
    match s {
        render::HoleStatus::Open => HoleStatus::Open,
        render::HoleStatus::Plugged => HoleStatus::Plugged,
        render::HoleStatus::Sleeved => HoleStatus::Sleeved,
    }
}

impl TrueWorld {
    /// The truth the viewer overlays on the model (a plain value, built once at start-up):
    /// the true sheet pose, its bow, and every hole's true centre in the model's hole order.
    pub fn overlay(&self) -> crate::protocol::scene::TruthOverlay {
        use crate::protocol::scene::{Bow, Pose, TrueHoles, TruthOverlay, round_um};
        TruthOverlay {
            base_from_tubesheet: Pose::of(&self.base_from_tubesheet),
            bow: self.face.bow.map(|b| Bow {
                center_xy_m: b.center_xy_m,
                radius_m: b.radius_m,
            }),
            holes: TrueHoles {
                x_m: self
                    .holes
                    .iter()
                    .map(|h| round_um(h.center_xy_m[0]))
                    .collect(),
                y_m: self
                    .holes
                    .iter()
                    .map(|h| round_um(h.center_xy_m[1]))
                    .collect(),
            },
        }
    }

    /// Draws a true world around the scenario's nominal one, each deviation within its bound
    /// in `truth`. `bow_deg` overrides the truth's bow when given. The same seed gives the same
    /// world, bit for bit.
    pub fn draw(
        scenario: Arc<Scenario>,
        truth: &TruthSpec,
        nominal_arm: &ArmModel,
        seed: u64,
        bow_deg: Option<f64>,
    ) -> Result<TrueWorld, WorldError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7475_6265_646f_636b);
        let t = truth;
        let mm = 1e-3;
        let height_m = scenario.nominal_height_m + uniform(&mut rng, t.height_dev_mm * mm);
        let roll_rad = uniform(&mut rng, t.attitude_dev_deg.to_radians());
        let pitch_rad = uniform(&mut rng, t.attitude_dev_deg.to_radians());
        let grid = &scenario.grid;
        let placement = &scenario.placement;
        let reference = grid.nominal(placement.reference_hole).unwrap_or_default();
        let [bx, by] = placement.reference_base_xy_m;
        let base_from_tubesheet = Isometry3::from_parts(
            Translation3::new(bx, by, height_m),
            attitude_rotation(roll_rad, pitch_rad, placement.yaw_rad),
        ) * Isometry3::translation(-reference.x, -reference.y, 0.0);

        let bow = bow_deg.unwrap_or(t.bow_deg);
        let span = t.bow_span_mm * mm;
        let face = if bow > 0.0 {
            let center = [
                reference.x + uniform(&mut rng, span / 2.0),
                reference.y + uniform(&mut rng, span / 2.0),
            ];
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            TrueFace::bowed(center, sign * bow.to_radians(), span)
                .map_err(|e| WorldError::Face(e.to_string()))?
        } else {
            TrueFace::flat()
        };

        // The bow is anchored at R1C1 (sag(0, 0) = 0); shift the frame along its normal so that
        // the true face passes through the placed point at the reference hole, where the height
        // is defined.
        let sag_at_reference = face
            .sag(reference.x, reference.y)
            .ok_or_else(|| WorldError::Face("the bow does not reach the reference hole".into()))?;
        let base_from_tubesheet =
            base_from_tubesheet * Isometry3::translation(0.0, 0.0, -sag_at_reference);

        let mut holes = Vec::with_capacity(grid.hole_count());
        let mut hole_slot = vec![None; grid.rows as usize * grid.cols as usize];
        let fray_scale = if t.fray_mm > 0.0 { 1.0 } else { 0.0 };
        for id in grid.holes() {
            let n = grid.nominal(id).unwrap_or_default();
            let drilled = grid.spec.drilled_holes.contains(&id);
            let roll: f64 = rng.random();
            let status = if drilled {
                render::HoleStatus::Open
            } else if roll < t.plugged_fraction {
                render::HoleStatus::Plugged
            } else if roll < t.plugged_fraction + t.sleeved_fraction {
                render::HoleStatus::Sleeved
            } else {
                render::HoleStatus::Open
            };
            let dev = t.hole_position_dev_mm * mm;
            // Drawn at the common bound and scaled, so that every other draw stays as it was.
            let scale = if drilled && t.hole_position_dev_mm > 0.0 {
                t.drilled_position_dev_mm / t.hole_position_dev_mm
            } else {
                1.0
            };
            let mut fray = Fray::random(rng.random());
            if fray_scale == 0.0 {
                fray = Fray::none();
            }
            if let Some(i) = grid.index(id) {
                hole_slot[i] = Some(holes.len() as u32);
            }
            holes.push(TrueHole {
                row: id.row as u32,
                col: id.col as u32,
                center_xy_m: [
                    n.x + scale * uniform(&mut rng, dev),
                    n.y + scale * uniform(&mut rng, dev),
                ],
                radius_m: grid.diameter(id) / 2.0,
                status,
                fray,
            });
        }

        let c = &scenario.camera;
        let camera = TsaiIntrinsics {
            f_mm: c.f_mm * (1.0 + uniform(&mut rng, t.camera_f_rel_dev)),
            kappa1: c.kappa1 * (1.0 + uniform(&mut rng, t.camera_kappa1_rel_dev)),
            kappa2: c.kappa2,
            sx: c.sx * (1.0 + uniform(&mut rng, t.camera_sx_dev)),
            center_px: [
                c.center_px[0] + uniform(&mut rng, t.camera_center_dev_px),
                c.center_px[1] + uniform(&mut rng, t.camera_center_dev_px),
            ],
            pixel_size_mm: c.pixel_size_mm,
            image_size: c.image_size,
        };
        let md = t.camera_mount_dev_mm * mm;
        let ma = t.camera_mount_dev_deg.to_radians();
        let mount_error = Isometry3::from_parts(
            Translation3::new(
                uniform(&mut rng, md),
                uniform(&mut rng, md),
                uniform(&mut rng, md),
            ),
            UnitQuaternion::from_euler_angles(
                uniform(&mut rng, ma),
                uniform(&mut rng, ma),
                uniform(&mut rng, ma),
            ),
        );
        let plate_from_camera = scenario.end_effector.plate_from_camera * mount_error;

        let mut joint_zero_offsets_rad = [0.0; 6];
        for o in joint_zero_offsets_rad.iter_mut() {
            *o = uniform(&mut rng, t.joint_zero_offset_deg.to_radians());
        }
        let length_errors: Vec<f64> = (0..nominal_arm.links().len())
            .map(|_| uniform(&mut rng, t.link_length_dev_mm * mm))
            .collect();
        let arm = nominal_arm
            .with_errors(&joint_zero_offsets_rad, &length_errors)
            .map_err(|e| WorldError::Arm(e.to_string()))?;
        let mut lighting = Lighting::random(rng.random());
        lighting.noise_sigma_grey = c.noise_grey;
        lighting.falloff = lighting.falloff.min(t.lighting_falloff);
        // Drawn last, so that adding it left every earlier draw (and the benchmarks' worlds)
        // as it was.
        let td = t.calibration_target_dev_mm * mm;
        let ta = t.calibration_target_dev_deg.to_radians();
        let base_from_target = Isometry3::from_parts(
            Translation3::new(
                uniform(&mut rng, td),
                uniform(&mut rng, td),
                uniform(&mut rng, td),
            ),
            UnitQuaternion::from_euler_angles(
                uniform(&mut rng, ta),
                uniform(&mut rng, ta),
                uniform(&mut rng, ta),
            ),
        ) * scenario.calibration.base_from_target;
        Ok(TrueWorld {
            seed,
            scenario,
            height_m,
            roll_rad,
            pitch_rad,
            base_from_tubesheet,
            face,
            holes,
            hole_slot,
            camera,
            plate_from_camera,
            arm,
            joint_zero_offsets_rad,
            lighting,
            base_from_target,
        })
    }

    /// The true hole, if it is on the sheet.
    pub fn hole(&self, id: HoleId) -> Option<&TrueHole> {
        let i = self.scenario.grid.index(id)?;
        self.hole_slot[i].map(|s| &self.holes[s as usize])
    }

    /// A point of the true face above tubesheet-frame (x, y), in the tubesheet frame.
    pub fn face_point_in_tubesheet(&self, x: f64, y: f64) -> Option<Point3<f64>> {
        self.face.sag(x, y).map(|z| Point3::new(x, y, z))
    }

    /// The face's true normal at tubesheet-frame (x, y), in the tubesheet frame.
    pub fn face_normal_in_tubesheet(&self, x: f64, y: f64) -> Option<Vector3<f64>> {
        let (_, g, _) = self.face.sag_and_gradient(x, y)?;
        Vector3::new(-g[0], -g[1], 1.0).try_normalize(1e-15)
    }

    /// The true centre of a hole's entry (on the face) and its axis, in the base frame.
    pub fn hole_entry_in_base(&self, id: HoleId) -> Option<(Point3<f64>, Vector3<f64>)> {
        let h = self.hole(id)?;
        let [x, y] = h.center_xy_m;
        let p = self.face_point_in_tubesheet(x, y)?;
        let n = self.face_normal_in_tubesheet(x, y)?;
        Some((self.base_from_tubesheet * p, self.base_from_tubesheet * n))
    }

    /// The true local plane at a hole, as (height, roll, pitch) in the model's convention: the
    /// tangent plane's normal gives roll and pitch, and its height is where it crosses the
    /// vertical through the reference hole's base (x, y).
    pub fn local_plane_at(&self, id: HoleId) -> Option<(f64, f64, f64)> {
        let (p, n) = self.hole_entry_in_base(id)?;
        let (roll, pitch) = rpy_from_normal(&n)?;
        let [bx, by] = self.scenario.placement.reference_base_xy_m;
        // n·(x − p) = 0 at (bx, by, h).
        let h = p.z - (n.x * (bx - p.x) + n.y * (by - p.y)) / n.z;
        Some((h, roll, pitch))
    }

    /// The true local plane at the centre of the scenario's default docking site (the mean of
    /// its four holes' tangent planes).
    pub fn local_plane_at_site(&self, site: &[HoleId; 4]) -> Option<(f64, f64, f64)> {
        let mut sum = (0.0, 0.0, 0.0);
        for h in site {
            let (a, b, c) = self.local_plane_at(*h)?;
            sum = (sum.0 + a / 4.0, sum.1 + b / 4.0, sum.2 + c / 4.0);
        }
        Some(sum)
    }

    /// `base_from_flange` of the real arm at the joints it reports.
    pub fn base_from_flange(&self, reported: &Joints) -> Isometry3<f64> {
        self.arm.forward(reported)
    }

    /// `base_from_camera`, truly, at the joints the arm reports.
    pub fn base_from_camera(&self, reported: &Joints) -> Isometry3<f64> {
        self.base_from_flange(reported)
            * self.scenario.end_effector.flange_from_plate
            * self.plate_from_camera
    }

    /// What the true camera sees at the joints the arm reports: the face and, where it is in
    /// front of it, the calibration target on its fixture.
    pub fn capture(
        &self,
        renderer: &render::CameraRenderer,
        target: &render::TwoPlaneTarget,
        reported: &Joints,
        seed: u64,
    ) -> Result<render::Frame, render::RenderError> {
        let camera_from_target = self.base_from_camera(reported).inverse() * self.base_from_target;
        renderer.render_with_target(
            &self.camera,
            &self.tubesheet_from_camera(reported),
            target,
            &camera_from_target,
            seed,
        )
    }

    /// `tubesheet_from_camera`, truly, at the joints the arm reports.
    pub fn tubesheet_from_camera(&self, reported: &Joints) -> Isometry3<f64> {
        self.base_from_tubesheet.inverse()
            * self.base_from_flange(reported)
            * self.scenario.end_effector.flange_from_plate
            * self.plate_from_camera
    }
}
