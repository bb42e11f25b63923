// The live link to the server: the WebSocket /api/v1/stream (auth as the first message when a
// token is known), reconnecting by itself with backoff and resynchronising from each new
// snapshot. A server without the stream still gives a working viewer: the client falls back to
// GET /api/v1/scene (the snapshot is the scene and its joints), watches /api/v1/health, and
// tries the stream again after an outage or a minute.
import type { JobEventBody, Scene, StreamMessage } from './types';
import { getToken } from './api';

export type LinkState = 'connecting' | 'live' | 'scene-only' | 'reconnecting';

export interface Snapshot {
  scene: Scene;
  urdf: string;
  joints_rad: number[];
  job: JobEventBody | null;
}

export interface LinkHandlers {
  snapshot(s: Snapshot): void;
  message(m: StreamMessage): void;
  state(s: LinkState, detail: string): void;
}

const BACKOFF_MIN_MS = 250;
const BACKOFF_MAX_MS = 5000;
const HEALTH_EVERY_MS = 2000;
const STREAM_RETRY_MS = 60000;

export class Link {
  state: LinkState = 'connecting';
  /** How many snapshots (stream or scene-only) have been applied. */
  syncs = 0;
  private ws: WebSocket | null = null;
  private attempt = 0;
  private timer: number | undefined;
  private lastStreamTry = 0;
  /** Whether a stream was ever live on this page: after an outage the stream is retried at the
   * backoff's pace, not once a minute (the scene alone came back first). */
  private streamedBefore = false;
  /** The stream route: the live one, or a replay session's. */
  private path = '/api/v1/stream';

  constructor(private readonly h: LinkHandlers) {}

  start(): void {
    this.connect();
  }

  /** Switches to another stream (a replay session's, or back to live) and resynchronises. */
  switchTo(path: string): void {
    this.path = path;
    const ws = this.ws;
    this.ws = null; // its close is not an outage
    ws?.close();
    window.clearTimeout(this.timer);
    this.attempt = 0;
    this.set('connecting', path);
    this.connect();
  }

  private set(state: LinkState, detail: string): void {
    this.state = state;
    this.h.state(state, detail);
  }

  private later(fn: () => void, ms: number): void {
    window.clearTimeout(this.timer);
    this.timer = window.setTimeout(fn, ms);
  }

  private backoff(): number {
    const ms = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** this.attempt);
    this.attempt++;
    return ms * (0.8 + 0.4 * Math.random());
  }

  private connect(): void {
    this.lastStreamTry = Date.now();
    const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}${this.path}`;
    let ws: WebSocket;
    try {
      ws = new WebSocket(url);
    } catch {
      this.sceneOnly();
      return;
    }
    this.ws = ws;
    let opened = false;
    let synced = false;
    ws.onopen = () => {
      opened = true;
      const t = getToken();
      if (t) ws.send(JSON.stringify({ type: 'auth', token: t }));
    };
    ws.onmessage = async (ev) => {
      let m: StreamMessage;
      try {
        m = JSON.parse(String(ev.data));
      } catch {
        return;
      }
      if (m.type === 'snapshot') {
        const urdf = await fetchText(m.scene.arm.urdf_url || '/api/v1/arm.urdf');
        if (urdf === null || this.ws !== ws) return;
        synced = true;
        this.streamedBefore = true;
        this.attempt = 0;
        this.syncs++;
        this.h.snapshot({ scene: m.scene, urdf, joints_rad: m.joints_rad, job: m.job });
        this.set('live', 'stream');
      } else if (synced) {
        this.h.message(m);
      }
    };
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (!opened) {
        // No stream here (not served yet, or the server is down): the scene alone.
        this.sceneOnly();
        return;
      }
      this.set('reconnecting', 'stream closed');
      this.later(() => this.connect(), this.backoff());
    };
  }

  /** The fallback without a stream: the scene from REST, then watch the server's health. */
  private async sceneOnly(): Promise<void> {
    const scene = await fetchJson<Scene>('/api/v1/scene');
    const urdf = scene ? await fetchText(scene.arm.urdf_url || '/api/v1/arm.urdf') : null;
    if (!scene || urdf === null) {
      this.set('reconnecting', 'server unreachable');
      this.later(() => this.connect(), this.backoff());
      return;
    }
    this.attempt = 0;
    this.syncs++;
    this.h.snapshot({ scene, urdf, joints_rad: scene.arm.joints_rad, job: null });
    this.set('scene-only', 'no stream: scene from REST');
    this.watchHealth();
  }

  private watchHealth(): void {
    this.later(async () => {
      const ok = (await fetchJson('/api/v1/health')) !== null;
      if (!ok) {
        this.set('reconnecting', 'server unreachable');
        this.later(() => this.connect(), this.backoff());
      } else if (Date.now() - this.lastStreamTry > (this.streamedBefore ? BACKOFF_MAX_MS : STREAM_RETRY_MS)) {
        this.connect();
      } else {
        this.watchHealth();
      }
    }, HEALTH_EVERY_MS);
  }
}

/** The bearer header for the server's read routes (every route but health needs a token). */
function authHeaders(): Record<string, string> {
  const t = getToken();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

async function fetchJson<T = unknown>(path: string): Promise<T | null> {
  try {
    const r = await fetch(path, { cache: 'no-store', headers: authHeaders() });
    return r.ok ? ((await r.json()) as T) : null;
  } catch {
    return null;
  }
}

async function fetchText(path: string): Promise<string | null> {
  try {
    const r = await fetch(path, { cache: 'no-store', headers: authHeaders() });
    return r.ok ? await r.text() : null;
  } catch {
    return null;
  }
}
