//! The camera's calibration (report §6.3) as a method of [`Procedure`], and its result: the
//! camera as the engine knows it ([`CameraCalibration`]) and how it is stored.
//!
//! # calibrate (report §6.3)
//! `calibration.poses` views of the two-plane target on its fixture (the first square on,
//! the rest tilted by up to `calibration.tilt_rad` and turned about the optical axis), each:
//! guarded move, image, sub-pixel dot centroids ([`detect_target_points_with`], predictions
//! from the target pose, refined once by an affine fit), Tsai's calibration. The views are
//! aimed at the fixture's nominal place until one has seen all 24 dots, then at where that
//! view found the target. Views are dropped (each with a logged reason) when their dots are
//! not found, Tsai's fit fails or is implausible, their residual is over
//! [`VIEW_RMS_OVER_MEDIAN`] times the views' median, or they place the target more than
//! [`MAX_TARGET_DISAGREEMENT_M`] from where the others do (a grid registered a pitch off).
//! Then all views again together ([`refine_views`]: one set of intrinsics, a pose per view),
//! and the hand–eye solution ([`solve_hand_eye_near`], also started at the nominal mount) of
//! their poses for `flange_from_camera`. Many views (the mock-up: 30) because each arm pose
//! carries its own repeatability error, which only their number averages. The operator
//! confirms the start and accepts the result ([`CellIo::confirm`]).
//!
//! Frames and units: base frame, metres, radians, except where a name says mm or px.

use nalgebra::{
    Isometry3, Matrix2x3, Matrix6, Point2, Point3, Translation3, UnitQuaternion, Vector3,
};
use serde::Serialize;
use serde_json::{Value, json};

use super::{CellIo, Failure, Image, Procedure, Stats};
use crate::engine::calibration::{
    CalibrationInput, CalibrationOptions, CalibrationPoint, DarkBlob, DetectOptions,
    HandEyeObservation, SharedIntrinsics, TsaiCalibration, TwoPlaneTarget, ViewPoints, calibrate,
    dark_blobs, detect_target_points_with, refine_views, solve_hand_eye_near,
};
use crate::engine::camera::TsaiIntrinsics;
use crate::engine::geometry::{EndEffector, Scenario};
use crate::engine::kinematics::Joints;

/// The camera as the engine knows it: intrinsics and mounting, from the calibrate procedure
/// (or the scenario's nominal values before any calibration).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraCalibration {
    /// The stored calibration's id, if it is one.
    pub id: Option<i64>,
    pub intrinsics: TsaiIntrinsics,
    /// `flange_from_camera`, m.
    #[serde(serialize_with = "ser_iso")]
    pub flange_from_camera: Isometry3<f64>,
    /// Its covariance `(rotation rad, translation m)`, when measured.
    pub flange_from_camera_covariance: Option<Matrix6<f64>>,
}

fn ser_iso<S: serde::Serializer>(iso: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    iso_json(iso).serialize(s)
}

/// `{"translation_m":[3],"quaternion_xyzw":[4]}`.
pub fn iso_json(iso: &Isometry3<f64>) -> Value {
    let q = iso.rotation.quaternion();
    json!({"translation_m": [iso.translation.x, iso.translation.y, iso.translation.z],
        "quaternion_xyzw": [q.i, q.j, q.k, q.w]})
}

/// Reads [`iso_json`]'s shape back.
pub fn iso_from_json(v: &Value) -> Option<Isometry3<f64>> {
    let t: Vec<f64> = serde_json::from_value(v.get("translation_m")?.clone()).ok()?;
    let q: Vec<f64> = serde_json::from_value(v.get("quaternion_xyzw")?.clone()).ok()?;
    if t.len() != 3 || q.len() != 4 || !t.iter().chain(&q).all(|x| x.is_finite()) {
        return None;
    }
    let quat = nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]);
    if (quat.norm() - 1.0).abs() > 1e-6 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(quat),
    ))
}

impl CameraCalibration {
    /// The scenario's nominal camera and mounting (what an uncalibrated cell assumes).
    pub fn nominal(s: &Scenario) -> CameraCalibration {
        CameraCalibration {
            id: None,
            intrinsics: nominal_intrinsics(s),
            flange_from_camera: s.end_effector.flange_from_camera(),
            flange_from_camera_covariance: None,
        }
    }

    /// A stored calibration's parameters (`{"intrinsics", "flange_from_camera"}`, as the
    /// calibrate job stores them); `None` when they do not read back.
    pub fn from_stored(id: i64, params: &Value) -> Option<CameraCalibration> {
        let intrinsics: TsaiIntrinsics =
            serde_json::from_value(params.get("intrinsics")?.clone()).ok()?;
        let flange_from_camera = iso_from_json(params.get("flange_from_camera")?)?;
        let finite = [
            intrinsics.f_mm,
            intrinsics.kappa1,
            intrinsics.kappa2,
            intrinsics.sx,
        ]
        .iter()
        .chain(&intrinsics.center_px)
        .all(|v| v.is_finite());
        (finite && intrinsics.f_mm > 0.0 && intrinsics.sx > 0.0).then_some(CameraCalibration {
            id: Some(id),
            intrinsics,
            flange_from_camera,
            flange_from_camera_covariance: None,
        })
    }

    /// The end effector with the camera where this calibration puts it.
    pub(super) fn end_effector(&self, ee: &EndEffector) -> EndEffector {
        let mut e = ee.clone();
        e.plate_from_camera = ee.flange_from_plate.inverse() * self.flange_from_camera;
        e
    }
}

/// The scenario's nominal camera as Tsai intrinsics.
pub fn nominal_intrinsics(s: &Scenario) -> TsaiIntrinsics {
    let c = &s.camera;
    TsaiIntrinsics {
        f_mm: c.f_mm,
        kappa1: c.kappa1,
        kappa2: c.kappa2,
        sx: c.sx,
        center_px: c.center_px,
        pixel_size_mm: c.pixel_size_mm,
        image_size: c.image_size,
    }
}

/// A calibration's result (what the `calibrations` table stores).
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    pub camera: CameraCalibration,
    /// Per view: the arm joints, the points used, the Tsai result.
    pub views: Vec<CalibrationView>,
    pub hand_eye_chi2_per_dof: f64,
    pub hand_eye_rms_rotation_rad: f64,
    pub hand_eye_rms_translation_m: f64,
    pub stats: Stats,
}

/// One view of the target.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationView {
    pub joints_rad: Joints,
    pub points_found: usize,
    /// `(world mm, image px)` of every point used.
    pub points: Vec<([f64; 3], [f64; 2])>,
    pub calibration: TsaiCalibration,
}

impl<I: CellIo> Procedure<'_, I> {
    /// Drops the views (and their hand–eye observations) that have a reason in `why`, logging
    /// each reason with its figures.
    fn drop_views(
        &mut self,
        views: &mut Vec<CalibrationView>,
        observations: &mut Vec<HandEyeObservation>,
        why: &[Option<(String, Value)>],
    ) {
        for (reason, data) in why.iter().flatten() {
            self.event("calibration", reason, data.clone());
        }
        let mut keep = why.iter().map(Option::is_none);
        let mut keep2 = why.iter().map(Option::is_none);
        views.retain(|_| keep.next().unwrap_or(true));
        observations.retain(|_| keep2.next().unwrap_or(true));
    }

    /// The calibrate procedure (module docs).
    pub fn calibrate(&mut self) -> Result<CalibrationReport, Failure> {
        let s = self.scenario;
        let spec = &s.calibration;
        let target = TwoPlaneTarget::report_default();
        let world_mm = target.points_mm();
        let centre_mm =
            world_mm.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / world_mm.len() as f64;
        if !io!(self.confirm(
            "The camera will view the calibration target on its fixture. Start?",
            json!({"views": spec.poses})
        ))? {
            return Err(Failure::abort(
                "calibration",
                "the operator declined to start",
            ));
        }
        let nominal_cam = s.end_effector.flange_from_camera();
        let nominal_k = nominal_intrinsics(s);
        let mut views: Vec<CalibrationView> = Vec::new();
        let mut observations = Vec::new();
        // Where the views are aimed: the fixture's nominal place until a view has seen every
        // dot, then where that view found the target (the fixture's placement is known to a
        // few mm only; aimed at the nominal place, tilted views can lose the target's edge
        // columns, and with them the one-pitch ambiguity of the dot grid opens).
        let mut base_from_target = spec.base_from_target;
        let mut aimed = false;
        for k in 0..spec.poses {
            let target_from_camera = view_pose(
                k,
                spec.poses,
                spec.tilt_rad,
                spec.camera_standoff_m,
                &(centre_mm * 1e-3),
            );
            let base_from_camera = base_from_target * target_from_camera;
            let flange = base_from_camera * nominal_cam.inverse();
            let q = self.solve(
                &flange,
                "calibration",
                &format!("calibration view {}", k + 1),
            )?;
            let reported = self.move_to(q, "calibration")?;
            let image = io!(self.capture())?;
            self.stats.images += 1;
            // Predictions from the nominal camera and target pose.
            let camera_from_target =
                (self.arm.forward(&reported) * nominal_cam).inverse() * base_from_target;
            let predicted: Vec<Point2<f64>> = world_mm
                .iter()
                .map(|p| {
                    nominal_k
                        .project(&(camera_from_target * (p * 1e-3)))
                        .unwrap_or(Point2::new(-1e6, -1e6))
                })
                .collect();
            let found = match detect_refined(&image, &predicted) {
                Ok(f) => f,
                Err(e) => {
                    self.event(
                        "calibration",
                        &format!("view {} dropped: {e}", k + 1),
                        json!({"view": k + 1}),
                    );
                    continue;
                }
            };
            let points: Vec<CalibrationPoint> = world_mm
                .iter()
                .zip(&found)
                .filter_map(|(w, f)| {
                    f.map(|px| CalibrationPoint {
                        world_mm: *w,
                        image_px: px,
                    })
                })
                .collect();
            let input = CalibrationInput {
                image_size: nominal_k.image_size,
                center_px: nominal_k.center_px,
                pixel_size_mm: nominal_k.pixel_size_mm,
                points: points.clone(),
                held_out: Vec::new(),
            };
            let cal = match calibrate(&input, &CalibrationOptions::default()) {
                Ok(c) => c,
                Err(e) => {
                    self.event(
                        "calibration",
                        &format!(
                            "view {} dropped ({} of 24 points found): {e}",
                            k + 1,
                            points.len()
                        ),
                        json!({"view": k + 1}),
                    );
                    continue;
                }
            };
            if let Some(why) = implausible(&cal, &nominal_k) {
                self.event(
                    "calibration",
                    &format!(
                        "view {} dropped ({} of 24 points): {why}",
                        k + 1,
                        points.len()
                    ),
                    json!({"view": k + 1, "rms_px": cal.residuals.rms_px}),
                );
                continue;
            }
            let base_from_flange = self.arm.forward(&reported);
            if !aimed && points.len() == world_mm.len() {
                aimed = true;
                base_from_target = base_from_flange * nominal_cam * cal.camera_from_world_m();
                let d = spec.base_from_target.inverse() * base_from_target;
                self.event(
                    "calibration",
                    &format!(
                        "the target is {:.2} mm and {:.2}° from the fixture's nominal place: the next views are aimed at it",
                        d.translation.vector.norm() * 1e3,
                        d.rotation.angle().to_degrees()
                    ),
                    json!({"target_offset_mm": d.translation.vector.norm() * 1e3}),
                );
            }
            let obs =
                HandEyeObservation::from_calibration(base_from_flange, &cal).ok_or_else(|| {
                    Failure::abort(
                        "calibration",
                        format!("view {}: the calibration has no covariance", k + 1),
                    )
                })?;
            observations.push(obs);
            self.event(
                "calibration",
                &format!(
                    "view {} of {}: {} of 24 points, rms {:.3} px, f {:.4} mm",
                    k + 1,
                    spec.poses,
                    points.len(),
                    cal.residuals.rms_px,
                    cal.intrinsics.f_mm
                ),
                json!({"progress": 0.1 + 0.7 * (k + 1) as f64 / spec.poses as f64,
                    "rms_px": cal.residuals.rms_px}),
            );
            views.push(CalibrationView {
                joints_rad: reported,
                points_found: points.len(),
                points: points
                    .iter()
                    .map(|p| {
                        (
                            [p.world_mm.x, p.world_mm.y, p.world_mm.z],
                            [p.image_px.x, p.image_px.y],
                        )
                    })
                    .collect(),
                calibration: cal,
            });
        }
        // A view fitting far worse than the others has a misplaced or merged dot (two planes'
        // dots close in a tilted view): its pose is biased though its residual is small in
        // pixels. The others' median residual says what this camera's noise gives.
        if !views.is_empty() {
            let rms: Vec<f64> = views
                .iter()
                .map(|v| v.calibration.residuals.rms_px)
                .collect();
            let limit = (VIEW_RMS_OVER_MEDIAN * median_of(&rms)).max(MIN_VIEW_RMS_LIMIT_PX);
            let why: Vec<Option<(String, Value)>> = rms
                .iter()
                .map(|r| {
                    (*r > limit).then(|| {
                        (format!(
                            "a view dropped: rms {r:.3} px, more than {VIEW_RMS_OVER_MEDIAN}× the views' median ({limit:.3} px)"
                        ), json!({"rms_px": r, "limit_px": limit}))
                    })
                })
                .collect();
            self.drop_views(&mut views, &mut observations, &why);
        }
        // Every view places the target (through the nominal mount) within a millimetre or so
        // of the others; a view a dot pitch away registered the grid one column or row off.
        if views.len() >= 3 {
            let placed: Vec<Vector3<f64>> = views
                .iter()
                .map(|v| {
                    (self.arm.forward(&v.joints_rad)
                        * nominal_cam
                        * v.calibration.camera_from_world_m())
                    .translation
                    .vector
                })
                .collect();
            let axis = |i: usize| median_of(&placed.iter().map(|p| p[i]).collect::<Vec<_>>());
            let centre = Vector3::new(axis(0), axis(1), axis(2));
            let why: Vec<Option<(String, Value)>> = placed
                .iter()
                .map(|p| {
                    let off = (p - centre).norm();
                    (off > MAX_TARGET_DISAGREEMENT_M).then(|| {
                        (format!(
                            "a view dropped: it places the target {:.1} mm from where the others do (at most {:.0} mm): its dots were registered off by a pitch",
                            off * 1e3,
                            MAX_TARGET_DISAGREEMENT_M * 1e3
                        ), json!({"offset_mm": off * 1e3}))
                    })
                })
                .collect();
            self.drop_views(&mut views, &mut observations, &why);
        }
        if views.len() < 3 {
            return Err(Failure::abort(
                "calibration",
                format!(
                    "only {} of {} views gave a usable calibration (at least 3 are needed): check the target and the lighting",
                    views.len(),
                    spec.poses
                ),
            ));
        }
        // Each intrinsic parameter is the median over the views: one view's centre is weakly
        // determined (the target is small), and a median ignores the one that strayed.
        let median = |f: &dyn Fn(&TsaiIntrinsics) -> f64| {
            median_of(
                &views
                    .iter()
                    .map(|w| f(&w.calibration.intrinsics))
                    .collect::<Vec<_>>(),
            )
        };
        let mut intrinsics = views[0].calibration.intrinsics;
        intrinsics.f_mm = median(&|k| k.f_mm);
        intrinsics.kappa1 = median(&|k| k.kappa1);
        intrinsics.kappa2 = median(&|k| k.kappa2);
        intrinsics.sx = median(&|k| k.sx);
        intrinsics.center_px = [median(&|k| k.center_px[0]), median(&|k| k.center_px[1])];
        // Then every view again with those intrinsics as the start, shared (one f fixes every
        // view's distance, which a view alone leaves loose along Tsai's f–Tz valley; the
        // views' spread of tilts fixes the centre): f, κ1, sx and the centre, κ2 when most
        // views supported it. The hand–eye stage takes the jointly refined poses.
        let kappa2_supported = views
            .iter()
            .filter(|v| v.calibration.refined[crate::engine::calibration::P_K2])
            .count();
        let free = SharedIntrinsics {
            kappa2: 2 * kappa2_supported > views.len(),
            sx: true,
            center: true,
        };
        let joint_input: Vec<ViewPoints> = views
            .iter()
            .map(|v| ViewPoints {
                start: crate::engine::calibration::CameraParams {
                    intrinsics,
                    ..v.calibration.camera()
                },
                points: v
                    .points
                    .iter()
                    .map(|(w, px)| CalibrationPoint {
                        world_mm: Point3::from(*w),
                        image_px: Point2::from(*px),
                    })
                    .collect(),
            })
            .collect();
        match refine_views(&joint_input, free) {
            Ok(joint) if joint.views.iter().all(|v| v.rms_px <= MAX_VIEW_RMS_PX) => {
                self.event(
                    "calibration",
                    &format!(
                        "{} views refined together: rms {:.3} px, f {:.4} ± {:.4} mm",
                        views.len(),
                        joint.rms_px,
                        joint.intrinsics.f_mm,
                        joint.f_sigma_mm
                    ),
                    json!({"rms_px": joint.rms_px, "f_mm": joint.intrinsics.f_mm,
                        "f_sigma_mm": joint.f_sigma_mm}),
                );
                intrinsics = joint.intrinsics;
                for (obs, v) in observations.iter_mut().zip(&joint.views) {
                    obs.camera_from_world = v.camera_from_world;
                    obs.camera_pose_covariance = v.covariance;
                }
            }
            Ok(joint) => self.event(
                "calibration",
                &format!(
                    "the views refined together leave {:.3} px rms (a view above {MAX_VIEW_RMS_PX} px): each view's own pose is used",
                    joint.rms_px
                ),
                json!({"rms_px": joint.rms_px}),
            ),
            Err(e) => self.event(
                "calibration",
                &format!("the views could not be refined together ({e}): each view's own pose is used"),
                json!({}),
            ),
        }
        let he = robust_hand_eye(&observations, &nominal_cam, &mut views)
            .map_err(|e| Failure::abort("calibration", format!("hand-eye: {e}")))?;
        if he.chi2_per_dof > MAX_HAND_EYE_CHI2 {
            self.event(
                "calibration",
                &format!(
                    "hand-eye residuals are {:.1}× what the views' covariances explain",
                    he.chi2_per_dof
                ),
                json!({"chi2_per_dof": he.chi2_per_dof}),
            );
        }
        let camera = CameraCalibration {
            id: None,
            intrinsics,
            flange_from_camera: he.flange_from_camera,
            flange_from_camera_covariance: Some(he.flange_from_camera_covariance),
        };
        let dt = (he.flange_from_camera.translation.vector - nominal_cam.translation.vector).norm();
        let summary = json!({
            "f_mm": intrinsics.f_mm, "kappa1": intrinsics.kappa1, "sx": intrinsics.sx,
            "center_px": intrinsics.center_px,
            "rms_px": views.iter().map(|v| v.calibration.residuals.rms_px).collect::<Vec<_>>(),
            "hand_eye_chi2_per_dof": he.chi2_per_dof,
            "hand_eye_rms_translation_mm": he.rms_translation_m * 1e3,
            "mount_offset_from_nominal_mm": dt * 1e3,
        });
        if !io!(self.confirm(
            &format!(
                "Calibration done: f {:.4} mm, rms {:.3} px (square-on view), camera {:.2} mm from its nominal mount. Accept?",
                intrinsics.f_mm,
                views[0].calibration.residuals.rms_px,
                dt * 1e3
            ),
            summary.clone()
        ))? {
            return Err(Failure::abort("calibration", "the operator rejected the result"));
        }
        self.event(
            "calibration",
            "calibration accepted",
            json!({"progress": 0.9, "result": summary}),
        );
        // Away from the fixture, to the scenario's home pose.
        self.move_to(s.arm.home_rad, "calibration")?;
        self.camera = camera.clone();
        let stats = self.finish_stats();
        Ok(CalibrationReport {
            camera,
            views,
            hand_eye_chi2_per_dof: he.chi2_per_dof,
            hand_eye_rms_rotation_rad: he.rms_rotation_rad,
            hand_eye_rms_translation_m: he.rms_translation_m,
            stats,
        })
    }
}

/// The median (the mean of the middle two for an even count); NaN for none.
fn median_of(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Why a view's calibration cannot be right, if it cannot: a reprojection error far above the
/// centroids' noise (a mismatched dot, a bad image), or a camera far from the nominal one
/// (the truth deviates by a few per cent and pixels; this is ten times that).
fn implausible(cal: &TsaiCalibration, nominal: &TsaiIntrinsics) -> Option<String> {
    let k = &cal.intrinsics;
    if cal.residuals.rms_px > MAX_VIEW_RMS_PX {
        return Some(format!(
            "reprojection error {:.2} px is above {MAX_VIEW_RMS_PX} px",
            cal.residuals.rms_px
        ));
    }
    let df = (k.f_mm / nominal.f_mm - 1.0).abs();
    if df > 0.15 {
        return Some(format!(
            "focal length {:.3} mm is {:.0} % from the nominal {:.3} mm",
            k.f_mm,
            df * 100.0,
            nominal.f_mm
        ));
    }
    let dc = ((k.center_px[0] - nominal.center_px[0]).powi(2)
        + (k.center_px[1] - nominal.center_px[1]).powi(2))
    .sqrt();
    if dc > 30.0 {
        return Some(format!("image centre {dc:.1} px from the nominal one"));
    }
    None
}

/// How far the measured mount may lie from the nominal one: three times the mounting
/// tolerance the scenario's truth draws within (1 mm and 0.5° per axis).
pub const MAX_MOUNT_OFFSET_M: f64 = 3e-3;
/// See [`MAX_MOUNT_OFFSET_M`], rad.
pub const MAX_MOUNT_TURN_RAD: f64 = 1.5 * std::f64::consts::PI / 180.0;
/// Above this χ²/dof the hand–eye fit is reported as inconsistent in the log.
pub const MAX_HAND_EYE_CHI2: f64 = 10.0;

/// Why a mount cannot be right, if it cannot.
fn implausible_mount(found: &Isometry3<f64>, nominal: &Isometry3<f64>) -> Option<String> {
    let d = nominal.inverse() * found;
    let (t, a) = (d.translation.vector.norm(), d.rotation.angle());
    (t > MAX_MOUNT_OFFSET_M || a > MAX_MOUNT_TURN_RAD).then(|| {
        format!(
            "the camera would sit {:.2} mm and {:.2}° from its nominal mount (at most {:.0} mm and {:.1}°)",
            t * 1e3,
            a.to_degrees(),
            MAX_MOUNT_OFFSET_M * 1e3,
            MAX_MOUNT_TURN_RAD.to_degrees()
        )
    })
}

/// The hand–eye solution of all views; when it is implausible ([`implausible_mount`]) or its
/// χ²/dof exceeds [`MAX_HAND_EYE_CHI2`], the best plausible solution leaving one view out
/// (that view is then dropped from `views`). An error when no solution is plausible.
fn robust_hand_eye(
    observations: &[HandEyeObservation],
    nominal: &Isometry3<f64>,
    views: &mut Vec<CalibrationView>,
) -> Result<crate::engine::calibration::HandEyeCalibration, String> {
    let all = solve_hand_eye_near(observations, Some(nominal)).map_err(|e| e.to_string())?;
    let bad = implausible_mount(&all.flange_from_camera, nominal);
    if bad.is_none() && all.chi2_per_dof <= MAX_HAND_EYE_CHI2 {
        return Ok(all);
    }
    let mut best: Option<(usize, crate::engine::calibration::HandEyeCalibration)> = None;
    if observations.len() > 3 {
        for leave in 0..observations.len() {
            let rest: Vec<HandEyeObservation> = observations
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != leave)
                .map(|(_, o)| *o)
                .collect();
            let Ok(he) = solve_hand_eye_near(&rest, Some(nominal)) else {
                continue;
            };
            if implausible_mount(&he.flange_from_camera, nominal).is_none()
                && best
                    .as_ref()
                    .is_none_or(|(_, b)| he.chi2_per_dof < b.chi2_per_dof)
            {
                best = Some((leave, he));
            }
        }
    }
    let all_bad = bad.is_some();
    match (best, bad) {
        (Some((leave, he)), _) if he.chi2_per_dof < all.chi2_per_dof || all_bad => {
            views.remove(leave);
            Ok(he)
        }
        (_, None) => Ok(all),
        (_, Some(why)) => Err(format!("{why}; no subset of the views agrees")),
    }
}

/// A view that places the target (through the nominal mount) farther than this from the
/// views' median place is dropped, m: the mount's tolerance (1 mm, 0.5° at the 150 mm
/// standoff) spreads good views by about 1.5 mm, a grid registered one pitch off is 10 mm away.
pub const MAX_TARGET_DISAGREEMENT_M: f64 = 4e-3;

/// A view whose fit leaves more than this RMS reprojection error is dropped, px.
pub const MAX_VIEW_RMS_PX: f64 = 0.5;
/// A view whose RMS reprojection error exceeds this many times the median over the views is
/// dropped (but never for less than [`MIN_VIEW_RMS_LIMIT_PX`]).
pub const VIEW_RMS_OVER_MEDIAN: f64 = 3.0;
/// See [`VIEW_RMS_OVER_MEDIAN`], px.
pub const MIN_VIEW_RMS_LIMIT_PX: f64 = 0.02;

/// `target_from_camera` of calibration view `k` of `n`: the camera `standoff` from the
/// target's point `centre` along the target's z (which points toward the camera), looking
/// back at it; view 0 square on, the others tilted by `tilt` about axes spread around the
/// normal and turned ±15° about the optical axis.
pub fn view_pose(
    k: usize,
    n: usize,
    tilt: f64,
    standoff: f64,
    centre: &Vector3<f64>,
) -> Isometry3<f64> {
    let look = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let (axis_angle, spin) = if k == 0 {
        (0.0, 0.0)
    } else {
        let phi = std::f64::consts::TAU * (k - 1) as f64 / (n - 1).max(1) as f64;
        let spin = if k.is_multiple_of(2) { 15f64 } else { -15f64 }.to_radians();
        (phi, spin)
    };
    let tilt_rot = if k == 0 {
        UnitQuaternion::identity()
    } else {
        let axis =
            nalgebra::Unit::new_normalize(Vector3::new(axis_angle.cos(), axis_angle.sin(), 0.0));
        UnitQuaternion::from_axis_angle(&axis, tilt)
    };
    let spin_rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spin);
    // About the centre: camera at centre + R_tilt·(0, 0, standoff), oriented R_tilt·look·spin.
    let position = centre + tilt_rot * Vector3::new(0.0, 0.0, standoff);
    Isometry3::from_parts(Translation3::from(position), tilt_rot * look * spin_rot)
}

/// The image shift that lays the most predictions onto dot-sized blobs (each within a
/// quarter of the dots' spacing), over every shift that carries one prediction onto one blob;
/// ties go to the smaller shift. The nominal target pose, camera and mounting put the
/// predictions up to about half a spacing off, more than the detector's gate.
fn coarse_shift(blobs: &[DarkBlob], predicted: &[Point2<f64>]) -> nalgebra::Vector2<f64> {
    let mut spacing = f64::INFINITY;
    for (i, a) in predicted.iter().enumerate() {
        for b in &predicted[i + 1..] {
            spacing = spacing.min((a - b).norm());
        }
    }
    if !spacing.is_finite() {
        return nalgebra::Vector2::zeros();
    }
    // A dot is about 0.4 of the spacing across (4 mm dots, 10 mm apart): keep blobs whose area
    // is within a factor of 4 of that disc's.
    let dot_area = std::f64::consts::PI * (0.2 * spacing).powi(2);
    let dots: Vec<Point2<f64>> = blobs
        .iter()
        .filter(|b| {
            b.usable && (b.area_px as f64) > dot_area / 4.0 && (b.area_px as f64) < dot_area * 4.0
        })
        .map(|b| b.centre)
        .collect();
    let radius = 0.25 * spacing;
    let mut best = (0usize, f64::INFINITY, nalgebra::Vector2::zeros());
    for p in predicted {
        for d in &dots {
            let t = d - p;
            let score = predicted
                .iter()
                .filter(|q| dots.iter().any(|d| (*q + t - d).norm() < radius))
                .count();
            if score > best.0 || (score == best.0 && t.norm() < best.1) {
                best = (score, t.norm(), t);
            }
        }
    }
    best.2
}

/// Dot centroids in three steps: a coarse shift ([`coarse_shift`]), a first match, then the
/// affine map that best carries the shifted predictions onto what was found and a final match
/// with the predictions moved by it.
fn detect_refined(
    image: &Image,
    predicted: &[Point2<f64>],
) -> Result<Vec<Option<Point2<f64>>>, String> {
    let opts = DetectOptions::default();
    let blobs =
        dark_blobs(image.width, image.height, &image.pixels, &opts).map_err(|e| e.to_string())?;
    let shift = coarse_shift(&blobs, predicted);
    let predicted: Vec<Point2<f64>> = predicted.iter().map(|p| p + shift).collect();
    let predicted = &predicted[..];
    let first =
        detect_target_points_with(image.width, image.height, &image.pixels, predicted, &opts)
            .map_err(|e| e.to_string())?;
    let pairs: Vec<(Point2<f64>, Point2<f64>)> = predicted
        .iter()
        .zip(&first)
        .filter_map(|(p, f)| f.map(|f| (*p, f)))
        .collect();
    if pairs.len() < 6 {
        return Err(format!(
            "only {} of {} target dots found near their predictions: is the target in view?",
            pairs.len(),
            predicted.len()
        ));
    }
    // Least squares `f = A·[p; 1]` (2×3).
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = Matrix2x3::<f64>::zeros();
    for (p, f) in &pairs {
        let v = Vector3::new(p.x, p.y, 1.0);
        ata += v * v.transpose();
        atb += nalgebra::Vector2::new(f.x, f.y) * v.transpose();
    }
    let Some(inv) = ata.try_inverse() else {
        return Ok(first);
    };
    let a = atb * inv;
    let moved: Vec<Point2<f64>> = predicted
        .iter()
        .map(|p| {
            let q = a * Vector3::new(p.x, p.y, 1.0);
            Point2::new(q.x, q.y)
        })
        .collect();
    detect_target_points_with(image.width, image.height, &image.pixels, &moved, &opts)
        .map_err(|e| e.to_string())
}
