//! Loading a cell's description from disk: the scenario file (or the embedded mock-up) and the
//! arm's URDF it names (or the embedded Merlin-like arm). The one place the scenario's files
//! are read; everything after works on values. The file's cell tables go to the engine's
//! [`Scenario`], its `[truth]` table to the simulator's [`TruthSpec`]: the two are kept side by
//! side in the [`Cell`], so that nothing the engine sees can hold the truth's knobs.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::engine::geometry::Scenario;
use crate::engine::kinematics::ArmModel;
use crate::sim::truth::TruthSpec;

/// The embedded arm.
pub const MERLIN_URDF: &str = include_str!("assets/merlin.urdf");

/// A scenario with its arm, and the simulator's knobs read from the same file.
#[derive(Debug, Clone)]
pub struct Cell {
    pub scenario: Arc<Scenario>,
    /// The file's `[truth]` table: how far a simulated true world strays from the scenario.
    pub truth: TruthSpec,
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
    let scenario_error = |e: crate::engine::geometry::ScenarioError| SetupError::Scenario {
        path: source.clone(),
        message: e.to_string(),
    };
    // The cell's tables first: their errors are reported before the truth's.
    let scenario = Scenario::from_toml_str(&text).map_err(scenario_error)?;
    let truth = TruthSpec::from_toml_str(&text).map_err(scenario_error)?;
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
        truth,
        arm,
        source,
        urdf,
    })
}
