// The docking-hole picks: with *pick docking holes* ticked a click on a hole adds or removes it
// (peg 1..4 in click order); *use docking site* takes the scenario's site, *clear* none. The
// picks are checked here before anything is sent (src/picks.ts), and the panel says why a pick
// is refused.
import { byId, fill, h } from '../dom';
import { holeName } from '../frames';
import { checkPicks, type PickCheck } from '../picks';
import type { Scene } from '../types';
import type { Viewer } from '../viewer';

export class PicksPanel {
  /** Hole indices, peg 1 first. */
  private picks: number[] = [];
  private picking = false;
  private readonly mode = byId<HTMLInputElement>('pick-mode');

  /** `onChange`: the picks (or their validity) changed. */
  constructor(
    private readonly viewer: Viewer,
    private readonly onChange: () => void,
  ) {
    this.mode.addEventListener('change', () => (this.picking = this.mode.checked));
    byId('pick-site').addEventListener('click', () => viewer.data && this.use(this.siteIndices(viewer.data)));
    byId('pick-clear').addEventListener('click', () => this.use([]));
  }

  /** Whether clicks on holes pick them. */
  get active(): boolean {
    return this.picking;
  }

  /** The checks on the current picks (invalid without a scene). */
  check(): PickCheck {
    const scene = this.viewer.data;
    return scene ? checkPicks(scene, this.picks) : { valid: false, problems: ['no scene yet'] };
  }

  /** `{site: [[row, col] × 4]}` for the picked holes (peg 1..4); none picked: `{}`, the
   * scenario's site. */
  siteParam(): { site?: [number, number][] } {
    const h = this.viewer.data?.tubesheet.holes;
    if (!h || this.picks.length === 0) return {};
    return { site: this.picks.map((i): [number, number] => [h.row[i], h.col[i]]) };
  }

  /** A click on hole `i` while picking: adds it, or removes it when picked. */
  toggle(i: number): void {
    this.use(this.picks.includes(i) ? this.picks.filter((k) => k !== i) : [...this.picks, i]);
  }

  /** A new scene: the scenario's site when nothing is picked, else the picks still on the sheet. */
  sceneChanged(scene: Scene): void {
    if (!this.picks.length) this.use(this.siteIndices(scene));
    else this.use(this.picks.filter((i) => i < scene.tubesheet.holes.row.length));
  }

  /** The model changed (statuses): check the picks again. */
  modelChanged(): void {
    this.use(this.picks);
  }

  /** Watching a recording: no picking. */
  setReplay(on: boolean): void {
    byId('pick-row').hidden = on;
    if (on) {
      this.picking = false;
      this.mode.checked = false;
    }
  }

  private siteIndices(scene: Scene): number[] {
    return scene.tubesheet.docking_site.map((s) => this.viewer.tubesheet.indexOf(s.row, s.col)).filter((i) => i >= 0);
  }

  private use(picks: number[]): void {
    const scene = this.viewer.data;
    this.picks = picks;
    if (!scene) return;
    const check = checkPicks(scene, picks);
    this.viewer.tubesheet.showPicks(picks, check.valid);
    this.viewer.invalidate();
    const hs = scene.tubesheet.holes;
    const names = picks.map((i) => holeName(hs.row[i], hs.col[i])).join(', ') || 'none';
    fill(
      byId('picks'),
      'docking holes: ',
      h('span', { class: 'mono' }, names),
      check.valid
        ? [' ', h('span', { class: 'st-valid' }, '✓ valid')]
        : h('ul', null, check.problems.map((p) => h('li', { class: 'st-plugged' }, p))),
    );
    this.onChange();
  }
}
