//! The role matrix: every route × every caller (viewer, scheduler, operator, admin, no token, a
//! revoked token, a garbage token) → the expected status, on a fresh server per caller, once
//! with the control lease free and once held by another operator. A refused call changes
//! nothing (jobs, their events, the lease, the e-stop latch: compared before and after) and
//! adds exactly one audit entry naming the caller and the refusal; an accepted state change is
//! audited with the caller's name and role. The stream takes the same tokens.

mod common;

use std::net::SocketAddr;

use serde_json::Value;
use tubedock::config::ServeConfig;
use tubedock::serve::RunningServer;
use tubedock::store::tokens::{self, Role};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Who {
    Viewer,
    Scheduler,
    Operator,
    Admin,
    NoToken,
    Revoked,
    Garbage,
}

const EVERYONE: [Who; 7] = [
    Who::Viewer,
    Who::Scheduler,
    Who::Operator,
    Who::Admin,
    Who::NoToken,
    Who::Revoked,
    Who::Garbage,
];

impl Who {
    /// The index into a route's per-role statuses, or `None` for the unauthenticated.
    fn role_index(self) -> Option<usize> {
        match self {
            Who::Viewer => Some(0),
            Who::Scheduler => Some(1),
            Who::Operator => Some(2),
            Who::Admin => Some(3),
            _ => None,
        }
    }

    fn token_name(self) -> Option<(&'static str, Role)> {
        match self {
            Who::Viewer => Some(("m-viewer", Role::Viewer)),
            Who::Scheduler => Some(("m-scheduler", Role::Scheduler)),
            Who::Operator => Some(("m-operator", Role::Operator)),
            Who::Admin => Some(("m-admin", Role::Admin)),
            _ => None,
        }
    }
}

/// One route and what each role gets: `[viewer, scheduler, operator, admin]`, with the lease
/// free and with the lease held by another operator. The unauthenticated get 401 on every
/// route but the public ones. `{W1}`, `{W2}`: scheduler jobs waiting for acceptance; `{HOLE}`:
/// a hole on the sheet. Order matters: each call runs on the state the previous ones left.
struct Route {
    method: &'static str,
    path: &'static str,
    body: Option<&'static str>,
    free: [u16; 4],
    held: [u16; 4],
    public: bool,
}

const fn read(path: &'static str) -> Route {
    Route {
        method: "GET",
        path,
        body: None,
        free: [200; 4],
        held: [200; 4],
        public: false,
    }
}

const fn public(path: &'static str, status: u16) -> Route {
    Route {
        method: "GET",
        path,
        body: None,
        free: [status; 4],
        held: [status; 4],
        public: true,
    }
}

const fn command(
    method: &'static str,
    path: &'static str,
    body: Option<&'static str>,
    free: [u16; 4],
    held: [u16; 4],
) -> Route {
    Route {
        method,
        path,
        body,
        free,
        held,
        public: false,
    }
}

const MOVE: &str = r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#;

fn routes() -> Vec<Route> {
    vec![
        public("/api/v1/health", 200),
        public("/api/v1/openapi.json", 200),
        public("/api/v1/docs", 200),
        public("/", 200),
        public("/api/v1/no-such-route", 404),
        read("/api/v1/scene"),
        read("/api/v1/arm.urdf"),
        read("/api/v1/jobs"),
        read("/api/v1/jobs/{W1}"),
        read("/api/v1/model"),
        read("/api/v1/model/versions"),
        read("/api/v1/model/holes?rows=1..3"),
        read("/api/v1/model/holes/{HOLE}"),
        read("/api/v1/audit"),
        read("/api/v1/audit/export?format=csv"),
        read("/api/v1/lease"),
        read("/api/v1/estop"),
        read("/api/v1/calibrations"),
        // The event stream never ends; an unknown type is refused after authentication.
        command(
            "GET",
            "/api/v1/events?types=teleport",
            None,
            [400; 4],
            [400; 4],
        ),
        read("/api/v1/calibrations/{CAL}"),
        read("/api/v1/recordings"),
        read("/api/v1/recordings/{REC}"),
        read("/api/v1/recordings/{REC}/file"),
        // This run's own recording is still being written: no replay of it yet (409), for
        // every role that may watch.
        command(
            "POST",
            "/api/v1/recordings/{REC}/replay",
            None,
            [409; 4],
            [409; 4],
        ),
        // Replay sessions: no session named `{id}` (not a number): 400 for every role.
        command("GET", "/api/v1/replays/{id}", None, [400; 4], [400; 4]),
        command(
            "POST",
            "/api/v1/replays/{id}",
            Some(r#"{"action":"play"}"#),
            [400; 4],
            [400; 4],
        ),
        command("DELETE", "/api/v1/replays/{id}", None, [400; 4], [400; 4]),
        public("/api/v1/replays/{id}/stream", 400),
        // `tubedock replay`'s session: a live server has none (404 for every role).
        command("GET", "/api/v1/replay", None, [404; 4], [404; 4]),
        command(
            "POST",
            "/api/v1/replay",
            Some(r#"{"action":"play"}"#),
            [404; 4],
            [404; 4],
        ),
        command(
            "POST",
            "/api/v1/calibrations/{CAL}/activate",
            None,
            [403, 403, 403, 200],
            [403, 403, 403, 200],
        ),
        command(
            "POST",
            "/api/v1/jobs/{W1}/answer",
            Some(r#"{"accept":true}"#),
            [403, 403, 409, 409],
            [403, 403, 409, 409],
        ),
        command(
            "POST",
            "/api/v1/lease",
            Some("{}"),
            [403, 403, 200, 200],
            [403, 403, 409, 409],
        ),
        command(
            "DELETE",
            "/api/v1/lease",
            None,
            [403, 403, 200, 200],
            [403, 403, 409, 409],
        ),
        command(
            "POST",
            "/api/v1/estop",
            None,
            [403, 403, 200, 200],
            [403, 403, 200, 200],
        ),
        command(
            "DELETE",
            "/api/v1/estop",
            None,
            [403, 403, 200, 200],
            [403, 403, 409, 409],
        ),
        command(
            "POST",
            "/api/v1/jobs/{W1}/accept",
            None,
            [403, 403, 200, 200],
            [403, 403, 409, 409],
        ),
        command(
            "POST",
            "/api/v1/jobs/{W2}/cancel",
            None,
            [403, 200, 200, 200],
            [403, 200, 200, 200],
        ),
        command(
            "POST",
            "/api/v1/jobs/{W2}/cancel",
            None,
            [403, 409, 409, 409],
            [403, 409, 409, 409],
        ),
        command(
            "POST",
            "/api/v1/jobs",
            Some(MOVE),
            [403, 202, 202, 202],
            [403, 202, 409, 409],
        ),
    ]
}

/// What must not change when a call is refused.
#[derive(Debug, PartialEq)]
struct Snapshot {
    jobs: Vec<(i64, String)>,
    events: i64,
    lease: Value,
    estop: Value,
}

struct Fixture {
    server: RunningServer,
    admin: String,
    tokens: std::collections::HashMap<&'static str, String>,
    revoked: String,
    w1: i64,
    w2: i64,
    hole: String,
    calibration: i64,
    recording: i64,
}

async fn get_json(addr: SocketAddr, path: &str, token: &str) -> Value {
    let (status, body) = common::http_auth(addr, "GET", path, None, token).await;
    assert_eq!(status, 200, "{path}: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn snapshot(f: &Fixture) -> Snapshot {
    let (jobs, events) = f
        .server
        .store
        .with_conn(|c| {
            let mut stmt = c.prepare("SELECT id, state FROM jobs ORDER BY id")?;
            let jobs = stmt
                .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<Result<Vec<_>, _>>()?;
            let events = c.query_row("SELECT count(*) FROM job_events", [], |r| r.get(0))?;
            Ok((jobs, events))
        })
        .unwrap();
    Snapshot {
        jobs,
        events,
        lease: get_json(f.server.addr, "/api/v1/lease", &f.admin).await["holder"]["name"].clone(),
        estop: get_json(f.server.addr, "/api/v1/estop", &f.admin).await,
    }
}

/// Audit entries after `after_id`, as (actor, role, action, outcome).
fn audit_since(f: &Fixture, after_id: i64) -> Vec<(String, Option<String>, String, String)> {
    f.server
        .store
        .with_conn(|c| {
            let mut stmt = c.prepare(
                "SELECT actor, role, action, outcome FROM audit_log WHERE id > ?1 ORDER BY id",
            )?;
            let rows = stmt
                .query_map([after_id], |r| {
                    Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))
                })?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
        .unwrap()
}

fn last_audit_id(f: &Fixture) -> i64 {
    f.server
        .store
        .with_conn(tubedock::store::audit::last_id)
        .unwrap()
}

async fn fixture(dir: &tempfile::TempDir, lease_held: bool) -> Fixture {
    let config = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario: None,
        seed: 1,
        sim_speed: 50.0,
        lease_timeout_s: 600.0,
        scheduler_needs_acceptance: true,
        record: Default::default(),
        // Every refusal of the matrix is checked for its own audit row.
        audit_refusals_per_source: 100_000,
        rate_limit_anonymous_per_s: 100_000.0,
        rate_limit_token_per_s: 100_000.0,
        ..ServeConfig::default()
    };
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let admin = server.initial_admin_token.clone().unwrap();
    let mut tokens_by_name = std::collections::HashMap::new();
    let (revoked, other) = server
        .store
        .with_conn(|c| {
            for who in EVERYONE {
                if let Some((name, role)) = who.token_name() {
                    tokens_by_name.insert(name, tokens::create(c, name, role).unwrap());
                }
            }
            let revoked = tokens::create(c, "m-gone", Role::Admin).unwrap();
            tokens::revoke(c, "m-gone").unwrap();
            let other = tokens::create(c, "m-other", Role::Operator).unwrap();
            Ok((revoked, other))
        })
        .unwrap();
    let addr = server.addr;
    // Two scheduler jobs waiting for acceptance.
    let planner = &tokens_by_name["m-scheduler"];
    let mut waiting = Vec::new();
    for _ in 0..2 {
        let (status, body) =
            common::http_auth(addr, "POST", "/api/v1/jobs", Some(MOVE), planner).await;
        assert_eq!(status, 202, "{body}");
        let v: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["state"], "waiting_for_operator");
        waiting.push(v["id"].as_i64().unwrap());
    }
    if lease_held {
        let (status, body) = common::http_auth(addr, "POST", "/api/v1/lease", None, &other).await;
        assert_eq!(status, 200, "{body}");
    }
    let holes = get_json(addr, "/api/v1/model/holes?limit=1", &admin).await;
    let h = &holes["holes"][0];
    let hole = format!("{}/{}", h["row"], h["col"]);
    // A stored calibration (as the calibrate job stores one) and this run's recording.
    let camera = tubedock::docking::procedure::CameraCalibration::nominal(
        &tubedock::engine::geometry::Scenario::mockup(),
    );
    let params = serde_json::json!({"intrinsics": camera.intrinsics,
        "flange_from_camera": tubedock::docking::procedure::iso_json(&camera.flange_from_camera)});
    let (calibration, recording) = server
        .store
        .with_conn(|c| {
            let empty = serde_json::json!({});
            let id = tubedock::store::calibrations::insert_active(
                c,
                &tubedock::store::calibrations::NewCalibration {
                    params: &params,
                    covariance: None,
                    residuals: &empty,
                    points: &empty,
                    images: &empty,
                    created_by: "fixture",
                    accepted_by: "fixture",
                },
            )?;
            let rec: i64 = c.query_row("SELECT min(id) FROM recordings", [], |r| r.get(0))?;
            Ok((id, rec))
        })
        .unwrap();
    Fixture {
        server,
        admin,
        tokens: tokens_by_name,
        revoked,
        w1: waiting[0],
        w2: waiting[1],
        hole,
        calibration,
        recording,
    }
}

/// Waits until no job is queued or running, so a snapshot is not taken mid-run.
async fn settle(f: &Fixture) {
    for _ in 0..400 {
        let busy: i64 = f
            .server
            .store
            .with_conn(|c| {
                Ok(c.query_row(
                    "SELECT count(*) FROM jobs WHERE state IN ('queued', 'running')",
                    [],
                    |r| r.get(0),
                )?)
            })
            .unwrap();
        if busy == 0 {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(25)).await;
    }
    panic!("jobs did not settle");
}

async fn run_matrix(lease_held: bool) {
    let mut failures = Vec::new();
    for who in EVERYONE {
        let dir = tempfile::tempdir().unwrap();
        let f = fixture(&dir, lease_held).await;
        let token: Option<String> = match who {
            Who::NoToken => None,
            Who::Revoked => Some(f.revoked.clone()),
            Who::Garbage => Some("tdk_0123456789abcdef-not-a-token".into()),
            _ => Some(f.tokens[who.token_name().unwrap().0].clone()),
        };
        for route in routes() {
            let path = route
                .path
                .replace("{W1}", &f.w1.to_string())
                .replace("{W2}", &f.w2.to_string())
                .replace("{HOLE}", &f.hole)
                .replace("{CAL}", &f.calibration.to_string())
                .replace("{REC}", &f.recording.to_string());
            let expected = match (who.role_index(), route.public) {
                (_, true) => route.free[0],
                (None, false) => 401,
                (Some(i), false) => {
                    if lease_held {
                        route.held[i]
                    } else {
                        route.free[i]
                    }
                }
            };
            settle(&f).await;
            let before = snapshot(&f).await;
            let audit_before = last_audit_id(&f);
            let (status, body) = common::request_with(
                f.server.addr,
                route.method,
                &path,
                route.body,
                token.as_deref(),
                &[],
            )
            .await;
            let cell = format!(
                "{who:?} {} {path} (lease {})",
                route.method,
                if lease_held { "held" } else { "free" }
            );
            if status != expected {
                failures.push(format!("{cell}: expected {expected}, got {status}: {body}"));
                continue;
            }
            let mut added = audit_since(&f, audit_before);
            // The e-stop answers before its audit row is written (its stop path waits on
            // nothing); the row follows within moments.
            if route.method == "POST" && path == "/api/v1/estop" && status < 400 {
                for _ in 0..100 {
                    if !added.is_empty() {
                        break;
                    }
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                    added = audit_since(&f, audit_before);
                }
            }
            if status >= 400 {
                settle(&f).await;
                let after = snapshot(&f).await;
                if after != before {
                    failures.push(format!(
                        "{cell}: refused but changed {before:?} -> {after:?}"
                    ));
                }
                if route.public {
                    continue; // a 404 is no refusal of a call
                }
                let v: Value = serde_json::from_str(&body).unwrap_or(Value::Null);
                if !v["error"]["code"].is_string() || !v["error"]["message"].is_string() {
                    failures.push(format!("{cell}: not in the error shape: {body}"));
                }
                let (actor, role) = match who.token_name() {
                    Some((name, role)) => (name.to_string(), Some(role.as_str().to_string())),
                    None => ("anonymous".to_string(), None),
                };
                let ok = added.len() == 1
                    && added[0].0 == actor
                    && added[0].1 == role
                    && added[0].3.starts_with(&status.to_string());
                if !ok {
                    failures.push(format!(
                        "{cell}: expected one audit entry for the refusal, got {added:?}"
                    ));
                }
            } else if route.method != "GET" {
                let (name, role) = who.token_name().unwrap();
                let audited = added.iter().any(|(actor, r, _, outcome)| {
                    actor == name && r.as_deref() == Some(role.as_str()) && outcome == "ok"
                });
                if !audited {
                    failures.push(format!("{cell}: accepted but not audited: {added:?}"));
                }
            } else if !added.is_empty() {
                failures.push(format!("{cell}: a read wrote to the audit log: {added:?}"));
            }
        }
        // The stream takes the same tokens.
        let streamed = stream_answer(f.server.addr, token.as_deref()).await;
        let expected = if who.role_index().is_some() {
            "snapshot"
        } else {
            "4401"
        };
        if streamed != expected {
            failures.push(format!(
                "{who:?} stream: expected {expected}, got {streamed}"
            ));
        }
        f.server.shutdown().await.unwrap();
    }
    assert!(
        failures.is_empty(),
        "{} cells wrong:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// `snapshot` when the stream accepted the token, `4401` when it closed with that code.
async fn stream_answer(addr: SocketAddr, token: Option<&str>) -> String {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/api/v1/stream"))
        .await
        .unwrap();
    // Without a token, a first message that is not `auth` at all.
    let hello = match token {
        Some(t) => serde_json::to_string(&tubedock::protocol::ClientMessage::Auth {
            token: t.to_string(),
        })
        .unwrap(),
        None => "hello".to_string(),
    };
    ws.send(Message::Text(hello.into())).await.unwrap();
    loop {
        let next = tokio::time::timeout(std::time::Duration::from_secs(10), ws.next())
            .await
            .expect("an answer within 10 s");
        match next {
            Some(Ok(Message::Text(t))) => {
                let v: Value = serde_json::from_str(&t).unwrap();
                if v["type"] == "snapshot" {
                    return "snapshot".into();
                }
            }
            Some(Ok(Message::Close(Some(frame)))) => return u16::from(frame.code).to_string(),
            Some(Ok(_)) => {}
            other => return format!("{other:?}"),
        }
    }
}

#[tokio::test]
async fn every_route_for_every_caller_with_the_lease_free() {
    run_matrix(false).await;
}

#[tokio::test]
async fn every_route_for_every_caller_with_the_lease_held_by_another_operator() {
    run_matrix(true).await;
}

/// The matrix covers every operation of the OpenAPI document (the stream, a WebSocket, is
/// checked by `stream_answer` instead), and names no route the document lacks.
#[test]
fn the_matrix_covers_every_documented_route() {
    let doc = serde_json::to_value(tubedock::api::openapi::document()).unwrap();
    let mut documented = std::collections::BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            if path != "/api/v1/stream" {
                documented.insert(format!("{} {path}", method.to_uppercase()));
            }
        }
    }
    let in_matrix: std::collections::BTreeSet<String> = routes()
        .iter()
        .filter(|r| r.path.starts_with("/api/v1/") && r.path != "/api/v1/no-such-route")
        .map(|r| {
            let path = r.path.split('?').next().unwrap();
            let path = path
                .replace("{W1}", "{id}")
                .replace("{W2}", "{id}")
                .replace("{HOLE}", "{row}/{col}")
                .replace("{CAL}", "{id}")
                .replace("{REC}", "{id}");
            format!("{} {path}", r.method)
        })
        .collect();
    assert_eq!(in_matrix, documented);
}
