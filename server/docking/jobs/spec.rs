//! Job-spec validation: a submission's kind and params (the wire's types,
//! [`crate::protocol::job`]) checked into a [`JobSpec`] before anything is queued, every
//! refusal a [`SpecError`] naming the field.

use serde_json::Value;

use crate::docking::Runtime;
use crate::engine::geometry::HoleId;
use crate::engine::geometry::frames::rot_z;
use crate::engine::geometry::poses::plate_for_site;
use crate::engine::kinematics::Joints;
use crate::protocol::job::{CalibrateParams, MoveParams, NoParams, SiteParams};

/// The kinds this runner knows.
pub const KINDS: &[&str] = &["move", "autodock", "dock", "undock", "calibrate"];

/// Why a submission is refused; each names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    #[error("kind: unknown job kind {kind:?} (known: {known})", known = KINDS.join(", "))]
    UnknownKind { kind: String },
    /// The params do not read as the kind's (serde names the field), or miss what it needs.
    #[error("params: {0}")]
    Params(String),
    #[error("{field}: needs 6 values, got {got}")]
    JointCount { field: &'static str, got: usize },
    #[error("{field}[{index}] ({joint}) is not a number")]
    NotANumber {
        field: &'static str,
        index: usize,
        joint: String,
    },
    #[error(
        "{field}[{index}]: {joint} = {value} is past its limits {lower_deg:.1}..{upper_deg:.1} deg"
    )]
    PastLimits {
        field: &'static str,
        index: usize,
        joint: String,
        value: f64,
        lower_deg: f64,
        upper_deg: f64,
    },
    #[error("params.site: needs 4 holes [row, col], got {0}")]
    SiteCount(usize),
    #[error("params.site[{index}]: {hole} is not on the sheet")]
    OffSheet { index: usize, hole: HoleId },
    /// A hole on the grid that the nominal model has no centre for.
    #[error("params.site: a hole is not on the sheet")]
    NotOnTheModel,
    #[error(
        "params.site: the holes do not match the pegs' pattern (peg {peg} misses {hole} by {miss_mm:.1} mm)"
    )]
    NotThePegsPattern {
        peg: usize,
        hole: HoleId,
        miss_mm: f64,
    },
}

/// The params read as `T`, or serde's error naming the field.
fn read<T: serde::de::DeserializeOwned>(params: &Value) -> Result<T, SpecError> {
    serde_json::from_value(params.clone()).map_err(|e| SpecError::Params(e.to_string()))
}

/// A validated job.
#[derive(Debug, Clone, PartialEq)]
pub enum JobSpec {
    Move { joints_rad: Joints },
    Autodock { site: [HoleId; 4] },
    Dock { site: [HoleId; 4] },
    Undock,
    Calibrate { auto_accept: bool },
}

/// A docking site from the params, or the scenario's default: four holes on the sheet whose
/// nominal centres the plate's pegs fit within 1 mm.
fn site_from(runtime: &Runtime, params: &Value) -> Result<[HoleId; 4], SpecError> {
    let p: SiteParams = if params.is_null() {
        SiteParams { site: None }
    } else {
        read(params)?
    };
    let s = &runtime.cell.scenario;
    let Some(v) = p.site else {
        return Ok(s.docking.site);
    };
    if v.len() != 4 {
        return Err(SpecError::SiteCount(v.len()));
    }
    let site = [
        HoleId::new(v[0][0], v[0][1]),
        HoleId::new(v[1][0], v[1][1]),
        HoleId::new(v[2][0], v[2][1]),
        HoleId::new(v[3][0], v[3][1]),
    ];
    for (i, h) in site.iter().enumerate() {
        if !s.grid.contains(*h) {
            return Err(SpecError::OffSheet { index: i, hole: *h });
        }
    }
    let nominal = s.nominal_model();
    let ee = &s.end_effector;
    let (x, y, yaw) = plate_for_site(&nominal, ee, &site).ok_or(SpecError::NotOnTheModel)?;
    for (i, h) in site.iter().enumerate() {
        let peg = ee.pegs[i];
        let r = rot_z(yaw) * nalgebra::Vector3::new(peg.x, peg.y, 0.0);
        let c = nominal
            .hole_center_in_tubesheet(*h)
            .ok_or(SpecError::NotOnTheModel)?;
        let miss = ((x + r.x - c.x).powi(2) + (y + r.y - c.y).powi(2)).sqrt();
        if miss > 1e-3 {
            return Err(SpecError::NotThePegsPattern {
                peg: i + 1,
                hole: *h,
                miss_mm: miss * 1e3,
            });
        }
    }
    Ok(site)
}

/// Checks a submission: the kind is known and its params are complete and in range. The error
/// names the field.
pub fn validate(runtime: &Runtime, kind: &str, params: &Value) -> Result<JobSpec, SpecError> {
    match kind {
        "move" => {
            let p: MoveParams = read(params)?;
            let (values, field, to_rad) = match (&p.joints_deg, &p.joints_rad) {
                (Some(v), None) => (v, "params.joints_deg", true),
                (None, Some(v)) => (v, "params.joints_rad", false),
                _ => {
                    return Err(SpecError::Params(
                        "give exactly one of joints_deg or joints_rad (6 values)".into(),
                    ));
                }
            };
            if values.len() != 6 {
                return Err(SpecError::JointCount {
                    field,
                    got: values.len(),
                });
            }
            let mut q = [0.0; 6];
            for (j, joint) in runtime.cell.arm.joints().iter().enumerate() {
                let v = values[j];
                if !v.is_finite() {
                    return Err(SpecError::NotANumber {
                        field,
                        index: j,
                        joint: joint.name.clone(),
                    });
                }
                q[j] = if to_rad { v.to_radians() } else { v };
                if q[j] < joint.lower_rad || q[j] > joint.upper_rad {
                    return Err(SpecError::PastLimits {
                        field,
                        index: j,
                        joint: joint.name.clone(),
                        value: v,
                        lower_deg: joint.lower_rad.to_degrees(),
                        upper_deg: joint.upper_rad.to_degrees(),
                    });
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
                read::<NoParams>(params)?;
            }
            Ok(JobSpec::Undock)
        }
        "calibrate" => {
            let p: CalibrateParams = if params.is_null() {
                CalibrateParams { auto_accept: false }
            } else {
                read(params)?
            };
            Ok(JobSpec::Calibrate {
                auto_accept: p.auto_accept,
            })
        }
        other => Err(SpecError::UnknownKind {
            kind: other.to_string(),
        }),
    }
}
