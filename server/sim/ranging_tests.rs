//! The range-sensing phase of docking ([`crate::docking::ranging`]) run against the
//! simulator's triad and true world: these tests need the truth, so they live with the
//! simulator (the docking layer does not know it).

use nalgebra::{Matrix3, Point2, Point3, SVector, Vector2, Vector3};

use crate::docking::ranging::*;
use crate::engine::geometry::tubesheet::HoleId;
use crate::engine::kinematics::JOINT_COUNT;
use crate::engine::range::{BeamOutcome, PlaneState, STATE_DIM, TriadReading};
use crate::setup::{Cell, load_cell};
use crate::sim::triad::{BeamTruth, read_triad};
use crate::sim::world::TrueWorld;
use approx::assert_relative_eq;

type Vec6 = SVector<f64, STATE_DIM>;

fn cell() -> Cell {
    load_cell(None).unwrap()
}

fn flat_world(cell: &Cell, seed: u64) -> TrueWorld {
    TrueWorld::draw(
        cell.scenario.clone(),
        &cell.truth,
        &cell.arm,
        seed,
        Some(0.0),
    )
    .unwrap()
}

fn phase(cell: &Cell, config: RangeConfig) -> RangePhase {
    let s = &cell.scenario;
    RangePhase::new(s, &cell.arm, &s.nominal_model(), s.docking.site, config).unwrap()
}

/// Answers one request from the true world (exact true arm, no repeatability noise);
/// returns the simulator's beam truths, or `None` when the phase is over.
fn answer(phase: &mut RangePhase, world: &TrueWorld, seed: u64) -> Option<[BeamTruth; 3]> {
    match phase.next() {
        Request::MoveTo { joints, .. } => {
            let r = read_triad(world, &world.base_from_flange(&joints), seed);
            phase.feed(&joints, r.ranges_m).unwrap();
            Some(r.truth)
        }
        _ => None,
    }
}

#[test]
fn calibration_jacobian_matches_finite_differences_of_with_errors() {
    let cell = cell();
    let arm = &cell.arm;
    let n = calibration_parameter_count(arm);
    assert_eq!(n, JOINT_COUNT + arm.links().len() - 1);
    let point = Point3::from(
        cell.scenario
            .end_effector
            .flange_from_range(1)
            .translation
            .vector,
    );
    let home = cell.scenario.arm.home_rad;
    let mut other = home;
    for (k, q) in other.iter_mut().enumerate() {
        *q += 0.1 * (k as f64 + 1.0).sin();
    }
    let step = 1e-6;
    let mut nonzero_lengths = 0;
    for q in [home, other] {
        let pose = arm.forward(&q);
        let dir = pose * Vector3::z();
        let (dp, du) = calibration_jacobian_at_point(arm, &q, &point, &dir);
        assert_eq!((dp.ncols(), du.ncols()), (n, n));
        for k in 0..n {
            let at = |sign: f64| {
                let mut zeros = [0.0; JOINT_COUNT];
                let mut lengths = vec![0.0; n - JOINT_COUNT];
                if k < JOINT_COUNT {
                    zeros[k] = sign * step;
                } else {
                    lengths[k - JOINT_COUNT] = sign * step;
                }
                let f = arm.with_errors(&zeros, &lengths).unwrap().forward(&q);
                (f * point, f * Vector3::z())
            };
            let ((pp, up), (pm, um)) = (at(1.0), at(-1.0));
            let fd_p = (pp - pm) / (2.0 * step);
            let fd_u = (up - um) / (2.0 * step);
            assert_relative_eq!(dp.column(k).into_owned(), fd_p, epsilon = 1e-7);
            assert_relative_eq!(du.column(k).into_owned(), fd_u, epsilon = 1e-7);
            if k >= JOINT_COUNT && fd_p.norm() > 0.5 {
                nonzero_lengths += 1;
            }
        }
    }
    assert!(
        nonzero_lengths >= 4,
        "only {nonzero_lengths} length columns move the sensor"
    );
}

/// The phase's calibration sensitivity against central differences of the whole phase:
/// the same trial (same triad noise, no repeatability noise) on a true arm with
/// calibration errors `±ε·c`, `c` one σ of every parameter with alternating signs.
/// Returns (finite differences, analytic `S c`, calibration σ) of `(h, roll, pitch)`.
fn phase_sensitivity_check(cell: &Cell) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let world = flat_world(cell, 21);
    let cal = ArmCalibration::calibrated_industrial();
    let sigmas = cal.sigmas(&cell.arm);
    let c: Vec<f64> = sigmas
        .iter()
        .enumerate()
        .map(|(k, s)| if k % 3 == 1 { -s } else { *s })
        .collect();
    let run = |scale: f64| {
        let mut w = world.clone();
        let zeros: Vec<f64> = c[..JOINT_COUNT].iter().map(|v| v * scale).collect();
        let lengths: Vec<f64> = c[JOINT_COUNT..].iter().map(|v| v * scale).collect();
        w.arm = cell
            .arm
            .with_errors(&zeros.try_into().unwrap(), &lengths)
            .unwrap();
        let mut p = phase(cell, RangeConfig::default());
        let mut k = 0;
        while answer(&mut p, &w, 500 + k).is_some() {
            k += 1;
        }
        let Request::Done(r) = p.next() else {
            panic!("{:?}", p.next())
        };
        let events = p.events().len();
        (
            Vector3::new(r.plane.height_m, r.plane.roll_rad, r.plane.pitch_rad),
            r,
            events,
        )
    };
    let eps = 0.01;
    let (plus, r_plus, events_plus) = run(eps);
    let (minus, _, events_minus) = run(-eps);
    let (_, r0, events0) = run(0.0);
    // The same decisions in all three runs, so the difference is the estimate's own.
    assert_eq!((events_plus, events_minus), (events0, events0));
    // The sensitivity hardly moves with the errors themselves (first order holds).
    assert!(
        (&r_plus.calibration_sensitivity - &r0.calibration_sensitivity).amax()
            < 1e-3 * r0.calibration_sensitivity.amax()
    );
    // Its covariance is S Σ_c Sᵀ.
    let s = &r0.calibration_sensitivity;
    let sigma_c = nalgebra::DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        sigmas.len(),
        sigmas.iter().map(|v| v * v),
    ));
    assert_relative_eq!(
        s * sigma_c * s.transpose(),
        r0.covariance_arm_calibration,
        max_relative = 1e-9
    );
    (
        (plus - minus) / (2.0 * eps),
        s * nalgebra::DVector::from_column_slice(&c),
        r0.covariance_arm_calibration.diagonal().map(f64::sqrt),
    )
}

#[test]
fn calibration_sensitivity_matches_finite_differences_of_the_phase() {
    // A nearly noiseless triad: the estimate is the truth, where the filter evaluates
    // each reading's sensitivity, so S is the phase's derivative.
    let mut quiet = cell();
    let mut scenario = (*quiet.scenario).clone();
    scenario.range.sigma_m = 1e-6;
    quiet.scenario = std::sync::Arc::new(scenario);
    let (fd, analytic, sigma) = phase_sensitivity_check(&quiet);
    for i in 0..3 {
        assert!(
            (fd[i] - analytic[i]).abs() < 1e-3 * sigma[i],
            "component {i}: finite differences {fd} analytic {analytic} σ {sigma}"
        );
    }
    // The report's sensors: the sensitivity is evaluated at the estimate, whose own
    // error (chiefly the bow states' noise, ~0.01 1/m, tilting the modelled face by
    // ~1e-3 under the outer footprints) enters it; about 1 % of σ here.
    let (fd, analytic, sigma) = phase_sensitivity_check(&cell());
    for i in 0..3 {
        assert!(
            (fd[i] - analytic[i]).abs() < 0.03 * sigma[i],
            "component {i}: finite differences {fd} analytic {analytic} σ {sigma}"
        );
    }
}

#[test]
fn conversion_between_conventions_is_exact_and_its_jacobian_matches_finite_differences() {
    for (plane, reference) in [
        ((1.2, 0.0, 0.0), [0.6, 0.0]),
        ((1.23, 0.04, -0.03), [0.6, 0.0]),
        ((1.18, -0.05, 0.052), [0.45, -0.21]),
    ] {
        let p = PlaneState {
            height_m: plane.0,
            roll_rad: plane.1,
            pitch_rad: plane.2,
        };
        let (m, j) = model_plane_from_range(&p, reference);
        // Exact: the model's point (bx, by, h_model) lies on the plane n·X = h n_z.
        let n = p.normal_in_base();
        let on_plane = n.dot(&Vector3::new(reference[0], reference[1], m[0])) - p.height_m * n.z;
        assert!(on_plane.abs() < 1e-15, "{on_plane}");
        // … and the model places its reference hole exactly there with this attitude.
        let s = crate::engine::geometry::Scenario::mockup();
        let mut model = s.nominal_model();
        model.placement.reference_base_xy_m = reference;
        model.plane.height_m = m[0];
        model.plane.roll_rad = m[1];
        model.plane.pitch_rad = m[2];
        assert_relative_eq!(model.normal_in_base(), n, epsilon = 1e-14);
        let origin_on_model_plane = model.normal_in_base().dot(
            &(Vector3::new(0.0, 0.0, p.height_m) - model.base_from_tubesheet().translation.vector),
        );
        assert!(origin_on_model_plane.abs() < 1e-14);
        // Round trip.
        let (back, j_inv) = range_plane_from_model(m[0], m[1], m[2], reference);
        assert_relative_eq!(back.as_vector(), p.as_vector(), epsilon = 1e-14);
        assert_relative_eq!(j_inv * j, Matrix3::identity(), epsilon = 1e-12);
        // Jacobians against central differences.
        let step = [1e-6, 1e-7, 1e-7];
        for k in 0..3 {
            let mut vp = p.as_vector();
            let mut vm = p.as_vector();
            vp[k] += step[k];
            vm[k] -= step[k];
            let at = |v: SVector<f64, 3>| {
                model_plane_from_range(
                    &PlaneState {
                        height_m: v[0],
                        roll_rad: v[1],
                        pitch_rad: v[2],
                    },
                    reference,
                )
                .0
            };
            let fd = (at(vp) - at(vm)) / (2.0 * step[k]);
            assert_relative_eq!(fd, j.column(k).into_owned(), epsilon = 1e-7);
            let mut mp = m;
            let mut mm = m;
            mp[k] += step[k];
            mm[k] -= step[k];
            let inv = |v: Vector3<f64>| {
                range_plane_from_model(v[0], v[1], v[2], reference)
                    .0
                    .as_vector()
            };
            let fd = (inv(mp) - inv(mm)) / (2.0 * step[k]);
            assert_relative_eq!(fd, j_inv.column(k).into_owned(), epsilon = 1e-7);
        }
    }
}

#[test]
fn site_plane_of_a_flat_state_is_the_converted_plane() {
    let x = Vec6::from_column_slice(&[1.21, 0.03, -0.02, 0.0, 0.0, 0.0]);
    let site = Point2::new(0.6, 0.0);
    let offsets = [
        Vector2::new(-0.0635, -0.0635),
        Vector2::new(0.0635, -0.0635),
        Vector2::new(-0.0635, 0.0635),
        Vector2::new(0.0635, 0.0635),
    ];
    let (g, j) = site_plane_and_jacobian(&x, &site, &offsets, [0.6, 0.0]).unwrap();
    let p = PlaneState {
        height_m: x[0],
        roll_rad: x[1],
        pitch_rad: x[2],
    };
    let (m, jm) = model_plane_from_range(&p, [0.6, 0.0]);
    assert_relative_eq!(g, m, epsilon = 1e-13);
    assert_relative_eq!(j.fixed_view::<3, 3>(0, 0).into_owned(), jm, epsilon = 1e-7);
    // A bow lowers the mean tangent plane by ½ κ d² (d² = 2·63.5² mm²) on a level face.
    let bowed = Vec6::from_column_slice(&[1.2, 0.0, 0.0, 0.07, 0.0, 0.07]);
    let g = site_plane_from_state(&bowed, &site, &offsets, [0.6, 0.0]).unwrap();
    let expected = 1.2 - 0.5 * 0.07 * 2.0 * 0.0635f64.powi(2);
    assert!((g[0] - expected).abs() < 1e-7, "{} vs {expected}", g[0]);
    assert!(g[1].abs() < 1e-12 && g[2].abs() < 1e-12);
}

#[test]
fn phase_on_flat_worlds_converges() {
    let cell = cell();
    let world = flat_world(&cell, 3);
    let mut p = phase(&cell, RangeConfig::default());
    let mut k = 0;
    while answer(&mut p, &world, 100 + k).is_some() {
        k += 1;
        assert!(k < 200, "the phase does not end");
    }
    let Request::Done(r) = p.next() else {
        panic!("{:?}", p.next())
    };
    assert!(r.readings >= 3 && r.readings <= 40);
    let (th, tr, tp) = world
        .local_plane_at_site(&cell.scenario.docking.site)
        .unwrap();
    let e = Vector3::new(
        r.plane.height_m - th,
        r.plane.roll_rad - tr,
        r.plane.pitch_rad - tp,
    );
    for i in 0..3 {
        assert!(
            e[i].abs() < 5.0 * r.plane.covariance[(i, i)].sqrt(),
            "{e} {r:?}"
        );
    }
    // Applying the change gives the model the estimate.
    let next = cell.scenario.nominal_model().apply(&r.change);
    assert_eq!(next.plane, r.plane);
    // The log is serialisable and ends with the stop rule's numbers.
    let json = serde_json::to_value(p.events()).unwrap();
    assert!(
        json.as_array()
            .unwrap()
            .iter()
            .any(|e| e["event"] == "stop_check" && e["decision"]["worst_sigma_now_m"].is_number())
    );
    assert_eq!(
        json.as_array().unwrap().last().unwrap()["event"],
        "finished"
    );
}

#[test]
fn gross_beam_is_never_fused() {
    let cell = cell();
    let world = flat_world(&cell, 5);
    let mut p = phase(&cell, RangeConfig::default());
    for k in 0..3 {
        answer(&mut p, &world, 7 + k).unwrap();
    }
    let Request::MoveTo { joints, .. } = p.next() else {
        panic!("phase ended early")
    };
    let r = read_triad(&world, &world.base_from_flange(&joints), 99);
    let bad = (0..3)
        .find(|&i| r.truth[i] == BeamTruth::Valid)
        .expect("a valid beam");
    let mut ranges = r.ranges_m;
    // An echo from 50 mm up the tube.
    ranges[bad] = ranges[bad].map(|v| v + 0.05);
    let before = p.filter().clone();
    p.feed(&joints, ranges).unwrap();
    let Some(RangeEvent::Reading { report, .. }) = p.events().last() else {
        panic!("no reading logged")
    };
    assert!(
        matches!(report.beams[bad], BeamOutcome::Gross { .. }),
        "{report:?}"
    );
    assert!(report.needs_new_configuration);
    // Nothing of the gross range reached the estimate: same as the triad without it.
    let mut reference = before;
    let mut without = ranges;
    without[bad] = None;
    let holes = p.hole_map();
    reference
        .update(
            &TriadReading {
                pose: p.pose_at(&joints),
                ranges_m: without,
            },
            Some(&holes),
        )
        .unwrap();
    assert!((p.filter().state() - reference.state()).amax() < 1e-12);
    // … and the planner is asked next.
    let _ = p.next();
    assert!(p.events().iter().any(|e| matches!(
        e,
        RangeEvent::Planner {
            reason: PlanReason::GrossReadings { .. },
            ..
        }
    )));
}

fn sensor_over_hole(cell: &Cell) -> PlatePose {
    let s = &cell.scenario;
    let hole = s.grid.nominal(s.placement.reference_hole).unwrap();
    let sensor = s.end_effector.range_sensors[0];
    PlatePose {
        x_m: hole.x - sensor.x,
        y_m: hole.y - sensor.y,
        yaw_rad: 0.0,
    }
}

#[test]
fn planner_is_called_when_the_start_pose_puts_a_sensor_over_a_hole() {
    let cell = cell();
    let start = sensor_over_hole(&cell);
    // Before moving: the first move already goes to the planner's goal.
    let mut p = phase(
        &cell,
        RangeConfig {
            first_plate: Some(start),
            plan_before_moving: true,
            ..RangeConfig::default()
        },
    );
    let Request::MoveTo { plate, .. } = p.next() else {
        panic!("{:?}", p.next())
    };
    let planned = p.events().iter().find_map(|e| match e {
        RangeEvent::Planner {
            reason: PlanReason::FootprintOnHole { clear },
            start: from,
            goal,
            ..
        } => Some((*clear, *from, *goal)),
        _ => None,
    });
    let (clear, from, goal) = planned.expect("planner not called");
    assert!(clear < 3);
    assert_eq!(from, start);
    let goal = goal.expect("no valid configuration found");
    assert_eq!(plate, (goal.x_m, goal.y_m, goal.yaw_rad));
    assert_ne!(goal, start);
    // Reactive (default): read there, beam 0 kept out a priori, then the planner.
    let world = flat_world(&cell, 11);
    let mut p = phase(
        &cell,
        RangeConfig {
            first_plate: Some(start),
            ..RangeConfig::default()
        },
    );
    answer(&mut p, &world, 1).unwrap();
    let Some(RangeEvent::Reading { report, plate, .. }) = p.events().last() else {
        panic!("no reading")
    };
    assert_eq!(*plate, start);
    assert!(
        matches!(
            report.beams[0],
            BeamOutcome::Gross {
                reason: crate::engine::range::GrossReason::FootprintOnHole { .. },
                ..
            }
        ),
        "{report:?}"
    );
    let Request::MoveTo { plate, .. } = p.next() else {
        panic!("phase ended")
    };
    assert_ne!(plate, (start.x_m, start.y_m, start.yaw_rad));
    assert!(matches!(
        p.events()
            .iter()
            .rev()
            .find(|e| matches!(e, RangeEvent::Planner { .. })),
        Some(RangeEvent::Planner {
            reason: PlanReason::GrossReadings {
                sensors: [true, _, _]
            },
            goal: Some(_),
            ..
        })
    ));
}

#[test]
fn misuse_and_bad_values_are_errors() {
    let cell = cell();
    let mut p = phase(&cell, RangeConfig::default());
    assert_eq!(
        p.feed(&[0.0; 6], [None; 3]),
        Err(RangePhaseError::NotAwaitingReading)
    );
    let Request::MoveTo { joints, .. } = p.next() else {
        panic!()
    };
    let mut bad = joints;
    bad[2] = f64::NAN;
    assert!(p.feed(&bad, [None; 3]).is_err());
    // A range outside 4–24 in: refused, logged, the estimate unchanged.
    let before = p.filter().clone();
    p.feed(&joints, [Some(0.05), Some(0.15), Some(0.15)])
        .unwrap();
    assert_eq!(p.filter(), &before);
    assert!(matches!(
        p.events().last(),
        Some(RangeEvent::ReadingRefused { error, .. }) if error.contains("outside")
    ));
    let s = &cell.scenario;
    let e = RangePhase::new(
        s,
        &cell.arm,
        &s.nominal_model(),
        [HoleId::new(900, 900); 4],
        RangeConfig::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("R900C900"), "{e}");
}
