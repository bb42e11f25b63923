//! Docking: range sensing, imaging the docking holes, the insertion, and the autodock, dock and
//! undock procedures built from them (report §8), as methods of [`Procedure`].
//!
//! # autodock (report §8)
//! 1. Range sensing ([`crate::docking::ranging::RangePhase`]: Kalman fusion from many poses, gross-error
//!    reasoning, the planner's nearest valid configuration, the stop rule) → the local plane
//!    at the docking holes → a new model version.
//! 2. The camera under each docking hole in turn (at `docking.camera_standoff_m`, the plate
//!    parallel to the model's face): image, detect in plane mode with the active calibration
//!    (intrinsics, `flange_from_camera`), match to the model's predictions, fuse → a new model
//!    version per image. A docking hole not seen open aborts.
//! 3. Insertion waypoints from the model: the plate pose that puts peg i on `site[i]`
//!    ([`plate_for_site`]), the approach (peg tips `docking.approach_m` below the face), then a
//!    straight line along the face normal to `docking.insertion_depth_m` above it, 1 mm steps.
//! 4. Each motion checked in the model before it runs; done.
//!
//! # dock
//! The insertion from the current model alone, but first one verification image of a docking
//! hole: if the hole is not where the model says within [`VERIFY_LIMIT_M`], it aborts (the
//! report's dock trusted the model blindly).
//!
//! # undock
//! Straight back out along the plate's normal by `insertion_depth + approach`.
//!
//! Frames and units: base frame, metres, radians, except where a name says mm or px.

use nalgebra::{Isometry3, Point3};
use serde_json::{Value, json};

use super::{CellIo, Failure, Procedure};
use crate::docking::ranging::{RangeConfig, RangePhase, Request};
use crate::engine::geometry::poses::{flange_for_camera_under, flange_for_plate, plate_for_site};
use crate::engine::geometry::tubesheet::ModelChange;
use crate::engine::geometry::{HoleId, HoleStatus};
use crate::engine::kinematics::Joints;
use crate::engine::planning::trajectory::straight_line_joints;
use crate::engine::vision::update::update_from_image;
use crate::engine::vision::{GrayImage, PlaneDetectParams, detect_holes_plane_with};

/// A docking hole seen more than this from the model's prediction makes `dock` abort: the
/// pegs' radial clearance is 1.43 mm, and the model (with the arm's repeatability on top)
/// must leave most of it.
pub const VERIFY_LIMIT_M: f64 = 0.5e-3;

/// Straight-line steps of an insertion or retraction, m.
pub const INSERTION_STEP_M: f64 = 1e-3;

/// The plate pose in the tubesheet plane (x, y, yaw) and the approach and docked flange
/// poses.
type InsertionPoses = ((f64, f64, f64), Isometry3<f64>, Isometry3<f64>);

/// A docking hole whose measured radius differs from the drilled one by more than this
/// fraction aborts the procedure: the camera's scale (its calibration, or the plane) is wrong.
pub const MAX_RADIUS_ERROR: f64 = 0.04;

/// A docking's result (the wire's type: it is the job's result).
pub use crate::protocol::job::DockReport;

impl<I: CellIo> Procedure<'_, I> {
    /// Range sensing: the local plane at the site into the model.
    pub fn range(&mut self, site: [HoleId; 4]) -> Result<(), Failure> {
        let mut phase = RangePhase::new(
            self.scenario,
            self.arm,
            &self.model,
            site,
            RangeConfig::default(),
        )
        .map_err(|e| Failure::abort("ranging", e.to_string()))?;
        self.event(
            "ranging",
            "range sensing: triad readings around the docking site",
            json!({"progress": 0.05}),
        );
        let mut logged = 0;
        let result = loop {
            let request = phase.next();
            for ev in &phase.events()[logged..] {
                let data = serde_json::to_value(ev).unwrap_or(Value::Null);
                io!(self.event("ranging", "range phase", data));
            }
            logged = phase.events().len();
            match request {
                Request::MoveTo { joints, .. } => {
                    let reported = self.move_to(joints, "ranging")?;
                    let ranges = io!(self.read_triad())?;
                    self.stats.readings += 1;
                    phase
                        .feed(&reported, ranges)
                        .map_err(|e| Failure::abort("ranging", e.to_string()))?;
                }
                Request::Done(r) => break r,
                Request::Failed(reason) => return Err(Failure::abort("ranging", reason)),
            }
        };
        for ev in &phase.events()[logged..] {
            let data = serde_json::to_value(ev).unwrap_or(Value::Null);
            io!(self.event("ranging", "range phase", data));
        }
        let p = &result.plane;
        let message = format!(
            "plane from {} readings: height {:.2} mm ± {:.3}, roll {:.3}° pitch {:.3}° (stop: {:?})",
            result.readings,
            p.height_m * 1e3,
            p.covariance[(0, 0)].max(0.0).sqrt() * 1e3,
            p.roll_rad.to_degrees(),
            p.pitch_rad.to_degrees(),
            result.stop_reason
        );
        self.apply(result.change.clone());
        self.event(
            "ranging",
            &message,
            json!({"progress": 0.4, "plane": result.plane, "readings": result.readings,
                "model_version": self.model.version}),
        );
        Ok(())
    }

    /// Puts the camera under `hole`, images it and fuses what it sees. Returns the residual
    /// (found − predicted, m) of `hole` itself, `None` when it was not matched.
    pub fn image_hole(
        &mut self,
        hole: HoleId,
        phase: &str,
        fuse: bool,
    ) -> Result<Option<(nalgebra::Vector2<f64>, HoleStatus)>, Failure> {
        let s = self.scenario;
        let ee = self.camera.end_effector(&s.end_effector);
        // The plate square to the sheet's columns (yaw 0): the camera's turn does not matter
        // to the detector.
        let pose =
            flange_for_camera_under(&self.model, &ee, hole, s.docking.camera_standoff_m, 0.0)
                .ok_or_else(|| {
                    Failure::abort(phase, format!("{hole} is not on the model's sheet"))
                })?;
        let q = self.solve(&pose, phase, &format!("the camera pose under {hole}"))?;
        let reported = self.move_to(q, phase)?;
        let image = io!(self.capture())?;
        self.stats.images += 1;
        let img = GrayImage::new(image.width as usize, image.height as usize, &image.pixels)
            .map_err(|e| Failure::abort(phase, format!("the camera's image is unusable: {e}")))?;
        let base_from_camera = self.arm.forward(&reported) * self.camera.flange_from_camera;
        let plane_from_camera = self.model.base_from_tubesheet().inverse() * base_from_camera;
        let found = detect_holes_plane_with(
            &mut self.ws,
            &img,
            &self.camera.intrinsics,
            &plane_from_camera,
            &PlaneDetectParams::default(),
        )
        .map_err(|e| Failure::abort(phase, format!("hole detection failed: {e}")))?;
        let in_view = self.holes_in_view(&plane_from_camera);
        let update = update_from_image(
            &self.model,
            &found,
            &Isometry3::identity(),
            &in_view,
            0.4 * self.model.grid.spec.pitch_m,
            &format!("{phase}: image under {hole}"),
        )
        .map_err(|e| Failure::abort(phase, format!("matching the holes failed: {e}")))?;
        let own = update
            .matched
            .iter()
            .find(|(h, _)| *h == hole)
            .map(|(_, r)| *r);
        if let (Some(r), Some(c)) = (own, self.model.hole_center_in_tubesheet(hole)) {
            let seen = c.coords.xy() + r;
            let radius = found
                .iter()
                .min_by(|a, b| {
                    (a.centre_in_plane_m.coords - seen)
                        .norm()
                        .total_cmp(&(b.centre_in_plane_m.coords - seen).norm())
                })
                .map(|f| f.radius_m);
            let drilled = self.model.grid.diameter(hole) / 2.0;
            if let Some(radius) = radius
                && (radius / drilled - 1.0).abs() > MAX_RADIUS_ERROR
            {
                return Err(Failure::abort(
                    phase,
                    format!(
                        "{hole} measures {:.2} mm in radius, not {:.2} mm: the camera's calibration or the plane is off; calibrate again",
                        radius * 1e3,
                        drilled * 1e3
                    ),
                ));
            }
        }
        let status = match &update.change {
            ModelChange::Holes { updates, .. } => updates
                .iter()
                .find(|u| u.hole == hole)
                .map(|u| u.estimate.status),
            _ => None,
        };
        let message = format!(
            "image under {hole}: {} holes found, {} matched, {} refused{}",
            found.len(),
            update.matched.len(),
            update.refused.len(),
            own.map(|r| format!("; {hole} off the model by {:.3} mm", r.norm() * 1e3))
                .unwrap_or_default()
        );
        let matched: Vec<Value> = update
            .matched
            .iter()
            .map(|(h, r)| json!({"hole": h.to_string(), "residual_mm": [r.x * 1e3, r.y * 1e3]}))
            .collect();
        self.event(
            phase,
            &message,
            json!({"hole": hole.to_string(), "found": found.len(), "matched": matched,
                "refused": update.refused.len()}),
        );
        if fuse {
            self.apply(update.change);
        }
        Ok(own.zip(status))
    }

    /// Holes whose model centre projects inside the image with a hole's radius to spare.
    fn holes_in_view(&self, plane_from_camera: &Isometry3<f64>) -> Vec<HoleId> {
        let k = &self.camera.intrinsics;
        let camera_from_plane = plane_from_camera.inverse();
        let c = plane_from_camera * Point3::origin();
        let grid = &self.model.grid;
        let r_m = grid.spec.hole_diameter_m / 2.0;
        grid.holes_near(nalgebra::Vector2::new(c.x, c.y), 0.12)
            .into_iter()
            .filter(|h| {
                let Some(p) = self.model.hole_center_in_tubesheet(*h) else {
                    return false;
                };
                let pc = camera_from_plane * p;
                let Some(px) = k.project(&pc) else {
                    return false;
                };
                let r_px = k.f_mm * r_m / pc.z / k.pixel_size_mm[1];
                let [w, hgt] = k.image_size;
                px.x > r_px && px.y > r_px && px.x < w as f64 - r_px && px.y < hgt as f64 - r_px
            })
            .collect()
    }

    /// The plate pose for the site and the approach and docked flange poses.
    fn insertion_poses(&self, site: &[HoleId; 4]) -> Result<InsertionPoses, Failure> {
        let s = self.scenario;
        let ee = &s.end_effector;
        let (x, y, yaw) = plate_for_site(&self.model, ee, site)
            .ok_or_else(|| Failure::abort("insertion", "a docking hole is not in the model"))?;
        let d = &s.docking;
        let approach = flange_for_plate(&self.model, ee, x, y, ee.peg.length_m + d.approach_m, yaw);
        let docked = flange_for_plate(
            &self.model,
            ee,
            x,
            y,
            ee.peg.length_m - d.insertion_depth_m,
            yaw,
        );
        Ok(((x, y, yaw), approach, docked))
    }

    /// Approach, then the straight insertion, each checked in the model first.
    fn insert(&mut self, site: [HoleId; 4]) -> Result<DockReport, Failure> {
        let (plate, approach, docked) = self.insertion_poses(&site)?;
        // Every docking hole must be open in the model.
        for h in site {
            match self.model.hole(h).map(|e| e.status) {
                Some(HoleStatus::Open) | Some(HoleStatus::Unknown) => {}
                Some(other) => {
                    return Err(Failure::abort(
                        "insertion",
                        format!("docking hole {h} is {} in the model", other.as_str()),
                    ));
                }
                None => {
                    return Err(Failure::abort(
                        "insertion",
                        format!("{h} is not on the sheet"),
                    ));
                }
            }
        }
        let q_app = self.solve(&approach, "insertion", "the approach pose")?;
        self.event(
            "insertion",
            &format!(
                "approach: plate at ({:.2}, {:.2}) mm, yaw {:.3}°, peg tips {:.0} mm below the face",
                plate.0 * 1e3,
                plate.1 * 1e3,
                plate.2.to_degrees(),
                self.scenario.docking.approach_m * 1e3
            ),
            json!({"progress": 0.8}),
        );
        let at_approach = self.move_to(q_app, "approach")?;
        let path =
            straight_line_joints(self.arm, &approach, &docked, &at_approach, INSERTION_STEP_M)
                .map_err(|e| Failure::abort("insertion", format!("the insertion line: {e}")))?;
        self.event(
            "insertion",
            &format!(
                "inserting {:.0} mm along the face normal ({} waypoints)",
                (self.scenario.docking.approach_m + self.scenario.docking.insertion_depth_m) * 1e3,
                path.len()
            ),
            json!({"progress": 0.9}),
        );
        let joints = self.guarded_move(&path, "insertion")?;
        let stats = self.finish_stats();
        Ok(DockReport {
            joints_rad: joints,
            plate,
            model_version: self.model.version,
            stats,
        })
    }

    /// The report's autodock (module docs).
    pub fn autodock(&mut self, site: [HoleId; 4]) -> Result<DockReport, Failure> {
        self.range(site)?;
        for (i, h) in site.iter().enumerate() {
            let seen = self.image_hole(*h, "vision", true)?;
            match seen {
                Some((_, HoleStatus::Open)) => {}
                Some((_, other)) => {
                    return Err(Failure::abort(
                        "vision",
                        format!("docking hole {h} is {}, not open", other.as_str()),
                    ));
                }
                None => {
                    return Err(Failure::abort(
                        "vision",
                        format!("docking hole {h} was not found in its image"),
                    ));
                }
            }
            self.event(
                "vision",
                &format!("docking hole {} of 4 located", i + 1),
                json!({"progress": 0.45 + 0.08 * (i + 1) as f64}),
            );
        }
        self.insert(site)
    }

    /// The insertion from the current model, after one verification image (module docs).
    pub fn dock(&mut self, site: [HoleId; 4]) -> Result<DockReport, Failure> {
        let seen = self.image_hole(site[0], "verification", false)?;
        match seen {
            Some((r, HoleStatus::Open)) if r.norm() <= VERIFY_LIMIT_M => {
                self.event(
                    "verification",
                    &format!(
                        "{} is {:.3} mm from the model (limit {:.1} mm): docking on the model",
                        site[0],
                        r.norm() * 1e3,
                        VERIFY_LIMIT_M * 1e3
                    ),
                    json!({"progress": 0.5}),
                );
            }
            Some((r, HoleStatus::Open)) => {
                return Err(Failure::abort(
                    "verification",
                    format!(
                        "{} is {:.2} mm from where the model puts it (limit {:.1} mm): the model has drifted; run autodock",
                        site[0],
                        r.norm() * 1e3,
                        VERIFY_LIMIT_M * 1e3
                    ),
                ));
            }
            Some((_, other)) => {
                return Err(Failure::abort(
                    "verification",
                    format!("docking hole {} is {}, not open", site[0], other.as_str()),
                ));
            }
            None => {
                return Err(Failure::abort(
                    "verification",
                    format!(
                        "docking hole {} was not found where the model puts it: the model has drifted; run autodock",
                        site[0]
                    ),
                ));
            }
        }
        self.insert(site)
    }

    /// Straight back out along the plate's normal.
    pub fn undock(&mut self) -> Result<Joints, Failure> {
        let q = io!(self.joints())?;
        let here = self.arm.forward(&q);
        let d = &self.scenario.docking;
        let ee = &self.scenario.end_effector;
        let back = here
            * ee.flange_from_plate
            * Isometry3::translation(0.0, 0.0, -(d.insertion_depth_m + d.approach_m))
            * ee.flange_from_plate.inverse();
        let path = straight_line_joints(self.arm, &here, &back, &q, INSERTION_STEP_M)
            .map_err(|e| Failure::abort("undock", format!("the retraction line: {e}")))?;
        self.event(
            "undock",
            &format!(
                "retracting {:.0} mm along the pegs' axes",
                (d.insertion_depth_m + d.approach_m) * 1e3
            ),
            json!({"progress": 0.2}),
        );
        self.guarded_move(&path, "undock")
    }
}
