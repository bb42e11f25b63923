//! The hub: one broadcast of stream messages that the WebSocket clients (and, later, the
//! recorder and the audit store) consume. Messages are JSON objects tagged by `type`; their
//! shapes are documented in `web/PROTOCOL.md`.
//!
//! A slow consumer never slows the producer: the channel is bounded, and a receiver that falls
//! behind skips the messages it missed (it is told how many) instead of holding them.

use std::sync::Arc;

use serde_json::Value;
use tokio::sync::broadcast;

/// Messages a receiver may fall behind by before it skips.
pub const HUB_CAPACITY: usize = 1024;

/// The message bus.
#[derive(Debug, Clone)]
pub struct Hub {
    tx: broadcast::Sender<Arc<Value>>,
}

impl Default for Hub {
    fn default() -> Self {
        Hub::new()
    }
}

impl Hub {
    pub fn new() -> Hub {
        let (tx, _) = broadcast::channel(HUB_CAPACITY);
        Hub { tx }
    }

    /// Publishes a message (dropped silently when nobody listens).
    pub fn publish(&self, message: Value) {
        let _ = self.tx.send(Arc::new(message));
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Value>> {
        self.tx.subscribe()
    }
}
