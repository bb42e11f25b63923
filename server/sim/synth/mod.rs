//! Seeded synthetic generators with known truth, lighter than the simulated cell: tubesheet
//! views for the vision pipeline ([`vision`]) and two-plane calibration scenes ([`calibration`]).
//! They draw their own truth, so they live with the simulator, never in the engine; the
//! engine's tests that need them live here too (`vision_tests`, `calibration_tests`), and the
//! benchmarks in `crate::tools` use them.

pub mod calibration;
pub mod vision;

#[cfg(test)]
mod calibration_tests;
#[cfg(test)]
mod vision_tests;
