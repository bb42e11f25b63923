//! Geometry of the world as the engine models it: frames and attitude conventions, the
//! tubesheet (hole grid, plane estimate, per-hole estimates and status, numbered versions), the
//! channel-head environment, the end effector, and the scenario file that describes them all.
//!
//! Units are SI (metres, radians) everywhere in this module's types; the scenario file is
//! written in millimetres and degrees (the report's units are inches; `_in` only at the edges)
//! and converted once when it is parsed.

pub mod frames;
pub mod poses;
pub mod scenario;
pub mod tubesheet;

pub use frames::{attitude_rotation, rpy_from_normal};
pub use scenario::{EndEffector, Environment, PegProfile, Scenario, ScenarioError};
pub use tubesheet::{HoleGrid, HoleId, HoleStatus, PlaneEstimate, TubesheetModel, TubesheetSpec};
