//! The REST API for plant systems on a real server (port 0, simulator): the control lease
//! (holder moves, others refused, e-stop for every operator, take-over, expiry stopping the
//! arm), scheduler jobs waiting for acceptance, the audit log's filters, cursor and export, and
//! cursor pagination over 10,000 jobs.

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::{call, token};
use serde_json::Value;
use tubedock::config::ServeConfig;
use tubedock::serve::RunningServer;
use tubedock::store::tokens::Role;

fn config(
    dir: &tempfile::TempDir,
    sim_speed: f64,
    lease_timeout_s: f64,
    scheduler_needs_acceptance: bool,
) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario: None,
        seed: 1,
        sim_speed,
        lease_timeout_s,
        scheduler_needs_acceptance,
        record: Default::default(),
        ..ServeConfig::default()
    }
}

const MOVE_SMALL: &str = r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#;
const MOVE_HOME: &str = r#"{"kind":"move","params":{"joints_deg":[0,-30,60,0,60,0]}}"#;
/// About 1.4 s of motion in real time.
const MOVE_LONG: &str = r#"{"kind":"move","params":{"joints_deg":[60,-30,60,0,60,0]}}"#;

async fn wait_for_end(addr: SocketAddr, token: &str, id: i64) -> Value {
    for _ in 0..600 {
        let (status, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, token).await;
        assert_eq!(status, 200, "{job}");
        if ["succeeded", "failed", "cancelled", "interrupted"]
            .contains(&job["state"].as_str().unwrap())
        {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not end in 30 s");
}

async fn joint1(addr: SocketAddr, token: &str) -> f64 {
    let (_, scene) = call(addr, "GET", "/api/v1/scene", None, token).await;
    scene["arm"]["joints_rad"][0].as_f64().unwrap()
}

async fn wait_until_moving(addr: SocketAddr, token: &str) {
    for _ in 0..300 {
        if joint1(addr, token).await > 0.05 {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("the arm never started moving");
}

fn job_count(server: &RunningServer) -> i64 {
    server
        .store
        .with_conn(|c| Ok(c.query_row("SELECT count(*) FROM jobs", [], |r| r.get(0))?))
        .unwrap()
}

/// The audit rows of `action`, oldest first, as (actor, role, outcome, details).
fn audit_of(server: &RunningServer, action: &str) -> Vec<(String, Option<String>, String, Value)> {
    server
        .store
        .with_conn(|c| {
            let mut stmt = c.prepare(
                "SELECT actor, role, outcome, details FROM audit_log WHERE action = ?1 ORDER BY id",
            )?;
            let rows = stmt
                .query_map([action], |r| {
                    let d: String = r.get(3)?;
                    Ok((
                        r.get(0)?,
                        r.get(1)?,
                        r.get(2)?,
                        serde_json::from_str(&d).unwrap(),
                    ))
                })?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
        .unwrap()
}

async fn ws_signed_in(
    addr: SocketAddr,
    token: &str,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/api/v1/stream"))
        .await
        .unwrap();
    ws.send(Message::Text(
        serde_json::to_string(&tubedock::protocol::ClientMessage::Auth {
            token: token.to_string(),
        })
        .unwrap()
        .into(),
    ))
    .await
    .unwrap();
    let first = tokio::time::timeout(Duration::from_secs(10), ws.next())
        .await
        .expect("snapshot within 10 s")
        .unwrap()
        .unwrap();
    assert!(first.to_text().unwrap().contains("\"snapshot\""));
    ws
}

#[tokio::test]
async fn the_lease_holder_moves_others_are_refused_and_e_stop_is_everyones() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    let bob = token(&server, "bob", Role::Operator);
    let viewer = token(&server, "wall", Role::Viewer);
    let planner = token(&server, "planner", Role::Scheduler);

    let (status, lease) = call(addr, "GET", "/api/v1/lease", None, &viewer).await;
    assert_eq!(
        (status, &lease["held"]),
        (200, &Value::Bool(false)),
        "{lease}"
    );

    // Alice's move takes the free lease and runs.
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_SMALL), &alice).await;
    assert_eq!(status, 202, "{job}");
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &viewer).await;
    assert_eq!(lease["holder"]["name"], "alice", "{lease}");
    let done = wait_for_end(addr, &alice, job["id"].as_i64().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");

    // Bob is refused, naming the holder; nothing is queued.
    let before = job_count(&server);
    let (status, err) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &bob).await;
    assert_eq!(status, 409, "{err}");
    assert_eq!(err["error"]["code"], "lease_held");
    assert!(
        err["error"]["message"].as_str().unwrap().contains("alice"),
        "{err}"
    );
    assert_eq!(job_count(&server), before);
    let refused = audit_of(&server, "job.submit");
    let last = refused.last().unwrap();
    assert_eq!(
        (last.0.as_str(), last.1.as_deref(), last.2.as_str()),
        ("bob", Some("operator"), "409 lease_held"),
        "the refusal is audited with name and role"
    );

    // E-stop: both operators may press it; only the holder (or nobody) may reset it.
    for who in [&bob, &alice] {
        let (status, v) = call(addr, "POST", "/api/v1/estop", None, who).await;
        assert_eq!(status, 200, "{v}");
    }
    let (_, st) = call(addr, "GET", "/api/v1/estop", None, &viewer).await;
    assert_eq!(st["latched"], true, "{st}");
    let (status, err) = call(addr, "DELETE", "/api/v1/estop", None, &bob).await;
    assert_eq!(status, 409, "{err}");
    let (_, st) = call(addr, "GET", "/api/v1/estop", None, &viewer).await;
    assert_eq!(st["latched"], true, "a refused reset leaves the latch");
    let (status, _) = call(addr, "DELETE", "/api/v1/estop", None, &alice).await;
    assert_eq!(status, 200);
    let (status, _) = call(addr, "POST", "/api/v1/estop", None, &viewer).await;
    assert_eq!(status, 403, "viewers cannot e-stop");
    let (status, _) = call(addr, "POST", "/api/v1/estop", None, &planner).await;
    assert_eq!(status, 403, "schedulers cannot e-stop");

    // Taking the lease needs take_over; viewers and schedulers cannot hold it.
    let (status, err) = call(addr, "POST", "/api/v1/lease", None, &bob).await;
    assert_eq!(status, 409, "{err}");
    let (status, _) = call(addr, "POST", "/api/v1/lease", Some("{}"), &viewer).await;
    assert_eq!(status, 403);
    let (status, _) = call(addr, "POST", "/api/v1/lease", Some("{}"), &planner).await;
    assert_eq!(status, 403);
    let (status, err) = call(
        addr,
        "POST",
        "/api/v1/lease",
        Some(r#"{"take_ovr":true}"#),
        &bob,
    )
    .await;
    assert_eq!(status, 422, "unknown field named: {err}");
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("take_ovr"),
        "{err}"
    );
    let (status, lease) = call(
        addr,
        "POST",
        "/api/v1/lease",
        Some(r#"{"take_over":true}"#),
        &bob,
    )
    .await;
    assert_eq!(status, 200, "{lease}");
    assert_eq!(lease["holder"]["name"], "bob");
    let took = audit_of(&server, "lease.take_over");
    assert_eq!(took.len(), 1);
    assert_eq!(took[0].0, "bob");
    assert_eq!(took[0].3["previous"], "alice", "{:?}", took[0]);

    // Now Alice is the one refused, and Bob moves.
    let (status, err) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &alice).await;
    assert_eq!(status, 409);
    assert!(
        err["error"]["message"].as_str().unwrap().contains("bob"),
        "{err}"
    );
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &bob).await;
    assert_eq!(status, 202, "{job}");
    let done = wait_for_end(addr, &bob, job["id"].as_i64().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");

    // Release: Alice cannot release Bob's lease; Bob can; then it is free.
    let (status, _) = call(addr, "DELETE", "/api/v1/lease", None, &alice).await;
    assert_eq!(status, 409);
    let (status, v) = call(addr, "DELETE", "/api/v1/lease", None, &bob).await;
    assert_eq!((status, &v["released"]), (200, &Value::Bool(true)), "{v}");
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &viewer).await;
    assert_eq!(lease["held"], false, "{lease}");
    let (status, v) = call(addr, "DELETE", "/api/v1/lease", None, &bob).await;
    assert_eq!((status, &v["released"]), (200, &Value::Bool(false)), "{v}");
    for action in ["lease.acquire", "lease.release"] {
        assert!(!audit_of(&server, action).is_empty(), "{action} is audited");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_lease_expires_when_its_holder_is_gone_and_the_arm_stops() {
    let dir = tempfile::tempdir().unwrap();
    // Real time (the long move takes about 1.4 s) and a lease that outlives its holder's
    // connection by 0.4 s.
    let server = tubedock::serve::start(&config(&dir, 1.0, 0.4, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    let bob = token(&server, "bob", Role::Operator);

    // While Alice's stream is open the lease stays hers, long past the timeout.
    let ws = ws_signed_in(addr, &alice).await;
    let (status, lease) = call(addr, "POST", "/api/v1/lease", None, &alice).await;
    assert_eq!(status, 200, "{lease}");
    assert_eq!(lease["holder"]["connected"], true, "{lease}");
    assert_eq!(lease["holder"]["expires_in_s"], Value::Null, "{lease}");
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &bob).await;
    assert_eq!(lease["holder"]["name"], "alice", "{lease}");

    // Alice starts a long move and a second one queued behind it, then her console goes away.
    let (status, first) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &alice).await;
    assert_eq!(status, 202, "{first}");
    let (status, second) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &alice).await;
    assert_eq!(status, 202, "{second}");
    wait_until_moving(addr, &alice).await;
    drop(ws);

    let first = wait_for_end(addr, &alice, first["id"].as_i64().unwrap()).await;
    assert_eq!(first["state"], "failed", "{first}");
    let reason = first["reason"].as_str().unwrap();
    assert!(
        reason.contains("lease of alice expired") && reason.contains("arm stopped"),
        "{reason}"
    );
    let second = wait_for_end(addr, &alice, second["id"].as_i64().unwrap()).await;
    assert_eq!(second["state"], "cancelled", "{second}");
    assert!(
        second["reason"].as_str().unwrap().contains("expired"),
        "{second}"
    );
    let stopped = joint1(addr, &alice).await;
    assert!(
        stopped > 0.05 && stopped < 60f64.to_radians() - 0.05,
        "stopped part-way: {stopped}"
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(joint1(addr, &alice).await, stopped, "and stays stopped");
    let expired = audit_of(&server, "lease.expire");
    assert_eq!(expired.len(), 1, "{expired:?}");
    assert_eq!(expired[0].0, "system");
    assert_eq!(expired[0].3["holder"], "alice");
    assert_eq!(expired[0].3["stopped"], first["id"]);

    // The lease is free: Bob (watching on a stream) takes it with a move, which runs (no latch
    // was left behind).
    let bob_ws = ws_signed_in(addr, &bob).await;
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &bob).await;
    assert_eq!(status, 202, "{job}");
    let done = wait_for_end(addr, &bob, job["id"].as_i64().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    drop(bob_ws);

    // Without a stream, renewals keep it: Bob renews every 0.2 s for 1 s, then stops.
    for _ in 0..5 {
        let (status, _) = call(addr, "POST", "/api/v1/lease", None, &bob).await;
        assert_eq!(status, 200);
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &bob).await;
    assert_eq!(lease["holder"]["name"], "bob", "{lease}");
    tokio::time::sleep(Duration::from_millis(700)).await;
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &bob).await;
    assert_eq!(lease["held"], false, "{lease}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_take_over_stops_the_previous_holders_motion() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 1.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    let boss = token(&server, "boss", Role::Admin);
    let (_, first) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &alice).await;
    let (_, second) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &alice).await;
    wait_until_moving(addr, &alice).await;
    let (status, lease) = call(
        addr,
        "POST",
        "/api/v1/lease",
        Some(r#"{"take_over":true}"#),
        &boss,
    )
    .await;
    assert_eq!(status, 200, "{lease}");
    let first = wait_for_end(addr, &boss, first["id"].as_i64().unwrap()).await;
    assert_eq!(first["state"], "failed", "{first}");
    assert!(
        first["reason"]
            .as_str()
            .unwrap()
            .contains("taken over by boss"),
        "{first}"
    );
    let second = wait_for_end(addr, &boss, second["id"].as_i64().unwrap()).await;
    assert_eq!(second["state"], "cancelled", "{second}");
    let took = audit_of(&server, "lease.take_over");
    assert_eq!(took[0].3["stopped"], first["id"], "{took:?}");
    assert_eq!(
        took[0].3["cancelled"],
        serde_json::json!([second["id"]]),
        "{took:?}"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_schedulers_job_waits_until_the_lease_holder_accepts_it() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let planner = token(&server, "planner", Role::Scheduler);
    let alice = token(&server, "alice", Role::Operator);
    let bob = token(&server, "bob", Role::Operator);
    let wall = token(&server, "wall", Role::Viewer);

    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_SMALL), &planner).await;
    assert_eq!(status, 202, "{job}");
    assert_eq!(job["state"], "waiting_for_operator", "{job}");
    let id = job["id"].as_i64().unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (_, still) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &wall).await;
    assert_eq!(
        still["state"], "waiting_for_operator",
        "nothing runs it: {still}"
    );
    assert!(
        joint1(addr, &wall).await.abs() < 1e-9,
        "the arm did not move"
    );

    let accept = format!("/api/v1/jobs/{id}/accept");
    assert_eq!(call(addr, "POST", &accept, None, &wall).await.0, 403);
    assert_eq!(call(addr, "POST", &accept, None, &planner).await.0, 403);
    // Bob holds the lease: Alice cannot accept it; Bob can.
    assert_eq!(call(addr, "POST", "/api/v1/lease", None, &bob).await.0, 200);
    let (status, err) = call(addr, "POST", &accept, None, &alice).await;
    assert_eq!(
        (status, &err["error"]["code"]),
        (409, &Value::from("lease_held")),
        "{err}"
    );
    let (status, accepted) = call(addr, "POST", &accept, None, &bob).await;
    assert_eq!(status, 200, "{accepted}");
    assert_eq!(accepted["state"], "queued");
    let done = wait_for_end(addr, &wall, id).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let phases: Vec<&str> = done["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    assert_eq!(
        &phases[..2],
        &["submitted", "accepted"],
        "who accepted it is in its events: {done}"
    );
    let (status, err) = call(addr, "POST", &accept, None, &bob).await;
    assert_eq!(status, 409, "accepted once: {err}");
    let audit = audit_of(&server, "job.accept");
    assert_eq!(
        audit.iter().map(|a| a.2.as_str()).collect::<Vec<_>>(),
        [
            "403 forbidden",
            "403 forbidden",
            "409 lease_held",
            "ok",
            "409 conflict"
        ]
    );

    // A waiting job can be cancelled by a scheduler, and then not accepted.
    let (_, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &planner).await;
    let id = job["id"].as_i64().unwrap();
    let (status, v) = call(
        addr,
        "POST",
        &format!("/api/v1/jobs/{id}/cancel"),
        None,
        &planner,
    )
    .await;
    assert_eq!(status, 200, "{v}");
    let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &wall).await;
    assert_eq!(job["state"], "cancelled", "{job}");
    assert_eq!(
        call(
            addr,
            "POST",
            &format!("/api/v1/jobs/{id}/accept"),
            None,
            &bob
        )
        .await
        .0,
        409
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn without_acceptance_a_schedulers_job_runs_only_under_a_lease() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, false), false)
        .await
        .unwrap();
    let addr = server.addr;
    let planner = token(&server, "planner", Role::Scheduler);
    let alice = token(&server, "alice", Role::Operator);
    let (status, err) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_SMALL), &planner).await;
    assert_eq!(
        (status, &err["error"]["code"]),
        (409, &Value::from("no_lease")),
        "{err}"
    );
    assert_eq!(job_count(&server), 0);
    assert_eq!(
        call(addr, "POST", "/api/v1/lease", None, &alice).await.0,
        200
    );
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_SMALL), &planner).await;
    assert_eq!(
        (status, &job["state"]),
        (202, &Value::from("queued")),
        "{job}"
    );
    let id = job["id"].as_i64().unwrap();
    let (_, lease) = call(addr, "GET", "/api/v1/lease", None, &alice).await;
    assert_eq!(
        lease["holder"]["jobs"],
        serde_json::json!([id]),
        "under Alice's lease: {lease}"
    );
    assert_eq!(wait_for_end(addr, &alice, id).await["state"], "succeeded");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_audit_log_filters_pages_and_exports() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    let wall = token(&server, "wall", Role::Viewer);
    // Some history: a refusal by wall, a lease by alice, an e-stop and its reset, a 401.
    assert_eq!(
        call(addr, "POST", "/api/v1/estop", None, &wall).await.0,
        403
    );
    assert_eq!(
        call(addr, "POST", "/api/v1/lease", None, &alice).await.0,
        200
    );
    assert_eq!(
        call(addr, "POST", "/api/v1/estop", None, &alice).await.0,
        200
    );
    assert_eq!(
        call(addr, "DELETE", "/api/v1/estop", None, &alice).await.0,
        200
    );
    assert_eq!(common::http(addr, "GET", "/api/v1/jobs", None).await.0, 401);

    let (status, all) = call(addr, "GET", "/api/v1/audit?limit=1000", None, &wall).await;
    assert_eq!(status, 200, "{all}");
    let all = all["entries"].as_array().unwrap().clone();
    assert!(all.len() >= 7, "{all:?}");
    let ids: Vec<i64> = all.iter().map(|e| e["id"].as_i64().unwrap()).collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "oldest first");

    // The cursor walks the same entries, each once.
    let mut walked = Vec::new();
    let mut cursor: Option<i64> = None;
    loop {
        let path = match cursor {
            Some(c) => format!("/api/v1/audit?limit=2&cursor={c}"),
            None => "/api/v1/audit?limit=2".to_string(),
        };
        let (_, page) = call(addr, "GET", &path, None, &wall).await;
        walked.extend(
            page["entries"]
                .as_array()
                .unwrap()
                .iter()
                .map(|e| e["id"].as_i64().unwrap()),
        );
        match page["next_cursor"].as_i64() {
            Some(c) => cursor = Some(c),
            None => break,
        }
    }
    assert_eq!(walked, ids);

    // Filters.
    let pick = |f: &dyn Fn(&Value) -> bool| -> Vec<i64> {
        all.iter()
            .filter(|e| f(e))
            .map(|e| e["id"].as_i64().unwrap())
            .collect()
    };
    let ids_of = |v: &Value| -> Vec<i64> {
        v["entries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_i64().unwrap())
            .collect()
    };
    let (_, v) = call(addr, "GET", "/api/v1/audit?actor=alice", None, &wall).await;
    assert_eq!(ids_of(&v), pick(&|e| e["actor"] == "alice"));
    assert!(!ids_of(&v).is_empty());
    let (_, v) = call(addr, "GET", "/api/v1/audit?action=estop", None, &wall).await;
    assert_eq!(ids_of(&v), pick(&|e| e["action"] == "estop"));
    assert_eq!(ids_of(&v).len(), 2, "wall's refusal and alice's press: {v}");
    let (_, v) = call(addr, "GET", "/api/v1/audit?refused=true", None, &wall).await;
    assert_eq!(ids_of(&v), pick(&|e| e["outcome"] != "ok"));
    assert_eq!(ids_of(&v).len(), 2, "the 403 and the 401: {v}");
    let t_split = all[3]["t_ms"].as_i64().unwrap();
    let (_, v) = call(
        addr,
        "GET",
        &format!("/api/v1/audit?since_ms={t_split}"),
        None,
        &wall,
    )
    .await;
    assert_eq!(
        ids_of(&v),
        pick(&|e| e["t_ms"].as_i64().unwrap() >= t_split)
    );
    let (_, v) = call(
        addr,
        "GET",
        &format!("/api/v1/audit?until_ms={t_split}"),
        None,
        &wall,
    )
    .await;
    assert_eq!(ids_of(&v), pick(&|e| e["t_ms"].as_i64().unwrap() < t_split));
    let (status, err) = call(
        addr,
        "GET",
        "/api/v1/audit?since_ms=5&until_ms=4",
        None,
        &wall,
    )
    .await;
    assert_eq!(status, 422, "{err}");
    let (status, _) = call(addr, "GET", "/api/v1/audit?colour=red", None, &wall).await;
    assert_eq!(status, 400, "unknown filter");

    // Export, both formats, same filter.
    let (status, text) = common::http_auth(
        addr,
        "GET",
        "/api/v1/audit/export?format=jsonl&actor=alice",
        None,
        &wall,
    )
    .await;
    assert_eq!(status, 200, "{text}");
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let alice_rows: Vec<&Value> = all.iter().filter(|e| e["actor"] == "alice").collect();
    assert_eq!(lines.iter().collect::<Vec<_>>(), alice_rows);
    let (status, csv) =
        common::http_auth(addr, "GET", "/api/v1/audit/export?format=csv", None, &wall).await;
    assert_eq!(status, 200);
    let mut rows = csv.split("\r\n").filter(|l| !l.is_empty());
    assert_eq!(
        rows.next(),
        Some("id,time,t_ms,actor,role,action,target,outcome,details")
    );
    let csv_ids: Vec<i64> = rows
        .map(|r| r.split(',').next().unwrap().parse().unwrap())
        .collect();
    // Every entry up to the export's start (the export itself reads and adds nothing).
    assert_eq!(&csv_ids[..ids.len()], &ids[..]);
    let (status, _) =
        common::http_auth(addr, "GET", "/api/v1/audit/export?format=xml", None, &wall).await;
    assert_eq!(status, 400);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_job_cursor_walks_ten_thousand_jobs_each_once_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let wall = token(&server, "wall", Role::Viewer);
    // Straight into the store (the runner is never told, so they stay as inserted); every
    // seventh job failed, to walk a filtered listing too.
    let inserted: Vec<i64> = server
        .store
        .with_conn(|c| {
            c.execute_batch("BEGIN")?;
            let mut ids = Vec::with_capacity(10_000);
            for i in 0..10_000 {
                let (job, _) = tubedock::store::jobs::insert(
                    c,
                    "move",
                    &serde_json::json!({"joints_deg": [i % 90, 0, 0, 0, 0, 0]}),
                    "plant",
                    None,
                    None,
                )?;
                if i % 7 == 0 {
                    tubedock::store::jobs::finish(c, job.id, "failed", Some("test"), None)?;
                }
                ids.push(job.id);
            }
            c.execute_batch("COMMIT")?;
            Ok(ids)
        })
        .unwrap();
    assert_eq!(inserted.len(), 10_000);

    async fn walk(addr: SocketAddr, token: &str, filter: &str) -> (Vec<i64>, usize) {
        let mut out = Vec::new();
        let mut pages = 0;
        let mut cursor: Option<i64> = None;
        loop {
            let path = match cursor {
                Some(c) => format!("/api/v1/jobs?limit=500{filter}&cursor={c}"),
                None => format!("/api/v1/jobs?limit=500{filter}"),
            };
            let (status, page) = call(addr, "GET", &path, None, token).await;
            assert_eq!(status, 200, "{page}");
            pages += 1;
            out.extend(
                page["jobs"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|j| j["id"].as_i64().unwrap()),
            );
            match page["next_cursor"].as_i64() {
                Some(c) => cursor = Some(c),
                None => return (out, pages),
            }
        }
    }
    let started = std::time::Instant::now();
    let (walked, pages) = walk(addr, &wall, "").await;
    println!(
        "walked 10,000 jobs in {pages} pages of 500 in {:.2} s (debug build)",
        started.elapsed().as_secs_f64()
    );
    let mut expected = inserted.clone();
    expected.reverse();
    assert_eq!(walked.len(), 10_000);
    assert_eq!(walked, expected, "every job once, newest first");
    assert!((20..=21).contains(&pages), "{pages} pages of 500");

    let (failed, _) = walk(addr, &wall, "&state=failed").await;
    let expected_failed: Vec<i64> = inserted
        .iter()
        .enumerate()
        .rev()
        .filter(|(i, _)| i % 7 == 0)
        .map(|(_, id)| *id)
        .collect();
    assert_eq!(failed, expected_failed);
    server.shutdown().await.unwrap();
}

/// A cancel that lands as the runner takes the job (the moment between reading it queued and
/// starting it) either stops it through the runner or cancels it before it starts: a job
/// answered "done" never starts (no `start` event, no start time), and every job ends.
#[tokio::test]
async fn a_job_cancelled_as_the_runner_takes_it_never_starts() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, 50.0, 10.0, true), false)
        .await
        .unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    let (mut done, mut requested) = (0, 0);
    // At least 40 rounds, and on (up to 160) until both outcomes were met: how the delays
    // fall against the runner depends on the machine's load.
    for round in 0..160 {
        if round >= 40 && done > 0 && requested > 0 {
            break;
        }
        // A job ahead of it, so that the cancel meets the job queued, being taken, or running.
        let (ahead, body) = if round % 2 == 0 {
            (MOVE_SMALL, MOVE_HOME)
        } else {
            (MOVE_HOME, MOVE_SMALL)
        };
        let (status, first) = call(addr, "POST", "/api/v1/jobs", Some(ahead), &alice).await;
        assert_eq!(status, 202, "{first}");
        let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(body), &alice).await;
        assert_eq!(status, 202, "{job}");
        let id = job["id"].as_i64().unwrap();
        tokio::time::sleep(Duration::from_millis(round as u64 * 37 % 300)).await;
        let path = format!("/api/v1/jobs/{id}/cancel");
        let (status, answer) = call(addr, "POST", &path, None, &alice).await;
        let ended = wait_for_end(addr, &alice, id).await;
        wait_for_end(addr, &alice, first["id"].as_i64().unwrap()).await;
        let (_, detail) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &alice).await;
        let started = detail["events"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["phase"] == "start");
        match (status, answer["cancel"].as_str()) {
            (200, Some("done")) => {
                done += 1;
                assert_eq!(ended["state"], "cancelled", "{ended}");
                assert!(!started, "a job cancelled before it started ran: {detail}");
                assert!(ended["started"].is_null(), "{ended}");
            }
            (200, Some("requested")) => {
                requested += 1;
                assert!(
                    started,
                    "a stop was requested of a job that never began: {detail}"
                );
                assert!(
                    ["cancelled", "succeeded"].contains(&ended["state"].as_str().unwrap()),
                    "{ended}"
                );
            }
            // It ended before the cancel arrived.
            (409, _) => assert_eq!(ended["state"], "succeeded", "{ended}"),
            other => panic!("cancel answered {other:?}: {answer}"),
        }
    }
    eprintln!("cancels: {done} before the start, {requested} of a running job");
    assert!(
        done > 0 && requested > 0,
        "done {done}, requested {requested}"
    );
    server.shutdown().await.unwrap();
}
