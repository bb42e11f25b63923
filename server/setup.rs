//! Loading a cell's description from disk: the scenario file (or the embedded mock-up) and the
//! arm's URDF it names (or the embedded Merlin-like arm). The one place the scenario's files
//! are read; everything after works on values.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::engine::geometry::Scenario;
use crate::engine::kinematics::ArmModel;

/// The embedded arm.
pub const MERLIN_URDF: &str = include_str!("assets/merlin.urdf");

/// A scenario with its arm.
#[derive(Debug, Clone)]
pub struct Cell {
    pub scenario: Arc<Scenario>,
    pub arm: ArmModel,
    /// Where the scenario came from (`builtin:mockup` or a path).
    pub source: String,
    /// The URDF text, for the viewer.
    pub urdf: String,
}

/// Why a cell could not be loaded; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error("cannot read scenario file {path}: {source}")]
    ReadScenario {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Scenario { path: String, message: String },
    #[error("cannot read URDF file {path} (named by arm.urdf): {source}")]
    ReadUrdf {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("URDF {path}: {message}")]
    Urdf { path: String, message: String },
}

/// Loads a scenario file (or the mock-up when `None`) and its arm.
pub fn load_cell(path: Option<&Path>) -> Result<Cell, SetupError> {
    let (text, source, dir) = match path {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|source| SetupError::ReadScenario {
                path: p.to_path_buf(),
                source,
            })?,
            p.display().to_string(),
            p.parent().map(Path::to_path_buf).unwrap_or_default(),
        ),
        None => (String::new(), "builtin:mockup".to_string(), PathBuf::new()),
    };
    let scenario = Scenario::from_toml_str(&text).map_err(|e| SetupError::Scenario {
        path: source.clone(),
        message: e.to_string(),
    })?;
    let (urdf, urdf_name) = if scenario.arm.urdf == "builtin:merlin" {
        (MERLIN_URDF.to_string(), "builtin:merlin".to_string())
    } else {
        let p = dir.join(&scenario.arm.urdf);
        let text = std::fs::read_to_string(&p).map_err(|source| SetupError::ReadUrdf {
            path: p.clone(),
            source,
        })?;
        (text, p.display().to_string())
    };
    let arm =
        ArmModel::from_urdf_str(&urdf, &scenario.arm.tip_link).map_err(|e| SetupError::Urdf {
            path: urdf_name,
            message: e.to_string(),
        })?;
    Ok(Cell {
        scenario: Arc::new(scenario),
        arm,
        source,
        urdf,
    })
}
