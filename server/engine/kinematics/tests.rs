//! Cross-checks of the kinematics area on the shipped arm (`merlin.urdf`) and on variants of
//! it: hand-computed poses, FK→IK→FK round trips, Jacobian against finite differences, URDF
//! validation errors, singular cases, the damped least-squares fallback and the region survey.

use approx::assert_abs_diff_eq;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};

use super::*;

/// The shipped arm. When the module moves, this path follows the URDF's new home.
const MERLIN: &str = include_str!("../../assets/merlin.urdf");

fn merlin() -> ArmModel {
    ArmModel::from_urdf_str(MERLIN, "flange").expect("shipped URDF is valid")
}

fn random_q(model: &ArmModel, rng: &mut ChaCha8Rng) -> Joints {
    std::array::from_fn(|i| {
        let j = &model.joints()[i];
        rng.random_range(j.lower_rad..j.upper_rad)
    })
}

fn max_abs_diff(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn shipped_arm_parses_with_expected_structure() {
    let m = merlin();
    assert_eq!(m.ik_method(), IkMethod::Analytic);
    assert_eq!(
        m.link_names(),
        [
            "base_link",
            "link1",
            "link2",
            "link3",
            "link4",
            "link5",
            "link6",
            "flange"
        ]
    );
    let names: Vec<&str> = m.joints().iter().map(|j| j.name.as_str()).collect();
    assert_eq!(
        names,
        ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"]
    );
    // Hand-computed from the URDF: wrist centre at x = 0.12 + 0.58, y = 0.20 − 0.10,
    // z = 0.20 + 0.18 + 0.48 + 0.03.
    let c = m.wrist_center_at_zero().expect("spherical wrist");
    assert_abs_diff_eq!(c.coords, Vector3::new(0.70, 0.10, 0.89), epsilon = 1e-12);
    for link in m.links() {
        assert!(
            !link.collision.is_empty(),
            "link {} has collision geometry",
            link.name
        );
        assert_eq!(link.collision.len(), link.visual.len());
    }
    assert!(m.within_limits(&[0.0; 6]));
    assert!(!m.within_limits(&[0.0, 0.0, 2.0, 0.0, 0.0, 0.0]));
    assert!(!m.within_limits(&[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]));
}

#[test]
fn forward_matches_hand_computed_poses() {
    let m = merlin();
    // Zero joints: flange 0.10 m beyond the wrist centre along +x, flange z along base +x,
    // flange x along base −z.
    let t = m.forward(&[0.0; 6]);
    assert_abs_diff_eq!(
        t.translation.vector,
        Vector3::new(0.80, 0.10, 0.89),
        epsilon = 1e-12
    );
    assert_abs_diff_eq!(t.rotation * Vector3::z(), Vector3::x(), epsilon = 1e-12);
    assert_abs_diff_eq!(t.rotation * Vector3::x(), -Vector3::z(), epsilon = 1e-12);
    // Wrist pitched up by 90 degrees: flange axes parallel to the base axes, flange above
    // the wrist centre.
    let t = m.forward(&[0.0, 0.0, 0.0, 0.0, -FRAC_PI_2, 0.0]);
    assert_abs_diff_eq!(
        t.translation.vector,
        Vector3::new(0.70, 0.10, 0.99),
        epsilon = 1e-12
    );
    assert!(t.rotation.angle() < 1e-12);
    // Base turned by 90 degrees: the offsets turn with it.
    let t = m.forward(&[FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_abs_diff_eq!(
        t.translation.vector,
        Vector3::new(-0.10, 0.80, 0.89),
        epsilon = 1e-12
    );
    // Upper arm tipped forward 90 degrees: elbow at the shoulder height, 0.48 m along +x.
    let poses = m.link_poses(&[0.0, FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]);
    assert_abs_diff_eq!(
        poses[3].translation.vector,
        Vector3::new(0.48, 0.10, 0.38),
        epsilon = 1e-12
    );
}

#[test]
fn link_poses_end_at_forward() {
    let m = merlin();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..50 {
        let q = random_q(&m, &mut rng);
        let poses = m.link_poses(&q);
        assert_eq!(poses.len(), m.links().len());
        assert_eq!(poses[0], Isometry3::identity());
        let (ep, er) = pose_error(&poses[poses.len() - 1], &m.forward(&q));
        assert!(ep < 1e-15 && er < 1e-15);
    }
}

/// Central differences: linear rows from the moving point, angular rows from
/// `rotvec(R(q + h e_i) R(q − h e_i)ᵀ) / 2h`; eps = 1e-6 rad, agreement 1e-8.
#[test]
fn jacobian_matches_finite_differences() {
    let m = merlin();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let eps = 1e-6;
    let point = Point3::new(0.08, -0.05, 0.12);
    for _ in 0..100 {
        let q = random_q(&m, &mut rng);
        let j = m.jacobian(&q);
        let jp = m.jacobian_at_point(&q, &point);
        for i in 0..6 {
            let (mut qp, mut qm) = (q, q);
            qp[i] += eps;
            qm[i] -= eps;
            let (tp, tm) = (m.forward(&qp), m.forward(&qm));
            let v = (tp.translation.vector - tm.translation.vector) / (2.0 * eps);
            let vp = ((tp * point) - (tm * point)) / (2.0 * eps);
            let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * eps);
            for r in 0..3 {
                assert_abs_diff_eq!(j[(r, i)], v[r], epsilon = 1e-8);
                assert_abs_diff_eq!(jp[(r, i)], vp[r], epsilon = 1e-8);
                assert_abs_diff_eq!(j[(r + 3, i)], w[r], epsilon = 1e-8);
                assert_abs_diff_eq!(jp[(r + 3, i)], w[r], epsilon = 1e-8);
            }
        }
    }
}

/// FK → IK → FK over 1,200 random joint vectors within the limits. Every returned solution
/// must reproduce the pose to 1e-9 m / 1e-9 rad, lie within the limits and come sorted by
/// distance from `q_near`; the original q must be among them unless it is within a small
/// distance of a singularity.
#[test]
fn round_trip_over_random_poses() {
    let m = merlin();
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let (mut checked_membership, mut total_solutions) = (0, 0);
    for _ in 0..1200 {
        let q = random_q(&m, &mut rng);
        let target = m.forward(&q);
        let q_near = random_q(&m, &mut rng);
        let sols = m.inverse(&target, &q_near).expect("valid input");
        assert!(!sols.is_empty(), "no solution for reachable q = {q:?}");
        total_solutions += sols.len();
        let mut last = 0.0;
        for s in &sols {
            assert!(m.within_limits(s), "{s:?} outside limits");
            let (ep, er) = pose_error(&target, &m.forward(s));
            assert!(
                ep < 1e-9 && er < 1e-9,
                "q {q:?} -> {s:?}: {ep:e} m, {er:e} rad"
            );
            let d: f64 = s
                .iter()
                .zip(&q_near)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(d >= last - 1e-12, "not sorted");
            last = d;
        }
        let (wrist_sin, arm_sigma) = m.singularity_measures(&q).expect("analytic arm");
        if wrist_sin > 1e-3 && arm_sigma > 1e-3 {
            checked_membership += 1;
            let best = sols
                .iter()
                .map(|s| max_abs_diff(s, &q))
                .fold(f64::INFINITY, f64::min);
            assert!(
                best < 1e-7,
                "original {q:?} not among {} solutions (best {best:e})",
                sols.len()
            );
            let nearest = m
                .inverse_nearest(&target, &q)
                .expect("valid")
                .expect("reachable");
            assert!(max_abs_diff(&nearest, &q) < 1e-7);
        }
    }
    assert!(
        checked_membership > 1100,
        "only {checked_membership} away from singularities"
    );
    assert!(
        total_solutions > 1200 * 4,
        "few solutions: {total_solutions}"
    );
}

#[test]
fn wrist_singularity_gives_consistent_nearest_split() {
    let m = merlin();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..100 {
        let mut q = random_q(&m, &mut rng);
        q[4] = 0.0; // axis 6 aligned with axis 4
        let target = m.forward(&q);
        // From q itself, the nearest solution is q.
        let nearest = m.inverse_nearest(&target, &q).unwrap().expect("reachable");
        assert!(max_abs_diff(&nearest, &q) < 1e-9, "{nearest:?} vs {q:?}");
        // From q_near offset in joints 4 and 6 only, the split is the minimum-norm one:
        // θ4 − n4 = θ6 − n6 = (shift of θ4 + θ6) / 2 when both stay inside the limits.
        let mut q_near = q;
        q_near[3] += 0.3;
        q_near[5] -= 0.1;
        let sols = m.inverse(&target, &q_near).unwrap();
        for s in &sols {
            assert!(s.iter().all(|x| x.is_finite()));
            let (ep, er) = pose_error(&target, &m.forward(s));
            assert!(ep < 1e-9 && er < 1e-9);
        }
        let s = sols[0];
        let inside = |x: f64, i: usize| {
            x > m.joints()[i].lower_rad + 0.5 && x < m.joints()[i].upper_rad - 0.5
        };
        if inside(q_near[3], 3) && inside(q_near[5], 5) {
            assert_abs_diff_eq!(s[3] - q_near[3], s[5] - q_near[5], epsilon = 1e-9);
            assert_abs_diff_eq!(s[3] - q_near[3], -0.1, epsilon = 1e-9);
        }
    }
}

#[test]
fn shoulder_singularity_takes_joint1_from_q_near() {
    // Without the lateral shoulder offset the wrist centre can sit on axis 1.
    let xml = MERLIN.replace(
        r#"<origin xyz="0 0.20 0.18""#,
        r#"<origin xyz="0 0.10 0.18""#,
    );
    let m = ArmModel::from_urdf_str(&xml, "flange").unwrap();
    assert_eq!(m.ik_method(), IkMethod::Analytic);
    let c0 = m.wrist_center_at_zero().unwrap();
    let wrist_in_tip = m.forward(&[0.0; 6]).inverse() * c0;
    let rot = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5);
    let wrist = Point3::new(0.0, 0.0, 1.1);
    let target = Isometry3::from_parts(
        Translation3::from(wrist.coords - rot * wrist_in_tip.coords),
        rot,
    );
    let q_near = [0.7, 0.1, -0.3, 0.2, 0.4, 0.1];
    let sols = m.inverse(&target, &q_near).unwrap();
    assert!(!sols.is_empty());
    for s in &sols {
        let (ep, er) = pose_error(&target, &m.forward(s));
        assert!(ep < 1e-9 && er < 1e-9, "{ep:e} {er:e}");
    }
    assert_abs_diff_eq!(sols[0][0], 0.7, epsilon = 1e-9);
}

#[test]
fn unreachable_and_invalid_targets_are_kept_apart() {
    let m = merlin();
    let far = Isometry3::translation(3.0, 0.0, 1.0);
    assert_eq!(m.inverse(&far, &[0.0; 6]), Ok(vec![]));
    assert_eq!(m.inverse_nearest(&far, &[0.0; 6]), Ok(None));
    // Inside the unreachable cylinder around axis 1 made by the 0.10 m lateral offset.
    let inside = Isometry3::translation(0.0, 0.0, 1.2);
    assert_eq!(m.inverse(&inside, &[0.0; 6]), Ok(vec![]));
    let nan = Isometry3::translation(f64::NAN, 0.0, 1.0);
    assert!(matches!(
        m.inverse(&nan, &[0.0; 6]),
        Err(KinematicsError::NonFiniteInput { ref argument, .. }) if argument == "target"
    ));
    let err = m.inverse(
        &m.forward(&[0.0; 6]),
        &[0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0],
    );
    assert!(matches!(
        err,
        Err(KinematicsError::NonFiniteJoints { index: 2, ref joint, .. }) if joint == "joint3"
    ));
}

#[test]
fn urdf_errors_name_joint_and_field() {
    let parse = |xml: String| ArmModel::from_urdf_str(&xml, "flange").unwrap_err();
    // A missing joint splits the tree.
    let start = MERLIN.find(r#"<joint name="joint3""#).unwrap();
    let end = start + MERLIN[start..].find("</joint>").unwrap() + "</joint>".len();
    let missing = format!("{}{}", &MERLIN[..start], &MERLIN[end..]);
    assert_eq!(
        parse(missing),
        KinematicsError::MultipleRoots {
            roots: vec!["base_link".into(), "link3".into()]
        }
    );
    // Five revolute joints.
    let five = MERLIN.replace(
        r#"<joint name="joint4" type="revolute">"#,
        r#"<joint name="joint4" type="fixed">"#,
    );
    match parse(five) {
        KinematicsError::WrongJointCount { found, names, .. } => {
            assert_eq!(found, 5);
            assert_eq!(names, ["joint1", "joint2", "joint3", "joint5", "joint6"]);
        }
        other => panic!("unexpected {other:?}"),
    }
    // lower > upper.
    let swapped = MERLIN.replace(
        r#"lower="-2.6179938779914944" upper="1.3962634015954636""#,
        r#"lower="1.3962634015954636" upper="-2.6179938779914944""#,
    );
    match parse(swapped) {
        KinematicsError::InvalidLimits {
            joint, lower_rad, ..
        } => {
            assert_eq!(joint, "joint3");
            assert_eq!(lower_rad, 1.3962634015954636);
        }
        other => panic!("unexpected {other:?}"),
    }
    // NaN in a limit and in an origin.
    let nan_limit = MERLIN.replace(r#"upper="2.356194490192345""#, r#"upper="NaN""#);
    match parse(nan_limit) {
        KinematicsError::NonFiniteJointField { joint, field, .. } => {
            assert_eq!((joint.as_str(), field.as_str()), ("joint5", "limit.upper"));
        }
        other => panic!("unexpected {other:?}"),
    }
    let nan_origin = MERLIN.replace(r#"<origin xyz="0.58 0 0""#, r#"<origin xyz="0.58 NaN 0""#);
    match parse(nan_origin) {
        KinematicsError::NonFiniteJointField { joint, field, .. } => {
            assert_eq!(
                (joint.as_str(), field.as_str()),
                ("joint5", "origin.xyz[1]")
            );
        }
        other => panic!("unexpected {other:?}"),
    }
    // Zero axis, continuous joint, mesh geometry, unknown tip, bad XML.
    let zero_axis = MERLIN.replacen(r#"<axis xyz="0 1 0"/>"#, r#"<axis xyz="0 0 0"/>"#, 1);
    assert!(
        matches!(parse(zero_axis), KinematicsError::ZeroAxis { joint, .. } if joint == "joint2")
    );
    let continuous = MERLIN.replace(
        r#"<joint name="joint6" type="revolute">"#,
        r#"<joint name="joint6" type="continuous">"#,
    );
    assert!(matches!(
        parse(continuous),
        KinematicsError::UnsupportedJointType { joint, joint_type } if joint == "joint6" && joint_type == "continuous"
    ));
    let mesh = MERLIN.replacen(
        r#"<geometry><sphere radius="0.06"/></geometry>"#,
        r#"<geometry><mesh filename="wrist.stl"/></geometry>"#,
        1,
    );
    assert!(matches!(
        parse(mesh),
        KinematicsError::InvalidGeometry { link, element, .. } if link == "link5" && element == "visual"
    ));
    let negative = MERLIN.replacen(
        r#"<sphere radius="0.06"/>"#,
        r#"<sphere radius="-0.06"/>"#,
        1,
    );
    assert!(matches!(
        parse(negative),
        KinematicsError::InvalidGeometry { field, .. } if field == "sphere.radius"
    ));
    assert_eq!(
        ArmModel::from_urdf_str(MERLIN, "gripper").unwrap_err(),
        KinematicsError::UnknownTipLink {
            link: "gripper".into()
        }
    );
    assert!(matches!(
        parse("<robot><link".into()),
        KinematicsError::UrdfParse { .. }
    ));
}

#[test]
fn cylinder_convention_for_y_axis_libraries() {
    let m = merlin();
    let shape = m.links()[4].collision[0]; // forearm tube along link4 x
    assert!(
        matches!(shape.primitive, Primitive::Cylinder { radius_m, half_length_m }
        if (radius_m - 0.05).abs() < 1e-12 && (half_length_m - 0.26).abs() < 1e-12)
    );
    assert_abs_diff_eq!(
        shape.link_from_shape * Vector3::z(),
        Vector3::x(),
        epsilon = 1e-12
    );
    assert_abs_diff_eq!(
        shape.link_from_y_axis_shape() * Vector3::y(),
        Vector3::x(),
        epsilon = 1e-12
    );
    assert_abs_diff_eq!(
        shape.link_from_y_axis_shape().translation.vector,
        Vector3::new(0.26, 0.0, 0.0),
        epsilon = 1e-12
    );
}

/// An arm without a spherical wrist (axis 6 moved 30 mm off the wrist centre) falls back to
/// damped least squares, which must converge from a nearby start and from far starts.
#[test]
fn damped_least_squares_fallback_converges() {
    let xml = MERLIN.replace(
        r#"<joint name="joint6" type="revolute">
    <origin xyz="0.05 0 0""#,
        r#"<joint name="joint6" type="revolute">
    <origin xyz="0.05 0.03 0""#,
    );
    let m = ArmModel::from_urdf_str(&xml, "flange").unwrap();
    assert!(
        matches!(m.ik_method(), IkMethod::DampedLeastSquares { ref reason } if reason.contains("wrist axes do not intersect"))
    );
    assert!(m.wrist_center_at_zero().is_none());
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut recovered = 0;
    for trial in 0..20 {
        let q = random_q(&m, &mut rng);
        let target = m.forward(&q);
        let q_near: Joints = std::array::from_fn(|i| q[i] + rng.random_range(-0.2..0.2));
        let s = m
            .inverse_nearest(&target, &q_near)
            .unwrap()
            .expect("converges near");
        let (ep, er) = pose_error(&target, &m.forward(&s));
        assert!(ep < 1e-9 && er < 1e-9, "{ep:e} {er:e}");
        assert!(m.within_limits(&s));
        if max_abs_diff(&s, &q) < 1e-6 {
            recovered += 1;
        }
        if trial < 4 {
            let sols = m.inverse(&target, &[0.0; 6]).unwrap();
            assert!(!sols.is_empty());
            for s in &sols {
                let (ep, er) = pose_error(&target, &m.forward(s));
                assert!(ep < 1e-9 && er < 1e-9);
            }
        }
    }
    assert!(
        recovered >= 18,
        "recovered the original only {recovered} times"
    );
    assert_eq!(
        m.inverse(&Isometry3::translation(3.0, 0.0, 1.0), &[0.0; 6]),
        Ok(vec![])
    );
}

/// The report's docking region: flange z up at 0.80–1.10 m over x 0.4–0.8, y ±0.3, tilted
/// ±5 degrees, all reachable from the home branch with room to spare.
#[test]
fn docking_region_is_reachable_with_margin() {
    let m = merlin();
    let spec = RegionSpec {
        x_m: [0.4, 0.8],
        y_m: [-0.3, 0.3],
        z_m: [0.80, 1.10],
        tilt_rad: 5f64.to_radians(),
        yaw_rad: vec![0.0, FRAC_PI_2],
        grid: 3,
        q_home: [0.0, 0.0, 0.0, 0.0, -FRAC_PI_2, 0.0],
        grow_step_m: 0.05,
        grow_max_m: 0.05,
        tilt_search_max_rad: 0.0,
    };
    let s = survey_region(&m, &spec).unwrap();
    assert_eq!(s.samples, 27 * 9 * 2);
    assert_eq!(s.unreachable, 0);
    let w = s.worst.expect("reachable");
    assert!(w.limit_margin_rad > 15f64.to_radians(), "{w:?}");
    assert!(w.wrist_sin.unwrap() > 0.5, "{w:?}");
    assert!(w.arm_sigma_m.unwrap() > 0.2, "{w:?}");
    assert!(w.max_distance_from_home_rad < PI, "{w:?}");
    assert!(s.growth_m.iter().all(|g| *g >= 0.05), "{:?}", s.growth_m);
    let mut bad = spec.clone();
    bad.grid = 1;
    assert!(
        matches!(survey_region(&m, &bad), Err(KinematicsError::InvalidRegion { field, .. }) if field == "grid")
    );
}

/// A URDF whose wrist axes miss each other by 0.2 µm still counts as a spherical wrist; the
/// Newton polish takes the closed-form answers to full precision.
#[test]
fn polish_absorbs_small_structure_errors() {
    let xml = MERLIN.replace(
        r#"<joint name="joint6" type="revolute">
    <origin xyz="0.05 0 0""#,
        r#"<joint name="joint6" type="revolute">
    <origin xyz="0.05 0.0000002 0""#,
    );
    let m = ArmModel::from_urdf_str(&xml, "flange").unwrap();
    assert_eq!(m.ik_method(), IkMethod::Analytic);
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for _ in 0..200 {
        let q = random_q(&m, &mut rng);
        let target = m.forward(&q);
        let sols = m.inverse(&target, &q).unwrap();
        assert!(!sols.is_empty());
        for s in &sols {
            let (ep, er) = pose_error(&target, &m.forward(s));
            assert!(ep < 1e-9 && er < 1e-9, "{ep:e} m {er:e} rad");
        }
        let (wrist_sin, arm_sigma) = m.singularity_measures(&q).unwrap();
        if wrist_sin > 1e-3 && arm_sigma > 1e-3 {
            assert!(max_abs_diff(&sols[0], &q) < 1e-7);
        }
    }
}

/// Joints 4 and 6 turn ±270°: a solution and its 2π multiples within the limits are all listed.
#[test]
fn two_pi_multiples_within_limits_are_listed() {
    let m = merlin();
    let q = [0.1, 0.2, 0.1, 2.0, -1.0, 0.5];
    let sols = m.inverse(&m.forward(&q), &q).unwrap();
    assert!(max_abs_diff(&sols[0], &q) < 1e-9);
    let mut shifted = q;
    shifted[3] -= 2.0 * PI;
    assert!(sols.iter().any(|s| max_abs_diff(s, &shifted) < 1e-9));
    // 0.5 − 2π and 0.5 + 2π are outside ±270°, so joint 6 has no other multiple.
    assert!(
        sols.iter()
            .all(|s| (s[5] - 0.5).abs() < 1e-9 || (s[5] - 0.5).abs() > 1.0)
    );
    // A q_near far outside the limits is valid input.
    let far = [10.0, -10.0, 10.0, -10.0, 10.0, -10.0];
    assert!(!m.inverse(&m.forward(&q), &far).unwrap().is_empty());
}
