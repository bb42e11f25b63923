//! tubedock: autonomous docking of a six-axis arm to a steam-generator tubesheet, after the
//! Autonomous Docking System of CMU-RI-TR-90-24, served to a browser.
//!
//! Layers (see DESIGN.md): [`engine`] is pure computation; [`sim`] is the ground truth that
//! stands in for the plant; [`drivers`] hide sim or serial hardware; [`api`] translates HTTP;
//! [`store`] is SQLite; [`setup`] reads scenario and URDF files.

pub mod api;
pub mod config;
pub mod docking;
pub mod drivers;
pub mod engine;
pub mod hub;
pub mod net;
pub mod protocol;
pub mod push;
pub mod record;
pub mod serve;
pub mod setup;
pub mod sim;
pub mod store;
pub mod tools;
