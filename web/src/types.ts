// The shapes the server sends: GET /api/v1/scene and the /api/v1/stream messages (web/PROTOCOL.md
// is the one description of both). Base frame z up; metres, radians, seconds.

export type Vec3 = [number, number, number];

/** `a_from_b`: maps b-coordinates into a. */
export interface Pose {
  translation: Vec3;
  rotation_xyzw: [number, number, number, number];
}

export type HoleStatus = 'unknown' | 'open' | 'plugged' | 'sleeved';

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

export interface Prompt {
  id: string;
  text: string;
  choices: string[];
}

export interface JobEvent {
  type: 'job_event';
  job_id: string | number;
  kind: string;
  state: string;
  phase: string;
  message: string;
  progress: number;
  prompt: Prompt | null;
}

export type BeamStatus = 'valid' | 'gross' | 'dropout';

export interface Beam {
  sensor: number;
  range_m: number | null;
  status: BeamStatus;
  why: string;
}

export interface CollisionCheck {
  result: 'free' | 'collision';
  min_clearance_m?: number;
  collision?: { link: string; obstacle: string; point_in_base: Vec3 };
  t?: number;
}

export type StreamMessage =
  | { type: 'snapshot'; scene: Scene; joints_rad: number[]; job: JobEvent | null }
  | { type: 'joint_state'; t_s: number; joints_rad: number[]; moving: boolean }
  | { type: 'model_update'; scene_tubesheet: SceneTubesheet }
  | { type: 'range_reading'; beams: Beam[] }
  | {
      type: 'camera_frame';
      png_base64: string;
      width: number;
      height: number;
      circles: { x: number; y: number; r: number; status: string }[];
    }
  | { type: 'trajectory'; joints_rad: number[][]; times_s: number[]; check: CollisionCheck }
  | JobEvent;
