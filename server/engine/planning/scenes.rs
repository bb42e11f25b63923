//! The source report's example scenes (section 7.4, figures 5 and 6) and a seeded generator
//! of random problems, for tests, pictures and the benchmark.
//!
//! Scene numbers (SI): holes 19.05 mm in diameter on a 31.75 mm square pitch (the report's
//! section 3.0 tubesheet), a centred grid of 11 × 11 holes with a hole at the tubesheet
//! origin; footprint margin 1 mm; a 101.6 mm (4 in) square plate with its reference point at
//! the centre (as the report notes under figure 6); three sensors at the vertices of an
//! equilateral triangle of 35 mm circumradius, apex near the top; an L-shaped obstacle (two
//! segments) to the upper left of the plate. The start was chosen (by a scan of starts) so
//! that the outcomes match the report's: fixed yaw moves up and right, free yaw rotates
//! counter-clockwise. Search at 0.5 mm / 1°, within ±40 mm and ±45° of the start.

use nalgebra::{Point2, Vector2};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{PI, TAU};

use super::geometry::{Configuration, Segment, plate_collides};
use super::{PlanProblem, Resolution, SearchBounds, SearchOptions};

/// Hole pitch of the report's tubesheet (m): 1.25 in.
pub const PITCH_M: f64 = 0.03175;
/// Hole radius (m): half of 0.75 in.
pub const HOLE_RADIUS_M: f64 = 0.009525;
/// Footprint margin (m).
pub const MARGIN_M: f64 = 0.001;

/// Hole centres of a `(2n + 1)²` square grid of pitch [`PITCH_M`] centred on the origin (m).
pub fn square_hole_grid(n: i32) -> Vec<Point2<f64>> {
    (-n..=n)
        .flat_map(|i| (-n..=n).map(move |j| Point2::new(i as f64 * PITCH_M, j as f64 * PITCH_M)))
        .collect()
}

/// The figures' plate: a 101.6 mm square centred on the reference point (m).
pub fn figure_plate() -> Vec<Point2<f64>> {
    let h = 0.0508;
    vec![
        Point2::new(-h, -h),
        Point2::new(h, -h),
        Point2::new(h, h),
        Point2::new(-h, h),
    ]
}

/// The figures' sensor triangle: equilateral, circumradius 35 mm, apex at 105° (m).
pub fn figure_sensors() -> Vec<Point2<f64>> {
    let r = 0.035;
    let apex = 105f64.to_radians();
    [apex, apex + TAU / 3.0, apex + 2.0 * TAU / 3.0]
        .iter()
        .map(|a| Point2::new(r * a.cos(), r * a.sin()))
        .collect()
}

/// Start configuration of both figures (m, m, rad): both lower sensors start over
/// holes.
pub fn figure_start() -> Configuration {
    Configuration::new(-0.005, -0.015, 0.0)
}

/// The L-shaped obstacle of the figures (m): its corner 6 mm beyond the plate's upper-left
/// corner at the start, arms of 45 mm running right and down. It stops the plate moving
/// left, the shortest fixed-yaw escape without it.
pub fn figure_obstacles() -> Vec<Segment> {
    let s = figure_start();
    let corner = Point2::new(s.x_m - 0.0508 - 0.006, s.y_m + 0.0508 + 0.006);
    vec![
        Segment::new(corner, corner + Vector2::new(0.045, 0.0)),
        Segment::new(corner, corner + Vector2::new(0.0, -0.045)),
    ]
}

fn figure_problem(fixed_yaw: bool) -> PlanProblem {
    let start = figure_start();
    PlanProblem {
        hole_centers_m: square_hole_grid(5),
        hole_radius_m: HOLE_RADIUS_M,
        margin_m: MARGIN_M,
        sensors_in_plate_m: figure_sensors(),
        plate_polygon_in_plate_m: figure_plate(),
        obstacles_m: figure_obstacles(),
        start,
        fixed_yaw,
        resolution: Resolution {
            xy_m: 0.0005,
            yaw_rad: 1f64.to_radians(),
        },
        bounds: SearchBounds::around(&start, 0.040, 45f64.to_radians()),
        rotation_weight_m_per_rad: None,
        options: SearchOptions::default(),
    }
}

/// Figure 5 of the report: fixed yaw; the plate moves up and to the right.
pub fn figure5_problem() -> PlanProblem {
    figure_problem(true)
}

/// Figure 6 of the report: the same scene with yaw free; the plate rotates
/// counter-clockwise.
pub fn figure6_problem() -> PlanProblem {
    figure_problem(false)
}

/// A random problem on the report's tubesheet (seeded): start anywhere in a pitch cell at
/// any yaw, a random sensor triangle (circumradius 20–45 mm), a plate (square, regular
/// polygon or notched, non-convex square) around it, 0–3 obstacle segments near the plate
/// but clear of it at the start, fixed yaw one time in three. Search with the given
/// resolution within `±xy_half_m`, `±yaw_half_rad` of the start.
pub fn random_problem(
    seed: u64,
    resolution: Resolution,
    xy_half_m: f64,
    yaw_half_rad: f64,
) -> PlanProblem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = Configuration::new(
        rng.random_range(-0.5..0.5) * PITCH_M,
        rng.random_range(-0.5..0.5) * PITCH_M,
        rng.random_range(-PI..PI),
    );
    let r_s: f64 = rng.random_range(0.020..0.045);
    let a0: f64 = rng.random_range(0.0..TAU);
    let sensors: Vec<Point2<f64>> = [0.0, TAU / 3.0, 2.0 * TAU / 3.0]
        .iter()
        .map(|a| {
            let a = a0 + a + rng.random_range(-0.3..0.3);
            let r = r_s * rng.random_range(0.8..1.0);
            Point2::new(r * a.cos(), r * a.sin())
        })
        .collect();
    let plate_r = r_s + rng.random_range(0.004..0.015);
    let rot: f64 = rng.random_range(0.0..TAU);
    let kind = rng.random_range(0..3u32);
    let polygon: Vec<Point2<f64>> = match kind {
        0 => {
            let n = rng.random_range(3..9u32);
            // Circumradius so that the inscribed circle still holds the sensors.
            let rc = plate_r / (PI / n as f64).cos();
            (0..n)
                .map(|i| {
                    let a = rot + TAU * i as f64 / n as f64;
                    Point2::new(rc * a.cos(), rc * a.sin())
                })
                .collect()
        }
        1 => {
            let h = plate_r;
            vec![
                Point2::new(-h, -h),
                Point2::new(h, -h),
                Point2::new(h, h),
                Point2::new(-h, h),
            ]
        }
        _ => {
            // A square with a rectangular notch cut into one side (non-convex).
            let h = plate_r;
            let w = 0.3 * h;
            vec![
                Point2::new(-h, -h),
                Point2::new(-w, -h),
                Point2::new(-w, -h + 0.25 * h),
                Point2::new(w, -h + 0.25 * h),
                Point2::new(w, -h),
                Point2::new(h, -h),
                Point2::new(h, h),
                Point2::new(-h, h),
            ]
        }
    };
    let n_obst = rng.random_range(0..4u32);
    let mut obstacles = Vec::new();
    let mut tries = 0;
    while obstacles.len() < n_obst as usize && tries < 100 {
        tries += 1;
        let ang: f64 = rng.random_range(0.0..TAU);
        let dist = plate_r + rng.random_range(0.0..0.02);
        let a = Point2::new(start.x_m + dist * ang.cos(), start.y_m + dist * ang.sin());
        let dir: f64 = rng.random_range(0.0..TAU);
        let len: f64 = rng.random_range(0.005..0.04);
        let seg = Segment::new(a, a + Vector2::new(dir.cos(), dir.sin()) * len);
        if !plate_collides(&start, &polygon, &[seg]) {
            obstacles.push(seg);
        }
    }
    PlanProblem {
        hole_centers_m: square_hole_grid(4),
        hole_radius_m: HOLE_RADIUS_M,
        margin_m: MARGIN_M,
        sensors_in_plate_m: sensors,
        plate_polygon_in_plate_m: polygon,
        obstacles_m: obstacles,
        start,
        fixed_yaw: rng.random_range(0..3u32) == 0,
        resolution,
        bounds: SearchBounds::around(&start, xy_half_m, yaw_half_rad),
        rotation_weight_m_per_rad: None,
        options: SearchOptions::default(),
    }
}
