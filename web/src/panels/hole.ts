// The hole panel: the selected hole's row and column, status, estimate (tubesheet and base
// frames), σ, diameter, the model error when the scene carries the truth, and its history —
// the model versions whose change named it, from GET /api/v1/model/holes/{row}/{col}, fetched
// when the hole is selected and again when the model version moves on. A failed request is
// shown in the panel with the server's message, not hidden.
import { api } from '../api';
import { byId, fill, h, kv } from '../dom';
import { failure, isoShort, mm } from '../format';
import { holeName, MM_PER_M } from '../frames';
import type { HoleChange, HoleDetail, Scene } from '../types';
import type { Viewer } from '../viewer';
import type { Access } from './access';

type History = { version: number } & ({ state: 'loading' } | { state: 'ok'; changes: HoleChange[] } | { state: 'error'; message: string });

export class HolePanel {
  /** The selected hole: an index into the scene's hole arrays. */
  selected: number | null = null;
  private readonly histories = new Map<string, History>();
  private readonly el = byId('hole-info');

  constructor(
    private readonly viewer: Viewer,
    private readonly access: Access,
  ) {}

  /** Selects hole `i` (null: none) on the sheet and in the panel. */
  select(i: number | null): void {
    const scene = this.viewer.data;
    this.selected = i;
    this.viewer.tubesheet.select(i);
    this.viewer.invalidate();
    if (!scene || i === null || i < 0) {
      fill(this.el, h('span', { class: 'muted' }, 'Click a hole on the tubesheet.'));
      return;
    }
    fill(this.el, ...this.info(scene, i));
    void this.loadHistory(scene.tubesheet.holes.row[i], scene.tubesheet.holes.col[i], scene.model_version);
  }

  /** A new scene or model: the selection stays while the sheet still has the hole. */
  refresh(): void {
    const n = this.viewer.data?.tubesheet.holes.row.length ?? 0;
    this.select(this.selected !== null && this.selected >= n ? null : this.selected);
  }

  private info(scene: Scene, i: number): HTMLElement[] {
    const hs = scene.tubesheet.holes;
    const p = this.viewer.tubesheet.holeInBase(i);
    const xyz = (...v: number[]) => v.map((x) => (x * MM_PER_M).toFixed(1)).join(', ');
    const truth = scene.truth && i < scene.truth.holes.x_m.length ? scene.truth.holes : null;
    return [
      h('div', { class: 'hole-name', id: 'hole-name' }, holeName(hs.row[i], hs.col[i])),
      kv([
        ['row / column', `${hs.row[i]} / ${hs.col[i]}`],
        ['status', hs.status[i], { class: `st-${hs.status[i]}` }],
        ['estimate x, y', `${(hs.x_m[i] * MM_PER_M).toFixed(2)}, ${(hs.y_m[i] * MM_PER_M).toFixed(2)} mm (tubesheet)`],
        ['in base', `${xyz(p.x, p.y, p.z)} mm`],
        ['σ', mm(hs.sigma_m[i], 3)],
        ['diameter', mm(hs.diameter_m[i])],
        ['model error', truth && `${mm(Math.hypot(truth.x_m[i] - hs.x_m[i], truth.y_m[i] - hs.y_m[i]), 3)} (truth)`],
        ['history', this.history(hs.row[i], hs.col[i], scene.model_version), { id: 'hole-history' }],
      ]),
    ];
  }

  private history(row: number, col: number, version: number): HTMLElement {
    if (this.access.replay) return h('span', { class: 'muted' }, 'not kept in a replay (the recording carries the model updates)');
    const e = this.histories.get(`${row}/${col}`);
    if (!e || e.version !== version || e.state === 'loading') return h('span', { class: 'muted' }, 'loading…');
    if (e.state === 'error') return h('span', { class: 'st-plugged', id: 'hole-history-error' }, `history unavailable: ${e.message}`);
    if (!e.changes.length) return h('span', { class: 'muted' }, 'unchanged since the nominal model');
    return h(
      'ol',
      { class: 'history' },
      e.changes.map((c) =>
        h('li', { 'data-version': c.version }, `v${c.version} · ${c.change}${c.source ? ` · ${c.source}` : ''} `, h('span', { class: 'muted' }, isoShort(c.created))),
      ),
    );
  }

  private async loadHistory(row: number, col: number, version: number): Promise<void> {
    const key = `${row}/${col}`;
    const have = this.histories.get(key);
    if (this.access.replay || (have && have.version === version && have.state !== 'error')) return;
    this.histories.set(key, { version, state: 'loading' });
    const r = await api<HoleDetail>('GET', `/api/v1/model/holes/${row}/${col}`);
    const entry: History = !r.ok
      ? { version, state: 'error', message: failure(r) }
      : Array.isArray(r.data?.history)
        ? { version, state: 'ok', changes: r.data.history }
        : { version, state: 'error', message: 'the server answered without a history' };
    if (this.histories.get(key)?.version !== version) return; // a newer request took over
    this.histories.set(key, entry);
    const scene = this.viewer.data;
    const i = this.selected;
    if (scene && i !== null && scene.tubesheet.holes.row[i] === row && scene.tubesheet.holes.col[i] === col) {
      document.getElementById('hole-history')?.replaceChildren(this.history(row, col, scene.model_version));
    }
  }
}
