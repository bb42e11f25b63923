// The page: wires the 3-D viewer, the live link and the console panels together, and exposes a
// small test hook on window.tubedock for the browser tests.
import './style.css';
import * as THREE from 'three';
import { Viewer, type ViewName } from './viewer';
import { Link, type LinkState, type Snapshot } from './stream';
import { api, getToken, initToken, setToken, type ApiResult } from './api';
import { checkPicks } from './picks';
import { ReplayBar } from './replay';
import { holeName, MM_PER_M, M_PER_IN } from './frames';
import { STATUS_COLOURS, type ColourMode } from './tubesheet';
import type { Beam, JobEvent, Scene, StreamMessage } from './types';

const $ = <T extends HTMLElement = HTMLElement>(id: string) => document.getElementById(id) as T;
const esc = (s: unknown) =>
  String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]!);
const mm = (m: number, digits = 2) => `${(m * MM_PER_M).toFixed(digits)} mm`;

initToken();
const canvas = $<HTMLCanvasElement>('view');
const viewer = new Viewer(canvas);

const ui = {
  selected: null as number | null,
  measuring: false,
  measurePts: [] as THREE.Vector3[],
  picking: false,
  picks: [] as number[],
  readOnly: false,
  job: null as JobEvent | null,
  trajectory: null as { joints_rad: number[][]; times_s: number[] } | null,
  trajT: 0,
  playing: false,
  ready: false,
  /** Served by `tubedock replay` (or a replay session): watch only. */
  replay: false,
  /** Whether the page has asked the server whether it is a replay. */
  modeKnown: false,
};

// ---------------------------------------------------------------- notifications
function toast(text: string, kind: 'info' | 'error' | 'ok' = 'info', ms = 6000): void {
  const el = document.createElement('div');
  el.className = `toast ${kind}`;
  el.textContent = text;
  $('toasts').appendChild(el);
  while ($('toasts').children.length > 5) $('toasts').firstElementChild!.remove();
  window.setTimeout(() => el.remove(), ms);
}

function reportApi(what: string, r: ApiResult): void {
  if (r.ok) return;
  if (r.status === 403) setReadOnly(true);
  toast(`${what}: ${r.error?.message ?? 'failed'}${r.status ? ` (${r.status})` : ''}`, 'error', 9000);
}

// ---------------------------------------------------------------- connection
const CONN_TEXT: Record<LinkState, string> = {
  connecting: 'connecting…',
  live: 'live',
  'scene-only': 'live · scene only',
  reconnecting: 'reconnecting…',
};
const link = new Link({
  snapshot: applySnapshot,
  message: onMessage,
  state(s, detail) {
    const el = $('conn');
    el.className = `pill conn-${s}`;
    el.textContent = ui.replay && s === 'live' ? 'streaming the recording' : CONN_TEXT[s];
    el.title = detail;
  },
});

function applySnapshot(s: Snapshot): void {
  viewer.setScene(s.scene, s.urdf);
  viewer.setJoints(s.joints_rad);
  $('truth-toggle').hidden = !s.scene.truth;
  if (!s.scene.truth) {
    $<HTMLInputElement>('truth').checked = false;
    viewer.setTruthVisible(false);
  } else viewer.setTruthVisible($<HTMLInputElement>('truth').checked);
  if (ui.selected !== null && ui.selected >= s.scene.tubesheet.holes.row.length) selectHole(null);
  else selectHole(ui.selected);
  if (!ui.picks.length) usePicks(siteIndices(s.scene));
  else usePicks(ui.picks.filter((i) => i < s.scene.tubesheet.holes.row.length));
  renderLegend();
  buildMoveForm(s.joints_rad);
  if (s.job) onJob(s.job);
  ui.ready = true;
}

function onMessage(m: StreamMessage): void {
  switch (m.type) {
    case 'joint_state':
      viewer.setJoints(m.joints_rad);
      break;
    case 'model_update':
      viewer.setModel(m.scene_tubesheet);
      selectHole(ui.selected);
      usePicks(ui.picks);
      renderLegend();
      break;
    case 'range_reading':
      viewer.setBeams(m.beams);
      renderTriad(m.beams);
      break;
    case 'camera_frame':
      renderCamera(m);
      break;
    case 'trajectory':
      showTrajectory(m);
      break;
    case 'job_event':
      onJob(m);
      break;
  }
}

// ---------------------------------------------------------------- holes, picking, measuring
function holeInfoHtml(scene: Scene, i: number): string {
  const h = scene.tubesheet.holes;
  const p = viewer.tubesheet.holeInBase(i);
  let truth = '';
  if (scene.truth && i < scene.truth.holes.x_m.length) {
    const e = Math.hypot(scene.truth.holes.x_m[i] - h.x_m[i], scene.truth.holes.y_m[i] - h.y_m[i]);
    truth = `<dt>model error</dt><dd>${mm(e, 3)} (truth)</dd>`;
  }
  return `<div class="hole-name" id="hole-name">${holeName(h.row[i], h.col[i])}</div>
    <dl class="kv">
      <dt>row / column</dt><dd>${h.row[i]} / ${h.col[i]}</dd>
      <dt>status</dt><dd class="st-${esc(h.status[i])}">${esc(h.status[i])}</dd>
      <dt>estimate x, y</dt><dd>${(h.x_m[i] * MM_PER_M).toFixed(2)}, ${(h.y_m[i] * MM_PER_M).toFixed(2)} mm (tubesheet)</dd>
      <dt>in base</dt><dd>${(p.x * MM_PER_M).toFixed(1)}, ${(p.y * MM_PER_M).toFixed(1)}, ${(p.z * MM_PER_M).toFixed(1)} mm</dd>
      <dt>σ</dt><dd>${mm(h.sigma_m[i], 3)}</dd>
      <dt>diameter</dt><dd>${mm(h.diameter_m[i])}</dd>
      ${truth}
      <dt>history</dt><dd id="hole-history">${historyHtml(h.row[i], h.col[i], scene.model_version)}</dd>
    </dl>`;
}

// A hole's history: the model versions whose change named it, from GET
// /api/v1/model/holes/{row}/{col}, fetched when the hole is selected and again when the model
// version moves on. A failure is shown in the panel (with the server's message), not hidden.
interface HoleChange {
  version: number;
  change: string;
  source: string | null;
  created: string;
}
type HistoryEntry = { version: number } & ({ state: 'loading' } | { state: 'ok'; changes: HoleChange[] } | { state: 'error'; message: string });
const histories = new Map<string, HistoryEntry>();

function historyHtml(row: number, col: number, version: number): string {
  if (ui.replay) return '<span class="muted">not kept in a replay (the recording carries the model updates)</span>';
  const e = histories.get(`${row}/${col}`);
  if (!e || e.version !== version || e.state === 'loading') return '<span class="muted">loading…</span>';
  if (e.state === 'error') return `<span class="st-plugged" id="hole-history-error">history unavailable: ${esc(e.message)}</span>`;
  if (!e.changes.length) return '<span class="muted">unchanged since the nominal model</span>';
  return `<ol class="history">${e.changes
    .map(
      (c) =>
        `<li data-version="${c.version}">v${c.version} · ${esc(c.change)}${c.source ? ` · ${esc(c.source)}` : ''} <span class="muted">${esc(c.created.replace('T', ' ').replace(/\.\d+/, ''))}</span></li>`,
    )
    .join('')}</ol>`;
}

async function loadHistory(row: number, col: number, version: number): Promise<void> {
  const key = `${row}/${col}`;
  const have = histories.get(key);
  if (ui.replay || (have && have.version === version && have.state !== 'error')) return;
  histories.set(key, { version, state: 'loading' });
  const r = await api<{ history?: HoleChange[] }>('GET', `/api/v1/model/holes/${row}/${col}`);
  const entry: HistoryEntry = !r.ok
    ? { version, state: 'error', message: `${r.error?.message ?? 'failed'}${r.status ? ` (${r.status})` : ''}` }
    : Array.isArray(r.data?.history)
      ? { version, state: 'ok', changes: r.data.history }
      : { version, state: 'error', message: 'the server answered without a history' };
  if (histories.get(key)?.version !== version) return; // a newer request took over
  histories.set(key, entry);
  const scene = viewer.data;
  const i = ui.selected;
  if (scene && i !== null && scene.tubesheet.holes.row[i] === row && scene.tubesheet.holes.col[i] === col) {
    const el = document.getElementById('hole-history');
    if (el) el.innerHTML = historyHtml(row, col, scene.model_version);
  }
}

function selectHole(i: number | null): void {
  const scene = viewer.data;
  ui.selected = i;
  viewer.tubesheet.select(i);
  viewer.invalidate();
  if (!scene || i === null || i < 0) {
    $('hole-info').innerHTML = '<span class="muted">Click a hole on the tubesheet.</span>';
    return;
  }
  $('hole-info').innerHTML = holeInfoHtml(scene, i);
  void loadHistory(scene.tubesheet.holes.row[i], scene.tubesheet.holes.col[i], scene.model_version);
}

function siteIndices(scene: Scene): number[] {
  return scene.tubesheet.docking_site.map((s) => viewer.tubesheet.indexOf(s.row, s.col)).filter((i) => i >= 0);
}

function usePicks(picks: number[]): void {
  const scene = viewer.data;
  ui.picks = picks;
  if (!scene) return;
  const check = checkPicks(scene, picks);
  viewer.tubesheet.showPicks(picks, check.valid);
  viewer.invalidate();
  const h = scene.tubesheet.holes;
  const names = picks.map((i) => holeName(h.row[i], h.col[i])).join(', ') || 'none';
  $('picks').innerHTML =
    `docking holes: <span class="mono">${esc(names)}</span>` +
    (check.valid ? ' <span class="st-valid">✓ valid</span>' : `<ul>${check.problems.map((p) => `<li class="st-plugged">${esc(p)}</li>`).join('')}</ul>`);
  refreshCommands();
}

function onPick(x: number, y: number): void {
  const hit = viewer.pick(x, y);
  if (ui.measuring) {
    if (!hit) return;
    if (ui.measurePts.length >= 2) ui.measurePts = [];
    ui.measurePts.push(hit.point);
    viewer.showMeasure(ui.measurePts);
    renderMeasure();
    return;
  }
  if (ui.picking && hit?.hole != null) {
    const at = ui.picks.indexOf(hit.hole);
    const next = at >= 0 ? ui.picks.filter((i) => i !== hit.hole) : [...ui.picks, hit.hole];
    usePicks(next);
  }
  selectHole(hit?.hole ?? null);
}

function renderMeasure(): void {
  const pts = ui.measurePts;
  const label = $('measure-label');
  if (pts.length < 2) {
    $('measure-info').textContent = pts.length ? 'Click the second point.' : 'Click two points.';
    label.hidden = true;
    return;
  }
  const d = pts[0].distanceTo(pts[1]);
  const delta = pts[1].clone().sub(pts[0]);
  $('measure-info').innerHTML = `<dl class="kv"><dt>distance</dt><dd id="measure-distance">${mm(d, 1)} (${(d / M_PER_IN).toFixed(3)} in)</dd>
    <dt>Δ base</dt><dd>${(delta.x * MM_PER_M).toFixed(1)}, ${(delta.y * MM_PER_M).toFixed(1)}, ${(delta.z * MM_PER_M).toFixed(1)} mm</dd></dl>`;
  placeMeasureLabel();
}

function placeMeasureLabel(): void {
  const pts = ui.measurePts;
  const label = $('measure-label');
  if (!ui.measuring || pts.length < 2) {
    label.hidden = true;
    return;
  }
  const mid = pts[0].clone().add(pts[1]).multiplyScalar(0.5);
  const s = viewer.project(mid);
  label.hidden = !s;
  if (s) {
    label.style.left = `${s.x + 8}px`;
    label.style.top = `${s.y - 8}px`;
    label.textContent = mm(pts[0].distanceTo(pts[1]), 1);
  }
}

let down: { x: number; y: number } | null = null;
canvas.addEventListener('pointerdown', (e) => (down = { x: e.clientX, y: e.clientY }));
canvas.addEventListener('pointerup', (e) => {
  if (!down || Math.hypot(e.clientX - down.x, e.clientY - down.y) > 5) return;
  const r = canvas.getBoundingClientRect();
  onPick(e.clientX - r.left, e.clientY - r.top);
});

// ---------------------------------------------------------------- toolbar
document.querySelectorAll<HTMLButtonElement>('button[data-view]').forEach((b) =>
  b.addEventListener('click', () => {
    viewer.setView(b.dataset.view as ViewName);
    placeMeasureLabel();
  }),
);
$<HTMLSelectElement>('colour-mode').addEventListener('change', (e) => {
  viewer.setColourMode((e.target as HTMLSelectElement).value as ColourMode);
  renderLegend();
});
$<HTMLInputElement>('truth').addEventListener('change', (e) => viewer.setTruthVisible((e.target as HTMLInputElement).checked));
$<HTMLInputElement>('measure').addEventListener('change', (e) => {
  ui.measuring = (e.target as HTMLInputElement).checked;
  $('measure-panel').hidden = !ui.measuring;
  if (!ui.measuring) {
    ui.measurePts = [];
    viewer.showMeasure([]);
  }
  renderMeasure();
});
viewer.onCameraChange = placeMeasureLabel;

function renderLegend(): void {
  const el = $('legend');
  if (viewer.tubesheet.colourMode === 'status') {
    el.innerHTML = Object.entries(STATUS_COLOURS)
      .map(([k, c]) => `<span><i style="background:${c}"></i>${k}</span>`)
      .join('');
  } else {
    const [lo, hi] = viewer.tubesheet.sigmaRange;
    el.innerHTML = `<span>σ ${(lo * MM_PER_M).toFixed(2)}</span><span class="ramp"></span><span>${(hi * MM_PER_M).toFixed(2)} mm</span>`;
  }
}

// ---------------------------------------------------------------- sensors
function renderTriad(beams: Beam[]): void {
  const rows = beams
    .map(
      (b) => `<tr><td>${b.sensor}</td><td class="mono">${b.range_m === null ? '—' : `${(b.range_m * MM_PER_M).toFixed(2)} mm`}</td>
        <td class="st-${esc(b.status)}">${esc(b.status)}</td><td>${esc(b.why)}</td></tr>`,
    )
    .join('');
  $('triad').querySelector('tbody')!.innerHTML = rows || '<tr><td colspan="4" class="muted">empty reading</td></tr>';
}

const CIRCLE_COLOURS: Record<string, string> = { ...STATUS_COLOURS, unknown: '#facc15' };
function renderCamera(m: Extract<StreamMessage, { type: 'camera_frame' }>): void {
  const img = new Image();
  img.onload = () => {
    const c = $<HTMLCanvasElement>('camera-image');
    c.width = m.width;
    c.height = m.height;
    const g = c.getContext('2d')!;
    g.drawImage(img, 0, 0, m.width, m.height);
    g.lineWidth = Math.max(1.5, m.width / 320);
    for (const k of m.circles) {
      g.strokeStyle = CIRCLE_COLOURS[k.status] ?? '#facc15';
      g.beginPath();
      // Pixel (0,0) is the centre of the top-left pixel: canvas coordinates are +0.5.
      g.arc(k.x + 0.5, k.y + 0.5, k.r, 0, 2 * Math.PI);
      g.stroke();
    }
    $('camera-info').textContent = `${m.width}×${m.height}, ${m.circles.length} circles detected`;
  };
  img.onerror = () => ($('camera-info').textContent = 'camera frame could not be decoded');
  img.src = `data:image/png;base64,${m.png_base64}`;
}

// ---------------------------------------------------------------- trajectory preview
function jointsAt(t: number): number[] | null {
  const tr = ui.trajectory;
  if (!tr || !tr.joints_rad.length) return null;
  const ts = tr.times_s;
  if (t <= ts[0]) return tr.joints_rad[0];
  for (let k = 1; k < ts.length; k++) {
    if (t <= ts[k]) {
      const u = ts[k] > ts[k - 1] ? (t - ts[k - 1]) / (ts[k] - ts[k - 1]) : 1;
      return tr.joints_rad[k - 1].map((a, j) => a + u * (tr.joints_rad[k][j] - a));
    }
  }
  return tr.joints_rad[tr.joints_rad.length - 1];
}

function trajDuration(): number {
  const ts = ui.trajectory?.times_s ?? [];
  return ts.length ? ts[ts.length - 1] : 0;
}

function seek(t: number): void {
  const T = trajDuration();
  ui.trajT = Math.max(0, Math.min(T, t));
  viewer.setGhost(jointsAt(ui.trajT));
  $<HTMLInputElement>('traj-seek').value = String(T > 0 ? Math.round((ui.trajT / T) * 1000) : 0);
  $('traj-time').textContent = `${ui.trajT.toFixed(2)} / ${T.toFixed(2)} s`;
}

function showTrajectory(m: Extract<StreamMessage, { type: 'trajectory' }>): void {
  if (m.joints_rad.length !== m.times_s.length || !m.joints_rad.length) {
    toast('trajectory message with no points or mismatched times: ignored', 'error');
    return;
  }
  ui.trajectory = { joints_rad: m.joints_rad, times_s: m.times_s };
  $('trajectory-panel').hidden = false;
  const c = m.check;
  $('traj-verdict').innerHTML =
    c.result === 'free'
      ? `<span class="st-free">collision-free</span>${c.min_clearance_m != null ? `, min clearance ${mm(c.min_clearance_m, 1)}` : ''}`
      : `<span class="st-collision">COLLISION</span>: ${esc(c.collision?.link)} hits ${esc(c.collision?.obstacle)}${c.t != null ? ` at t = ${c.t.toFixed(2)} s` : ''}`;
  viewer.setCheck(c);
  setPlaying(false);
  seek(c.result === 'collision' && c.t != null ? c.t : 0);
}

function setPlaying(on: boolean): void {
  ui.playing = on;
  $('traj-play').textContent = on ? 'pause' : 'play';
  if (!on) {
    viewer.setFrameHook(null);
    return;
  }
  if (ui.trajT >= trajDuration()) seek(0);
  let last = -1;
  viewer.setFrameHook((t) => {
    if (last >= 0) seek(ui.trajT + (t - last) / 1000);
    last = t;
    if (ui.trajT >= trajDuration()) setPlaying(false);
  });
}
$('traj-play').addEventListener('click', () => setPlaying(!ui.playing));
$<HTMLInputElement>('traj-seek').addEventListener('input', (e) => {
  setPlaying(false);
  seek((Number((e.target as HTMLInputElement).value) / 1000) * trajDuration());
});
$('traj-hide').addEventListener('click', () => {
  setPlaying(false);
  ui.trajectory = null;
  viewer.setGhost(null);
  viewer.setCheck(null);
  $('trajectory-panel').hidden = true;
});
$('traj-approve').addEventListener('click', () => answerPrompt('confirm'));
$('traj-reject').addEventListener('click', () => answerPrompt('cancel'));

// ---------------------------------------------------------------- console
function setReadOnly(on: boolean): void {
  ui.readOnly = on;
  $('readonly').hidden = !on;
  $('readonly').title = on ? 'the server refused a command (403): this token can watch but not command' : '';
  refreshCommands();
}

function refreshCommands(): void {
  const scene = viewer.data;
  const busy = ui.job !== null && !isFinal(ui.job.state);
  const picksValid = scene ? checkPicks(scene, ui.picks).valid : false;
  const set = (id: string, enabled: boolean, why: string) => {
    const b = $<HTMLButtonElement>(id);
    b.disabled = !enabled;
    b.title = enabled ? '' : why;
  };
  const base = canCommand() && !!scene;
  const why = ui.replay
    ? 'replay: nothing can be commanded'
    : ui.readOnly
      ? 'read-only: this token cannot command'
      : busy
        ? 'a job is running'
        : 'no scene yet';
  set('cmd-calibrate', base && !busy, why);
  set('cmd-autodock', base && !busy, why);
  set('cmd-undock', base && !busy, why);
  set('cmd-move', base && !busy, why);
  set('cmd-dock', base && !busy && picksValid, picksValid ? why : 'the docking holes picked are not valid (see below)');
}

/** Whether this page may send commands: not read-only, not watching a recording. */
const canCommand = () => !ui.readOnly && !ui.replay;

const isFinal = (s: string) => /^(succeeded|failed|cancelled|canceled|aborted|done|error)$/.test(s);

async function command(kind: string, params: Record<string, unknown>): Promise<void> {
  const r = await api<{ id?: string | number; job_id?: string | number }>('POST', '/api/v1/jobs', { kind, params });
  if (!r.ok) return reportApi(kind, r);
  const id = r.data?.id ?? r.data?.job_id;
  toast(`${kind} started${id != null ? ` (job ${id})` : ''}`, 'ok');
  void loadJobs();
}

/** `{site: [[row, col] × 4]}` for four picked holes (peg 1..4); none picked: the scenario's site. */
function siteParam(): { site?: [number, number][] } {
  const h = viewer.data!.tubesheet.holes;
  if (ui.picks.length === 0) return {};
  return { site: ui.picks.map((i): [number, number] => [h.row[i], h.col[i]]) };
}

$('cmd-calibrate').addEventListener('click', () => command('calibrate', {}));
$('cmd-autodock').addEventListener('click', () => command('autodock', siteParam()));
$('cmd-undock').addEventListener('click', () => command('undock', {}));
$('cmd-dock').addEventListener('click', () => {
  const check = checkPicks(viewer.data!, ui.picks);
  if (!check.valid) return toast(`dock refused: ${check.problems.join('; ')}`, 'error');
  void command('dock', siteParam());
});
$('cmd-move').addEventListener('click', () => {
  const q = [...document.querySelectorAll<HTMLInputElement>('#move-form input')].map((i) => THREE.MathUtils.degToRad(Number(i.value)));
  if (q.length !== 6 || q.some((v) => !Number.isFinite(v))) return toast('move: six joint angles in degrees, please', 'error');
  const a = viewer.data!.arm;
  const out = q.findIndex((v, j) => v < a.lower_rad[j] || v > a.upper_rad[j]);
  if (out >= 0) {
    return toast(
      `move refused: ${a.joint_names[out]} ${THREE.MathUtils.radToDeg(q[out]).toFixed(1)}° is outside ` +
        `[${THREE.MathUtils.radToDeg(a.lower_rad[out]).toFixed(1)}°, ${THREE.MathUtils.radToDeg(a.upper_rad[out]).toFixed(1)}°]`,
      'error',
    );
  }
  void command('move', { joints_rad: q });
});
$('estop').addEventListener('click', async () => {
  const r = await api('POST', '/api/v1/estop', {});
  if (r.ok) toast('E-STOP sent: the arm is stopping', 'ok');
  else if (r.status === 403) setReadOnly(true);
  if (!r.ok) toast(`E-STOP: ${r.error?.message ?? 'failed'}${r.status ? ` (${r.status})` : ''}`, 'error', 15000);
});
$<HTMLInputElement>('pick-mode').addEventListener('change', (e) => (ui.picking = (e.target as HTMLInputElement).checked));
$('pick-site').addEventListener('click', () => viewer.data && usePicks(siteIndices(viewer.data)));
$('pick-clear').addEventListener('click', () => usePicks([]));
$('move-current').addEventListener('click', () => viewer.arm && buildMoveForm(viewer.arm.joints()));

function buildMoveForm(q: number[]): void {
  $('move-form').innerHTML = q
    .map((v, j) => `<input type="number" step="0.5" title="joint ${j + 1} (deg)" value="${THREE.MathUtils.radToDeg(v).toFixed(1)}">`)
    .join('');
}

function renderSignin(): void {
  const t = getToken();
  $('signin').innerHTML = t
    ? `<span class="muted">signed in with token …${esc(t.slice(-4))}</span> <button id="signout" class="small">sign out</button>`
    : `<form id="signin-form" class="row"><input type="password" id="token-input" placeholder="API token" autocomplete="off"> <button class="small">sign in</button></form>`;
  if (t) $('signout').addEventListener('click', () => (setToken(null), setReadOnly(false), renderSignin()));
  else
    $('signin-form').addEventListener('submit', (ev) => {
      ev.preventDefault();
      setToken($<HTMLInputElement>('token-input').value);
      setReadOnly(false);
      renderSignin();
      void loadJobs();
    });
}

function onJob(e: JobEvent): void {
  ui.job = e;
  const pct = Math.round(Math.max(0, Math.min(1, e.progress ?? 0)) * 100);
  $('job').className = 'job';
  $('job').innerHTML = `<div><b>${esc(e.kind)}</b> job ${esc(e.job_id)} · <span class="st-${esc(e.state)}">${esc(e.state)}</span></div>
    <div>phase: <span id="job-phase">${esc(e.phase)}</span> · <span id="job-progress">${pct}%</span></div>
    <div class="bar"><div style="width:${pct}%"></div></div><div class="muted">${esc(e.message)}</div>
    ${isFinal(e.state) || ui.replay ? '' : `<button id="job-cancel" class="small"${canCommand() ? '' : ' disabled'}>cancel job</button>`}`;
  $('job-cancel')?.addEventListener('click', async () => {
    const r = await api('POST', `/api/v1/jobs/${encodeURIComponent(String(e.job_id))}/cancel`, {});
    if (!r.ok) reportApi('cancel', r);
    else toast(`cancel sent for job ${e.job_id}`, 'ok');
  });
  const p = $('prompt');
  if (e.prompt && !isFinal(e.state)) {
    p.hidden = false;
    p.innerHTML = `<div>${esc(e.prompt.text)}</div><div class="row">${e.prompt.choices
      .map((c) => `<button data-answer="${esc(c)}">${esc(c)}</button>`)
      .join('')}</div>`;
    p.querySelectorAll<HTMLButtonElement>('button[data-answer]').forEach((b) => {
      b.disabled = !canCommand();
      b.addEventListener('click', () => answerPrompt(b.dataset.answer!));
    });
  } else p.hidden = true;
  const canAnswer = !!e.prompt && !isFinal(e.state) && canCommand();
  $<HTMLButtonElement>('traj-approve').disabled = !canAnswer;
  $<HTMLButtonElement>('traj-reject').disabled = !canAnswer;
  if (isFinal(e.state) && !ui.replay) {
    toast(`${e.kind} ${e.state}${e.message ? `: ${e.message}` : ''}`, /succeeded|done/.test(e.state) ? 'ok' : 'error', 12000);
    void loadJobs();
  }
  refreshCommands();
}

async function answerPrompt(answer: string): Promise<void> {
  const e = ui.job;
  if (!e?.prompt) return;
  const r = await api('POST', `/api/v1/jobs/${encodeURIComponent(String(e.job_id))}/answer`, { accept: answer === 'confirm' });
  if (!r.ok) return reportApi('answer', r);
  $('prompt').hidden = true;
}

/** A table of whatever rows the server sends: an array, or the first array field of an object. */
function table(data: unknown, cols: string[]): string {
  const rows: Record<string, unknown>[] = Array.isArray(data)
    ? data
    : (Object.values((data as object) ?? {}).find(Array.isArray) as Record<string, unknown>[] | undefined) ?? [];
  if (!rows.length) return '<div class="muted">none</div>';
  const keys = cols.filter((c) => rows.some((r) => c in r));
  const use = keys.length ? keys : Object.keys(rows[0]).slice(0, 6);
  const cell = (v: unknown) => esc(typeof v === 'object' && v !== null ? JSON.stringify(v) : v);
  return `<div class="scroll"><table class="grid"><thead><tr>${use.map((k) => `<th>${esc(k)}</th>`).join('')}</tr></thead><tbody>${rows
    .map((r) => `<tr>${use.map((k) => `<td class="${k === 'state' || k === 'outcome' ? `st-${esc(r[k])}` : ''}">${cell(r[k])}</td>`).join('')}</tr>`)
    .join('')}</tbody></table></div>`;
}

async function loadJobs(): Promise<void> {
  if (!($('history-panel') as HTMLDetailsElement).open) return;
  const r = await api('GET', '/api/v1/jobs');
  $('jobs').innerHTML = r.ok
    ? table(r.data, ['id', 'kind', 'state', 'phase', 'created_at', 'finished_at', 'actor', 'message'])
    : `<div class="st-plugged">${esc(r.error?.message)}</div>`;
  if (r.status === 403) setReadOnly(true);
}

async function loadAudit(): Promise<void> {
  if (!($('audit-panel') as HTMLDetailsElement).open) return;
  const r = await api('GET', '/api/v1/audit');
  $('audit').innerHTML = r.ok
    ? table(r.data, ['time', 'at', 'actor', 'role', 'action', 'target', 'outcome', 'details'])
    : `<div class="st-plugged">${esc(r.error?.message)}</div>`;
}
$('history-panel').addEventListener('toggle', () => void loadJobs());
$('audit-panel').addEventListener('toggle', () => void loadAudit());
$('jobs-refresh').addEventListener('click', () => void loadJobs());
$('audit-refresh').addEventListener('click', () => void loadAudit());

// ---------------------------------------------------------------- replay
let replayBar: ReplayBar | null = null;
/** A replay session this page opened on the live server (null under `tubedock replay`). */
let session: { id: number; recording: number } | null = null;

function clearJob(): void {
  ui.job = null;
  $('job').className = 'job muted';
  $('job').textContent = 'No job.';
  $('prompt').hidden = true;
}

/** Watches a recording: the replay bar on `control`, every commanding control hidden or off. */
async function enterReplay(control: string): Promise<boolean> {
  replayBar?.stop();
  ui.replay = true;
  replayBar = new ReplayBar(control, (text) => toast(text, 'error', 9000));
  document.body.classList.add('replaying');
  for (const id of ['commands', 'pick-row', 'move-row']) $(id).hidden = true;
  $('replay-console-note').hidden = false;
  $('replay-exit').hidden = session === null;
  $<HTMLButtonElement>('estop').disabled = true;
  $('estop').title = 'replay: a recording has no arm to stop';
  ui.picking = false;
  $<HTMLInputElement>('pick-mode').checked = false;
  clearJob();
  refreshCommands();
  selectHole(ui.selected);
  const ok = await replayBar.start();
  if (!ok) toast(replayBar.error ?? 'replay: no status', 'error', 15000);
  return ok;
}

/** Opens recording `id` in a replay session on this (live) server and watches it here. */
async function openRecording(id: number): Promise<boolean> {
  const r = await api<{ session: number; recording: number; control_url: string; stream_url: string }>(
    'POST',
    `/api/v1/recordings/${encodeURIComponent(String(id))}/replay`,
  );
  if (!r.ok || !r.data) {
    reportApi(`replay recording ${id}`, r);
    return false;
  }
  if (session) void api('DELETE', `/api/v1/replays/${session.id}`);
  session = { id: r.data.session, recording: r.data.recording };
  link.switchTo(r.data.stream_url);
  const ok = await enterReplay(r.data.control_url);
  replayBar!.onGone = (why) => leaveReplay(`replay session ended (${why})`);
  toast(`replaying recording ${id} (session ${session.id}), paused at its start`, 'ok');
  return ok;
}

/** Back from a replay session to the live cell (ending the session unless it already has). */
function leaveReplay(why: string | null): void {
  if (!session) return;
  const ending = session;
  session = null;
  replayBar?.stop();
  replayBar = null;
  if (why === null) void api('DELETE', `/api/v1/replays/${ending.id}`);
  else toast(why, 'info', 9000);
  ui.replay = false;
  document.body.classList.remove('replaying');
  for (const id of ['commands', 'pick-row', 'move-row']) $(id).hidden = false;
  $('replay-console-note').hidden = true;
  $('replay-exit').hidden = true;
  $<HTMLButtonElement>('estop').disabled = false;
  $('estop').title = 'emergency stop: stops the arm now';
  clearJob();
  link.switchTo('/api/v1/stream');
  refreshCommands();
  selectHole(ui.selected);
}
$('replay-exit').addEventListener('click', () => leaveReplay(null));

async function loadRecordings(): Promise<void> {
  if (!($('recordings-panel') as HTMLDetailsElement).open) return;
  const r = await api<{ recordings: Record<string, unknown>[] }>('GET', '/api/v1/recordings?limit=50');
  if (!r.ok || !Array.isArray(r.data?.recordings)) {
    $('recordings').innerHTML = `<div class="st-plugged">${esc(r.error?.message ?? 'no list of recordings')}</div>`;
    return;
  }
  const rows = r.data.recordings;
  if (!rows.length) {
    $('recordings').innerHTML = '<div class="muted">none</div>';
    return;
  }
  const when = (ms: unknown) => (typeof ms === 'number' ? new Date(ms).toISOString().replace('T', ' ').slice(0, 19) : '—');
  const long = (a: unknown, b: unknown) => (typeof a === 'number' && typeof b === 'number' ? `${((b - a) / 1000).toFixed(0)} s` : '—');
  $('recordings').innerHTML = `<div class="scroll"><table class="grid"><thead><tr><th>id</th><th>started (UTC)</th><th>length</th><th>state</th><th>jobs</th><th></th></tr></thead><tbody>${rows
    .map((x) => {
      const open = x.state === 'open';
      const button = ui.replay && !session
        ? ''
        : `<button class="small" data-recording="${esc(x.id)}"${open ? ' disabled title="still being written: it can be replayed once closed"' : ''}>replay</button>`;
      return `<tr><td>${esc(x.id)}</td><td class="mono">${when(x.started_ms)}</td><td>${long(x.started_ms, x.ended_ms)}</td>
        <td class="st-${esc(x.state)}">${esc(x.state)}</td><td>${esc(Array.isArray(x.jobs) ? x.jobs.join(', ') : '')}</td><td>${button}</td></tr>`;
    })
    .join('')}</tbody></table></div>`;
  $('recordings').querySelectorAll<HTMLButtonElement>('button[data-recording]').forEach((b) =>
    b.addEventListener('click', () => void openRecording(Number(b.dataset.recording))),
  );
}
$('recordings-panel').addEventListener('toggle', () => void loadRecordings());
$('recordings-refresh').addEventListener('click', () => void loadRecordings());

/** `tubedock replay` says so in its health (hardware "replay"); a live server never does. */
async function detectReplay(): Promise<void> {
  const r = await api<{ hardware?: string }>('GET', '/api/v1/health');
  if (r.ok && r.data?.hardware === 'replay') await enterReplay('/api/v1/replay');
  ui.modeKnown = true;
}

// ---------------------------------------------------------------- start
renderSignin();
refreshCommands();
renderLegend();
link.start();
void detectReplay();

// The browser tests' hook: read-only views of the state and a few helpers.
declare global {
  interface Window {
    tubedock: unknown;
  }
}
window.tubedock = {
  get ready() {
    return ui.ready;
  },
  state: () => ({
    connection: link.state,
    syncs: link.syncs,
    modelVersion: viewer.data?.model_version ?? null,
    holes: viewer.tubesheet.holes?.count ?? 0,
    joints: viewer.arm?.joints() ?? [],
    selected: ui.selected,
    readOnly: ui.readOnly,
    job: ui.job,
    replay: ui.replay,
    modeKnown: ui.modeKnown,
    replayStatus: replayBar?.status ?? null,
    replayError: replayBar?.error ?? null,
    session,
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
    if (i >= 0) selectHole(i);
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
