//! The hub: one broadcast of the stream's typed messages ([`Event`]) that the WebSocket
//! clients, the recorder, the Server-Sent Events and the webhooks consume. Each message is
//! serialised once, when it is published, and carried as an [`Arc<Published>`] (event, JSON
//! text, sequence number); their shapes are `server/protocol/`'s types.
//!
//! A slow consumer never slows the producer: the channel is bounded, and a receiver that falls
//! behind skips the messages it missed (it is told how many) instead of holding them.
//!
//! *Retention.* The hub also keeps the last messages it published in a bounded ring
//! ([`Retention`]: at most so many messages, so many bytes of JSON, so old; by default 10,000
//! messages, 64 MiB, 10 minutes, whichever bound is reached first), so that a reader can ask
//! for everything after a sequence number it saw ([`Hub::resume`]): an SSE client that
//! reconnects, or one that fell behind. Sequence numbers rise from 1 per hub, and each hub
//! (each server run) has its own random [`Hub::run`] id, so a reader can tell a restarted
//! server from a lost stretch. Publishing takes one `std::sync::Mutex` for the push, the pops of
//! what ages out and the broadcast send (none of which waits), so the ring and the broadcast
//! carry messages in the same order as their sequence numbers.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, watch};

use crate::protocol::{Event, Published};

/// Messages a receiver may fall behind by before it skips.
pub const HUB_CAPACITY: usize = 1024;

/// How much of what the hub published it keeps for readers that resume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retention {
    /// Most messages kept.
    pub max_messages: usize,
    /// Most bytes of JSON text kept (the messages' `json`, summed).
    pub max_bytes: usize,
    /// Oldest message kept, by the time it was published.
    pub max_age: Duration,
}

impl Default for Retention {
    fn default() -> Self {
        Retention {
            max_messages: 10_000,
            max_bytes: 64 << 20,
            max_age: Duration::from_secs(600),
        }
    }
}

/// The retained messages, oldest first, with the instant each was published.
#[derive(Debug, Default)]
struct Ring {
    messages: VecDeque<(Instant, Arc<Published>)>,
    bytes: usize,
    /// The last sequence number given out (0 before the first message).
    last_seq: u64,
}

impl Ring {
    /// Drops what is over a bound or older than `max_age` at `now`.
    fn evict(&mut self, retention: &Retention, now: Instant) {
        while let Some((at, oldest)) = self.messages.front() {
            let too_old = now.saturating_duration_since(*at) > retention.max_age;
            let too_many = self.messages.len() > retention.max_messages;
            let too_big = self.bytes > retention.max_bytes;
            if !(too_old || too_many || too_big) {
                break;
            }
            self.bytes -= oldest.json.len();
            self.messages.pop_front();
        }
    }
}

/// What a reader resuming after a sequence number gets: the retained messages after it, how
/// many after it are no longer retained, and a receiver for everything published next (none
/// of `missed` is also on `live`: both are taken under the publishing lock).
#[derive(Debug)]
pub struct Resume {
    /// Retained messages with a sequence number above the one asked for, oldest first.
    pub missed: Vec<Arc<Published>>,
    /// Messages after the one asked for that are gone from the ring (0: nothing lost).
    pub lost: u64,
    /// The last sequence number published so far.
    pub last_seq: u64,
    /// Every message published from now on.
    pub live: broadcast::Receiver<Arc<Published>>,
}

/// The message bus.
#[derive(Debug, Clone)]
pub struct Hub {
    tx: broadcast::Sender<Arc<Published>>,
    ring: Arc<Mutex<Ring>>,
    retention: Retention,
    run: Arc<str>,
    closed: Arc<watch::Sender<bool>>,
}

impl Default for Hub {
    fn default() -> Self {
        Hub::new()
    }
}

impl Hub {
    /// A hub with the default [`Retention`].
    pub fn new() -> Hub {
        Hub::with_retention(Retention::default())
    }

    /// A hub keeping what `retention` allows for readers that resume.
    pub fn with_retention(retention: Retention) -> Hub {
        let (tx, _) = broadcast::channel(HUB_CAPACITY);
        Hub {
            tx,
            ring: Arc::new(Mutex::new(Ring::default())),
            retention,
            run: run_id().into(),
            closed: Arc::new(watch::channel(false).0),
        }
    }

    fn ring(&self) -> MutexGuard<'_, Ring> {
        self.ring.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// This hub's run id: 8 random hex digits, different for every hub (every server run).
    pub fn run(&self) -> &str {
        &self.run
    }

    /// What this hub retains.
    pub fn retention(&self) -> Retention {
        self.retention
    }

    /// Publishes a message (dropped silently when nobody listens) and returns it as carried.
    pub fn publish(&self, event: Event) -> Arc<Published> {
        let json = event.to_json();
        let t_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        let now = Instant::now();
        let mut ring = self.ring();
        ring.last_seq += 1;
        let published = Arc::new(Published {
            seq: ring.last_seq,
            t_ms,
            event,
            json,
        });
        ring.bytes += published.json.len();
        ring.messages.push_back((now, published.clone()));
        ring.evict(&self.retention, now);
        let _ = self.tx.send(published.clone());
        published
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Published>> {
        self.tx.subscribe()
    }

    /// Everything retained after sequence number `after` (0: from the oldest retained), the
    /// count of those no longer retained, and a receiver for what comes next.
    pub fn resume(&self, after: u64) -> Resume {
        let mut ring = self.ring();
        ring.evict(&self.retention, Instant::now());
        let missed: Vec<Arc<Published>> = ring
            .messages
            .iter()
            .filter(|(_, m)| m.seq > after)
            .map(|(_, m)| m.clone())
            .collect();
        let first_kept = missed.first().map_or(ring.last_seq + 1, |m| m.seq);
        let lost = first_kept.saturating_sub(after.saturating_add(1));
        Resume {
            missed,
            lost,
            last_seq: ring.last_seq,
            live: self.tx.subscribe(),
        }
    }

    /// The last sequence number published (0 before the first message).
    pub fn last_seq(&self) -> u64 {
        self.ring().last_seq
    }

    /// Tells long-lived readers (Server-Sent Events) that the server is stopping, so that a
    /// graceful shutdown does not wait for their endless responses.
    pub fn close(&self) {
        self.closed.send_replace(true);
    }

    /// Resolves once [`Hub::close`] has been called.
    pub async fn closed(&self) {
        let mut rx = self.closed.subscribe();
        let _ = rx.wait_for(|closed| *closed).await;
    }
}

/// 8 hex digits from the system's random source (the clock's nanoseconds if it fails).
fn run_id() -> String {
    use ring::rand::SecureRandom;
    let mut bytes = [0u8; 4];
    if ring::rand::SystemRandom::new().fill(&mut bytes).is_err() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        bytes = nanos.to_le_bytes();
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Estop;

    fn estop(n: usize) -> Event {
        Event::Estop(Estop {
            latched: n.is_multiple_of(2),
            by: format!("op{n}"),
        })
    }

    #[test]
    fn resume_gives_exactly_what_followed_and_counts_what_aged_out() {
        let hub = Hub::with_retention(Retention {
            max_messages: 5,
            ..Retention::default()
        });
        for n in 0..8 {
            hub.publish(estop(n));
        }
        let r = hub.resume(5);
        let seqs: Vec<u64> = r.missed.iter().map(|m| m.seq).collect();
        assert_eq!(seqs, vec![6, 7, 8]);
        assert_eq!((r.lost, r.last_seq), (0, 8));
        // 4..8 are kept; 2 and 3 are gone.
        let r = hub.resume(1);
        assert_eq!(r.missed.first().map(|m| m.seq), Some(4));
        assert_eq!(r.lost, 2);
        let r = hub.resume(8);
        assert!(r.missed.is_empty());
        assert_eq!(r.lost, 0);
    }

    #[tokio::test]
    async fn what_is_published_after_a_resume_is_live_and_not_missed() {
        let hub = Hub::new();
        hub.publish(estop(0));
        let mut r = hub.resume(0);
        assert_eq!(r.missed.len(), 1);
        hub.publish(estop(1));
        assert_eq!(r.live.recv().await.unwrap().seq, 2);
    }

    #[test]
    fn the_byte_and_age_bounds_hold() {
        let hub = Hub::with_retention(Retention {
            max_bytes: 100,
            ..Retention::default()
        });
        for n in 0..20 {
            hub.publish(estop(n));
        }
        let r = hub.resume(0);
        let kept: usize = r.missed.iter().map(|m| m.json.len()).sum();
        assert!(kept <= 100 && !r.missed.is_empty(), "{kept} bytes kept");
        assert_eq!(r.lost as usize + r.missed.len(), 20);
        let hub = Hub::with_retention(Retention {
            max_age: Duration::ZERO,
            ..Retention::default()
        });
        hub.publish(estop(0));
        std::thread::sleep(Duration::from_millis(2));
        let r = hub.resume(0);
        assert!(r.missed.is_empty());
        assert_eq!(r.lost, 1);
    }

    #[test]
    fn every_hub_has_its_own_run() {
        let (a, b) = (Hub::new(), Hub::new());
        assert_eq!(a.run().len(), 8);
        assert_ne!(a.run(), b.run());
    }
}
