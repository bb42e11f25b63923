//! The model and audit routes: current model, versions, holes (filters), one hole with its
//! history, the audit log; bad queries name the field.

mod common;

use nalgebra::{Matrix2, Vector2};
use tubedock::config::ServeConfig;
use tubedock::engine::geometry::tubesheet::{HoleEstimate, HoleUpdate, ModelChange};
use tubedock::engine::geometry::{HoleId, HoleStatus};

#[tokio::test]
async fn model_versions_holes_and_audit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("t.db"),
        scenario: None,
        seed: 1,
        sim_speed: 50.0,
        record: Default::default(),
        lease_timeout_s: 10.0,
        scheduler_needs_acceptance: true,
        ..ServeConfig::default()
    };
    // A first run stores version 1; add version 2 (a measured hole) as a vision update
    // would, then restart so the server works from it.
    let first = tubedock::serve::start(&cfg, false).await.unwrap();
    let token = first.initial_admin_token.clone().unwrap();
    let scenario = tubedock::engine::geometry::Scenario::mockup();
    let v2 = scenario.nominal_model().apply(&ModelChange::Holes {
        updates: vec![HoleUpdate {
            hole: HoleId::new(8, 45),
            estimate: HoleEstimate {
                offset_m: Vector2::new(2e-4, -1e-4),
                covariance: Matrix2::identity() * 4e-12,
                status: HoleStatus::Open,
            },
        }],
        source: "test image".into(),
    });
    let change = ModelChange::Holes {
        updates: vec![HoleUpdate {
            hole: HoleId::new(8, 45),
            estimate: *v2.hole(HoleId::new(8, 45)).unwrap(),
        }],
        source: "test image".into(),
    };
    first
        .store
        .with_conn(|c| {
            tubedock::store::models::insert(c, &v2, &change, scenario.prior_hole_sigma_m)
        })
        .unwrap();
    first.shutdown().await.unwrap();
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let get = |path: &'static str| {
        let token = token.clone();
        let addr = server.addr;
        async move {
            let (status, body) = common::http_auth(addr, "GET", path, None, &token).await;
            (
                status,
                serde_json::from_str::<serde_json::Value>(&body).unwrap_or(serde_json::Value::Null),
            )
        }
    };

    let (status, m) = get("/api/v1/model").await;
    assert_eq!(status, 200);
    assert_eq!(m["version"], 2, "restored the newest version");
    assert_eq!(m["holes"]["by_status"]["open"], 1);
    assert_eq!(m["holes"]["total"], 3297);

    let (_, v) = get("/api/v1/model/versions").await;
    let list = v["versions"].as_array().unwrap();
    assert_eq!(list.len(), 2);
    assert_eq!(list[1]["source"], "test image");

    let (_, h) = get("/api/v1/model/holes?status=open").await;
    assert_eq!(h["holes"].as_array().unwrap().len(), 1);
    assert_eq!(h["holes"][0]["name"], "R8C45");
    let (_, h) = get("/api/v1/model/holes?rows=8..9&cols=44..46").await;
    assert_eq!(h["holes"].as_array().unwrap().len(), 6);

    let (status, one) = get("/api/v1/model/holes/8/45").await;
    assert_eq!(status, 200);
    assert_eq!(one["status"], "open");
    assert!((one["offset_from_nominal_m"][0].as_f64().unwrap() - 2e-4).abs() < 1e-12);
    assert_eq!(one["history"].as_array().unwrap().len(), 1);
    assert_eq!(one["history"][0]["version"], 2);
    let (status, none) = get("/api/v1/model/holes/45/1").await;
    assert_eq!(status, 404, "{none}");

    for (path, field) in [
        ("/api/v1/model/holes?rows=0..3", "rows"),
        ("/api/v1/model/holes?status=broken", "status"),
        ("/api/v1/model/holes?colour=red", "colour"),
        ("/api/v1/model/versions?limit=0", "limit"),
    ] {
        let (status, body) = get(path).await;
        assert!(status == 422 || status == 400, "{path}: {status}");
        assert!(body.to_string().contains(field), "{path}: {body}");
    }

    let (_, a) = get("/api/v1/audit?action=server.start").await;
    assert_eq!(a["entries"].as_array().unwrap().len(), 2, "two starts");
    let (_, a) = get("/api/v1/audit?limit=2").await;
    assert_eq!(a["entries"].as_array().unwrap().len(), 2);
    let cursor = a["next_cursor"].as_i64().unwrap();
    let (_, b) = common::http_auth(
        server.addr,
        "GET",
        &format!("/api/v1/audit?cursor={cursor}&limit=1000"),
        None,
        &token,
    )
    .await;
    let b: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert!(b["entries"][0]["id"].as_i64().unwrap() > cursor);
    let (status, _) = common::http(server.addr, "GET", "/api/v1/audit", None).await;
    assert_eq!(status, 401);
    server.shutdown().await.unwrap();
}
