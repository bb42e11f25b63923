// Every shape the viewer reads from the server, in one place: GET /api/v1/scene, the
// /api/v1/stream messages and the REST bodies the console reads (web/PROTOCOL.md describes
// them). Written from what the server sends today (server/api/scene.rs, docking/mod.rs,
// docking/jobs.rs, docking/job_io.rs, api/jobs.rs, api/lease.rs, api/stream.rs, api/audit.rs,
// api/model.rs, api/recordings.rs, store/jobs.rs); the rest of the viewer imports protocol
// types from here only, so that this file can become a re-export of the types generated from
// the server's. Base frame z up; metres, radians, seconds.
import type { ReplayStatus } from './replay';
import type * as wire from './protocol.gen';

export type Vec3 = [number, number, number];

/** `a_from_b`: maps b-coordinates into a. */
export interface Pose {
  translation: Vec3;
  rotation_xyzw: [number, number, number, number];
}

// ---------------------------------------------------------------- the scene (GET /api/v1/scene)

export type HoleStatus = wire.HoleStatus;

/** Columnar so thousands of holes stay small; centres in the tubesheet frame. */
export interface Holes {
  row: number[];
  col: number[];
  x_m: number[];
  y_m: number[];
  diameter_m: number[];
  status: HoleStatus[];
  sigma_m: number[];
}

export interface HoleId {
  row: number;
  col: number;
}

export interface SceneTubesheet {
  base_from_tubesheet: Pose;
  plane: { height_m: number; roll_rad: number; pitch_rad: number; covariance: number[] };
  pitch_m: number;
  thickness_m: number;
  rows: number;
  cols: number;
  outline: { center_xy_m: [number, number]; radius_m: number };
  divider_y_m: number;
  holes: Holes;
  docking_site: HoleId[];
}

export interface Obstacle {
  name: string;
  base_from_box: Pose;
  half_extents_m: Vec3;
}

export interface SceneEnvironment {
  bowl: { center: Vec3; radius_m: number } | null;
  divider: { point: Vec3; normal: Vec3 } | null;
  manway: { center: Vec3; diameter_m: number } | null;
  obstacles: Obstacle[];
}

export interface EndEffectorSpec {
  flange_from_plate: Pose;
  plate_size_m: [number, number];
  plate_thickness_m: number;
  /** Peg axes on the plate face, plate x, y. */
  pegs_m: [number, number][];
  /** [distance from the tip along the axis, radius], tip first. */
  peg_profile_m: [number, number][];
  range_sensors_m: [number, number][];
  range_beam_rad: number;
  plate_from_camera: Pose;
  camera: { image_size: [number, number]; f_mm: number; pixel_size_mm: [number, number] };
}

export interface SceneArm {
  urdf_url: string;
  tip_link: string;
  joint_names: string[];
  lower_rad: number[];
  upper_rad: number[];
  joints_rad: number[];
}

export interface SceneTruth {
  base_from_tubesheet: Pose;
  bow: { center_xy_m: [number, number]; radius_m: number } | null;
  holes: { x_m: number[]; y_m: number[] };
}

export interface Scene {
  model_version: number;
  tubesheet: SceneTubesheet;
  environment: SceneEnvironment;
  end_effector: EndEffectorSpec;
  arm: SceneArm;
  truth: SceneTruth | null;
}

// ---------------------------------------------------------------- jobs

/** The runner's kinds (`docking::jobs::KINDS`). */
export type JobKind = 'move' | 'autodock' | 'dock' | 'undock' | 'calibrate';

/** A job's state (`protocol::JobState`); the last four end the job. */
export type JobState = wire.JobState;

/** The states that end a job: succeeded, failed, cancelled, or interrupted (the server stopped
 * while it ran; marked on the next start). */
export const FINAL_STATES: readonly JobState[] = ['succeeded', 'failed', 'cancelled', 'interrupted'];

/** Whether `state` ends a job. A state the viewer does not know is taken as unfinished. */
export function isFinal(state: string): boolean {
  return (FINAL_STATES as readonly string[]).includes(state);
}

/** A question to the operator; the console answers it with `{"accept": choice === "confirm"}`. */
export type Prompt = wire.Prompt;

/** A `job_event` without its tag (as `snapshot.job` would carry it). */
export interface JobEventBody {
  job_id: number;
  /** Empty when the runner failed a job before reading it. */
  kind: JobKind | '';
  state: JobState;
  phase: string;
  message: string;
  /** 0..1; `null` on a step that does not say. */
  progress: number | null;
  /** Set while the job waits for an answer (`waiting_for_operator`), else `null`. */
  prompt: Prompt | null;
  /** The step's details (e.g. the collision check). */
  data: unknown;
}

// ---------------------------------------------------------------- stream messages (server → client)

export type BeamStatus = wire.BeamStatus;

/** One range beam. The live server sends `reading` (the value as read; the filter's verdict is
 * in the job log) or `dropout`; `valid` and `gross` are the filter's verdicts as PROTOCOL.md
 * documents them. */
export interface Beam {
  sensor: number;
  range_m: number | null;
  status: BeamStatus;
  why: string;
}

export interface Collision {
  /** A URDF link, `plate`, `camera` or `peg 1`..`peg 4`. */
  link: string;
  obstacle: string;
  depth_m: number;
  point_in_base: Vec3;
}

/** `engine::collision::TrajectoryCheck`, tagged by `result`. */
export type CollisionCheck =
  | {
      result: 'free';
      min_clearance_m: number;
      closest_link: string;
      closest_obstacle: string;
      configurations_checked: number;
    }
  | {
      result: 'collision';
      collision: Collision;
      /** Time of the first contact on `times_s` (s), else the fractional waypoint index. */
      t: number;
      joints: number[];
      configurations_checked: number;
    };

export interface DetectedCircle {
  x: number;
  y: number;
  r: number;
  status: string;
}

export type LeaseEvent = wire.LeaseChange;

export interface SnapshotMessage {
  type: 'snapshot';
  scene: Scene;
  joints_rad: number[];
  t_s: number;
  /** The latest event of a job that has not ended, else `null`. */
  job: JobEventBody | null;
}

export interface JointStateMessage {
  type: 'joint_state';
  t_s: number;
  joints_rad: number[];
  moving: boolean;
}

export interface ModelUpdateMessage {
  type: 'model_update';
  version: number;
  scene_tubesheet: SceneTubesheet;
}

export interface RangeReadingMessage {
  type: 'range_reading';
  t_s: number;
  job_id: number;
  beams: Beam[];
}

/** The latest camera image with the detected circles (pixels). The live server does not publish
 * it today (the recorder's benchmark writes it); the viewer draws it when it comes. */
export interface CameraFrameMessage {
  type: 'camera_frame';
  png_base64: string;
  width: number;
  height: number;
  circles: DetectedCircle[];
}

export interface TrajectoryMessage {
  type: 'trajectory';
  job_id: number;
  /** What the path is for (the procedures name it; `null` for the runner's `move`). */
  purpose: string | null;
  joints_rad: number[][];
  times_s: number[];
  check: CollisionCheck;
}

export interface JobEventMessage extends JobEventBody {
  type: 'job_event';
}

/** The e-stop latch changed: pressed (`latched`), or reset by an operator. */
export interface EstopMessage {
  type: 'estop';
  latched: boolean;
  by: string;
}

/** The control lease changed hands; `holder` is the token name holding it now. */
export interface LeaseMessage {
  type: 'lease';
  event: LeaseEvent;
  by: string;
  holder: string | null;
}

/** Sent before the server closes a stream it refuses (4401). */
export interface StreamErrorMessage {
  type: 'error';
  error: ApiErrorBody['error'];
}

export type StreamMessage =
  | SnapshotMessage
  | JointStateMessage
  | ModelUpdateMessage
  | RangeReadingMessage
  | CameraFrameMessage
  | TrajectoryMessage
  | JobEventMessage
  | EstopMessage
  | LeaseMessage
  | StreamErrorMessage;

// ---------------------------------------------------------------- REST bodies the console reads

/** Every refusal: `{"error":{"code","message"}}`. */
export interface ApiErrorBody {
  error: { code: string; message: string };
}

/** `POST /api/v1/jobs`'s body. */
export interface SubmitJob {
  kind: JobKind;
  params: Record<string, unknown>;
}

/** A job as the store reads it back: `POST /api/v1/jobs` (202) and the entries of
 * `GET /api/v1/jobs`. Times are ISO-8601 UTC. */
export interface JobRow {
  id: number;
  kind: JobKind;
  state: JobState;
  params: unknown;
  /** Why it did not succeed. */
  reason: string | null;
  result: unknown;
  /** The token name that submitted it. */
  submitted_by: string;
  model_version: number | null;
  calibration_id: number | null;
  scenario_seed: number | null;
  created: string;
  started: string | null;
  finished: string | null;
}

/** `GET /api/v1/jobs`: a page, newest first. */
export interface JobList {
  jobs: JobRow[];
  next_cursor: number | null;
}

/** One step of a job (`GET /api/v1/jobs/{id}`'s `events`). */
export interface JobEventRow {
  /** 0: happened, not in the database yet. */
  id: number;
  time: string;
  phase: string;
  message: string;
  data: unknown;
}

/** `GET /api/v1/jobs/{id}`: the job with every event so far. */
export interface JobDetail extends JobRow {
  events: JobEventRow[];
}

/** `GET /api/v1/estop`. */
export interface EstopState {
  latched: boolean;
  by: string | null;
}

/** `POST /api/v1/estop`. */
export interface EstopPressed {
  estop: 'latched';
  by: string;
  running_job: number | null;
}

/** `DELETE /api/v1/estop`. */
export interface EstopCleared {
  estop: 'clear';
  was_latched: boolean;
}

export interface LeaseHolder {
  name: string;
  role: 'operator' | 'admin';
  since_ms: number;
  /** Whether the holder has a stream open. */
  connected: boolean;
  /** Seconds before the lease expires; `null` while the holder is connected. */
  expires_in_s: number | null;
  jobs: number[];
}

/** `GET /api/v1/lease` (and `POST`'s answer). */
export interface LeaseView {
  held: boolean;
  holder: LeaseHolder | null;
  timeout_s: number;
}

/** An audit row. */
export interface AuditRow {
  id: number;
  t_ms: number;
  /** ISO-8601 UTC. */
  time: string;
  actor: string;
  role: string | null;
  action: string;
  target: string | null;
  /** `ok`, or the refusal's status and code, e.g. `409 lease_held`. */
  outcome: string;
  details: unknown;
}

/** `GET /api/v1/audit`: a page, newest first. */
export interface AuditPage {
  entries: AuditRow[];
  next_cursor: number | null;
}

/** A model version that changed a hole. */
export interface HoleChange {
  version: number;
  change: string;
  source: string | null;
  created: string;
}

/** `GET /api/v1/model/holes/{row}/{col}`. */
export interface HoleDetail {
  row: number;
  col: number;
  name: string;
  status: HoleStatus;
  center_in_tubesheet_m: [number, number];
  offset_from_nominal_m: [number, number];
  covariance_m2: [[number, number], [number, number]];
  diameter_m: number;
  history: HoleChange[];
  model_version: number;
}

export type RecordingState = 'open' | 'closed' | 'recovered';

export interface RecordingRow {
  id: number;
  path: string;
  state: RecordingState;
  started_ms: number;
  ended_ms: number | null;
  size_bytes: number | null;
  sha256: string | null;
  jobs: number[];
  messages: number | null;
  note: string | null;
  file_url: string;
}

/** `GET /api/v1/recordings`. */
export interface RecordingList {
  recordings: RecordingRow[];
  next_cursor: number | null;
}

// The replay control's status is typed beside the replay bar that reads it.
export type { ReplayEvent, ReplayJob, ReplayStatus } from './replay';

/** `POST /api/v1/recordings/{id}/replay` (201): a replay session, paused at its start. */
export interface ReplaySessionOpened {
  session: number;
  recording: number;
  opened_by: string;
  clients: number;
  control_url: string;
  stream_url: string;
  status: ReplayStatus;
}

/** `GET /api/v1/health` (no token needed). */
export interface Health {
  status: 'ok' | 'degraded';
  reasons: { key: string; message: string; since_ms: number }[];
  motion_refused: boolean;
  version: string;
  db: string;
  /** `sim` or `serial`; `replay` under `tubedock replay`. */
  hardware: 'sim' | 'serial' | 'replay';
  /** Each device's link (`server/protocol`'s `Devices`). */
  devices: Devices;
  uptime_s: number;
}

/** One device's link state and error counters. */
export interface DeviceStatus {
  link: 'up' | 'down';
  /** Why the link is down (absent while up). */
  why?: string;
  last_frame_age_ms?: number;
  errors: Record<string, number>;
}

export interface Devices {
  arm: DeviceStatus;
  triad: DeviceStatus;
  camera: DeviceStatus;
}

// ---------------------------------------------------------------- checked against the server's types

// Compile-time checks against the types generated from the server's (`protocol.gen.ts`, from
// `server/protocol/`): every shape above that the stream carries has exactly the wire type's
// fields, each of the same or a narrower type (tuples where the server sends fixed-size
// arrays). `npm run build` (tsc) fails when the server's types change and these do not.
type Exact<Hand, Wire> = [Hand] extends [Wire]
  ? [keyof Hand] extends [keyof Wire]
    ? [keyof Wire] extends [keyof Hand]
      ? true
      : never
    : never
  : never;
type Body<M> = Omit<M, 'type'>;
const wireChecks: [
  Exact<Pose, wire.Pose>,
  Exact<Holes, wire.Holes>,
  Exact<SceneTubesheet, wire.TubesheetScene>,
  Exact<SceneEnvironment, wire.Environment>,
  Exact<EndEffectorSpec, wire.EndEffectorScene>,
  Exact<SceneArm, wire.ArmScene>,
  Exact<SceneTruth, wire.TruthOverlay>,
  Exact<Scene, wire.Scene>,
  Exact<JobEventBody, wire.JobEvent>,
  Exact<Beam, wire.Beam>,
  Exact<DetectedCircle, wire.Circle>,
  Exact<Body<SnapshotMessage>, wire.Snapshot>,
  Exact<Body<JointStateMessage>, wire.JointState>,
  Exact<Body<ModelUpdateMessage>, wire.ModelUpdate>,
  Exact<Body<RangeReadingMessage>, wire.RangeReading>,
  Exact<Body<CameraFrameMessage>, wire.CameraFrame>,
  Exact<Body<TrajectoryMessage>, wire.Trajectory>,
  Exact<Body<JobEventMessage>, wire.JobEvent>,
  Exact<Body<EstopMessage>, wire.Estop>,
  Exact<Body<LeaseMessage>, wire.Lease>,
  Exact<Body<StreamErrorMessage>, wire.StreamError>,
  Exact<StreamMessage['type'], wire.Event['type']>,
  Exact<wire.Event['type'], StreamMessage['type']>,
] = [true, true, true, true, true, true, true, true, true, true, true, true, true, true, true,
  true, true, true, true, true, true, true, true];
void wireChecks;
