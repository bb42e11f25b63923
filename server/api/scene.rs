//! `GET /api/v1/scene` (the viewer's scene document, [`crate::protocol::scene::Scene`]) and
//! `GET /api/v1/arm.urdf` (the arm's URDF, served beside it).

use crate::protocol::scene::Scene;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::openapi::ErrorBody;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(get_scene))
        .routes(routes!(get_urdf))
}

/// The viewer's scene: tubesheet model, channel head, end effector, arm, and in simulation the
/// truth (base frame, metres, radians).
#[utoipa::path(
    get,
    path = "/scene",
    tag = "viewer",
    responses(
        (status = 200, description = "The scene document (see web/PROTOCOL.md)", body = Scene),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn get_scene(_caller: super::auth::Caller, State(state): State<AppState>) -> Json<Scene> {
    Json(state.runtime.scene())
}

/// The arm's URDF, the same file the server's kinematics read.
#[utoipa::path(
    get,
    path = "/arm.urdf",
    tag = "viewer",
    responses(
        (status = 200, description = "URDF (XML)", body = String, content_type = "application/xml"),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn get_urdf(
    _caller: super::auth::Caller,
    State(state): State<AppState>,
) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/xml")],
        state.runtime.cell.urdf.clone(),
    )
}
