//! From plane-mode detections to a model update: match the holes found in one image to the
//! holes the model predicts in view (nearest neighbour, gated at half a pitch at most,
//! ambiguous and duplicate matches refused), then fuse each match with the model's estimate
//! of that hole (information-weighted, as a Kalman update of the 2-D centre) and set its status.
//!
//! Frames: detections are in the `plane` frame the detector was given; `tubesheet_from_plane`
//! maps them onto the sheet (only its in-plane part is used: the plane is the sheet's face near
//! the hole). Metres.

use nalgebra::{Isometry3, Matrix2, Point2, Point3, Vector2};

use super::{
    HoleStatus as SeenStatus, MatchParams, PlaneHole, PredictedHole, Refusal, VisionError,
    match_holes,
};
use crate::engine::geometry::tubesheet::{HoleEstimate, HoleUpdate, ModelChange};
use crate::engine::geometry::{HoleId, HoleStatus, TubesheetModel};

/// What one image changed, and what it refused.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageUpdate {
    pub change: ModelChange,
    /// Holes matched, with the residual (found − predicted) in the sheet's plane, m.
    pub matched: Vec<(HoleId, Vector2<f64>)>,
    pub refused: Vec<Refusal>,
}

/// Matches and fuses. `source` names the measurement (job, image) for the version history.
/// Partial holes are used only if the detector kept them (it requires enough arc).
pub fn update_from_image(
    model: &TubesheetModel,
    found: &[PlaneHole],
    tubesheet_from_plane: &Isometry3<f64>,
    in_view: &[HoleId],
    gate_m: f64,
    source: &str,
) -> Result<ImageUpdate, VisionError> {
    let pitch = model.grid.spec.pitch_m;
    let to_sheet = |p: &Point2<f64>| {
        let q = tubesheet_from_plane * Point3::new(p.x, p.y, 0.0);
        Point2::new(q.x, q.y)
    };
    let found_in_sheet: Vec<Point2<f64>> = found
        .iter()
        .map(|h| to_sheet(&h.centre_in_plane_m))
        .collect();
    let predicted: Vec<PredictedHole> = in_view
        .iter()
        .filter_map(|id| {
            let c = model.hole_center_in_tubesheet(*id)?;
            Some(PredictedHole {
                row: id.row as i32,
                col: id.col as i32,
                centre: Point2::new(c.x, c.y),
            })
        })
        .collect();
    let params = MatchParams {
        gate: gate_m.min(pitch / 2.0),
        pitch,
        ambiguity_margin: 0.25 * pitch,
    };
    let outcome = match_holes(&found_in_sheet, &predicted, &params)?;
    let rot = tubesheet_from_plane.rotation.to_rotation_matrix();
    let r2 = rot.matrix().fixed_view::<2, 2>(0, 0).into_owned();
    let mut updates = Vec::new();
    let mut matched = Vec::new();
    for m in &outcome.matches {
        let id = HoleId::new(m.row as u16, m.col as u16);
        let (Some(prior), Some(nominal)) = (model.hole(id), model.grid.nominal(id)) else {
            continue;
        };
        let seen = &found[m.found_index];
        let status = match seen.status {
            SeenStatus::Open => HoleStatus::Open,
            SeenStatus::Plugged => HoleStatus::Plugged,
            SeenStatus::Sleeved => HoleStatus::Sleeved,
        };
        // Measurement of the offset from nominal, with its covariance turned into the sheet.
        let z = found_in_sheet[m.found_index].coords - nominal;
        let r_cov = r2 * seen.centre_cov_m2 * r2.transpose();
        let p = prior.covariance;
        let s = p + r_cov;
        let Some(s_inv) = s.try_inverse() else {
            continue;
        };
        let k = p * s_inv;
        let offset = prior.offset_m + k * (z - prior.offset_m);
        let cov = (Matrix2::identity() - k) * p;
        let cov = 0.5 * (cov + cov.transpose());
        matched.push((
            id,
            found_in_sheet[m.found_index].coords - m.predicted.coords,
        ));
        updates.push(HoleUpdate {
            hole: id,
            estimate: HoleEstimate {
                offset_m: offset,
                covariance: cov,
                status,
            },
        });
    }
    Ok(ImageUpdate {
        change: ModelChange::Holes {
            updates,
            source: source.to_string(),
        },
        matched,
        refused: outcome.refused,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::geometry::Scenario;

    fn seen(x: f64, y: f64, sigma: f64, status: SeenStatus) -> PlaneHole {
        PlaneHole {
            centre_in_plane_m: Point2::new(x, y),
            radius_m: 0.0095,
            centre_cov_m2: Matrix2::identity() * sigma * sigma,
            score: 1.0,
            partial: false,
            visible_arc_rad: std::f64::consts::TAU,
            status,
            rms_residual_m: 0.0,
            inliers: 100,
        }
    }

    #[test]
    fn a_match_fuses_with_the_prior_and_the_status_is_set() {
        let s = Scenario::mockup();
        let model = s.nominal_model();
        let id = HoleId::new(8, 45);
        let id2 = HoleId::new(8, 46);
        let n = model.grid.nominal(id).unwrap();
        let n2 = model.grid.nominal(id2).unwrap();
        // Plane frame = sheet frame shifted to the hole.
        let ts_from_plane = Isometry3::translation(n.x, n.y, 0.0);
        let found = [
            seen(0.4e-3, -0.2e-3, 10e-6, SeenStatus::Open),
            seen(n2.x - n.x, n2.y - n.y, 10e-6, SeenStatus::Plugged),
        ];
        let up =
            update_from_image(&model, &found, &ts_from_plane, &[id, id2], 0.0158, "test").unwrap();
        let ModelChange::Holes { updates, .. } = &up.change else {
            panic!()
        };
        assert_eq!(updates.len(), 2);
        let u = updates.iter().find(|u| u.hole == id).unwrap();
        // The prior σ (0.6 mm) is far larger than the measurement's (10 µm): the estimate moves
        // almost all the way, and its variance drops to about the measurement's.
        assert!((u.estimate.offset_m - Vector2::new(0.4e-3, -0.2e-3)).norm() < 1e-6);
        let var = u.estimate.covariance[(0, 0)];
        assert!(
            var < 1.01e-10 && var > 0.99e-10 * (0.36e-6 / (0.36e-6 + 1e-10)),
            "{var}"
        );
        assert_eq!(u.estimate.status, HoleStatus::Open);
        assert_eq!(
            updates
                .iter()
                .find(|u| u.hole == id2)
                .unwrap()
                .estimate
                .status,
            HoleStatus::Plugged
        );
        let next = model.apply(&up.change);
        assert_eq!(next.version, model.version + 1);
    }

    #[test]
    fn far_detections_are_refused_not_matched() {
        let s = Scenario::mockup();
        let model = s.nominal_model();
        let id = HoleId::new(8, 45);
        let n = model.grid.nominal(id).unwrap();
        let ts_from_plane = Isometry3::translation(n.x, n.y, 0.0);
        // Half a pitch away from the prediction: outside the gate.
        let found = [seen(0.0159, 0.0, 10e-6, SeenStatus::Open)];
        let up = update_from_image(&model, &found, &ts_from_plane, &[id], 0.0158, "test").unwrap();
        assert!(up.matched.is_empty());
        assert_eq!(up.refused.len(), 1);
    }
}
