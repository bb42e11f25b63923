//! Webhooks: the hub's messages POSTed to configured URLs (`[[webhook]]` tables of the serve
//! configuration, [`WebhookTable`]), for plant systems that would rather be called than hold a
//! stream open.
//!
//! Each delivery is one message: the body is the message's JSON exactly as the hub carries it
//! (`Published::json`, the same text as the WebSocket and SSE streams), with headers
//! - `X-Tubedock-Event: <type>`, `X-Tubedock-Delivery: <run>-<seq>` (the SSE event id),
//! - `X-Tubedock-Timestamp: <unix seconds>` of this try, and
//! - `X-Tubedock-Signature: sha256=<hex HMAC-SHA256(secret, timestamp + "." + body)>`, so a
//!   receiver can check the body came from a holder of the secret and is recent.
//!
//! Rules:
//! - *Filters*: `types` (required: every delivery is audited, so a webhook says what it
//!   wants) and an optional `job`.
//! - *Retries*: a connect error, no answer head within `timeout_s` (default 10 s), or a
//!   status other than 2xx is retried after `retry_initial_s` (1 s), doubling up to
//!   `retry_max_s` (60 s), at most `max_tries` (10) tries in all; then the message is given up.
//! - *Order and isolation*: each webhook has its own task and its own bounded queue
//!   (`queue`, default 1000 messages), and delivers one message at a time, in hub order. A
//!   slow or dead receiver fills only its own queue; the hub and other webhooks never wait for
//!   it. When its queue is full, further messages are dropped and counted; the count is
//!   audited as one row (`outcome` `dropped`, with the first and last delivery id) before the
//!   next delivery.
//! - *Audit*: one `webhook.delivery` row per message delivered (`ok`, with the tries and the
//!   status) or abandoned (`given_up`, with the last status or error), not one per try.
//!   Messages queued or in flight when the server stops are neither delivered nor audited.
//! - Only `http://` URLs are delivered (hyper's HTTP/1 client over a TCP connection, one
//!   connection per try); an `https://` URL is refused at start-up: not supported yet.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, Uri, header};
use hyper_util::rt::TokioIo;
use serde::Deserialize;
use serde_json::json;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use crate::hub::Hub;
use crate::protocol::{Event, Published};
use crate::store::audit::{Actor, AuditEntry};
use crate::store::audit_queue::AuditQueue;

/// The audit action of every delivery row.
pub const AUDIT_ACTION: &str = "webhook.delivery";
/// Default time one try may take until the answer's head, seconds.
pub const DEFAULT_TIMEOUT_S: f64 = 10.0;
/// Default wait before the first retry, seconds (then doubling).
pub const DEFAULT_RETRY_INITIAL_S: f64 = 1.0;
/// Default longest wait between tries, seconds.
pub const DEFAULT_RETRY_MAX_S: f64 = 60.0;
/// Default tries per message, the first included.
pub const DEFAULT_MAX_TRIES: u32 = 10;
/// Default messages waiting per webhook before further ones are dropped.
pub const DEFAULT_QUEUE: usize = 1000;

/// A `[[webhook]]` table of the configuration file, as written.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebhookTable {
    /// `http://host[:port]/path`.
    pub url: String,
    /// The HMAC key, as text; or give `secret_file`.
    pub secret: Option<String>,
    /// A file holding the HMAC key (trailing newline ignored); relative to the working
    /// directory.
    pub secret_file: Option<PathBuf>,
    /// Message types to deliver (names from web/PROTOCOL.md), at least one.
    #[serde(default)]
    pub types: Vec<String>,
    /// Only messages of this job.
    pub job: Option<i64>,
    pub timeout_s: Option<f64>,
    pub retry_initial_s: Option<f64>,
    pub retry_max_s: Option<f64>,
    pub max_tries: Option<u32>,
    pub queue: Option<usize>,
}

/// A webhook's key; never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(Vec<u8>);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(..)")
    }
}

/// A webhook ready to deliver to.
#[derive(Debug, Clone, PartialEq)]
pub struct WebhookConfig {
    /// The URL without its query (which may carry a key): the audit rows' target.
    pub target: String,
    host: String,
    port: u16,
    /// `host[:port]` as given, for the `Host` header.
    authority: String,
    path_and_query: String,
    secret: Secret,
    pub kinds: Vec<&'static str>,
    pub job: Option<i64>,
    pub timeout: Duration,
    pub retry_initial: Duration,
    pub retry_max: Duration,
    pub max_tries: u32,
    pub queue: usize,
}

/// A `[[webhook]]` table that cannot be used; `index` counts from 1 in the file's order.
#[derive(Debug, thiserror::Error)]
pub enum WebhookError {
    #[error("webhook {index}: url {url:?}: {reason}")]
    Url {
        index: usize,
        url: String,
        reason: &'static str,
    },
    #[error(
        "webhook {index}: url {url:?}: https webhooks are not supported yet; use an http:// URL \
         (on a trusted network, or to a local TLS relay)"
    )]
    Https { index: usize, url: String },
    #[error("webhook {index} ({url}): give exactly one of secret and secret_file")]
    SecretChoice { index: usize, url: String },
    #[error("webhook {index} ({url}): cannot read secret_file {path}: {source}")]
    SecretFile {
        index: usize,
        url: String,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("webhook {index} ({url}): the secret is empty")]
    EmptySecret { index: usize, url: String },
    #[error("webhook {index} ({url}): types: {message}")]
    Types {
        index: usize,
        url: String,
        message: String,
    },
    #[error("webhook {index} ({url}): {key} {value}: expected {expected}")]
    Range {
        index: usize,
        url: String,
        key: &'static str,
        value: f64,
        expected: &'static str,
    },
}

impl WebhookTable {
    /// Checks the table (`index` counting from 1) and reads its secret.
    pub fn resolve(&self, index: usize) -> Result<WebhookConfig, WebhookError> {
        let url = self.url.clone();
        let bad_url = |reason| WebhookError::Url {
            index,
            url: url.clone(),
            reason,
        };
        let uri: Uri = self
            .url
            .parse()
            .map_err(|_| bad_url("not a URL (expected http://host[:port]/path)"))?;
        match uri.scheme_str() {
            Some("http") => {}
            Some("https") => return Err(WebhookError::Https { index, url }),
            _ => return Err(bad_url("expected http://host[:port]/path")),
        }
        let authority = uri.authority().ok_or_else(|| bad_url("no host"))?.clone();
        if authority.as_str().contains('@') {
            return Err(bad_url("user information in the URL is not supported"));
        }
        let host = authority.host().trim_matches(['[', ']']).to_string();
        if host.is_empty() {
            return Err(bad_url("no host"));
        }
        let path_and_query = uri
            .path_and_query()
            .map_or("/".to_string(), |p| p.as_str().to_string());
        let target = format!("http://{}{}", authority, uri.path());
        let secret = match (&self.secret, &self.secret_file) {
            (Some(s), None) => s.as_bytes().to_vec(),
            (None, Some(path)) => read_secret(path).map_err(|source| WebhookError::SecretFile {
                index,
                url: url.clone(),
                path: path.clone(),
                source,
            })?,
            _ => return Err(WebhookError::SecretChoice { index, url }),
        };
        if secret.is_empty() {
            return Err(WebhookError::EmptySecret { index, url });
        }
        let kinds = kinds_of(&self.types).map_err(|message| WebhookError::Types {
            index,
            url: url.clone(),
            message,
        })?;
        let seconds = |key: &'static str, given: Option<f64>, default: f64, max: f64| {
            let value = given.unwrap_or(default);
            if (0.01..=max).contains(&value) {
                Ok(Duration::from_secs_f64(value))
            } else {
                Err(WebhookError::Range {
                    index,
                    url: url.clone(),
                    key,
                    value,
                    expected: "seconds from 0.01 to 3600",
                })
            }
        };
        let timeout = seconds("timeout_s", self.timeout_s, DEFAULT_TIMEOUT_S, 3600.0)?;
        let retry_initial = seconds(
            "retry_initial_s",
            self.retry_initial_s,
            DEFAULT_RETRY_INITIAL_S,
            3600.0,
        )?;
        let retry_max = seconds("retry_max_s", self.retry_max_s, DEFAULT_RETRY_MAX_S, 3600.0)?;
        let max_tries = self.max_tries.unwrap_or(DEFAULT_MAX_TRIES);
        if !(1..=100).contains(&max_tries) {
            return Err(WebhookError::Range {
                index,
                url,
                key: "max_tries",
                value: f64::from(max_tries),
                expected: "a whole number of tries from 1 to 100",
            });
        }
        let queue = self.queue.unwrap_or(DEFAULT_QUEUE);
        if !(1..=1_000_000).contains(&queue) {
            return Err(WebhookError::Range {
                index,
                url,
                key: "queue",
                value: queue as f64,
                expected: "a whole number of messages from 1 to 1000000",
            });
        }
        Ok(WebhookConfig {
            target,
            port: authority.port_u16().unwrap_or(80),
            host,
            authority: authority.as_str().to_string(),
            path_and_query,
            secret: Secret(secret),
            kinds,
            job: self.job,
            timeout,
            retry_initial,
            retry_max: retry_max.max(retry_initial),
            max_tries,
            queue,
        })
    }
}

fn read_secret(path: &Path) -> std::io::Result<Vec<u8>> {
    let mut bytes = std::fs::read(path)?;
    while bytes.last().is_some_and(|b| *b == b'\n' || *b == b'\r') {
        bytes.pop();
    }
    Ok(bytes)
}

/// The `types` names checked against [`Event::KINDS`].
fn kinds_of(types: &[String]) -> Result<Vec<&'static str>, String> {
    if types.is_empty() {
        return Err(format!(
            "give the message types to deliver (every delivery is audited), from: {}",
            Event::KINDS.join(", ")
        ));
    }
    let unknown: Vec<&str> = types
        .iter()
        .map(String::as_str)
        .filter(|t| !Event::KINDS.contains(t))
        .collect();
    if !unknown.is_empty() {
        return Err(format!(
            "unknown message type(s) {} (known: {})",
            unknown.join(", "),
            Event::KINDS.join(", ")
        ));
    }
    Ok(Event::KINDS
        .into_iter()
        .filter(|k| types.iter().any(|t| t == k))
        .collect())
}

impl WebhookConfig {
    fn wants(&self, m: &Published) -> bool {
        self.kinds.contains(&m.event.kind()) && self.job.is_none_or(|j| m.event.job_id() == Some(j))
    }
}

/// `sha256=<hex HMAC-SHA256(secret, timestamp + "." + body)>`: the signature header's value.
pub fn signature(secret: &[u8], timestamp_s: u64, body: &[u8]) -> String {
    let key = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, secret);
    let mut ctx = ring::hmac::Context::with_key(&key);
    ctx.update(timestamp_s.to_string().as_bytes());
    ctx.update(b".");
    ctx.update(body);
    let tag = ctx.sign();
    let hex: String = tag.as_ref().iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256={hex}")
}

/// Messages dropped because a webhook's queue was full, not yet audited.
#[derive(Debug, Default)]
struct Dropped {
    count: u64,
    first_seq: Option<u64>,
    last_seq: Option<u64>,
}

/// Starts one reader and one sender task per webhook on `hub`; abort them to stop.
pub fn spawn(hub: &Hub, audit: AuditQueue, hooks: &[WebhookConfig]) -> Vec<JoinHandle<()>> {
    let mut tasks = Vec::new();
    for hook in hooks {
        let hook = Arc::new(hook.clone());
        let (tx, rx) = mpsc::channel::<Arc<Published>>(hook.queue);
        let dropped = Arc::new(Mutex::new(Dropped::default()));
        tasks.push(tokio::spawn(read_hub(
            hub.subscribe(),
            hook.clone(),
            tx,
            dropped.clone(),
        )));
        tasks.push(tokio::spawn(send_queue(
            hook,
            hub.run().to_string(),
            rx,
            dropped,
            audit.clone(),
        )));
    }
    tasks
}

fn lock(d: &Mutex<Dropped>) -> std::sync::MutexGuard<'_, Dropped> {
    d.lock().unwrap_or_else(|p| p.into_inner())
}

/// Moves the webhook's messages from the hub into its queue, never waiting: what does not fit
/// is counted as dropped.
async fn read_hub(
    mut rx: tokio::sync::broadcast::Receiver<Arc<Published>>,
    hook: Arc<WebhookConfig>,
    tx: mpsc::Sender<Arc<Published>>,
    dropped: Arc<Mutex<Dropped>>,
) {
    loop {
        match rx.recv().await {
            Ok(m) if hook.wants(&m) => {
                if let Err(mpsc::error::TrySendError::Full(m)) = tx.try_send(m) {
                    let mut d = lock(&dropped);
                    d.count += 1;
                    d.first_seq.get_or_insert(m.seq);
                    d.last_seq = Some(m.seq);
                }
            }
            Ok(_) => {}
            // This task fell behind the hub itself (a starved runtime): counted as dropped,
            // whatever their types were.
            Err(RecvError::Lagged(n)) => lock(&dropped).count += n,
            Err(RecvError::Closed) => return,
        }
    }
}

/// What became of one message.
#[derive(Debug, Clone, PartialEq)]
struct Outcome {
    delivered: bool,
    tries: u32,
    status: Option<u16>,
    error: Option<String>,
}

async fn send_queue(
    hook: Arc<WebhookConfig>,
    run: String,
    mut rx: mpsc::Receiver<Arc<Published>>,
    dropped: Arc<Mutex<Dropped>>,
    audit: AuditQueue,
) {
    let system = Actor::system();
    while let Some(m) = rx.recv().await {
        let lost = std::mem::take(&mut *lock(&dropped));
        if lost.count > 0 {
            let id = |seq: Option<u64>| seq.map(|s| format!("{run}-{s}"));
            audit.push(&AuditEntry {
                actor: &system,
                action: AUDIT_ACTION,
                target: Some(&hook.target),
                outcome: "dropped",
                details: json!({
                    "dropped": lost.count,
                    "first_delivery": id(lost.first_seq),
                    "last_delivery": id(lost.last_seq),
                    "reason": format!("the webhook's queue ({} messages) was full", hook.queue),
                }),
            });
        }
        let delivery = format!("{run}-{}", m.seq);
        let outcome = deliver(&hook, &delivery, &m).await;
        audit.push(&AuditEntry {
            actor: &system,
            action: AUDIT_ACTION,
            target: Some(&hook.target),
            outcome: if outcome.delivered { "ok" } else { "given_up" },
            details: json!({
                "delivery": delivery,
                "event": m.event.kind(),
                "tries": outcome.tries,
                "status": outcome.status,
                "error": outcome.error,
            }),
        });
    }
}

/// Tries `m` until a 2xx answer or `max_tries`, backing off between tries.
async fn deliver(hook: &WebhookConfig, delivery: &str, m: &Published) -> Outcome {
    let mut wait = hook.retry_initial;
    let mut outcome = Outcome {
        delivered: false,
        tries: 0,
        status: None,
        error: None,
    };
    for n in 1..=hook.max_tries {
        outcome.tries = n;
        match tokio::time::timeout(hook.timeout, post(hook, delivery, m)).await {
            Ok(Ok(status)) => {
                outcome.status = Some(status.as_u16());
                if status.is_success() {
                    outcome.delivered = true;
                    outcome.error = None;
                    return outcome;
                }
                outcome.error = Some(format!("answered {status}"));
            }
            Ok(Err(e)) => {
                outcome.status = None;
                outcome.error = Some(e);
            }
            Err(_) => {
                outcome.status = None;
                outcome.error = Some(format!("no answer within {} s", hook.timeout.as_secs_f64()));
            }
        }
        if n < hook.max_tries {
            tokio::time::sleep(wait).await;
            wait = (wait * 2).min(hook.retry_max);
        }
    }
    outcome
}

/// One try: a new connection, the POST, the answer's status.
async fn post(hook: &WebhookConfig, delivery: &str, m: &Published) -> Result<StatusCode, String> {
    let stream = tokio::net::TcpStream::connect((hook.host.as_str(), hook.port))
        .await
        .map_err(|e| format!("cannot connect to {}: {e}", hook.authority))?;
    let (mut sender, connection) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
        .await
        .map_err(|e| format!("HTTP handshake with {}: {e}", hook.authority))?;
    let timestamp_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let request = Request::post(hook.path_and_query.as_str())
        .header(header::HOST, hook.authority.as_str())
        .header(header::CONTENT_TYPE, "application/json")
        .header(
            header::USER_AGENT,
            concat!("tubedock/", env!("CARGO_PKG_VERSION")),
        )
        .header(header::CONNECTION, "close")
        .header("x-tubedock-event", m.event.kind())
        .header("x-tubedock-delivery", delivery)
        .header("x-tubedock-timestamp", timestamp_s.to_string())
        .header(
            "x-tubedock-signature",
            signature(&hook.secret.0, timestamp_s, m.json.as_bytes()),
        )
        .body(Body::from(m.json.clone()))
        .map_err(|e| format!("cannot build the request: {e}"))?;
    let mut answered = std::pin::pin!(sender.send_request(request));
    let mut connection = std::pin::pin!(connection);
    let failed = |e: hyper::Error| format!("request to {}: {e}", hook.authority);
    // The connection is driven until the answer's head arrives; dropping it then closes it.
    tokio::select! {
        biased;
        answer = answered.as_mut() => answer.map(|r| r.status()).map_err(failed),
        ended = connection.as_mut() => match answered.await {
            // The answer came in the same read as the close (`Connection: close`).
            Ok(r) => Ok(r.status()),
            Err(e) => Err(match ended {
                Ok(()) => format!("{} closed the connection without answering", hook.authority),
                Err(_) => failed(e),
            }),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(url: &str) -> WebhookTable {
        WebhookTable {
            url: url.into(),
            secret: Some("k".into()),
            types: vec!["job_event".into()],
            ..Default::default()
        }
    }

    #[test]
    fn a_table_resolves_and_bad_ones_are_named() {
        let c = table("http://127.0.0.1:9000/hook?key=x")
            .resolve(1)
            .unwrap();
        assert_eq!((c.host.as_str(), c.port), ("127.0.0.1", 9000));
        assert_eq!(c.path_and_query, "/hook?key=x");
        assert_eq!(c.target, "http://127.0.0.1:9000/hook");
        assert_eq!(c.max_tries, DEFAULT_MAX_TRIES);
        assert!(!format!("{c:?}").contains("\"k\""));
        let e = table("https://plant/hook")
            .resolve(2)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("webhook 2") && e.contains("not supported"),
            "{e}"
        );
        let mut t = table("http://plant/hook");
        t.types = vec!["job_event".into(), "teleport".into()];
        let e = t.resolve(1).unwrap_err().to_string();
        assert!(e.contains("teleport"), "{e}");
        t.types.clear();
        assert!(t.resolve(1).unwrap_err().to_string().contains("types"));
        let mut t = table("http://plant/hook");
        t.secret_file = Some("/nonexistent".into());
        assert!(matches!(
            t.resolve(1),
            Err(WebhookError::SecretChoice { .. })
        ));
        let mut t = table("http://plant/hook");
        t.max_tries = Some(0);
        assert!(t.resolve(1).unwrap_err().to_string().contains("max_tries"));
    }

    #[test]
    fn the_signature_is_hmac_sha256_of_timestamp_dot_body() {
        // Computed independently: python3 -c "import hmac,hashlib; print(hmac.new(b'Jefe',
        // b'1700000000.{\"type\":\"estop\"}', hashlib.sha256).hexdigest())"
        assert_eq!(
            signature(b"Jefe", 1_700_000_000, br#"{"type":"estop"}"#),
            "sha256=2043fe49caed146e3591d58aa593d9d66b95b21ae9d5c2f67f46ce6d5dcdb121"
        );
    }
}
