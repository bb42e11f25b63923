//! The foundation: `serve` in-process on an ephemeral port with a temporary database.

mod common;

use tubedock::config::ServeConfig;
use tubedock::store::{Store, known_schema_version};

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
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
