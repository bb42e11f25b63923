//! Camera calibrations: `GET /calibrations` (newest first, summaries), `GET /calibrations/{id}`
//! (everything stored: parameters, covariance, residuals, points), `POST
//! /calibrations/{id}/activate` (admin; audited; the running cell switches at once). New ones
//! come from the `calibrate` job.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde_json::{Value, json};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::Caller;
use super::auth::refuse;
use super::openapi::{ErrorBody, JsonObject};
use super::{ApiError, AppState};
use crate::store::audit::{self, AuditEntry};
use crate::store::calibrations;
use crate::store::tokens::Role;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(show))
        .routes(routes!(activate))
}

/// Every stored calibration, newest first: `{"items":[{id, model, params, covariance,
/// created_by, created_ms, accepted_by, accepted_ms, active}]}`.
#[utoipa::path(
    get,
    path = "/calibrations",
    operation_id = "list_calibrations",
    tag = "calibrations",
    responses(
        (status = 200, description = "The calibrations", body = JsonObject),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn list(
    _caller: Caller,
    State(state): State<AppState>,
) -> Result<Json<JsonObject>, ApiError> {
    let rows = state.store.read(calibrations::list).await?;
    let items: Vec<Value> = rows.iter().map(|r| r.to_json(false)).collect();
    Ok(Json(JsonObject(json!({"items": items}))))
}

/// One calibration with everything stored: also `residuals` (per view), `points`, `images`.
#[utoipa::path(
    get,
    path = "/calibrations/{id}",
    operation_id = "show_calibration",
    tag = "calibrations",
    params(("id" = i64, Path, description = "The calibration's id", example = 1)),
    responses(
        (status = 200, description = "The calibration", body = JsonObject),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 404, description = "No such calibration", body = ErrorBody),
    )
)]
async fn show(
    _caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<JsonObject>, ApiError> {
    let Path(id) = id?;
    match state.store.read(move |c| calibrations::get(c, id)).await? {
        Some(r) => Ok(Json(JsonObject(r.to_json(true)))),
        None => Err(ApiError::not_found(format!("no calibration {id}"))),
    }
}

/// Makes a stored calibration the active one (the running cell switches at once; audited).
#[utoipa::path(
    post,
    path = "/calibrations/{id}/activate",
    operation_id = "activate_calibration",
    tag = "calibrations",
    params(("id" = i64, Path, description = "The calibration's id", example = 1)),
    responses(
        (status = 200, description = "Activated: `{id, active, previous}`", body = JsonObject),
        (status = 400, description = "The id is not an integer", body = ErrorBody),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
        (status = 403, description = "Below the admin role", body = ErrorBody),
        (status = 404, description = "No such calibration", body = ErrorBody),
        (status = 409, description = "A job is running, or the stored parameters do not read back", body = ErrorBody),
    )
)]
async fn activate(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<JsonObject>, ApiError> {
    caller
        .require(
            &state,
            Role::Admin,
            "calibration.activate",
            "activate a calibration",
        )
        .await?;
    let Path(id) = id?;
    if state.runtime.current_job().is_some() {
        let e = ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            "a job is running; switch calibrations between jobs".to_string(),
        );
        return Err(refuse(&state, caller.actor(), "calibration.activate", e).await);
    }
    let Some(row) = state.store.read(move |c| calibrations::get(c, id)).await? else {
        return Err(ApiError::not_found(format!("no calibration {id}")));
    };
    let camera = crate::docking::procedure::CameraCalibration::from_stored(id, &row.params)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                format!("calibration {id} has unreadable parameters"),
            )
        })?;
    let previous = state.runtime.camera().id;
    let actor = caller.actor();
    state
        .store
        .call(move |c| {
            calibrations::activate(c, id)?;
            let target = format!("calibration/{id}");
            audit::record(
                c,
                &AuditEntry {
                    actor: &actor,
                    action: "calibration.activate",
                    target: Some(&target),
                    outcome: "ok",
                    details: json!({"previous": previous}),
                },
            )
            .map(|_| ())
        })
        .await?;
    state.runtime.set_camera(camera);
    Ok(Json(JsonObject(
        json!({"id": id, "active": true, "previous": previous}),
    )))
}
