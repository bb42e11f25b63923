//! Jobs through the REST API and the runner, on the simulator: a guarded move, a move whose
//! path crosses an obstacle (refused before any motion), e-stop mid-move, roles, idempotency,
//! and a server restart marking an unfinished job interrupted.

mod common;

use std::time::Duration;

use tubedock::config::ServeConfig;

fn config(
    dir: &tempfile::TempDir,
    scenario: Option<std::path::PathBuf>,
    sim_speed: f64,
) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario,
        seed: 1,
        sim_speed,
        record: Default::default(),
        lease_timeout_s: 10.0,
        scheduler_needs_acceptance: true,
        ..ServeConfig::default()
    }
}

/// Submits a job (expecting 202) and returns its id.
async fn submit(addr: std::net::SocketAddr, token: &str, body: &str) -> i64 {
    let (status, resp) = common::http_auth(addr, "POST", "/api/v1/jobs", Some(body), token).await;
    assert_eq!(status, 202, "{resp}");
    serde_json::from_str::<serde_json::Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap()
}

async fn wait_for_end(addr: std::net::SocketAddr, token: &str, id: i64) -> serde_json::Value {
    for _ in 0..600 {
        let (status, body) =
            common::http_auth(addr, "GET", &format!("/api/v1/jobs/{id}"), None, token).await;
        assert_eq!(status, 200, "{body}");
        let job: serde_json::Value = serde_json::from_str(&body).unwrap();
        if !["queued", "running"].contains(&job["state"].as_str().unwrap()) {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not end in 30 s");
}

async fn joints(addr: std::net::SocketAddr, token: &str) -> Vec<f64> {
    let (_, body) = common::http_auth(addr, "GET", "/api/v1/scene", None, token).await;
    let scene: serde_json::Value = serde_json::from_str(&body).unwrap();
    scene["arm"]["joints_rad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[tokio::test]
async fn a_guarded_move_runs_and_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, None, 50.0), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let body = r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#;
    let (status, resp) = common::request_with(
        server.addr,
        "POST",
        "/api/v1/jobs",
        Some(body),
        Some(&token),
        &[("Idempotency-Key", "abc-1")],
    )
    .await;
    assert_eq!(status, 202, "{resp}");
    let job: serde_json::Value = serde_json::from_str(&resp).unwrap();
    assert_eq!(job["state"], "queued");
    // A retry with the same key returns the same job.
    let (status2, resp2) = common::request_with(
        server.addr,
        "POST",
        "/api/v1/jobs",
        Some(body),
        Some(&token),
        &[("Idempotency-Key", "abc-1")],
    )
    .await;
    assert_eq!(status2, 202);
    let again: serde_json::Value = serde_json::from_str(&resp2).unwrap();
    assert_eq!(again["id"], job["id"]);

    let done = wait_for_end(server.addr, &token, job["id"].as_i64().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["model_version"], 1);
    let phases: Vec<&str> = done["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    assert_eq!(
        phases,
        vec!["start", "check", "motion", "finished"],
        "{done}"
    );
    assert!((joints(server.addr, &token).await[0] - 10f64.to_radians()).abs() < 1e-9);

    let (status, list) = common::http_auth(
        server.addr,
        "GET",
        "/api/v1/jobs?state=succeeded",
        None,
        &token,
    )
    .await;
    assert_eq!(status, 200);
    let list: serde_json::Value = serde_json::from_str(&list).unwrap();
    assert_eq!(
        list["jobs"].as_array().unwrap().len(),
        1,
        "one job despite the retry"
    );

    // Bad submissions are refused naming the field, and nothing is queued.
    for (bad, needle) in [
        (
            r#"{"kind":"move","params":{"joints_deg":[0,0,0,0,0,999]}}"#,
            "joint6",
        ),
        (
            r#"{"kind":"move","params":{"joints_deg":[0,0]}}"#,
            "6 values",
        ),
        (r#"{"kind":"teleport"}"#, "unknown job kind"),
        (
            r#"{"kind":"move","params":{"joints_deg":[0,0,0,0,0,0],"speed":3}}"#,
            "speed",
        ),
    ] {
        let (status, resp) =
            common::http_auth(server.addr, "POST", "/api/v1/jobs", Some(bad), &token).await;
        assert_eq!(status, 422, "{bad}: {resp}");
        assert!(resp.contains(needle), "{bad}: {resp}");
    }
    let (_, all) = common::http_auth(server.addr, "GET", "/api/v1/jobs", None, &token).await;
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&all).unwrap()["jobs"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_move_across_an_obstacle_is_refused_before_motion() {
    let dir = tempfile::tempdir().unwrap();
    // A wall in the way of a joint-1 sweep from the home pose.
    let scenario = dir.path().join("wall.toml");
    std::fs::write(
        &scenario,
        "[environment]\nobstacles = [{ name = \"scaffold\", center_mm = [300.0, 300.0, 600.0], half_extents_mm = [5.0, 200.0, 400.0], rpy_deg = [0.0, 0.0, 45.0] }]\n",
    )
    .unwrap();
    let server = tubedock::serve::start(&config(&dir, Some(scenario), 50.0), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let before = joints(server.addr, &token).await;
    let body = r#"{"kind":"move","params":{"joints_deg":[90,-30,60,0,60,0]}}"#;
    let id = submit(server.addr, &token, body).await;
    let done = wait_for_end(server.addr, &token, id).await;
    assert_eq!(done["state"], "failed");
    let reason = done["reason"].as_str().unwrap();
    assert!(
        reason.contains("scaffold") && reason.contains("did not move"),
        "{reason}"
    );
    assert_eq!(
        joints(server.addr, &token).await,
        before,
        "the arm never moved"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn e_stop_mid_move_stops_the_arm_and_fails_the_job() {
    let dir = tempfile::tempdir().unwrap();
    // Real time: a 60° sweep of joint 1 takes about 1.4 s (farther, the elbow meets the divider).
    let server = tubedock::serve::start(&config(&dir, None, 1.0), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let body = r#"{"kind":"move","params":{"joints_deg":[60,-30,60,0,60,0]}}"#;
    let id = submit(server.addr, &token, body).await;
    // Wait until it moves, then e-stop.
    for _ in 0..200 {
        if joints(server.addr, &token).await[0] > 0.05 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let (status, resp) =
        common::http_auth(server.addr, "POST", "/api/v1/estop", None, &token).await;
    assert_eq!(status, 200, "{resp}");
    let done = wait_for_end(server.addr, &token, id).await;
    assert_eq!(done["state"], "failed");
    assert!(
        done["reason"].as_str().unwrap().contains("e-stop"),
        "{done}"
    );
    let stopped = joints(server.addr, &token).await;
    assert!(
        stopped[0] > 0.05 && stopped[0] < 60f64.to_radians() - 0.05,
        "stopped part-way: {stopped:?}"
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(
        joints(server.addr, &token).await,
        stopped,
        "and stays stopped"
    );
    // While latched, motion is refused before it starts; after a reset it runs again.
    let id2 = submit(server.addr, &token, body).await;
    let refused = wait_for_end(server.addr, &token, id2).await;
    assert!(
        refused["reason"].as_str().unwrap().contains("latched"),
        "{refused}"
    );
    let (status, _) = common::http_auth(server.addr, "DELETE", "/api/v1/estop", None, &token).await;
    assert_eq!(status, 200);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn roles_and_tokens_gate_motion() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, None, 50.0), false)
        .await
        .unwrap();
    let viewer = server
        .store
        .with_conn(|c| {
            Ok(tubedock::store::tokens::create(
                c,
                "wall-screen",
                tubedock::store::tokens::Role::Viewer,
            )
            .unwrap())
        })
        .unwrap();
    let body = r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#;
    let (status, resp) = common::http(server.addr, "POST", "/api/v1/jobs", Some(body)).await;
    assert_eq!(status, 401, "{resp}");
    let (status, resp) =
        common::http_auth(server.addr, "POST", "/api/v1/jobs", Some(body), &viewer).await;
    assert_eq!(status, 403, "{resp}");
    assert!(
        resp.contains("wall-screen") && resp.contains("scheduler"),
        "{resp}"
    );
    let (status, _) = common::http_auth(server.addr, "POST", "/api/v1/estop", None, &viewer).await;
    assert_eq!(status, 403);
    let (status, resp) = common::http_auth(server.addr, "GET", "/api/v1/jobs", None, &viewer).await;
    assert_eq!(status, 200, "viewers read: {resp}");
    assert!(
        resp.contains("\"jobs\":[]"),
        "nothing was queued by the refused calls: {resp}"
    );
    let (status, _) = common::http_auth(server.addr, "GET", "/api/v1/jobs/99", None, &viewer).await;
    assert_eq!(status, 404);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_job_left_running_is_marked_interrupted_on_the_next_start() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir, None, 50.0);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    // As a killed server leaves it: a job marked running that nobody runs.
    let id = server
        .store
        .with_conn(|c| {
            let (job, _) = tubedock::store::jobs::insert(
                c,
                "move",
                &serde_json::json!({"joints_deg": [0, 0, 0, 0, 0, 0]}),
                "admin",
                None,
                None,
            )?;
            tubedock::store::jobs::start(c, job.id, 1)?;
            Ok(job.id)
        })
        .unwrap();
    server.shutdown().await.unwrap();
    let again = tubedock::serve::start(&cfg, false).await.unwrap();
    let job = again
        .store
        .with_conn(|c| tubedock::store::jobs::get(c, id))
        .unwrap()
        .unwrap();
    assert_eq!(job.state, tubedock::protocol::JobState::Interrupted);
    assert!(job.reason.unwrap().contains("not resumed"));
    again.shutdown().await.unwrap();
}

#[tokio::test]
async fn every_run_is_recorded_as_mcap_and_listed() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, None, 50.0), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let body = r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#;
    let id = submit(server.addr, &token, body).await;
    assert_eq!(
        wait_for_end(server.addr, &token, id).await["state"],
        "succeeded"
    );
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let store = tubedock::store::Store::open(store.path()).unwrap();
    let (path, size, sha, status): (String, i64, String, String) = store
        .with_conn(|c| {
            Ok(c.query_row(
                "SELECT path, size_bytes, sha256, status FROM recordings",
                [],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )?)
        })
        .unwrap();
    assert_eq!(status, "closed");
    let bytes = std::fs::read(dir.path().join("recordings").join(&path)).unwrap();
    assert_eq!(bytes.len() as i64, size);
    use sha2::Digest;
    let hex: String = sha2::Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(hex, sha);
    // Read it back: the job's events and the arm's joint states are there, per topic.
    let mut per_topic = std::collections::BTreeMap::<String, usize>::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *per_topic.entry(m.channel.topic.clone()).or_default() += 1;
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        // Hub messages on their type's topic; the Foxglove topics (/tf, /log, ...) beside them.
        if m.channel.topic.starts_with("/tubedock/") {
            assert_eq!(
                format!("/tubedock/{}", v["type"].as_str().unwrap()),
                m.channel.topic
            );
        }
    }
    assert!(
        per_topic.get("/tubedock/job_event").copied().unwrap_or(0) >= 4,
        "{per_topic:?}"
    );
    assert!(
        per_topic.get("/tubedock/joint_state").copied().unwrap_or(0) >= 5,
        "{per_topic:?}"
    );
    assert_eq!(
        per_topic.get("/tubedock/trajectory").copied(),
        Some(1),
        "{per_topic:?}"
    );
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a closed file has a summary");
    assert!(!summary.chunk_indexes.is_empty(), "chunked, with indexes");
}
