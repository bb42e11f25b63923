// The replay bar: shown when the page watches a recording instead of a live cell — served by
// `tubedock replay FILE` (its one session, control at /api/v1/replay), or a replay session
// opened from a running server (POST /api/v1/recordings/{id}/replay; control at
// /api/v1/replays/{id}). Every replay route answers the same document: the session and,
// beside it, the playback status. The bar polls the control route's status (position,
// playing, speed, the jobs in the file with their phases) and sends play, pause, speed and seek
// to it; the stream itself is the ordinary one, so the 3-D scene and the panels follow the file
// exactly as they follow a live cell. Times on the wire are milliseconds since the Unix epoch
// (the file's log times).
import { api } from './api';

export interface ReplayEvent {
  t_ms: number;
  state: string;
  phase: string;
  message?: string;
}

export interface ReplayJob {
  job_id: number;
  kind: string;
  events: ReplayEvent[];
}

/** GET {control}: the session and where playback is. `jobs` is null until the server has read
 * the file's jobs. */
export interface ReplayStatus {
  session: number;
  /** The recording played; null under `tubedock replay FILE`. */
  recording: number | null;
  opened_by: string;
  clients: number;
  control_url: string;
  stream_url: string;
  file: string;
  indexed_from: 'summary' | 'scan';
  chunks: number;
  start_ms: number;
  end_ms: number;
  position_ms: number;
  playing: boolean;
  speed: number;
  ended: boolean;
  warning: string | null;
  damage: string | null;
  metadata: Record<string, string>;
  jobs: ReplayJob[] | { error: string } | null;
}

export const SPEEDS = [0.1, 0.25, 0.5, 1, 2, 5, 10];
const POLL_MS = 250;
const PHASE_COLOURS = ['#38bdf8', '#a78bfa', '#f59e0b', '#2fbf71', '#f472b6', '#facc15', '#22d3ee', '#fb923c'];

const $ = <T extends HTMLElement = HTMLElement>(id: string) => document.getElementById(id) as T;
const esc = (s: unknown) =>
  String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]!);

function colourOf(phase: string): string {
  let h = 0;
  for (const ch of phase) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
  return PHASE_COLOURS[h % PHASE_COLOURS.length];
}

/** `m:ss.s` of a duration in milliseconds. */
export function clock(ms: number): string {
  const s = Math.max(0, ms) / 1000;
  const m = Math.floor(s / 60);
  return `${m}:${(s - m * 60).toFixed(1).padStart(4, '0')}`;
}

/** A control route's answer, when it is a replay's document. */
function statusOf(d: unknown): ReplayStatus | null {
  const s = d as ReplayStatus | null;
  return s && typeof s.position_ms === 'number' ? s : null;
}

export class ReplayBar {
  status: ReplayStatus | null = null;
  /** The last control or status error, shown on the bar. */
  error: string | null = null;
  private timer: number | undefined;
  private dragging = false;
  private jobsDrawn = '';
  private stopped = false;
  /** Called once the control route answers 404: the session has ended. */
  onGone: ((why: string) => void) | null = null;

  /** `control`: the status/control route; `onError`: a notification for refused actions. */
  constructor(
    readonly control: string,
    private readonly onError: (text: string) => void,
  ) {
    $('replay-bar').hidden = false;
    $('replay-play').onclick = () => void this.send(this.status?.playing ? { action: 'pause' } : { action: 'play' });
    $<HTMLSelectElement>('replay-speed').innerHTML = SPEEDS.map((x) => `<option value="${x}">${x}×</option>`).join('');
    $<HTMLSelectElement>('replay-speed').onchange = (e) =>
      void this.send({ action: 'speed', speed: Number((e.target as HTMLSelectElement).value) });
    const seek = $<HTMLInputElement>('replay-seek');
    seek.oninput = () => {
      this.dragging = true;
      this.renderTime(Number(seek.value));
    };
    seek.onchange = () => {
      this.dragging = false;
      void this.seek(Number(seek.value));
    };
    $('replay-phases').onclick = (e) => {
      const t = (e.target as HTMLElement).dataset.t;
      if (t !== undefined) void this.seek(Number(t));
    };
  }

  /** Reads the status once (rejecting when the route is not a replay), then polls it. */
  async start(): Promise<boolean> {
    const ok = await this.poll();
    if (ok) this.schedule();
    return ok;
  }

  stop(): void {
    this.stopped = true;
    window.clearTimeout(this.timer);
    $('replay-bar').hidden = true;
  }

  private schedule(): void {
    window.clearTimeout(this.timer);
    if (!this.stopped) this.timer = window.setTimeout(() => void this.poll().then(() => this.schedule()), POLL_MS);
  }

  private async poll(): Promise<boolean> {
    const r = await api<ReplayStatus>('GET', this.control);
    const s = r.ok ? statusOf(r.data) : null;
    if (!s) {
      this.error = `replay status: ${r.error?.message ?? 'not a replay'}${r.status ? ` (${r.status})` : ''}`;
      this.renderError();
      if (r.status === 404 && !this.stopped) this.onGone?.(this.error);
      return false;
    }
    this.error = null;
    this.apply(s);
    return true;
  }

  /** Seeks to a file time (ms since the epoch), clamped to the recording. */
  async seek(t_ms: number): Promise<void> {
    const s = this.status;
    if (!s) return;
    await this.send({ action: 'seek', t_ms: Math.round(Math.max(s.start_ms, Math.min(s.end_ms, t_ms))) });
  }

  async send(body: Record<string, unknown>): Promise<boolean> {
    const r = await api<ReplayStatus>('POST', this.control, body);
    const s = r.ok ? statusOf(r.data) : null;
    if (!s) {
      const text = `replay ${String(body.action)}: ${r.error?.message ?? 'failed'}${r.status ? ` (${r.status})` : ''}`;
      this.error = text;
      this.renderError();
      this.onError(text);
      if (r.status === 404 && !this.stopped) this.onGone?.(text);
      return false;
    }
    this.error = null;
    this.apply(s);
    return true;
  }

  private apply(s: ReplayStatus): void {
    this.status = s;
    $('replay-play').textContent = s.playing ? 'pause' : s.ended ? 'replay' : 'play';
    const sel = $<HTMLSelectElement>('replay-speed');
    const best = SPEEDS.reduce((a, b) => (Math.abs(b - s.speed) < Math.abs(a - s.speed) ? b : a));
    if (document.activeElement !== sel) sel.value = String(best);
    const seek = $<HTMLInputElement>('replay-seek');
    seek.min = String(s.start_ms);
    seek.max = String(Math.max(s.end_ms, s.start_ms + 1));
    if (!this.dragging) {
      seek.value = String(s.position_ms);
      this.renderTime(s.position_ms);
    }
    $('replay-file').textContent = s.file.split('/').pop() ?? s.file;
    $('replay-file').title = [s.file, ...Object.entries(s.metadata ?? {}).map(([k, v]) => `${k}: ${v}`)].join('\n');
    this.renderPhases(s);
    this.renderError();
  }

  private renderTime(t_ms: number): void {
    const s = this.status;
    if (!s) return;
    const at = new Date(t_ms).toISOString().replace('T', ' ').replace(/\.\d+Z$/, ' UTC');
    $('replay-time').textContent = `${clock(t_ms - s.start_ms)} / ${clock(s.end_ms - s.start_ms)} · ${at}`;
    $('replay-cursor').style.left = `${this.frac(t_ms) * 100}%`;
  }

  private renderError(): void {
    const s = this.status;
    const notes = [this.error, s?.warning && `file: ${s.warning}`, s?.damage && `playback: ${s.damage}`].filter(Boolean);
    const el = $('replay-note');
    el.textContent = notes.join(' · ');
    el.hidden = notes.length === 0;
  }

  private frac(t_ms: number): number {
    const s = this.status;
    if (!s || s.end_ms <= s.start_ms) return 0;
    return Math.max(0, Math.min(1, (t_ms - s.start_ms) / (s.end_ms - s.start_ms)));
  }

  /** One segment per job phase, from its first event to the job's next one. */
  private renderPhases(s: ReplayStatus): void {
    const key = JSON.stringify([s.start_ms, s.end_ms, s.jobs]);
    if (key === this.jobsDrawn) return;
    this.jobsDrawn = key;
    const el = $('replay-phases');
    if (s.jobs === null) {
      el.innerHTML = '<span class="muted replay-phases-note">reading the jobs in the file…</span>';
      return;
    }
    if (!Array.isArray(s.jobs)) {
      el.innerHTML = `<span class="st-plugged replay-phases-note">${esc(s.jobs.error)}</span>`;
      return;
    }
    if (!s.jobs.length) {
      el.innerHTML = '<span class="muted replay-phases-note">no jobs in this recording</span>';
      return;
    }
    const parts: string[] = [];
    for (const job of s.jobs) {
      const ev = [...job.events].sort((a, b) => a.t_ms - b.t_ms);
      for (let k = 0; k < ev.length; k++) {
        // A phase lasts until the job's next event with another phase (or its last event).
        if (k > 0 && ev[k].phase === ev[k - 1].phase) continue;
        let end = k + 1;
        while (end < ev.length && ev[end].phase === ev[k].phase) end++;
        const t0 = ev[k].t_ms;
        const t1 = end < ev.length ? ev[end].t_ms : ev[ev.length - 1].t_ms;
        const left = this.frac(t0) * 100;
        const width = Math.max(0.4, (this.frac(t1) - this.frac(t0)) * 100);
        const title = `${job.kind} job ${job.job_id}: ${ev[k].phase || ev[k].state} (${ev[k].state}) at ${clock(t0 - s.start_ms)}`;
        parts.push(
          `<i class="phase" data-t="${t0}" data-job="${job.job_id}" data-phase="${esc(ev[k].phase)}" title="${esc(title)}" ` +
            `style="left:${left}%;width:${width}%;background:${colourOf(ev[k].phase || ev[k].state)}"></i>`,
        );
      }
    }
    el.innerHTML = parts.join('');
  }
}
