//! Camera calibrations: `GET /calibrations` (newest first, summaries), `GET /calibrations/{id}`
//! (everything stored: parameters, covariance, residuals, points), `POST
//! /calibrations/{id}/activate` (admin; audited; the running cell switches at once). New ones
//! come from the `calibrate` job.

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{Value, json};

use super::auth::Caller;
use super::{ApiError, AppState};
use crate::store::audit::{self, AuditEntry};
use crate::store::calibrations;
use crate::store::tokens::Role;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/calibrations", get(list))
        .route("/calibrations/{id}", get(show))
        .route("/calibrations/{id}/activate", post(activate))
}

async fn list(caller: Caller, State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    caller
        .require(&state, Role::Viewer, "read calibrations")
        .await?;
    let rows = state.store.call(calibrations::list).await?;
    let items: Vec<Value> = rows.iter().map(|r| r.to_json(false)).collect();
    Ok(Json(json!({"items": items})))
}

async fn show(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    let Path(id) = id?;
    caller
        .require(&state, Role::Viewer, "read calibrations")
        .await?;
    match state.store.call(move |c| calibrations::get(c, id)).await? {
        Some(r) => Ok(Json(r.to_json(true))),
        None => Err(ApiError::not_found(format!("no calibration {id}"))),
    }
}

async fn activate(
    caller: Caller,
    State(state): State<AppState>,
    id: Result<Path<i64>, axum::extract::rejection::PathRejection>,
) -> Result<Json<Value>, ApiError> {
    let Path(id) = id?;
    caller
        .require(&state, Role::Admin, "activate a calibration")
        .await?;
    if state.runtime.current_job().is_some() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            "a job is running; switch calibrations between jobs".to_string(),
        ));
    }
    let Some(row) = state.store.call(move |c| calibrations::get(c, id)).await? else {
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
    Ok(Json(
        json!({"id": id, "active": true, "previous": previous}),
    ))
}
