//! The pure core: geometry, kinematics, sensing, vision, calibration, planning and collision.
//! No I/O, no async, no clock, no global state; randomness arrives as a seed. Nothing here
//! depends on any other module of the crate.

pub mod calibration;
pub mod camera;
pub mod collision;
pub mod geometry;
pub mod kinematics;
pub mod planning;
pub mod range;
pub mod vision;
