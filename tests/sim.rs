//! The simulator: seeded truth, the drivers behind the traits, the triad's gross errors, and
//! the CLI that renders its camera.

use assert_cmd::Command;
use tubedock::drivers::sim::{SimCell, SimClock};
use tubedock::engine::geometry::poses::{flange_for_camera_under, flange_for_plate};
use tubedock::engine::planning::trajectory::TimedTrajectory;
use tubedock::setup::load_cell;
use tubedock::sim::triad::{BeamTruth, read_triad};
use tubedock::sim::world::TrueWorld;

fn world(seed: u64) -> (tubedock::setup::Cell, TrueWorld) {
    let cell = load_cell(None).unwrap();
    let w = TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, seed, None).unwrap();
    (cell, w)
}

#[test]
fn same_seed_same_world_different_seed_different_world() {
    let (cell, a) = world(7);
    let (_, b) = world(7);
    let (_, c) = world(8);
    assert_eq!(a.height_m, b.height_m);
    assert_eq!(a.holes, b.holes);
    assert_eq!(a.camera, b.camera);
    assert_ne!(a.height_m, c.height_m);
    // Deviations stay within the scenario's bounds.
    let s = &a.scenario;
    assert!((a.height_m - s.nominal_height_m).abs() <= cell.truth.height_dev_mm * 1e-3);
    assert!(a.roll_rad.abs() <= cell.truth.attitude_dev_deg.to_radians());
    for h in &a.holes {
        let n = s
            .grid
            .nominal(tubedock::engine::geometry::HoleId::new(
                h.row as u16,
                h.col as u16,
            ))
            .unwrap();
        assert!(
            (h.center_xy_m[0] - n.x).abs() <= 1e-3 + 1e-12
                && (h.center_xy_m[1] - n.y).abs() <= 1e-3 + 1e-12
        );
    }
}

#[test]
fn the_true_face_passes_through_the_placed_reference_point() {
    let (cell, w) = world(3);
    let s = &cell.scenario;
    let r = s.grid.nominal(s.placement.reference_hole).unwrap();
    let p = w.base_from_tubesheet * w.face_point_in_tubesheet(r.x, r.y).unwrap();
    let [bx, by] = s.placement.reference_base_xy_m;
    assert!(
        (p.x - bx).abs() < 1e-9 && (p.y - by).abs() < 1e-9 && (p.z - w.height_m).abs() < 1e-9,
        "{p:?}"
    );
    // The 2° bow tilts the local plane away from the sheet's overall attitude.
    let (_, roll, pitch) = w.local_plane_at_site(&s.docking.site).unwrap();
    let tilt = ((roll - w.roll_rad).powi(2) + (pitch - w.pitch_rad).powi(2)).sqrt();
    assert!(
        tilt > 1e-4,
        "a bowed face has a local attitude of its own ({tilt} rad)"
    );
}

#[tokio::test]
async fn camera_frames_are_deterministic_and_show_holes() {
    let (cell, w) = world(5);
    let (_, w2) = world(5);
    let s = cell.scenario.clone();
    let target = flange_for_camera_under(
        &s.nominal_model(),
        &s.end_effector,
        s.docking.site[0],
        0.15,
        0.0,
    )
    .unwrap();
    let q = cell
        .arm
        .inverse_nearest(&target, &s.arm.home_rad)
        .unwrap()
        .unwrap();
    let a = SimCell::new(w, q, SimClock::AsFastAsPossible)
        .unwrap()
        .hardware();
    let b = SimCell::new(w2, q, SimClock::AsFastAsPossible)
        .unwrap()
        .hardware();
    let fa = a.camera.capture().await.unwrap();
    let fb = b.camera.capture().await.unwrap();
    assert_eq!((fa.width, fa.height), (640, 480));
    assert_eq!(fa.pixels, fb.pixels, "same seed, identical bytes");
    // The hole under the camera is dark at the image centre; the plate is brighter.
    let centre = fa.pixels[240 * 640 + 320] as f64;
    let mean = fa.pixels.iter().map(|&p| p as f64).sum::<f64>() / fa.pixels.len() as f64;
    assert!(
        centre < 60.0 && mean > centre + 40.0,
        "centre {centre}, mean {mean}"
    );
    let second = a.camera.capture().await.unwrap();
    assert_ne!(second.pixels, fa.pixels, "each frame has its own noise");
}

#[test]
fn triad_reads_the_face_and_goes_gross_over_a_hole() {
    let (cell, w) = world(11);
    let s = &cell.scenario;
    let model = s.nominal_model();
    let ee = &s.end_effector;
    // Sensor 0 right under an open hole: plate origin = hole − sensor 0 offset.
    let th = w.hole(s.placement.reference_hole).unwrap();
    let sensor = ee.range_sensors[0];
    let on_hole = flange_for_plate(
        &model,
        ee,
        th.center_xy_m[0] - sensor.x,
        th.center_xy_m[1] - sensor.y,
        0.15,
        0.0,
    );
    let mut gross = 0;
    let mut valid_errors = Vec::new();
    for seed in 0..200 {
        let r = read_triad(&w, &on_hole, seed);
        if matches!(
            r.truth[0],
            BeamTruth::GrossNoEcho | BeamTruth::GrossThroughHole
        ) {
            gross += 1;
            assert!(r.overlap[0] > 0.5, "{:?}", r.overlap);
        }
        for i in 1..3 {
            if let (BeamTruth::Valid, Some(v)) = (r.truth[i], r.ranges_m[i]) {
                valid_errors.push(v - r.true_ranges_m[i]);
            }
        }
    }
    assert!(
        gross >= 190,
        "a beam straight up a hole is gross ({gross}/200; dropouts aside)"
    );
    // Valid readings scatter with the piezo's σ (0.254 mm) around the true distance.
    let n = valid_errors.len() as f64;
    let mean = valid_errors.iter().sum::<f64>() / n;
    let sd = (valid_errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!(
        n > 100.0 && mean.abs() < 1e-4 && (sd - 0.254e-3).abs() < 0.05e-3,
        "n {n}, mean {mean}, sd {sd}"
    );
}

#[tokio::test]
async fn the_sim_arm_follows_and_stops() {
    let (cell, w) = world(2);
    let s = cell.scenario.clone();
    let home = s.arm.home_rad;
    let mut goal = home;
    goal[0] += 0.5;
    let v = cell.arm.velocity_limits_rad_s();
    let accel = v.map(|x| 2.0 * x);
    let traj = TimedTrajectory::new(&[home, goal], &v, &accel).unwrap();
    let sim = SimCell::new(w, home, SimClock::AsFastAsPossible).unwrap();
    let hw = sim.hardware();
    let states = hw.arm.subscribe();
    let done = hw.arm.follow(traj.clone()).await.unwrap();
    assert!(
        matches!(done, tubedock::drivers::MotionOutcome::Completed { joints } if (joints[0] - goal[0]).abs() < 1e-12)
    );
    assert!(states.has_changed().unwrap());
    assert!((hw.arm.state().joints[0] - goal[0]).abs() < 1e-12);
    // Simulated time advanced by the trajectory's duration (to a control step).
    assert!((sim.now_s() - traj.duration_s()).abs() <= 1.0 / sim.rate_hz + 1e-9);
    // A trajectory faster than the real arm can follow is refused before it moves.
    let too_fast =
        TimedTrajectory::new(&[goal, home], &v.map(|x| 3.0 * x), &accel.map(|x| 3.0 * x)).unwrap();
    let err = hw.arm.follow(too_fast).await.unwrap_err().to_string();
    assert!(err.contains("joint1") && err.contains("deg/s"), "{err}");
    assert!(
        (hw.arm.state().joints[0] - goal[0]).abs() < 1e-12,
        "the arm did not move"
    );
    let mut past = goal;
    past[2] = 3.0;
    let beyond = TimedTrajectory::new(&[goal, past], &v, &accel).unwrap();
    assert!(
        hw.arm
            .follow(beyond)
            .await
            .unwrap_err()
            .to_string()
            .contains("past its limits")
    );
    // A stopped arm refuses to move until reset; a trajectory not starting at the arm is refused.
    hw.arm.stop();
    let back = TimedTrajectory::new(&[goal, home], &v, &accel).unwrap();
    assert!(hw.arm.follow(back.clone()).await.is_err());
    hw.arm.reset_stop();
    assert!(
        hw.arm
            .follow(TimedTrajectory::new(&[home, goal], &v, &accel).unwrap())
            .await
            .is_err()
    );
    assert!(matches!(
        hw.arm.follow(back).await.unwrap(),
        tubedock::drivers::MotionOutcome::Completed { .. }
    ));
}

#[tokio::test]
async fn e_stop_mid_move_stops_the_arm_where_it_is() {
    let (cell, w) = world(4);
    let s = cell.scenario.clone();
    let home = s.arm.home_rad;
    let mut goal = home;
    goal[0] += 1.0;
    let v = cell.arm.velocity_limits_rad_s();
    let traj = TimedTrajectory::new(&[home, goal], &v, &v.map(|x| 2.0 * x)).unwrap();
    let sim = SimCell::new(w, home, SimClock::RealTime { speed: 20.0 }).unwrap();
    let hw = sim.hardware();
    let arm = hw.arm.clone();
    let stopper = tokio::spawn(async move {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        arm.stop();
    });
    let outcome = hw.arm.follow(traj).await.unwrap();
    stopper.await.unwrap();
    match outcome {
        tubedock::drivers::MotionOutcome::Stopped { joints, .. } => {
            assert!(
                joints[0] > home[0] && joints[0] < goal[0],
                "stopped part-way: {joints:?}"
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn cli_scenario_show_and_sim_render() {
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .args(["scenario", "show", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(doc["holes"].as_u64().unwrap() >= 3000);
    assert_eq!(doc["arm"]["joints"].as_array().unwrap().len(), 6);
    assert_eq!(doc["pegs_mm"].as_array().unwrap().len(), 4);

    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("v.png");
    let truth = dir.path().join("v.json");
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .args(["sim", "render", "--seed", "9", "--out"])
        .arg(&png)
        .arg("--truth-json")
        .arg(&truth)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&png).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (640, 480));
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    let holes = t["holes"].as_array().unwrap();
    assert!(!holes.is_empty());
    for h in holes.iter().filter(|h| h["partial"] == false) {
        let (x, y) = (h["x"].as_f64().unwrap(), h["y"].as_f64().unwrap());
        assert!(
            img.get_pixel(x.round() as u32, y.round() as u32)[0] < 80,
            "hole centre dark at ({x}, {y})"
        );
    }

    // A bad scenario names the field; bad joints are refused.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[tubesheet]\npitch_mm = -1.0\n").unwrap();
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .args(["scenario", "show"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("tubesheet.pitch_mm"));
    let out = Command::cargo_bin("tubedock")
        .unwrap()
        .args(["sim", "render", "--joints", "0,0,0,0,0,999", "--out"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("joint6"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
