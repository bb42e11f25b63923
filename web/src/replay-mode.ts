// Watching a recording instead of the live cell: under `tubedock replay` (its health says
// hardware "replay"; control at /api/v1/replay), or in a replay session this page opened on a
// live server (POST /api/v1/recordings/{id}/replay; the link switches to the session's stream,
// and *back to live* ends it). Owns the replay bar and the session; the console goes watch-only
// through `Access`.
import { api } from './api';
import { byId } from './dom';
import { toast } from './notify';
import type { Access } from './panels/access';
import { ReplayBar } from './replay';
import type { Link } from './stream';
import type { Health, ReplaySessionOpened } from './types';

export interface Session {
  id: number;
  recording: number;
}

export class ReplayMode {
  bar: ReplayBar | null = null;
  /** A replay session this page opened on the live server (null under `tubedock replay`). */
  session: Session | null = null;
  /** Whether the page has asked the server whether it is a replay. */
  modeKnown = false;

  /** `onSwitch`: the page went from live to replay or back (the job shown belongs to the other). */
  constructor(
    private readonly access: Access,
    private readonly link: Link,
    private readonly onSwitch: () => void,
  ) {
    byId('replay-exit').addEventListener('click', () => this.leave(null));
  }

  /** `tubedock replay` says so in its health (hardware "replay"); a live server never does. */
  async detect(): Promise<void> {
    const r = await api<Health>('GET', '/api/v1/health');
    if (r.ok && r.data?.hardware === 'replay') await this.enter('/api/v1/replay');
    this.modeKnown = true;
  }

  /** Opens recording `id` in a replay session on this (live) server and watches it here. */
  async open(id: number): Promise<boolean> {
    const r = await api<ReplaySessionOpened>('POST', `/api/v1/recordings/${encodeURIComponent(String(id))}/replay`);
    if (!r.ok || !r.data) {
      this.access.report(`replay recording ${id}`, r);
      return false;
    }
    if (this.session) void api('DELETE', `/api/v1/replays/${this.session.id}`);
    const session = { id: r.data.session, recording: r.data.recording };
    this.session = session;
    this.link.switchTo(r.data.stream_url);
    const ok = await this.enter(r.data.control_url);
    if (this.bar) this.bar.onGone = (why) => this.leave(`replay session ended (${why})`);
    toast(`replaying recording ${id} (session ${session.id}), paused at its start`, 'ok');
    return ok;
  }

  /** Watches a recording: the replay bar on `control`, every commanding control hidden or off. */
  private async enter(control: string): Promise<boolean> {
    this.bar?.stop();
    const bar = new ReplayBar(control, (text) => toast(text, 'error', 9000));
    this.bar = bar;
    byId('replay-console-note').hidden = false;
    byId('replay-exit').hidden = this.session === null;
    this.access.setReplay(true);
    this.onSwitch();
    const ok = await bar.start();
    if (!ok) toast(bar.error ?? 'replay: no status', 'error', 15000);
    return ok;
  }

  /** Back from a replay session to the live cell (`why` null: the operator asked, so the
   * session is ended here; else it ended by itself). */
  private leave(why: string | null): void {
    if (!this.session) return;
    const ending = this.session;
    this.session = null;
    this.bar?.stop();
    this.bar = null;
    if (why === null) void api('DELETE', `/api/v1/replays/${ending.id}`);
    else toast(why, 'info', 9000);
    byId('replay-console-note').hidden = true;
    byId('replay-exit').hidden = true;
    this.access.setReplay(false);
    this.onSwitch();
    this.link.switchTo('/api/v1/stream');
  }
}
