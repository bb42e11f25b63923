// The channel head around the tubesheet, in the base frame: the bowl (a hemisphere shell below
// the face, semi-transparent, cut by the divider plane), the divider wall, the manway ring and
// the obstacles (boxes).
import * as THREE from 'three';
import type { SceneEnvironment, SceneTubesheet } from './types';
import { placeAt } from './frames';

export function buildEnvironment(env: SceneEnvironment, ts: SceneTubesheet): THREE.Group {
  const group = new THREE.Group();
  group.name = 'environment';
  const faceZ = ts.base_from_tubesheet.translation[2];

  if (env.bowl) {
    const [cx, cy, cz] = env.bowl.center;
    const planes = [new THREE.Plane(new THREE.Vector3(0, 0, -1), cz)]; // keep z <= centre
    if (env.divider) {
      const n = new THREE.Vector3(...env.divider.normal).normalize();
      const p = new THREE.Vector3(...env.divider.point);
      planes.push(new THREE.Plane().setFromNormalAndCoplanarPoint(n, p)); // keep the normal's side
    }
    const bowl = new THREE.Mesh(
      new THREE.SphereGeometry(env.bowl.radius_m, 64, 32),
      // Unlit: the shell covers much of the screen, and lit translucent layers are costly on
      // software GL; the rim and the latitude rings give its shape.
      new THREE.MeshBasicMaterial({
        color: '#7f8c99',
        transparent: true,
        opacity: 0.1,
        depthWrite: false,
        side: THREE.DoubleSide,
        forceSinglePass: true,
        clippingPlanes: planes,
      }),
    );
    bowl.position.set(cx, cy, cz);
    bowl.name = 'bowl';
    bowl.renderOrder = 2;
    group.add(bowl);
    const rim = new THREE.LineLoop(
      new THREE.BufferGeometry().setFromPoints(
        new THREE.EllipseCurve(0, 0, env.bowl.radius_m, env.bowl.radius_m).getPoints(128).map((q) => new THREE.Vector3(q.x, q.y, 0)),
      ),
      new THREE.LineBasicMaterial({ color: '#9aa7b4', clippingPlanes: planes.slice(1) }),
    );
    rim.position.set(cx, cy, cz);
    group.add(rim);
    for (const deg of [30, 60]) {
      const a = THREE.MathUtils.degToRad(deg);
      const r = env.bowl.radius_m * Math.cos(a);
      const ring = new THREE.LineLoop(
        new THREE.BufferGeometry().setFromPoints(
          new THREE.EllipseCurve(0, 0, r, r).getPoints(96).map((q) => new THREE.Vector3(q.x, q.y, 0)),
        ),
        new THREE.LineBasicMaterial({ color: '#55616e', clippingPlanes: planes.slice(1) }),
      );
      ring.position.set(cx, cy, cz - env.bowl.radius_m * Math.sin(a));
      group.add(ring);
    }

    if (env.divider) {
      // The divider: its plane's half-disc inside the bowl, below the face.
      const n = new THREE.Vector3(...env.divider.normal).normalize();
      const p = new THREE.Vector3(...env.divider.point);
      const c = new THREE.Vector3(cx, cy, cz);
      const d = n.dot(c.clone().sub(p));
      const r2 = env.bowl.radius_m ** 2 - d * d;
      if (r2 > 0) {
        const centre = c.clone().addScaledVector(n, -d);
        const up = new THREE.Vector3(0, 0, 1);
        const u = new THREE.Vector3().crossVectors(up, n);
        if (u.lengthSq() > 1e-9) {
          u.normalize();
          const w = new THREE.Vector3().crossVectors(n, u).normalize();
          const divider = new THREE.Mesh(
            new THREE.CircleGeometry(Math.sqrt(r2), 64, Math.PI, Math.PI),
            new THREE.MeshBasicMaterial({
              color: '#8b6f4e',
              transparent: true,
              opacity: 0.22,
              depthWrite: false,
              side: THREE.DoubleSide,
            }),
          );
          divider.matrixAutoUpdate = false;
          divider.matrix.makeBasis(u, w, n).setPosition(centre);
          divider.name = 'divider';
          divider.renderOrder = 3;
          group.add(divider);
        }
      }
    }

    if (env.manway) {
      const m = new THREE.Vector3(...env.manway.center);
      const normal = m.clone().sub(new THREE.Vector3(cx, cy, cz)).normalize();
      const ring = new THREE.Mesh(
        new THREE.TorusGeometry(env.manway.diameter_m / 2, 0.012, 8, 48),
        new THREE.MeshStandardMaterial({ color: '#c9a227' }),
      );
      ring.position.copy(m);
      ring.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), normal);
      ring.name = 'manway';
      group.add(ring);
    }
  }

  for (const ob of env.obstacles) {
    const [hx, hy, hz] = ob.half_extents_m;
    const box = new THREE.Mesh(
      new THREE.BoxGeometry(2 * hx, 2 * hy, 2 * hz),
      new THREE.MeshStandardMaterial({ color: '#c0392b', transparent: true, opacity: 0.55 }),
    );
    placeAt(box, ob.base_from_box);
    box.name = `obstacle ${ob.name}`;
    box.userData.obstacle = ob.name;
    group.add(box);
  }

  // A floor grid at the base for scale (0.5 m squares, below the arm's base).
  const grid = new THREE.GridHelper(4, 8, '#3c4654', '#2d3540');
  grid.rotation.x = Math.PI / 2;
  grid.position.set(0.6, 0, Math.min(0, faceZ - 2));
  grid.name = 'floor grid';
  group.add(grid);
  return group;
}
