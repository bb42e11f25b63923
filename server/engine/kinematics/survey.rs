//! Reachability survey of a docking region: samples tip poses over a box of positions, tilts
//! and yaws, solves the inverse for each, and reports how far the chosen solutions stay from
//! the joint limits and from singularities, and how far the box and the tilt can grow before
//! some pose becomes unreachable.
//!
//! Frames: positions are the tip origin in base (metres); the tip orientation is
//! `Rx(a) Ry(b) Rz(yaw)` with a, b ∈ {−tilt, 0, +tilt}: identity means the tip axes are
//! parallel to the base axes (for the shipped arm, flange z up into the tubesheet).
//! The solution used at each pose is the one nearest `q_home`, as a docking move from home
//! would take it.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::Joints;
use super::error::KinematicsError;
use super::model::ArmModel;

/// The region to survey.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionSpec {
    /// Tip origin x range in base, metres.
    pub x_m: [f64; 2],
    /// Tip origin y range in base, metres.
    pub y_m: [f64; 2],
    /// Tip origin z range in base, metres.
    pub z_m: [f64; 2],
    /// Tilt about base x and base y sampled at −t, 0, +t, radians.
    pub tilt_rad: f64,
    /// Rotations about the tip z axis sampled, radians.
    pub yaw_rad: Vec<f64>,
    /// Points per axis of the position grid (2..=41).
    pub grid: usize,
    /// Joint vector whose nearest solution is taken at each pose, radians.
    pub q_home: Joints,
    /// Step when growing the box faces and the tilt, metres (the tilt grows by 1 degree).
    pub grow_step_m: f64,
    /// Largest growth of the box faces tried, metres (0 skips the face search).
    pub grow_max_m: f64,
    /// Largest tilt tried when growing the tilt in 1 degree steps, radians (at most 1; a
    /// value not above `tilt_rad` skips the tilt search).
    pub tilt_search_max_rad: f64,
}

/// Margins at the worst sample for each measure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleMargins {
    /// Smallest distance of a joint to its limit, radians.
    pub limit_margin_rad: f64,
    /// The joint with that margin.
    pub limit_joint: String,
    /// Smallest sine of the angle between axes 4 and 6 (wrist singularity at 0); `None` for
    /// arms without a spherical wrist.
    pub wrist_sin: Option<f64>,
    /// Smallest singular value of the wrist-centre Jacobian over joints 1–3, m/rad
    /// (shoulder / elbow singularity at 0); `None` for arms without a spherical wrist.
    pub arm_sigma_m: Option<f64>,
    /// Largest joint-space distance of a chosen solution from `q_home`, radians.
    pub max_distance_from_home_rad: f64,
}

/// What the survey found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RegionSurvey {
    /// Poses sampled.
    pub samples: usize,
    /// Poses with no solution within the limits.
    pub unreachable: usize,
    /// Worst margins over the reachable samples (`None` if none was reachable).
    pub worst: Option<SampleMargins>,
    /// How far each face of the box (−x, +x, −y, +y, −z, +z) can move out, metres, with every
    /// pose on it still reachable (capped at `grow_max_m`).
    pub growth_m: [f64; 6],
    /// Largest tilt with every pose of the box reachable, radians, searched in 1 degree steps
    /// up to `tilt_search_max_rad` (0 when some pose at `tilt_rad` is unreachable).
    pub max_tilt_rad: f64,
}

fn orientations(tilt: f64, yaws: &[f64]) -> Vec<UnitQuaternion<f64>> {
    let mut out = Vec::new();
    for a in [-tilt, 0.0, tilt] {
        for b in [-tilt, 0.0, tilt] {
            for yaw in yaws {
                out.push(
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a)
                        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), b)
                        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), *yaw),
                );
            }
        }
    }
    out
}

fn steps(range: [f64; 2], n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| range[0] + (range[1] - range[0]) * i as f64 / (n - 1) as f64)
        .collect()
}

fn validate(spec: &RegionSpec) -> Result<(), KinematicsError> {
    let bad = |field: &str, reason: String| KinematicsError::InvalidRegion {
        field: field.to_string(),
        reason,
    };
    for (field, r) in [("x_m", spec.x_m), ("y_m", spec.y_m), ("z_m", spec.z_m)] {
        if !(r[0].is_finite() && r[1].is_finite() && r[0] <= r[1]) {
            return Err(bad(field, format!("{r:?} must be finite with min <= max")));
        }
    }
    if !(spec.tilt_rad.is_finite() && (0.0..=1.0).contains(&spec.tilt_rad)) {
        return Err(bad(
            "tilt_rad",
            format!("{} must lie in [0, 1]", spec.tilt_rad),
        ));
    }
    if spec.yaw_rad.is_empty() || spec.yaw_rad.iter().any(|y| !y.is_finite()) {
        return Err(bad(
            "yaw_rad",
            format!("{:?} must be finite and non-empty", spec.yaw_rad),
        ));
    }
    if !(2..=41).contains(&spec.grid) {
        return Err(bad("grid", format!("{} must lie in 2..=41", spec.grid)));
    }
    if !(spec.grow_step_m.is_finite() && spec.grow_step_m > 0.0) {
        return Err(bad(
            "grow_step_m",
            format!("{} must be positive", spec.grow_step_m),
        ));
    }
    if !(spec.grow_max_m.is_finite() && spec.grow_max_m >= 0.0) {
        return Err(bad(
            "grow_max_m",
            format!("{} must be >= 0", spec.grow_max_m),
        ));
    }
    if !(spec.tilt_search_max_rad.is_finite() && (0.0..=1.0).contains(&spec.tilt_search_max_rad)) {
        return Err(bad(
            "tilt_search_max_rad",
            format!("{} must lie in [0, 1]", spec.tilt_search_max_rad),
        ));
    }
    if spec.q_home.iter().any(|x| !x.is_finite()) {
        return Err(bad("q_home", format!("{:?} must be finite", spec.q_home)));
    }
    Ok(())
}

fn all_reachable(
    model: &ArmModel,
    xs: &[f64],
    ys: &[f64],
    zs: &[f64],
    rots: &[UnitQuaternion<f64>],
    q_home: &Joints,
) -> Result<bool, KinematicsError> {
    for &x in xs {
        for &y in ys {
            for &z in zs {
                for r in rots {
                    let target = Isometry3::from_parts(Translation3::new(x, y, z), *r);
                    if model.inverse_nearest(&target, q_home)?.is_none() {
                        return Ok(false);
                    }
                }
            }
        }
    }
    Ok(true)
}

/// Surveys `spec` (see the module doc). Cost: `grid³ · 9 · yaws` inverse solutions for the
/// margins, plus the growth searches (`grid² · 9 · yaws` per face step, `grid³ · 9 · yaws` per
/// tilt step).
pub fn survey_region(model: &ArmModel, spec: &RegionSpec) -> Result<RegionSurvey, KinematicsError> {
    validate(spec)?;
    let rots = orientations(spec.tilt_rad, &spec.yaw_rad);
    let (xs, ys, zs) = (
        steps(spec.x_m, spec.grid),
        steps(spec.y_m, spec.grid),
        steps(spec.z_m, spec.grid),
    );
    let mut samples = 0;
    let mut unreachable = 0;
    let mut worst: Option<SampleMargins> = None;
    for &x in &xs {
        for &y in &ys {
            for &z in &zs {
                for r in &rots {
                    samples += 1;
                    let target = Isometry3::from_parts(Translation3::new(x, y, z), *r);
                    let Some(q) = model.inverse_nearest(&target, &spec.q_home)? else {
                        unreachable += 1;
                        continue;
                    };
                    let (margin, joint) = model.limit_margin_rad(&q);
                    let measures = model.singularity_measures(&q);
                    let dist = q
                        .iter()
                        .zip(&spec.q_home)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f64>()
                        .sqrt();
                    let w = worst.get_or_insert(SampleMargins {
                        limit_margin_rad: f64::INFINITY,
                        limit_joint: String::new(),
                        wrist_sin: None,
                        arm_sigma_m: None,
                        max_distance_from_home_rad: 0.0,
                    });
                    if margin < w.limit_margin_rad {
                        w.limit_margin_rad = margin;
                        w.limit_joint = model.joints()[joint].name.clone();
                    }
                    if let Some((wrist_sin, arm_sigma_m)) = measures {
                        w.wrist_sin = Some(w.wrist_sin.map_or(wrist_sin, |v| v.min(wrist_sin)));
                        w.arm_sigma_m =
                            Some(w.arm_sigma_m.map_or(arm_sigma_m, |v| v.min(arm_sigma_m)));
                    }
                    w.max_distance_from_home_rad = w.max_distance_from_home_rad.max(dist);
                }
            }
        }
    }

    let mut growth_m = [0.0; 6];
    for (face, g) in growth_m.iter_mut().enumerate() {
        let axis = face / 2;
        let outward = if face % 2 == 0 { -1.0 } else { 1.0 };
        let mut delta = 0.0;
        while delta + spec.grow_step_m <= spec.grow_max_m + 1e-12 {
            let d = delta + spec.grow_step_m;
            let ranges = [spec.x_m, spec.y_m, spec.z_m];
            let mut grids = [xs.clone(), ys.clone(), zs.clone()];
            let edge = if outward < 0.0 {
                ranges[axis][0]
            } else {
                ranges[axis][1]
            };
            grids[axis] = vec![edge + outward * d];
            if !all_reachable(model, &grids[0], &grids[1], &grids[2], &rots, &spec.q_home)? {
                break;
            }
            delta = d;
        }
        *g = delta;
    }

    let one_deg = 1f64.to_radians();
    let mut max_tilt_rad = spec.tilt_rad;
    if unreachable == 0 {
        while max_tilt_rad + one_deg <= spec.tilt_search_max_rad + 1e-12 {
            let t = max_tilt_rad + one_deg;
            if !all_reachable(
                model,
                &xs,
                &ys,
                &zs,
                &orientations(t, &spec.yaw_rad),
                &spec.q_home,
            )? {
                break;
            }
            max_tilt_rad = t;
        }
    } else {
        max_tilt_rad = 0.0;
    }
    Ok(RegionSurvey {
        samples,
        unreachable,
        worst,
        growth_m,
        max_tilt_rad,
    })
}
