//! The stop path, refusals, the lease and idempotency (findings 1, 2, 3, 7's revocation, 10's
//! idempotency half).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde_json::Value;
use tubedock::config::ServeConfig;
use tubedock::serve::RunningServer;
use tubedock::store::tokens::{self, Role};

use crate::common::{self, call, token};

/// About 1.4 s of motion in real time.
const MOVE_LONG: &str = r#"{"kind":"move","params":{"joints_deg":[60,-30,60,0,60,0]}}"#;

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        // Real time: the simulated controller steps at 50 Hz, so a stop is reported at most
        // 20 ms after it is commanded.
        sim_speed: 1.0,
        lease_timeout_s: 600.0,
        ..ServeConfig::default()
    }
}

/// Waits for a joint state with the arm moving (`true`) or stopped (`false`) on the hub.
async fn wait_moving(
    rx: &mut tokio::sync::broadcast::Receiver<std::sync::Arc<tubedock::protocol::Published>>,
    moving: bool,
    within: Duration,
) -> Option<Instant> {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        let m = tokio::time::timeout_at(deadline, rx.recv()).await.ok()?;
        match m {
            Ok(m) if matches!(&m.event, tubedock::protocol::Event::JointState(j) if j.moving == moving) =>
            {
                return Some(Instant::now());
            }
            Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
            Err(_) => return None,
        }
    }
}

async fn audit_rows(server: &RunningServer, action: &'static str, within: Duration) -> i64 {
    let deadline = Instant::now() + within;
    loop {
        let store = server.store.clone();
        let n = tokio::task::spawn_blocking(move || {
            store.with_conn(|c| {
                Ok(c.query_row(
                    "SELECT count(*) FROM audit_log WHERE action = ?1",
                    [action],
                    |r| r.get::<_, i64>(0),
                )?)
            })
        })
        .await
        .unwrap()
        .unwrap_or(0);
        if n > 0 || Instant::now() > deadline {
            return n;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Starts a long move and returns once the arm is moving.
async fn start_long_move(
    server: &RunningServer,
    operator: &str,
    rx: &mut tokio::sync::broadcast::Receiver<std::sync::Arc<tubedock::protocol::Published>>,
) -> i64 {
    let (status, job) = call(
        server.addr,
        "POST",
        "/api/v1/jobs",
        Some(MOVE_LONG),
        operator,
    )
    .await;
    assert_eq!(status, 202, "{job}");
    assert!(
        wait_moving(rx, true, Duration::from_secs(30))
            .await
            .is_some(),
        "the arm never started moving"
    );
    job["id"].as_i64().unwrap()
}

/// Presses the e-stop and returns (status, time from the press to the arm reported stopped).
async fn press_estop(
    server: &RunningServer,
    operator: &str,
    rx: &mut tokio::sync::broadcast::Receiver<std::sync::Arc<tubedock::protocol::Published>>,
) -> (u16, Duration) {
    let pressed = Instant::now();
    let (status, body) = call(server.addr, "POST", "/api/v1/estop", None, operator).await;
    let stopped = wait_moving(rx, false, Duration::from_secs(10))
        .await
        .expect("the arm never reported stopped");
    assert_eq!(status, 200, "{body}");
    (status, stopped.saturating_duration_since(pressed))
}

// Finding 1: with another process holding SQLite's write lock, `POST /estop` answered 500 after
// 5 s, was never applied, and the arm moved on to the end of its move.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_stops_the_arm_while_another_process_holds_the_write_lock() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let operator = token(&server, "op", Role::Operator);
    let mut rx = server.hub.subscribe();
    start_long_move(&server, &operator, &mut rx).await;

    // Another process (a backup tool, a sqlite3 shell) takes the write lock for 10 s.
    let db = dir.path().join("tubedock.db");
    let (locked_tx, locked_rx) = std::sync::mpsc::channel();
    let holder = std::thread::spawn(move || {
        let c = rusqlite::Connection::open(&db).unwrap();
        c.execute_batch("BEGIN IMMEDIATE;").unwrap();
        locked_tx.send(()).unwrap();
        std::thread::sleep(Duration::from_secs(10));
        c.execute_batch("COMMIT;").unwrap();
    });
    locked_rx.recv().unwrap();
    let (_, took) = press_estop(&server, &operator, &mut rx).await;
    println!("e-stop with the write lock held elsewhere: arm stopped {took:?} after the press");
    assert!(
        took < Duration::from_millis(50),
        "the arm stopped {took:?} after the press"
    );
    let (status, latch) = call(server.addr, "GET", "/api/v1/estop", None, &operator).await;
    assert_eq!((status, latch["latched"].as_bool()), (200, Some(true)));
    // The audit row is kept in memory and written when the database returns.
    holder.join().unwrap();
    assert_eq!(
        audit_rows(&server, "estop", Duration::from_secs(20)).await,
        1
    );
    server.shutdown().await.unwrap();
}

// Finding 1: with the disk full, `POST /estop` answered 500 in 2 ms and was never applied.
// SQLite's `max_page_count` on the server's own connection makes the database full.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_stops_the_arm_with_the_database_full() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let operator = token(&server, "op", Role::Operator);
    let mut rx = server.hub.subscribe();
    start_long_move(&server, &operator, &mut rx).await;
    let full_at = make_database_full(&server);
    let (_, took) = press_estop(&server, &operator, &mut rx).await;
    println!("e-stop with the database full: arm stopped {took:?} after the press");
    assert!(
        took < Duration::from_millis(50),
        "the arm stopped {took:?} after the press"
    );
    // Room again: the row kept in memory is written.
    server
        .store
        .with_conn(|c| {
            c.execute_batch(&format!(
                "PRAGMA max_page_count = {}; DROP TABLE IF EXISTS filler;",
                full_at * 1000
            ))?;
            Ok(())
        })
        .unwrap();
    assert_eq!(
        audit_rows(&server, "estop", Duration::from_secs(20)).await,
        1
    );
    server.shutdown().await.unwrap();
}

/// Makes the server's database full, as a full disk would: `max_page_count` at the pages it
/// has, the free pages taken by a filler table, and the audit log's last page packed, so the
/// next audit row needs a page it cannot have. Returns the page count.
fn make_database_full(server: &RunningServer) -> i64 {
    use tubedock::store::audit::{self, Actor, AuditEntry};
    server
        .store
        .with_conn(|c| {
            c.execute_batch("CREATE TABLE IF NOT EXISTS filler (b BLOB);")?;
            let pages: i64 = c.query_row("PRAGMA page_count", [], |r| r.get(0))?;
            c.execute_batch(&format!("PRAGMA max_page_count = {pages};"))?;
            for size in [4000, 1000, 100, 10, 1] {
                while c
                    .execute("INSERT INTO filler VALUES (zeroblob(?1))", [size])
                    .is_ok()
                {}
            }
            for pad in [200, 20, 0] {
                while audit::record(
                    c,
                    &AuditEntry {
                        actor: &Actor::system(),
                        action: "test.fill",
                        target: None,
                        outcome: "ok",
                        details: serde_json::json!({"pad": "x".repeat(pad)}),
                    },
                )
                .is_ok()
                {}
            }
            // Full: a small audit row is refused.
            let refused = audit::record(
                c,
                &AuditEntry {
                    actor: &Actor::system(),
                    action: "test.probe",
                    target: None,
                    outcome: "ok",
                    details: serde_json::json!({}),
                },
            );
            assert!(refused.is_err(), "the database is not full");
            Ok(pages)
        })
        .unwrap()
}

fn db_bytes(path: &std::path::Path) -> u64 {
    let c = rusqlite::Connection::open(path).unwrap();
    let pages: i64 = c.query_row("PRAGMA page_count", [], |r| r.get(0)).unwrap();
    let size: i64 = c.query_row("PRAGMA page_size", [], |r| r.get(0)).unwrap();
    (pages * size) as u64
}

// Finding 2: every refused request wrote an audit row with its whole path (up to ~60 KB), with
// no rate limit: an anonymous client could fill the disk.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_anonymous_refusals_with_8kb_paths_grow_the_database_by_less_than_a_megabyte()
{
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("tubedock.db");
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let addr = server.addr;
    let before = db_bytes(&db);
    let mut tasks = Vec::new();
    for worker in 0..20 {
        tasks.push(tokio::spawn(async move {
            let mut statuses = std::collections::BTreeMap::<u16, u32>::new();
            for i in 0..500 {
                // 8 KB paths, each different: half within the 8 KiB URI limit (they reach
                // authentication), half over it (answered 414 before any route).
                let len = if i % 2 == 0 { 8_000 } else { 9_000 };
                let mut path = format!("/api/v1/jobs/{worker}-{i}-");
                path.push_str(&"x".repeat(len - path.len()));
                let (status, _) = common::http(addr, "GET", &path, None).await;
                *statuses.entry(status).or_default() += 1;
            }
            statuses
        }));
    }
    let mut statuses = std::collections::BTreeMap::<u16, u32>::new();
    for t in tasks {
        for (k, v) in t.await.unwrap() {
            *statuses.entry(k).or_default() += v;
        }
    }
    println!("10,000 anonymous requests answered {statuses:?}");
    assert_eq!(statuses.values().sum::<u32>(), 10_000);
    assert!(
        statuses.keys().all(|s| [401, 414, 429].contains(s)),
        "{statuses:?}"
    );
    assert!(
        statuses.get(&429).copied().unwrap_or(0) > 0,
        "no rate limit: {statuses:?}"
    );
    server.shutdown().await.unwrap();
    let after = db_bytes(&db);
    let grown = after.saturating_sub(before);
    println!("the database grew {grown} bytes");
    assert!(grown < 1_000_000, "the database grew {grown} bytes");
    // Yet nothing is hidden: the refusals are all counted in the log.
    let c = rusqlite::Connection::open(&db).unwrap();
    let counted: i64 = c
        .query_row(
            "SELECT coalesce(sum(coalesce(json_extract(details, '$.repeated'), 1)), 0)
             FROM audit_log WHERE actor = 'anonymous'",
            [],
            |r| r.get(0),
        )
        .unwrap();
    if counted != 10_000 {
        let mut st = c
            .prepare("SELECT action, outcome, details FROM audit_log WHERE actor = 'anonymous' ORDER BY id")
            .unwrap();
        let rows: Vec<(String, String, String)> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
        for (a, o, d) in rows.iter().take(5).chain(rows.iter().rev().take(5)) {
            println!("{} | {o} | {d}", &a[..a.len().min(60)]);
        }
    }
    assert_eq!(counted, 10_000);
}

// Over the limit a caller is answered 429 with Retry-After; the e-stop is never limited.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_over_its_rate_is_answered_429_but_its_estop_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServeConfig {
        rate_limit_token_per_s: 5.0,
        ..config(&dir)
    };
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let operator = token(&server, "op", Role::Operator);
    let mut limited = None;
    for _ in 0..30 {
        let raw = raw_get(server.addr, "/api/v1/lease", &operator).await;
        if raw.starts_with("HTTP/1.1 429") {
            limited = Some(raw);
            break;
        }
    }
    let raw = limited.expect("30 calls at once were never limited at 5/s");
    assert!(
        raw.to_ascii_lowercase().contains("\r\nretry-after: 1\r\n"),
        "{raw}"
    );
    assert!(raw.contains("rate_limited"), "{raw}");
    let (status, body) = call(server.addr, "POST", "/api/v1/estop", None, &operator).await;
    assert_eq!(status, 200, "the e-stop was limited: {body}");
    server.shutdown().await.unwrap();
}

/// A GET with a token; the whole response, headers included.
async fn raw_get(addr: SocketAddr, path: &str, token: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let request = format!(
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nAuthorization: Bearer {token}\r\n\r\n"
    );
    s.write_all(request.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    String::from_utf8_lossy(&raw).to_string()
}

async fn wait_job_state(addr: SocketAddr, token: &str, id: i64, state: &str) -> Value {
    for _ in 0..3000 {
        let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, token).await;
        if job["state"] == state {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("job {id} never reached {state}");
}

// Finding 3: `POST /jobs/{id}/answer` checked the role, not the lease: an operator without the
// lease answered another's calibrate prompt and the arm moved.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_prompt_answer_from_an_operator_without_the_lease_is_refused_409() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let holder = token(&server, "holder", Role::Operator);
    let other = token(&server, "other", Role::Operator);
    let (status, job) = call(
        server.addr,
        "POST",
        "/api/v1/jobs",
        Some(r#"{"kind":"calibrate"}"#),
        &holder,
    )
    .await;
    assert_eq!(status, 202, "{job}");
    let id = job["id"].as_i64().unwrap();
    wait_job_state(server.addr, &holder, id, "waiting_for_operator").await;
    let answer = format!("/api/v1/jobs/{id}/answer");
    let (status, body) = call(
        server.addr,
        "POST",
        &answer,
        Some(r#"{"accept":true}"#),
        &other,
    )
    .await;
    assert_eq!(status, 409, "{body}");
    assert_eq!(body["error"]["code"], "lease_held", "{body}");
    // The prompt is still open: the job did not move on.
    let (_, job) = call(
        server.addr,
        "GET",
        &format!("/api/v1/jobs/{id}"),
        None,
        &holder,
    )
    .await;
    assert_eq!(job["state"], "waiting_for_operator", "{job}");
    assert!(
        !job["events"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["message"] == "operator accepted the prompt"),
        "{job}"
    );
    // The holder's answer is taken.
    let (status, body) = call(
        server.addr,
        "POST",
        &answer,
        Some(r#"{"accept":false}"#),
        &holder,
    )
    .await;
    assert_eq!(status, 200, "{body}");
    server.shutdown().await.unwrap();
}

// Finding 10: idempotency keys were shared between callers, never expired, and a reused key
// with a different body silently returned the first job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_belong_to_their_caller_compare_the_body_and_expire() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServeConfig {
        idempotency_ttl_s: 2.0,
        ..config(&dir)
    };
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let a = token(&server, "plant-a", Role::Scheduler);
    let b = token(&server, "plant-b", Role::Scheduler);
    let submit = |token: String, body: &'static str| {
        let addr = server.addr;
        async move {
            let (status, text) = common::request_with(
                addr,
                "POST",
                "/api/v1/jobs",
                Some(body),
                Some(&token),
                &[("Idempotency-Key", "dock-42")],
            )
            .await;
            let v: Value = serde_json::from_str(&text).unwrap_or(Value::String(text));
            (status, v)
        }
    };
    const DOCK: &str = r#"{"kind":"dock"}"#;
    const UNDOCK: &str = r#"{"kind":"undock"}"#;
    let (s1, j1) = submit(a.clone(), DOCK).await;
    assert_eq!(s1, 202, "{j1}");
    // A retry returns the first job.
    let (s2, j2) = submit(a.clone(), DOCK).await;
    assert_eq!((s2, &j2["id"]), (202, &j1["id"]), "{j2}");
    // Another caller's same key is its own.
    let (s3, j3) = submit(b.clone(), DOCK).await;
    assert_eq!(s3, 202, "{j3}");
    assert_ne!(j3["id"], j1["id"], "another caller got plant-a's job");
    // The same key with another body is refused.
    let (s4, e4) = submit(a.clone(), UNDOCK).await;
    assert_eq!(s4, 422, "{e4}");
    assert_eq!(e4["error"]["code"], "idempotency_key_reused", "{e4}");
    // After the key's lifetime it stands for a new request.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let (s5, j5) = submit(a.clone(), UNDOCK).await;
    assert_eq!(s5, 202, "{j5}");
    assert_ne!(j5["id"], j1["id"]);
    server.shutdown().await.unwrap();
}

// Finding 7: a revoked token's open stream stayed open and kept the lease.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_tokens_stream_closes_within_a_second_and_its_lease_ends() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let operator = token(&server, "leaving", Role::Operator);
    let watcher = token(&server, "watcher", Role::Viewer);
    let (mut ws, _) =
        tokio_tungstenite::connect_async(format!("ws://{}/api/v1/stream", server.addr))
            .await
            .unwrap();
    ws.send(Message::Text(
        format!(r#"{{"type":"auth","token":"{operator}"}}"#).into(),
    ))
    .await
    .unwrap();
    let first = ws.next().await.unwrap().unwrap();
    assert!(first.to_text().unwrap().contains("snapshot"));
    let (status, lease) = call(server.addr, "POST", "/api/v1/lease", None, &operator).await;
    assert_eq!(status, 200, "{lease}");
    server
        .store
        .with_conn(|c| {
            tokens::revoke(c, "leaving").unwrap();
            Ok(())
        })
        .unwrap();
    let revoked = Instant::now();
    let closed = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(m) = ws.next().await {
            match m {
                Ok(Message::Close(_)) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await;
    let took = revoked.elapsed();
    assert!(closed.is_ok(), "the revoked token's stream stayed open");
    println!("revoked token's stream closed {took:?} after the revocation");
    assert!(took < Duration::from_secs(1), "closed after {took:?}");
    let (status, _) = call(server.addr, "GET", "/api/v1/lease", None, &operator).await;
    assert_eq!(status, 401);
    let mut held = true;
    for _ in 0..20 {
        let (_, lease) = call(server.addr, "GET", "/api/v1/lease", None, &watcher).await;
        held = lease["held"].as_bool().unwrap_or(true);
        if !held {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(!held, "the revoked token still holds the lease");
    server.shutdown().await.unwrap();
}

// Finding 2: a scheduler's refused 900 KB body was stored whole in the audit log.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_900_kb_body_is_not_stored() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let scheduler = token(&server, "plant", Role::Scheduler);
    // A body under the 1 MiB limit whose params are refused (not an object).
    let body = format!(
        r#"{{"kind":"move","params":["{}"]}}"#,
        "x".repeat(900 * 1024)
    );
    let (status, v) = call(server.addr, "POST", "/api/v1/jobs", Some(&body), &scheduler).await;
    assert_eq!(status, 422, "{v}");
    server.shutdown().await.unwrap();
    let c = rusqlite::Connection::open(dir.path().join("tubedock.db")).unwrap();
    let (n, longest): (i64, i64) = c
        .query_row(
            "SELECT count(*), coalesce(max(length(details) + length(action)), 0) FROM audit_log
             WHERE actor = 'plant' AND outcome LIKE '422%'",
            [],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert_eq!(n, 1, "the refusal is audited once");
    println!("the refused 900 KB body left an audit row of {longest} bytes");
    assert!(longest < 2_000, "the audit row holds {longest} bytes");
}
