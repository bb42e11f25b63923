//! Configuration-space planner: the nearest plate pose at which all three range-sensor
//! footprints fall on the tubesheet's flat surface, reached without touching an obstacle
//! (source report CMU-RI-TR-90-24, section 7; figures 5 and 6).
//!
//! Owns: the search over plate configurations `(x, y, θ)` parallel to the tubesheet
//! (section 7.1), the interval goal test, the SUP-INF admissibility test against obstacle
//! segments (section 7.2), the fixed-yaw mode (section 7.3), and the report's two example
//! scenes (section 7.4, in [`scenes`]).
//!
//! Frames and units: SI throughout (metres, radians). Sensor positions and the plate polygon
//! are in the `plate` frame (origin at the plate's reference point, the centre of the square
//! in the report's figures); hole centres, obstacles, the start and every result are in the
//! tubesheet plane. A configuration places plate points by `p = (x, y) + R(θ)·p_plate`.
//!
//! Search: a grid of cells of `Δxy × Δxy × Δθ` anchored at the start, stored in a lazily
//! allocated octree (only cells the search reaches exist; see `octree`); A* with zero
//! heuristic, as in the report, so the first goal popped is the nearest. **Metric**: the
//! cost of a path is its Euclidean length in `(x, y, w·θ)`, where the rotation weight `w`
//! (m/rad) defaults to the *RMS radius of the three sensors about the plate origin*,
//! `w = sqrt((|s₁|² + |s₂|² + |s₃|²)/3)`: for a small motion, the cost is then the RMS
//! distance the three sensors move (exactly so when the sensor centroid is the plate
//! origin). It can be set with [`PlanProblem::rotation_weight_m_per_rad`].
//!
//! Goal: a cell is a goal only if, for the plate *anywhere* in its box, every sensor-footprint
//! centre is at least `hole_radius + margin` from every hole centre, proven with interval
//! bounds (undecided cells are subdivided; see `cells`). The start itself is the goal when it
//! is valid (zero-length path). Obstacles: a cell is admitted only if the plate polygon can
//! touch no obstacle segment anywhere in its box; consecutive path cells are neighbours, so
//! the whole swept path is certified collision-free, not only its waypoints.
//!
//! Meets: the range-sensing procedure (docking) builds a [`PlanProblem`] from the tubesheet
//! model and the end effector, and calls [`plan`]; the CLI edge (`planning_cli`) converts the
//! JSON problem format (mm, degrees) to this SI API once.

mod cells;
mod geometry;
mod holes;
mod interval;
mod octree;
pub mod scenes;
mod search;
#[cfg(test)]
mod tests;
pub mod trajectory;

use nalgebra::Point2;
use thiserror::Error;

pub use cells::CellBox;
pub use geometry::{Configuration, Segment, plate_collides, point_in_polygon, segments_intersect};
pub use interval::Interval;

use search::{CELL_RECORD_BYTES, Space, TREE_NODE_BYTES, astar};

/// Grid resolution of the configuration space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolution {
    /// Cell side in x and y (m).
    pub xy_m: f64,
    /// Cell side in yaw (rad).
    pub yaw_rad: f64,
}

/// Search bounds: the cells whose centres lie in these closed ranges are searched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchBounds {
    /// `[min, max]` of the reference point's x (m).
    pub x_m: [f64; 2],
    /// `[min, max]` of the reference point's y (m).
    pub y_m: [f64; 2],
    /// `[min, max]` of the yaw (rad); the span may not exceed 2π.
    pub yaw_rad: [f64; 2],
}

impl SearchBounds {
    /// Bounds `start ± (xy_half_m, xy_half_m, yaw_half_rad)`, the issue's `bounds` field.
    pub fn around(start: &Configuration, xy_half_m: f64, yaw_half_rad: f64) -> Self {
        Self {
            x_m: [start.x_m - xy_half_m, start.x_m + xy_half_m],
            y_m: [start.y_m - xy_half_m, start.y_m + xy_half_m],
            yaw_rad: [start.yaw_rad - yaw_half_rad, start.yaw_rad + yaw_half_rad],
        }
    }
}

/// Tuning of the search that does not change the problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchOptions {
    /// How many times an undecided cell is split into octants in the goal and
    /// admissibility tests (0 = never). Default 2.
    pub subdivision_depth: u32,
    /// Give up (no path, `cell_limit_reached`) once this many cells are allocated.
    /// Default 4 000 000 (about 100 MB).
    pub max_cells: usize,
    /// Keep the centres of expanded cells in [`PlanReport::explored`] (for pictures).
    pub record_explored: bool,
}

impl Default for SearchOptions {
    fn default() -> Self {
        Self {
            subdivision_depth: 2,
            max_cells: 4_000_000,
            record_explored: false,
        }
    }
}

/// One planning problem (SI units; frames as in the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanProblem {
    /// Hole centres in the tubesheet plane (m).
    pub hole_centers_m: Vec<Point2<f64>>,
    /// Hole radius (m), > 0.
    pub hole_radius_m: f64,
    /// Clearance a footprint centre must keep beyond the hole radius (m), >= 0.
    pub margin_m: f64,
    /// Exactly three range-sensor footprint centres in the plate frame (m), not collinear.
    pub sensors_in_plate_m: Vec<Point2<f64>>,
    /// Plate outline in the plate frame (m): a simple polygon, either orientation.
    pub plate_polygon_in_plate_m: Vec<Point2<f64>>,
    /// Obstacle segments in the tubesheet plane (m).
    pub obstacles_m: Vec<Segment>,
    /// Start configuration (tubesheet plane).
    pub start: Configuration,
    /// Keep the start's yaw (search the x-y slice only; section 7.3).
    pub fixed_yaw: bool,
    /// Grid resolution.
    pub resolution: Resolution,
    /// Search bounds; must contain the start.
    pub bounds: SearchBounds,
    /// Rotation weight `w` (m/rad) of the metric; `None` = RMS sensor radius.
    pub rotation_weight_m_per_rad: Option<f64>,
    /// Search tuning.
    pub options: SearchOptions,
}

/// A planned motion.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedPath {
    /// Configurations from the start (first) to the goal (last); neighbouring grid cells.
    pub path: Vec<Configuration>,
    /// The goal configuration (centre of the goal cell, or the start itself).
    pub goal: Configuration,
    /// The goal cell's box, every configuration of which is valid (a point box when the
    /// start itself is the goal).
    pub goal_cell: CellBox,
    /// Path length in the `(x, y, w·θ)` metric (m).
    pub cost_m: f64,
}

/// Counters of one search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchStats {
    /// Cells popped from the open list and expanded.
    pub nodes_expanded: usize,
    /// Cells allocated (reached by the search, admitted or not).
    pub nodes_allocated: usize,
    /// Internal octree nodes allocated.
    pub tree_nodes: usize,
    /// Approximate bytes held by cells and tree nodes.
    pub bytes_allocated: usize,
    /// Cells of the full grid within the bounds (never allocated).
    pub full_grid_cells: u64,
    /// True when the search stopped at `max_cells` rather than exhausting the bounds.
    pub cell_limit_reached: bool,
    /// Holes and obstacles within reach of the search, after the one-off filter.
    pub holes_in_reach: usize,
    /// Obstacles within reach of the search.
    pub obstacles_in_reach: usize,
    /// The rotation weight used by the metric (m/rad).
    pub rotation_weight_m_per_rad: f64,
}

/// Result of [`plan`]: a path, or `None` when no valid configuration is reachable within
/// the bounds (or the cell limit was reached, see `stats`).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanReport {
    /// The planned motion, if one exists within the bounds.
    pub plan: Option<PlannedPath>,
    /// Search counters.
    pub stats: SearchStats,
    /// Centres of the expanded cells, in expansion order, when requested.
    pub explored: Vec<Configuration>,
}

/// Why a problem could not be planned. Every variant names the offending field and value.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PlanError {
    /// A number is NaN or infinite.
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: String, value: f64 },
    /// A number must be strictly positive.
    #[error("{field} must be > 0, got {value}")]
    NotPositive { field: String, value: f64 },
    /// A number must not be negative.
    #[error("{field} must be >= 0, got {value}")]
    Negative { field: String, value: f64 },
    /// Not exactly three sensors.
    #[error("sensors_in_plate_m must hold exactly 3 sensors, got {count}")]
    SensorCount { count: usize },
    /// The three sensors are collinear or coincide.
    #[error("sensors_in_plate_m are collinear or coincide (triangle area {area_m2:e} m²)")]
    DegenerateSensors { area_m2: f64 },
    /// Fewer than three polygon vertices.
    #[error("plate_polygon_in_plate_m needs at least 3 vertices, got {count}")]
    TooFewVertices { count: usize },
    /// The polygon has (near) zero area.
    #[error("plate_polygon_in_plate_m has no area ({area_m2:e} m²)")]
    DegeneratePolygon { area_m2: f64 },
    /// Two non-adjacent polygon edges intersect.
    #[error("plate_polygon_in_plate_m is not simple: edges {edge_a} and {edge_b} intersect")]
    SelfIntersectingPolygon { edge_a: usize, edge_b: usize },
    /// An obstacle segment of zero length.
    #[error("obstacles_m[{index}] has zero length")]
    ZeroLengthObstacle { index: usize },
    /// A bounds range with min > max.
    #[error("{field} is empty: min {min} > max {max}")]
    EmptyBounds {
        field: &'static str,
        min: f64,
        max: f64,
    },
    /// The yaw bounds span more than a full turn.
    #[error("bounds.yaw_rad spans {span_rad} rad, more than 2π")]
    YawSpanTooWide { span_rad: f64 },
    /// The start lies outside the bounds.
    #[error("start.{field} = {value} lies outside the bounds [{min}, {max}]")]
    StartOutOfBounds {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// Too many cells along one axis for the octree's addressing.
    #[error("{field}: {cells} cells along one axis exceeds the limit {limit}")]
    GridTooLarge {
        field: &'static str,
        cells: f64,
        limit: u32,
    },
    /// The plate already touches an obstacle at the start.
    #[error("the plate touches obstacles_m[{index}] at the start configuration")]
    StartInCollision { index: usize },
    /// Subdivision depth too large.
    #[error("options.subdivision_depth = {value} exceeds the limit {limit}")]
    SubdivisionTooDeep { value: u32, limit: u32 },
    /// Cell limit zero.
    #[error("options.max_cells must be >= 1, got 0")]
    ZeroCellLimit,
}

/// Most cells along one axis (octree coordinates stay well inside u32).
const MAX_CELLS_PER_AXIS: u32 = 1 << 20;
/// Deepest allowed subdivision of an undecided cell.
const MAX_SUBDIVISION_DEPTH: u32 = 8;

fn finite(field: impl Fn() -> String, value: f64) -> Result<f64, PlanError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(PlanError::NotFinite {
            field: field(),
            value,
        })
    }
}

fn positive(field: &str, value: f64) -> Result<f64, PlanError> {
    finite(|| field.to_string(), value)?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err(PlanError::NotPositive {
            field: field.to_string(),
            value,
        })
    }
}

fn finite_point(field: &str, i: usize, p: &Point2<f64>) -> Result<(), PlanError> {
    finite(|| format!("{field}[{i}].x"), p.x)?;
    finite(|| format!("{field}[{i}].y"), p.y)?;
    Ok(())
}

/// The rotation weight (m/rad) of the default metric: RMS distance of the sensors from the
/// plate origin (see the module docs).
pub fn default_rotation_weight_m_per_rad(sensors_in_plate_m: &[Point2<f64>]) -> f64 {
    if sensors_in_plate_m.is_empty() {
        return 0.0;
    }
    let mean_sq = sensors_in_plate_m
        .iter()
        .map(|s| s.coords.norm_squared())
        .sum::<f64>()
        / sensors_in_plate_m.len() as f64;
    mean_sq.sqrt()
}

/// Index range `[lo, hi]` of cell centres `origin + i·step` inside `[min, max]`.
fn axis_range(
    field: &'static str,
    origin: f64,
    step: f64,
    min: f64,
    max: f64,
) -> Result<(i32, i32), PlanError> {
    let tol = 1e-9;
    let lo_f = ((min - origin) / step - tol).ceil();
    let hi_f = ((max - origin) / step + tol).floor();
    let count = hi_f - lo_f + 1.0;
    if count.is_nan() || count > MAX_CELLS_PER_AXIS as f64 {
        return Err(PlanError::GridTooLarge {
            field,
            cells: count,
            limit: MAX_CELLS_PER_AXIS,
        });
    }
    Ok((lo_f as i32, hi_f as i32))
}

/// Checks a problem and prepares its search space.
fn prepare(problem: &PlanProblem) -> Result<(Space, f64), PlanError> {
    for (i, h) in problem.hole_centers_m.iter().enumerate() {
        finite_point("hole_centers_m", i, h)?;
    }
    let hole_radius_m = positive("hole_radius_m", problem.hole_radius_m)?;
    let margin_m = finite(|| "margin_m".into(), problem.margin_m)?;
    if margin_m < 0.0 {
        return Err(PlanError::Negative {
            field: "margin_m".into(),
            value: margin_m,
        });
    }
    let sensors = &problem.sensors_in_plate_m;
    if sensors.len() != 3 {
        return Err(PlanError::SensorCount {
            count: sensors.len(),
        });
    }
    for (i, s) in sensors.iter().enumerate() {
        finite_point("sensors_in_plate_m", i, s)?;
    }
    let area_m2 = 0.5 * geometry::orient(&sensors[0], &sensors[1], &sensors[2]).abs();
    let scale = sensors
        .iter()
        .map(|s| (s - sensors[0]).norm())
        .fold(0.0, f64::max);
    if area_m2 <= 1e-6 * scale * scale || area_m2 < 1e-14 {
        return Err(PlanError::DegenerateSensors { area_m2 });
    }
    let polygon = &problem.plate_polygon_in_plate_m;
    if polygon.len() < 3 {
        return Err(PlanError::TooFewVertices {
            count: polygon.len(),
        });
    }
    for (i, p) in polygon.iter().enumerate() {
        finite_point("plate_polygon_in_plate_m", i, p)?;
    }
    let poly_area = geometry::polygon_signed_area(polygon).abs();
    if poly_area < 1e-12 {
        return Err(PlanError::DegeneratePolygon { area_m2: poly_area });
    }
    if let Some((edge_a, edge_b)) = geometry::first_self_intersection(polygon) {
        return Err(PlanError::SelfIntersectingPolygon { edge_a, edge_b });
    }
    for (i, s) in problem.obstacles_m.iter().enumerate() {
        finite_point("obstacles_m.a", i, &s.a)?;
        finite_point("obstacles_m.b", i, &s.b)?;
        if s.a == s.b {
            return Err(PlanError::ZeroLengthObstacle { index: i });
        }
    }
    let start = problem.start;
    finite(|| "start.x_m".into(), start.x_m)?;
    finite(|| "start.y_m".into(), start.y_m)?;
    finite(|| "start.yaw_rad".into(), start.yaw_rad)?;
    let step_xy_m = positive("resolution.xy_m", problem.resolution.xy_m)?;
    let step_yaw_rad = positive("resolution.yaw_rad", problem.resolution.yaw_rad)?;
    let b = &problem.bounds;
    let axes: [(&'static str, &'static str, [f64; 2], f64); 3] = [
        ("bounds.x_m", "x_m", b.x_m, start.x_m),
        ("bounds.y_m", "y_m", b.y_m, start.y_m),
        ("bounds.yaw_rad", "yaw_rad", b.yaw_rad, start.yaw_rad),
    ];
    for (field, start_field, [min, max], value) in axes {
        finite(|| format!("{field}[0]"), min)?;
        finite(|| format!("{field}[1]"), max)?;
        if min > max {
            return Err(PlanError::EmptyBounds { field, min, max });
        }
        if value < min || value > max {
            return Err(PlanError::StartOutOfBounds {
                field: start_field,
                value,
                min,
                max,
            });
        }
    }
    let span_rad = b.yaw_rad[1] - b.yaw_rad[0];
    if span_rad > std::f64::consts::TAU {
        return Err(PlanError::YawSpanTooWide { span_rad });
    }
    let weight = match problem.rotation_weight_m_per_rad {
        Some(w) => positive("rotation_weight_m_per_rad", w)?,
        None => default_rotation_weight_m_per_rad(sensors),
    };
    let opts = &problem.options;
    if opts.subdivision_depth > MAX_SUBDIVISION_DEPTH {
        return Err(PlanError::SubdivisionTooDeep {
            value: opts.subdivision_depth,
            limit: MAX_SUBDIVISION_DEPTH,
        });
    }
    if opts.max_cells == 0 {
        return Err(PlanError::ZeroCellLimit);
    }

    let (xl, xh) = axis_range("bounds.x_m", start.x_m, step_xy_m, b.x_m[0], b.x_m[1])?;
    let (yl, yh) = axis_range("bounds.y_m", start.y_m, step_xy_m, b.y_m[0], b.y_m[1])?;
    let (tl, th) = if problem.fixed_yaw {
        (0, 0)
    } else {
        axis_range(
            "bounds.yaw_rad",
            start.yaw_rad,
            step_yaw_rad,
            b.yaw_rad[0],
            b.yaw_rad[1],
        )?
    };
    let h = 0.5 * step_xy_m;
    let reach_lo = Point2::new(
        start.x_m + xl as f64 * step_xy_m - h,
        start.y_m + yl as f64 * step_xy_m - h,
    );
    let reach_hi = Point2::new(
        start.x_m + xh as f64 * step_xy_m + h,
        start.y_m + yh as f64 * step_xy_m + h,
    );
    let scene = cells::Scene::new(
        &problem.hole_centers_m,
        hole_radius_m + margin_m,
        [sensors[0], sensors[1], sensors[2]],
        polygon,
        &problem.obstacles_m,
        reach_lo,
        reach_hi,
        opts.subdivision_depth,
    );
    if scene.config_collides(&start) {
        let index = (0..problem.obstacles_m.len())
            .find(|&i| plate_collides(&start, polygon, &problem.obstacles_m[i..=i]))
            .unwrap_or(0);
        return Err(PlanError::StartInCollision { index });
    }
    let space = Space::new(
        scene,
        start,
        step_xy_m,
        step_yaw_rad,
        problem.fixed_yaw,
        [xl, yl, tl],
        [xh, yh, th],
        weight,
    );
    Ok((space, weight))
}

/// Plans the shortest admissible motion from `problem.start` to the nearest configuration
/// where all three sensor footprints are clear of every hole (source report, section 7).
///
/// Returns `Ok(report)` with `report.plan == None` when no goal is reachable within the
/// bounds (or the cell limit stopped the search: `report.stats.cell_limit_reached`), and
/// `Err` for a malformed problem or a start where the plate already touches an obstacle.
pub fn plan(problem: &PlanProblem) -> Result<PlanReport, PlanError> {
    let (space, weight) = prepare(problem)?;
    // Cell ids are u32; memory runs out long before this cap matters.
    let max_cells = problem.options.max_cells.min(u32::MAX as usize - 1);
    let out = astar(&space, max_cells, problem.options.record_explored);
    let ext = space.extent();
    let (holes_in_reach, obstacles_in_reach) = space.scene.kept_counts();
    let stats = SearchStats {
        nodes_expanded: out.expanded,
        nodes_allocated: out.allocated,
        tree_nodes: out.tree_nodes,
        bytes_allocated: out.allocated * CELL_RECORD_BYTES + out.tree_nodes * TREE_NODE_BYTES,
        full_grid_cells: ext.iter().map(|&e| e as u64).product(),
        cell_limit_reached: out.cell_limit_reached,
        holes_in_reach,
        obstacles_in_reach,
        rotation_weight_m_per_rad: weight,
    };
    let plan = out.path.map(|(cells, cost_m)| {
        let path: Vec<Configuration> = cells.iter().map(|&c| space.centre(c)).collect();
        let goal_index = *cells.last().unwrap_or(&[0, 0, 0]);
        let goal = space.centre(goal_index);
        let goal_cell = if goal_index == [0, 0, 0] {
            CellBox {
                x_m: Interval::point(goal.x_m),
                y_m: Interval::point(goal.y_m),
                yaw_rad: Interval::point(goal.yaw_rad),
            }
        } else {
            space.cell_box(goal_index)
        };
        PlannedPath {
            path,
            goal,
            goal_cell,
            cost_m,
        }
    });
    let explored = out.explored.iter().map(|&c| space.centre(c)).collect();
    Ok(PlanReport {
        plan,
        stats,
        explored,
    })
}

/// The scenario mode: the planning problem for the real cell, built from the tubesheet MODEL
/// (hole estimates, open or unknown holes; plugged and sleeved holes are solid and read well)
/// and the end effector (its three range sensors and plate outline), with the divider wall as
/// an obstacle segment in the plane. `start` is the plate's configuration in the tubesheet
/// plane; holes are gathered within the search bounds plus the sensors' reach (grid lookup).
pub fn problem_from_model(
    model: &crate::engine::geometry::TubesheetModel,
    end_effector: &crate::engine::geometry::EndEffector,
    start: Configuration,
    margin_m: f64,
    resolution: Resolution,
    xy_half_m: f64,
    yaw_half_rad: f64,
) -> PlanProblem {
    use crate::engine::geometry::HoleStatus;
    let ee = end_effector;
    let reach = ee
        .range_sensors
        .iter()
        .map(|p| p.coords.norm())
        .fold(0.0, f64::max);
    let grid = &model.grid;
    let mut hole_radius_m: f64 = grid.spec.hole_diameter_m / 2.0;
    let mut hole_centers_m = Vec::new();
    let center = nalgebra::Vector2::new(start.x_m, start.y_m);
    for id in grid.holes_near(
        center,
        xy_half_m * std::f64::consts::SQRT_2 + reach + grid.spec.pitch_m,
    ) {
        let Some(e) = model.hole(id) else { continue };
        if matches!(e.status, HoleStatus::Plugged | HoleStatus::Sleeved) {
            continue;
        }
        if let Some(c) = model.hole_center_in_tubesheet(id) {
            hole_centers_m.push(Point2::new(c.x, c.y));
            hole_radius_m = hole_radius_m.max(grid.diameter(id) / 2.0);
        }
    }
    let [w, h] = ee.plate_size_m;
    let plate_polygon_in_plate_m = vec![
        Point2::new(-w / 2.0, -h / 2.0),
        Point2::new(w / 2.0, -h / 2.0),
        Point2::new(w / 2.0, h / 2.0),
        Point2::new(-w / 2.0, h / 2.0),
    ];
    // The divider runs along the sheet's x axis, `divider_to_row1_m` below row 1.
    let y_div = -grid.spec.divider_to_row1_m;
    let x_far = grid.cols as f64 * grid.spec.pitch_m;
    let obstacles_m = vec![Segment {
        a: Point2::new(-grid.spec.pitch_m, y_div),
        b: Point2::new(x_far, y_div),
    }];
    PlanProblem {
        hole_centers_m,
        hole_radius_m,
        margin_m,
        sensors_in_plate_m: ee.range_sensors.to_vec(),
        plate_polygon_in_plate_m,
        obstacles_m,
        start,
        fixed_yaw: false,
        resolution,
        bounds: SearchBounds::around(&start, xy_half_m, yaw_half_rad),
        rotation_weight_m_per_rad: None,
        options: SearchOptions::default(),
    }
}
