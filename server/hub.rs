//! The hub: one broadcast of the stream's typed messages ([`Event`]) that the WebSocket
//! clients, the recorder and the Server-Sent Events consume. Each message is serialised once,
//! when it is published, and carried as an [`Arc<Published>`] (event, JSON text, sequence
//! number); their shapes are `server/protocol/`'s types.
//!
//! A slow consumer never slows the producer: the channel is bounded, and a receiver that falls
//! behind skips the messages it missed (it is told how many) instead of holding them.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use tokio::sync::broadcast;

use crate::protocol::{Event, Published};

/// Messages a receiver may fall behind by before it skips.
pub const HUB_CAPACITY: usize = 1024;

/// The message bus.
#[derive(Debug, Clone)]
pub struct Hub {
    tx: broadcast::Sender<Arc<Published>>,
    seq: Arc<AtomicU64>,
}

impl Default for Hub {
    fn default() -> Self {
        Hub::new()
    }
}

impl Hub {
    pub fn new() -> Hub {
        let (tx, _) = broadcast::channel(HUB_CAPACITY);
        Hub {
            tx,
            seq: Arc::new(AtomicU64::new(0)),
        }
    }

    /// Publishes a message (dropped silently when nobody listens) and returns it as carried.
    pub fn publish(&self, event: Event) -> Arc<Published> {
        let json = event.to_json();
        let seq = self.seq.fetch_add(1, Ordering::SeqCst) + 1;
        let published = Arc::new(Published {
            seq,
            t_ms: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_millis() as i64),
            event,
            json,
        });
        let _ = self.tx.send(published.clone());
        published
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Published>> {
        self.tx.subscribe()
    }
}
