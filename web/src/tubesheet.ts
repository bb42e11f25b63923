// The tubesheet: its face (the model's plane, a half-disc cut at the divider), the outline of
// its thickness, every hole as one instance of ONE InstancedMesh (discs on the face, coloured by
// status or by σ), and the truth overlay (true hole centres on the true, bowed face). All of it
// lives under a group placed at base_from_tubesheet, so hole centres are tubesheet x, y (m).
import * as THREE from 'three';
import type { HoleStatus, SceneTruth, SceneTubesheet } from './types';
import { poseMatrix } from './frames';

export const STATUS_COLOURS: Record<HoleStatus, string> = {
  unknown: '#9aa3ad',
  open: '#2fbf71',
  plugged: '#e5484d',
  sleeved: '#3b82f6',
};

export type ColourMode = 'status' | 'sigma';

/** Disc depth below the face (m): in front of the face seen from below, hidden from above. */
const DISC_OFFSET_M = 0.0006;

export class TubesheetView {
  readonly group = new THREE.Group();
  readonly truthGroup = new THREE.Group();
  holes!: THREE.InstancedMesh;
  face!: THREE.Mesh;
  data!: SceneTubesheet;
  sigmaRange: [number, number] = [0, 0];
  private truthMarkers: THREE.InstancedMesh | null = null;
  private highlight: THREE.Mesh;
  private pickRings: THREE.Mesh[] = [];
  private pickGroup = new THREE.Group();
  private mode: ColourMode = 'status';

  constructor() {
    this.group.name = 'tubesheet';
    this.truthGroup.name = 'truth';
    this.truthGroup.visible = false;
    this.highlight = new THREE.Mesh(
      new THREE.RingGeometry(1.15, 1.6, 32),
      new THREE.MeshBasicMaterial({ color: '#ffd400', side: THREE.DoubleSide, depthTest: false }),
    );
    this.highlight.renderOrder = 10;
    this.highlight.visible = false;
    this.pickGroup.name = 'docking picks';
  }

  /** Builds (or rebuilds, on a model update) everything from the scene's tubesheet. */
  set(ts: SceneTubesheet): void {
    this.data = ts;
    for (const child of [...this.group.children]) {
      this.group.remove(child);
      disposeTree(child);
    }
    this.group.matrixAutoUpdate = true;
    poseMatrix(ts.base_from_tubesheet).decompose(this.group.position, this.group.quaternion, this.group.scale);

    // The face: the outline disc on the divider's side of the holes.
    const shape = faceShape(ts);
    this.face = new THREE.Mesh(
      new THREE.ShapeGeometry(shape, 96),
      new THREE.MeshLambertMaterial({
        color: '#aeb6bf',
        side: THREE.DoubleSide,
        polygonOffset: true,
        polygonOffsetFactor: 1,
        polygonOffsetUnits: 1,
      }),
    );
    this.face.name = 'tubesheet face';
    this.group.add(this.face);
    const slab = new THREE.ExtrudeGeometry(shape, { depth: ts.thickness_m, bevelEnabled: false, curveSegments: 96 });
    const edges = new THREE.LineSegments(
      new THREE.EdgesGeometry(slab, 20),
      new THREE.LineBasicMaterial({ color: '#5d6873' }),
    );
    slab.dispose();
    edges.name = 'tubesheet outline';
    this.group.add(edges);

    // Every hole: one InstancedMesh of unit quads cut to discs by an alpha mask (two triangles
    // a hole keeps thousands cheap even on software GL), scaled to each hole's radius.
    const n = ts.holes.row.length;
    this.holes = new THREE.InstancedMesh(
      new THREE.PlaneGeometry(2, 2),
      new THREE.MeshBasicMaterial({ side: THREE.DoubleSide, alphaMap: discMask(), alphaTest: 0.5 }),
      Math.max(n, 1),
    );
    this.holes.name = 'holes';
    this.holes.count = n;
    const m = new THREE.Matrix4();
    for (let i = 0; i < n; i++) {
      const r = ts.holes.diameter_m[i] / 2;
      m.makeScale(r, r, 1).setPosition(ts.holes.x_m[i], ts.holes.y_m[i], -DISC_OFFSET_M);
      this.holes.setMatrixAt(i, m);
    }
    this.holes.instanceMatrix.needsUpdate = true;
    const sig = ts.holes.sigma_m.filter((s) => Number.isFinite(s));
    this.sigmaRange = sig.length ? [Math.min(...sig), Math.max(...sig)] : [0, 0];
    this.applyColours();
    this.holes.computeBoundingSphere();
    this.group.add(this.holes);
    this.group.add(this.highlight);
    this.group.add(this.pickGroup);
  }

  setColourMode(mode: ColourMode): void {
    this.mode = mode;
    this.applyColours();
  }

  get colourMode(): ColourMode {
    return this.mode;
  }

  private applyColours(): void {
    if (!this.holes) return;
    const c = new THREE.Color();
    const h = this.data.holes;
    const [lo, hi] = this.sigmaRange;
    for (let i = 0; i < h.row.length; i++) {
      if (this.mode === 'status') c.set(STATUS_COLOURS[h.status[i]] ?? STATUS_COLOURS.unknown);
      else sigmaColour(hi > lo ? (h.sigma_m[i] - lo) / (hi - lo) : 0, c);
      this.holes.setColorAt(i, c);
    }
    if (this.holes.instanceColor) this.holes.instanceColor.needsUpdate = true;
  }

  /** Index of hole R<row>C<col>, or -1. */
  indexOf(row: number, col: number): number {
    const h = this.data?.holes;
    if (!h) return -1;
    for (let i = 0; i < h.row.length; i++) if (h.row[i] === row && h.col[i] === col) return i;
    return -1;
  }

  /** Centre of hole i in the base frame (on the model's face). */
  holeInBase(i: number): THREE.Vector3 {
    const h = this.data.holes;
    this.group.updateMatrixWorld();
    return new THREE.Vector3(h.x_m[i], h.y_m[i], 0).applyMatrix4(this.group.matrixWorld);
  }

  /**
   * The hole a ray (in the base frame) points at: the ray meets the face plane z = 0 of the
   * tubesheet frame, and the nearest hole centre within half a pitch wins. Returns the hole
   * index and the ray distance to the face, or null (ray parallel to the face, behind it, or
   * between holes).
   */
  pick(ray: THREE.Ray): { index: number; distance: number } | null {
    if (!this.data) return null;
    this.group.updateMatrixWorld();
    const inv = this.group.matrixWorld.clone().invert();
    const local = ray.clone().applyMatrix4(inv);
    if (Math.abs(local.direction.z) < 1e-9) return null;
    const t = -local.origin.z / local.direction.z;
    if (t <= 0) return null;
    const p = local.origin.clone().addScaledVector(local.direction, t);
    const h = this.data.holes;
    let best = -1;
    let bestD2 = (this.data.pitch_m / 2) ** 2;
    for (let i = 0; i < h.row.length; i++) {
      const d2 = (h.x_m[i] - p.x) ** 2 + (h.y_m[i] - p.y) ** 2;
      if (d2 < bestD2) {
        bestD2 = d2;
        best = i;
      }
    }
    if (best < 0) return null;
    const hit = p.applyMatrix4(this.group.matrixWorld);
    return { index: best, distance: hit.distanceTo(ray.origin) };
  }

  select(i: number | null): void {
    if (i === null || i < 0) {
      this.highlight.visible = false;
      return;
    }
    const h = this.data.holes;
    const r = h.diameter_m[i] / 2;
    this.highlight.position.set(h.x_m[i], h.y_m[i], -2 * DISC_OFFSET_M);
    this.highlight.scale.set(r, r, 1);
    this.highlight.visible = true;
  }

  /** Rings around the holes picked for docking. */
  showPicks(indices: number[], valid: boolean): void {
    for (const ring of this.pickRings) {
      this.pickGroup.remove(ring);
      ring.geometry.dispose();
      (ring.material as THREE.Material).dispose();
    }
    this.pickRings = [];
    const h = this.data.holes;
    for (const i of indices) {
      const r = h.diameter_m[i] / 2;
      const ring = new THREE.Mesh(
        new THREE.RingGeometry(r * 1.7, r * 2.2, 32),
        new THREE.MeshBasicMaterial({ color: valid ? '#00e5ff' : '#ff6b00', side: THREE.DoubleSide, depthTest: false }),
      );
      ring.renderOrder = 9;
      ring.position.set(h.x_m[i], h.y_m[i], -2 * DISC_OFFSET_M);
      this.pickGroup.add(ring);
      this.pickRings.push(ring);
    }
  }

  /** The truth overlay: true hole centres (small markers) on the true, bowed face. */
  setTruth(truth: SceneTruth | null): void {
    if (this.truthMarkers) {
      this.truthGroup.remove(this.truthMarkers);
      this.truthMarkers.geometry.dispose();
      (this.truthMarkers.material as THREE.Material).dispose();
      this.truthMarkers = null;
    }
    if (!truth) return;
    poseMatrix(truth.base_from_tubesheet).decompose(
      this.truthGroup.position,
      this.truthGroup.quaternion,
      this.truthGroup.scale,
    );
    const n = truth.holes.x_m.length;
    const markers = new THREE.InstancedMesh(
      new THREE.OctahedronGeometry(0.0025),
      new THREE.MeshBasicMaterial({ color: '#ff3df2', depthTest: false }),
      Math.max(n, 1),
    );
    markers.count = n;
    markers.renderOrder = 8;
    markers.name = 'true hole centres';
    const sag = sagFunction(truth.bow);
    const m = new THREE.Matrix4();
    for (let i = 0; i < n; i++) {
      const x = truth.holes.x_m[i];
      const y = truth.holes.y_m[i];
      m.makeTranslation(x, y, sag(x, y) - 0.001);
      markers.setMatrixAt(i, m);
    }
    markers.instanceMatrix.needsUpdate = true;
    markers.computeBoundingSphere();
    this.truthMarkers = markers;
    this.truthGroup.add(markers);
  }
}

let mask: THREE.DataTexture | null = null;
/** A disc as an alpha mask (green channel, as three's alphaMap reads it), made once. */
function discMask(): THREE.DataTexture {
  if (mask) return mask;
  const N = 64;
  const data = new Uint8Array(N * N * 4);
  for (let y = 0; y < N; y++)
    for (let x = 0; x < N; x++) {
      const d = Math.hypot(x + 0.5 - N / 2, y + 0.5 - N / 2) / (N / 2);
      const a = Math.round(255 * Math.max(0, Math.min(1, (1 - d) * N * 0.5 + 0.5)));
      data.set([a, a, a, 255], (y * N + x) * 4);
    }
  mask = new THREE.DataTexture(data, N, N);
  mask.magFilter = THREE.LinearFilter;
  mask.minFilter = THREE.LinearFilter;
  mask.needsUpdate = true;
  return mask;
}

/** The face outline: the disc of the channel head cut at the divider (tubesheet x, y). */
function faceShape(ts: SceneTubesheet): THREE.Shape {
  const [cx, cy] = ts.outline.center_xy_m;
  const r = ts.outline.radius_m;
  const s = Math.max(-1, Math.min(1, (ts.divider_y_m - cy) / r));
  const a0 = Math.asin(s);
  const shape = new THREE.Shape();
  shape.moveTo(cx + r * Math.cos(a0), cy + r * Math.sin(a0));
  shape.absarc(cx, cy, r, a0, Math.PI - a0, false);
  shape.closePath();
  return shape;
}

/**
 * The true face's sag z(x, y) in the truth tubesheet frame: a spherical cap of signed radius R
 * about the bow centre, sign(R)·ρ²/(|R| + √(R² − ρ²)), shifted so that z(0, 0) = 0 (the server's
 * sim::render::TrueFace). Flat (0) without a bow or where the sphere does not reach.
 */
export function sagFunction(bow: SceneTruth['bow']): (x: number, y: number) => number {
  if (!bow || Math.abs(bow.radius_m) < 0.01) return () => 0;
  const R = bow.radius_m;
  const [bx, by] = bow.center_xy_m;
  const cap = (rho2: number) => {
    const w2 = R * R - rho2;
    return w2 > 0 ? (Math.sign(R) * rho2) / (Math.abs(R) + Math.sqrt(w2)) : 0;
  };
  const z0 = cap(bx * bx + by * by);
  return (x, y) => cap((x - bx) ** 2 + (y - by) ** 2) - z0;
}

/** σ colour ramp, t in [0, 1]: green (well known) through yellow to red (uncertain). */
export function sigmaColour(t: number, out: THREE.Color): THREE.Color {
  const u = Math.max(0, Math.min(1, t));
  return out.setHSL((1 - u) * 0.33, 0.85, 0.5);
}

export function disposeTree(obj: THREE.Object3D): void {
  obj.traverse((o) => {
    const mesh = o as THREE.Mesh;
    if (mesh.geometry) mesh.geometry.dispose();
    const mat = mesh.material as THREE.Material | THREE.Material[] | undefined;
    if (Array.isArray(mat)) mat.forEach((x) => x.dispose());
    else if (mat) mat.dispose();
  });
}
