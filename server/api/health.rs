//! `GET /api/v1/health`: liveness, version, database and hardware state, and why the server is
//! degraded (the runtime's [`crate::docking::health::Health`] reasons). No token needed; the
//! answer is 200 while the server answers at all, degraded or not (a degraded server is up).

use axum::Json;
use axum::extract::State;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use crate::docking::health::Reason;

#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok`, or `degraded` when the database does not answer, any reason is listed, or a
    /// device's link is down.
    pub status: &'static str,
    /// Why it is degraded (empty when `ok`): `recording` (the recorder cannot write and
    /// retries), `database` (job writes kept in memory until the database takes them), `disk`
    /// (free space below `min_free_bytes`), `audit`, ...
    pub reasons: Vec<Reason>,
    /// Whether new motion jobs are refused now (a reason among `recording`, `audit`,
    /// `database`, `disk` while `refuse_motion_when_degraded` is on).
    pub motion_refused: bool,
    /// The server's version.
    pub version: &'static str,
    /// `ok` or `error`.
    pub db: String,
    /// `sim` or `serial`.
    pub hardware: &'static str,
    /// Each device's link: `up` or `down` (and why), the age of its last frame, and what
    /// went wrong with it, counted.
    pub devices: crate::protocol::Devices,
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
    responses((status = 200, description = "The server answers (`status` says whether it is degraded, and why)", body = Health))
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
    let health = &state.runtime.health;
    let reasons = health.reasons();
    let devices = state.runtime.hardware.devices();
    let devices_up = [&devices.arm, &devices.triad, &devices.camera]
        .iter()
        .all(|d| d.link == crate::protocol::LinkState::Up);
    Json(Health {
        status: if db == "ok" && reasons.is_empty() && devices_up {
            "ok"
        } else {
            "degraded"
        },
        reasons,
        motion_refused: health.motion_refusal().is_some(),
        version: env!("CARGO_PKG_VERSION"),
        db,
        hardware: state.hardware,
        devices,
        uptime_s: state.started.elapsed().as_secs_f64(),
    })
}
