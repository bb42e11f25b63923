//! The foundation: `serve` in-process on an ephemeral port with a temporary database.

mod common;

use tubedock::config::ServeConfig;
use tubedock::store::{Store, known_schema_version};

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        scenario: None,
        seed: 1,
        sim_speed: 1.0,
    }
}

fn audit_actions(store: &Store) -> Vec<String> {
    store
        .with_conn(|c| {
            let mut stmt = c.prepare("SELECT action FROM audit_log ORDER BY id")?;
            let rows = stmt.query_map([], |r| r.get::<_, String>(0))?;
            Ok(rows.collect::<Result<Vec<_>, _>>()?)
        })
        .unwrap()
}

#[tokio::test]
async fn health_migrations_and_audit_of_start_and_stop() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    assert_ne!(server.addr.port(), 0);

    let (status, body) = common::http(server.addr, "GET", "/api/v1/health", None).await;
    assert_eq!(status, 200, "{body}");
    let health: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(health["status"], "ok");
    assert_eq!(health["db"], "ok");
    assert_eq!(health["hardware"], "sim");
    assert_eq!(health["version"], env!("CARGO_PKG_VERSION"));
    assert!(health["uptime_s"].as_f64().unwrap() >= 0.0);

    let version: i64 = server
        .store
        .with_conn(|c| Ok(c.query_row("PRAGMA user_version", [], |r| r.get(0))?))
        .unwrap();
    assert_eq!(version, known_schema_version());
    let tables: Vec<String> = server
        .store
        .with_conn(|c| {
            let mut stmt =
                c.prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")?;
            let rows = stmt.query_map([], |r| r.get::<_, String>(0))?;
            Ok(rows.collect::<Result<Vec<_>, _>>()?)
        })
        .unwrap();
    for t in [
        "api_tokens",
        "audit_log",
        "calibrations",
        "job_events",
        "jobs",
        "model_versions",
        "recordings",
    ] {
        assert!(
            tables.iter().any(|n| n == t),
            "table {t} missing from {tables:?}"
        );
    }
    assert_eq!(audit_actions(&server.store), vec!["server.start"]);

    // The placeholder page is served from the embedded static/ folder.
    let (status, page) = common::http(server.addr, "GET", "/", None).await;
    assert_eq!(status, 200);
    assert!(page.contains("tubedock"));

    server.shutdown().await.unwrap();
    let store = Store::open(&cfg.db).unwrap();
    assert_eq!(audit_actions(&store), vec!["server.start", "server.stop"]);
    let journal: String = store
        .with_conn(|c| Ok(c.query_row("PRAGMA journal_mode", [], |r| r.get(0))?))
        .unwrap();
    assert_eq!(journal, "wal");
    let fk: i64 = store
        .with_conn(|c| Ok(c.query_row("PRAGMA foreign_keys", [], |r| r.get(0))?))
        .unwrap();
    assert_eq!(fk, 1);
}

#[tokio::test]
async fn restart_keeps_rows_and_applies_nothing_twice() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir);
    for _ in 0..2 {
        let server = tubedock::serve::start(&cfg, false).await.unwrap();
        server.shutdown().await.unwrap();
    }
    let store = Store::open(&cfg.db).unwrap();
    assert_eq!(
        audit_actions(&store),
        vec!["server.start", "server.stop", "server.start", "server.stop"]
    );
    let version: i64 = store
        .with_conn(|c| Ok(c.query_row("PRAGMA user_version", [], |r| r.get(0))?))
        .unwrap();
    assert_eq!(version, known_schema_version());
}

#[tokio::test]
async fn unknown_api_route_is_json_404() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    for path in ["/api/v1/no-such-thing", "/api/v2/health", "/api"] {
        let (status, body) = common::http(server.addr, "GET", path, None).await;
        assert_eq!(status, 404, "{path}");
        let v: serde_json::Value =
            serde_json::from_str(&body).unwrap_or_else(|e| panic!("{path}: {e}: {body}"));
        assert_eq!(v["error"]["code"], "not_found", "{path}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(path),
            "{body}"
        );
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn scene_urdf_and_stream_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let (status, body) = common::http(server.addr, "GET", "/api/v1/scene", None).await;
    assert_eq!(status, 200);
    let scene: serde_json::Value = serde_json::from_str(&body).unwrap();
    let holes = scene["tubesheet"]["holes"]["row"].as_array().unwrap().len();
    assert!(holes >= 3000, "{holes}");
    assert_eq!(scene["arm"]["joint_names"].as_array().unwrap().len(), 6);
    assert!(
        scene["truth"]["holes"]["x_m"].as_array().unwrap().len() == holes,
        "sim truth overlay"
    );
    let (status, urdf) = common::http(server.addr, "GET", "/api/v1/arm.urdf", None).await;
    assert_eq!(status, 200);
    assert!(urdf.contains("<robot"));

    // The stream opens with a snapshot.
    let mut stream = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let req = format!(
        "GET /api/v1/stream HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        server.addr
    );
    stream.write_all(req.as_bytes()).await.unwrap();
    let mut buf = vec![0u8; 1 << 20];
    let mut got = Vec::new();
    while !String::from_utf8_lossy(&got).contains("\"type\":\"snapshot\"") {
        let n = tokio::time::timeout(std::time::Duration::from_secs(10), stream.read(&mut buf))
            .await
            .expect("snapshot within 10 s")
            .unwrap();
        assert!(n > 0, "stream closed early");
        got.extend_from_slice(&buf[..n]);
    }
    assert!(String::from_utf8_lossy(&got).starts_with("HTTP/1.1 101"));
    drop(stream);
    server.shutdown().await.unwrap();
}
