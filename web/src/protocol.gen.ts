// Generated from server/protocol/ by `cargo test --lib protocol` with
// TUBEDOCK_WRITE_GENERATED=1; do not edit. The wire's description for people:
// web/PROTOCOL.md.

/**
 * The arm: its URDF's address, tip link, joint names and limits, and the joints now.
 */
export interface ArmScene {
  joint_names: string[];
  joints_rad: number[];
  lower_rad: number[];
  tip_link: string;
  upper_rad: number[];
  urdf_url: string;
}

/**
 * One beam of a triad reading.
 */
export interface Beam {
  /**
   * `null` on a dropout.
   */
  range_m: number | null;
  /**
   * 0, 1, 2.
   */
  sensor: number;
  status: BeamStatus;
  why: string;
}

/**
 * A beam's verdict.
 */
export type BeamStatus = "reading" | "valid" | "gross" | "dropout";

/**
 * The face's true bow: a spherical cap of signed radius `radius_m` centred at `center_xy_m`.
 */
export interface Bow {
  center_xy_m: number[];
  radius_m: number;
}

/**
 * The channel head's bowl: the hemisphere below `center`.
 */
export interface Bowl {
  center: number[];
  radius_m: number;
}

/**
 * `camera_frame`: an image (PNG, base64) with the detected circles.
 */
export interface CameraFrame {
  circles: Circle[];
  height: number;
  png_base64: string;
  width: number;
}

/**
 * The camera's nominal intrinsics.
 */
export interface CameraSpec {
  f_mm: number;
  /**
   * Width, height (px).
   */
  image_size: number[];
  pixel_size_mm: number[];
}

/**
 * A detected circle (px).
 */
export interface Circle {
  r: number;
  status: string;
  x: number;
  y: number;
}

/**
 * What a client sends on a stream.
 */
export type ClientMessage = {
  token: string;
  type: "auth";
};

/**
 * The divider plate's plane.
 */
export interface Divider {
  normal: number[];
  point: number[];
}

/**
 * The end effector, attached to `arm.tip_link`: the plate's face at `flange_from_plate` (the
 * plate extends along −z behind it); pegs along +z at `pegs_m` (plate x, y) with the radius
 * profile `peg_profile_m` = `[[distance from the tip, radius], ...]`, tip first; range sensors
 * on the face at `range_sensors_m` with beams along +z (cone full angle `range_beam_rad`); the
 * camera at `plate_from_camera` looking along its +z.
 */
export interface EndEffectorScene {
  camera: CameraSpec;
  flange_from_plate: Pose;
  peg_profile_m: number[][];
  pegs_m: number[][];
  plate_from_camera: Pose;
  plate_size_m: number[];
  plate_thickness_m: number;
  range_beam_rad: number;
  range_sensors_m: number[][];
}

/**
 * The channel head around the arm (base frame).
 */
export interface Environment {
  bowl: (Bowl | null);
  divider: (Divider | null);
  manway: (Manway | null);
  obstacles: Obstacle[];
}

/**
 * `estop`: the e-stop latch changed.
 */
export interface Estop {
  /**
   * Who pressed or reset it (token name).
   */
  by: string;
  latched: boolean;
}

/**
 * A hole by row and column (1-based), shown `R<row>C<col>`.
 */
export interface HoleRef {
  col: number;
  row: number;
}

/**
 * What is known of a hole.
 */
export type HoleStatus = "unknown" | "open" | "plugged" | "sleeved";

/**
 * The model's holes, columnar (all arrays of one length): row, col, centre in the tubesheet
 * frame (m), diameter (m), status, and the larger σ of the centre's covariance (m).
 */
export interface Holes {
  col: number[];
  diameter_m: number[];
  row: number[];
  sigma_m: number[];
  status: HoleStatus[];
  x_m: number[];
  y_m: number[];
}

/**
 * `job_event`: a change of a job — its state, the phase it is in, a message for people,
 * progress 0..1 when known, the open prompt if any, and the step's details.
 */
export interface JobEvent {
  /**
   * The step's details (as stored in the job's events).
   */
  data: Record<string, unknown>;
  job_id: number;
  /**
   * `move`, `autodock`, `dock`, `undock`, `calibrate`.
   */
  kind: string;
  message: string;
  /**
   * `queued`, `accepted`, `check`, `motion`, `prompt`, `finished`, ... (the procedure's steps).
   */
  phase: string;
  /**
   * 0..1; `null` when the step does not say.
   */
  progress: number | null;
  prompt: (Prompt | null);
  state: JobState;
}

/**
 * Where a job is. `queued` and `waiting_for_operator` before it runs (a scheduler's job waits
 * for the lease holder's acceptance; a running job waits again while a prompt is open),
 * `running`, then one of the final states.
 */
export type JobState = "queued" | "waiting_for_operator" | "running" | "succeeded" | "failed" | "cancelled" | "interrupted";

/**
 * `joint_state`: the arm's joint angles at simulator or hardware time `t_s`; at least 30 Hz
 * while the arm moves, and once when it stops.
 */
export interface JointState {
  /**
   * One angle per joint, rad.
   */
  joints_rad: number[];
  moving: boolean;
  t_s: number;
}

/**
 * `lease`: the control lease changed hands.
 */
export interface Lease {
  /**
   * Who made the change (a token name, or `system`).
   */
  by: string;
  event: LeaseChange;
  /**
   * Who holds the lease now.
   */
  holder: string | null;
}

/**
 * What happened to the control lease.
 */
export type LeaseChange = "acquire" | "take_over" | "release" | "expire" | "revoked";

/**
 * The manway opening.
 */
export interface Manway {
  center: number[];
  diameter_m: number;
}

/**
 * `model_update`: the tubesheet model changed (plane, holes, status, σ).
 */
export interface ModelUpdate {
  scene_tubesheet: TubesheetScene;
  version: number;
}

/**
 * A box obstacle in the channel head.
 */
export interface Obstacle {
  base_from_box: Pose;
  half_extents_m: number[];
  name: string;
}

/**
 * The tubesheet's outline disc (tubesheet frame).
 */
export interface Outline {
  center_xy_m: number[];
  radius_m: number;
}

/**
 * The fitted plane: height (m), roll and pitch (rad), and their 3×3 covariance, row-major.
 */
export interface Plane {
  covariance: number[];
  height_m: number;
  pitch_rad: number;
  roll_rad: number;
}

/**
 * A rigid transform: translation (m) and unit quaternion.
 */
export interface Pose {
  rotation_xyzw: number[];
  translation: number[];
}

/**
 * An open operator prompt: the job waits (`waiting_for_operator`) until the lease holder
 * answers `POST /api/v1/jobs/{id}/answer`.
 */
export interface Prompt {
  /**
   * `["confirm", "cancel"]`.
   */
  choices: string[];
  /**
   * Unique within the job (`p1`, `p2`, ...).
   */
  id: string;
  text: string;
}

/**
 * `range_reading`: one triad reading.
 */
export interface RangeReading {
  beams: Beam[];
  job_id: number;
  t_s: number;
}

/**
 * The whole scene.
 */
export interface Scene {
  arm: ArmScene;
  end_effector: EndEffectorScene;
  environment: Environment;
  model_version: number;
  truth: (TruthOverlay | null);
  tubesheet: TubesheetScene;
}

/**
 * `snapshot`: the whole state, sent to a client on connect and to resynchronise.
 */
export interface Snapshot {
  job: (JobEvent | null);
  joints_rad: number[];
  scene: Scene;
  t_s: number;
}

/**
 * An error told to one client before its stream is closed (never on the hub).
 */
export interface StreamError {
  error: StreamErrorDetail;
}

/**
 * `code` is a stable word (`unauthorized`, `forbidden`, ...); `message` is for people.
 */
export interface StreamErrorDetail {
  code: string;
  message: string;
}

/**
 * `trajectory`: a planned path before it runs, with the collision check's verdict;
 * `joints_rad` and `times_s` have one entry per waypoint (times rising from 0).
 */
export interface Trajectory {
  /**
   * `{"result":"free", "min_clearance_m", ...}` or `{"result":"collision", "collision":
   * {"link", "obstacle", "depth_m", ...}, "t", ...}` (the engine's `TrajectoryCheck`).
   */
  check: Record<string, unknown>;
  job_id: number;
  joints_rad: number[][];
  /**
   * What the motion is for (`approach`, `insert`, ...); `null` for a `move` job.
   */
  purpose: string | null;
  times_s: number[];
}

/**
 * The true hole centres (tubesheet frame, m), the same holes in the same order as the model's.
 */
export interface TrueHoles {
  x_m: number[];
  y_m: number[];
}

/**
 * The simulator's truth for the model-error overlay (simulation only): a plain value the
 * simulator builds at start-up. The true face is `z = sag(x, y) − sag(0, 0)` with
 * `sag = sign(R)·ρ²/(|R| + √(R² − ρ²))`, ρ the distance from the bow centre.
 */
export interface TruthOverlay {
  base_from_tubesheet: Pose;
  bow: (Bow | null);
  holes: TrueHoles;
}

/**
 * The tubesheet model. Tubesheet frame: origin at hole R1C1 on the face, z along the face
 * normal into the tubes.
 */
export interface TubesheetScene {
  base_from_tubesheet: Pose;
  cols: number;
  /**
   * The divider's line on the face (tubesheet y, m); the holes are on its +y side.
   */
  divider_y_m: number;
  /**
   * The four holes the pegs go into by default.
   */
  docking_site: HoleRef[];
  holes: Holes;
  outline: Outline;
  pitch_m: number;
  plane: Plane;
  rows: number;
  thickness_m: number;
}

/** Every message the server sends on a stream, tagged by `type`. */
export type Event =
  | ({ type: "snapshot" } & Snapshot)
  | ({ type: "joint_state" } & JointState)
  | ({ type: "job_event" } & JobEvent)
  | ({ type: "trajectory" } & Trajectory)
  | ({ type: "estop" } & Estop)
  | ({ type: "lease" } & Lease)
  | ({ type: "range_reading" } & RangeReading)
  | ({ type: "camera_frame" } & CameraFrame)
  | ({ type: "model_update" } & ModelUpdate)
  | ({ type: "error" } & StreamError)
;

/** Every `type` tag of an `Event`. */
export const EVENT_TYPES = ["snapshot", "joint_state", "job_event", "trajectory", "estop", "lease", "range_reading", "camera_frame", "model_update", "error"] as const;
