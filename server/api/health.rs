//! `GET /api/v1/health`: liveness, version, database and hardware state. No token needed.

use axum::Json;
use axum::extract::State;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;

#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok`, or `degraded` when the database does not answer.
    pub status: &'static str,
    /// The server's version.
    pub version: &'static str,
    /// `ok` or `error`.
    pub db: String,
    /// `sim` or `serial`.
    pub hardware: &'static str,
    /// Seconds since the server started.
    pub uptime_s: f64,
}

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(health))
}

/// Liveness, version, database and hardware state. No token needed.
#[utoipa::path(
    get,
    path = "/health",
    tag = "system",
    security(()),
    responses((status = 200, description = "The server answers", body = Health))
)]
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
