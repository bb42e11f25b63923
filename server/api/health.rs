//! `GET /api/v1/health`: liveness, version, database and hardware state. No token needed.

use axum::extract::State;
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;

use super::AppState;

#[derive(Debug, Serialize)]
pub struct Health {
    pub status: &'static str,
    pub version: &'static str,
    pub db: String,
    pub hardware: &'static str,
    pub uptime_s: f64,
}

pub fn router() -> Router<AppState> {
    Router::new().route("/health", get(health))
}

async fn health(State(state): State<AppState>) -> Json<Health> {
    let db = match state
        .store
        .call(|_| Ok(()))
        .await
        .and_then(|_| state.store.ping())
    {
        Ok(()) => "ok".to_string(),
        Err(e) => {
            tracing::warn!(error = %e, "health check: database not answering");
            "error".to_string()
        }
    };
    Json(Health {
        status: if db == "ok" { "ok" } else { "degraded" },
        version: env!("CARGO_PKG_VERSION"),
        db,
        hardware: state.hardware,
        uptime_s: state.started.elapsed().as_secs_f64(),
    })
}
