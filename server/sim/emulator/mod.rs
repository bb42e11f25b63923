//! The devices of a real cell, emulated behind their wire (`docs/protocols/`), so that the
//! drivers can be judged against the simulator's truth. [`arm`] is the arm controller's serial
//! protocol as a sans-I/O state machine and [`shell`] its I/O (the device end of a line, the
//! simulator's arm); [`camera`] is the network camera, the simulator's camera served at a
//! snapshot URL over HTTP. The range-sensor box and `tubedock emulate` are not built yet
//! (issue 17).

pub mod arm;
pub mod camera;
pub mod shell;
