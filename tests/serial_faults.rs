//! A server on serial hardware (`[hardware]` serial: the serial and camera drivers) against the
//! emulated cell on pseudo-terminals (`sim::emulator::cell`, as `tubedock emulate cell` runs it),
//! each device fault injected while a `move` job has the arm moving: the job fails at once
//! with the fault's reason, the arm is stopped within the controller's watchdog time, the
//! e-stop latches and the fault is audited, the server goes on serving, and the driver
//! reconnects by itself when the device is well again (a job never resumes by itself: a new one
//! is needed, after the e-stop is reset).

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::Value;
use tubedock::drivers::sim::{SimCell, SimClock};
use tubedock::sim::emulator::cell::{EmulateOptions, EmulatedCell};
use tubedock::sim::emulator::faults::FaultPlan;
use tubedock::sim::world::TrueWorld;

fn sim(speed: f64) -> Arc<SimCell> {
    let c = tubedock::setup::load_cell(None).unwrap();
    let w = TrueWorld::draw(c.scenario.clone(), &c.truth, &c.arm, 1, None).unwrap();
    SimCell::new(w, c.scenario.arm.home_rad, SimClock::RealTime { speed }).unwrap()
}

async fn emulate(sim: &Arc<SimCell>, links: &std::path::Path, camera: bool) -> EmulatedCell {
    EmulatedCell::start(
        sim,
        EmulateOptions {
            arm: true,
            triad: true,
            camera,
            link_dir: Some(links.to_path_buf()),
            ..EmulateOptions::default()
        },
    )
    .await
    .unwrap()
}

async fn get(addr: std::net::SocketAddr, token: &str, path: &str) -> Value {
    let (status, body) = common::http_auth(addr, "GET", path, None, token).await;
    assert_eq!(status, 200, "{path}: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn wait_link(addr: std::net::SocketAddr, token: &str, device: &str, up: bool) -> Value {
    let want = if up { "up" } else { "down" };
    let mut h = Value::Null;
    for _ in 0..200 {
        h = get(addr, token, "/api/v1/health").await;
        if h["devices"][device]["link"] == want {
            return h;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!(
        "the {device}'s link did not go {want} in 10 s: {}",
        h["devices"]
    );
}

async fn wait_end(addr: std::net::SocketAddr, token: &str, id: i64) -> Value {
    for _ in 0..600 {
        let job = get(addr, token, &format!("/api/v1/jobs/{id}")).await;
        if !["queued", "running"].contains(&job["state"].as_str().unwrap()) {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not end in 30 s");
}

async fn submit_move(addr: std::net::SocketAddr, token: &str, deg: f64) -> i64 {
    let body = format!(r#"{{"kind":"move","params":{{"joints_deg":[{deg},-30,60,0,60,0]}}}}"#);
    let (status, resp) = common::http_auth(addr, "POST", "/api/v1/jobs", Some(&body), token).await;
    assert_eq!(status, 202, "{resp}");
    serde_json::from_str::<Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap()
}

/// Waits until the simulated arm moves (the job is under way on the wire).
async fn moving(sim: &Arc<SimCell>) {
    let arm = sim.hardware().arm;
    for _ in 0..400 {
        if arm.state().moving {
            return;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    panic!("the arm never started moving");
}

/// Watches the simulated arm from now: the task ends with how long after `from` it was at
/// rest.
fn watch_stop(sim: &Arc<SimCell>, from: Instant) -> tokio::task::JoinHandle<f64> {
    let arm = sim.hardware().arm;
    tokio::spawn(async move {
        let mut states = arm.subscribe();
        while arm.state().moving {
            tokio::time::timeout(Duration::from_secs(3), states.changed())
                .await
                .expect("the arm never stopped")
                .unwrap();
        }
        from.elapsed().as_secs_f64() * 1e3
    })
}

/// The watchdog (100 ms), three 50 Hz control steps, and room for a loaded machine.
const STOP_LIMIT_MS: f64 = 100.0 + 3.0 * 20.0 + 100.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_device_fault_fails_the_job_stops_the_arm_and_the_driver_reconnects() {
    // The drivers' and emulators' log, for a failure's story (RUST_LOG to see more).
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,tubedock::drivers=info".into()),
        )
        .with_test_writer()
        .try_init();
    let dir = tempfile::tempdir().unwrap();
    let links = dir.path().join("dev");
    let sim = sim(1.0);
    let mut emulator = emulate(&sim, &links, true).await;
    let camera_url = emulator.announcement.camera_url.clone().unwrap();
    let config = common::serial_config(dir.path(), &links, camera_url);
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let (addr, token) = (server.addr, server.initial_admin_token.clone().unwrap());
    let health = wait_link(addr, &token, "arm", true).await;
    assert_eq!(health["hardware"], "serial", "{health}");
    wait_link(addr, &token, "triad", true).await;

    // A good move first: the wire works.
    let id = submit_move(addr, &token, 30.0).await;
    let job = wait_end(addr, &token, id).await;
    assert_eq!(job["state"], "succeeded", "{job}");

    let cases: [(&str, &str, &str); 5] = [
        ("bad CRC", "crc-error-rate=1", "bad frame"),
        ("garbage", "garbage-rate=1", "not frames"),
        (
            "stops answering",
            "stall-ms=1500,stall-at-s=0",
            "sent nothing",
        ),
        ("reports a fault", "fault-at-s=0", "fault 1"),
        ("cable pulled", "drop-after-s=0", "EOF"),
    ];
    for (name, plan, says) in cases {
        // Back and forth between two poses 60° apart, whichever is farther from where the
        // last fault stopped the arm: a sweep of joint 1 of at least 30°.
        let here = sim.physical_joints()[0].to_degrees();
        let target: f64 = if here < 30.0 { 60.0 } else { 0.0 };
        let id = submit_move(addr, &token, target).await;
        moving(&sim).await;
        let injected = Instant::now();
        let stop = watch_stop(&sim, injected);
        emulator.set_arm_faults(plan.parse::<FaultPlan>().unwrap());
        let job = wait_end(addr, &token, id).await;
        let failed_ms = injected.elapsed().as_secs_f64() * 1e3;
        let stop_ms = stop.await.unwrap();
        assert_eq!(job["state"], "failed", "{name}: {job}");
        let reason = job["reason"].as_str().unwrap().to_string();
        assert!(
            reason.contains(says),
            "{name}: the reason names the fault: {reason}"
        );
        assert!(
            stop_ms < STOP_LIMIT_MS,
            "{name}: the arm stopped {stop_ms:.0} ms after"
        );
        let short = (sim.physical_joints()[0] - target.to_radians())
            .abs()
            .to_degrees();
        assert!(
            short > 5.0,
            "{name}: the fault stopped the sweep ({short:.1}° short of it)"
        );
        eprintln!(
            "{name}: arm stopped {stop_ms:.0} ms after the fault, {short:.0}° short; job failed after {failed_ms:.0} ms: {reason}"
        );
        // Latched, audited, the server serving and the link shown down (or found again).
        let estop = get(addr, &token, "/api/v1/estop").await;
        assert_eq!(estop["latched"], true, "{name}: {estop}");
        // The audit row is queued, written when the database takes it (at once, here).
        let mut audited = false;
        let mut audit = Value::Null;
        for _ in 0..40 {
            audit = get(addr, &token, "/api/v1/audit?action=device.fault").await;
            let rows = audit["entries"].as_array().cloned().unwrap_or_default();
            if rows.iter().any(|r| r["details"]["running_job"] == id) {
                audited = true;
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(
            audited,
            "{name}: device.fault audited with the job: {audit}"
        );
        // The device is well again (a pulled cable: the emulator comes back on the same
        // links); the driver finds it by itself.
        if plan.starts_with("drop") {
            wait_link(addr, &token, "arm", false).await;
            drop(emulator);
            emulator = emulate(&sim, &links, false).await;
        } else {
            emulator.set_arm_faults(FaultPlan::default());
        }
        let found = Instant::now();
        wait_link(addr, &token, "arm", true).await;
        wait_link(addr, &token, "triad", true).await;
        eprintln!(
            "{name}: link up again {:.0} ms after the device was well",
            found.elapsed().as_secs_f64() * 1e3
        );
        // Nothing resumed by itself: the arm is where it stopped until a new job moves it.
        let (status, body) = common::http_auth(addr, "DELETE", "/api/v1/estop", None, &token).await;
        assert_eq!(status, 200, "{body}");
        let at = sim.physical_joints();
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(sim.physical_joints(), at, "{name}: nothing moved by itself");
    }
    // After all of it, a move runs again over the reconnected line.
    let id = submit_move(addr, &token, 30.0).await;
    let job = wait_end(addr, &token, id).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    server.shutdown().await.unwrap();
}
