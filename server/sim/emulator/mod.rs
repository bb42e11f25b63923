//! The devices of a real cell, emulated behind their wire (`docs/protocols/`), so that the
//! serial drivers can be judged against the simulator's truth. [`arm`] is the arm controller's
//! protocol as a sans-I/O state machine and [`shell`] its I/O (the device end of a line, the
//! simulator's arm); the range-sensor box and `tubedock emulate` are not built yet (issue 17).

pub mod arm;
pub mod shell;
