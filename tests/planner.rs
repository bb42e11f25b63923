//! The configuration-space planner from the command line and in scenario mode (the problem
//! built from the tubesheet model and the end effector, as the range-sensing procedure uses it).

use assert_cmd::Command;
use nalgebra::{Point2, Rotation2};
use tubedock::engine::geometry::{HoleStatus, Scenario};
use tubedock::engine::planning::{Configuration, Resolution, plan, problem_from_model};

#[test]
fn scenario_mode_moves_the_sensors_off_the_holes() {
    let s = Scenario::mockup();
    let model = s.nominal_model();
    let ee = &s.end_effector;
    // Start with the plate centred under the reference hole: sensor 1 (0, 88 mm) sits over
    // the hole three pitches up (7 mm from its centre), so the start is not valid.
    let r = s.grid.nominal(s.placement.reference_hole).unwrap();
    let start = Configuration {
        x_m: r.x,
        y_m: r.y,
        yaw_rad: 0.0,
    };
    let margin = 1e-3;
    let res = Resolution {
        xy_m: 0.5e-3,
        yaw_rad: 1f64.to_radians(),
    };
    let problem = problem_from_model(&model, ee, start, margin, res, 0.04, 45f64.to_radians());
    assert!(
        problem.hole_centers_m.len() > 20,
        "holes gathered by grid lookup"
    );
    let report = plan(&problem).unwrap();
    let found = report.plan.expect("a valid configuration exists nearby");
    assert!(found.cost_m > 0.0, "the start was not valid");
    // Exact check against every open hole of the model, not only those in the problem.
    let g = found.goal;
    let rot = Rotation2::new(g.yaw_rad);
    for (i, sp) in ee.range_sensors.iter().enumerate() {
        let p = Point2::new(g.x_m, g.y_m) + rot * sp.coords;
        for id in s.grid.holes() {
            if model.hole(id).unwrap().status == HoleStatus::Plugged {
                continue;
            }
            let c = model.hole_center_in_tubesheet(id).unwrap();
            let d = ((p.x - c.x).powi(2) + (p.y - c.y).powi(2)).sqrt();
            assert!(
                d >= s.grid.diameter(id) / 2.0 + margin - 1e-9,
                "sensor {i} on {id}: {d}"
            );
        }
    }
    // The plate stays on the arm's side of the divider (every corner, at every step).
    let (w, h) = (ee.plate_size_m[0] / 2.0, ee.plate_size_m[1] / 2.0);
    let y_divider = -s.grid.spec.divider_to_row1_m;
    for c in &found.path {
        let rot = Rotation2::new(c.yaw_rad);
        for corner in [[-w, -h], [w, -h], [w, h], [-w, h]] {
            let p = Point2::new(c.x_m, c.y_m) + rot * nalgebra::Vector2::new(corner[0], corner[1]);
            assert!(p.y > y_divider, "plate corner beyond the divider at {c:?}");
        }
    }
}

#[test]
fn plan_cli_reproduces_the_report_figures() {
    let dir = tempfile::tempdir().unwrap();
    for (fig, fixed) in [("fig5", true), ("fig6", false)] {
        let svg = dir.path().join(format!("{fig}.svg"));
        let out = Command::cargo_bin("tubedock")
            .unwrap()
            .args([
                "plan",
                &format!("docs/planner/{fig}.json"),
                "--json",
                "--svg",
            ])
            .arg(&svg)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(doc["found"], true);
        let path = doc["path"].as_array().unwrap();
        let start = &path[0];
        let goal = &doc["goal"];
        for k in ["cost_mm", "nodes_expanded", "nodes_allocated", "ms"] {
            assert!(doc[k].is_number(), "{k} missing: {doc}");
        }
        if fixed {
            // Figure 5: yaw fixed, the plate moves up and to the right.
            assert!(path.iter().all(|c| c[2] == start[2]));
            assert!(goal[0].as_f64().unwrap() > start[0].as_f64().unwrap());
            assert!(goal[1].as_f64().unwrap() > start[1].as_f64().unwrap());
        } else {
            // Figure 6: yaw free, it turns counter-clockwise.
            assert!(goal[2].as_f64().unwrap() > start[2].as_f64().unwrap());
        }
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(
            text.starts_with("<svg") || text.starts_with("<?xml"),
            "{}",
            &text[..40.min(text.len())]
        );
    }
    // A malformed problem names the field.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"hole_centers_mm":[],"hole_radius_mm":-1}"#).unwrap();
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .arg("plan")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.json"), "{err}");
}

#[test]
fn scenario_mode_keeps_the_plate_off_the_divider() {
    // The plate's lower edge starts 2 mm above the divider wall: any valid configuration the
    // planner returns must keep every corner on the arm's side along the whole path.
    let s = Scenario::mockup();
    let model = s.nominal_model();
    let ee = &s.end_effector;
    let (w, h) = (ee.plate_size_m[0] / 2.0, ee.plate_size_m[1] / 2.0);
    let y_divider = -s.grid.spec.divider_to_row1_m;
    let r = s.grid.nominal(s.placement.reference_hole).unwrap();
    let res = Resolution {
        xy_m: 0.5e-3,
        yaw_rad: 1f64.to_radians(),
    };
    let mut checked = 0;
    // Starts across a pitch in x and a few gaps above the wall: some of them have their
    // nearest valid configuration below, through the wall, when the wall is left out.
    let starts =
        (0..32).flat_map(|i| [0.5e-3, 1.5e-3, 3e-3].map(move |gap| (i as f64 * 1e-3, gap)));
    for (dx, gap) in starts {
        let dx_mm = dx * 1e3;
        let start = Configuration {
            x_m: r.x + dx,
            y_m: y_divider + h + gap,
            yaw_rad: 0.0,
        };
        let problem = problem_from_model(&model, ee, start, 1e-3, res, 0.03, 20f64.to_radians());
        let Some(found) = plan(&problem).unwrap().plan else {
            continue;
        };
        checked += 1;
        for c in &found.path {
            let rot = Rotation2::new(c.yaw_rad);
            for corner in [[-w, -h], [w, -h], [w, h], [-w, h]] {
                let p =
                    Point2::new(c.x_m, c.y_m) + rot * nalgebra::Vector2::new(corner[0], corner[1]);
                assert!(
                    p.y > y_divider,
                    "plate corner {p:?} beyond the divider at {c:?} (start dx {dx_mm} mm)"
                );
            }
        }
    }
    assert!(
        checked > 0,
        "at least one start near the divider has a valid configuration"
    );
}
