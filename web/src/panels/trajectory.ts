// The trajectory preview: a planned path (`trajectory` message) as a ghost arm with the
// collision check's verdict (the colliding link and the time of contact), scrubbable and
// playable at real time; *approve*/*reject* answer the job's prompt about it.
import { byId, fill, h } from '../dom';
import { mm } from '../format';
import { toast } from '../notify';
import type { TrajectoryMessage } from '../types';
import type { Viewer } from '../viewer';

export class TrajectoryPanel {
  private path: { joints_rad: number[][]; times_s: number[] } | null = null;
  private t_s = 0;
  private playing = false;
  private readonly panel = byId('trajectory-panel');
  private readonly seekBar = byId<HTMLInputElement>('traj-seek');

  /** `answer`: the operator's choice for the job's prompt (`confirm` or `cancel`). */
  constructor(
    private readonly viewer: Viewer,
    answer: (choice: string) => void,
  ) {
    byId('traj-play').addEventListener('click', () => this.setPlaying(!this.playing));
    this.seekBar.addEventListener('input', () => {
      this.setPlaying(false);
      this.seek((Number(this.seekBar.value) / 1000) * this.duration());
    });
    byId('traj-hide').addEventListener('click', () => this.hide());
    byId('traj-approve').addEventListener('click', () => answer('confirm'));
    byId('traj-reject').addEventListener('click', () => answer('cancel'));
  }

  show(m: TrajectoryMessage): void {
    if (m.joints_rad.length !== m.times_s.length || !m.joints_rad.length) {
      toast('trajectory message with no points or mismatched times: ignored', 'error');
      return;
    }
    this.path = { joints_rad: m.joints_rad, times_s: m.times_s };
    this.panel.hidden = false;
    const c = m.check;
    fill(
      byId('traj-verdict'),
      c.result === 'free'
        ? [h('span', { class: 'st-free' }, 'collision-free'), c.min_clearance_m != null && `, min clearance ${mm(c.min_clearance_m, 1)}`]
        : [
            h('span', { class: 'st-collision' }, 'COLLISION'),
            `: ${c.collision?.link} hits ${c.collision?.obstacle}${c.t != null ? ` at t = ${c.t.toFixed(2)} s` : ''}`,
          ],
    );
    this.viewer.setCheck(c);
    this.setPlaying(false);
    this.seek(c.result === 'collision' && c.t != null ? c.t : 0);
  }

  /** Whether *approve* and *reject* can answer a prompt now. */
  setCanAnswer(on: boolean): void {
    byId<HTMLButtonElement>('traj-approve').disabled = !on;
    byId<HTMLButtonElement>('traj-reject').disabled = !on;
  }

  private hide(): void {
    this.setPlaying(false);
    this.path = null;
    this.viewer.setGhost(null);
    this.viewer.setCheck(null);
    this.panel.hidden = true;
  }

  private duration(): number {
    const ts = this.path?.times_s ?? [];
    return ts.length ? ts[ts.length - 1] : 0;
  }

  /** The joints at time `t` (s), linear between waypoints; null without a path. */
  private jointsAt(t: number): number[] | null {
    const tr = this.path;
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

  private seek(t: number): void {
    const T = this.duration();
    this.t_s = Math.max(0, Math.min(T, t));
    this.viewer.setGhost(this.jointsAt(this.t_s));
    this.seekBar.value = String(T > 0 ? Math.round((this.t_s / T) * 1000) : 0);
    byId('traj-time').textContent = `${this.t_s.toFixed(2)} / ${T.toFixed(2)} s`;
  }

  private setPlaying(on: boolean): void {
    this.playing = on;
    byId('traj-play').textContent = on ? 'pause' : 'play';
    if (!on) {
      this.viewer.setFrameHook(null);
      return;
    }
    if (this.t_s >= this.duration()) this.seek(0);
    let last = -1;
    this.viewer.setFrameHook((t) => {
      if (last >= 0) this.seek(this.t_s + (t - last) / 1000);
      last = t;
      if (this.t_s >= this.duration()) this.setPlaying(false);
    });
  }
}
