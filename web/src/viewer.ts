// The 3-D CAD scene: renderer, camera and orbit controls, the arm (live and ghost), the
// tubesheet, the channel head; preset views, picking (holes and measurement points) and the
// trajectory ghost. The scene's world frame is the arm's base frame (z up, metres).
import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import type { Beam, CollisionCheck, Scene, SceneTubesheet } from './types';
import { TubesheetView, disposeTree, type ColourMode } from './tubesheet';
import { buildEnvironment } from './environment';
import { ArmView } from './arm';

export const BACKGROUND = '#161b22';

export type ViewName = 'overview' | 'camera' | 'below' | 'side';

export interface PickResult {
  point: THREE.Vector3;
  hole: number | null;
  object: string;
}

export class Viewer {
  readonly renderer: THREE.WebGLRenderer;
  readonly scene = new THREE.Scene();
  camera: THREE.PerspectiveCamera;
  controls: OrbitControls;
  readonly tubesheet = new TubesheetView();
  arm: ArmView | null = null;
  ghost: ArmView | null = null;
  private env: THREE.Group | null = null;
  private sceneData: Scene | null = null;
  private measureGroup = new THREE.Group();
  private collisionMarker: THREE.Mesh;
  private ghostHighlighted: THREE.Mesh[] = [];
  private ghostMat = new THREE.MeshStandardMaterial({
    color: '#7dd3fc',
    transparent: true,
    opacity: 0.35,
    depthWrite: false,
  });
  private hitMat = new THREE.MeshStandardMaterial({ color: '#ff2d2d', emissive: '#a00000', transparent: true, opacity: 0.85 });
  /** Called whenever the view moves (orbit, pan, zoom, preset). */
  onCameraChange: (() => void) | null = null;
  private dirty = true;
  private continuousUntil = 0;
  private frameHook: ((t: number) => void) | null = null;
  private urdf = '';

  constructor(readonly canvas: HTMLCanvasElement) {
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.renderer.localClippingEnabled = true;
    this.scene.background = new THREE.Color(BACKGROUND);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 50);
    this.camera.up.set(0, 0, 1);
    this.controls = this.makeControls();

    this.scene.add(new THREE.HemisphereLight('#dfe7f0', '#3a3f47', 1.6));
    const sun = new THREE.DirectionalLight('#ffffff', 1.6);
    sun.position.set(2, -3, -1.5);
    this.scene.add(sun);
    const fill = new THREE.DirectionalLight('#ffffff', 0.8);
    fill.position.set(-2, 2, 3);
    this.scene.add(fill);
    const axes = new THREE.AxesHelper(0.25);
    axes.name = 'base axes';
    this.scene.add(axes);

    this.scene.add(this.tubesheet.group, this.tubesheet.truthGroup, this.measureGroup);
    this.collisionMarker = new THREE.Mesh(
      new THREE.SphereGeometry(0.02, 16, 12),
      new THREE.MeshBasicMaterial({ color: '#ff2d2d', depthTest: false }),
    );
    this.collisionMarker.renderOrder = 12;
    this.collisionMarker.visible = false;
    this.scene.add(this.collisionMarker);

    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    const loop = (t: number) => {
      requestAnimationFrame(loop);
      this.frameHook?.(t);
      const damping = this.controls.update();
      if (this.dirty || damping || t < this.continuousUntil || this.frameHook) {
        this.dirty = false;
        this.renderer.render(this.scene, this.camera);
      }
    };
    requestAnimationFrame(loop);
  }

  private makeControls(): OrbitControls {
    const c = new OrbitControls(this.camera, this.canvas);
    c.enableDamping = true;
    c.dampingFactor = 0.15;
    c.screenSpacePanning = true;
    c.addEventListener('change', () => {
      this.invalidate();
      this.onCameraChange?.();
    });
    return c;
  }

  /** Asks for a render on the next frame (the loop renders only when something changed). */
  invalidate(): void {
    this.dirty = true;
  }

  /** Renders every frame for `ms` (animations, measurements). */
  animateFor(ms: number): void {
    this.continuousUntil = Math.max(this.continuousUntil, performance.now() + ms);
  }

  /** Called every animation frame while set (trajectory playback, frame-time measurement). */
  setFrameHook(hook: ((t: number) => void) | null): void {
    this.frameHook = hook;
    this.invalidate();
  }

  private resize(): void {
    const w = this.canvas.clientWidth || 1;
    const h = this.canvas.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.invalidate();
  }

  /** Builds the whole scene. The arm is rebuilt only when the URDF text changes. */
  setScene(scene: Scene, urdf: string): void {
    const first = this.sceneData === null;
    this.sceneData = scene;
    this.tubesheet.set(scene.tubesheet);
    this.tubesheet.setTruth(scene.truth);
    if (this.env) {
      this.scene.remove(this.env);
      disposeTree(this.env);
    }
    this.env = buildEnvironment(scene.environment, scene.tubesheet);
    this.scene.add(this.env);
    if (urdf !== this.urdf || !this.arm) {
      if (this.arm) this.scene.remove(this.arm.robot);
      if (this.ghost) this.scene.remove(this.ghost.robot);
      const a = scene.arm;
      this.arm = new ArmView(urdf, scene.end_effector, a.tip_link, a.joint_names);
      this.ghost = new ArmView(urdf, scene.end_effector, a.tip_link, a.joint_names, this.ghostMat);
      this.ghost.robot.visible = false;
      this.scene.add(this.arm.robot, this.ghost.robot);
      this.urdf = urdf;
    }
    this.arm.setJoints(scene.arm.joints_rad);
    if (first) this.setView('overview');
    this.invalidate();
  }

  setModel(ts: SceneTubesheet): void {
    if (!this.sceneData) return;
    this.sceneData.tubesheet = ts;
    const mode = this.tubesheet.colourMode;
    this.tubesheet.set(ts);
    this.tubesheet.setColourMode(mode);
    this.invalidate();
  }

  get data(): Scene | null {
    return this.sceneData;
  }

  setJoints(joints: number[]): void {
    this.arm?.setJoints(joints);
    this.invalidate();
  }

  setBeams(beams: Beam[]): void {
    this.arm?.effector.setBeams(beams);
    this.invalidate();
  }

  setColourMode(mode: ColourMode): void {
    this.tubesheet.setColourMode(mode);
    this.invalidate();
  }

  setTruthVisible(on: boolean): void {
    this.tubesheet.truthGroup.visible = on;
    this.invalidate();
  }

  /** The docking site's centre (base frame), where the views aim. */
  private siteCentre(): THREE.Vector3 {
    const ts = this.tubesheet;
    const site = this.sceneData?.tubesheet.docking_site ?? [];
    const pts = site.map((h) => ts.indexOf(h.row, h.col)).filter((i) => i >= 0).map((i) => ts.holeInBase(i));
    if (!pts.length) return new THREE.Vector3(0.5, 0, 1);
    return pts.reduce((a, b) => a.add(b), new THREE.Vector3()).multiplyScalar(1 / pts.length);
  }

  setView(name: ViewName): void {
    const site = this.siteCentre();
    let pos: THREE.Vector3;
    let target: THREE.Vector3;
    let up = new THREE.Vector3(0, 0, 1);
    let fov = 45;
    switch (name) {
      case 'camera': {
        const cam = this.arm?.effector.camera;
        if (!cam) return;
        cam.updateWorldMatrix(true, false);
        const m = cam.matrixWorld;
        pos = new THREE.Vector3().setFromMatrixPosition(m);
        const z = new THREE.Vector3().setFromMatrixColumn(m, 2).normalize();
        up = new THREE.Vector3().setFromMatrixColumn(m, 1).normalize().negate(); // image y is down
        target = pos.clone().addScaledVector(z, 0.3);
        const c = this.sceneData!.end_effector.camera;
        fov = THREE.MathUtils.radToDeg(2 * Math.atan(((c.image_size[1] / 2) * c.pixel_size_mm[1]) / c.f_mm));
        break;
      }
      case 'below':
        target = site.clone();
        pos = site.clone().add(new THREE.Vector3(0, -0.02, -1.4));
        up = new THREE.Vector3(0, 1, 0);
        break;
      case 'side':
        target = new THREE.Vector3(0.45, 0, 0.7);
        pos = new THREE.Vector3(0.45, 3.9, 0.75);
        break;
      default:
        target = new THREE.Vector3(0.5, 0.1, 0.8);
        pos = new THREE.Vector3(-1.6, 2.9, -0.45);
    }
    this.placeCamera(pos, target, up, fov);
  }

  /** Looks at hole i from `distance_m` below the face, along the face normal (tubesheet +y up). */
  viewHole(i: number, distance_m: number): void {
    const ts = this.tubesheet.group;
    ts.updateMatrixWorld();
    const target = this.tubesheet.holeInBase(i);
    const normal = new THREE.Vector3().setFromMatrixColumn(ts.matrixWorld, 2).normalize();
    const up = new THREE.Vector3().setFromMatrixColumn(ts.matrixWorld, 1).normalize();
    this.placeCamera(target.clone().addScaledVector(normal, -distance_m), target, up, 45);
  }

  private placeCamera(pos: THREE.Vector3, target: THREE.Vector3, up: THREE.Vector3, fov: number): void {
    this.controls.dispose();
    this.camera.up.copy(up);
    this.camera.fov = fov;
    this.camera.position.copy(pos);
    this.camera.lookAt(target);
    this.camera.updateProjectionMatrix();
    this.controls = this.makeControls();
    this.controls.target.copy(target);
    this.controls.update();
    this.invalidate();
    this.onCameraChange?.();
  }

  private raycaster = new THREE.Raycaster();

  /** Ray through a canvas pixel (CSS px from the canvas's top-left), base frame. */
  rayAt(x: number, y: number): THREE.Ray {
    const ndc = new THREE.Vector2((x / this.canvas.clientWidth) * 2 - 1, -(y / this.canvas.clientHeight) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    return this.raycaster.ray.clone();
  }

  /**
   * What a click at canvas pixel (x, y) hits: the nearest solid object (arm, end effector,
   * obstacles, the face), with holes found analytically on the face (a hole snaps the point to
   * its centre); the bowl and divider count only when nothing else is hit.
   */
  pick(x: number, y: number): PickResult | null {
    const ray = this.rayAt(x, y);
    this.raycaster.ray.copy(ray);
    const solids: THREE.Object3D[] = [];
    const soft: THREE.Object3D[] = [];
    if (this.arm) solids.push(this.arm.robot);
    if (this.env) for (const c of this.env.children) (/bowl|divider/.test(c.name) ? soft : solids).push(c);
    solids.push(this.tubesheet.face);
    const hits = this.raycaster
      .intersectObjects(solids, true)
      .filter((h) => (h.object as THREE.Mesh).isMesh && !h.object.userData.noPick && h.object.visible);
    const hole = this.tubesheet.pick(ray);
    const solid = hits[0];
    if (hole && (!solid || hole.distance <= solid.distance + 1e-4)) {
      return { point: this.tubesheet.holeInBase(hole.index), hole: hole.index, object: 'hole' };
    }
    if (solid) return { point: solid.point.clone(), hole: null, object: nameOf(solid.object) };
    const back = this.raycaster.intersectObjects(soft, true)[0];
    if (back) return { point: back.point.clone(), hole: null, object: nameOf(back.object) };
    return null;
  }

  /** Screen position (CSS px, canvas-relative) of a base-frame point; null when behind the camera. */
  project(p: THREE.Vector3): { x: number; y: number } | null {
    const v = p.clone().project(this.camera);
    if (v.z < -1 || v.z > 1) return null;
    return { x: ((v.x + 1) / 2) * this.canvas.clientWidth, y: ((1 - v.y) / 2) * this.canvas.clientHeight };
  }

  /** Draws the measurement: points and, with two, the segment between them. */
  showMeasure(points: THREE.Vector3[]): void {
    for (const c of [...this.measureGroup.children]) {
      this.measureGroup.remove(c);
      disposeTree(c);
    }
    for (const p of points) {
      const dot = new THREE.Mesh(
        new THREE.SphereGeometry(0.006, 12, 8),
        new THREE.MeshBasicMaterial({ color: '#ffd400', depthTest: false }),
      );
      dot.renderOrder = 11;
      dot.position.copy(p);
      this.measureGroup.add(dot);
    }
    if (points.length === 2) {
      const line = new THREE.Line(
        new THREE.BufferGeometry().setFromPoints(points),
        new THREE.LineBasicMaterial({ color: '#ffd400', depthTest: false }),
      );
      line.renderOrder = 11;
      this.measureGroup.add(line);
    }
    this.invalidate();
  }

  /** Shows the ghost at joints `q`, or hides it with null. */
  setGhost(q: number[] | null): void {
    if (!this.ghost) return;
    this.ghost.robot.visible = q !== null;
    if (q) this.ghost.setJoints(q);
    this.invalidate();
  }

  /** Marks the check's verdict on the ghost: the colliding link in red and the contact point. */
  setCheck(check: CollisionCheck | null): void {
    for (const m of this.ghostHighlighted) m.material = this.ghostMat;
    this.ghostHighlighted = [];
    this.collisionMarker.visible = false;
    if (check?.result === 'collision' && check.collision && this.ghost) {
      for (const m of this.ghost.linkMeshes(check.collision.link)) {
        m.material = this.hitMat;
        this.ghostHighlighted.push(m);
      }
      const [x, y, z] = check.collision.point_in_base;
      this.collisionMarker.position.set(x, y, z);
      this.collisionMarker.visible = true;
    }
    this.invalidate();
  }

  /** Frame times over `ms` of continuous rendering (requestAnimationFrame intervals). */
  measureFrames(ms: number): Promise<{ frames: number; median_ms: number; p95_ms: number; mean_render_cpu_ms: number }> {
    return new Promise((resolve) => {
      const gaps: number[] = [];
      let last = -1;
      let start = -1;
      let renderCpu = 0;
      const orig = this.renderer.render.bind(this.renderer);
      this.renderer.render = (s, c) => {
        const t0 = performance.now();
        orig(s, c);
        renderCpu += performance.now() - t0;
      };
      this.setFrameHook((t) => {
        if (start < 0) start = t;
        if (last >= 0) gaps.push(t - last);
        last = t;
        // Nudge the camera a little so every frame is a real redraw.
        this.camera.position.applyAxisAngle(this.camera.up, 0.002);
        this.camera.lookAt(this.controls.target);
        if (t - start >= ms) {
          this.setFrameHook(null);
          this.renderer.render = orig;
          const s = [...gaps].sort((a, b) => a - b);
          const q = (f: number) => (s.length ? s[Math.min(s.length - 1, Math.floor(f * s.length))] : NaN);
          resolve({ frames: gaps.length, median_ms: q(0.5), p95_ms: q(0.95), mean_render_cpu_ms: renderCpu / Math.max(1, gaps.length + 1) });
        }
      });
    });
  }
}

function nameOf(o: THREE.Object3D): string {
  let x: THREE.Object3D | null = o;
  while (x) {
    if (x.name) return x.name;
    x = x.parent;
  }
  return 'object';
}
