// The toolbar's view controls: preset views, holes coloured by status or σ with the legend, and
// the truth overlay's toggle (shown only when the scene carries the truth).
import { byId, fill, h } from '../dom';
import { MM_PER_M } from '../frames';
import { STATUS_COLOURS, type ColourMode } from '../tubesheet';
import type { Scene } from '../types';
import type { Viewer, ViewName } from '../viewer';

export class ViewControls {
  private readonly truth = byId<HTMLInputElement>('truth');

  /** `onView`: the camera jumped to a preset. */
  constructor(
    private readonly viewer: Viewer,
    onView: () => void,
  ) {
    document.querySelectorAll<HTMLButtonElement>('button[data-view]').forEach((b) =>
      b.addEventListener('click', () => {
        viewer.setView(b.dataset.view as ViewName);
        onView();
      }),
    );
    const mode = byId<HTMLSelectElement>('colour-mode');
    mode.addEventListener('change', () => {
      viewer.setColourMode(mode.value as ColourMode);
      this.renderLegend();
    });
    this.truth.addEventListener('change', () => viewer.setTruthVisible(this.truth.checked));
    this.renderLegend();
  }

  /** A new scene: the truth toggle follows whether it has a truth. */
  sceneChanged(scene: Scene): void {
    byId('truth-toggle').hidden = !scene.truth;
    if (!scene.truth) this.truth.checked = false;
    this.viewer.setTruthVisible(!!scene.truth && this.truth.checked);
    this.renderLegend();
  }

  /** The legend of the hole colours (status colours, or the σ ramp's range). */
  renderLegend(): void {
    const el = byId('legend');
    if (this.viewer.tubesheet.colourMode === 'status') {
      fill(
        el,
        Object.entries(STATUS_COLOURS).map(([k, c]) => h('span', null, h('i', { style: { background: c } }), k)),
      );
    } else {
      const [lo, hi] = this.viewer.tubesheet.sigmaRange;
      fill(el, h('span', null, `σ ${(lo * MM_PER_M).toFixed(2)}`), h('span', { class: 'ramp' }), h('span', null, `${(hi * MM_PER_M).toFixed(2)} mm`));
    }
  }
}
