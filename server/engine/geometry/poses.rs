//! End-effector poses relative to the tubesheet model: the plate parallel to the face at a
//! point of the sheet, the camera under a hole, the pegs aligned with their holes.
//!
//! All functions return `base_from_flange` (what inverse kinematics solves for), computed
//! from the MODEL's estimate of the sheet. The plate is parallel to the face (plate z along the
//! face normal, into the tubes) and turned by `yaw_rad` about it, measured from the sheet's
//! columns (tubesheet x). Metres, radians.

use nalgebra::{Isometry3, Point3, Vector3};

use super::frames::rot_z;
use super::scenario::EndEffector;
use super::tubesheet::{HoleId, TubesheetModel};

/// `tubesheet_from_plate` for the plate's origin at tubesheet (x, y, −standoff), at a yaw.
pub fn tubesheet_from_plate(x_m: f64, y_m: f64, standoff_m: f64, yaw_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::new(x_m, y_m, -standoff_m),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot_z(yaw_rad)),
    )
}

/// The flange pose for the plate at tubesheet (x, y), `standoff_m` below the face.
pub fn flange_for_plate(
    model: &TubesheetModel,
    ee: &EndEffector,
    x_m: f64,
    y_m: f64,
    standoff_m: f64,
    yaw_rad: f64,
) -> Isometry3<f64> {
    model.base_from_tubesheet()
        * tubesheet_from_plate(x_m, y_m, standoff_m, yaw_rad)
        * ee.flange_from_plate.inverse()
}

/// The flange pose that puts the camera's centre `standoff_m` below a hole's estimated centre,
/// the plate parallel to the face at `yaw_rad`. `None` when the hole is not on the sheet.
pub fn flange_for_camera_under(
    model: &TubesheetModel,
    ee: &EndEffector,
    hole: HoleId,
    standoff_m: f64,
    yaw_rad: f64,
) -> Option<Isometry3<f64>> {
    let c = model.hole_center_in_tubesheet(hole)?;
    // The camera's offset on the plate, turned with the plate; the plate origin sits so that
    // the camera lands under the hole.
    let cam = ee.plate_from_camera.translation.vector;
    let turned = rot_z(yaw_rad) * Vector3::new(cam.x, cam.y, 0.0);
    // The plate face is `standoff_m − cam.z` below the sheet when the camera is `standoff_m`.
    Some(flange_for_plate(
        model,
        ee,
        c.x - turned.x,
        c.y - turned.y,
        standoff_m + cam.z,
        yaw_rad,
    ))
}

/// The yaw at which the pegs' pattern matches four holes (peg i into `site[i]`), and the
/// plate position that centres them: (x, y, yaw) in the tubesheet plane, from the MODEL's hole
/// estimates (a least-squares fit of the rigid 2-D transform). `None` when a hole is missing.
pub fn plate_for_site(
    model: &TubesheetModel,
    ee: &EndEffector,
    site: &[HoleId; 4],
) -> Option<(f64, f64, f64)> {
    let holes: Vec<Point3<f64>> = site
        .iter()
        .map(|h| model.hole_center_in_tubesheet(*h))
        .collect::<Option<_>>()?;
    let hc = holes.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / 4.0;
    let pc = ee
        .pegs
        .iter()
        .fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords)
        / 4.0;
    // Procrustes in 2-D: the angle maximising Σ (R p_i) · h_i.
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (peg, hole) in ee.pegs.iter().zip(&holes) {
        let p = peg.coords - pc;
        let h = hole.coords - hc;
        sxx += p.x * h.x + p.y * h.y;
        sxy += p.x * h.y - p.y * h.x;
    }
    let yaw = sxy.atan2(sxx);
    let r = rot_z(yaw);
    let pc3 = r * Vector3::new(pc.x, pc.y, 0.0);
    Some((hc.x - pc3.x, hc.y - pc3.y, yaw))
}
