//! The simulator: the ground truth that stands in for the plant — a true world drawn from the
//! scenario by seeded deviations ([`world`]) within the bounds of the scenario file's
//! `[truth]` table ([`truth`]), the simulated camera ([`render`]) and range triad ([`triad`]),
//! and the lighter synthetic generators the vision and calibration tests and benchmarks run on
//! ([`synth`]). It stays separate from the model the engine sees; the drivers in
//! `crate::drivers::sim` put it behind the hardware traits.

pub mod emulator;
#[cfg(test)]
mod ranging_tests;
pub mod render;
pub mod synth;
pub mod triad;
pub mod truth;
pub mod world;
