// Measuring: with *measure* ticked, two clicks on the scene give their distance (mm and in) and
// the difference in the base frame, with a label at the midpoint that follows the camera.
import type * as THREE from 'three';
import { byId, fill, kv } from '../dom';
import { mm } from '../format';
import { M_PER_IN, MM_PER_M } from '../frames';
import type { Viewer } from '../viewer';

export class MeasurePanel {
  private on = false;
  private points: THREE.Vector3[] = [];
  private readonly info = byId('measure-info');
  private readonly label = byId('measure-label');

  constructor(private readonly viewer: Viewer) {
    const box = byId<HTMLInputElement>('measure');
    box.addEventListener('change', () => this.setOn(box.checked));
  }

  get measuring(): boolean {
    return this.on;
  }

  setOn(on: boolean): void {
    this.on = on;
    byId('measure-panel').hidden = !on;
    if (!on) {
      this.points = [];
      this.viewer.showMeasure([]);
    }
    this.render();
  }

  /** A click on the scene at `point` (base frame): the first or second point, or a new first. */
  click(point: THREE.Vector3): void {
    if (this.points.length >= 2) this.points = [];
    this.points.push(point);
    this.viewer.showMeasure(this.points);
    this.render();
  }

  private render(): void {
    const pts = this.points;
    if (pts.length < 2) {
      this.info.textContent = pts.length ? 'Click the second point.' : 'Click two points.';
      this.label.hidden = true;
      return;
    }
    const d = pts[0].distanceTo(pts[1]);
    const delta = pts[1].clone().sub(pts[0]);
    fill(
      this.info,
      kv([
        ['distance', `${mm(d, 1)} (${(d / M_PER_IN).toFixed(3)} in)`, { id: 'measure-distance' }],
        ['Δ base', `${[delta.x, delta.y, delta.z].map((v) => (v * MM_PER_M).toFixed(1)).join(', ')} mm`],
      ]),
    );
    this.placeLabel();
  }

  /** Keeps the distance label at the segment's midpoint on screen (after the camera moved). */
  placeLabel(): void {
    const pts = this.points;
    if (!this.on || pts.length < 2) {
      this.label.hidden = true;
      return;
    }
    const s = this.viewer.project(pts[0].clone().add(pts[1]).multiplyScalar(0.5));
    this.label.hidden = !s;
    if (s) {
      this.label.style.left = `${s.x + 8}px`;
      this.label.style.top = `${s.y - 8}px`;
      this.label.textContent = mm(pts[0].distanceTo(pts[1]), 1);
    }
  }
}
