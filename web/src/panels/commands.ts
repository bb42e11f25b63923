// The console's commands: calibrate, autodock, dock (at the picked holes), undock, and move to
// the joint angles in the move form (degrees, checked against the arm's limits before sending).
// Each is a POST /api/v1/jobs; the buttons are off while a job runs, while read-only or in a
// replay, and dock also while the picks are invalid.
import * as THREE from 'three';
import { api } from '../api';
import { byId, fill, h } from '../dom';
import { toast } from '../notify';
import type { JobKind, JobRow, SubmitJob } from '../types';
import type { Viewer } from '../viewer';
import type { Access } from './access';
import type { PicksPanel } from './docking-picks';

const BUTTONS: [string, JobKind][] = [
  ['cmd-calibrate', 'calibrate'],
  ['cmd-autodock', 'autodock'],
  ['cmd-dock', 'dock'],
  ['cmd-undock', 'undock'],
  ['cmd-move', 'move'],
];

export class CommandsPanel {
  /** `busy`: whether a job is unfinished; `onSubmitted`: a job was accepted. */
  constructor(
    private readonly viewer: Viewer,
    private readonly access: Access,
    private readonly picks: PicksPanel,
    private readonly busy: () => boolean,
    private readonly onSubmitted: () => void,
  ) {
    byId('cmd-calibrate').addEventListener('click', () => void this.submit('calibrate', {}));
    byId('cmd-autodock').addEventListener('click', () => void this.submit('autodock', picks.siteParam()));
    byId('cmd-undock').addEventListener('click', () => void this.submit('undock', {}));
    byId('cmd-dock').addEventListener('click', () => {
      const check = picks.check();
      if (!check.valid) return toast(`dock refused: ${check.problems.join('; ')}`, 'error');
      void this.submit('dock', picks.siteParam());
    });
    byId('cmd-move').addEventListener('click', () => this.move());
    byId('move-current').addEventListener('click', () => viewer.arm && this.setMoveForm(viewer.arm.joints()));
  }

  /** Fills the move form with joint angles `q` (rad, shown in degrees). */
  setMoveForm(q: number[]): void {
    fill(
      byId('move-form'),
      q.map((v, j) => h('input', { type: 'number', step: '0.5', title: `joint ${j + 1} (deg)`, value: THREE.MathUtils.radToDeg(v).toFixed(1) })),
    );
  }

  /** Turns each button on or off (with the reason as its title). */
  refresh(): void {
    const scene = this.viewer.data;
    const busy = this.busy();
    const picksValid = this.picks.check().valid;
    const why = this.access.whyNot() ?? (busy ? 'a job is running' : 'no scene yet');
    const base = this.access.canCommand() && !!scene && !busy;
    for (const [id, kind] of BUTTONS) {
      const b = byId<HTMLButtonElement>(id);
      const enabled = base && (kind !== 'dock' || picksValid);
      b.disabled = !enabled;
      b.title = enabled ? '' : kind === 'dock' && base ? 'the docking holes picked are not valid (see below)' : why;
    }
  }

  /** Watching a recording: the commands are hidden. */
  setReplay(on: boolean): void {
    byId('commands').hidden = on;
    byId('move-row').hidden = on;
  }

  private move(): void {
    const q = [...document.querySelectorAll<HTMLInputElement>('#move-form input')].map((i) => THREE.MathUtils.degToRad(Number(i.value)));
    if (q.length !== 6 || q.some((v) => !Number.isFinite(v))) return toast('move: six joint angles in degrees, please', 'error');
    const a = this.viewer.data?.arm;
    if (!a) return;
    const deg = (r: number) => `${THREE.MathUtils.radToDeg(r).toFixed(1)}°`;
    const out = q.findIndex((v, j) => v < a.lower_rad[j] || v > a.upper_rad[j]);
    if (out >= 0) {
      return toast(`move refused: ${a.joint_names[out]} ${deg(q[out])} is outside [${deg(a.lower_rad[out])}, ${deg(a.upper_rad[out])}]`, 'error');
    }
    void this.submit('move', { joints_rad: q });
  }

  private async submit(kind: JobKind, params: SubmitJob['params']): Promise<void> {
    const body: SubmitJob = { kind, params };
    const r = await api<JobRow>('POST', '/api/v1/jobs', body);
    if (!r.ok) return this.access.report(kind, r);
    toast(`${kind} started${r.data ? ` (job ${r.data.id})` : ''}`, 'ok');
    this.onSubmitted();
  }
}
