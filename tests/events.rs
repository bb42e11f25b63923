//! Events for plant systems on a real server (port 0, simulator): `GET /api/v1/events` as
//! Server-Sent Events (filters, resuming with `Last-Event-ID` without losing or repeating a
//! message, gaps announced) and webhooks (signed bodies checked against an HMAC computed here,
//! retries until a 2xx with one audit row, a dead receiver not delaying another webhook).
//! The test publishes on the server's hub directly, so it knows exactly what was sent.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{call, http_auth, token};
use http_body_util::BodyExt;
use hyper_util::rt::TokioIo;
use serde_json::Value;
use tubedock::config::ServeConfig;
use tubedock::protocol::{Estop, Event, JobEvent, JobState, Lease, LeaseChange};
use tubedock::push::webhooks::WebhookTable;
use tubedock::serve::RunningServer;
use tubedock::store::tokens::Role;

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        ..ServeConfig::default()
    }
}

fn estop(by: &str) -> Event {
    Event::Estop(Estop {
        latched: false,
        by: by.into(),
    })
}

fn job_event(job_id: i64) -> Event {
    Event::JobEvent(JobEvent::step(
        (job_id, "move"),
        JobState::Running,
        "motion",
        "moving",
        serde_json::json!({}),
    ))
}

/// One Server-Sent Event as read.
#[derive(Debug, Clone, PartialEq)]
struct Sse {
    id: String,
    event: String,
    data: Value,
}

impl Sse {
    fn seq(&self) -> u64 {
        self.id.rsplit_once('-').unwrap().1.parse().unwrap()
    }
}

/// An open event stream, read event by event.
struct SseClient {
    body: hyper::body::Incoming,
    buffer: String,
    _connection: tokio::task::JoinHandle<()>,
}

impl SseClient {
    async fn open(server: &RunningServer, query: &str, token: &str, last: Option<&str>) -> Self {
        let stream = tokio::net::TcpStream::connect(server.addr).await.unwrap();
        let (mut sender, connection) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .unwrap();
        let connection = tokio::spawn(async move {
            let _ = connection.await;
        });
        let mut request = hyper::Request::get(format!("/api/v1/events{query}"))
            .header("host", server.addr.to_string())
            .header("authorization", format!("Bearer {token}"));
        if let Some(id) = last {
            request = request.header("last-event-id", id);
        }
        let response = sender
            .send_request(request.body(String::new()).unwrap())
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
        assert_eq!(
            response.headers()["content-type"].to_str().unwrap(),
            "text/event-stream"
        );
        SseClient {
            body: response.into_body(),
            buffer: String::new(),
            _connection: connection,
        }
    }

    /// The next event (comments skipped); panics after 10 s without one.
    async fn next(&mut self) -> Sse {
        tokio::time::timeout(Duration::from_secs(10), self.next_event())
            .await
            .expect("an event within 10 s")
    }

    async fn next_event(&mut self) -> Sse {
        loop {
            if let Some(end) = self.buffer.find("\n\n") {
                let block: String = self.buffer.drain(..end + 2).collect();
                let (mut id, mut event, mut data) = (String::new(), String::new(), String::new());
                for line in block.lines() {
                    if let Some(v) = line.strip_prefix("id: ") {
                        id = v.to_string();
                    } else if let Some(v) = line.strip_prefix("event: ") {
                        event = v.to_string();
                    } else if let Some(v) = line.strip_prefix("data: ") {
                        data.push_str(v);
                    }
                }
                if event.is_empty() {
                    continue;
                }
                return Sse {
                    id,
                    event,
                    data: serde_json::from_str(&data).unwrap(),
                };
            }
            let frame = self.body.frame().await.expect("stream open").unwrap();
            if let Ok(bytes) = frame.into_data() {
                self.buffer.push_str(std::str::from_utf8(&bytes).unwrap());
            }
        }
    }

    /// Whether an event arrives within `wait`.
    async fn quiet_for(&mut self, wait: Duration) -> bool {
        tokio::time::timeout(wait, self.next_event()).await.is_err()
    }
}

#[tokio::test]
async fn sse_filters_by_type_and_job_and_refuses_unknown_types() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let viewer = token(&server, "wall", Role::Viewer);
    let (status, body) = call(
        server.addr,
        "GET",
        "/api/v1/events?types=estop,teleport",
        None,
        &viewer,
    )
    .await;
    assert_eq!(status, 400, "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("teleport") && message.contains("job_event"),
        "{message}"
    );
    let (status, _) = http_auth(server.addr, "GET", "/api/v1/events", None, "nope").await;
    assert_eq!(status, 401);

    let mut estops = SseClient::open(&server, "?types=estop", &viewer, None).await;
    let mut job17 = SseClient::open(&server, "?job=17", &viewer, None).await;
    let run = server.hub.run().to_string();
    let first = server.hub.publish(estop("op"));
    server.hub.publish(Event::Lease(Lease {
        event: LeaseChange::Acquire,
        by: "op".into(),
        holder: Some("op".into()),
    }));
    let job = server.hub.publish(job_event(17));
    server.hub.publish(job_event(18));
    let second = server.hub.publish(estop("op2"));

    let e = estops.next().await;
    assert_eq!(e.id, format!("{run}-{}", first.seq));
    assert_eq!((e.event.as_str(), &e.data), ("estop", &first.event_value()));
    assert_eq!(estops.next().await.seq(), second.seq);
    let j = job17.next().await;
    assert_eq!((j.event.as_str(), j.seq()), ("job_event", job.seq));
    assert_eq!(j.data["job_id"], 17);
    assert!(job17.quiet_for(Duration::from_millis(300)).await);
    server.shutdown().await.unwrap();
}

trait EventValue {
    fn event_value(&self) -> Value;
}

impl EventValue for tubedock::protocol::Published {
    fn event_value(&self) -> Value {
        serde_json::from_str(&self.json).unwrap()
    }
}

#[tokio::test]
async fn resume_with_last_event_id_gets_exactly_the_missed_messages() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let viewer = token(&server, "wall", Role::Viewer);
    let mut client = SseClient::open(&server, "?types=estop", &viewer, None).await;
    for n in 0..3 {
        server.hub.publish(estop(&format!("op{n}")));
    }
    let mut last = String::new();
    for n in 0..3 {
        let e = client.next().await;
        assert_eq!(e.data["by"], format!("op{n}"));
        last = e.id;
    }
    drop(client);
    // Published while the client is away, then after it is back.
    for n in 3..7 {
        server.hub.publish(estop(&format!("op{n}")));
    }
    let mut client = SseClient::open(&server, "?types=estop", &viewer, Some(&last)).await;
    for n in 7..9 {
        server.hub.publish(estop(&format!("op{n}")));
    }
    let mut seen = Vec::new();
    for _ in 3..9 {
        let e = client.next().await;
        assert_eq!(e.event, "estop", "no gap within the retention: {e:?}");
        seen.push(e.data["by"].as_str().unwrap().to_string());
    }
    let expected: Vec<String> = (3..9).map(|n| format!("op{n}")).collect();
    assert_eq!(seen, expected, "each missed message once, in order");
    assert!(client.quiet_for(Duration::from_millis(300)).await);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_gap_past_retention_or_from_another_run_is_announced() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = config(&dir);
    config.retention.max_messages = 5;
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let viewer = token(&server, "wall", Role::Viewer);
    let run = server.hub.run().to_string();
    let seen = server.hub.publish(estop("before"));
    for n in 0..20 {
        server.hub.publish(estop(&format!("op{n}")));
    }
    let last_id = format!("{run}-{}", seen.seq);
    let mut client = SseClient::open(&server, "?types=estop", &viewer, Some(&last_id)).await;
    let gap = client.next().await;
    assert_eq!(gap.event, "gap", "{gap:?}");
    assert_eq!(gap.data["reason"], "retention");
    assert_eq!(gap.data["asked"], last_id.as_str());
    assert_eq!(gap.data["run"], run.as_str());
    let next = client.next().await;
    let lost = gap.data["lost"].as_u64().unwrap();
    assert!(lost >= 15, "at most 5 of 20 retained: {lost}");
    assert_eq!(
        next.seq(),
        seen.seq + lost + 1,
        "the gap says exactly what is lost"
    );
    assert_eq!(
        gap.seq(),
        seen.seq + lost,
        "the gap's id is past what it lost"
    );
    assert_eq!(next.event, "estop");
    drop(client);

    let mut other = SseClient::open(&server, "?types=estop", &viewer, Some("zz-3")).await;
    let gap = other.next().await;
    assert_eq!(
        (gap.event.as_str(), &gap.data["reason"]),
        ("gap", &Value::from("run_changed"))
    );
    server.shutdown().await.unwrap();
}

/// A local webhook receiver: answers each POST with the next status of `script` (then 200),
/// recording the request's headers and body.
#[derive(Clone, Default)]
struct Receiver {
    script: Arc<Mutex<Vec<u16>>>,
    got: Arc<Mutex<Vec<(axum::http::HeaderMap, String)>>>,
}

async fn receiver(script: Vec<u16>) -> (String, Receiver) {
    let r = Receiver {
        script: Arc::new(Mutex::new(script)),
        ..Default::default()
    };
    let state = r.clone();
    let app = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |headers: axum::http::HeaderMap, body: String| {
            let state = state.clone();
            async move {
                state.got.lock().unwrap().push((headers, body));
                let mut script = state.script.lock().unwrap();
                let status = if script.is_empty() {
                    200
                } else {
                    script.remove(0)
                };
                axum::http::StatusCode::from_u16(status).unwrap()
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/hook", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (url, r)
}

fn webhook(url: &str, secret: &str, retry_s: f64) -> tubedock::push::webhooks::WebhookConfig {
    WebhookTable {
        url: url.into(),
        secret: Some(secret.into()),
        types: vec!["estop".into()],
        retry_initial_s: Some(retry_s),
        timeout_s: Some(2.0),
        ..Default::default()
    }
    .resolve(1)
    .unwrap()
}

/// The audit log's `webhook.delivery` rows, waiting (at most 10 s) until there are `n`.
async fn delivery_rows(server: &RunningServer, token: &str, n: usize) -> Vec<Value> {
    let mut last = Value::Null;
    for _ in 0..200 {
        let (_, page) = call(
            server.addr,
            "GET",
            "/api/v1/audit?action=webhook.delivery",
            None,
            token,
        )
        .await;
        let rows = page["entries"].as_array().cloned().unwrap_or_default();
        if rows.len() >= n {
            return rows;
        }
        last = page;
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("fewer than {n} webhook.delivery rows after 10 s: {last}");
}

async fn wait_until(what: &str, f: impl Fn() -> bool) {
    for _ in 0..200 {
        if f() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{what} did not happen within 10 s");
}

#[tokio::test]
async fn a_webhook_is_signed_retried_until_2xx_and_audited_once() {
    let (url, got) = receiver(vec![500, 500]).await;
    let dir = tempfile::tempdir().unwrap();
    let mut config = config(&dir);
    config.webhooks = vec![webhook(&url, "plant-secret", 0.1)];
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let viewer = token(&server, "wall", Role::Viewer);
    let sent = server.hub.publish(estop("op"));
    let tries = got.got.clone();
    wait_until("three tries", || tries.lock().unwrap().len() >= 3).await;
    let rows = delivery_rows(&server, &viewer, 1).await;
    assert_eq!(rows.len(), 1, "one row per message, not per try: {rows:?}");
    assert_eq!(rows[0]["outcome"], "ok");
    assert_eq!(rows[0]["details"]["tries"], 3);
    assert_eq!(rows[0]["details"]["status"], 200);
    let delivery = format!("{}-{}", server.hub.run(), sent.seq);
    assert_eq!(rows[0]["details"]["delivery"], delivery.as_str());
    let tries = got.got.lock().unwrap().clone();
    assert_eq!(tries.len(), 3, "nothing after the 200");
    for (headers, body) in &tries {
        assert_eq!(
            body, &sent.json,
            "the body is the hub's JSON, byte for byte"
        );
        assert_eq!(headers["x-tubedock-event"], "estop");
        assert_eq!(headers["x-tubedock-delivery"], delivery.as_str());
        let ts = headers["x-tubedock-timestamp"].to_str().unwrap();
        let signature = headers["x-tubedock-signature"].to_str().unwrap();
        let hex = signature.strip_prefix("sha256=").unwrap();
        let tag: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect();
        let key = ring::hmac::Key::new(ring::hmac::HMAC_SHA256, b"plant-secret");
        let signed = format!("{ts}.{body}");
        ring::hmac::verify(&key, signed.as_bytes(), &tag).expect("the signature verifies");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_dead_receiver_does_not_delay_another_webhook() {
    // Accepts connections and never answers.
    let dead = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let dead_url = format!("http://{}/hook", dead.local_addr().unwrap());
    let held = Arc::new(Mutex::new(Vec::new()));
    let holder = held.clone();
    tokio::spawn(async move {
        while let Ok((socket, _)) = dead.accept().await {
            holder.lock().unwrap().push(socket);
        }
    });
    let (url, got) = receiver(vec![]).await;
    let dir = tempfile::tempdir().unwrap();
    let mut config = config(&dir);
    let mut stuck = webhook(&dead_url, "a", 0.1);
    stuck.timeout = Duration::from_secs(30);
    config.webhooks = vec![stuck, webhook(&url, "b", 0.1)];
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let viewer = token(&server, "wall", Role::Viewer);
    for n in 0..3 {
        server.hub.publish(estop(&format!("op{n}")));
    }
    let tries = got.got.clone();
    wait_until("three deliveries to the live receiver", || {
        tries.lock().unwrap().len() == 3
    })
    .await;
    let rows = delivery_rows(&server, &viewer, 3).await;
    assert!(
        rows.iter()
            .all(|r| r["target"] == url.as_str() && r["outcome"] == "ok"),
        "only the live receiver's deliveries are done: {rows:?}"
    );
    assert_eq!(
        held.lock().unwrap().len(),
        1,
        "the dead one holds its first try"
    );
    server.shutdown().await.unwrap();
}
