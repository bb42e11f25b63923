//! Degraded operation said aloud (finding 6): a job whose state cannot be written ends, is
//! reported, and is written when the database returns; the recorder retries into a new file
//! after a write error; low free space degrades the server and refuses motion.

use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;
use tubedock::config::ServeConfig;
use tubedock::docking::health::HealthConfig;
use tubedock::record::RecordConfig;
use tubedock::record::catalog::{self, ListQuery};
use tubedock::record::read::{ReadLimits, scan_file};
use tubedock::serve::RunningServer;
use tubedock::store::tokens::Role;

use crate::common::{self, call, token};

/// About 1.4 s of motion in real time.
const MOVE_LONG: &str = r#"{"kind":"move","params":{"joints_deg":[60,-30,60,0,60,0]}}"#;
const MOVE_HOME: &str = r#"{"kind":"move","params":{"joints_deg":[0,-30,60,0,60,0]}}"#;

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        lease_timeout_s: 600.0,
        // The machine's own free space must not decide these tests (but the one on it).
        health: HealthConfig {
            min_free_bytes: 0,
            ..HealthConfig::default()
        },
        ..ServeConfig::default()
    }
}

async fn health(addr: SocketAddr) -> Value {
    let (status, text) = common::http(addr, "GET", "/api/v1/health", None).await;
    assert_eq!(status, 200, "a degraded server still answers 200: {text}");
    serde_json::from_str(&text).unwrap()
}

fn has_reason(h: &Value, key: &str) -> bool {
    h["reasons"]
        .as_array()
        .is_some_and(|r| r.iter().any(|r| r["key"] == key))
}

/// Polls `f` every 50 ms until it is true; panics after `limit` naming `what`.
async fn wait_for<F, Fut>(limit: Duration, what: &str, mut f: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let start = Instant::now();
    while !f().await {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The job's state and its events' (phase, t_ms) as the database holds them.
fn stored(server: &RunningServer, id: i64) -> (String, Vec<(String, i64)>) {
    server
        .store
        .with_conn(|c| {
            let state: String =
                c.query_row("SELECT state FROM jobs WHERE id = ?1", [id], |r| r.get(0))?;
            let mut s =
                c.prepare("SELECT phase, t_ms FROM job_events WHERE job_id = ?1 ORDER BY id")?;
            let events = s
                .query_map([id], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<Result<Vec<_>, _>>()?;
            Ok((state, events))
        })
        .unwrap()
}

/// Makes the server's own database full: `max_page_count` at the current page count, then
/// the last page of `job_events` packed (rows of a filler job, smaller and smaller, until each
/// size is refused), so the next event cannot be inserted: SQLITE_FULL, as on a full disk.
fn fill_database(server: &RunningServer) {
    server
        .store
        .with_conn(|c| {
            c.execute(
                "INSERT INTO jobs (kind, state, params, submitted_by, created_ms)
                 VALUES ('move', 'failed', '{}', 'filler', 0)",
                [],
            )?;
            let filler = c.last_insert_rowid();
            let pages: i64 = c.query_row("PRAGMA page_count", [], |r| r.get(0))?;
            let max: i64 = c.query_row(&format!("PRAGMA max_page_count = {pages}"), [], |r| {
                r.get(0)
            })?;
            assert_eq!(max, pages);
            for size in [4000, 1000, 250, 60, 10, 1] {
                loop {
                    let r = c.execute(
                        "INSERT INTO job_events (job_id, t_ms, phase, message, data)
                         VALUES (?1, 0, 'filler', ?2, '{}')",
                        rusqlite::params![filler, "x".repeat(size)],
                    );
                    match r {
                        Ok(_) => {}
                        Err(e) if e.to_string().contains("full") => break,
                        Err(e) => panic!("filling the database: {e}"),
                    }
                }
            }
            Ok(())
        })
        .unwrap();
}

// Finding 6: "A failed database write leaves jobs running/queued until a restart, and the
// lease cannot be released meanwhile." The database made full (SQLITE_FULL) while a move
// runs: the job's end is kept in memory and published, so the job is not left running, the
// health says degraded, the lease can be released; when the database takes writes again the
// same events land in the same order with the times they happened.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_end_cannot_be_written_ends_and_is_written_when_the_database_returns() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let addr = server.addr;
    let op = token(&server, "op", Role::Operator);
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &op).await;
    assert_eq!(status, 202, "{job}");
    let id = job["id"].as_i64().unwrap();
    // Queued behind it: when its turn comes the run's record cannot be written, so the runner
    // must not start it.
    let (status, second) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_HOME), &op).await;
    assert_eq!(status, 202, "{second}");
    let second = second["id"].as_i64().unwrap();
    wait_for(Duration::from_secs(20), "the arm moving", || async {
        let (_, scene) = call(addr, "GET", "/api/v1/scene", None, &op).await;
        scene["arm"]["joints_rad"][0].as_f64().unwrap_or(0.0) > 0.05
    })
    .await;
    fill_database(&server);
    // The move ends; its `finished` cannot be written.
    wait_for(Duration::from_secs(20), "the job ending", || async {
        let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &op).await;
        job["state"] != "running" && job["state"] != "queued"
    })
    .await;
    let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &op).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let (state, _) = stored(&server, id);
    assert_eq!(state, "running", "the database really refused the write");
    let h = health(addr).await;
    assert_eq!(h["status"], "degraded", "{h}");
    assert!(has_reason(&h, "database"), "{h}");
    assert_eq!(h["motion_refused"], true, "{h}");
    // No new motion while the run's record cannot be written.
    let (status, refused) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &op).await;
    assert_eq!(status, 503, "{refused}");
    assert_eq!(refused["error"]["code"], "degraded", "{refused}");
    assert!(
        refused["error"]["message"]
            .as_str()
            .unwrap()
            .contains("database"),
        "{refused}"
    );
    wait_for(Duration::from_secs(20), "the second job ending", || async {
        let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{second}"), None, &op).await;
        job["state"] == "failed"
    })
    .await;
    let (_, job2) = call(addr, "GET", &format!("/api/v1/jobs/{second}"), None, &op).await;
    assert!(
        job2["reason"]
            .as_str()
            .unwrap()
            .starts_with("refused before any motion")
            && job2["reason"].as_str().unwrap().contains("database"),
        "{job2}"
    );
    let (_, scene) = call(addr, "GET", "/api/v1/scene", None, &op).await;
    let j1 = scene["arm"]["joints_rad"][0].as_f64().unwrap();
    assert!(
        (j1 - 60f64.to_radians()).abs() < 0.01,
        "the arm stayed where the first move left it: {j1}"
    );
    // The lease learnt both jobs ended.
    let (status, released) = call(addr, "DELETE", "/api/v1/lease", None, &op).await;
    assert_eq!(status, 200, "{released}");
    assert_eq!(released["released"], true, "{released}");
    // The database takes writes again.
    let raised_ms = tubedock::store::now_ms();
    server
        .store
        .with_conn(|c| {
            let _: i64 = c.query_row("PRAGMA max_page_count = 1073741823", [], |r| r.get(0))?;
            Ok(())
        })
        .unwrap();
    wait_for(
        Duration::from_secs(20),
        "the kept writes stored",
        || async { stored(&server, id).0 == "succeeded" },
    )
    .await;
    let (_, events) = stored(&server, id);
    let phases: Vec<&str> = events.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(
        phases,
        ["start", "check", "motion", "finished"],
        "{events:?}"
    );
    assert!(
        events.windows(2).all(|w| w[0].1 <= w[1].1) && events[3].1 <= raised_ms,
        "the times they happened, not the time they were written: {events:?}"
    );
    wait_for(Duration::from_secs(5), "health clear", || async {
        !has_reason(&health(addr).await, "database")
    })
    .await;
    let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &op).await;
    assert_eq!(job["events"].as_array().unwrap().len(), 4, "{job}");
    let (state, events) = stored(&server, second);
    assert_eq!(state, "failed");
    assert_eq!(
        events.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(),
        ["finished"]
    );
    server.shutdown().await.unwrap();
}

/// Every test marker (an `error` message with code `test_marker`) in `path`: its message.
fn markers(path: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let report = scan_file(path, ReadLimits::default(), &mut |m| {
        if m.channel.topic == "/tubedock/error" {
            let v: Value = serde_json::from_slice(m.data).unwrap();
            assert_eq!(v["error"]["code"], "test_marker");
            out.push(v["error"]["message"].as_str().unwrap().to_string());
        }
    });
    report.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    out
}

// Finding 6: "Recording stops for good after one write error (descriptors exhausted, folder
// read-only, disk full) while motion goes on and /health says ok." The recordings folder
// replaced by a regular file (so no file can be created, even as root) when the recorder
// rotates: health says `recording`, and once the folder is back recording resumes in a new
// file (and row) holding the messages published after.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_recorder_retries_into_a_new_file_after_a_write_error() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServeConfig {
        record: RecordConfig {
            max_file_s: 1,
            chunk_ms: 20,
            ..RecordConfig::default()
        },
        ..config(&dir)
    };
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let addr = server.addr;
    let rec = dir.path().join("recordings");
    let away = dir.path().join("recordings.away");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&rec).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700, "the recordings folder is owner-only");
        let file = std::fs::read_dir(&rec).unwrap().next().unwrap().unwrap();
        let mode = file.metadata().unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "a recording is owner-only");
    }
    server
        .hub
        .publish(tubedock::protocol::Event::error("test_marker", "before"));
    std::fs::rename(&rec, &away).unwrap();
    std::fs::write(&rec, b"not a folder").unwrap();
    wait_for(
        Duration::from_secs(10),
        "health naming recording",
        || async { has_reason(&health(addr).await, "recording") },
    )
    .await;
    let h = health(addr).await;
    assert_eq!(h["status"], "degraded", "{h}");
    server
        .hub
        .publish(tubedock::protocol::Event::error("test_marker", "during"));
    std::fs::remove_file(&rec).unwrap();
    std::fs::rename(&away, &rec).unwrap();
    wait_for(Duration::from_secs(15), "recording resumed", || async {
        !has_reason(&health(addr).await, "recording")
    })
    .await;
    server
        .hub
        .publish(tubedock::protocol::Event::error("test_marker", "after"));
    // Let the recorder take the marker before stopping it.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let store = tubedock::store::Store::open(store.path()).unwrap();
    let rows = store
        .with_conn(|c| {
            catalog::list(
                c,
                &ListQuery {
                    limit: 1000,
                    ..ListQuery::default()
                },
            )
        })
        .unwrap();
    let notes: Vec<String> = rows.iter().filter_map(|r| r.note.clone()).collect();
    assert!(
        notes.iter().any(|n| n.contains("could not be created")),
        "the file that ended says why: {notes:?}"
    );
    let resumed: Vec<_> = rows
        .iter()
        .filter(|r| {
            r.note
                .as_deref()
                .is_some_and(|n| n.contains("opened after a write error"))
        })
        .collect();
    assert_eq!(resumed.len(), 1, "{notes:?}");
    let mut seen = Vec::new();
    for row in &rows {
        let found = markers(&rec.join(&row.path));
        if found.contains(&"after".to_string()) {
            assert!(
                row.id >= resumed[0].id,
                "after in a file from before: {row:?}"
            );
        }
        seen.extend(found);
    }
    seen.sort();
    assert_eq!(seen, ["after", "before"], "{notes:?}");
}

// Finding 6 (and "Degraded, said aloud"): free space is not watched, so a nearly full disk
// goes unsaid until writes fail. A threshold above the disk's free space degrades the server
// (`disk`) and refuses a motion job 503 naming why; the e-stop still works; with
// `refuse_motion_when_degraded = false` the job is accepted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn free_space_below_the_threshold_degrades_and_refuses_motion() {
    let dir = tempfile::tempdir().unwrap();
    let low = HealthConfig {
        min_free_bytes: u64::MAX / 2,
        free_space_check_s: 0.1,
        refuse_motion_when_degraded: true,
    };
    let server = tubedock::serve::start(
        &ServeConfig {
            health: low,
            ..config(&dir)
        },
        false,
    )
    .await
    .unwrap();
    let addr = server.addr;
    let op = token(&server, "op", Role::Operator);
    wait_for(Duration::from_secs(10), "health naming disk", || async {
        has_reason(&health(addr).await, "disk")
    })
    .await;
    let h = health(addr).await;
    assert_eq!(h["status"], "degraded", "{h}");
    let disk = h["reasons"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["key"] == "disk")
        .unwrap();
    assert!(
        disk["message"].as_str().unwrap().contains("min_free_bytes") && disk["since_ms"].is_i64(),
        "{h}"
    );
    let (status, refused) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &op).await;
    assert_eq!(status, 503, "{refused}");
    assert_eq!(refused["error"]["code"], "degraded", "{refused}");
    assert!(
        refused["error"]["message"]
            .as_str()
            .unwrap()
            .contains("disk"),
        "{refused}"
    );
    let (status, jobs) = call(addr, "GET", "/api/v1/jobs", None, &op).await;
    assert_eq!((status, jobs["jobs"].as_array().unwrap().len()), (200, 0));
    let (status, body) = call(addr, "POST", "/api/v1/estop", None, &op).await;
    assert_eq!(status, 200, "the e-stop always works: {body}");
    server.shutdown().await.unwrap();

    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(
        &ServeConfig {
            health: HealthConfig {
                refuse_motion_when_degraded: false,
                ..low
            },
            ..config(&dir)
        },
        false,
    )
    .await
    .unwrap();
    let addr = server.addr;
    let op = token(&server, "op", Role::Operator);
    wait_for(Duration::from_secs(10), "health naming disk", || async {
        has_reason(&health(addr).await, "disk")
    })
    .await;
    assert_eq!(health(addr).await["motion_refused"], false);
    let (status, job) = call(addr, "POST", "/api/v1/jobs", Some(MOVE_LONG), &op).await;
    assert_eq!(status, 202, "{job}");
    server.shutdown().await.unwrap();
}

// Finding 6, mid-procedure: a step of a running autodock cannot be written (the database
// full): the job is stopped at once, the arm with it, the job fails saying why; when the
// database returns it holds exactly the events the hub carried, in the same order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_procedure_whose_step_cannot_be_written_stops_the_arm_and_is_reconciled() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let addr = server.addr;
    let op = token(&server, "op", Role::Operator);
    let mut hub = server.hub.subscribe();
    let (status, job) = call(
        addr,
        "POST",
        "/api/v1/jobs",
        Some(r#"{"kind":"autodock"}"#),
        &op,
    )
    .await;
    assert_eq!(status, 202, "{job}");
    let id = job["id"].as_i64().unwrap();
    wait_for(Duration::from_secs(30), "autodock under way", || async {
        stored(&server, id).1.len() >= 3
    })
    .await;
    fill_database(&server);
    wait_for(Duration::from_secs(30), "the job stopped", || async {
        let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &op).await;
        job["state"] == "failed"
    })
    .await;
    let (_, job) = call(addr, "GET", &format!("/api/v1/jobs/{id}"), None, &op).await;
    let reason = job["reason"].as_str().unwrap();
    assert!(reason.contains("could not be written"), "{job}");
    assert_eq!(
        stored(&server, id).0,
        "running",
        "the database really refused"
    );
    // The arm does not go on.
    let joints = || async {
        let (_, scene) = call(addr, "GET", "/api/v1/scene", None, &op).await;
        scene["arm"]["joints_rad"].clone()
    };
    let before = joints().await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(joints().await, before, "the arm stopped");
    assert!(has_reason(&health(addr).await, "database"));
    server
        .store
        .with_conn(|c| {
            let _: i64 = c.query_row("PRAGMA max_page_count = 1073741823", [], |r| r.get(0))?;
            Ok(())
        })
        .unwrap();
    wait_for(
        Duration::from_secs(20),
        "the kept writes stored",
        || async { stored(&server, id).0 == "failed" },
    )
    .await;
    let mut published = Vec::new();
    while let Ok(m) = hub.try_recv() {
        if let tubedock::protocol::Event::JobEvent(e) = &m.event
            && e.job_id == id
        {
            published.push((e.phase.clone(), e.message.clone()));
        }
    }
    let in_db: Vec<(String, String)> = server
        .store
        .with_conn(|c| {
            let mut s =
                c.prepare("SELECT phase, message FROM job_events WHERE job_id = ?1 ORDER BY id")?;
            let rows = s
                .query_map([id], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
        .unwrap();
    assert_eq!(in_db, published, "the same events in the same order");
    assert_eq!(in_db.last().unwrap().0, "finished");
    server.shutdown().await.unwrap();
}
