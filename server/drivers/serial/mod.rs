//! The serial devices' wire (`docs/protocols/`): the frame shared by the arm controller and the
//! range-sensor box ([`frame`]: Dynamixel 2.0's layout and CRC with a sequence number, a
//! sans-I/O decoder that resynchronises after garbage) and each device's messages
//! ([`messages`]). The drivers over `tokio-serial` and the emulators on pseudo-terminals build
//! on these (issue 17); nothing here does I/O.

pub mod frame;
pub mod messages;
