//! Log lines into recordings: a `tracing` layer that copies every event the process's log
//! filter lets through onto a process-wide broadcast, which each recorder subscribes to and
//! writes as `foxglove.Log` on `/log`.
//!
//! Log lines do not go through the hub (the viewer's stream stays as `web/PROTOCOL.md` says);
//! the binary installs [`layer`] next to its stderr formatter, so `tubedock serve` records the
//! same lines it prints. Sending never blocks and costs nothing while no recorder listens.

use std::fmt::Write as _;
use std::sync::{Arc, OnceLock};

use tokio::sync::broadcast;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::Context;

/// Log lines a recorder may fall behind by before it skips.
const LOG_CAPACITY: usize = 1024;

/// One log line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogLine {
    /// Nanoseconds since the Unix epoch.
    pub t_ns: u64,
    /// Foxglove's level: 1 debug (and trace), 2 info, 3 warning, 4 error.
    pub level: u8,
    /// The module that logged it.
    pub target: String,
    /// The message followed by the other fields as `key=value`.
    pub message: String,
    pub file: Option<String>,
    pub line: Option<u32>,
}

fn channel() -> &'static broadcast::Sender<Arc<LogLine>> {
    static TX: OnceLock<broadcast::Sender<Arc<LogLine>>> = OnceLock::new();
    TX.get_or_init(|| broadcast::channel(LOG_CAPACITY).0)
}

/// Every log line from now on.
pub fn subscribe() -> broadcast::Receiver<Arc<LogLine>> {
    channel().subscribe()
}

/// Publishes a line (as the layer does); for tools and tests.
pub fn publish(line: LogLine) {
    let _ = channel().send(Arc::new(line));
}

/// The layer the binary installs.
pub fn layer() -> RecordLogLayer {
    RecordLogLayer
}

/// See the module docs.
#[derive(Debug, Clone, Copy, Default)]
pub struct RecordLogLayer;

struct Fields {
    message: String,
    rest: String,
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.message.push_str(value);
        } else {
            let _ = write!(self.rest, " {}={value}", field.name());
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.message, "{value:?}");
        } else {
            let _ = write!(self.rest, " {}={value:?}", field.name());
        }
    }
}

fn level_number(level: &tracing::Level) -> u8 {
    match *level {
        tracing::Level::TRACE | tracing::Level::DEBUG => 1,
        tracing::Level::INFO => 2,
        tracing::Level::WARN => 3,
        tracing::Level::ERROR => 4,
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for RecordLogLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let tx = channel();
        if tx.receiver_count() == 0 {
            return;
        }
        let meta = event.metadata();
        let mut fields = Fields {
            message: String::new(),
            rest: String::new(),
        };
        event.record(&mut fields);
        let _ = tx.send(Arc::new(LogLine {
            t_ns: super::now_ns(),
            level: level_number(meta.level()),
            target: meta.target().to_string(),
            message: fields.message + &fields.rest,
            file: meta.file().map(str::to_string),
            line: meta.line(),
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt;

    #[test]
    fn events_become_log_lines_with_level_target_and_fields() {
        let mut rx = subscribe();
        let subscriber = tracing_subscriber::registry().with(layer());
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!(skipped = 3, "recorder fell behind");
        });
        // Other tests may log concurrently on the shared channel: find ours.
        let mut found = None;
        while let Ok(line) = rx.try_recv() {
            if line.message.starts_with("recorder fell behind") {
                found = Some(line);
            }
        }
        let line = found.expect("the warning was published");
        assert_eq!(line.level, 3);
        assert_eq!(line.message, "recorder fell behind skipped=3");
        assert!(
            line.target.ends_with("record::log::tests"),
            "{}",
            line.target
        );
        assert!(line.file.as_deref().unwrap().ends_with("log.rs"));
        assert!(line.t_ns > 1_600_000_000_000_000_000);
    }
}
