//! `tubedock bench vision`: the hole detector on simulator images, judged against their truth.
//!
//! Each image comes from its own seeded true world (bow, frayed rims, lighting, noise, the
//! true camera), with the camera put about 150 mm under a random hole near the docking site by
//! the NOMINAL model (so the real standoff and attitude vary with the world's deviations).
//! Image mode is judged against the centre of each rim's image (`ellipse_x/y_px`: under lens
//! distortion and perspective that is not the projection of the hole's centre, by up to
//! ~0.5 px — which is why the model is updated in plane mode); plane mode is judged against
//! the true hole centre, in the tangent plane of the true face at the hole under the camera,
//! using the true intrinsics (the active calibration stands in for them once it lands). For
//! the neighbouring holes, which lie off that plane on the bowed face, the reference is where
//! the camera ray through their true centre meets the plane (the detector's own error); the
//! hole under the camera is also reported alone against its true centre.

use std::time::Instant;

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::engine::geometry::HoleId;
use crate::engine::geometry::poses::flange_for_camera_under;
use crate::engine::kinematics::KinematicsError;
use crate::engine::vision::{
    GrayImage, HoleStatus, ImageDetectParams, PlaneDetectParams, VisionError, Workspace,
};
use crate::engine::vision::{detect_holes_image_with, detect_holes_plane_with};
use crate::setup::Cell;
use crate::sim::render::{CameraRenderer, HoleStatus as TrueStatus, Materials, RenderError};
use crate::sim::world::{TrueWorld, WorldError};
use crate::tools::Report;

/// Why the benchmark stopped (the simulator or the engine refused a frame).
#[derive(Debug, thiserror::Error)]
pub enum VisionSimError {
    #[error(transparent)]
    World(#[from] WorldError),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
    #[error(transparent)]
    Vision(#[from] VisionError),
    /// The hole drawn to put the camera under is not on the true sheet.
    #[error("hole {0} not on the sheet")]
    HoleNotOnSheet(HoleId),
    /// The true face has no point or normal under that hole.
    #[error("the true face has no tangent plane at {0}")]
    NoTangentPlane(HoleId),
}

/// What the detector said near a missed hole.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NearDetection {
    /// The detector's status, as Rust spells it (`Open`, `Plugged`, ...).
    pub status: String,
    pub partial: bool,
    pub score: f64,
}

/// A fully visible open hole that image mode did not report open (rim image centre and
/// radius, px).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MissedHole {
    pub image: usize,
    pub row: u32,
    pub col: u32,
    pub x: f64,
    pub y: f64,
    pub r: f64,
    /// The detection within the gate, if any (then not open).
    pub found: Option<NearDetection>,
}

/// `tubedock bench vision`'s document. Errors in px (image mode, against the rim image's
/// centre unless named) and mm (plane mode); `null` when there was nothing to measure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisionSimBench {
    pub images: usize,
    /// Fully visible open holes, those image mode found open, and open detections of nothing.
    pub holes: usize,
    pub detected: usize,
    pub false_positives: usize,
    /// Plugged or sleeved holes image mode reported open (and whole).
    pub not_open_reported_open: usize,
    pub center_err_px_mean: f64,
    pub center_err_px_p95: f64,
    pub center_err_vs_projected_centre_px_p95: f64,
    pub plane_err_mm_mean: f64,
    pub plane_err_mm_p95: f64,
    pub plane_err_hole_under_camera_mm_p95: f64,
    /// Timing (wall-clock, ms) of one image-mode detection.
    pub ms_median: f64,
    /// The first 20 missed holes.
    pub missed: Vec<MissedHole>,
}

impl Report for VisionSimBench {}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs the benchmark over `images` simulator frames.
pub fn bench_vision_sim(
    cell: &Cell,
    images: usize,
    seed: u64,
) -> Result<VisionSimBench, VisionSimError> {
    let s = &cell.scenario;
    let model = s.nominal_model();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut holes, mut detected, mut fps, mut not_open_as_open) = (0usize, 0usize, 0usize, 0usize);
    let (mut err_px, mut err_px_projected, mut err_mm, mut ms) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut err_center_mm = Vec::new();
    let mut missed = Vec::new();
    let mut ws = Workspace::default();
    let reference = s.placement.reference_hole;
    for i in 0..images {
        let world = TrueWorld::draw(
            cell.scenario.clone(),
            &cell.truth,
            &cell.arm,
            seed.wrapping_mul(1_000_003) + i as u64,
            None,
        )?;
        let renderer = CameraRenderer::new(
            world.holes.clone(),
            world.face,
            world.lighting,
            Materials::default(),
        )?;
        let hole = HoleId::new(
            (reference.row as i32 + rng.random_range(-3..=3)) as u16,
            (reference.col as i32 + rng.random_range(-3..=3)) as u16,
        );
        let yaw = rng.random_range(-0.3..0.3);
        let standoff = rng.random_range(0.14..0.16);
        let Some(target) = flange_for_camera_under(&model, &s.end_effector, hole, standoff, yaw)
        else {
            continue;
        };
        let Some(q) = cell.arm.inverse_nearest(&target, &s.arm.home_rad)? else {
            continue;
        };
        let ts_from_camera = world.tubesheet_from_camera(&q);
        let frame = renderer.render(&world.camera, &ts_from_camera, rng.random())?;
        let img = GrayImage::new(frame.width as usize, frame.height as usize, &frame.pixels)?;

        // The tangent plane of the true face at the hole under the camera.
        let th = world
            .hole(hole)
            .ok_or(VisionSimError::HoleNotOnSheet(hole))?;
        let [hx, hy] = th.center_xy_m;
        let origin = world
            .face_point_in_tubesheet(hx, hy)
            .ok_or(VisionSimError::NoTangentPlane(hole))?;
        let normal = world
            .face_normal_in_tubesheet(hx, hy)
            .ok_or(VisionSimError::NoTangentPlane(hole))?;
        let rot = UnitQuaternion::rotation_between(&Vector3::z(), &normal).unwrap_or_default();
        let ts_from_plane = Isometry3::from_parts(origin.coords.into(), rot);
        let plane_from_camera = ts_from_plane.inverse() * ts_from_camera;
        // Where the detector should put a hole given its plane: the camera ray through the
        // hole's true centre (on the bowed face) meets the plane there. The hole under the
        // camera lies on the plane itself, so for it this is its true centre.
        let camera_in_plane = plane_from_camera * Point3::origin();
        let plane_of = |x: f64, y: f64| -> Option<Point3<f64>> {
            let p = ts_from_plane.inverse() * world.face_point_in_tubesheet(x, y)?;
            let d = p - camera_in_plane;
            if d.z.abs() < 1e-12 {
                return None;
            }
            Some(camera_in_plane + d * (-camera_in_plane.z / d.z))
        };

        let t0 = Instant::now();
        let found_img = detect_holes_image_with(&mut ws, &img, &ImageDetectParams::default())?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let found_plane = detect_holes_plane_with(
            &mut ws,
            &img,
            &world.camera,
            &plane_from_camera,
            &PlaneDetectParams::default(),
        )?;

        let gate_px = 0.5
            * frame
                .truth
                .iter()
                .map(|h| h.r_px)
                .fold(0.0, f64::max)
                .max(1.0);
        // Every fully visible open hole must be found; nothing else may be reported open.
        for t in &frame.truth {
            let status = world
                .hole(HoleId::new(t.row as u16, t.col as u16))
                .map(|h| h.status);
            let near = found_img.iter().find(|f| {
                ((f.centre_px.x - t.ellipse_x_px).powi(2)
                    + (f.centre_px.y - t.ellipse_y_px).powi(2))
                .sqrt()
                    < gate_px
            });
            if status != Some(TrueStatus::Open) {
                if near.is_some_and(|f| f.status == HoleStatus::Open && !f.partial) {
                    not_open_as_open += 1;
                }
                continue;
            }
            if t.partial || t.occluded {
                continue;
            }
            holes += 1;
            if near.filter(|f| f.status == HoleStatus::Open).is_none() && missed.len() < 20 {
                missed.push(MissedHole {
                    image: i,
                    row: t.row,
                    col: t.col,
                    x: t.ellipse_x_px,
                    y: t.ellipse_y_px,
                    r: t.r_px,
                    found: near.map(|f| NearDetection {
                        status: format!("{:?}", f.status),
                        partial: f.partial,
                        score: f.score,
                    }),
                });
            }
            if let Some(f) = near.filter(|f| f.status == HoleStatus::Open) {
                detected += 1;
                err_px.push(
                    ((f.centre_px.x - t.ellipse_x_px).powi(2)
                        + (f.centre_px.y - t.ellipse_y_px).powi(2))
                    .sqrt(),
                );
                err_px_projected.push(
                    ((f.centre_px.x - t.x_px).powi(2) + (f.centre_px.y - t.y_px).powi(2)).sqrt(),
                );
            }
            if let Some(h) = world.hole(HoleId::new(t.row as u16, t.col as u16))
                && let Some(tp) = plane_of(h.center_xy_m[0], h.center_xy_m[1])
            {
                let best = found_plane
                    .iter()
                    .filter(|f| f.status == HoleStatus::Open)
                    .map(|f| {
                        ((f.centre_in_plane_m.x - tp.x).powi(2)
                            + (f.centre_in_plane_m.y - tp.y).powi(2))
                        .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min);
                if best < s.grid.spec.pitch_m / 2.0 {
                    err_mm.push(best * 1e3);
                    if HoleId::new(t.row as u16, t.col as u16) == hole {
                        err_center_mm.push(best * 1e3);
                    }
                }
            }
        }
        for f in &found_img {
            let matched = frame.truth.iter().any(|t| {
                ((f.centre_px.x - t.ellipse_x_px).powi(2)
                    + (f.centre_px.y - t.ellipse_y_px).powi(2))
                .sqrt()
                    < gate_px
            });
            if !matched {
                fps += 1;
            }
        }
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    Ok(VisionSimBench {
        images,
        holes,
        detected,
        false_positives: fps,
        not_open_reported_open: not_open_as_open,
        center_err_px_mean: mean(&err_px),
        center_err_px_p95: percentile(&mut err_px.clone(), 0.95),
        center_err_vs_projected_centre_px_p95: percentile(&mut err_px_projected, 0.95),
        plane_err_mm_mean: mean(&err_mm),
        plane_err_mm_p95: percentile(&mut err_mm, 0.95),
        plane_err_hole_under_camera_mm_p95: percentile(&mut err_center_mm, 0.95),
        ms_median: percentile(&mut ms, 0.5),
        missed,
    })
}
