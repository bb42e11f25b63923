//! The serial devices' wire (`docs/protocols/`) and their drivers: the frame shared by the arm
//! controller and the range-sensor box ([`frame`]: Dynamixel 2.0's layout and CRC with a
//! sequence number, a sans-I/O decoder that resynchronises after garbage), each device's
//! messages ([`messages`]), one line to one device ([`line`](mod@line): numbered commands, heartbeats,
//! the link's state and counters, reconnection), and the drivers on it: [`arm`] and [`triad`].

pub mod arm;
pub mod frame;
pub mod line;
pub mod messages;
pub mod triad;
