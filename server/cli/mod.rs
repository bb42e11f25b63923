//! The binary's subcommands, each a thin layer over the library.

pub mod audit;
pub mod compute;
pub mod emulate;
pub mod recording;
pub mod scenario;
pub mod token;
