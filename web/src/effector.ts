// The end effector, drawn from scene.end_effector and attached to the arm's flange link: the
// plate (its face at flange_from_plate, the plate extending along −z behind the face), four
// pegs along +z from the face with the peg's radius profile, three range sensors with beam
// cones along +z (coloured valid / gross / dropout, as long as the latest range), and the
// camera with its frustum from the intrinsics. Plate frame; metres.
import * as THREE from 'three';
import type { Beam, EndEffectorSpec } from './types';
import { placeAt } from './frames';

export const BEAM_COLOURS = { reading: '#38bdf8', valid: '#2fbf71', gross: '#f59e0b', dropout: '#6b7280', none: '#60a5fa' };
/** Beam length drawn before any reading (m). */
const DEFAULT_BEAM_M = 0.15;
/** Frustum depth drawn (m). */
const FRUSTUM_DEPTH_M = 0.25;

export class EndEffectorView {
  readonly group = new THREE.Group();
  readonly plate = new THREE.Group();
  readonly camera = new THREE.Group();
  private beams: THREE.Mesh[] = [];
  private halfAngle = 0;

  constructor(readonly spec: EndEffectorSpec, ghost?: THREE.Material) {
    this.group.name = 'end effector';
    placeAt(this.plate, spec.flange_from_plate);
    this.group.add(this.plate);
    const mat = (c: string) => ghost ?? new THREE.MeshStandardMaterial({ color: c, metalness: 0.15, roughness: 0.6 });

    const [w, h] = spec.plate_size_m;
    const t = spec.plate_thickness_m;
    const plate = new THREE.Mesh(new THREE.BoxGeometry(w, h, t), mat('#4b5563'));
    plate.position.z = -t / 2;
    plate.name = 'plate';
    this.plate.add(plate);

    // Pegs: a lathe of the profile (tip at s = 0) revolved about the peg axis.
    const prof = spec.peg_profile_m;
    const len = prof.length ? prof[prof.length - 1][0] : 0;
    if (len > 0) {
      const pts = [new THREE.Vector2(0, len)];
      for (const [s, r] of prof) pts.push(new THREE.Vector2(r, len - s));
      pts.push(new THREE.Vector2(prof[prof.length - 1][1], 0), new THREE.Vector2(0, 0));
      const lathe = new THREE.LatheGeometry(pts, 24).rotateX(Math.PI / 2);
      spec.pegs_m.forEach(([x, y], i) => {
        const peg = new THREE.Mesh(lathe, mat('#d1d5db'));
        peg.position.set(x, y, 0);
        peg.name = `peg ${i}`;
        this.plate.add(peg);
      });
    }

    // Range sensors: a puck on the face and a cone (apex at the sensor, opening along +z).
    this.halfAngle = spec.range_beam_rad / 2;
    const cone = new THREE.ConeGeometry(1, 1, 24, 1, true).translate(0, -0.5, 0).rotateX(-Math.PI / 2);
    spec.range_sensors_m.forEach(([x, y], i) => {
      const puck = new THREE.Mesh(new THREE.CylinderGeometry(0.009, 0.009, 0.01, 16).rotateX(Math.PI / 2), mat('#111827'));
      puck.position.set(x, y, 0.005);
      puck.name = `range sensor ${i}`;
      this.plate.add(puck);
      const beam = new THREE.Mesh(
        cone,
        ghost ??
          new THREE.MeshBasicMaterial({
            color: BEAM_COLOURS.none,
            transparent: true,
            opacity: 0.28,
            depthWrite: false,
            side: THREE.DoubleSide,
          }),
      );
      beam.position.set(x, y, 0.01);
      beam.name = `range beam ${i}`;
      beam.userData.noPick = true;
      this.setBeamLength(beam, DEFAULT_BEAM_M);
      this.plate.add(beam);
      this.beams.push(beam);
    });

    // Camera: a small body and its frustum (image corners at FRUSTUM_DEPTH_M).
    placeAt(this.camera, spec.plate_from_camera);
    this.plate.add(this.camera);
    const body = new THREE.Mesh(new THREE.BoxGeometry(0.03, 0.03, 0.04), mat('#1f2937'));
    body.position.z = -0.02;
    body.name = 'camera';
    this.camera.add(body);
    if (!ghost) {
      const { image_size, f_mm, pixel_size_mm } = spec.camera;
      const hx = ((image_size[0] / 2) * pixel_size_mm[0]) / f_mm;
      const hy = ((image_size[1] / 2) * pixel_size_mm[1]) / f_mm;
      const d = FRUSTUM_DEPTH_M;
      const c = [
        new THREE.Vector3(-hx * d, -hy * d, d),
        new THREE.Vector3(hx * d, -hy * d, d),
        new THREE.Vector3(hx * d, hy * d, d),
        new THREE.Vector3(-hx * d, hy * d, d),
      ];
      const o = new THREE.Vector3();
      const seg = [o, c[0], o, c[1], o, c[2], o, c[3], c[0], c[1], c[1], c[2], c[2], c[3], c[3], c[0]];
      // A tick on the image's top edge (y = −h, pixel row 0) tells the image's orientation.
      seg.push(new THREE.Vector3(-0.2 * hx * d, -hy * d, d), new THREE.Vector3(0, -1.3 * hy * d, d));
      seg.push(new THREE.Vector3(0, -1.3 * hy * d, d), new THREE.Vector3(0.2 * hx * d, -hy * d, d));
      const frustum = new THREE.LineSegments(
        new THREE.BufferGeometry().setFromPoints(seg),
        new THREE.LineBasicMaterial({ color: '#facc15' }),
      );
      frustum.name = 'camera frustum';
      frustum.userData.noPick = true;
      this.camera.add(frustum);
    }
  }

  private setBeamLength(beam: THREE.Mesh, len: number): void {
    const r = len * Math.tan(this.halfAngle);
    beam.scale.set(r, r, len);
  }

  /** Colours and lengthens the beams from the latest triad reading. */
  setBeams(beams: Beam[]): void {
    for (const b of beams) {
      const mesh = this.beams[b.sensor];
      if (!mesh) continue;
      const mat = mesh.material as THREE.MeshBasicMaterial;
      mat.color.set(BEAM_COLOURS[b.status] ?? BEAM_COLOURS.none);
      this.setBeamLength(mesh, b.range_m !== null && b.range_m > 0 ? b.range_m : DEFAULT_BEAM_M);
    }
  }
}
