//! Request bodies that cannot be read are refused in the house error shape, through the same
//! `ApiJson` extractor every route uses. Exercised with `oneshot`, no socket.

use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use axum::routing::post;
use http_body_util::BodyExt;
use tower::ServiceExt;
use tubedock::api::ApiJson;

#[derive(Debug, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
struct Probe {
    count: u32,
}

fn app() -> Router {
    Router::new()
        .route(
            "/probe",
            post(|ApiJson(p): ApiJson<Probe>| async move { ApiJson(p) }),
        )
        .layer(axum::extract::DefaultBodyLimit::max(
            tubedock::api::MAX_BODY_BYTES,
        ))
}

async fn send(content_type: &str, body: impl Into<Body>) -> (StatusCode, serde_json::Value) {
    let request = Request::post("/probe")
        .header("content-type", content_type)
        .body(body.into())
        .unwrap();
    let response = app().oneshot(request).await.unwrap();
    let status = response.status();
    let bytes = response.into_body().collect().await.unwrap().to_bytes();
    let value = serde_json::from_slice(&bytes).unwrap_or(serde_json::Value::Null);
    (status, value)
}

#[tokio::test]
async fn good_body_passes() {
    let (status, v) = send("application/json", r#"{"count":3}"#).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(v["count"], 3);
}

#[tokio::test]
async fn malformed_json_is_400_in_shape() {
    let (status, v) = send("application/json", r#"{"count":"#).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(v["error"]["code"], "malformed_json");
}

#[tokio::test]
async fn wrong_type_and_unknown_field_are_422_naming_the_field() {
    let (status, v) = send("application/json", r#"{"count":"three"}"#).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(v["error"]["code"], "invalid_field");
    assert!(
        v["error"]["message"].as_str().unwrap().contains("count"),
        "{v}"
    );

    let (status, v) = send("application/json", r#"{"count":1,"extra":2}"#).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        v["error"]["message"].as_str().unwrap().contains("extra"),
        "{v}"
    );
}

#[tokio::test]
async fn wrong_content_type_is_415() {
    let (status, v) = send("text/plain", r#"{"count":1}"#).await;
    assert_eq!(status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    assert_eq!(v["error"]["code"], "unsupported_media_type");
}

#[tokio::test]
async fn oversize_body_is_413_in_shape() {
    let big = format!(
        r#"{{"count":1,"pad":"{}"}}"#,
        "x".repeat(tubedock::api::MAX_BODY_BYTES + 10)
    );
    let (status, v) = send("application/json", big).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert!(v["error"]["code"].is_string(), "{v}");
}
