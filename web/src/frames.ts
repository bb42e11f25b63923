// Pose JSON to three.js matrices. A pose `a_from_b` becomes the Matrix4 that maps b-coordinates
// into a (three's Object3D.matrix of a child b under a parent a).
import * as THREE from 'three';
import type { Pose } from './types';

export function poseMatrix(pose: Pose): THREE.Matrix4 {
  const [x, y, z] = pose.translation;
  const [qx, qy, qz, qw] = pose.rotation_xyzw;
  const q = new THREE.Quaternion(qx, qy, qz, qw);
  // A zero quaternion would make NaNs downstream; treat it as the identity.
  if (q.lengthSq() < 1e-12) q.identity();
  else q.normalize();
  return new THREE.Matrix4().compose(new THREE.Vector3(x, y, z), q, new THREE.Vector3(1, 1, 1));
}

/** Places `obj` at `a_from_b` under its parent a (fixed matrix, no auto-update from TRS). */
export function placeAt(obj: THREE.Object3D, pose: Pose): THREE.Object3D {
  poseMatrix(pose).decompose(obj.position, obj.quaternion, obj.scale);
  return obj;
}

/** Row/column as the operator reads it everywhere: R<row>C<col>. */
export function holeName(row: number, col: number): string {
  return `R${row}C${col}`;
}

export const MM_PER_M = 1000;
export const M_PER_IN = 0.0254;
