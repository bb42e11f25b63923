//! Faults and attacks (issue 21): every numbered finding of the security and SRE review
//! reproduced as a test that failed before the fix and passes now. One module per area; each
//! test starts its own server on port 0 with a fresh database.

mod audit;
#[path = "../common/mod.rs"]
mod common;
mod core;
mod durable;
mod net;
