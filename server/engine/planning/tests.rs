//! Cross-checks of the whole planner: random problems against exact geometry and a dense
//! brute-force Dijkstra, the report's figures 5 and 6, and malformed problems.

use std::collections::BinaryHeap;

use nalgebra::{Point2, Vector2};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::search::Space;
use super::*;

/// Exact validity, independent of the hole index: every sensor centre at least
/// `radius + margin` from *every* hole centre (a full scan).
fn valid_by_scan(p: &PlanProblem, c: &Configuration) -> bool {
    let clear = p.hole_radius_m + p.margin_m;
    p.sensors_in_plate_m.iter().all(|s| {
        let q = c.tubesheet_from_plate(s);
        p.hole_centers_m.iter().all(|h| (q - h).norm() >= clear)
    })
}

/// Exact collision with every obstacle (no reach filter).
fn collides(p: &PlanProblem, c: &Configuration) -> bool {
    plate_collides(c, &p.plate_polygon_in_plate_m, &p.obstacles_m)
}

#[derive(PartialEq)]
struct Item(f64, usize);
impl Eq for Item {}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

/// Brute force over the same grid: classify *every* cell of the bounds up front (dense
/// arrays), run Dijkstra to exhaustion, and return the least cost over all goal cells.
fn brute_force_cost(space: &Space) -> Option<f64> {
    let ext = space.extent();
    let n = (ext[0] * ext[1] * ext[2]) as usize;
    let flat = |c: [i32; 3]| {
        let u = [0, 1, 2].map(|a| (c[a] - space.lo[a]) as usize);
        (u[2] * ext[1] as usize + u[1]) * ext[0] as usize + u[0]
    };
    let mut cells = vec![[0i32; 3]; n];
    for k in space.lo[2]..=space.hi[2] {
        for j in space.lo[1]..=space.hi[1] {
            for i in space.lo[0]..=space.hi[0] {
                cells[flat([i, j, k])] = [i, j, k];
            }
        }
    }
    let admitted: Vec<bool> = cells.iter().map(|&c| space.cell_admitted(c)).collect();
    let goal: Vec<bool> = cells.iter().map(|&c| space.cell_is_goal(c)).collect();
    let mut dist = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    let s = flat([0, 0, 0]);
    dist[s] = 0.0;
    let mut heap = BinaryHeap::from([Item(0.0, s)]);
    while let Some(Item(d, u)) = heap.pop() {
        if done[u] {
            continue;
        }
        done[u] = true;
        for &(dir, step) in &space.moves {
            let c = cells[u];
            let v = [c[0] + dir[0], c[1] + dir[1], c[2] + dir[2]];
            if !space.in_bounds(v) || v == [0, 0, 0] {
                continue;
            }
            let vi = flat(v);
            if admitted[vi] && space.may_leave(c, dir) && d + step < dist[vi] {
                dist[vi] = d + step;
                heap.push(Item(dist[vi], vi));
            }
        }
    }
    (0..n)
        .filter(|&i| goal[i] && dist[i].is_finite())
        .map(|i| dist[i])
        .min_by(f64::total_cmp)
}

/// The Must-show checks on ≥ 200 seeded random problems (smaller grids in debug
/// builds so the dense brute force stays fast; the count is the same).
#[test]
fn random_problems_are_valid_optimal_and_collision_free() {
    let debug = cfg!(debug_assertions);
    let (res, xy_half, yaw_half) = if debug {
        (
            Resolution {
                xy_m: 0.002,
                yaw_rad: 4f64.to_radians(),
            },
            0.008,
            8f64.to_radians(),
        )
    } else {
        (
            Resolution {
                xy_m: 0.001,
                yaw_rad: 2f64.to_radians(),
            },
            0.012,
            10f64.to_radians(),
        )
    };
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let (mut found, mut zero_length, mut fixed, mut not_found, mut with_obstacles) =
        (0, 0, 0, 0, 0);
    let total = 220;
    for seed in 0..total {
        let p = scenes::random_problem(1000 + seed, res, xy_half, yaw_half);
        let report = plan(&p).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let (space, _) = prepare(&p).unwrap();
        let brute = brute_force_cost(&space);
        fixed += p.fixed_yaw as usize;
        with_obstacles += (!p.obstacles_m.is_empty()) as usize;
        let start_valid = valid_by_scan(&p, &p.start);
        let Some(pl) = report.plan else {
            assert!(
                brute.is_none(),
                "seed {seed}: A* found nothing, brute force {brute:?}"
            );
            assert!(!start_valid, "seed {seed}: valid start but no plan");
            not_found += 1;
            continue;
        };
        found += 1;
        let b = brute.unwrap_or_else(|| panic!("seed {seed}: brute force found nothing"));
        approx::assert_abs_diff_eq!(pl.cost_m, b, epsilon = 1e-12);
        // Cost is the path's length in the (x, y, w·θ) metric.
        let w = report.stats.rotation_weight_m_per_rad;
        let length: f64 = pl
            .path
            .windows(2)
            .map(|s| {
                let d = Vector2::new(s[1].x_m - s[0].x_m, s[1].y_m - s[0].y_m);
                (d.norm_squared() + (w * (s[1].yaw_rad - s[0].yaw_rad)).powi(2)).sqrt()
            })
            .sum();
        approx::assert_abs_diff_eq!(pl.cost_m, length, epsilon = 1e-12);
        assert_eq!(pl.path[0], p.start);
        assert_eq!(*pl.path.last().unwrap(), pl.goal);
        // Goal valid under exact geometry, at its centre and anywhere in its cell.
        assert!(
            valid_by_scan(&p, &pl.goal) && !collides(&p, &pl.goal),
            "seed {seed}"
        );
        for _ in 0..(if debug { 8 } else { 40 }) {
            let g = &pl.goal_cell;
            let c = Configuration::new(
                rng.random_range(g.x_m.lo..=g.x_m.hi),
                rng.random_range(g.y_m.lo..=g.y_m.hi),
                rng.random_range(g.yaw_rad.lo..=g.yaw_rad.hi),
            );
            assert!(
                valid_by_scan(&p, &c),
                "seed {seed}: invalid {c:?} in goal cell"
            );
            assert!(
                !collides(&p, &c),
                "seed {seed}: goal cell collides at {c:?}"
            );
        }
        // Every step moves to a neighbouring cell and is collision-free along its length.
        for s in pl.path.windows(2) {
            let di = ((s[1].x_m - s[0].x_m) / res.xy_m).abs();
            let dj = ((s[1].y_m - s[0].y_m) / res.xy_m).abs();
            let dk = ((s[1].yaw_rad - s[0].yaw_rad) / res.yaw_rad).abs();
            assert!(di < 1.0 + 1e-9 && dj < 1.0 + 1e-9 && dk < 1.0 + 1e-9);
            let samples = if debug { 4 } else { 16 };
            for t in 0..=samples {
                let t = t as f64 / samples as f64;
                let c = Configuration::new(
                    s[0].x_m + t * (s[1].x_m - s[0].x_m),
                    s[0].y_m + t * (s[1].y_m - s[0].y_m),
                    s[0].yaw_rad + t * (s[1].yaw_rad - s[0].yaw_rad),
                );
                assert!(
                    !collides(&p, &c),
                    "seed {seed}: path step collides at {c:?}"
                );
            }
        }
        if p.fixed_yaw {
            assert!(
                pl.path.iter().all(|c| c.yaw_rad == p.start.yaw_rad),
                "seed {seed}"
            );
        }
        if start_valid {
            assert!(
                pl.path.len() == 1 && pl.cost_m == 0.0,
                "seed {seed}: valid start moved"
            );
            zero_length += 1;
        } else {
            assert!(pl.path.len() > 1 && pl.cost_m > 0.0);
        }
    }
    // The set exercises every branch.
    assert!(
        found >= 160
            && found - zero_length >= 100
            && zero_length >= 20
            && fixed >= 40
            && with_obstacles >= 100,
        "{found} {zero_length} {fixed} {with_obstacles}"
    );
    assert!(not_found < total as usize);
}

/// Report figure 5: fixed yaw, the plate moves up and to the right; the L-shaped obstacle
/// to the upper left is what stops the shorter move to the left.
#[test]
fn figure5_fixed_yaw_moves_up_and_right() {
    let p = scenes::figure5_problem();
    let r = plan(&p).unwrap();
    let pl = r.plan.expect("figure 5 has a plan");
    let (dx, dy) = (pl.goal.x_m - p.start.x_m, pl.goal.y_m - p.start.y_m);
    assert!(dx >= 0.001 && dy >= 0.001, "moved ({dx}, {dy})");
    assert!(pl.path.iter().all(|c| c.yaw_rad == p.start.yaw_rad));
    assert!(valid_by_scan(&p, &pl.goal) && !collides(&p, &pl.goal));
    assert!(!valid_by_scan(&p, &p.start));
    // Without the obstacle the nearest valid pose lies to the left, and is nearer.
    let mut open = p.clone();
    open.obstacles_m.clear();
    let free = plan(&open).unwrap().plan.unwrap();
    assert!(free.goal.x_m < p.start.x_m && free.cost_m < pl.cost_m);
    // ... and that pose collides with the obstacle.
    assert!(free.path.iter().any(|c| collides(&p, c)));
    // Memory grows with the cells explored, not the grid.
    assert!(r.stats.nodes_allocated * 20 < r.stats.full_grid_cells as usize);
}

/// Report figure 6: the same scene with yaw free; the plate rotates counter-clockwise, with
/// (almost) no translation, at a lower cost than figure 5's translation.
#[test]
fn figure6_free_yaw_rotates_counter_clockwise() {
    let p = scenes::figure6_problem();
    let r = plan(&p).unwrap();
    let pl = r.plan.expect("figure 6 has a plan");
    let turn = pl.goal.yaw_rad - p.start.yaw_rad;
    let shift = (pl.goal.x_m - p.start.x_m).hypot(pl.goal.y_m - p.start.y_m);
    assert!(
        turn >= 3f64.to_radians(),
        "turned {} deg",
        turn.to_degrees()
    );
    assert!(shift <= 0.001, "shifted {shift} m");
    assert!(
        pl.path.windows(2).all(|s| s[1].yaw_rad >= s[0].yaw_rad),
        "yaw monotone CCW"
    );
    let fixed = plan(&scenes::figure5_problem()).unwrap().plan.unwrap();
    assert!(pl.cost_m < fixed.cost_m);
    assert!(valid_by_scan(&p, &pl.goal) && !collides(&p, &pl.goal));
    assert!(r.stats.nodes_allocated * 100 < r.stats.full_grid_cells as usize);
}

#[test]
fn valid_start_gives_zero_length_path() {
    let mut p = scenes::figure6_problem();
    p.start = Configuration::new(0.0159, 0.0159, 0.3);
    p.bounds = SearchBounds::around(&p.start, 0.01, 0.1);
    p.obstacles_m.clear();
    p.hole_centers_m.clear(); // no holes: every pose is valid
    let pl = plan(&p).unwrap().plan.unwrap();
    assert_eq!(pl.path, vec![p.start]);
    assert_eq!(pl.cost_m, 0.0);
}

#[test]
fn no_goal_within_bounds_is_an_answer_not_an_error() {
    let mut p = scenes::figure5_problem();
    p.bounds = SearchBounds::around(&p.start, 0.001, 0.0);
    let r = plan(&p).unwrap();
    assert!(r.plan.is_none() && !r.stats.cell_limit_reached);
    assert_eq!((r.stats.full_grid_cells, r.stats.nodes_expanded), (25, 25));
    let mut q = scenes::figure6_problem();
    q.options.max_cells = 50;
    let r = plan(&q).unwrap();
    assert!(r.plan.is_none() && r.stats.cell_limit_reached);
}

#[test]
fn rotation_weight_changes_the_trade_off() {
    // Expensive rotation: the free-yaw search stops rotating.
    let mut p = scenes::figure6_problem();
    p.rotation_weight_m_per_rad = Some(10.0);
    let pl = plan(&p).unwrap().plan.unwrap();
    assert_eq!(pl.goal.yaw_rad, p.start.yaw_rad);
    approx::assert_abs_diff_eq!(
        default_rotation_weight_m_per_rad(&scenes::figure_sensors()),
        0.035,
        epsilon = 1e-12
    );
}

#[test]
fn explored_cells_are_recorded_on_request() {
    let mut p = scenes::figure5_problem();
    p.options.record_explored = true;
    let r = plan(&p).unwrap();
    assert_eq!(r.explored.len(), r.stats.nodes_expanded);
    assert_eq!(r.explored[0], p.start);
}

fn expect_err(p: &PlanProblem, needle: &str) {
    match plan(p) {
        Err(e) => assert!(e.to_string().contains(needle), "{e} lacks {needle}"),
        Ok(_) => panic!("accepted a bad problem (expected {needle})"),
    }
}

#[test]
fn malformed_problems_are_refused_with_the_field() {
    let base = scenes::figure6_problem();
    let mut p = base.clone();
    p.hole_centers_m[3].x = f64::NAN;
    expect_err(&p, "hole_centers_m[3].x");
    let mut p = base.clone();
    p.hole_radius_m = -0.001;
    expect_err(&p, "hole_radius_m must be > 0, got -0.001");
    let mut p = base.clone();
    p.margin_m = -1e-3;
    expect_err(&p, "margin_m");
    let mut p = base.clone();
    p.resolution.xy_m = 0.0;
    expect_err(&p, "resolution.xy_m");
    let mut p = base.clone();
    p.resolution.yaw_rad = f64::INFINITY;
    expect_err(&p, "resolution.yaw_rad");
    let mut p = base.clone();
    p.sensors_in_plate_m.pop();
    assert_eq!(plan(&p).unwrap_err(), PlanError::SensorCount { count: 2 });
    let mut p = base.clone();
    p.sensors_in_plate_m.push(Point2::new(0.0, 0.0));
    assert_eq!(plan(&p).unwrap_err(), PlanError::SensorCount { count: 4 });
    let mut p = base.clone();
    p.sensors_in_plate_m = vec![
        Point2::new(0.0, 0.0),
        Point2::new(0.01, 0.0),
        Point2::new(0.02, 0.0),
    ];
    expect_err(&p, "collinear");
    let mut p = base.clone();
    p.plate_polygon_in_plate_m.truncate(2);
    expect_err(&p, "at least 3 vertices, got 2");
    let mut p = base.clone();
    p.plate_polygon_in_plate_m = vec![
        Point2::new(0.0, 0.0),
        Point2::new(0.01, 0.0),
        Point2::new(0.02, 0.0),
    ];
    expect_err(&p, "no area");
    let mut p = base.clone();
    p.plate_polygon_in_plate_m = [(0.0, 0.0), (2.0, 2.0), (2.0, 0.0), (0.0, 1.0)]
        .iter()
        .map(|&(x, y)| Point2::new(0.05 * x, 0.05 * y))
        .collect();
    expect_err(&p, "not simple: edges 0 and 2 intersect");
    let mut p = base.clone();
    p.obstacles_m[1].b = p.obstacles_m[1].a;
    expect_err(&p, "obstacles_m[1] has zero length");
    let mut p = base.clone();
    p.start.x_m = 1.0;
    expect_err(&p, "start.x_m = 1 lies outside");
    let mut p = base.clone();
    p.start.yaw_rad = f64::NAN;
    expect_err(&p, "start.yaw_rad");
    let mut p = base.clone();
    p.bounds.yaw_rad = [-4.0, 4.0];
    expect_err(&p, "more than 2π");
    let mut p = base.clone();
    p.bounds.x_m = [0.1, -0.1];
    expect_err(&p, "bounds.x_m is empty");
    let mut p = base.clone();
    p.rotation_weight_m_per_rad = Some(f64::NAN);
    expect_err(&p, "rotation_weight_m_per_rad");
    let mut p = base.clone();
    p.resolution.xy_m = 1e-9;
    expect_err(&p, "exceeds the limit");
    let mut p = base.clone();
    p.options.subdivision_depth = 30;
    expect_err(&p, "subdivision_depth");
    let mut p = base.clone();
    let s = p.start;
    p.obstacles_m.push(Segment::new(
        Point2::new(s.x_m, s.y_m),
        Point2::new(s.x_m + 0.01, s.y_m),
    ));
    assert_eq!(
        plan(&p).unwrap_err(),
        PlanError::StartInCollision { index: 2 }
    );
}

/// Same problem, same answer, bit for bit.
#[test]
fn planning_is_deterministic() {
    let p = scenes::random_problem(
        5,
        Resolution {
            xy_m: 0.001,
            yaw_rad: 0.02,
        },
        0.01,
        0.1,
    );
    assert_eq!(plan(&p).unwrap(), plan(&p).unwrap());
}
