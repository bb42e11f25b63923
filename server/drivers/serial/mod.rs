//! The serial devices' wire (`docs/protocols/`): the frame shared by the arm controller and the
//! range-sensor box ([`frame`]: Dynamixel 2.0's layout and CRC with a sequence number, a
//! sans-I/O decoder that resynchronises after garbage) and each device's messages
//! ([`messages`]). [`arm`] is the arm's driver over any byte stream (a `tokio-serial` port);
//! the triad's and the camera's drivers are not built yet (issue 17).

pub mod arm;
pub mod line;
pub mod frame;
pub mod messages;
pub mod triad;
