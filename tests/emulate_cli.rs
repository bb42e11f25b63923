//! `tubedock emulate cell --pty --link DIR` as a process, and a server on `[hardware]` serial
//! against it: the calibrate and autodock jobs succeed through the serial and camera drivers,
//! as they do on the simulator in process. Bad options are refused with one clear line.

mod common;

use std::io::BufRead;
use std::time::Duration;

use serde_json::Value;

/// Kills the emulator when the test ends, however it ends.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn get(addr: std::net::SocketAddr, token: &str, path: &str) -> Value {
    let (status, body) = common::http_auth(addr, "GET", path, None, token).await;
    assert_eq!(status, 200, "{path}: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn run_job(addr: std::net::SocketAddr, token: &str, body: &str) -> Value {
    let (status, resp) = common::http_auth(addr, "POST", "/api/v1/jobs", Some(body), token).await;
    assert_eq!(status, 202, "{resp}");
    let id = serde_json::from_str::<Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap();
    // 300 s at most: a hang guard (debug builds render slowly).
    for _ in 0..3000 {
        let job = get(addr, token, &format!("/api/v1/jobs/{id}")).await;
        if !["queued", "running", "waiting_for_operator"].contains(&job["state"].as_str().unwrap())
        {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("job {id} did not end");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_and_autodock_succeed_over_the_wire_against_emulate_cell() {
    let dir = tempfile::tempdir().unwrap();
    let links = dir.path().join("dev");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tubedock"))
        .args([
            "emulate",
            "cell",
            "--pty",
            "--seed",
            "3",
            "--sim-speed",
            "50",
            "--link",
        ])
        .arg(&links)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let child = Child(child);
    let mut first = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut first)
        .unwrap();
    let announced: Value = serde_json::from_str(&first).unwrap_or_else(|e| panic!("{e}: {first}"));
    // The stable names, links to the current ptys.
    for device in ["arm", "triad"] {
        assert_eq!(
            announced[device],
            links.join(device).to_str().unwrap(),
            "{announced}"
        );
        let target = std::fs::read_link(links.join(device)).unwrap();
        assert!(target.starts_with("/dev/pts/"), "{}", target.display());
    }
    let camera_url = announced["camera_url"].as_str().unwrap().to_string();
    assert!(camera_url.starts_with("http://127.0.0.1:"), "{camera_url}");
    let config = common::serial_config(dir.path(), &links, camera_url);
    let server = tubedock::serve::start(&config, false).await.unwrap();
    let (addr, token) = (server.addr, server.initial_admin_token.clone().unwrap());
    let mut health = Value::Null;
    for _ in 0..100 {
        health = get(addr, &token, "/api/v1/health").await;
        if health["devices"]["arm"]["link"] == "up" && health["devices"]["triad"]["link"] == "up" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(health["status"], "ok", "{health}");
    assert_eq!(health["hardware"], "serial");
    let cal = run_job(
        addr,
        &token,
        r#"{"kind":"calibrate","params":{"auto_accept":true}}"#,
    )
    .await;
    assert_eq!(cal["state"], "succeeded", "{cal}");
    let dock = run_job(addr, &token, r#"{"kind":"autodock"}"#).await;
    assert_eq!(dock["state"], "succeeded", "{dock}");
    assert_eq!(
        dock["result"]["stats"]["images"].as_u64().map(|n| n > 0),
        Some(true),
        "{dock}"
    );
    // Every byte crossed cleanly.
    let health = get(addr, &token, "/api/v1/health").await;
    for device in ["arm", "triad", "camera"] {
        let errors = &health["devices"][device]["errors"];
        assert!(
            errors.get("crc").is_none() && errors.get("garbage").is_none(),
            "{device}: {errors}"
        );
    }
    server.shutdown().await.unwrap();
    drop(child);
}

#[test]
fn bad_emulate_options_are_refused_with_one_line() {
    for (args, says) in [
        (&["emulate", "arm"][..], "pass --pty"),
        (
            &["emulate", "cell", "--pty", "--fault", "garbage-rate=7"][..],
            "between 0 and 1",
        ),
        (
            &["emulate", "triad", "--pty", "--sim-speed", "0"][..],
            "--sim-speed",
        ),
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_tubedock"))
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
}
