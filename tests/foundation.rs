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
        record: Default::default(),
        lease_timeout_s: 10.0,
        scheduler_needs_acceptance: true,
        ..ServeConfig::default()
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
    assert_eq!(
        audit_actions(&server.store),
        vec!["server.start", "token.create"]
    );

    // The placeholder page is served from the embedded static/ folder.
    let (status, page) = common::http(server.addr, "GET", "/", None).await;
    assert_eq!(status, 200);
    assert!(page.contains("tubedock"));

    server.shutdown().await.unwrap();
    let store = Store::open(&cfg.db).unwrap();
    assert_eq!(
        audit_actions(&store),
        // The run's recording is entered in the audit chain when it closes (issue 21).
        vec![
            "server.start",
            "token.create",
            "recording.closed",
            "server.stop"
        ]
    );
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
        vec![
            "server.start",
            "token.create",
            "recording.closed",
            "server.stop",
            "server.start",
            "recording.closed",
            "server.stop"
        ]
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
async fn scene_urdf_and_stream_need_a_token() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;

    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let token = server
        .initial_admin_token
        .clone()
        .expect("first start creates an admin token");
    assert!(
        audit_actions(&server.store).contains(&"token.create".to_string()),
        "the initial token is audited"
    );
    // Without a token: 401 in the error shape, and the refusal is audited.
    let (status, body) = common::http(server.addr, "GET", "/api/v1/scene", None).await;
    assert_eq!(status, 401, "{}", &body[..body.len().min(300)]);
    assert!(body.contains("\"unauthorized\""));
    assert!(
        audit_actions(&server.store)
            .iter()
            .any(|a| a == "GET /api/v1/scene")
    );

    let (status, body) = common::http_auth(server.addr, "GET", "/api/v1/scene", None, &token).await;
    assert_eq!(status, 200);
    let scene: serde_json::Value = serde_json::from_str(&body).unwrap();
    let holes = scene["tubesheet"]["holes"]["row"].as_array().unwrap().len();
    assert!(holes >= 3000, "{holes}");
    assert_eq!(scene["arm"]["joint_names"].as_array().unwrap().len(), 6);
    assert!(
        scene["truth"]["holes"]["x_m"].as_array().unwrap().len() == holes,
        "sim truth overlay"
    );
    let (status, urdf) =
        common::http_auth(server.addr, "GET", "/api/v1/arm.urdf", None, &token).await;
    assert_eq!(status, 200);
    assert!(urdf.contains("<robot"));

    let url = format!("ws://{}/api/v1/stream", server.addr);
    // A stream client without a valid token is told why and closed.
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    ws.send(Message::Text(
        r#"{"type":"auth","token":"tdk_nope"}"#.into(),
    ))
    .await
    .unwrap();
    let refusal = ws.next().await.unwrap().unwrap();
    assert!(
        refusal.to_text().unwrap().contains("unauthorized"),
        "{refusal:?}"
    );
    // With the token: a snapshot first.
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    ws.send(Message::Text(
        serde_json::to_string(&tubedock::protocol::ClientMessage::Auth {
            token: token.to_string(),
        })
        .unwrap()
        .into(),
    ))
    .await
    .unwrap();
    let first = tokio::time::timeout(std::time::Duration::from_secs(10), ws.next())
        .await
        .expect("snapshot within 10 s")
        .unwrap()
        .unwrap();
    let snap: serde_json::Value = serde_json::from_str(first.to_text().unwrap()).unwrap();
    assert_eq!(snap["type"], "snapshot");
    assert_eq!(snap["joints_rad"].as_array().unwrap().len(), 6);
    drop(ws);
    server.shutdown().await.unwrap();
    // A second start on the same database creates no new token, and the model's versions
    // persist: version 1 (nominal) was stored on the first start and is not stored twice.
    let again = tubedock::serve::start(&config(&dir), false).await.unwrap();
    assert!(again.initial_admin_token.is_none());
    let versions = again
        .store
        .with_conn(|c| tubedock::store::models::list(c, None, 10))
        .unwrap();
    assert_eq!(versions.len(), 1);
    assert_eq!(versions[0].change, "nominal");
    again.shutdown().await.unwrap();
}
