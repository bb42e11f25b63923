//! `tubedock bench plan`: planning time and memory for the report's figure 5 and 6 scenes
//! and a seeded set of random problems ([`crate::engine::planning::scenes`]). A timing
//! benchmark: the `*_ms` fields are wall-clock and differ on every run; every other field is
//! the same for the same seed. Lengths in mm, angles in degrees.

use serde::Serialize;

use crate::engine::planning::{PlanError, PlanProblem, Resolution, scenes};
use crate::tools::Report;
use crate::tools::formats::plan::{StepFile, mm, timed_plan};

/// A built-in scene the planner refused (a bug in the scene or the planner, not bad input).
#[derive(Debug, thiserror::Error)]
#[error("{scene}: problem: {source}")]
pub struct SceneError {
    pub scene: &'static str,
    #[source]
    pub source: PlanError,
}

/// One scene planned `runs` times: the median time and the last run's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneBench {
    pub runs: usize,
    /// Timing (wall-clock, ms).
    pub median_ms: f64,
    pub found: bool,
    pub cost_mm: Option<f64>,
    pub nodes_expanded: usize,
    pub nodes_allocated: usize,
    pub tree_nodes: usize,
    pub bytes_allocated: usize,
    pub full_grid_cells: u64,
    pub allocated_fraction_of_grid: f64,
}

/// The random problems' figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RandomBench {
    pub seed: u64,
    pub problems: usize,
    pub fixed_yaw_problems: usize,
    pub found: usize,
    /// Problems the planner refused.
    pub errors: usize,
    /// Timings (wall-clock, ms); `null` with no problems.
    pub median_ms: f64,
    pub p90_ms: f64,
    pub max_ms: f64,
    pub median_nodes_allocated: f64,
    pub max_nodes_allocated: usize,
    pub max_bytes_allocated: usize,
    pub median_allocated_fraction_of_grid: f64,
    /// Smallest and largest full grid over the problems (`[u64::MAX, 0]` with none).
    pub full_grid_cells_range: [u64; 2],
}

/// `tubedock bench plan`'s document.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanBench {
    pub resolution: StepFile,
    pub bounds: StepFile,
    /// The target for each median, ms.
    pub target_median_ms: f64,
    pub figure5: SceneBench,
    pub figure6: SceneBench,
    pub random: RandomBench,
}

impl Report for PlanBench {}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Plans `p` `runs` times (at least once).
fn scene_bench(
    scene: &'static str,
    p: &PlanProblem,
    runs: usize,
) -> Result<SceneBench, SceneError> {
    let plan = || timed_plan(p).map_err(|source| SceneError { scene, source });
    let (mut r, t) = plan()?;
    let mut ms = vec![t];
    for _ in 1..runs {
        let (last, t) = plan()?;
        ms.push(t);
        r = last;
    }
    Ok(SceneBench {
        runs,
        median_ms: median(&mut ms),
        found: r.plan.is_some(),
        cost_mm: r.plan.as_ref().map(|pl| mm(pl.cost_m)),
        nodes_expanded: r.stats.nodes_expanded,
        nodes_allocated: r.stats.nodes_allocated,
        tree_nodes: r.stats.tree_nodes,
        bytes_allocated: r.stats.bytes_allocated,
        full_grid_cells: r.stats.full_grid_cells,
        allocated_fraction_of_grid: r.stats.nodes_allocated as f64 / r.stats.full_grid_cells as f64,
    })
}

/// `tubedock bench plan`: median planning time (ms) at 0.5 mm / 1° within ±40 mm / ±45° for
/// the figure-5 scene, the figure-6 scene (21 runs each) and `random_problems` seeded random
/// problems (seeds `seed..seed + n`), with memory figures: cells allocated against the full
/// grid. Target of the issue: ≤ 2 ms each. Run it on an optimised build.
pub fn bench_plan(seed: u64, random_problems: usize) -> Result<PlanBench, SceneError> {
    let runs = 21;
    let figure5 = scene_bench("figure5", &scenes::figure5_problem(), runs)?;
    let figure6 = scene_bench("figure6", &scenes::figure6_problem(), runs)?;
    let res = Resolution {
        xy_m: 0.0005,
        yaw_rad: 1f64.to_radians(),
    };
    let (mut ms, mut alloc, mut frac) = (Vec::new(), Vec::new(), Vec::new());
    let (mut found, mut errors, mut fixed, mut max_alloc, mut max_bytes) =
        (0, 0, 0, 0usize, 0usize);
    let mut full_grid = (u64::MAX, 0u64);
    for i in 0..random_problems {
        let p = scenes::random_problem(seed.wrapping_add(i as u64), res, 0.040, 45f64.to_radians());
        fixed += p.fixed_yaw as usize;
        match timed_plan(&p) {
            Ok((r, t)) => {
                ms.push(t);
                found += r.plan.is_some() as usize;
                alloc.push(r.stats.nodes_allocated as f64);
                frac.push(r.stats.nodes_allocated as f64 / r.stats.full_grid_cells as f64);
                max_alloc = max_alloc.max(r.stats.nodes_allocated);
                max_bytes = max_bytes.max(r.stats.bytes_allocated);
                full_grid = (
                    full_grid.0.min(r.stats.full_grid_cells),
                    full_grid.1.max(r.stats.full_grid_cells),
                );
            }
            Err(_) => errors += 1,
        }
    }
    Ok(PlanBench {
        resolution: StepFile {
            xy_mm: 0.5,
            yaw_deg: 1.0,
        },
        bounds: StepFile {
            xy_mm: 40.0,
            yaw_deg: 45.0,
        },
        target_median_ms: 2.0,
        figure5,
        figure6,
        random: RandomBench {
            seed,
            problems: random_problems,
            fixed_yaw_problems: fixed,
            found,
            errors,
            median_ms: median(&mut ms),
            p90_ms: quantile(&mut ms, 0.9),
            max_ms: quantile(&mut ms, 1.0),
            median_nodes_allocated: median(&mut alloc),
            max_nodes_allocated: max_alloc,
            max_bytes_allocated: max_bytes,
            median_allocated_fraction_of_grid: median(&mut frac),
            full_grid_cells_range: [full_grid.0, full_grid.1],
        },
    })
}
