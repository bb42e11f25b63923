// The page: wires the 3-D viewer, the live link and the console panels (web/src/panels/, each
// owning its part of the page and its state) together, and exposes a small test hook on
// window.tubedock for the browser tests.
import './style.css';
import { Viewer, type ViewName } from './viewer';
import { Link, type Snapshot } from './stream';
import { api, getToken, initToken } from './api';
import { byId } from './dom';
import { ReplayMode } from './replay-mode';
import { Access } from './panels/access';
import { AuditPanel } from './panels/audit';
import { CommandsPanel } from './panels/commands';
import { showConnection } from './panels/connection';
import { PicksPanel } from './panels/docking-picks';
import { EstopPanel } from './panels/estop';
import { HolePanel } from './panels/hole';
import { JobPanel } from './panels/job';
import { JobHistoryPanel } from './panels/job-history';
import { LeasePanel } from './panels/lease';
import { MeasurePanel } from './panels/measure';
import { RecordingsPanel } from './panels/recordings';
import { SensorsPanel } from './panels/sensors';
import { SignInPanel } from './panels/signin';
import { TrajectoryPanel } from './panels/trajectory';
import { ViewControls } from './panels/view-controls';
import type { Health, StreamMessage } from './types';

initToken();
const canvas = byId<HTMLCanvasElement>('view');
const viewer = new Viewer(canvas);
let ready = false;

const access = new Access();
const measure = new MeasurePanel(viewer);
const view = new ViewControls(viewer, () => measure.placeLabel());
viewer.onCameraChange = () => measure.placeLabel();
const hole = new HolePanel(viewer, access);
const sensors = new SensorsPanel();
const history = new JobHistoryPanel(access);
new AuditPanel();
const estop = new EstopPanel(access);
const lease = new LeasePanel(access);
const job = new JobPanel(
  access,
  () => {
    trajectory.setCanAnswer(job.canAnswer);
    commands.refresh();
  },
  () => void history.reload(),
);
const trajectory = new TrajectoryPanel(viewer, (choice) => void job.answer(choice));
const picks = new PicksPanel(viewer, () => commands.refresh());
const commands = new CommandsPanel(viewer, access, picks, () => job.busy, () => void history.reload());

const link = new Link({
  snapshot: applySnapshot,
  message: onMessage,
  state: (s, detail) => showConnection(s, detail, access.replay),
});
const replay = new ReplayMode(access, link, () => {
  job.clear();
  hole.refresh();
});
new RecordingsPanel(
  (id) => void replay.open(id),
  () => !(access.replay && replay.session === null),
);
new SignInPanel(() => {
  access.setReadOnly(false);
  void history.reload();
  refreshCellState();
});

access.onChange(() => {
  commands.setReplay(access.replay);
  picks.setReplay(access.replay);
  commands.refresh();
  job.render();
  estop.render();
  lease.render();
});

/** The e-stop latch and the lease, which the snapshot does not carry: read over REST once the
 * page knows it watches a live cell (and again after every resync). */
function refreshCellState(): void {
  if (!replay.modeKnown || access.replay || !getToken()) return;
  void estop.refresh();
  void lease.refresh();
}

function applySnapshot(s: Snapshot): void {
  viewer.setScene(s.scene, s.urdf);
  viewer.setJoints(s.joints_rad);
  view.sceneChanged(s.scene);
  hole.refresh();
  picks.sceneChanged(s.scene);
  commands.setMoveForm(s.joints_rad);
  void job.resync(s.job);
  refreshCellState();
  ready = true;
}

// Each device's link, from the server's health every 2 s (a live cell's: a replay has none).
async function pollDevices(): Promise<void> {
  if (!access.replay) {
    const r = await api<Health>('GET', '/api/v1/health');
    if (r.ok && r.data?.devices) sensors.showDevices(r.data.devices);
  }
  setTimeout(() => void pollDevices(), 2000);
}
void pollDevices();

function onMessage(m: StreamMessage): void {
  switch (m.type) {
    case 'joint_state':
      viewer.setJoints(m.joints_rad);
      break;
    case 'model_update':
      viewer.setModel(m.scene_tubesheet);
      hole.refresh();
      picks.modelChanged();
      view.renderLegend();
      break;
    case 'range_reading':
      viewer.setBeams(m.beams);
      sensors.showTriad(m.beams);
      break;
    case 'camera_frame':
      sensors.showCamera(m);
      break;
    case 'trajectory':
      trajectory.show(m);
      break;
    case 'job_event':
      job.apply(m);
      break;
    // A replay stream carries the recording's latch and lease changes, not the live cell's.
    case 'estop':
      if (!access.replay) estop.apply({ latched: m.latched, by: m.by });
      break;
    case 'lease':
      if (!access.replay) lease.onMessage(m);
      break;
  }
}

// A click on the scene (not a drag): a measuring point, a docking-hole pick, the hole's panel.
let down: { x: number; y: number } | null = null;
canvas.addEventListener('pointerdown', (e) => (down = { x: e.clientX, y: e.clientY }));
canvas.addEventListener('pointerup', (e) => {
  if (!down || Math.hypot(e.clientX - down.x, e.clientY - down.y) > 5) return;
  const r = canvas.getBoundingClientRect();
  const hit = viewer.pick(e.clientX - r.left, e.clientY - r.top);
  if (measure.measuring) {
    if (hit) measure.click(hit.point);
    return;
  }
  if (picks.active && hit?.hole != null) picks.toggle(hit.hole);
  hole.select(hit?.hole ?? null);
});

// ---------------------------------------------------------------- start
commands.refresh();
estop.render();
link.start();
void replay.detect().then(refreshCellState);

// The browser tests' hook: read-only views of the state and a few helpers.
declare global {
  interface Window {
    tubedock: unknown;
  }
}
window.tubedock = {
  get ready() {
    return ready;
  },
  state: () => ({
    connection: link.state,
    syncs: link.syncs,
    modelVersion: viewer.data?.model_version ?? null,
    holes: viewer.tubesheet.holes?.count ?? 0,
    joints: viewer.arm?.joints() ?? [],
    selected: hole.selected,
    readOnly: access.readOnly,
    job: job.job,
    replay: access.replay,
    modeKnown: replay.modeKnown,
    replayStatus: replay.bar?.status ?? null,
    replayError: replay.bar?.error ?? null,
    session: replay.session,
    estopLatched: estop.latched,
    leaseHolder: lease.holderName,
  }),
  /** Page coordinates (CSS px) of hole R<row>C<col>, or null when absent or off screen. */
  holeScreen(row: number, col: number) {
    const i = viewer.tubesheet.indexOf(row, col);
    if (i < 0) return null;
    const s = viewer.project(viewer.tubesheet.holeInBase(i));
    if (!s) return null;
    const r = canvas.getBoundingClientRect();
    return { x: r.left + s.x, y: r.top + s.y };
  },
  setView: (v: ViewName) => viewer.setView(v),
  /** Selects hole R<row>C<col> as a click would; false when the sheet has no such hole. */
  selectHole(row: number, col: number) {
    const i = viewer.tubesheet.indexOf(row, col);
    if (i >= 0) hole.select(i);
    return i >= 0;
  },
  viewHole(row: number, col: number, distance_m = 0.3) {
    const i = viewer.tubesheet.indexOf(row, col);
    if (i >= 0) viewer.viewHole(i, distance_m);
    return i >= 0;
  },
  measureFrames: (ms: number) => viewer.measureFrames(ms),
  /** Feeds a stream message as if the server had sent it (tests of the panels without a stream). */
  inject: (m: StreamMessage) => onMessage(m),
};
