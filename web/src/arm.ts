// The arm from the server's URDF (urdf-loader: boxes, cylinders, spheres), with the end effector
// attached to the tip link. URDF frames are the base frame (z up), so the robot sits at the
// scene's origin. A second copy, drawn translucent, is the ghost that previews trajectories.
import * as THREE from 'three';
import URDFLoader from 'urdf-loader';
import type { URDFRobot } from 'urdf-loader';
import type { EndEffectorSpec } from './types';
import { EndEffectorView } from './effector';

export class ArmView {
  readonly robot: URDFRobot;
  readonly effector: EndEffectorView;
  private jointNames: string[] = [];

  constructor(urdf: string, spec: EndEffectorSpec, tipLink: string, jointNames: string[], ghost?: THREE.Material) {
    const loader = new URDFLoader();
    loader.parseCollision = false;
    // The arm has only primitives; a mesh reference would need a fetch we do not allow.
    loader.loadMeshCb = (_url, _manager, _material, onComplete) => onComplete(new THREE.Group());
    this.robot = loader.parse(urdf);
    this.robot.name = ghost ? 'ghost arm' : 'arm';
    this.jointNames = jointNames;
    this.effector = new EndEffectorView(spec, ghost);
    const tip = this.robot.links[tipLink] ?? this.robot;
    tip.add(this.effector.group);
    this.robot.traverse((o) => {
      const mesh = o as THREE.Mesh;
      if (!mesh.isMesh) return;
      if (ghost) mesh.material = ghost;
      else if (mesh.material && !Array.isArray(mesh.material)) {
        const mat = mesh.material as THREE.MeshPhongMaterial;
        if (mat.isMeshPhongMaterial) mat.shininess = 40;
      }
    });
  }

  setJoints(joints: number[]): void {
    joints.forEach((v, i) => {
      const name = this.jointNames[i];
      if (name && Number.isFinite(v)) this.robot.setJointValue(name, v);
    });
    this.robot.updateMatrixWorld(true);
  }

  joints(): number[] {
    return this.jointNames.map((n) => {
      const j = this.robot.joints[n];
      return j ? Number(j.angle) : 0;
    });
  }

  /** The link's direct meshes (not its children links'), or the end effector's for non-URDF names. */
  linkMeshes(name: string): THREE.Mesh[] {
    const link = this.robot.links[name];
    const root: THREE.Object3D | undefined = link ?? (/plate|peg|effector|camera|range|tool/i.test(name) ? this.effector.group : undefined);
    if (!root) return [];
    const out: THREE.Mesh[] = [];
    const walk = (o: THREE.Object3D) => {
      for (const c of o.children) {
        if ((c as { isURDFLink?: boolean }).isURDFLink) continue;
        if ((c as THREE.Mesh).isMesh) out.push(c as THREE.Mesh);
        walk(c);
      }
    };
    walk(root);
    return out;
  }

  hasLink(name: string): boolean {
    return name in this.robot.links;
  }
}
