//! Whole-cell tests of the configuration-space search (source report, sections 7.1 and 7.2):
//! the interval *goal test* (are all three sensor-footprint centres definitely clear of every
//! hole, for the plate anywhere in the cell?) and the SUP-INF *admissibility test* (can the
//! plate polygon touch an obstacle segment anywhere in the cell?).
//!
//! A cell is an axis-aligned box of configurations `[x] × [y] × [θ]` (m, m, rad; tubesheet
//! plane, plate pose as in `geometry`). Both tests are conservative: they answer `true` only
//! when the property is proven for every configuration in the box. A box the bounds cannot
//! decide is split into its octants (quadrants when the yaw interval is a point) down to a
//! fixed depth; a box still undecided there counts as "not proven" (not a goal, not
//! admitted). Every box is first checked exactly at its centre, which rejects most boxes
//! without any interval work.
//!
//! Bounds used, per box with centre `(x₀, y₀, θ₀)` and half-widths `(hx, hy, hθ)`:
//! - sensor at plate point `s` (polar `ρ, α`): `p_x ∈ [x] + ρ·cos([θ] + α)`,
//!   `p_y ∈ [y] + ρ·sin([θ] + α)` (exact ranges), and also `|p − p₀| ≤ hypot(hx, hy) +
//!   2ρ·sin(hθ/2)`; the distance to a hole centre is bounded below by the better of the two.
//! - polygon vertex `v` against obstacle line `a + λd`: `(d × (v − a)) = d_x(y − a_y) −
//!   d_y(x − a_x) + (d × s)·cos θ + (d·s)·sin θ`, a sum of independent terms whose range is
//!   exact (`ρ cos(θ − φ)` form, see `interval::harmonic_range`).
//! - obstacle end point `q` against polygon edge `e` from vertex `s`: `(R e) × (q − t) −
//!   e × s`, bounded in centred form: exact in θ at `t₀`, plus `|(R e) × δ| ≤
//!   max|R e|_x·hy + max|R e|_y·hx`.
//!
//! Two closed segments are disjoint when one lies strictly on one side of the other's line
//! (this covers every disjoint non-collinear pair); collinear pairs stay undecided.

use nalgebra::{Point2, Vector2};

use super::geometry::{
    Configuration, Segment, cross, distance_point_segment, point_in_polygon, segments_intersect,
};
use super::holes::HoleIndex;
use super::interval::{Interval, SLACK_M, cos_range, harmonic_range, sin_range};

/// An axis-aligned box of configurations (m, m, rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellBox {
    /// x range of the plate reference point (m).
    pub x_m: Interval,
    /// y range of the plate reference point (m).
    pub y_m: Interval,
    /// Yaw range (rad); a point interval in fixed-yaw mode.
    pub yaw_rad: Interval,
}

impl CellBox {
    /// The configuration at the centre of the box.
    pub fn centre(&self) -> Configuration {
        Configuration::new(self.x_m.mid(), self.y_m.mid(), self.yaw_rad.mid())
    }

    /// Children of a split: halves along every axis of non-zero width (up to 8).
    fn split(&self) -> ([CellBox; 8], usize) {
        fn halves(i: Interval) -> ([Interval; 2], usize) {
            if i.width() > 0.0 {
                let m = i.mid();
                ([Interval::new(i.lo, m), Interval::new(m, i.hi)], 2)
            } else {
                ([i, i], 1)
            }
        }
        let (xs, nx) = halves(self.x_m);
        let (ys, ny) = halves(self.y_m);
        let (ts, nt) = halves(self.yaw_rad);
        let mut out = [*self; 8];
        let mut n = 0;
        for x in &xs[..nx] {
            for y in &ys[..ny] {
                for t in &ts[..nt] {
                    out[n] = CellBox {
                        x_m: *x,
                        y_m: *y,
                        yaw_rad: *t,
                    };
                    n += 1;
                }
            }
        }
        (out, n)
    }
}

/// A plate-frame point with its polar form, precomputed once per problem.
#[derive(Debug, Clone, Copy)]
struct PolarPoint {
    p: Point2<f64>,
    rho: f64,
    alpha: f64,
}

impl PolarPoint {
    fn new(p: Point2<f64>) -> Self {
        Self {
            p,
            rho: p.coords.norm(),
            alpha: p.y.atan2(p.x),
        }
    }
}

/// A plate polygon edge from vertex `from` with vector `e`, polar angle `beta`.
#[derive(Debug, Clone, Copy)]
struct Edge {
    from: usize,
    to: usize,
    e: Vector2<f64>,
    e_norm: f64,
    beta: f64,
    e_cross_from: f64,
}

/// Squared distance (m²) from `p` to the closed segment `ab`.
fn distance_sq_point_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    // Plain arithmetic: this is the hottest exact routine (and nalgebra's generic operators
    // are slow in unoptimised test builds).
    let (abx, aby) = (b.x - a.x, b.y - a.y);
    let (apx, apy) = (p.x - a.x, p.y - a.y);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 {
        ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (dx, dy) = (apx - t * abx, apy - t * aby);
    dx * dx + dy * dy
}

/// An obstacle segment with, per plate vertex `v`, the polar form `(ρ, φ)` of the
/// trigonometric part `(d × v)·cos θ + (d·v)·sin θ` of the vertex's side of its line.
#[derive(Debug, Clone)]
struct Obstacle {
    seg: Segment,
    d: Vector2<f64>,
    vertex_harmonics: Vec<(f64, f64)>,
}

/// The problem prepared for cell tests: plate geometry in polar form, the hole index and the
/// obstacles that the plate can reach within the search bounds.
#[derive(Debug, Clone)]
pub(super) struct Scene {
    sensors: [PolarPoint; 3],
    polygon: Vec<Point2<f64>>,
    vertices: Vec<PolarPoint>,
    edges: Vec<Edge>,
    obstacles: Vec<Obstacle>,
    holes: HoleIndex,
    clear_m: f64,
    plate_radius_m: f64,
    depth: u32,
}

impl Scene {
    /// Prepares a (validated) problem. `reach_lo`/`reach_hi` bound the reference point over
    /// every cell of the search (m); holes and obstacles out of reach are dropped here, once.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        holes: &[Point2<f64>],
        clear_m: f64,
        sensors: [Point2<f64>; 3],
        polygon: &[Point2<f64>],
        obstacles: &[Segment],
        reach_lo: Point2<f64>,
        reach_hi: Point2<f64>,
        depth: u32,
    ) -> Self {
        let sensors = sensors.map(PolarPoint::new);
        let vertices: Vec<PolarPoint> = polygon.iter().map(|p| PolarPoint::new(*p)).collect();
        let n = polygon.len();
        let edges = (0..n)
            .map(|i| {
                let j = (i + 1) % n;
                let e = polygon[j] - polygon[i];
                Edge {
                    from: i,
                    to: j,
                    e,
                    e_norm: e.norm(),
                    beta: e.y.atan2(e.x),
                    e_cross_from: cross(&e, &polygon[i].coords),
                }
            })
            .collect();
        let plate_radius_m = vertices.iter().map(|v| v.rho).fold(0.0, f64::max);
        let sensor_radius_m = sensors.iter().map(|s| s.rho).fold(0.0, f64::max);
        let widen = Vector2::new(1.0, 1.0) * (sensor_radius_m + clear_m + 1e-6);
        let holes = HoleIndex::new(holes, reach_lo - widen, reach_hi + widen, clear_m);
        let widen_plate = Vector2::new(1.0, 1.0) * (plate_radius_m + 1e-6);
        let (lo, hi) = (reach_lo - widen_plate, reach_hi + widen_plate);
        let obstacles = obstacles
            .iter()
            .filter(|s| {
                let outside = (s.a.x < lo.x && s.b.x < lo.x)
                    || (s.a.x > hi.x && s.b.x > hi.x)
                    || (s.a.y < lo.y && s.b.y < lo.y)
                    || (s.a.y > hi.y && s.b.y > hi.y);
                !outside
            })
            .map(|seg| {
                let d = seg.b - seg.a;
                let vertex_harmonics = vertices
                    .iter()
                    .map(|v| {
                        let (a, b) = (cross(&d, &v.p.coords), d.dot(&v.p.coords));
                        (a.hypot(b), b.atan2(a))
                    })
                    .collect();
                Obstacle {
                    seg: *seg,
                    d,
                    vertex_harmonics,
                }
            })
            .collect();
        Self {
            sensors,
            polygon: polygon.to_vec(),
            vertices,
            edges,
            obstacles,
            holes,
            clear_m,
            plate_radius_m,
            depth,
        }
    }

    /// Number of holes and obstacles kept after the reach filter.
    pub(super) fn kept_counts(&self) -> (usize, usize) {
        (self.holes.len(), self.obstacles.len())
    }

    /// Exact test: every sensor-footprint centre at distance ≥ hole radius + margin from
    /// every hole centre.
    pub(super) fn config_is_valid(&self, c: &Configuration) -> bool {
        let clear = self.clear_m;
        self.sensors.iter().all(|s| {
            let p = c.tubesheet_from_plate(&s.p);
            self.holes
                .visit_near(p.x - clear, p.x + clear, p.y - clear, p.y + clear, |h| {
                    (p.x - h.x).hypot(p.y - h.y) >= clear
                })
        })
    }

    /// Exact test: the plate polygon at `c` touches or overlaps an obstacle.
    pub(super) fn config_collides(&self, c: &Configuration) -> bool {
        self.config_clearance(c, f64::INFINITY).is_none()
    }

    /// Exact clearance at `c`: `None` when the plate touches or overlaps an obstacle, else
    /// `Some(d)` with `d` the least distance (m) between the plate polygon and the obstacles,
    /// or any value above `enough` as soon as that is certain for every obstacle (an
    /// obstacle farther than `enough` from the plate's bounding disc is skipped). Works in
    /// the plate frame, where the polygon is fixed: one rotation per obstacle end point.
    fn config_clearance(&self, c: &Configuration, enough: f64) -> Option<f64> {
        let t = Point2::new(c.x_m, c.y_m);
        let mut best = f64::INFINITY;
        let mut best_sq = f64::INFINITY;
        for o in &self.obstacles {
            let to_disc = distance_point_segment(&t, &o.seg.a, &o.seg.b) - self.plate_radius_m;
            if to_disc > enough {
                best = best.min(to_disc);
                continue;
            }
            let a = c.plate_from_tubesheet(&o.seg.a);
            let b = c.plate_from_tubesheet(&o.seg.b);
            for e in &self.edges {
                let (p, q) = (&self.polygon[e.from], &self.polygon[e.to]);
                if segments_intersect(p, q, &a, &b) {
                    return None;
                }
                // Disjoint segments: their distance is attained at an end point.
                let d2 = distance_sq_point_segment(&a, p, q)
                    .min(distance_sq_point_segment(&b, p, q))
                    .min(distance_sq_point_segment(p, &a, &b))
                    .min(distance_sq_point_segment(q, &a, &b));
                best_sq = best_sq.min(d2);
            }
            if point_in_polygon(&a, &self.polygon) {
                return None;
            }
        }
        Some(best.min(best_sq.sqrt()))
    }

    /// True when every configuration in the box is valid (goal test of section 7.1),
    /// subdividing undecided boxes down to the configured depth.
    pub(super) fn box_is_goal(&self, b: &CellBox) -> bool {
        self.box_is_goal_rec(b, self.depth)
    }

    fn box_is_goal_rec(&self, b: &CellBox, depth: u32) -> bool {
        if !self.config_is_valid(&b.centre()) {
            return false;
        }
        if self.box_clear_by_bounds(b) {
            return true;
        }
        if depth == 0 {
            return false;
        }
        let (kids, n) = b.split();
        kids[..n].iter().all(|k| self.box_is_goal_rec(k, depth - 1))
    }

    /// Interval part of the goal test for one box (centre already known valid).
    fn box_clear_by_bounds(&self, b: &CellBox) -> bool {
        let c = b.centre();
        let (hx, hy, ht) = (
            b.x_m.half_width(),
            b.y_m.half_width(),
            b.yaw_rad.half_width(),
        );
        let clear = self.clear_m;
        let need = clear + SLACK_M;
        self.sensors.iter().all(|s| {
            let p0 = c.tubesheet_from_plate(&s.p);
            let disc_m =
                hx.hypot(hy) + 2.0 * s.rho * (0.5 * ht).min(std::f64::consts::FRAC_PI_2).sin();
            let mut aabb: Option<(Interval, Interval)> = None;
            let q = disc_m + clear;
            self.holes
                .visit_near(p0.x - q, p0.x + q, p0.y - q, p0.y + q, |h| {
                    if (p0.x - h.x).hypot(p0.y - h.y) - disc_m >= need {
                        return true;
                    }
                    let (px, py) = *aabb.get_or_insert_with(|| {
                        let th = b.yaw_rad.shift(s.alpha);
                        (
                            b.x_m.plus(cos_range(th).scale(s.rho)),
                            b.y_m.plus(sin_range(th).scale(s.rho)),
                        )
                    });
                    let dx = (px.lo - h.x).max(h.x - px.hi).max(0.0);
                    let dy = (py.lo - h.y).max(h.y - py.hi).max(0.0);
                    dx.hypot(dy) >= need
                })
        })
    }

    /// True when no configuration in the box can touch an obstacle (SUP-INF admissibility
    /// test of section 7.2), subdividing undecided boxes down to the configured depth.
    pub(super) fn box_is_admissible(&self, b: &CellBox) -> bool {
        if self.obstacles.is_empty() {
            return true;
        }
        self.box_is_admissible_rec(b, self.depth)
    }

    fn box_is_admissible_rec(&self, b: &CellBox, depth: u32) -> bool {
        // Every plate point moves at most `reach` from where it is at the centre.
        let (hx, hy, ht) = (
            b.x_m.half_width(),
            b.y_m.half_width(),
            b.yaw_rad.half_width(),
        );
        let reach = hx.hypot(hy)
            + 2.0 * self.plate_radius_m * (0.5 * ht).min(std::f64::consts::FRAC_PI_2).sin();
        let Some(clearance) = self.config_clearance(&b.centre(), reach + SLACK_M) else {
            return false;
        };
        if clearance > reach + SLACK_M || self.box_separated_by_bounds(b) {
            return true;
        }
        if depth == 0 {
            return false;
        }
        let (kids, n) = b.split();
        kids[..n]
            .iter()
            .all(|k| self.box_is_admissible_rec(k, depth - 1))
    }

    /// Interval part of the admissibility test (centre already known collision-free): every
    /// polygon edge is certified disjoint from every nearby obstacle over the whole box, so
    /// no obstacle can cross the boundary, and the inside/outside status seen at the centre
    /// holds throughout the (connected) box.
    fn box_separated_by_bounds(&self, b: &CellBox) -> bool {
        let (x0, y0) = (b.x_m.mid(), b.y_m.mid());
        let t0 = Point2::new(x0, y0);
        let (hx, hy) = (b.x_m.half_width(), b.y_m.half_width());
        let theta = b.yaw_rad;
        let reach = self.plate_radius_m + hx.hypot(hy) + SLACK_M;
        let mut vertex_side: Vec<Interval> = Vec::with_capacity(self.vertices.len());
        for o in &self.obstacles {
            let (seg, d) = (&o.seg, o.d);
            if distance_point_segment(&t0, &seg.a, &seg.b) > reach {
                continue;
            }
            let lin = Interval::centred(
                d.x * (y0 - seg.a.y) - d.y * (x0 - seg.a.x),
                d.x.abs() * hy + d.y.abs() * hx,
            );
            vertex_side.clear();
            vertex_side.extend(
                o.vertex_harmonics
                    .iter()
                    .map(|&(rho, phi)| lin.plus(cos_range(theta.shift(-phi)).scale(rho))),
            );
            for edge in &self.edges {
                if vertex_side[edge.from].same_strict_sign(vertex_side[edge.to]) {
                    continue;
                }
                let rex = cos_range(theta.shift(edge.beta)).scale(edge.e_norm);
                let rey = sin_range(theta.shift(edge.beta)).scale(edge.e_norm);
                let pert = rex.abs_max() * hy + rey.abs_max() * hx;
                let side_of = |q: &Point2<f64>| {
                    let w = q - t0;
                    let main = harmonic_range(cross(&edge.e, &w), -edge.e.dot(&w), theta);
                    Interval::new(main.lo - pert, main.hi + pert).shift(-edge.e_cross_from)
                };
                if side_of(&seg.a).same_strict_sign(side_of(&seg.b)) {
                    continue;
                }
                return false;
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn scene(rng: &mut ChaCha8Rng) -> Scene {
        let pitch = 0.03175;
        let holes: Vec<Point2<f64>> = (-6..=6)
            .flat_map(|i| (-6..=6).map(move |j| Point2::new(i as f64 * pitch, j as f64 * pitch)))
            .collect();
        let r: f64 = rng.random_range(0.02..0.05);
        let a0: f64 = rng.random_range(0.0..6.3);
        let sensors =
            [0.0, 2.1, 4.2].map(|a: f64| Point2::new(r * (a0 + a).cos(), r * (a0 + a).sin()));
        let h = r + 0.01;
        let polygon = vec![
            Point2::new(-h, -h),
            Point2::new(h, -h),
            Point2::new(h, h),
            Point2::new(-h, h),
        ];
        let obstacles: Vec<Segment> = (0..4)
            .map(|_| {
                let a = Point2::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1));
                let ang: f64 = rng.random_range(0.0..6.3);
                let len: f64 = rng.random_range(0.005..0.06);
                Segment::new(a, a + Vector2::new(ang.cos(), ang.sin()) * len)
            })
            .collect();
        Scene::new(
            &holes,
            0.009525 + 0.001,
            sensors,
            &polygon,
            &obstacles,
            Point2::new(-0.1, -0.1),
            Point2::new(0.1, 0.1),
            2,
        )
    }

    fn random_box(rng: &mut ChaCha8Rng, fixed: bool) -> CellBox {
        let x: f64 = rng.random_range(-0.05..0.05);
        let y: f64 = rng.random_range(-0.05..0.05);
        let t: f64 = rng.random_range(-1.0..1.0);
        let hx: f64 = rng.random_range(0.0..0.004);
        let ht: f64 = if fixed {
            0.0
        } else {
            rng.random_range(0.0..0.06)
        };
        CellBox {
            x_m: Interval::centred(x, hx),
            y_m: Interval::centred(y, hx),
            yaw_rad: Interval::centred(t, ht),
        }
    }

    /// Soundness against dense sampling: a box the interval tests call a goal has every
    /// sampled configuration valid; a box called admissible has none colliding. Also checks
    /// the tests are not vacuous (both answers occur).
    #[test]
    fn interval_tests_are_sound_against_sampling() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut goals, mut admitted, mut boxes) = (0, 0, 0);
        for k in 0..40 {
            let sc = scene(&mut rng);
            for _ in 0..20 {
                let b = random_box(&mut rng, k % 3 == 0);
                boxes += 1;
                let is_goal = sc.box_is_goal(&b);
                let is_adm = sc.box_is_admissible(&b);
                goals += is_goal as usize;
                admitted += is_adm as usize;
                for _ in 0..30 {
                    let c = Configuration::new(
                        rng.random_range(b.x_m.lo..=b.x_m.hi),
                        rng.random_range(b.y_m.lo..=b.y_m.hi),
                        rng.random_range(b.yaw_rad.lo..=b.yaw_rad.hi),
                    );
                    if is_goal {
                        assert!(sc.config_is_valid(&c), "goal box {b:?} has invalid {c:?}");
                    }
                    if is_adm {
                        assert!(
                            !sc.config_collides(&c),
                            "admitted box {b:?} collides at {c:?}"
                        );
                    }
                }
            }
        }
        assert!(
            goals > boxes / 20 && goals < boxes,
            "goals {goals} of {boxes}"
        );
        assert!(
            admitted > boxes / 5 && admitted < boxes,
            "admitted {admitted} of {boxes}"
        );
    }

    /// Subdivision earns its keep: with depth, strictly more boxes are proven, never fewer.
    #[test]
    fn subdivision_proves_more_boxes() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut shallow, mut deep) = (0, 0);
        for _ in 0..20 {
            let mut sc = scene(&mut rng);
            for _ in 0..30 {
                let b = random_box(&mut rng, false);
                sc.depth = 0;
                let g0 = sc.box_is_goal(&b) as usize + sc.box_is_admissible(&b) as usize;
                sc.depth = 3;
                let g3 = sc.box_is_goal(&b) as usize + sc.box_is_admissible(&b) as usize;
                assert!(g3 >= g0);
                shallow += g0;
                deep += g3;
            }
        }
        assert!(deep > shallow, "deep {deep} shallow {shallow}");
    }
}
