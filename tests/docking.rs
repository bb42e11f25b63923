//! The docking procedures through the REST API, the job runner and the store, on the
//! simulator: calibrate (prompts answered over the API), then autodock end to end.

mod common;

use std::time::Duration;

use serde_json::Value;
use tubedock::config::ServeConfig;

/// A server on a fresh database; the lease outlives these REST-only tests' gaps.
fn config(dir: &tempfile::TempDir, sim_speed: f64) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario: None,
        seed: 1,
        sim_speed,
        lease_timeout_s: 600.0,
        scheduler_needs_acceptance: true,
        record: Default::default(),
        ..ServeConfig::default()
    }
}

async fn get_json(addr: std::net::SocketAddr, token: &str, path: &str) -> Value {
    let (status, body) = common::http_auth(addr, "GET", path, None, token).await;
    assert_eq!(status, 200, "{path}: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn submit(addr: std::net::SocketAddr, token: &str, body: &str) -> i64 {
    let (status, resp) = common::http_auth(addr, "POST", "/api/v1/jobs", Some(body), token).await;
    assert_eq!(status, 202, "{resp}");
    serde_json::from_str::<Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap()
}

/// Waits until the job is in one of `states` (300 s at most: a hang guard; debug builds are
/// slow, and calibrate renders 30 views).
async fn wait_state(addr: std::net::SocketAddr, token: &str, id: i64, states: &[&str]) -> Value {
    for _ in 0..3000 {
        let job = get_json(addr, token, &format!("/api/v1/jobs/{id}")).await;
        if states.contains(&job["state"].as_str().unwrap()) {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("job {id} did not reach {states:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_with_prompts_then_autodock_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let config = config(&dir, 500.0);
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let (addr, token) = (server.addr, server.initial_admin_token.clone().unwrap());

    // Calibrate: the job stops at each prompt until the operator answers.
    let cal = submit(addr, &token, r#"{"kind":"calibrate"}"#).await;
    for answered in 1..=2 {
        let job = wait_state(addr, &token, cal, &["waiting_for_operator", "failed"]).await;
        assert_eq!(job["state"], "waiting_for_operator", "{job}");
        let (status, body) = common::http_auth(
            addr,
            "POST",
            &format!("/api/v1/jobs/{cal}/answer"),
            Some(r#"{"accept":true}"#),
            &token,
        )
        .await;
        assert_eq!(status, 200, "{body}");
        // The job took the answer when its log says so (it may be at the next prompt by then).
        let mut taken = false;
        for _ in 0..600 {
            let job = get_json(addr, &token, &format!("/api/v1/jobs/{cal}")).await;
            let n = job["events"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|e| e["message"] == "operator accepted the prompt")
                .count();
            if n >= answered {
                taken = true;
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(taken, "answer {answered} was not taken");
    }
    let job = wait_state(addr, &token, cal, &["succeeded", "failed"]).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    // No prompt is open any more.
    let (status, _) = common::http_auth(
        addr,
        "POST",
        &format!("/api/v1/jobs/{cal}/answer"),
        Some(r#"{"accept":true}"#),
        &token,
    )
    .await;
    assert_eq!(status, 409);
    let cals = get_json(addr, &token, "/api/v1/calibrations").await;
    let items = cals["items"].as_array().unwrap();
    assert_eq!(items.len(), 1, "{cals}");
    assert_eq!(items[0]["active"], true);
    let cal_id = items[0]["id"].as_i64().unwrap();
    let full = get_json(addr, &token, &format!("/api/v1/calibrations/{cal_id}")).await;
    assert!(
        full["residuals"]["views"].as_array().unwrap().len() >= 3,
        "{full}"
    );
    assert!(full["params"]["intrinsics"]["f_mm"].as_f64().unwrap() > 7.0);
    // Who ran it and who accepted it: in the row and in the audit log.
    assert_eq!(full["created_by"], "admin", "{full}");
    assert_eq!(full["accepted_by"], "admin", "{full}");
    let audit = get_json(addr, &token, "/api/v1/audit?action=calibration.activate").await;
    let entries = audit["entries"]
        .as_array()
        .or(audit["items"].as_array())
        .unwrap();
    assert_eq!(entries.len(), 1, "{audit}");
    assert_eq!(entries[0]["actor"], "admin", "{audit}");
    let answers = get_json(addr, &token, "/api/v1/audit?action=job.answer").await;
    let answers = answers["entries"]
        .as_array()
        .or(answers["items"].as_array())
        .unwrap();
    // Two answers taken, and the late one refused (409), each audited.
    let ok = answers.iter().filter(|e| e["outcome"] == "ok").count();
    assert_eq!((ok, answers.len()), (2, 3), "{answers:?}");

    // Autodock with the scenario's default site, using that calibration.
    let v0 = get_json(addr, &token, "/api/v1/model").await["version"]
        .as_u64()
        .unwrap();
    let dock = submit(addr, &token, r#"{"kind":"autodock"}"#).await;
    let job = wait_state(addr, &token, dock, &["succeeded", "failed", "cancelled"]).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["calibration_id"].as_i64(), Some(cal_id), "{job}");
    let phases: Vec<&str> = job["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    for p in ["ranging", "vision", "insertion"] {
        assert!(phases.contains(&p), "{p} missing in {phases:?}");
    }
    // One plane version and one per image: the model moved on and was stored.
    let v1 = get_json(addr, &token, "/api/v1/model").await["version"]
        .as_u64()
        .unwrap();
    assert!(v1 >= v0 + 5, "{v0} -> {v1}");
    let versions = get_json(addr, &token, "/api/v1/model/versions").await;
    assert!(versions.to_string().contains("plane"), "{versions}");

    // Undock retracts; the arm ends below where it docked.
    let undock = submit(addr, &token, r#"{"kind":"undock"}"#).await;
    let job = wait_state(addr, &token, undock, &["succeeded", "failed"]).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn docking_params_are_checked_at_submission() {
    let dir = tempfile::tempdir().unwrap();
    let config = config(&dir, 50.0);
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let (addr, token) = (server.addr, server.initial_admin_token.clone().unwrap());
    for (body, needle) in [
        (
            r#"{"kind":"autodock","params":{"site":[[8,45],[8,49],[12,45]]}}"#,
            "needs 4 holes",
        ),
        (
            r#"{"kind":"autodock","params":{"site":[[8,45],[8,49],[12,45],[900,49]]}}"#,
            "not on the sheet",
        ),
        (
            r#"{"kind":"dock","params":{"site":[[8,45],[8,48],[12,45],[12,49]]}}"#,
            "pegs' pattern",
        ),
        (r#"{"kind":"undock","params":{"depth":3}}"#, "unknown field"),
        (
            r#"{"kind":"calibrate","params":{"auto_accept":"yes"}}"#,
            "params",
        ),
    ] {
        let (status, resp) =
            common::http_auth(addr, "POST", "/api/v1/jobs", Some(body), &token).await;
        assert_eq!(status, 422, "{body}: {resp}");
        assert!(resp.contains(needle), "{body}: {resp}");
    }
    let jobs = get_json(addr, &token, "/api/v1/jobs").await;
    assert_eq!(jobs["jobs"].as_array().map(|a| a.len()), Some(0), "{jobs}");
    server.shutdown().await.unwrap();
}
