//! Entry points of the CLI's computational subcommands and benchmarks (`plan`, `calibrate`,
//! `bench ...`): plain functions that take parsed arguments and return JSON values. They may
//! time things and read what they are handed; they print nothing (the binary does).

pub mod calibration;
pub mod load;
pub mod plan;
pub mod range;
pub mod range_sim;
pub mod render;
pub mod trial;
pub mod vision;
pub mod vision_sim;
