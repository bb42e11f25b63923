//! `tubedock bench range`: seeded Monte Carlo trials of the docking procedure's range-sensing
//! phase ([`crate::docking::ranging::RangePhase`]) on the REAL simulator.
//!
//! Each trial draws its own true world ([`TrueWorld::draw`]: height, attitude, bow, hole
//! positions and statuses, the arm's own kinematic errors). The phase starts from the
//! scenario's nominal model and asks for poses; the driver here plays the arm and the triad:
//! the arm lands at the commanded joints plus `N(0, σ_rep²)` per joint
//! (`scenario.arm.joint_repeatability_rad`), the true flange pose is the TRUE arm's forward
//! kinematics there, and [`read_triad`] reads the true (bowed, holed) face. The phase is given
//! the commanded joints as the reported ones, as encoders would.
//!
//! Judged against the truth's local plane at the docking site
//! ([`TrueWorld::local_plane_at_site`], model convention). Gross beams are the simulator's own
//! (footprints on open holes: no echo or an echo from inside the tube): `gross_injected` counts
//! them, `gross_accepted` those the filter fused. JSON in mm and degrees, as named.

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use crate::docking::ranging::{RangeConfig, RangeEvent, RangePhase, Request, plane_through_error};
use crate::engine::range::{BeamOutcome, GrossReason, StopReason};
use crate::setup::Cell;
use crate::sim::triad::{BeamTruth, read_triad};
use crate::sim::world::TrueWorld;

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One trial's outcome.
#[derive(Debug, Clone, Default)]
pub struct SimTrial {
    pub readings: usize,
    pub moves_planned: usize,
    pub planner_calls: usize,
    pub gross_injected: usize,
    pub gross_rejected: usize,
    pub gross_accepted: usize,
    pub good_rejected: usize,
    pub dropouts: usize,
    pub rejected_footprint: usize,
    pub rejected_gate: usize,
    pub refused: usize,
    pub stop: Option<StopReason>,
    /// Estimate − truth: (h m, roll rad, pitch rad).
    pub error: Vector3<f64>,
    pub covariance: Matrix3<f64>,
    pub covariance_random: Matrix3<f64>,
    /// Estimate − the truth moved by the arm's calibration error (see `run_sim_trial`).
    pub error_in_arm_frame: Option<Vector3<f64>>,
    pub covariance_arm_calibration: Matrix3<f64>,
}

fn nees(e: &Vector3<f64>, p: &Matrix3<f64>) -> Option<f64> {
    p.cholesky().map(|c| e.dot(&c.solve(e)))
}

/// Runs one phase on the world drawn from `seed` (`bow_deg` overrides the scenario's bow).
pub fn run_sim_trial(
    cell: &Cell,
    seed: u64,
    bow_deg: Option<f64>,
    config: RangeConfig,
) -> Result<SimTrial, String> {
    let s = &cell.scenario;
    let world = TrueWorld::draw(s.clone(), &cell.arm, seed, bow_deg).map_err(|e| e.to_string())?;
    let site = s.docking.site;
    let (th, tr, tp) = world
        .local_plane_at_site(&site)
        .ok_or("the true face has no local plane at the docking site")?;
    let model = s.nominal_model();
    let mut phase =
        RangePhase::new(s, &cell.arm, &model, site, config).map_err(|e| e.to_string())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7261_6e67_6573_696d);
    let sigma = s.arm.joint_repeatability_rad;
    let mut truths = Vec::new();
    let result = loop {
        match phase.next() {
            Request::MoveTo { joints, .. } => {
                let mut physical = joints;
                for q in physical.iter_mut() {
                    *q += sigma * gaussian(&mut rng);
                }
                let flange = world.base_from_flange(&physical);
                let reading = read_triad(&world, &flange, rng.random());
                truths.push(reading.truth);
                phase
                    .feed(&joints, reading.ranges_m)
                    .map_err(|e| e.to_string())?;
            }
            Request::Done(r) => break r,
            Request::Failed(reason) => return Err(reason),
        }
    };
    // The truth as the nominal arm sees it: the face moved by E⁻¹, E the true arm's pose
    // error at the calibration joints (diagnostic of the filter alone).
    let truth_in_arm_frame = result.calibration_joints.and_then(|q| {
        let e = world.arm.forward(&q) * cell.arm.forward(&q).inverse();
        plane_through_error(
            &Vector3::new(th, tr, tp),
            &e,
            s.placement.reference_base_xy_m,
        )
    });
    let estimate = Vector3::new(
        result.plane.height_m,
        result.plane.roll_rad,
        result.plane.pitch_rad,
    );
    let mut t = SimTrial {
        error_in_arm_frame: truth_in_arm_frame.map(|v| estimate - v),
        readings: result.readings,
        stop: Some(result.stop_reason),
        error: Vector3::new(
            result.plane.height_m - th,
            result.plane.roll_rad - tr,
            result.plane.pitch_rad - tp,
        ),
        covariance: result.plane.covariance,
        covariance_random: result.covariance_random,
        covariance_arm_calibration: result.covariance_arm_calibration,
        ..SimTrial::default()
    };
    let mut k = 0;
    for ev in phase.events() {
        let outcomes = match ev {
            RangeEvent::Reading { report, .. } => Some(report.beams),
            RangeEvent::ReadingRefused { .. } => None,
            RangeEvent::Planner { .. } => {
                t.planner_calls += 1;
                continue;
            }
            RangeEvent::Move {
                candidate: None, ..
            } => {
                t.moves_planned += 1;
                continue;
            }
            _ => continue,
        };
        let truth = truths.get(k).ok_or("more readings logged than taken")?;
        k += 1;
        let Some(beams) = outcomes else {
            t.refused += 1;
            for b in truth {
                if matches!(b, BeamTruth::GrossNoEcho | BeamTruth::GrossThroughHole) {
                    t.gross_injected += 1;
                    t.gross_rejected += 1;
                }
            }
            continue;
        };
        for (b, truth) in beams.iter().zip(truth) {
            match b {
                BeamOutcome::Dropout { .. } => t.dropouts += 1,
                BeamOutcome::Gross {
                    reason: GrossReason::FootprintOnHole { .. },
                    ..
                } => t.rejected_footprint += 1,
                BeamOutcome::Gross {
                    reason: GrossReason::Innovation { .. },
                    ..
                } => t.rejected_gate += 1,
                BeamOutcome::Fused { .. } => {}
            }
            let gross = matches!(truth, BeamTruth::GrossNoEcho | BeamTruth::GrossThroughHole);
            if gross {
                t.gross_injected += 1;
                if b.is_fused() {
                    t.gross_accepted += 1;
                } else {
                    t.gross_rejected += 1;
                }
            } else if matches!(truth, BeamTruth::Valid) && !b.is_fused() {
                t.good_rejected += 1;
            }
        }
    }
    Ok(t)
}

/// The benchmark: `trials` seeded simulator worlds with the face bowed `bow_deg` (degrees),
/// one JSON object with the fields plus diagnostics.
pub fn bench_range_sim(
    cell: &Cell,
    trials: usize,
    seed: u64,
    bow_deg: f64,
    config: &RangeConfig,
) -> Result<Value, String> {
    if trials == 0 {
        return Err("trials must be at least 1, got 0".into());
    }
    if !(bow_deg.is_finite() && (0.0..=10.0).contains(&bow_deg)) {
        return Err(format!("bow_deg must be within 0–10°, got {bow_deg}"));
    }
    let mut sq = Vector3::<f64>::zeros();
    let mut var = Vector3::<f64>::zeros();
    let mut var_random = Vector3::<f64>::zeros();
    let (mut nees_sum, mut nees_random_sum) = (0.0, 0.0);
    let (mut nees_arm_sum, mut sq_arm, mut n_arm) = (0.0, Vector3::<f64>::zeros(), 0usize);
    let mut nees_cal_sum = 0.0;
    let mut sum = SimTrial::default();
    let mut stops = [0usize; 4];
    for k in 0..trials {
        let trial_seed = seed
            .wrapping_mul(1_000_003)
            .wrapping_add(k as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let t = run_sim_trial(cell, trial_seed, Some(bow_deg), config.clone())
            .map_err(|e| format!("trial {k} (world seed {trial_seed}): {e}"))?;
        let n = nees(&t.error, &t.covariance)
            .ok_or_else(|| format!("trial {k}: final covariance not positive definite"))?;
        nees_sum += n;
        nees_random_sum += nees(&t.error, &t.covariance_random).unwrap_or(f64::NAN);
        if let Some(e) = t.error_in_arm_frame {
            nees_arm_sum += nees(&e, &t.covariance_random).unwrap_or(f64::NAN);
            let systematic = t.error - e;
            nees_cal_sum += nees(&systematic, &t.covariance_arm_calibration).unwrap_or(f64::NAN);
            for i in 0..3 {
                sq_arm[i] += e[i] * e[i];
            }
            n_arm += 1;
        }
        for i in 0..3 {
            sq[i] += t.error[i] * t.error[i];
            var[i] += t.covariance[(i, i)];
            var_random[i] += t.covariance_random[(i, i)];
        }
        sum.readings += t.readings;
        sum.moves_planned += t.moves_planned;
        sum.planner_calls += t.planner_calls;
        sum.gross_injected += t.gross_injected;
        sum.gross_rejected += t.gross_rejected;
        sum.gross_accepted += t.gross_accepted;
        sum.good_rejected += t.good_rejected;
        sum.dropouts += t.dropouts;
        sum.rejected_footprint += t.rejected_footprint;
        sum.rejected_gate += t.rejected_gate;
        sum.refused += t.refused;
        match t.stop {
            Some(StopReason::TargetReached) => stops[0] += 1,
            Some(StopReason::ArmRepeatabilityLimit) => stops[1] += 1,
            Some(StopReason::DiminishingReturns) => stops[2] += 1,
            _ => stops[3] += 1,
        }
    }
    let n = trials as f64;
    let deg = 180.0 / std::f64::consts::PI;
    let rms = |i: usize| (sq[i] / n).sqrt();
    let pred = |i: usize| (var[i] / n).sqrt();
    let pred_random = |i: usize| (var_random[i] / n).sqrt();
    let half = 1.96 * (6.0 / n).sqrt();
    Ok(json!({
        "trials": trials,
        "readings_mean": sum.readings as f64 / n,
        "height_rmse_mm": rms(0) * 1e3,
        "roll_rmse_deg": rms(1) * deg,
        "pitch_rmse_deg": rms(2) * deg,
        "predicted_height_sigma_mm": pred(0) * 1e3,
        "predicted_roll_sigma_deg": pred(1) * deg,
        "predicted_pitch_sigma_deg": pred(2) * deg,
        "nees_mean": nees_sum / n,
        "gross_injected": sum.gross_injected,
        "gross_rejected": sum.gross_rejected,
        "gross_accepted": sum.gross_accepted,
        "diagnostics": {
            "truth": "simulator",
            "seed": seed,
            "bow_deg": bow_deg,
            "nees_95_interval": [3.0 - half, 3.0 + half],
            "arm_calibration_modelled": config.arm_calibration.is_some(),
            "predicted_random_only": {
                "height_sigma_mm": pred_random(0) * 1e3,
                "roll_sigma_deg": pred_random(1) * deg,
                "pitch_sigma_deg": pred_random(2) * deg,
                "nees_mean": nees_random_sum / n,
            },
            "against_truth_in_arm_frame": {
                "trials": n_arm,
                "height_rmse_mm": (sq_arm[0] / n_arm as f64).sqrt() * 1e3,
                "roll_rmse_deg": (sq_arm[1] / n_arm as f64).sqrt() * deg,
                "pitch_rmse_deg": (sq_arm[2] / n_arm as f64).sqrt() * deg,
                "nees_mean_random_covariance": nees_arm_sum / n_arm as f64,
                // The arm's own error (truth in its frame − truth) against the modelled
                // calibration covariance.
                "arm_error_nees_mean": nees_cal_sum / n_arm as f64,
            },
            "planner_calls": sum.planner_calls,
            "moves_to_planned_configurations": sum.moves_planned,
            "dropouts": sum.dropouts,
            "rejected_by_footprint": sum.rejected_footprint,
            "rejected_by_gate": sum.rejected_gate,
            "good_beams_rejected": sum.good_rejected,
            "readings_refused": sum.refused,
            "stop_reasons": {
                "target_reached": stops[0],
                "arm_repeatability_limit": stops[1],
                "diminishing_returns": stops[2],
                "other": stops[3],
            },
        },
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::setup::load_cell;

    fn num(v: &Value, k: &str) -> f64 {
        v[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {v}"))
    }

    #[test]
    fn flat_worlds_nees_is_sane_and_gross_beams_are_never_fused_seeded() {
        // 40 trials: the 95 % interval of the mean of χ²(3) is 3 ± 0.76.
        let cell = load_cell(None).unwrap();
        let v = bench_range_sim(&cell, 40, 2, 0.0, &RangeConfig::default()).unwrap();
        let nees = num(&v, "nees_mean");
        assert!((2.2..=3.8).contains(&nees), "{v}");
        assert!(num(&v, "readings_mean") >= 3.0);
        assert!(num(&v, "gross_injected") > 0.0, "{v}");
        assert_eq!(num(&v, "gross_accepted"), 0.0, "{v}");
        assert_eq!(num(&v, "gross_injected"), num(&v, "gross_rejected"));
    }

    #[test]
    fn same_seed_same_result() {
        let cell = load_cell(None).unwrap();
        let c = RangeConfig::default();
        assert_eq!(
            bench_range_sim(&cell, 2, 9, 2.0, &c).unwrap(),
            bench_range_sim(&cell, 2, 9, 2.0, &c).unwrap()
        );
        assert!(bench_range_sim(&cell, 0, 9, 2.0, &c).is_err());
        assert!(bench_range_sim(&cell, 1, 9, f64::NAN, &c).is_err());
    }
}
