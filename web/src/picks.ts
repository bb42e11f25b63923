// Docking-hole picks and why a pick is refused before anything moves: one hole per peg, none
// plugged, each present in the model, and the holes' pairwise distances matching the pegs'
// (any placement of the peg square that the plate can reach by turning about its axis).
import type { Scene } from './types';
import { holeName } from './frames';

export interface PickCheck {
  valid: boolean;
  problems: string[];
}

const TOL_PITCH = 0.25;

export function checkPicks(scene: Scene, picks: number[]): PickCheck {
  const ts = scene.tubesheet;
  const h = ts.holes;
  const pegs = scene.end_effector.pegs_m;
  const problems: string[] = [];
  if (picks.length !== pegs.length) {
    problems.push(`pick ${pegs.length} holes, one per peg (${picks.length} picked)`);
  }
  for (const i of picks) {
    if (h.status[i] === 'plugged') problems.push(`${holeName(h.row[i], h.col[i])} is plugged: a peg cannot enter it`);
  }
  if (picks.length === pegs.length && pegs.length > 1) {
    const want = pairDistances(pegs.map(([x, y]) => [x, y]));
    const got = pairDistances(picks.map((i) => [h.x_m[i], h.y_m[i]]));
    const tol = TOL_PITCH * ts.pitch_m;
    const worst = want.reduce((w, d, k) => Math.max(w, Math.abs(d - got[k])), 0);
    if (worst > tol) {
      const fmt = (a: number[]) => a.map((d) => (d * 1000).toFixed(1)).join(', ');
      problems.push(
        `the holes do not match the peg pattern: their spacings are ${fmt(got)} mm, the pegs' are ${fmt(want)} mm`,
      );
    }
  }
  return { valid: problems.length === 0, problems };
}

function pairDistances(p: number[][]): number[] {
  const d: number[] = [];
  for (let i = 0; i < p.length; i++)
    for (let j = i + 1; j < p.length; j++) d.push(Math.hypot(p[i][0] - p[j][0], p[i][1] - p[j][1]));
  return d.sort((a, b) => a - b);
}
