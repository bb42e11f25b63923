//! Pushing the hub's messages to systems outside the server that do not hold a connection
//! open: [`webhooks`] (HTTP POSTs, signed, retried, audited). The Server-Sent Events, which a
//! client holds open, are HTTP serving and live in `api::events`.
//!
//! Reads the hub and writes the audit queue; nothing in `store` or `api` imports it.

pub mod webhooks;
