//! CLI edge of the planner (`tubedock plan`, `tubedock bench plan`): parses the issue's JSON
//! problem format (millimetres, degrees; tubesheet plane, sensors and polygon in the plate
//! frame), converts it once to the engine's SI problem, runs the engine, and returns the
//! output JSON, an SVG picture in the style of the report's figures 5 and 6, or benchmark
//! figures. Measures time with `Instant`; never prints or touches files (the caller does).

use std::time::Instant;

use nalgebra::Point2;
use serde::Deserialize;
use serde_json::{Value, json};

use crate::engine::planning::{
    Configuration, PlanProblem, PlanReport, Resolution, SearchBounds, SearchOptions, Segment, plan,
    scenes,
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StepJson {
    xy_mm: f64,
    yaw_deg: f64,
}

/// The issue's problem format (mm, degrees).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProblemJson {
    hole_centers_mm: Vec<[f64; 2]>,
    hole_radius_mm: f64,
    sensors_mm: Vec<[f64; 2]>,
    margin_mm: f64,
    plate_polygon_mm: Vec<[f64; 2]>,
    #[serde(default)]
    obstacles_mm: Vec<[[f64; 2]; 2]>,
    start: [f64; 3],
    #[serde(default)]
    fixed_yaw: bool,
    resolution: StepJson,
    bounds: StepJson,
    #[serde(default)]
    rotation_weight_mm_per_rad: Option<f64>,
}

const M_PER_MM: f64 = 1e-3;

fn pt(p: &[f64; 2]) -> Point2<f64> {
    Point2::new(p[0] * M_PER_MM, p[1] * M_PER_MM)
}

/// Parses a problem in the issue's JSON format and converts it to the engine's SI problem.
/// Errors name the offending field (serde's message for shape errors, ours for values the
/// JSON format owns; the engine checks the rest when planning).
pub fn parse_problem(problem_json: &str) -> Result<PlanProblem, String> {
    let p: ProblemJson =
        serde_json::from_str(problem_json).map_err(|e| format!("problem JSON: {e}"))?;
    for (field, v) in [
        ("bounds.xy_mm", p.bounds.xy_mm),
        ("bounds.yaw_deg", p.bounds.yaw_deg),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(format!(
                "problem JSON: {field} must be a finite number >= 0, got {v}"
            ));
        }
    }
    let start = Configuration::new(
        p.start[0] * M_PER_MM,
        p.start[1] * M_PER_MM,
        p.start[2].to_radians(),
    );
    Ok(PlanProblem {
        hole_centers_m: p.hole_centers_mm.iter().map(pt).collect(),
        hole_radius_m: p.hole_radius_mm * M_PER_MM,
        margin_m: p.margin_mm * M_PER_MM,
        sensors_in_plate_m: p.sensors_mm.iter().map(pt).collect(),
        plate_polygon_in_plate_m: p.plate_polygon_mm.iter().map(pt).collect(),
        obstacles_m: p
            .obstacles_mm
            .iter()
            .map(|s| Segment::new(pt(&s[0]), pt(&s[1])))
            .collect(),
        start,
        fixed_yaw: p.fixed_yaw,
        resolution: Resolution {
            xy_m: p.resolution.xy_mm * M_PER_MM,
            yaw_rad: p.resolution.yaw_deg.to_radians(),
        },
        bounds: SearchBounds::around(
            &start,
            p.bounds.xy_mm * M_PER_MM,
            p.bounds.yaw_deg.to_radians(),
        ),
        rotation_weight_m_per_rad: p.rotation_weight_mm_per_rad.map(|w| w * M_PER_MM),
        options: SearchOptions::default(),
    })
}

/// Rounds away float noise below a picometre (values in mm) for readable JSON.
fn mm(v_m: f64) -> f64 {
    (v_m / M_PER_MM * 1e9).round() / 1e9
}

fn deg(v_rad: f64) -> f64 {
    (v_rad.to_degrees() * 1e9).round() / 1e9
}

fn config_json(c: &Configuration) -> Value {
    json!([mm(c.x_m), mm(c.y_m), deg(c.yaw_rad)])
}

/// Writes an engine problem in the issue's JSON format. The bounds must be symmetric about
/// the start (as the format's half-widths are).
pub fn problem_to_json(p: &PlanProblem) -> Result<Value, String> {
    let xy_half = p.start.x_m - p.bounds.x_m[0];
    let yaw_half = p.start.yaw_rad - p.bounds.yaw_rad[0];
    let symmetric = SearchBounds::around(&p.start, xy_half, yaw_half);
    let close =
        |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12;
    if !(close(symmetric.x_m, p.bounds.x_m)
        && close(symmetric.y_m, p.bounds.y_m)
        && close(symmetric.yaw_rad, p.bounds.yaw_rad))
    {
        return Err("bounds are not symmetric about the start".into());
    }
    let pts = |v: &[Point2<f64>]| {
        v.iter()
            .map(|q| json!([mm(q.x), mm(q.y)]))
            .collect::<Vec<_>>()
    };
    Ok(json!({
        "hole_centers_mm": pts(&p.hole_centers_m),
        "hole_radius_mm": mm(p.hole_radius_m),
        "sensors_mm": pts(&p.sensors_in_plate_m),
        "margin_mm": mm(p.margin_m),
        "plate_polygon_mm": pts(&p.plate_polygon_in_plate_m),
        "obstacles_mm": p.obstacles_m.iter().map(|s| json!([[mm(s.a.x), mm(s.a.y)], [mm(s.b.x), mm(s.b.y)]])).collect::<Vec<_>>(),
        "start": config_json(&p.start),
        "fixed_yaw": p.fixed_yaw,
        "resolution": {"xy_mm": mm(p.resolution.xy_m), "yaw_deg": deg(p.resolution.yaw_rad)},
        "bounds": {"xy_mm": mm(xy_half), "yaw_deg": deg(yaw_half)},
        "rotation_weight_mm_per_rad": p.rotation_weight_m_per_rad.map(mm),
    }))
}

fn timed_plan(p: &PlanProblem) -> Result<(PlanReport, f64), String> {
    let t = Instant::now();
    let report = plan(p).map_err(|e| format!("problem: {e}"))?;
    Ok((report, t.elapsed().as_secs_f64() * 1e3))
}

fn output_json(report: &PlanReport, ms: f64) -> Value {
    match &report.plan {
        Some(pl) => json!({
            "found": true,
            "goal": config_json(&pl.goal),
            "path": pl.path.iter().map(config_json).collect::<Vec<_>>(),
            "cost_mm": mm(pl.cost_m),
            "nodes_expanded": report.stats.nodes_expanded,
            "nodes_allocated": report.stats.nodes_allocated,
            "ms": ms,
        }),
        None => json!({
            "found": false,
            "goal": null,
            "path": [],
            "cost_mm": null,
            "nodes_expanded": report.stats.nodes_expanded,
            "nodes_allocated": report.stats.nodes_allocated,
            "ms": ms,
            "reason": if report.stats.cell_limit_reached {
                "cell limit reached before a valid configuration was found"
            } else {
                "no valid configuration within the search bounds"
            },
        }),
    }
}

/// `tubedock plan PROBLEM.json --json`: the issue's output document, `ms` measured around
/// the engine call (validation and search; JSON parsing excluded). A problem with no valid
/// configuration in bounds gives `"found": false` (plus a `"reason"`), not an error.
pub fn run_plan(problem_json: &str) -> Result<Value, String> {
    let p = parse_problem(problem_json)?;
    let (report, ms) = timed_plan(&p)?;
    Ok(output_json(&report, ms))
}

/// `tubedock plan PROBLEM.json --svg OUT.svg`: the picture alone (see [`plan_and_render`]).
pub fn render_svg(problem_json: &str) -> Result<String, String> {
    plan_and_render(problem_json).map(|(_, svg)| svg)
}

/// Plans once and returns both the output JSON and the SVG picture (holes with their
/// margin, obstacle segments, the plate and sensor triangle at start and goal, the path of
/// the reference point and the explored cells as dots, as in the report's figures 5–6).
pub fn plan_and_render(problem_json: &str) -> Result<(Value, String), String> {
    let mut p = parse_problem(problem_json)?;
    p.options.record_explored = true;
    let (report, ms) = timed_plan(&p)?;
    Ok((output_json(&report, ms), svg(&p, &report)))
}

fn svg(p: &PlanProblem, r: &PlanReport) -> String {
    use std::fmt::Write;
    let to_mm = |v: f64| v / M_PER_MM;
    let placed = |c: &Configuration, pts: &[Point2<f64>]| -> Vec<Point2<f64>> {
        pts.iter().map(|q| c.tubesheet_from_plate(q)).collect()
    };
    let goal = r.plan.as_ref().map(|pl| pl.goal);
    let mut poses = vec![p.start];
    poses.extend(goal);
    // View: the plate at start and goal and the obstacles, plus a border.
    let (mut lo, mut hi) = (
        Point2::new(f64::MAX, f64::MAX),
        Point2::new(f64::MIN, f64::MIN),
    );
    let mut grow = |q: &Point2<f64>| {
        lo = Point2::new(lo.x.min(q.x), lo.y.min(q.y));
        hi = Point2::new(hi.x.max(q.x), hi.y.max(q.y));
    };
    for c in &poses {
        placed(c, &p.plate_polygon_in_plate_m)
            .iter()
            .for_each(&mut grow);
    }
    for s in &p.obstacles_m {
        grow(&s.a);
        grow(&s.b);
    }
    let border = 0.015;
    let (x0, y0) = (to_mm(lo.x - border), to_mm(lo.y - border));
    let (w, h) = (
        to_mm(hi.x - lo.x + 2.0 * border),
        to_mm(hi.y - lo.y + 2.0 * border),
    );
    let title_h = 0.09 * h.max(w);
    let mut s = String::new();
    let px_w = 900.0;
    let _ = writeln!(
        s,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{px_w}" height="{:.0}" viewBox="{x0:.3} {:.3} {w:.3} {:.3}">"##,
        px_w * (h + title_h) / w,
        -(y0 + h) - title_h,
        h + title_h
    );
    let _ = writeln!(
        s,
        r##"<rect x="{x0:.3}" y="{:.3}" width="{w:.3}" height="{:.3}" fill="white"/>"##,
        -(y0 + h) - title_h,
        h + title_h
    );
    // Title band and legend, drawn last (over any hole reaching into the band), unflipped.
    let mut title = String::new();
    let _ = writeln!(
        title,
        r##"<rect x="{x0:.3}" y="{:.3}" width="{w:.3}" height="{title_h:.3}" fill="white"/>"##,
        -(y0 + h) - title_h
    );
    let fs = title_h / 4.2;
    let headline = match &r.plan {
        Some(pl) => format!(
            "{} yaw: goal ({:.2} mm, {:.2} mm, {:.1}°) from ({:.2}, {:.2}, {:.1}°), cost {:.2} mm",
            if p.fixed_yaw { "fixed" } else { "free" },
            to_mm(pl.goal.x_m),
            to_mm(pl.goal.y_m),
            pl.goal.yaw_rad.to_degrees(),
            to_mm(p.start.x_m),
            to_mm(p.start.y_m),
            p.start.yaw_rad.to_degrees(),
            to_mm(pl.cost_m)
        ),
        None => "no valid configuration within the bounds".to_string(),
    };
    let _ = writeln!(
        title,
        r##"<text x="{:.3}" y="{:.3}" font-family="sans-serif" font-size="{fs:.3}">{headline}</text>"##,
        x0 + fs * 0.5,
        -(y0 + h) - title_h + 1.3 * fs
    );
    let _ = writeln!(
        title,
        r##"<text x="{:.3}" y="{:.3}" font-family="sans-serif" font-size="{:.3}" fill="#444">{} expanded, {} allocated of {} grid cells. Blue dashed: start; red: goal; green: explored; orange: path; dashed rings: hole + margin.</text>"##,
        x0 + fs * 0.5,
        -(y0 + h) - title_h + 2.7 * fs,
        fs * 0.62,
        r.stats.nodes_expanded,
        r.stats.nodes_allocated,
        r.stats.full_grid_cells
    );
    let _ = writeln!(s, r##"<g transform="scale(1,-1)">"##);
    let clear = p.hole_radius_m + p.margin_m;
    for hc in &p.hole_centers_m {
        if hc.x + clear < lo.x - border
            || hc.x - clear > hi.x + border
            || hc.y + clear < lo.y - border
            || hc.y - clear > hi.y + border
        {
            continue;
        }
        let _ = writeln!(
            s,
            r##"<circle cx="{:.3}" cy="{:.3}" r="{:.3}" fill="#d9d9d9" stroke="#999" stroke-width="0.3"/><circle cx="{:.3}" cy="{:.3}" r="{:.3}" fill="none" stroke="#aaa" stroke-width="0.25" stroke-dasharray="1 1"/>"##,
            to_mm(hc.x),
            to_mm(hc.y),
            to_mm(p.hole_radius_m),
            to_mm(hc.x),
            to_mm(hc.y),
            to_mm(clear)
        );
    }
    for o in &p.obstacles_m {
        let _ = writeln!(
            s,
            r##"<line x1="{:.3}" y1="{:.3}" x2="{:.3}" y2="{:.3}" stroke="black" stroke-width="1.6" stroke-linecap="round"/>"##,
            to_mm(o.a.x),
            to_mm(o.a.y),
            to_mm(o.b.x),
            to_mm(o.b.y)
        );
    }
    let poly = |pts: &[Point2<f64>]| -> String {
        pts.iter()
            .map(|q| format!("{:.3},{:.3}", to_mm(q.x), to_mm(q.y)))
            .collect::<Vec<_>>()
            .join(" ")
    };
    for (c, colour, dash) in [(Some(p.start), "#1f77b4", "3 2"), (goal, "#d62728", "none")] {
        let Some(c) = c else { continue };
        let _ = writeln!(
            s,
            r##"<polygon points="{}" fill="none" stroke="{colour}" stroke-width="0.6" stroke-dasharray="{dash}"/>"##,
            poly(&placed(&c, &p.plate_polygon_in_plate_m))
        );
        let tri = placed(&c, &p.sensors_in_plate_m);
        let _ = writeln!(
            s,
            r##"<polygon points="{}" fill="none" stroke="{colour}" stroke-width="0.4"/>"##,
            poly(&tri)
        );
        for q in &tri {
            let _ = writeln!(
                s,
                r##"<circle cx="{:.3}" cy="{:.3}" r="1.1" fill="{colour}"/>"##,
                to_mm(q.x),
                to_mm(q.y)
            );
        }
        let _ = writeln!(
            s,
            r##"<path d="M {:.3} {:.3} h 3 m -6 0 h 3 v 3 m 0 -6 v 3" fill="none" stroke="{colour}" stroke-width="0.4"/>"##,
            to_mm(c.x_m),
            to_mm(c.y_m)
        );
    }
    for e in &r.explored {
        let _ = write!(
            s,
            r##"<circle cx="{:.3}" cy="{:.3}" r="0.14" fill="#2ca02c" fill-opacity="0.5"/>"##,
            to_mm(e.x_m),
            to_mm(e.y_m)
        );
    }
    s.push('\n');
    if let Some(pl) = &r.plan {
        let pts: Vec<Point2<f64>> = pl.path.iter().map(|c| Point2::new(c.x_m, c.y_m)).collect();
        let _ = writeln!(
            s,
            r##"<polyline points="{}" fill="none" stroke="#ff7f0e" stroke-width="0.3"/>"##,
            poly(&pts)
        );
    }
    s.push_str("</g>\n");
    s.push_str(&title);
    s.push_str("</svg>\n");
    s
}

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

fn scene_bench(p: &PlanProblem, runs: usize) -> Value {
    let mut ms = Vec::with_capacity(runs);
    let mut last = None;
    for _ in 0..runs {
        match timed_plan(p) {
            Ok((r, t)) => {
                ms.push(t);
                last = Some(r);
            }
            Err(e) => return json!({"error": e}),
        }
    }
    let Some(r) = last else {
        return json!({"error": "no runs"});
    };
    json!({
        "runs": runs,
        "median_ms": median(&mut ms),
        "found": r.plan.is_some(),
        "cost_mm": r.plan.as_ref().map(|pl| mm(pl.cost_m)),
        "nodes_expanded": r.stats.nodes_expanded,
        "nodes_allocated": r.stats.nodes_allocated,
        "tree_nodes": r.stats.tree_nodes,
        "bytes_allocated": r.stats.bytes_allocated,
        "full_grid_cells": r.stats.full_grid_cells,
        "allocated_fraction_of_grid": r.stats.nodes_allocated as f64 / r.stats.full_grid_cells as f64,
    })
}

/// `tubedock bench plan`: median planning time (ms) at 0.5 mm / 1° within ±40 mm / ±45° for
/// the figure-5 scene, the figure-6 scene and `random_problems` seeded random problems
/// (seeds `seed..seed + n`), with memory figures: cells allocated against the full grid.
/// Target of the issue: ≤ 2 ms each. Run it on an optimised build.
pub fn bench_plan(seed: u64, random_problems: usize) -> Value {
    let runs = 21;
    let fig5 = scene_bench(&scenes::figure5_problem(), runs);
    let fig6 = scene_bench(&scenes::figure6_problem(), runs);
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
    json!({
        "resolution": {"xy_mm": 0.5, "yaw_deg": 1.0},
        "bounds": {"xy_mm": 40.0, "yaw_deg": 45.0},
        "target_median_ms": 2.0,
        "figure5": fig5,
        "figure6": fig6,
        "random": {
            "seed": seed,
            "problems": random_problems,
            "fixed_yaw_problems": fixed,
            "found": found,
            "errors": errors,
            "median_ms": median(&mut ms),
            "p90_ms": quantile(&mut ms, 0.9),
            "max_ms": quantile(&mut ms, 1.0),
            "median_nodes_allocated": median(&mut alloc),
            "max_nodes_allocated": max_alloc,
            "max_bytes_allocated": max_bytes,
            "median_allocated_fraction_of_grid": median(&mut frac),
            "full_grid_cells_range": [full_grid.0, full_grid.1],
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fig_json(fixed: bool) -> String {
        let p = if fixed {
            scenes::figure5_problem()
        } else {
            scenes::figure6_problem()
        };
        problem_to_json(&p).unwrap().to_string()
    }

    #[test]
    fn json_round_trip_reproduces_the_engine_problem() {
        for fixed in [true, false] {
            let p = if fixed {
                scenes::figure5_problem()
            } else {
                scenes::figure6_problem()
            };
            let back = parse_problem(&fig_json(fixed)).unwrap();
            assert_eq!(back.fixed_yaw, p.fixed_yaw);
            assert_eq!(back.hole_centers_m.len(), p.hole_centers_m.len());
            let a = plan(&p).unwrap().plan.unwrap();
            let b = plan(&back).unwrap().plan.unwrap();
            approx::assert_abs_diff_eq!(a.cost_m, b.cost_m, epsilon = 1e-9);
            assert_eq!(a.path.len(), b.path.len());
        }
    }

    #[test]
    fn run_plan_gives_the_issue_output_shape() {
        let v = run_plan(&fig_json(true)).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        for k in [
            "found",
            "goal",
            "path",
            "cost_mm",
            "nodes_expanded",
            "nodes_allocated",
            "ms",
        ] {
            assert!(keys.contains(&k), "missing {k}");
        }
        assert_eq!(v["found"], true);
        let path = v["path"].as_array().unwrap();
        assert_eq!(path.first().unwrap(), &json!([-5.0, -15.0, 0.0]));
        assert_eq!(path.last().unwrap(), &v["goal"]);
        assert!(v["cost_mm"].as_f64().unwrap() > 1.0 && v["ms"].as_f64().unwrap() >= 0.0);
    }

    #[test]
    fn not_found_is_reported_not_an_error() {
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["bounds"]["xy_mm"] = json!(0.0);
        let out = run_plan(&v.to_string()).unwrap();
        assert_eq!(out["found"], false);
        assert!(out["reason"].as_str().unwrap().contains("bounds"));
    }

    #[test]
    fn bad_json_names_the_field() {
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["hole_radius_mm"] = json!(-2.0);
        assert!(
            run_plan(&v.to_string())
                .unwrap_err()
                .contains("hole_radius_m")
        );
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["bounds"]["xy_mm"] = json!(-1.0);
        assert!(
            run_plan(&v.to_string())
                .unwrap_err()
                .contains("bounds.xy_mm")
        );
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v.as_object_mut().unwrap().remove("sensors_mm");
        assert!(run_plan(&v.to_string()).unwrap_err().contains("sensors_mm"));
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["start"] = json!([0.0, 0.0]);
        assert!(run_plan(&v.to_string()).is_err());
        assert!(run_plan("not json").unwrap_err().contains("problem JSON"));
    }

    #[test]
    fn svg_draws_the_scene() {
        let svg = render_svg(&fig_json(false)).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<line ").count(), 2, "two obstacle segments");
        assert_eq!(
            svg.matches("<polygon ").count(),
            4,
            "plate and triangle at start and goal"
        );
        assert!(
            svg.matches("fill=\"#2ca02c\"").count() > 10,
            "explored dots"
        );
        assert!(svg.contains("free yaw"));
    }
}
