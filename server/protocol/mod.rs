//! The wire, typed once: every message the server streams (the hub's [`Event`]s, to the
//! viewer's WebSocket, the Server-Sent Events of plant systems, webhooks and recordings), the
//! job's [`JobState`], and the [`scene::Scene`] document. The JSON Schemas written into
//! recordings, the viewer's TypeScript types (`web/src/protocol.gen.ts`) and the OpenAPI
//! document are all generated from these types ([`schema`]), so the server, the recorder and
//! the browser cannot drift apart. `web/PROTOCOL.md` describes them for people and is checked
//! against them.
//!
//! Depends on `engine` only (for the values it describes). Base frame z up; SI units.

pub mod job;
pub mod scene;
pub mod schema;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

pub use job::{JobEvent, JobState, Prompt};
use scene::{Scene, TubesheetScene};

use crate::engine::collision::TrajectoryCheck;
use crate::engine::planning::trajectory::TimedTrajectory;

/// `joint_state`: the arm's joint angles at simulator or hardware time `t_s`; at least 30 Hz
/// while the arm moves, and once when it stops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JointState {
    pub t_s: f64,
    /// One angle per joint, rad.
    pub joints_rad: Vec<f64>,
    pub moving: bool,
}

/// A device's link, as `GET /api/v1/health` reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum LinkState {
    Up,
    Down,
}

/// One device's link state and error counters (`health.devices.arm`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DeviceStatus {
    pub link: LinkState,
    /// Why the link is down (absent while it is up).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub why: Option<String>,
    /// Milliseconds since the device last sent a frame (a camera: an image); absent before
    /// the first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_frame_age_ms: Option<u64>,
    /// What went wrong since the server started, counted by kind: `crc` (frames whose CRC
    /// failed), `garbage` (bytes outside frames), `timeouts`, `unmatched` (answers to no
    /// command waiting), `faults` (the device's own), `disconnects`, `http`, `decode`.
    pub errors: std::collections::BTreeMap<String, u64>,
}

/// The cell's devices (`health.devices`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Devices {
    pub arm: DeviceStatus,
    pub triad: DeviceStatus,
    pub camera: DeviceStatus,
}

/// `trajectory`: a planned path before it runs, with the collision check's verdict;
/// `joints_rad` and `times_s` have one entry per waypoint (times rising from 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Trajectory {
    pub job_id: i64,
    /// What the motion is for (`approach`, `insert`, ...); `null` for a `move` job.
    pub purpose: Option<String>,
    pub joints_rad: Vec<Vec<f64>>,
    pub times_s: Vec<f64>,
    /// `{"result":"free", "min_clearance_m", ...}` or `{"result":"collision", "collision":
    /// {"link", "obstacle", "depth_m", ...}, "t", ...}` (the engine's `TrajectoryCheck`).
    #[schema(value_type = Object)]
    pub check: Value,
}

impl Trajectory {
    pub fn of(
        job_id: i64,
        purpose: Option<&str>,
        trajectory: &TimedTrajectory,
        check: &TrajectoryCheck,
    ) -> Trajectory {
        Trajectory {
            job_id,
            purpose: purpose.map(str::to_string),
            joints_rad: trajectory.waypoints.iter().map(|q| q.to_vec()).collect(),
            times_s: trajectory.times_s.clone(),
            check: serde_json::to_value(check).unwrap_or(Value::Null),
        }
    }
}

/// `estop`: the e-stop latch changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Estop {
    pub latched: bool,
    /// Who pressed or reset it (token name).
    pub by: String,
}

/// What happened to the control lease.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum LeaseChange {
    Acquire,
    TakeOver,
    Release,
    /// Its holder was disconnected longer than the lease timeout.
    Expire,
    /// Its holder's token was revoked.
    Revoked,
}

/// `lease`: the control lease changed hands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Lease {
    pub event: LeaseChange,
    /// Who made the change (a token name, or `system`).
    pub by: String,
    /// Who holds the lease now.
    pub holder: Option<String>,
}

/// A beam's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BeamStatus {
    /// As read; the filter's verdict is in the job's log.
    Reading,
    Valid,
    Gross,
    Dropout,
}

/// One beam of a triad reading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Beam {
    /// 0, 1, 2.
    pub sensor: u8,
    /// `null` on a dropout.
    pub range_m: Option<f64>,
    pub status: BeamStatus,
    pub why: String,
}

/// `range_reading`: one triad reading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RangeReading {
    pub t_s: f64,
    pub job_id: i64,
    pub beams: Vec<Beam>,
}

/// A detected circle (px).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Circle {
    pub x: f64,
    pub y: f64,
    pub r: f64,
    pub status: String,
}

/// `camera_frame`: an image (PNG, base64) with the detected circles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CameraFrame {
    pub png_base64: String,
    pub width: u32,
    pub height: u32,
    pub circles: Vec<Circle>,
}

/// `model_update`: the tubesheet model changed (plane, holes, status, σ).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelUpdate {
    pub version: u64,
    pub scene_tubesheet: TubesheetScene,
}

/// `snapshot`: the whole state, sent to a client on connect and to resynchronise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Snapshot {
    pub scene: Scene,
    pub joints_rad: Vec<f64>,
    pub t_s: f64,
    /// The running (or waiting) job's latest `job_event`, if a job is active.
    pub job: Option<JobEvent>,
}

/// An error told to one client before its stream is closed (never on the hub).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StreamError {
    pub error: StreamErrorDetail,
}

/// `code` is a stable word (`unauthorized`, `forbidden`, ...); `message` is for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StreamErrorDetail {
    pub code: String,
    pub message: String,
}

/// Every message the server sends on a stream, tagged by `type`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    /// Boxed: the scene makes it far larger than every other message.
    Snapshot(Box<Snapshot>),
    JointState(JointState),
    JobEvent(JobEvent),
    Trajectory(Trajectory),
    Estop(Estop),
    Lease(Lease),
    RangeReading(RangeReading),
    CameraFrame(CameraFrame),
    ModelUpdate(ModelUpdate),
    Error(StreamError),
}

/// What a client sends on a stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    /// The first message: the caller's API token.
    Auth { token: String },
}

impl Event {
    /// Every `type` tag, in the enum's order.
    pub const KINDS: [&'static str; 10] = [
        "snapshot",
        "joint_state",
        "job_event",
        "trajectory",
        "estop",
        "lease",
        "range_reading",
        "camera_frame",
        "model_update",
        "error",
    ];

    /// The message's `type` tag.
    pub fn kind(&self) -> &'static str {
        match self {
            Event::Snapshot(_) => "snapshot",
            Event::JointState(_) => "joint_state",
            Event::JobEvent(_) => "job_event",
            Event::Trajectory(_) => "trajectory",
            Event::Estop(_) => "estop",
            Event::Lease(_) => "lease",
            Event::RangeReading(_) => "range_reading",
            Event::CameraFrame(_) => "camera_frame",
            Event::ModelUpdate(_) => "model_update",
            Event::Error(_) => "error",
        }
    }

    /// The job the message belongs to, if any.
    pub fn job_id(&self) -> Option<i64> {
        match self {
            Event::JobEvent(e) => Some(e.job_id),
            Event::Trajectory(t) => Some(t.job_id),
            Event::RangeReading(r) => Some(r.job_id),
            Event::Snapshot(s) => s.job.as_ref().map(|j| j.job_id),
            _ => None,
        }
    }

    /// The message as JSON text.
    pub fn to_json(&self) -> String {
        // Serialising these types cannot fail: no maps with non-string keys, no failing
        // `Serialize` impls; a non-finite float becomes `null`.
        serde_json::to_string(self).unwrap_or_else(|e| {
            format!(
                "{{\"type\":\"error\",\"error\":{{\"code\":\"encode\",\"message\":{:?}}}}}",
                e.to_string()
            )
        })
    }

    /// The message as a JSON value (for a reader that walks it by key, or a test that bends
    /// it).
    pub fn value(&self) -> Value {
        serde_json::to_value(self).unwrap_or(Value::Null)
    }

    /// A stream error for one client.
    pub fn error(code: &str, message: impl Into<String>) -> Event {
        Event::Error(StreamError {
            error: StreamErrorDetail {
                code: code.to_string(),
                message: message.into(),
            },
        })
    }
}

/// A message as the hub carries it: the event, its JSON text (serialised once, whoever reads
/// it), and its place in the hub's order (`seq`, rising from 1; the SSE event id).
#[derive(Debug)]
pub struct Published {
    pub seq: u64,
    /// Milliseconds since the Unix epoch when it was published.
    pub t_ms: i64,
    pub event: Event,
    pub json: String,
}

impl Published {
    /// The message as a JSON value, for a reader that walks it by key.
    pub fn value(&self) -> Value {
        serde_json::from_str(&self.json).unwrap_or(Value::Null)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_is_the_serde_tag() {
        let e = Event::Estop(Estop {
            latched: true,
            by: "op".into(),
        });
        let v: Value = serde_json::from_str(&e.to_json()).unwrap();
        assert_eq!(v["type"], "estop");
        assert_eq!(v["latched"], true);
        let back: Event = serde_json::from_value(v).unwrap();
        assert_eq!(back, e);
        assert_eq!(Event::KINDS.len(), schema::event_variants().len());
        for (kind, (name, _)) in Event::KINDS.iter().zip(schema::event_variants()) {
            assert_eq!(*kind, name);
        }
    }

    #[test]
    fn an_unknown_or_malformed_message_is_refused_with_its_reason() {
        let e = serde_json::from_str::<Event>(r#"{"type":"joint_state","t_s":1}"#).unwrap_err();
        assert!(e.to_string().contains("joints_rad"), "{e}");
        let e = serde_json::from_str::<Event>(r#"{"type":"teleport"}"#).unwrap_err();
        assert!(e.to_string().contains("teleport"), "{e}");
    }
}
