//! The files users bring to the CLI and the ones it writes back: the planner's problem JSON
//! and SVG picture ([`plan`]), the calibration points file ([`calibration`]), hole detection
//! on image files ([`images`]). Each converts the file's units (mm, degrees, px; the issue's
//! formats) once to the engine's SI values and back, runs the engine, and returns a typed
//! [`super::Report`]; errors name the field or the file. Nothing here judges against a truth
//! (that is [`super::eval`]).

pub mod calibration;
pub mod images;
pub mod plan;
