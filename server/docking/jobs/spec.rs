//! Job-spec validation: a submission's kind and params checked into a [`JobSpec`] before
//! anything is queued, every refusal naming the field.

use serde::Deserialize;
use serde_json::Value;

use crate::docking::Runtime;
use crate::engine::geometry::HoleId;
use crate::engine::geometry::frames::rot_z;
use crate::engine::geometry::poses::plate_for_site;
use crate::engine::kinematics::Joints;

/// The kinds this runner knows.
pub const KINDS: &[&str] = &["move", "autodock", "dock", "undock", "calibrate"];

/// A validated job.
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    Move { joints_rad: Joints },
    Autodock { site: [HoleId; 4] },
    Dock { site: [HoleId; 4] },
    Undock,
    Calibrate { auto_accept: bool },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SiteParams {
    /// Four holes `[row, col]`, peg 1..4.
    site: Option<Vec<[u16; 2]>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrateParams {
    #[serde(default)]
    auto_accept: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}

/// A docking site from the params, or the scenario's default: four holes on the sheet whose
/// nominal centres the plate's pegs fit within 1 mm.
fn site_from(runtime: &Runtime, params: &Value) -> Result<[HoleId; 4], String> {
    let p: SiteParams = if params.is_null() {
        SiteParams { site: None }
    } else {
        serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?
    };
    let s = &runtime.cell.scenario;
    let Some(v) = p.site else {
        return Ok(s.docking.site);
    };
    if v.len() != 4 {
        return Err(format!(
            "params.site: needs 4 holes [row, col], got {}",
            v.len()
        ));
    }
    let site = [
        HoleId::new(v[0][0], v[0][1]),
        HoleId::new(v[1][0], v[1][1]),
        HoleId::new(v[2][0], v[2][1]),
        HoleId::new(v[3][0], v[3][1]),
    ];
    for (i, h) in site.iter().enumerate() {
        if !s.grid.contains(*h) {
            return Err(format!("params.site[{i}]: {h} is not on the sheet"));
        }
    }
    let nominal = s.nominal_model();
    let ee = &s.end_effector;
    let (x, y, yaw) =
        plate_for_site(&nominal, ee, &site).ok_or("params.site: a hole is not on the sheet")?;
    for (i, h) in site.iter().enumerate() {
        let peg = ee.pegs[i];
        let r = rot_z(yaw) * nalgebra::Vector3::new(peg.x, peg.y, 0.0);
        let c = nominal
            .hole_center_in_tubesheet(*h)
            .ok_or("params.site: hole")?;
        let miss = ((x + r.x - c.x).powi(2) + (y + r.y - c.y).powi(2)).sqrt();
        if miss > 1e-3 {
            return Err(format!(
                "params.site: the holes do not match the pegs' pattern (peg {} misses {h} by {:.1} mm)",
                i + 1,
                miss * 1e3
            ));
        }
    }
    Ok(site)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MoveParams {
    joints_deg: Option<Vec<f64>>,
    joints_rad: Option<Vec<f64>>,
}

/// Checks a submission: the kind is known and its params are complete and in range. The error
/// names the field.
pub fn validate(runtime: &Runtime, kind: &str, params: &Value) -> Result<JobSpec, String> {
    match kind {
        "move" => {
            let p: MoveParams =
                serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?;
            let (values, field, to_rad) = match (&p.joints_deg, &p.joints_rad) {
                (Some(v), None) => (v, "params.joints_deg", true),
                (None, Some(v)) => (v, "params.joints_rad", false),
                _ => {
                    return Err(
                        "params: give exactly one of joints_deg or joints_rad (6 values)".into(),
                    );
                }
            };
            if values.len() != 6 {
                return Err(format!("{field}: needs 6 values, got {}", values.len()));
            }
            let mut q = [0.0; 6];
            for (j, joint) in runtime.cell.arm.joints().iter().enumerate() {
                let v = values[j];
                if !v.is_finite() {
                    return Err(format!("{field}[{j}] ({}) is not a number", joint.name));
                }
                q[j] = if to_rad { v.to_radians() } else { v };
                if q[j] < joint.lower_rad || q[j] > joint.upper_rad {
                    return Err(format!(
                        "{field}[{j}]: {} = {v} is past its limits {:.1}..{:.1} deg",
                        joint.name,
                        joint.lower_rad.to_degrees(),
                        joint.upper_rad.to_degrees()
                    ));
                }
            }
            Ok(JobSpec::Move { joints_rad: q })
        }
        "autodock" => Ok(JobSpec::Autodock {
            site: site_from(runtime, params)?,
        }),
        "dock" => Ok(JobSpec::Dock {
            site: site_from(runtime, params)?,
        }),
        "undock" => {
            if !params.is_null() {
                serde_json::from_value::<NoParams>(params.clone())
                    .map_err(|e| format!("params: {e}"))?;
            }
            Ok(JobSpec::Undock)
        }
        "calibrate" => {
            let p: CalibrateParams = if params.is_null() {
                CalibrateParams { auto_accept: false }
            } else {
                serde_json::from_value(params.clone()).map_err(|e| format!("params: {e}"))?
            };
            Ok(JobSpec::Calibrate {
                auto_accept: p.auto_accept,
            })
        }
        other => Err(format!(
            "kind: unknown job kind {other:?} (known: {})",
            KINDS.join(", ")
        )),
    }
}
