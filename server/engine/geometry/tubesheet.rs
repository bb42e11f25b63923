//! The tubesheet as the engine models it: the manufacturer's hole grid (nominal positions,
//! channel-head half-disc outline), the estimated plane (height, roll, pitch with a 3×3
//! covariance), and per-hole in-plane offset estimates (2×2 covariance) and status.
//!
//! Frames (see [`super::frames`]): hole positions are in the `tubesheet` frame, metres; hole
//! (row 1, column 1) is the origin, columns run along +x and rows along +y, away from the
//! divider. The plane is placed in the `base` frame by [`TubesheetModel::base_from_tubesheet`]:
//! the *reference hole* (the scenario's, normally the centre of the docking site) sits at
//! `(reference_base_xy, height)`, and the face is turned by `Rx(roll)·Ry(pitch)·Rz(yaw)` about
//! it. Height is thus the face's height above the base *at the reference hole*, which keeps the
//! height estimate nearly uncorrelated with attitude where the docking happens.
//!
//! Storage is dense over the grid's bounding box (a few thousand small entries, copied per
//! model version); a hole outside the outline is `None`.

use std::sync::Arc;

use nalgebra::{Isometry3, Matrix2, Matrix3, Point3, Translation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::frames::attitude_rotation;

/// A hole's address on the sheet: row and column, both from 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct HoleId {
    pub row: u16,
    pub col: u16,
}

impl HoleId {
    pub fn new(row: u16, col: u16) -> HoleId {
        HoleId { row, col }
    }
}

impl std::fmt::Display for HoleId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "R{}C{}", self.row, self.col)
    }
}

/// What a hole is, as far as the model knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HoleStatus {
    #[default]
    Unknown,
    Open,
    Plugged,
    Sleeved,
}

impl HoleStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            HoleStatus::Unknown => "unknown",
            HoleStatus::Open => "open",
            HoleStatus::Plugged => "plugged",
            HoleStatus::Sleeved => "sleeved",
        }
    }
}

/// The manufacturer's specification of the sheet (SI units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TubesheetSpec {
    /// Centre-to-centre distance of the square grid, m.
    pub pitch_m: f64,
    /// Diameter of an ordinary tube hole, m.
    pub hole_diameter_m: f64,
    /// Holes drilled out for docking (the report overdrilled its docking holes).
    pub drilled_holes: Vec<HoleId>,
    /// Diameter of the drilled docking holes, m.
    pub drilled_diameter_m: f64,
    /// Radius of the channel head (the half-disc outline of the sheet), m.
    pub outline_radius_m: f64,
    /// No hole edge comes closer than this to the outline, m.
    pub edge_margin_m: f64,
    /// Distance from the divider wall's face to the centres of row 1, m.
    pub divider_to_row1_m: f64,
    /// Thickness of the sheet (the depth of the holes), m.
    pub thickness_m: f64,
}

/// The grid derived from a [`TubesheetSpec`]: which holes exist and where, nominally.
#[derive(Debug, Clone, PartialEq)]
pub struct HoleGrid {
    pub spec: TubesheetSpec,
    pub rows: u16,
    pub cols: u16,
    /// Centre of the half-disc outline in the tubesheet frame, m.
    pub outline_center: Vector2<f64>,
    exists: Vec<bool>,
    count: usize,
}

impl HoleGrid {
    /// Lays out the holes of a half-disc of radius `outline_radius_m − edge_margin_m`, whose
    /// straight side (the divider) runs `divider_to_row1_m` below row 1, columns symmetric
    /// about the disc's centre. The spec must already be validated (positive sizes).
    pub fn new(spec: TubesheetSpec) -> HoleGrid {
        let usable = spec.outline_radius_m - spec.edge_margin_m - spec.hole_diameter_m / 2.0;
        let half_cols = (usable / spec.pitch_m).floor().max(0.0) as u16;
        let cols = 2 * half_cols + 1;
        let y_max = usable - spec.divider_to_row1_m;
        let rows = ((y_max / spec.pitch_m).floor().max(0.0) as u16) + 1;
        let outline_center = Vector2::new(half_cols as f64 * spec.pitch_m, -spec.divider_to_row1_m);
        let mut exists = vec![false; rows as usize * cols as usize];
        let mut count = 0;
        for r in 1..=rows {
            for c in 1..=cols {
                let p = nominal_xy(&spec, HoleId::new(r, c));
                if (p - outline_center).norm() <= usable + 1e-12 {
                    exists[(r as usize - 1) * cols as usize + (c as usize - 1)] = true;
                    count += 1;
                }
            }
        }
        HoleGrid {
            spec,
            rows,
            cols,
            outline_center,
            exists,
            count,
        }
    }

    /// Number of holes on the sheet.
    pub fn hole_count(&self) -> usize {
        self.count
    }

    /// Dense index of a hole that exists.
    pub fn index(&self, id: HoleId) -> Option<usize> {
        if id.row == 0 || id.col == 0 || id.row > self.rows || id.col > self.cols {
            return None;
        }
        let i = (id.row as usize - 1) * self.cols as usize + (id.col as usize - 1);
        self.exists[i].then_some(i)
    }

    pub fn contains(&self, id: HoleId) -> bool {
        self.index(id).is_some()
    }

    /// Nominal centre of a hole in the tubesheet plane (m); `None` off the sheet.
    pub fn nominal(&self, id: HoleId) -> Option<Vector2<f64>> {
        self.index(id).map(|_| nominal_xy(&self.spec, id))
    }

    /// Diameter of a hole (drilled docking holes are larger), m.
    pub fn diameter(&self, id: HoleId) -> f64 {
        if self.spec.drilled_holes.contains(&id) {
            self.spec.drilled_diameter_m
        } else {
            self.spec.hole_diameter_m
        }
    }

    /// Every hole, row-major.
    pub fn holes(&self) -> impl Iterator<Item = HoleId> + '_ {
        (1..=self.rows)
            .flat_map(move |r| (1..=self.cols).map(move |c| HoleId::new(r, c)))
            .filter(|id| self.contains(*id))
    }

    /// The holes whose nominal centres lie within `radius_m` of a point of the plane: a grid
    /// lookup, not a scan of the sheet.
    pub fn holes_near(&self, p: Vector2<f64>, radius_m: f64) -> Vec<HoleId> {
        let pitch = self.spec.pitch_m;
        let c0 = (((p.x - radius_m) / pitch).floor() as i64 + 1).max(1);
        let c1 = (((p.x + radius_m) / pitch).ceil() as i64 + 1).min(self.cols as i64);
        let r0 = (((p.y - radius_m) / pitch).floor() as i64 + 1).max(1);
        let r1 = (((p.y + radius_m) / pitch).ceil() as i64 + 1).min(self.rows as i64);
        let mut out = Vec::new();
        for r in r0..=r1 {
            for c in c0..=c1 {
                let id = HoleId::new(r as u16, c as u16);
                if let Some(n) = self.nominal(id)
                    && (n - p).norm() <= radius_m
                {
                    out.push(id);
                }
            }
        }
        out
    }

    /// The hole whose nominal centre is nearest a point of the plane, if any lies within one
    /// pitch.
    pub fn nearest(&self, p: Vector2<f64>) -> Option<HoleId> {
        self.holes_near(p, self.spec.pitch_m)
            .into_iter()
            .min_by(|a, b| {
                let da = (self.nominal(*a).unwrap_or_default() - p).norm();
                let db = (self.nominal(*b).unwrap_or_default() - p).norm();
                da.total_cmp(&db)
            })
    }
}

fn nominal_xy(spec: &TubesheetSpec, id: HoleId) -> Vector2<f64> {
    Vector2::new(
        (id.col as f64 - 1.0) * spec.pitch_m,
        (id.row as f64 - 1.0) * spec.pitch_m,
    )
}

/// Where the sheet sits, nominally, relative to the arm: the fixed part of the placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// The hole that the height refers to.
    pub reference_hole: HoleId,
    /// Base-frame (x, y) of the reference hole, m.
    pub reference_base_xy_m: [f64; 2],
    /// Nominal yaw of the sheet's columns in the base frame, rad (not observable by ranging).
    pub yaw_rad: f64,
}

/// The estimate of the face's plane: height at the reference hole, roll, pitch, and their
/// covariance (order: h in m, roll in rad, pitch in rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlaneEstimate {
    pub height_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub covariance: Matrix3<f64>,
}

/// One hole as the model knows it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HoleEstimate {
    /// In-plane offset of the centre from the nominal, m (tubesheet frame).
    pub offset_m: Vector2<f64>,
    /// Covariance of the centre, m².
    pub covariance: Matrix2<f64>,
    pub status: HoleStatus,
}

/// What one model version changed, with the measurement it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ModelChange {
    /// The model built from the scenario's nominal geometry.
    Nominal,
    /// A new plane estimate.
    Plane {
        plane: PlaneEstimate,
        source: String,
    },
    /// New estimates for some holes.
    Holes {
        updates: Vec<HoleUpdate>,
        source: String,
    },
}

/// One hole's new estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HoleUpdate {
    pub hole: HoleId,
    pub estimate: HoleEstimate,
}

/// The tubesheet model: nominal grid corrected by sensing. Each change makes a new numbered
/// version; the model itself is an immutable value.
#[derive(Debug, Clone, PartialEq)]
pub struct TubesheetModel {
    pub grid: Arc<HoleGrid>,
    pub placement: Placement,
    pub plane: PlaneEstimate,
    pub version: u64,
    holes: Arc<Vec<Option<HoleEstimate>>>,
}

/// A compact, serialisable model state: the plane and only the holes that differ from the
/// nominal prior (for `model_versions.model`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSnapshot {
    pub version: u64,
    pub plane: PlaneEstimate,
    pub prior_hole_sigma_m: f64,
    pub holes: Vec<HoleUpdate>,
}

impl TubesheetModel {
    /// The nominal model (version 1): the plane from the placement with its prior covariance,
    /// every hole at its nominal centre with an isotropic prior σ, status unknown.
    pub fn nominal(
        grid: Arc<HoleGrid>,
        placement: Placement,
        plane: PlaneEstimate,
        hole_sigma_m: f64,
    ) -> Self {
        let prior = HoleEstimate {
            offset_m: Vector2::zeros(),
            covariance: Matrix2::identity() * hole_sigma_m * hole_sigma_m,
            status: HoleStatus::Unknown,
        };
        let holes = (0..grid.rows as usize * grid.cols as usize)
            .map(|i| {
                let id = HoleId::new(
                    (i / grid.cols as usize) as u16 + 1,
                    (i % grid.cols as usize) as u16 + 1,
                );
                grid.contains(id).then_some(prior)
            })
            .collect();
        TubesheetModel {
            grid,
            placement,
            plane,
            version: 1,
            holes: Arc::new(holes),
        }
    }

    /// `base_from_tubesheet` for the current plane estimate.
    pub fn base_from_tubesheet(&self) -> Isometry3<f64> {
        self.base_from_tubesheet_for(&self.plane)
    }

    /// `base_from_tubesheet` for a given plane (height, roll, pitch).
    pub fn base_from_tubesheet_for(&self, plane: &PlaneEstimate) -> Isometry3<f64> {
        let reference = self
            .grid
            .nominal(self.placement.reference_hole)
            .unwrap_or_default();
        let [bx, by] = self.placement.reference_base_xy_m;
        let rotation = attitude_rotation(plane.roll_rad, plane.pitch_rad, self.placement.yaw_rad);
        Isometry3::from_parts(Translation3::new(bx, by, plane.height_m), rotation)
            * Isometry3::translation(-reference.x, -reference.y, 0.0)
    }

    /// The model's estimate of a hole.
    pub fn hole(&self, id: HoleId) -> Option<&HoleEstimate> {
        self.grid.index(id).and_then(|i| self.holes[i].as_ref())
    }

    /// Estimated centre of a hole in the tubesheet frame (m).
    pub fn hole_center_in_tubesheet(&self, id: HoleId) -> Option<Point3<f64>> {
        let n = self.grid.nominal(id)?;
        let e = self.hole(id)?;
        Some(Point3::new(n.x + e.offset_m.x, n.y + e.offset_m.y, 0.0))
    }

    /// Estimated centre of a hole in the base frame (m).
    pub fn hole_center_in_base(&self, id: HoleId) -> Option<Point3<f64>> {
        self.hole_center_in_tubesheet(id)
            .map(|p| self.base_from_tubesheet() * p)
    }

    /// Face normal in the base frame (pointing into the tubes).
    pub fn normal_in_base(&self) -> Vector3<f64> {
        self.base_from_tubesheet() * Vector3::z()
    }

    /// Applies a change, giving the next version. Unknown holes in an update are skipped by
    /// the caller's validation; here they are ignored.
    pub fn apply(&self, change: &ModelChange) -> TubesheetModel {
        let mut next = self.clone();
        next.version = self.version + 1;
        match change {
            ModelChange::Nominal => {}
            ModelChange::Plane { plane, .. } => next.plane = *plane,
            ModelChange::Holes { updates, .. } => {
                let holes = Arc::make_mut(&mut next.holes);
                for u in updates {
                    if let Some(i) = self.grid.index(u.hole) {
                        holes[i] = Some(u.estimate);
                    }
                }
            }
        }
        next
    }

    /// The compact state of this version: the plane and the holes that differ from `prior`.
    pub fn snapshot(&self, prior_hole_sigma_m: f64) -> ModelSnapshot {
        let prior_cov = Matrix2::identity() * prior_hole_sigma_m * prior_hole_sigma_m;
        let holes = self
            .grid
            .holes()
            .filter_map(|id| {
                let e = self.hole(id)?;
                let is_prior = e.offset_m == Vector2::zeros()
                    && e.status == HoleStatus::Unknown
                    && e.covariance == prior_cov;
                (!is_prior).then_some(HoleUpdate {
                    hole: id,
                    estimate: *e,
                })
            })
            .collect();
        ModelSnapshot {
            version: self.version,
            plane: self.plane,
            prior_hole_sigma_m,
            holes,
        }
    }

    /// Rebuilds a model from a snapshot on the same grid and placement.
    pub fn from_snapshot(
        grid: Arc<HoleGrid>,
        placement: Placement,
        snapshot: &ModelSnapshot,
    ) -> TubesheetModel {
        let base =
            TubesheetModel::nominal(grid, placement, snapshot.plane, snapshot.prior_hole_sigma_m);
        let mut model = base.apply(&ModelChange::Holes {
            updates: snapshot.holes.clone(),
            source: String::new(),
        });
        model.version = snapshot.version;
        model
    }

    /// Counts of holes by status.
    pub fn status_counts(&self) -> [(HoleStatus, usize); 4] {
        let mut counts = [0usize; 4];
        for e in self.holes.iter().flatten() {
            counts[e.status as usize] += 1;
        }
        [
            (HoleStatus::Unknown, counts[0]),
            (HoleStatus::Open, counts[1]),
            (HoleStatus::Plugged, counts[2]),
            (HoleStatus::Sleeved, counts[3]),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    pub(crate) fn mockup_spec() -> TubesheetSpec {
        TubesheetSpec {
            pitch_m: 0.03175,
            hole_diameter_m: 0.01905,
            drilled_holes: vec![HoleId::new(20, 45)],
            drilled_diameter_m: 0.0206375,
            outline_radius_m: 1.525,
            edge_margin_m: 0.04,
            divider_to_row1_m: 0.05,
            thickness_m: 0.5,
        }
    }

    fn model() -> TubesheetModel {
        let grid = Arc::new(HoleGrid::new(mockup_spec()));
        let placement = Placement {
            reference_hole: HoleId::new(22, 47),
            reference_base_xy_m: [0.6, 0.0],
            yaw_rad: 0.0,
        };
        let plane = PlaneEstimate {
            height_m: 1.2,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            covariance: Matrix3::identity() * 1e-4,
        };
        TubesheetModel::nominal(grid, placement, plane, 1e-3)
    }

    #[test]
    fn mockup_grid_is_a_half_disc_of_thousands_of_holes() {
        let g = HoleGrid::new(mockup_spec());
        assert!(g.hole_count() >= 3000, "{}", g.hole_count());
        // Area check: a half-disc of the usable radius holds about area / pitch² holes.
        let usable = 1.525 - 0.04 - 0.01905 / 2.0;
        let expected = std::f64::consts::PI * usable * usable / 2.0 / (0.03175f64 * 0.03175);
        assert!((g.hole_count() as f64 - expected).abs() / expected < 0.05);
        assert!(g.contains(HoleId::new(1, 1)));
        assert!(
            !g.contains(HoleId::new(g.rows, 1)),
            "the far corner is outside the disc"
        );
        assert!(!g.contains(HoleId::new(0, 1)));
        assert!(g.holes().all(|id| g.nominal(id).unwrap().y >= 0.0));
    }

    #[test]
    fn holes_near_matches_a_scan() {
        let g = HoleGrid::new(mockup_spec());
        let p = Vector2::new(0.71, 0.43);
        let mut fast = g.holes_near(p, 0.08);
        let mut slow: Vec<_> = g
            .holes()
            .filter(|id| (g.nominal(*id).unwrap() - p).norm() <= 0.08)
            .collect();
        fast.sort();
        slow.sort();
        assert_eq!(fast, slow);
        assert!(!fast.is_empty());
    }

    #[test]
    fn reference_hole_sits_at_the_reference_point_whatever_the_attitude() {
        let mut m = model();
        m.plane.roll_rad = 0.04;
        m.plane.pitch_rad = -0.03;
        let p = m.hole_center_in_base(HoleId::new(22, 47)).unwrap();
        assert_relative_eq!(p, Point3::new(0.6, 0.0, 1.2), epsilon = 1e-12);
        let n = m.normal_in_base();
        assert_relative_eq!(
            n,
            super::super::frames::normal_from_rpy(0.04, -0.03),
            epsilon = 1e-12
        );
    }

    #[test]
    fn versions_snapshot_and_reload() {
        let m1 = model();
        let update = HoleUpdate {
            hole: HoleId::new(20, 45),
            estimate: HoleEstimate {
                offset_m: Vector2::new(3e-4, -2e-4),
                covariance: Matrix2::identity() * 1e-10,
                status: HoleStatus::Open,
            },
        };
        let m2 = m1.apply(&ModelChange::Holes {
            updates: vec![update],
            source: "test".into(),
        });
        assert_eq!(m2.version, 2);
        assert_eq!(
            m1.hole(HoleId::new(20, 45)).unwrap().status,
            HoleStatus::Unknown,
            "m1 is unchanged"
        );
        let snap = m2.snapshot(1e-3);
        assert_eq!(snap.holes, vec![update]);
        let json = serde_json::to_string(&snap).unwrap();
        let back: ModelSnapshot = serde_json::from_str(&json).unwrap();
        let m2b = TubesheetModel::from_snapshot(m2.grid.clone(), m2.placement.clone(), &back);
        assert_eq!(m2b, m2);
        assert_eq!(m2.status_counts()[1], (HoleStatus::Open, 1));
    }
}
