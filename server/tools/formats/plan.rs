//! The planner's files (`tubedock plan`): parses the issue's JSON problem format (millimetres,
//! degrees; tubesheet plane, sensors and polygon in the plate frame), converts it once to the
//! engine's SI problem, runs the engine, and returns the output document ([`PlanOutput`]) or
//! an SVG picture in the style of the report's figures 5 and 6; writes an engine problem back
//! in the same format ([`problem_to_file`]). Measures the engine call with `Instant`; never
//! prints or touches files (the caller does).

use std::time::Instant;

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::engine::planning::{
    Configuration, PlanError, PlanProblem, PlanReport, Resolution, SearchBounds, SearchOptions,
    Segment, plan,
};
use crate::tools::Report;

/// What the planner file format or the engine refused.
#[derive(Debug, thiserror::Error)]
pub enum PlanFileError {
    /// Not JSON, or not the problem format (serde names the field, line and column).
    #[error("problem JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// A search half-width the format owns is negative or not a number.
    #[error("problem JSON: {field} must be a finite number >= 0, got {value}")]
    Bound { field: &'static str, value: f64 },
    /// The engine refused the problem (it names the field).
    #[error("problem: {0}")]
    Problem(#[from] PlanError),
    /// [`problem_to_file`]: the format's half-widths cannot say asymmetric bounds.
    #[error("bounds are not symmetric about the start")]
    AsymmetricBounds,
}

/// A resolution or a search half-width in the file's units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepFile {
    pub xy_mm: f64,
    pub yaw_deg: f64,
}

/// The issue's problem format (mm, degrees; holes, obstacles and start in the tubesheet
/// plane, sensors and plate polygon in the plate frame). `start` is `[x mm, y mm, yaw deg]`,
/// `bounds` the half-widths of the search around it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanProblemFile {
    pub hole_centers_mm: Vec<[f64; 2]>,
    pub hole_radius_mm: f64,
    pub sensors_mm: Vec<[f64; 2]>,
    pub margin_mm: f64,
    pub plate_polygon_mm: Vec<[f64; 2]>,
    #[serde(default)]
    pub obstacles_mm: Vec<[[f64; 2]; 2]>,
    pub start: [f64; 3],
    #[serde(default)]
    pub fixed_yaw: bool,
    pub resolution: StepFile,
    pub bounds: StepFile,
    #[serde(default)]
    pub rotation_weight_mm_per_rad: Option<f64>,
}

const M_PER_MM: f64 = 1e-3;

fn pt(p: &[f64; 2]) -> Point2<f64> {
    Point2::new(p[0] * M_PER_MM, p[1] * M_PER_MM)
}

/// Parses a problem in the issue's JSON format and converts it to the engine's SI problem.
/// Errors name the offending field (serde's message for shape errors, ours for values the
/// JSON format owns; the engine checks the rest when planning).
pub fn parse_problem(problem_json: &str) -> Result<PlanProblem, PlanFileError> {
    let p: PlanProblemFile = serde_json::from_str(problem_json)?;
    for (field, value) in [
        ("bounds.xy_mm", p.bounds.xy_mm),
        ("bounds.yaw_deg", p.bounds.yaw_deg),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            return Err(PlanFileError::Bound { field, value });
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

/// A length in m as mm, with float noise below a picometre rounded away for readable JSON.
pub(crate) fn mm(v_m: f64) -> f64 {
    (v_m / M_PER_MM * 1e9).round() / 1e9
}

fn deg(v_rad: f64) -> f64 {
    (v_rad.to_degrees() * 1e9).round() / 1e9
}

/// A configuration in the file's units: `[x mm, y mm, yaw deg]`.
fn config_file(c: &Configuration) -> [f64; 3] {
    [mm(c.x_m), mm(c.y_m), deg(c.yaw_rad)]
}

/// Writes an engine problem in the issue's JSON format. The bounds must be symmetric about
/// the start (as the format's half-widths are).
pub fn problem_to_file(p: &PlanProblem) -> Result<PlanProblemFile, PlanFileError> {
    let xy_half = p.start.x_m - p.bounds.x_m[0];
    let yaw_half = p.start.yaw_rad - p.bounds.yaw_rad[0];
    let symmetric = SearchBounds::around(&p.start, xy_half, yaw_half);
    let close =
        |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12;
    if !(close(symmetric.x_m, p.bounds.x_m)
        && close(symmetric.y_m, p.bounds.y_m)
        && close(symmetric.yaw_rad, p.bounds.yaw_rad))
    {
        return Err(PlanFileError::AsymmetricBounds);
    }
    let pts = |v: &[Point2<f64>]| v.iter().map(|q| [mm(q.x), mm(q.y)]).collect::<Vec<_>>();
    Ok(PlanProblemFile {
        hole_centers_mm: pts(&p.hole_centers_m),
        hole_radius_mm: mm(p.hole_radius_m),
        sensors_mm: pts(&p.sensors_in_plate_m),
        margin_mm: mm(p.margin_m),
        plate_polygon_mm: pts(&p.plate_polygon_in_plate_m),
        obstacles_mm: p
            .obstacles_m
            .iter()
            .map(|s| [[mm(s.a.x), mm(s.a.y)], [mm(s.b.x), mm(s.b.y)]])
            .collect(),
        start: config_file(&p.start),
        fixed_yaw: p.fixed_yaw,
        resolution: StepFile {
            xy_mm: mm(p.resolution.xy_m),
            yaw_deg: deg(p.resolution.yaw_rad),
        },
        bounds: StepFile {
            xy_mm: mm(xy_half),
            yaw_deg: deg(yaw_half),
        },
        rotation_weight_mm_per_rad: p.rotation_weight_m_per_rad.map(mm),
    })
}

/// Plans once and measures the engine call (validation and search), ms.
pub(crate) fn timed_plan(p: &PlanProblem) -> Result<(PlanReport, f64), PlanError> {
    let t = Instant::now();
    let report = plan(p)?;
    Ok((report, t.elapsed().as_secs_f64() * 1e3))
}

/// `tubedock plan`'s output document (the issue's format): configurations as
/// `[x mm, y mm, yaw deg]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanOutput {
    pub found: bool,
    /// The nearest valid configuration; `None` when none was found.
    pub goal: Option<[f64; 3]>,
    /// From the start to the goal; empty when none was found.
    pub path: Vec<[f64; 3]>,
    pub cost_mm: Option<f64>,
    pub nodes_expanded: usize,
    pub nodes_allocated: usize,
    /// Wall-clock time of the engine call (validation and search; parsing excluded), ms: a
    /// timing, different on every run.
    pub ms: f64,
    /// Why nothing was found (only when `found` is false).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<&'static str>,
}

impl PlanOutput {
    fn new(report: &PlanReport, ms: f64) -> PlanOutput {
        let stats = &report.stats;
        match &report.plan {
            Some(pl) => PlanOutput {
                found: true,
                goal: Some(config_file(&pl.goal)),
                path: pl.path.iter().map(config_file).collect(),
                cost_mm: Some(mm(pl.cost_m)),
                nodes_expanded: stats.nodes_expanded,
                nodes_allocated: stats.nodes_allocated,
                ms,
                reason: None,
            },
            None => PlanOutput {
                found: false,
                goal: None,
                path: Vec::new(),
                cost_mm: None,
                nodes_expanded: stats.nodes_expanded,
                nodes_allocated: stats.nodes_allocated,
                ms,
                reason: Some(if stats.cell_limit_reached {
                    "cell limit reached before a valid configuration was found"
                } else {
                    "no valid configuration within the search bounds"
                }),
            },
        }
    }
}

impl Report for PlanOutput {
    /// One line: the goal, its cost and the search's size, or why nothing was found.
    fn text(&self) -> Result<String, serde_json::Error> {
        Ok(match &self.goal {
            Some(goal) if self.found => format!(
                "goal {} (cost {:.3} mm, {} steps), {} nodes expanded, {} allocated, {:.2} ms",
                serde_json::to_string(goal)?,
                self.cost_mm.unwrap_or(f64::NAN),
                self.path.len(),
                self.nodes_expanded,
                self.nodes_allocated,
                self.ms
            ),
            _ => format!(
                "no valid configuration within the search bounds ({}); {} nodes expanded",
                self.reason.unwrap_or("none found"),
                self.nodes_expanded
            ),
        })
    }
}

/// `tubedock plan PROBLEM.json --json`: the issue's output document, `ms` measured around
/// the engine call (validation and search; JSON parsing excluded). A problem with no valid
/// configuration in bounds gives `"found": false` (plus a `"reason"`), not an error.
pub fn run_plan(problem_json: &str) -> Result<PlanOutput, PlanFileError> {
    let p = parse_problem(problem_json)?;
    let (report, ms) = timed_plan(&p)?;
    Ok(PlanOutput::new(&report, ms))
}

/// `tubedock plan PROBLEM.json --svg OUT.svg`: the picture alone (see [`plan_and_render`]).
pub fn render_svg(problem_json: &str) -> Result<String, PlanFileError> {
    plan_and_render(problem_json).map(|(_, svg)| svg)
}

/// Plans once and returns both the output document and the SVG picture (holes with their
/// margin, obstacle segments, the plate and sensor triangle at start and goal, the path of
/// the reference point and the explored cells as dots, as in the report's figures 5–6).
pub fn plan_and_render(problem_json: &str) -> Result<(PlanOutput, String), PlanFileError> {
    let mut p = parse_problem(problem_json)?;
    p.options.record_explored = true;
    let (report, ms) = timed_plan(&p)?;
    Ok((PlanOutput::new(&report, ms), svg(&p, &report)))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::planning::scenes;
    use serde_json::{Value, json};

    fn fig_json(fixed: bool) -> String {
        let p = if fixed {
            scenes::figure5_problem()
        } else {
            scenes::figure6_problem()
        };
        serde_json::to_string(&problem_to_file(&p).unwrap()).unwrap()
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
        let out = run_plan(&fig_json(true)).unwrap();
        let v = out.document().unwrap();
        assert_eq!(
            crate::tools::keys(&v),
            [
                "cost_mm",
                "found",
                "goal",
                "ms",
                "nodes_allocated",
                "nodes_expanded",
                "path"
            ]
        );
        assert!(out.found);
        assert_eq!(out.path.first().unwrap(), &[-5.0, -15.0, 0.0]);
        assert_eq!(out.path.last(), out.goal.as_ref());
        assert!(out.cost_mm.unwrap() > 1.0 && out.ms >= 0.0);
    }

    #[test]
    fn not_found_is_reported_not_an_error() {
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["bounds"]["xy_mm"] = json!(0.0);
        let out = run_plan(&v.to_string()).unwrap();
        assert!(!out.found);
        assert!(out.reason.unwrap().contains("bounds"));
        assert_eq!(out.document().unwrap()["goal"], Value::Null);
    }

    #[test]
    fn bad_json_names_the_field() {
        let err = |v: &Value| run_plan(&v.to_string()).unwrap_err().to_string();
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["hole_radius_mm"] = json!(-2.0);
        assert!(err(&v).contains("hole_radius_m"));
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["bounds"]["xy_mm"] = json!(-1.0);
        assert!(err(&v).contains("bounds.xy_mm"));
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v.as_object_mut().unwrap().remove("sensors_mm");
        assert!(err(&v).contains("sensors_mm"));
        let mut v: Value = serde_json::from_str(&fig_json(true)).unwrap();
        v["start"] = json!([0.0, 0.0]);
        assert!(run_plan(&v.to_string()).is_err());
        assert!(
            run_plan("not json")
                .unwrap_err()
                .to_string()
                .contains("problem JSON")
        );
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
