//! The scene the viewer draws: the tubesheet model (every hole, columnar for thousands), the
//! channel head, the end effector and the arm (its URDF is served beside it), optionally with
//! the simulator's truth for the model-error overlay. `GET /api/v1/scene`, `GET /api/v1/arm.urdf`,
//! and the `scene` of the stream's snapshot. Base frame, metres, radians; poses are
//! `{"translation":[x,y,z],"rotation_xyzw":[x,y,z,w]}` (`a_from_b` as named).

use nalgebra::Isometry3;
use serde_json::{Value, json};

use crate::engine::geometry::{Scenario, TubesheetModel};
use crate::engine::kinematics::ArmModel;
use crate::sim::world::TrueWorld;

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
        (status = 200, description = "The scene document (see web/PROTOCOL.md)", body = serde_json::Value),
        (status = 401, description = "No token, or an unknown or revoked one", body = ErrorBody),
    )
)]
async fn get_scene(_caller: super::auth::Caller, State(state): State<AppState>) -> Json<Value> {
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

/// A pose as JSON.
pub fn pose_json(iso: &Isometry3<f64>) -> Value {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    json!({"translation": [t.x, t.y, t.z], "rotation_xyzw": [q.i, q.j, q.k, q.w]})
}

/// The model's holes, columnar: row, col, x_m, y_m (tubesheet frame), diameter_m, status,
/// sigma_m (the larger σ of the centre's covariance).
pub fn holes_json(model: &TubesheetModel) -> Value {
    let g = &model.grid;
    let n = g.hole_count();
    let (mut rows, mut cols, mut xs, mut ys, mut ds, mut st, mut sg) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for id in g.holes() {
        let (Some(c), Some(e)) = (model.hole_center_in_tubesheet(id), model.hole(id)) else {
            continue;
        };
        rows.push(id.row);
        cols.push(id.col);
        xs.push(round_um(c.x));
        ys.push(round_um(c.y));
        ds.push(g.diameter(id));
        st.push(e.status.as_str());
        let eig = e.covariance.symmetric_eigenvalues();
        sg.push(eig.max().max(0.0).sqrt());
    }
    json!({"row": rows, "col": cols, "x_m": xs, "y_m": ys, "diameter_m": ds, "status": st, "sigma_m": sg})
}

fn round_um(v: f64) -> f64 {
    (v * 1e7).round() / 1e7
}

/// The whole scene.
pub fn scene_json(
    scenario: &Scenario,
    arm: &ArmModel,
    model: &TubesheetModel,
    joints: &[f64; 6],
    truth: Option<&TrueWorld>,
) -> Value {
    let g = &model.grid;
    let env = &scenario.environment;
    let ee = &scenario.end_effector;
    let p = &model.plane;
    let truth = truth.map(|w| {
        let xs: Vec<f64> = w.holes.iter().map(|h| round_um(h.center_xy_m[0])).collect();
        let ys: Vec<f64> = w.holes.iter().map(|h| round_um(h.center_xy_m[1])).collect();
        json!({
            "base_from_tubesheet": pose_json(&w.base_from_tubesheet),
            "bow": w.face.bow.map(|b| json!({"center_xy_m": b.center_xy_m, "radius_m": b.radius_m})),
            "holes": {"x_m": xs, "y_m": ys},
        })
    });
    json!({
        "model_version": model.version,
        "tubesheet": {
            "base_from_tubesheet": pose_json(&model.base_from_tubesheet()),
            "plane": {"height_m": p.height_m, "roll_rad": p.roll_rad, "pitch_rad": p.pitch_rad,
                      "covariance": p.covariance.as_slice()},
            "pitch_m": g.spec.pitch_m,
            "thickness_m": g.spec.thickness_m,
            "rows": g.rows, "cols": g.cols,
            "outline": {"center_xy_m": [g.outline_center.x, g.outline_center.y], "radius_m": g.spec.outline_radius_m},
            "divider_y_m": -g.spec.divider_to_row1_m,
            "holes": holes_json(model),
            "docking_site": scenario.docking.site.iter().map(|h| json!({"row": h.row, "col": h.col})).collect::<Vec<_>>(),
        },
        "environment": {
            "bowl": env.bowl.map(|(c, r)| json!({"center": [c.x, c.y, c.z], "radius_m": r})),
            "divider": env.divider.map(|(p, n)| json!({"point": [p.x, p.y, p.z], "normal": [n.x, n.y, n.z]})),
            "manway": env.manway.map(|(c, d)| json!({"center": [c.x, c.y, c.z], "diameter_m": d})),
            "obstacles": env.obstacles.iter().map(|o| json!({"name": o.name, "base_from_box": pose_json(&o.base_from_box),
                "half_extents_m": [o.half_extents_m.x, o.half_extents_m.y, o.half_extents_m.z]})).collect::<Vec<_>>(),
        },
        "end_effector": {
            "flange_from_plate": pose_json(&ee.flange_from_plate),
            "plate_size_m": ee.plate_size_m,
            "plate_thickness_m": ee.plate_thickness_m,
            "pegs_m": ee.pegs.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "peg_profile_m": ee.peg.corners().iter().map(|(s, r)| [*s, *r]).collect::<Vec<_>>(),
            "range_sensors_m": ee.range_sensors.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "range_beam_rad": scenario.range.beam_rad,
            "plate_from_camera": pose_json(&ee.plate_from_camera),
            "camera": {"image_size": scenario.camera.image_size, "f_mm": scenario.camera.f_mm,
                       "pixel_size_mm": scenario.camera.pixel_size_mm},
        },
        "arm": {
            "urdf_url": "/api/v1/arm.urdf",
            "tip_link": arm.tip_link(),
            "joint_names": arm.joints().iter().map(|j| j.name.clone()).collect::<Vec<_>>(),
            "lower_rad": arm.lower_limits_rad(),
            "upper_rad": arm.upper_limits_rad(),
            "joints_rad": joints,
        },
        "truth": truth,
    })
}
