//! The devices of a real cell, emulated behind their wire (`docs/protocols/`), so that the
//! serial drivers can be judged against the simulator's truth: [`arm`] is the arm controller's
//! protocol as a sans-I/O state machine and [`shell`] its I/O (the device end of a line, the
//! simulator's arm); [`triad`] the range-sensor box; [`camera`] the network camera's snapshot
//! endpoint; [`faults`] what a device can be told to get wrong; [`cell`] all of them on one
//! true world (`tubedock emulate`).

pub mod arm;
pub mod camera;
pub mod cell;
pub mod faults;
pub mod shell;
pub mod triad;
