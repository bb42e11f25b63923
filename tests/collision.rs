//! The collision checker against known motions: pegs into holes, pegs beside them, thin
//! obstacles crossed between samples, and a dense-sampling cross-check.

use nalgebra::Vector3;
use tubedock::engine::collision::{CollisionScene, DEFAULT_TOLERANCE_M, TrajectoryCheck};
use tubedock::engine::geometry::Scenario;
use tubedock::engine::geometry::poses::{flange_for_plate, plate_for_site};
use tubedock::engine::geometry::scenario::BoxObstacle;
use tubedock::engine::kinematics::{ArmModel, Joints};
use tubedock::engine::planning::trajectory::straight_line_joints;
use tubedock::setup::MERLIN_URDF;

fn arm() -> ArmModel {
    ArmModel::from_urdf_str(MERLIN_URDF, "flange").unwrap()
}

/// IK for the plate at the default site, shifted in the plate plane, with the peg tips
/// `tip_above_face_m` above the face (negative: below).
fn site_joints(
    s: &Scenario,
    arm: &ArmModel,
    shift_xy_m: [f64; 2],
    tip_above_face_m: f64,
    near: &Joints,
) -> Joints {
    let model = s.nominal_model();
    let (x, y, yaw) = plate_for_site(&model, &s.end_effector, &s.docking.site).unwrap();
    let standoff = s.end_effector.peg.length_m - tip_above_face_m;
    let target = flange_for_plate(
        &model,
        &s.end_effector,
        x + shift_xy_m[0],
        y + shift_xy_m[1],
        standoff,
        yaw,
    );
    arm.inverse_nearest(&target, near)
        .unwrap()
        .expect("reachable")
}

fn scene_for(s: &Scenario, arm: &ArmModel) -> CollisionScene {
    CollisionScene::new(arm, &s.end_effector, &s.environment, &s.nominal_model())
}

#[test]
fn pegs_into_their_holes_are_free() {
    let s = Scenario::mockup();
    let arm = arm();
    let approach = site_joints(&s, &arm, [0.0, 0.0], -s.docking.approach_m, &s.arm.home_rad);
    let docked = site_joints(&s, &arm, [0.0, 0.0], s.docking.insertion_depth_m, &approach);
    let path = straight_line_joints(
        &arm,
        &arm.forward(&approach),
        &arm.forward(&docked),
        &approach,
        2e-3,
    )
    .unwrap();
    let scene = scene_for(&s, &arm);
    let check = scene
        .check_trajectory(&path, None, DEFAULT_TOLERANCE_M)
        .unwrap();
    match check {
        TrajectoryCheck::Free {
            min_clearance_m,
            configurations_checked,
            ..
        } => {
            // The radial clearance of a 0.70 in peg in a 0.8125 in hole is 1.43 mm; the
            // certified clearance can be no more than that, and the check must have stepped
            // finely near the rims.
            assert!(min_clearance_m < 1.45e-3, "{min_clearance_m}");
            assert!(configurations_checked > 20, "{configurations_checked}");
        }
        other => panic!("docking straight in should be free: {other:?}"),
    }
}

#[test]
fn a_peg_3mm_off_its_hole_hits_the_rim() {
    let s = Scenario::mockup();
    let arm = arm();
    let approach = site_joints(
        &s,
        &arm,
        [3e-3, 0.0],
        -s.docking.approach_m,
        &s.arm.home_rad,
    );
    let docked = site_joints(
        &s,
        &arm,
        [3e-3, 0.0],
        s.docking.insertion_depth_m,
        &approach,
    );
    let path = straight_line_joints(
        &arm,
        &arm.forward(&approach),
        &arm.forward(&docked),
        &approach,
        2e-3,
    )
    .unwrap();
    let times: Vec<f64> = (0..path.len())
        .map(|i| i as f64 * 4.0 / (path.len() - 1) as f64)
        .collect();
    let scene = scene_for(&s, &arm);
    assert!(
        scene.check_configuration(&approach).unwrap().is_ok(),
        "the approach is below the face"
    );
    match scene
        .check_trajectory(&path, Some(&times), DEFAULT_TOLERANCE_M)
        .unwrap()
    {
        TrajectoryCheck::Collision { collision, t, .. } => {
            assert!(collision.link.starts_with("peg"), "{collision:?}");
            assert!(collision.obstacle.starts_with("rim of R"), "{collision:?}");
            assert!(t > 0.0 && t < 4.0, "{t}");
            assert!(
                collision.depth_m < DEFAULT_TOLERANCE_M + 1e-9,
                "found at first contact: {collision:?}"
            );
        }
        other => panic!("3 mm off must collide: {other:?}"),
    }
}

#[test]
fn pushing_the_plate_into_the_face_collides() {
    let s = Scenario::mockup();
    let arm = arm();
    let approach = site_joints(&s, &arm, [0.0, 0.0], -s.docking.approach_m, &s.arm.home_rad);
    // Straight up, pegs fully in and 5 mm more: the plate face meets the sheet.
    let crushed = site_joints(
        &s,
        &arm,
        [0.0, 0.0],
        s.end_effector.peg.length_m + 5e-3,
        &approach,
    );
    let path = straight_line_joints(
        &arm,
        &arm.forward(&approach),
        &arm.forward(&crushed),
        &approach,
        2e-3,
    )
    .unwrap();
    let scene = scene_for(&s, &arm);
    match scene
        .check_trajectory(&path, None, DEFAULT_TOLERANCE_M)
        .unwrap()
    {
        TrajectoryCheck::Collision { collision, .. } => {
            assert_eq!(collision.obstacle, "tubesheet face", "{collision:?}");
        }
        other => panic!("{other:?}"),
    }
}

/// A joint-1 sweep whose endpoints are both clear, across a 2 mm thick wall: a check that only
/// looked at the waypoints (or a fixed handful of samples) would pass it.
#[test]
fn a_thin_obstacle_between_samples_is_found() {
    let mut s = Scenario::mockup();
    let arm = arm();
    let a = s.arm.home_rad;
    let mut b = a;
    b[0] += 50f64.to_radians();
    // Put a thin wall where the flange passes half-way.
    let mut mid = a;
    mid[0] += 25f64.to_radians();
    let p = arm.forward(&mid).translation.vector;
    let radial = Vector3::new(p.x, p.y, 0.0).normalize();
    let rot = nalgebra::UnitQuaternion::rotation_between(&Vector3::x(), &radial).unwrap();
    s.environment.obstacles.push(BoxObstacle {
        name: "thin wall".into(),
        base_from_box: nalgebra::Isometry3::from_parts(p.into(), rot),
        half_extents_m: Vector3::new(0.05, 0.001, 0.05),
    });
    let scene = scene_for(&s, &arm);
    assert!(scene.check_configuration(&a).unwrap().is_ok());
    assert!(scene.check_configuration(&b).unwrap().is_ok());
    match scene
        .check_trajectory(&[a, b], None, DEFAULT_TOLERANCE_M)
        .unwrap()
    {
        TrajectoryCheck::Collision { collision, t, .. } => {
            assert_eq!(collision.obstacle, "thin wall");
            assert!(t > 0.0 && t < 1.0);
        }
        other => panic!("the wall must be found: {other:?}"),
    }
}

#[test]
fn free_motions_pass_and_agree_with_dense_sampling() {
    let s = Scenario::mockup();
    let arm = arm();
    let scene = scene_for(&s, &arm);
    let home = s.arm.home_rad;
    let approach = site_joints(&s, &arm, [0.0, 0.0], -s.docking.approach_m, &home);
    let check = scene
        .check_trajectory(&[home, approach], None, DEFAULT_TOLERANCE_M)
        .unwrap();
    assert!(check.is_free(), "{check:?}");
    // Dense sampling (10,000 samples) finds nothing either.
    for k in 0..=10_000 {
        let f = k as f64 / 10_000.0;
        let mut q = [0.0; 6];
        for j in 0..6 {
            q[j] = home[j] + f * (approach[j] - home[j]);
        }
        assert!(
            scene.check_configuration(&q).unwrap().is_ok(),
            "dense sample {k} collides"
        );
    }
}

#[test]
fn every_collision_found_by_dense_sampling_is_found_by_the_check() {
    // Random joint-space segments near the sheet: whenever dense sampling sees a contact
    // deeper than the tolerance, the continuous check must report a collision.
    let s = Scenario::mockup();
    let arm = arm();
    let scene = scene_for(&s, &arm);
    let approach = site_joints(&s, &arm, [0.0, 0.0], -s.docking.approach_m, &s.arm.home_rad);
    let mut state = 0x1234_5678_u64;
    let mut rand = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut collisions_seen = 0;
    for _ in 0..40 {
        let mut b = approach;
        for v in b.iter_mut() {
            *v += 0.3 * rand();
        }
        let dense_hit = (0..=2000).any(|k| {
            let f = k as f64 / 2000.0;
            let mut q = [0.0; 6];
            for j in 0..6 {
                q[j] = approach[j] + f * (b[j] - approach[j]);
            }
            matches!(scene.check_configuration(&q).unwrap(), Err(c) if c.depth_m > DEFAULT_TOLERANCE_M)
        });
        let check = scene
            .check_trajectory(&[approach, b], None, DEFAULT_TOLERANCE_M)
            .unwrap();
        if dense_hit {
            collisions_seen += 1;
            assert!(
                !check.is_free(),
                "dense sampling found a contact the check missed: {b:?}"
            );
        }
    }
    assert!(
        collisions_seen > 0,
        "the random motions should include some collisions"
    );
}

#[test]
fn bad_paths_are_errors() {
    let s = Scenario::mockup();
    let arm = arm();
    let scene = scene_for(&s, &arm);
    assert!(
        scene
            .check_trajectory(&[], None, DEFAULT_TOLERANCE_M)
            .is_err()
    );
    let mut q = s.arm.home_rad;
    q[2] = f64::NAN;
    assert!(
        scene
            .check_trajectory(&[q], None, DEFAULT_TOLERANCE_M)
            .is_err()
    );
    assert!(
        scene
            .check_trajectory(&[s.arm.home_rad], None, 0.0)
            .is_err()
    );
    assert!(
        scene
            .check_trajectory(
                &[s.arm.home_rad, s.arm.home_rad],
                Some(&[1.0, 0.0]),
                DEFAULT_TOLERANCE_M
            )
            .is_err()
    );
}
