//! Recordings end to end: a run read back message for message against what the hub sent
//! (with the Foxglove frames, metadata and the catalogue row), the recordings API (list,
//! filters, download, refused paths), rotation by size and by time, a real `tubedock serve`
//! killed with SIGKILL and recovered on the next start, and damaged files refused cleanly by
//! `tubedock recording info`.

mod common;

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tubedock::config::ServeConfig;
use tubedock::record::RecordConfig;
use tubedock::record::catalog::{self, ListQuery, RecordingRow};
use tubedock::record::read::{ReadLimits, ScanReport, scan_file};

fn config(dir: &tempfile::TempDir, record: RecordConfig) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario: None,
        seed: 1,
        sim_speed: 50.0,
        lease_timeout_s: 600.0,
        scheduler_needs_acceptance: true,
        record,
        ..ServeConfig::default()
    }
}

/// Every message of a file: (topic, schema name, JSON).
fn read_all(path: &Path) -> (ScanReport, Vec<(String, String, Value)>) {
    let mut out = Vec::new();
    let report = scan_file(path, ReadLimits::default(), &mut |m| {
        out.push((
            m.channel.topic.clone(),
            m.channel.schema_name.clone(),
            serde_json::from_slice(m.data).expect("every message is JSON"),
        ))
    })
    .unwrap();
    (report, out)
}

fn rows(store: &tubedock::store::Store) -> Vec<RecordingRow> {
    let mut rows = store
        .with_conn(|c| {
            catalog::list(
                c,
                &ListQuery {
                    limit: 1000,
                    ..Default::default()
                },
            )
        })
        .unwrap();
    rows.reverse();
    rows
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

async fn submit_and_wait(addr: std::net::SocketAddr, token: &str, body: &str) -> Value {
    let (status, resp) = common::http_auth(addr, "POST", "/api/v1/jobs", Some(body), token).await;
    assert_eq!(status, 202, "{resp}");
    let id = serde_json::from_str::<Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap();
    // A hang guard, not a speed test: a debug-build calibrate (30 views, each rendered) takes
    // tens of seconds when the other tests share the cores.
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    while std::time::Instant::now() < deadline {
        let (_, body) =
            common::http_auth(addr, "GET", &format!("/api/v1/jobs/{id}"), None, token).await;
        let job: Value = serde_json::from_str(&body).unwrap();
        if !["queued", "running"].contains(&job["state"].as_str().unwrap()) {
            return job;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not end within 300 s");
}

#[tokio::test]
async fn a_run_is_read_back_message_for_message() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, RecordConfig::default()), false)
        .await
        .unwrap();
    let mut hub_rx = server.hub.subscribe();
    // Everything the hub sends, collected as it goes (an autodock sends more than the hub
    // buffers), until told to stop.
    let (stop_tx, mut stop_rx) = tokio::sync::oneshot::channel::<()>();
    let collector = tokio::spawn(async move {
        use tokio::sync::broadcast::error::{RecvError, TryRecvError};
        let mut got = Vec::new();
        loop {
            tokio::select! {
                m = hub_rx.recv() => match m {
                    Ok(m) => got.push(m.value()),
                    Err(RecvError::Closed) => return got,
                    Err(e) => panic!("the test fell behind the hub: {e}"),
                },
                _ = &mut stop_rx => loop {
                    match hub_rx.try_recv() {
                        Ok(m) => got.push(m.value()),
                        Err(TryRecvError::Empty | TryRecvError::Closed) => return got,
                        Err(e) => panic!("the test fell behind the hub: {e}"),
                    }
                },
            }
        }
    });
    let token = server.initial_admin_token.clone().unwrap();
    // The hub does not carry camera frames yet: publish two, as the camera task will.
    let typed = tubedock::protocol::Event::CameraFrame(tubedock::protocol::CameraFrame {
        png_base64: "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAAAAAA6fptVAAAACklEQVR4nGNgAAAAAgABSK+kcQAAAABJRU5ErkJggg=="
            .into(),
        width: 1,
        height: 1,
        circles: vec![tubedock::protocol::Circle {
            x: 0.0,
            y: 0.0,
            r: 1.0,
            status: "open".into(),
        }],
    });
    let frame = typed.value();
    server.hub.publish(typed.clone());
    // A calibration, then a whole autodock.
    let job = submit_and_wait(
        server.addr,
        &token,
        r#"{"kind":"calibrate","params":{"auto_accept":true}}"#,
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let calibrate_id = job["id"].as_i64().unwrap();
    let job = submit_and_wait(server.addr, &token, r#"{"kind":"autodock"}"#).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    server.hub.publish(typed);
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let _ = stop_tx.send(());
    // What the hub sent, per type, in order.
    let mut sent: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    for m in collector.await.unwrap() {
        sent.entry(format!("/tubedock/{}", m["type"].as_str().unwrap()))
            .or_default()
            .push(m);
    }
    for topic in [
        "/tubedock/model_update",
        "/tubedock/range_reading",
        "/tubedock/trajectory",
    ] {
        assert!(
            sent.contains_key(topic),
            "no {topic} sent during the autodock"
        );
    }
    let joint_states = sent["/tubedock/joint_state"].clone();
    assert!(joint_states.len() >= 5, "{}", joint_states.len());
    assert!(sent["/tubedock/job_event"].len() >= 4);

    let store = tubedock::store::Store::open(store.path()).unwrap();
    let rows = rows(&store);
    assert_eq!(rows.len(), 1);
    let row = &rows[0];
    assert_eq!(row.state, "closed");
    assert_eq!(row.jobs, vec![calibrate_id, job["id"].as_i64().unwrap()]);
    let path = dir.path().join("recordings").join(&row.path);
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(row.size_bytes, Some(bytes.len() as i64));
    assert_eq!(row.sha256.as_deref(), Some(sha256_hex(&bytes).as_str()));

    let (report, messages) = read_all(&path);
    report.ensure_complete().unwrap();
    assert_eq!(row.messages, Some(report.messages as i64));
    // Raw hub messages: per topic, the same count and the same content in the same order.
    let mut recorded: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    for (topic, schema, v) in &messages {
        if let Some(kind) = topic.strip_prefix("/tubedock/") {
            assert_eq!(schema, &format!("tubedock.{kind}"));
            recorded.entry(topic.clone()).or_default().push(v.clone());
        }
    }
    assert_eq!(
        recorded.keys().collect::<Vec<_>>(),
        sent.keys().collect::<Vec<_>>()
    );
    for (topic, values) in &sent {
        assert_eq!(values.len(), recorded[topic].len(), "{topic}");
        assert_eq!(values, &recorded[topic], "{topic}");
    }
    // Foxglove: per joint state, the arm's link chain (base_link→link1→…→flange), which
    // composes to the forward kinematics' base_from_flange; the fixed frames; one image per
    // camera frame; schemas as Foxglove names them.
    let cell = tubedock::setup::load_cell(None).unwrap();
    let moving: Vec<&Value> = messages
        .iter()
        .filter(|(t, _, v)| {
            t == "/tf"
                && v["parent_frame_id"] != "base"
                && v["child_frame_id"] != "plate"
                && v["child_frame_id"] != "camera"
        })
        .map(|(_, _, v)| v)
        .collect();
    assert_eq!(moving.len(), 7 * joint_states.len());
    let pose_of = |tf: &Value| {
        let (t, r) = (&tf["translation"], &tf["rotation"]);
        let f = |v: &Value| v.as_f64().unwrap();
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(f(&t["x"]), f(&t["y"]), f(&t["z"])),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                f(&r["w"]),
                f(&r["x"]),
                f(&r["y"]),
                f(&r["z"]),
            )),
        )
    };
    for (chain, js) in moving.chunks(7).zip(&joint_states) {
        let q: Vec<f64> = js["joints_rad"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let expected = cell.arm.forward(&q.try_into().unwrap());
        let mut frame = "base_link";
        let mut base_from = nalgebra::Isometry3::identity();
        for tf in chain {
            assert_eq!(tf["parent_frame_id"], frame, "{tf}");
            base_from *= pose_of(tf);
            frame = tf["child_frame_id"].as_str().unwrap();
        }
        assert_eq!(frame, "flange");
        assert!(
            (base_from.translation.vector - expected.translation.vector).norm() < 1e-9,
            "{base_from} vs {expected}"
        );
    }
    for child in ["base_link", "plate", "camera", "tubesheet"] {
        assert!(
            messages
                .iter()
                .any(|(t, _, v)| t == "/tf" && v["child_frame_id"] == child),
            "{child}"
        );
    }
    let images: Vec<&Value> = messages
        .iter()
        .filter(|(t, _, _)| t == "/camera/image")
        .map(|(_, _, v)| v)
        .collect();
    assert_eq!(images.len(), 2);
    assert_eq!(images[0]["data"], frame["png_base64"]);
    assert_eq!(images[0]["format"], "png");
    // The tubesheet as a 3-D scene: at the start of the file, then once per model update,
    // each with one cylinder per hole of that update, in the tubesheet frame.
    let scenes: Vec<&Value> = messages
        .iter()
        .filter(|(t, _, _)| t == "/scene")
        .map(|(_, _, v)| v)
        .collect();
    let updates = &sent["/tubedock/model_update"];
    assert_eq!(scenes.len(), 1 + updates.len());
    for (scene, update) in scenes[1..].iter().zip(updates) {
        let e = &scene["entities"][0];
        assert_eq!(e["frame_id"], "tubesheet");
        let holes = &update["scene_tubesheet"]["holes"];
        let cylinders = e["cylinders"].as_array().unwrap();
        assert_eq!(cylinders.len(), holes["x_m"].as_array().unwrap().len());
        assert_eq!(cylinders[0]["pose"]["position"]["x"], holes["x_m"][0]);
    }
    assert!(
        scenes[0]["entities"][0]["cylinders"]
            .as_array()
            .unwrap()
            .len()
            > 1000
    );
    let names = report.schema_names();
    for name in [
        "foxglove.SceneUpdate",
        "foxglove.CompressedImage",
        "foxglove.FrameTransform",
        "tubedock.joint_state",
    ] {
        assert!(names.contains(&name.to_string()), "{names:?}");
    }
    // The arm model; the camera active as the file opened (nominal), then the one the
    // calibrate activated (see every_file_names_the_active_calibration_and_carries_it).
    let calibration_id = job_result_calibration(&store, calibrate_id);
    assert_eq!(
        report.attachments,
        vec![
            "arm.urdf".to_string(),
            "calibration-nominal.json".to_string(),
            format!("calibration-{calibration_id}.json")
        ]
    );
    let (meta_name, meta) = &report.metadata[0];
    assert_eq!(meta_name, "tubedock");
    assert_eq!(meta["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(meta["scenario"], "builtin:mockup");
    assert_eq!(meta["model_version"], "1");
    assert_eq!(meta["calibration_id"], "null");
    // The mcap crate's own reader agrees: a summary with chunk indexes, and the same count.
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert!(!summary.chunk_indexes.is_empty());
    assert_eq!(
        summary.stats.unwrap().message_count,
        report.messages,
        "statistics"
    );
}

/// The calibration id a calibrate job's result names.
fn job_result_calibration(store: &tubedock::store::Store, job_id: i64) -> i64 {
    let job = store
        .with_conn(|c| tubedock::store::jobs::get(c, job_id))
        .unwrap()
        .expect("the calibrate job is stored");
    job.result.as_ref().expect("a result")["calibration_id"]
        .as_i64()
        .expect("the result names the calibration")
}

/// A closed file's attachments (from its summary's attachment indexes): name → JSON for the
/// JSON ones, with their log times.
fn json_attachments(bytes: &[u8]) -> Vec<(String, u64, Value)> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("a summary");
    summary
        .attachment_indexes
        .iter()
        .map(|i| mcap::read::attachment(bytes, i).unwrap())
        .filter(|a| a.media_type == "application/json")
        .map(|a| {
            let v = serde_json::from_slice(&a.data).expect("a JSON attachment");
            (a.name.clone(), a.log_time, v)
        })
        .collect()
}

#[tokio::test]
async fn every_file_names_the_active_calibration_and_carries_it() {
    // Run 1 starts on the nominal camera and activates a calibration mid-run; run 2, on the
    // same database, starts with that calibration active.
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, RecordConfig::default()), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let job = submit_and_wait(
        server.addr,
        &token,
        r#"{"kind":"calibrate","params":{"auto_accept":true}}"#,
    )
    .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let id = job["result"]["calibration_id"].as_i64().expect("{job}");
    // The recorder looks for a new calibration on its timer (every 250 ms by default).
    tokio::time::sleep(Duration::from_millis(600)).await;
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let second = tubedock::serve::start(&config(&dir, RecordConfig::default()), false)
        .await
        .unwrap();
    let (status, scene) =
        common::http_auth(second.addr, "GET", "/api/v1/scene", None, &token).await;
    assert_eq!(status, 200, "{scene}");
    let joints_now = serde_json::from_str::<Value>(&scene).unwrap()["arm"]["joints_rad"].clone();
    second.shutdown().await.unwrap();

    let store = tubedock::store::Store::open(store.path()).unwrap();
    let stored = store
        .with_conn(|c| tubedock::store::calibrations::get(c, id))
        .unwrap()
        .expect("the calibration is stored");
    assert!(stored.is_active);
    let rows = rows(&store);
    assert_eq!(rows.len(), 2, "one file per run");
    let read = |row: &RecordingRow| {
        let bytes = std::fs::read(dir.path().join("recordings").join(&row.path)).unwrap();
        let (report, _) = read_all(&dir.path().join("recordings").join(&row.path));
        (report, json_attachments(&bytes))
    };
    let same_camera = |doc: &Value| {
        assert_eq!(doc["calibration_id"], id, "{doc}");
        assert_eq!(doc["camera"]["intrinsics"], stored.params["intrinsics"]);
        assert_eq!(
            doc["camera"]["flange_from_camera"],
            stored.params["flange_from_camera"]
        );
    };

    // Run 1: opened on the nominal camera (metadata null), the new one attached when activated.
    let (report, attached) = read(&rows[0]);
    let meta = &report.metadata[0].1;
    assert_eq!(meta["calibration_id"], "null");
    let names: Vec<&str> = attached.iter().map(|(n, _, _)| n.as_str()).collect();
    assert_eq!(
        names,
        vec![
            "calibration-nominal.json",
            format!("calibration-{id}.json").as_str()
        ]
    );
    assert_eq!(attached[0].2["calibration_id"], Value::Null);
    let nominal = tubedock::docking::procedure::CameraCalibration::nominal(
        &tubedock::setup::load_cell(None).unwrap().scenario,
    );
    assert_eq!(
        attached[0].2["camera"],
        serde_json::to_value(&nominal).unwrap()
    );
    same_camera(&attached[1].2);
    assert!(
        attached[1].1 > attached[0].1,
        "attached when activated, later"
    );
    assert_eq!(attached[1].2["active_at_ns"], attached[1].1);
    // Where the arm was as the file opened: six finite numbers.
    let q: Vec<f64> = serde_json::from_str(&meta["joints_rad"]).unwrap();
    assert_eq!(q.len(), 6);
    assert!(q.iter().all(|x| x.is_finite()));

    // Run 2: the metadata names the active calibration, and the file carries it from the start.
    let (report, attached) = read(&rows[1]);
    let meta = &report.metadata[0].1;
    assert_eq!(meta["calibration_id"], id.to_string());
    assert_eq!(attached.len(), 1, "{:?}", attached);
    assert_eq!(attached[0].0, format!("calibration-{id}.json"));
    same_camera(&attached[0].2);
    let q: Value = serde_json::from_str(&meta["joints_rad"]).unwrap();
    assert_eq!(q, joints_now, "the joints as the second file opened");
}

#[tokio::test]
async fn the_recordings_api_lists_downloads_and_refuses_escapes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir, RecordConfig::default());
    let first = tubedock::serve::start(&cfg, false).await.unwrap();
    let token = first.initial_admin_token.clone().unwrap();
    first.shutdown().await.unwrap();
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let viewer =
        server
            .store
            .with_conn(|c| {
                Ok(tubedock::store::tokens::create(
                    c,
                    "auditor",
                    tubedock::store::tokens::Role::Viewer,
                )
                .unwrap())
            })
            .unwrap();
    let get = |path: &str, t: &str| {
        let path = path.to_string();
        let t = t.to_string();
        async move { common::http_auth(server.addr, "GET", &path, None, &t).await }
    };
    let (status, body) = get("/api/v1/recordings", &viewer).await;
    assert_eq!(status, 200, "{body}");
    let list: Value = serde_json::from_str(&body).unwrap();
    let recs = list["recordings"].as_array().unwrap();
    assert_eq!(recs.len(), 2, "{body}");
    assert_eq!(
        recs[0]["state"], "open",
        "the running server's file, newest first"
    );
    assert_eq!(recs[1]["state"], "closed");
    let closed_id = recs[1]["id"].as_i64().unwrap();
    let (_, body) = get("/api/v1/recordings?state=closed", &viewer).await;
    let only: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(only["recordings"].as_array().unwrap().len(), 1);
    let (_, body) = get("/api/v1/recordings?limit=1", &viewer).await;
    let page: Value = serde_json::from_str(&body).unwrap();
    let cursor = page["next_cursor"].as_i64().unwrap();
    let (_, body) = get(
        &format!("/api/v1/recordings?limit=1&cursor={cursor}"),
        &viewer,
    )
    .await;
    let page2: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(page2["recordings"][0]["id"], closed_id);
    for (bad, needle) in [
        ("/api/v1/recordings?limit=0", "limit"),
        ("/api/v1/recordings?state=lost", "state"),
        ("/api/v1/recordings?since_ms=5&until_ms=1", "since_ms"),
    ] {
        let (status, body) = get(bad, &viewer).await;
        assert_eq!(status, 422, "{bad}: {body}");
        assert!(body.contains(needle), "{body}");
    }
    let (status, body) = get("/api/v1/recordings?color=red", &viewer).await;
    assert_eq!(status, 400, "{body}");

    // Download: the bytes on disk, whose hash is the row's.
    let (status, body) = get(&format!("/api/v1/recordings/{closed_id}"), &viewer).await;
    assert_eq!(status, 200);
    let row: Value = serde_json::from_str(&body).unwrap();
    let on_disk = std::fs::read(
        dir.path()
            .join("recordings")
            .join(row["path"].as_str().unwrap()),
    )
    .unwrap();
    let downloaded = download(server.addr, closed_id, &viewer).await;
    assert_eq!(downloaded, on_disk);
    assert_eq!(row["sha256"], sha256_hex(&downloaded));

    // Rows whose path would leave the folder are refused, never opened.
    std::fs::write(dir.path().join("outside.mcap"), b"secret").unwrap();
    let escape_ids: Vec<i64> = ["../outside.mcap", "/etc/hostname"]
        .iter()
        .map(|p| {
            server
                .store
                .with_conn(|c| catalog::insert_open(c, p, 0))
                .unwrap()
        })
        .collect();
    for id in escape_ids {
        let (status, body) = get(&format!("/api/v1/recordings/{id}/file"), &viewer).await;
        assert_eq!(status, 403, "{body}");
        assert!(body.contains("path_refused"), "{body}");
        assert!(!body.contains("secret"));
    }
    let missing = server
        .store
        .with_conn(|c| catalog::insert_open(c, "gone.mcap", 0))
        .unwrap();
    let (status, _) = get(&format!("/api/v1/recordings/{missing}/file"), &viewer).await;
    assert_eq!(status, 410);
    let (status, _) = get("/api/v1/recordings/99999/file", &viewer).await;
    assert_eq!(status, 404);
    let (status, _) = common::http(server.addr, "GET", "/api/v1/recordings", None).await;
    assert_eq!(status, 401);
    let _ = token;
    server.shutdown().await.unwrap();
}

/// A raw GET of a file's bytes (the common helper reads text).
async fn download(addr: std::net::SocketAddr, id: i64, token: &str) -> Vec<u8> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!(
        "GET /api/v1/recordings/{id}/file HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {token}\r\n\r\n"
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let head_end = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&raw[..head_end]).to_ascii_lowercase();
    assert!(head.starts_with("http/1.1 200"), "{head}");
    assert!(head.contains("content-type: application/x-mcap"), "{head}");
    let body = raw[head_end + 4..].to_vec();
    if head.contains("transfer-encoding: chunked") {
        dechunk(&body)
    } else {
        body
    }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let line_end = b.windows(2).position(|w| w == b"\r\n").unwrap();
        let n =
            usize::from_str_radix(std::str::from_utf8(&b[..line_end]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[line_end + 2..line_end + 2 + n]);
        b = &b[line_end + 2 + n + 2..];
    }
}

#[tokio::test]
async fn files_rotate_at_the_size_limit_each_with_its_own_row() {
    let dir = tempfile::tempdir().unwrap();
    let record = RecordConfig {
        max_file_bytes: 64 << 10,
        chunk_bytes: 8 << 10,
        ..RecordConfig::default()
    };
    let server = tubedock::serve::start(&config(&dir, record), false)
        .await
        .unwrap();
    // Poorly compressible payloads so the files grow: 3,000 messages of about 220 bytes.
    let mut x: u64 = 1;
    for i in 0..3000u64 {
        let noise: String = (0..96)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                format!("{:02x}", (x >> 56) as u8)
            })
            .collect::<Vec<_>>()
            .join("");
        server.hub.publish(tubedock::protocol::Event::error(
            "probe",
            format!("{i} {noise}"),
        ));
        // Paced so the recorder (1,024 messages of hub buffer) keeps up on a loaded machine:
        // at 200 between pauses it fell behind and skipped probes while a file rotated.
        if i % 50 == 0 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let store = tubedock::store::Store::open(store.path()).unwrap();
    let rows = rows(&store);
    assert!(rows.len() >= 4, "{} files", rows.len());
    let mut next = 0u64;
    for row in &rows {
        assert_eq!(row.state, "closed", "{row:?}");
        let path = dir.path().join("recordings").join(&row.path);
        let (report, messages) = read_all(&path);
        report.ensure_complete().unwrap();
        let size = std::fs::metadata(&path).unwrap().len();
        assert_eq!(row.size_bytes, Some(size as i64));
        // Each file stops at the first chunk that took it past the limit.
        assert!(size < (64 << 10) + (16 << 10), "{size}");
        // Every file has its own metadata and frames; the probes continue across files.
        assert_eq!(report.metadata.len(), 1);
        for (topic, _, v) in messages {
            if topic == "/tubedock/error" {
                let text = v["error"]["message"].as_str().unwrap();
                assert_eq!(
                    text.split(' ').next(),
                    Some(next.to_string().as_str()),
                    "{}",
                    row.path
                );
                next += 1;
            }
        }
    }
    assert_eq!(next, 3000, "every probe in exactly one file, in order");
    assert!(rows[0].note.as_deref().unwrap().contains("size limit"));
}

#[tokio::test]
async fn files_rotate_at_the_time_limit() {
    let dir = tempfile::tempdir().unwrap();
    let record = RecordConfig {
        max_file_s: 1,
        chunk_ms: 100,
        ..RecordConfig::default()
    };
    let server = tubedock::serve::start(&config(&dir, record), false)
        .await
        .unwrap();
    // Three files at 1 s each: waited for (at most 20 s) rather than slept for, so that a
    // loaded machine's slow start does not fail it (it did at a fixed 2.6 s).
    let deadline = Instant::now() + Duration::from_secs(20);
    while rows(&server.store).len() < 3 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let rows = rows(&tubedock::store::Store::open(store.path()).unwrap());
    assert!(rows.len() >= 3, "{rows:?}");
    assert!(rows[0].note.as_deref().unwrap().contains("time limit"));
    assert!(rows.iter().all(|r| r.state == "closed"));
}

/// A `tubedock serve` child process with its stdout lines.
struct Child {
    process: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
}

// The test kills and waits the child itself; on a start that fails the test fails with it.
#[allow(clippy::zombie_processes)]
fn spawn_serve(db: &Path) -> (Child, std::net::SocketAddr, String) {
    let mut process = std::process::Command::new(env!("CARGO_BIN_EXE_tubedock"))
        .args(["serve", "--addr", "127.0.0.1:0", "--sim-speed", "5"])
        .arg("--db")
        .arg(db)
        .args(["--record-chunk-ms", "100"])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stdout = process.stdout.take().unwrap();
    let (tx, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let mut token = None;
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let line = lines
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("the server prints its address");
        if let Some(t) = line.split("keep it safe): ").nth(1) {
            token = Some(t.trim().to_string());
        }
        if let Some(rest) = line.split("serving on http://").nth(1) {
            let addr = rest.split('/').next().unwrap().parse().unwrap();
            return (
                Child { process, lines },
                addr,
                token.expect("a first start prints a token"),
            );
        }
    }
}

#[tokio::test]
async fn a_server_killed_mid_job_leaves_a_file_that_is_recovered_on_the_next_start() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("tubedock.db");
    let (mut child, addr, token) = spawn_serve(&db);
    // A slow move (5× real time), so joint states stream while the server is killed.
    let (status, resp) = common::http_auth(
        addr,
        "POST",
        "/api/v1/jobs",
        Some(r#"{"kind":"move","params":{"joints_deg":[40,-30,60,0,60,0]}}"#),
        &token,
    )
    .await;
    assert_eq!(status, 202, "{resp}");
    let job_id = serde_json::from_str::<Value>(&resp).unwrap()["id"]
        .as_i64()
        .unwrap();
    tokio::time::sleep(Duration::from_millis(700)).await;
    let killed_ms = tubedock::store::now_ms();
    child.process.kill().unwrap(); // SIGKILL
    child.process.wait().unwrap();
    drop(child.lines);

    // As the killed server left it: one open row, a file without a summary.
    let store = tubedock::store::Store::open(&db).unwrap();
    let open = rows(&store);
    assert_eq!(open.len(), 1);
    assert_eq!(open[0].state, "open");
    store.close().unwrap();
    let path = dir.path().join("recordings").join(&open[0].path);
    let (before, _) = read_all(&path);
    assert!(!before.complete, "no summary after SIGKILL");

    let cfg = ServeConfig {
        db: db.clone(),
        ..config(&dir, RecordConfig::default())
    };
    let again = tubedock::serve::start(&cfg, false).await.unwrap();
    let row = again
        .store
        .with_conn(|c| catalog::get(c, open[0].id))
        .unwrap()
        .unwrap();
    assert_eq!(row.state, "recovered", "{row:?}");
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(row.size_bytes, Some(bytes.len() as i64));
    assert_eq!(row.sha256.as_deref(), Some(sha256_hex(&bytes).as_str()));
    let (report, messages) = read_all(&path);
    assert_eq!(row.messages, Some(report.messages as i64));
    assert!(
        row.note.as_deref().unwrap().starts_with("recovered:"),
        "{row:?}"
    );
    // Everything but at most the last chunk: what cannot be read is less than one chunk
    // (256 KiB uncompressed), and the readable messages reach to within about a chunk's age
    // (100 ms, checked every 25 ms) of the kill.
    let unreadable = report.total_bytes - report.readable_bytes;
    assert!(unreadable < 256 << 10, "{unreadable} bytes unreadable");
    let ended = row.ended_ms.unwrap();
    assert!(
        killed_ms - ended < 600,
        "last readable message {} ms before the kill",
        killed_ms - ended
    );
    assert_eq!(row.jobs, vec![job_id]);
    let topics: Vec<&str> = messages.iter().map(|(t, _, _)| t.as_str()).collect();
    for topic in [
        "/tubedock/joint_state",
        "/tubedock/job_event",
        "/tf",
        "/log",
    ] {
        assert!(
            topics.contains(&topic),
            "{topic} missing: {:?}",
            report.messages_per_topic
        );
    }
    let log = messages.iter().find(|(t, _, _)| t == "/log").unwrap();
    assert_eq!(log.1, "foxglove.Log");
    assert!(log.2["level"].as_u64().unwrap() >= 1 && log.2["name"].is_string());
    // The recovery is audited, and the new run records into a new open file.
    let audited: i64 = again
        .store
        .with_conn(|c| {
            Ok(c.query_row(
                "SELECT count(*) FROM audit_log WHERE action = 'recording.recovered'",
                [],
                |r| r.get(0),
            )?)
        })
        .unwrap();
    assert_eq!(audited, 1);
    let now = rows(&again.store);
    assert_eq!(now.len(), 2);
    assert_eq!(now[1].state, "open");
    again.shutdown().await.unwrap();
}

fn info(file: &Path) -> assert_cmd::assert::Assert {
    assert_cmd::Command::new(env!("CARGO_BIN_EXE_tubedock"))
        .args(["recording", "info", "--json"])
        .arg(file)
        .assert()
}

#[tokio::test]
async fn damaged_files_are_refused_by_recording_info_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir, RecordConfig::default()), false)
        .await
        .unwrap();
    for i in 0..50 {
        server
            .hub
            .publish(tubedock::protocol::Event::error("probe", i.to_string()));
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let row = rows(&tubedock::store::Store::open(store.path()).unwrap())[0].clone();
    let good: PathBuf = dir.path().join("recordings").join(&row.path);
    let out = info(&good).success().get_output().stdout.clone();
    let doc: Value = serde_json::from_slice(&out).unwrap();
    assert_eq!(doc["complete"], true);
    assert!(
        doc["schemas"]
            .as_array()
            .unwrap()
            .contains(&json!("tubedock.error"))
    );

    let bytes = std::fs::read(&good).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "truncated",
            bytes[..bytes.len() - 30].to_vec(),
            "truncated at byte",
        ),
        (
            "not mcap",
            b"GIF89a not a recording at all".to_vec(),
            "not an MCAP file",
        ),
        ("empty", Vec::new(), "not an MCAP file"),
        (
            "huge length",
            {
                let mut b = bytes[..8].to_vec();
                b.push(0x01);
                b.extend_from_slice(&u64::MAX.to_le_bytes());
                b
            },
            "over the limit",
        ),
    ];
    for (name, content, needle) in cases {
        let path = dir.path().join(format!("{}.mcap", name.replace(' ', "_")));
        std::fs::write(&path, &content).unwrap();
        let out = info(&path).failure().get_output().clone();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(needle), "{name}: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{name}: one line: {stderr}");
    }
    let missing = info(&dir.path().join("nope.mcap"))
        .failure()
        .get_output()
        .clone();
    assert!(String::from_utf8_lossy(&missing.stderr).contains("cannot read"));
}

/// A closed recording of one move job in a fresh folder; returns its path.
async fn record_a_move(dir: &tempfile::TempDir) -> PathBuf {
    let server = tubedock::serve::start(&config(dir, RecordConfig::default()), false)
        .await
        .unwrap();
    let token = server.initial_admin_token.clone().unwrap();
    let job = submit_and_wait(
        server.addr,
        &token,
        r#"{"kind":"move","params":{"joints_deg":[10,-30,60,0,60,0]}}"#,
    )
    .await;
    assert_eq!(job["state"], "succeeded");
    let store = server.store.clone();
    server.shutdown().await.unwrap();
    let row = rows(&tubedock::store::Store::open(store.path()).unwrap())[0].clone();
    dir.path().join("recordings").join(row.path)
}

fn hub_messages(path: &Path) -> Vec<(u64, Value)> {
    let mut out = Vec::new();
    scan_file(path, ReadLimits::default(), &mut |m| {
        if m.channel.topic.starts_with("/tubedock/") {
            out.push((m.log_time_ns, serde_json::from_slice(m.data).unwrap()));
        }
    })
    .unwrap();
    out
}

async fn control(addr: std::net::SocketAddr, token: &str, body: Value) -> (u16, Value) {
    let (status, resp) = common::http_auth(
        addr,
        "POST",
        "/api/v1/replay",
        Some(&body.to_string()),
        token,
    )
    .await;
    (status, serde_json::from_str(&resp).unwrap_or(Value::Null))
}

#[tokio::test]
async fn replay_feeds_the_files_messages_into_the_stream_and_refuses_commands() {
    use tubedock::serve::{ReplayOptions, start_replay};
    let dir = tempfile::tempdir().unwrap();
    let path = record_a_move(&dir).await;
    let expected = hub_messages(&path);
    let options = ReplayOptions {
        addr: "127.0.0.1:0".parse().unwrap(),
        play: false,
        speed: 1.0,
    };
    let replay = start_replay(&path, options.clone()).await.unwrap();
    assert!(replay.index.from_summary);
    let token = replay.token.clone();
    let (status, body) =
        common::http_auth(replay.addr, "GET", "/api/v1/replay", None, &token).await;
    assert_eq!(status, 200, "{body}");
    let st: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(st["playing"], false);
    assert_eq!(st["indexed_from"], "summary");
    assert_eq!(st["metadata"]["scenario"], "builtin:mockup");

    // Anything that would command the cell is refused.
    for (method, route) in [
        ("POST", "/api/v1/jobs"),
        ("POST", "/api/v1/estop"),
        ("DELETE", "/api/v1/estop"),
        ("POST", "/api/v1/jobs/1/cancel"),
    ] {
        let (status, body) = common::http_auth(
            replay.addr,
            method,
            route,
            Some(r#"{"kind":"move","params":{"joints_deg":[0,0,0,0,0,0]}}"#),
            &token,
        )
        .await;
        assert_eq!(status, 409, "{method} {route}: {body}");
        assert!(body.contains("replay"), "{body}");
    }
    for (bad, needle) in [
        (json!({"action": "speed", "speed": 20.0}), "speed"),
        (
            json!({"action": "seek", "t_ms": 5}),
            "outside the recording",
        ),
        (json!({"action": "rewind"}), "unknown action"),
    ] {
        let (status, body) = control(replay.addr, &token, bad.clone()).await;
        assert_eq!(status, 422, "{bad}: {body}");
        assert!(body.to_string().contains(needle), "{body}");
    }

    // The timeline: the job and its phases, once the background pass is done.
    let mut jobs = Value::Null;
    for _ in 0..100 {
        let (_, body) = common::http_auth(replay.addr, "GET", "/api/v1/replay", None, &token).await;
        jobs = serde_json::from_str::<Value>(&body).unwrap()["jobs"].clone();
        if !jobs.is_null() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let events = jobs[0]["events"].as_array().unwrap();
    assert_eq!(jobs[0]["kind"], "move");
    assert_eq!(
        events.len(),
        expected
            .iter()
            .filter(|(_, v)| v["type"] == "job_event")
            .count()
    );
    assert_eq!(events.last().unwrap()["state"], "succeeded");

    // Played at 10×, the stream carries the file's hub messages, in order, as recorded.
    let mut rx = replay.hub.subscribe();
    let (status, _) = control(
        replay.addr,
        &token,
        json!({"action": "speed", "speed": 10.0}),
    )
    .await;
    assert_eq!(status, 200);
    let (status, _) = control(replay.addr, &token, json!({"action": "play"})).await;
    assert_eq!(status, 200);
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while got.len() < expected.len() && Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(5), rx.recv()).await {
            Ok(Ok(m)) => got.push(m.value()),
            other => panic!("stream stalled after {} messages: {other:?}", got.len()),
        }
    }
    let want: Vec<Value> = expected.iter().map(|(_, v)| v.clone()).collect();
    assert_eq!(got, want);
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(replay.control.status().ended);

    // Seek to a joint state in the middle: a snapshot puts the arm where it was, then the
    // messages continue from that point.
    let joint_states: Vec<&(u64, Value)> = expected
        .iter()
        .filter(|(_, v)| v["type"] == "joint_state")
        .collect();
    let (t_mid, _) = joint_states[joint_states.len() / 2];
    let t_ms = (*t_mid / 1_000_000) as i64 + 1;
    let (status, body) =
        control(replay.addr, &token, json!({"action": "seek", "t_ms": t_ms})).await;
    assert_eq!(status, 200, "{body}");
    let snap = tokio::time::timeout(Duration::from_secs(5), rx.recv())
        .await
        .unwrap()
        .unwrap()
        .value();
    assert_eq!(snap["type"], "snapshot");
    let before = expected
        .iter()
        .rev()
        .find(|(t, v)| *t < t_ms as u64 * 1_000_000 && v["type"] == "joint_state")
        .unwrap();
    assert_eq!(snap["joints_rad"], before.1["joints_rad"]);
    assert_eq!(snap["scene"]["arm"]["joints_rad"], before.1["joints_rad"]);
    control(replay.addr, &token, json!({"action": "play"})).await;
    let first = tokio::time::timeout(Duration::from_secs(5), rx.recv())
        .await
        .unwrap()
        .unwrap()
        .value();
    let next = expected
        .iter()
        .find(|(t, _)| *t >= t_ms as u64 * 1_000_000)
        .unwrap();
    assert_eq!(first, next.1);
    replay.shutdown().await.unwrap();

    // A recovered file (no summary: cut after its last chunk) replays from one scan.
    let bytes = std::fs::read(&path).unwrap();
    let index = tubedock::record::player::index_file(&path, ReadLimits::default()).unwrap();
    let last = index.chunks.last().unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..(last.offset + last.length) as usize]).unwrap();
    let replay = start_replay(&cut, options.clone()).await.unwrap();
    assert!(!replay.index.from_summary);
    assert!(replay.index.warning.is_some());
    assert_eq!(replay.index.chunks, index.chunks);
    replay.shutdown().await.unwrap();

    // Not a recording: refused naming the problem.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"definitely not mcap").unwrap();
    let err = start_replay(&junk, options)
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("not an MCAP file"), "{err}");
}

#[tokio::test]
async fn a_live_server_replays_a_recording_in_a_session_that_moves_nothing() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let dir = tempfile::tempdir().unwrap();
    let path = record_a_move(&dir).await;
    let expected = hub_messages(&path);
    // The same database again: recording 1 is closed, recording 2 is this run's (open).
    let server = tubedock::serve::start(&config(&dir, RecordConfig::default()), false)
        .await
        .unwrap();
    let admin = server
        .store
        .with_conn(|c| {
            tubedock::store::tokens::create(c, "watcher", tubedock::store::tokens::Role::Viewer)
                .map_err(|e| tubedock::store::StoreError::Worker(e.to_string()))
        })
        .unwrap();
    let token = admin.as_str();
    let call = |method: &'static str, route: String, body: Option<Value>| async move {
        let body = body.map(|b| b.to_string());
        let (status, text) =
            common::http_auth(server.addr, method, &route, body.as_deref(), token).await;
        (
            status,
            serde_json::from_str::<Value>(&text).unwrap_or(Value::Null),
        )
    };
    let scene_before =
        call("GET", "/api/v1/scene".into(), None).await.1["arm"]["joints_rad"].clone();

    // The run's own recording is still being written; an unknown one does not exist.
    let (status, body) = call("POST", "/api/v1/recordings/2/replay".into(), None).await;
    assert_eq!(status, 409, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("still being written")
    );
    assert_eq!(
        call("POST", "/api/v1/recordings/99/replay".into(), None)
            .await
            .0,
        404
    );

    // A viewer opens recording 1: paused at its start, with its own control and stream.
    let (status, opened) = call("POST", "/api/v1/recordings/1/replay".into(), None).await;
    assert_eq!(status, 201, "{opened}");
    let id = opened["session"].as_u64().unwrap();
    assert_eq!(opened["recording"], 1);
    assert_eq!(opened["playing"], false);
    assert_eq!(opened["control_url"], format!("/api/v1/replays/{id}"));
    let control = opened["control_url"].as_str().unwrap().to_string();

    // Its stream: the live handshake, a snapshot, then the file's messages when played.
    let mut live = server.hub.subscribe();
    let (mut ws, _) = tokio_tungstenite::connect_async(format!(
        "ws://{}{}",
        server.addr,
        opened["stream_url"].as_str().unwrap()
    ))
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
    let mut next = async || loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                return Some(serde_json::from_str::<Value>(&t).unwrap());
            }
            Ok(Some(Ok(Message::Close(_)))) | Ok(None) => return None,
            Ok(Some(Ok(_))) => continue,
            other => panic!("session stream: {other:?}"),
        }
    };
    assert_eq!(next().await.unwrap()["type"], "snapshot");
    for body in [
        json!({"action": "speed", "speed": 10.0}),
        json!({"action": "play"}),
    ] {
        let (status, st) = call("POST", control.clone(), Some(body)).await;
        assert_eq!(status, 200, "{st}");
    }
    let mut got = Vec::new();
    while got.len() < expected.len() {
        got.push(next().await.expect("the stream stays open while playing"));
    }
    let want: Vec<Value> = expected.iter().map(|(_, v)| v.clone()).collect();
    assert_eq!(
        got, want,
        "the session streams the file's hub messages, in order"
    );
    let (_, shown) = call("GET", control.clone(), None).await;
    assert_eq!(shown["clients"], 1);
    assert_eq!(shown["jobs"][0]["kind"], "move");

    // Controls out of range are refused; nothing that commands exists on a session.
    for bad in [
        json!({"action": "speed", "speed": 0.01}),
        json!({"action": "move"}),
    ] {
        let (status, body) = call("POST", control.clone(), Some(bad.clone())).await;
        assert_eq!(status, 422, "{bad}: {body}");
    }
    // The live cell saw none of it: its arm is where it was, its hub carried no replayed
    // joint state or job event.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let scene_after =
        call("GET", "/api/v1/scene".into(), None).await.1["arm"]["joints_rad"].clone();
    assert_eq!(scene_before, scene_after);
    while let Ok(m) = live.try_recv() {
        assert!(
            !["joint_state", "job_event", "trajectory"].contains(&m.event.kind()),
            "live hub carried {}",
            m.json
        );
    }

    // Ending the session closes its stream; it is gone afterwards.
    let (status, body) = call("DELETE", control.clone(), None).await;
    assert_eq!(status, 200, "{body}");
    assert!(
        next().await.is_none(),
        "the stream closes when the session ends"
    );
    assert_eq!(call("GET", control.clone(), None).await.0, 404);
    // Opening, controlling and closing were audited under the viewer's name.
    let actions: Vec<(String, String)> = server
        .store
        .with_conn(|c| {
            let mut stmt = c.prepare(
                "SELECT action, outcome FROM audit_log WHERE actor = 'watcher' ORDER BY id",
            )?;
            let rows = stmt
                .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
        .unwrap();
    for action in ["recording.replay", "replay.control", "replay.close"] {
        assert!(
            actions.iter().any(|(a, o)| a == action && o == "ok"),
            "{action} audited: {actions:?}"
        );
    }
    server.shutdown().await.unwrap();
}
