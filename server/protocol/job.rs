//! A job's state and the `job_event` message: one shape for every step of every job, whoever
//! reports it (the runner, a prompt, the API's cancel or accept).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

/// Where a job is. `queued` and `waiting_for_operator` before it runs (a scheduler's job waits
/// for the lease holder's acceptance; a running job waits again while a prompt is open),
/// `running`, then one of the final states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    WaitingForOperator,
    Running,
    Succeeded,
    Failed,
    Cancelled,
    /// The server stopped while the job was queued or running; it is not resumed by itself.
    Interrupted,
}

impl JobState {
    /// Every state, in the order above.
    pub const ALL: [JobState; 7] = [
        JobState::Queued,
        JobState::WaitingForOperator,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
        JobState::Interrupted,
    ];

    /// The state's name on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::WaitingForOperator => "waiting_for_operator",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
            JobState::Interrupted => "interrupted",
        }
    }

    /// Whether the job has ended: nothing will change it again.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled | JobState::Interrupted
        )
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A state name that is not one of [`JobState::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown job state {0:?} (known: queued, waiting_for_operator, running, succeeded, failed, cancelled, interrupted)"
)]
pub struct UnknownJobState(pub String);

impl FromStr for JobState {
    type Err = UnknownJobState;
    fn from_str(s: &str) -> Result<JobState, UnknownJobState> {
        JobState::ALL
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| UnknownJobState(s.to_string()))
    }
}

/// An open operator prompt: the job waits (`waiting_for_operator`) until the lease holder
/// answers `POST /api/v1/jobs/{id}/answer`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Prompt {
    /// Unique within the job (`p1`, `p2`, ...).
    pub id: String,
    pub text: String,
    /// `["confirm", "cancel"]`.
    pub choices: Vec<String>,
}

/// `job_event`: a change of a job — its state, the phase it is in, a message for people,
/// progress 0..1 when known, the open prompt if any, and the step's details.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobEvent {
    pub job_id: i64,
    /// `move`, `autodock`, `dock`, `undock`, `calibrate`.
    pub kind: String,
    pub state: JobState,
    /// `queued`, `accepted`, `check`, `motion`, `prompt`, `finished`, ... (the procedure's steps).
    pub phase: String,
    pub message: String,
    /// 0..1; `null` when the step does not say.
    pub progress: Option<f64>,
    /// Set while the job waits for an answer (state `waiting_for_operator`).
    pub prompt: Option<Prompt>,
    /// The step's details (as stored in the job's events).
    pub data: Value,
}

impl JobEvent {
    /// A step with `data` as the procedure reported it: its `progress` and `prompt` fields,
    /// when present and well-formed, become the event's.
    pub fn step(
        (job_id, kind): (i64, &str),
        state: JobState,
        phase: &str,
        message: &str,
        data: Value,
    ) -> JobEvent {
        let progress = data.get("progress").and_then(Value::as_f64);
        let prompt = data
            .get("prompt")
            .and_then(|p| serde_json::from_value(p.clone()).ok());
        JobEvent {
            job_id,
            kind: kind.to_string(),
            state,
            phase: phase.to_string(),
            message: message.to_string(),
            progress,
            prompt,
            data,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_round_trip_and_exactly_four_are_final() {
        for s in JobState::ALL {
            assert_eq!(s.as_str().parse::<JobState>(), Ok(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        let finals: Vec<_> = JobState::ALL.into_iter().filter(|s| s.is_final()).collect();
        assert_eq!(
            finals,
            [
                JobState::Succeeded,
                JobState::Failed,
                JobState::Cancelled,
                JobState::Interrupted
            ]
        );
        let e = "done".parse::<JobState>().unwrap_err();
        assert!(e.to_string().contains("\"done\""), "{e}");
    }

    #[test]
    fn a_step_takes_progress_and_prompt_from_its_data() {
        let data = serde_json::json!({"progress": 0.5,
            "prompt": {"id": "p1", "text": "start?", "choices": ["confirm", "cancel"]}});
        let e = JobEvent::step(
            (3, "calibrate"),
            JobState::WaitingForOperator,
            "prompt",
            "start?",
            data,
        );
        assert_eq!(e.progress, Some(0.5));
        assert_eq!(e.prompt.as_ref().map(|p| p.id.as_str()), Some("p1"));
        let bare = JobEvent::step((3, "move"), JobState::Running, "check", "ok", Value::Null);
        assert_eq!((bare.progress, bare.prompt), (None, None));
    }
}

// ---- A job's parameters and results, by kind: the runner reads the first and writes the
// second; the OpenAPI document describes `POST /jobs`'s `params` and a job's `params` and
// `result` with these types (`params_schema`, `result_schema`).

/// `move`'s params: exactly one of `joints_deg` or `joints_rad`, 6 values inside the joint
/// limits.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveParams {
    /// Joint targets, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints_deg: Option<Vec<f64>>,
    /// Joint targets, radians.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints_rad: Option<Vec<f64>>,
}

/// `autodock`'s and `dock`'s params (omitted or null: the scenario's docking site).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SiteParams {
    /// Four holes `[row, col]`, peg 1..4, that the plate's pegs fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub site: Option<Vec<[u16; 2]>>,
}

/// `calibrate`'s params (omitted or null: the defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    /// Answer the calibration's prompts with "accept" (default false: the lease holder does).
    #[serde(default)]
    pub auto_accept: bool,
}

/// `undock`'s params: none (omitted, null or `{}`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

/// Counters of one procedure run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Stats {
    /// Range-triad readings taken.
    pub readings: usize,
    /// Images taken.
    pub images: usize,
    /// Guarded moves executed.
    pub moves: usize,
    /// Arm motion time of the executed trajectories, s.
    pub motion_s: f64,
    /// The engine's own time (everything but the cell's calls), ms.
    pub compute_ms: f64,
}

/// `autodock`'s and `dock`'s result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DockReport {
    /// Joints at full depth, rad.
    #[schema(value_type = Vec<f64>, min_items = 6, max_items = 6)]
    pub joints_rad: [f64; 6],
    /// The plate pose used, tubesheet plane: `[x m, y m, yaw rad]`.
    #[schema(value_type = Vec<f64>, min_items = 3, max_items = 3)]
    pub plate: (f64, f64, f64),
    /// The model version the docking ended on.
    pub model_version: u64,
    pub stats: Stats,
}

/// `move`'s and `undock`'s result: where the arm ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JointsResult {
    /// The joints the arm reported at the end, rad.
    #[schema(value_type = Vec<f64>, min_items = 6, max_items = 6)]
    pub joints_rad: [f64; 6],
}

/// `calibrate`'s result: the calibration stored and made active.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationResult {
    /// The stored calibration (`GET /api/v1/calibrations`).
    pub calibration_id: i64,
    /// `intrinsics` (Tsai's camera model) and `flange_from_camera` (the hand–eye transform).
    #[schema(value_type = Object)]
    pub params: Value,
    /// Per view (`views`: joints, points found, RMS px, object error) and the hand–eye fit's
    /// χ²/dof and RMS rotation and translation.
    #[schema(value_type = Object)]
    pub residuals: Value,
}

/// The schemas `params_schema` and `result_schema` refer to, for the OpenAPI document's
/// components.
pub const PARAMS_AND_RESULTS: &[&str] = &[
    "MoveParams",
    "SiteParams",
    "CalibrateParams",
    "NoParams",
    "DockReport",
    "Stats",
    "JointsResult",
    "CalibrationResult",
];

fn any_of(names: &[&str], description: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Schema> {
    use utoipa::openapi::schema::{AnyOfBuilder, ObjectBuilder, Type};
    let mut b = AnyOfBuilder::new().description(Some(description));
    for name in names {
        b = b.item(utoipa::openapi::Ref::from_schema_name(*name));
    }
    b.item(ObjectBuilder::new().schema_type(Type::Null)).into()
}

/// A job's params, by kind: `MoveParams` (`move`), `SiteParams` (`autodock`, `dock`),
/// `CalibrateParams` (`calibrate`), `NoParams` (`undock`), or null for the kind's defaults.
pub fn params_schema() -> utoipa::openapi::RefOr<utoipa::openapi::Schema> {
    any_of(
        &["MoveParams", "SiteParams", "CalibrateParams", "NoParams"],
        "The kind's parameters: MoveParams for move (exactly one of joints_deg or joints_rad), \
         SiteParams for autodock and dock, CalibrateParams for calibrate, NoParams for undock; \
         omitted or null for the kind's defaults",
    )
}

/// A job's result, by kind: `JointsResult` (`move`, `undock`), `DockReport` (`autodock`,
/// `dock`), `CalibrationResult` (`calibrate`); null until it succeeds.
pub fn result_schema() -> utoipa::openapi::RefOr<utoipa::openapi::Schema> {
    any_of(
        &["JointsResult", "DockReport", "CalibrationResult"],
        "On success, by kind: JointsResult for move and undock, DockReport for autodock and \
         dock, CalibrationResult for calibrate; null otherwise",
    )
}
