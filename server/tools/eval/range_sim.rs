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
//! them, `gross_accepted` those the filter fused. The report is in mm and degrees, as named;
//! no timings (same seed, same figures).
//!
//! The error split (`diagnostics.error_split`): each trial runs a second time on the same
//! world with the same noise but the arm as the model says it is; the difference of the two
//! estimates is the arm calibration's whole effect, judged against the result's calibration
//! covariance, and the second run's error is the random part, judged against the random
//! covariance. Where the two runs decide differently (a beam gated or a reading more — about
//! one trial in ten takes a different number of readings) the difference also carries that
//! reading's noise, which is the random part's; so the sharper test of the calibration model
//! is the error less its first-order calibration part (the result's calibration sensitivity
//! times the true arm's errors) against the random covariance (`random_first_order`). The
//! earlier single-configuration model is there to compare.

use nalgebra::{DVector, Isometry3, Matrix3, Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{ArgumentError, check_count_and_bow};
use crate::docking::ranging::{
    ArmCalibration, RangeConfig, RangeEvent, RangePhase, RangePhaseError, RangeResult, Request,
};
use crate::engine::geometry::frames::{normal_from_rpy, rpy_from_normal};
use crate::engine::kinematics::{ArmModel, JOINT_COUNT, Joints};
use crate::engine::range::{BeamOutcome, GrossReason, StopReason};
use crate::setup::Cell;
use crate::sim::triad::{BeamTruth, read_triad};
use crate::sim::world::{TrueWorld, WorldError};
use crate::tools::Report;

/// Why one simulated trial could not be run or scored.
#[derive(Debug, thiserror::Error)]
pub enum SimTrialError {
    #[error(transparent)]
    World(#[from] WorldError),
    #[error("the true face has no local plane at the docking site")]
    NoLocalPlane,
    /// The phase refused its set-up or a reading.
    #[error(transparent)]
    Phase(#[from] RangePhaseError),
    /// The phase gave up, with its reason.
    #[error("{0}")]
    PhaseFailed(String),
    /// The phase's log holds more readings than the driver took (a bug).
    #[error("more readings logged than taken")]
    ReadingsMismatch,
}

/// Why the benchmark stopped.
#[derive(Debug, thiserror::Error)]
pub enum RangeSimError {
    #[error(transparent)]
    Argument(#[from] ArgumentError),
    #[error("trial {trial} (world seed {world_seed}): {source}")]
    Trial {
        trial: usize,
        world_seed: u64,
        #[source]
        source: SimTrialError,
    },
    #[error("trial {trial}: final covariance not positive definite")]
    CovarianceNotPositiveDefinite { trial: usize },
}

/// A standard normal draw (Box–Muller).
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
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
    pub covariance_arm_calibration: Matrix3<f64>,
    /// The error split by a second run of the same trial (same world, same noise) with the
    /// arm as the model says it is (see [`run_sim_trial`]); `None` when the split was not
    /// asked for or the second run failed.
    pub split: Option<ErrorSplit>,
}

/// The error of one trial split into the arm calibration's part and the rest.
#[derive(Debug, Clone)]
pub struct ErrorSplit {
    /// Estimate − the estimate of the same trial on an arm without calibration errors: the
    /// calibration's whole effect (nonlinear, and through every decision of the phase).
    pub calibration: Vector3<f64>,
    /// That second estimate − truth: the random part.
    pub random: Vector3<f64>,
    /// The first-order prediction of `calibration`: the result's calibration sensitivity
    /// times the true arm's calibration errors.
    pub calibration_linear: Vector3<f64>,
    /// Both runs took the same number of readings.
    pub same_readings: bool,
    /// The calibration covariance of the earlier single-configuration model
    /// (every reading taken to see the rigid error at the first fused reading's joints).
    pub covariance_single_configuration: Option<Matrix3<f64>>,
}

fn nees(e: &Vector3<f64>, p: &Matrix3<f64>) -> Option<f64> {
    p.cholesky().map(|c| e.dot(&c.solve(e)))
}

/// The true arm's calibration errors `c` in the order of
/// [`crate::docking::ranging::calibration_jacobian_at_point`]: its joint zero offsets, then
/// each segment's length error (the segment offsets' lengths differ by exactly that, and a
/// zero offset does not change them).
pub fn true_calibration_errors(world: &TrueWorld, nominal: &ArmModel) -> DVector<f64> {
    let q = [0.0; JOINT_COUNT];
    let (t, n) = (world.arm.link_poses(&q), nominal.link_poses(&q));
    let mut c = world.joint_zero_offsets_rad.to_vec();
    for (a, b) in t.windows(2).zip(n.windows(2)) {
        let lt = (a[1].translation.vector - a[0].translation.vector).norm();
        let ln = (b[1].translation.vector - b[0].translation.vector).norm();
        c.push(lt - ln);
    }
    DVector::from_vec(c)
}

/// The model-convention plane `(h, roll, pitch)` seen through a rigid error `E` of every
/// sensor pose (`true = E·nominal`): the readings are those of the plane moved by `E⁻¹`.
fn plane_through_error(
    plane_model: &Vector3<f64>,
    base_from_base_error: &Isometry3<f64>,
    reference_xy_m: [f64; 2],
) -> Option<Vector3<f64>> {
    let [bx, by] = reference_xy_m;
    let n = normal_from_rpy(plane_model[1], plane_model[2]);
    let p = Point3::new(bx, by, plane_model[0]);
    let inv = base_from_base_error.inverse();
    let n2 = inv * n;
    let p2 = inv * p;
    let (roll, pitch) = rpy_from_normal(&n2)?;
    let h = p2.z - (n2.x * (bx - p2.x) + n2.y * (by - p2.y)) / n2.z;
    Some(Vector3::new(h, roll, pitch))
}

/// The earlier model of the calibration covariance, kept here to compare against: every
/// reading taken to see the same rigid error `E` as the one at joints `q`, so the plane is
/// off by [`plane_through_error`]; `Σ_k σ_k² j_k j_kᵀ`, `j_k` by central differences over each
/// zero offset and each segment length. `None` when a perturbed arm cannot be built or the
/// plane turns too steep under the errors.
fn single_configuration_covariance(
    arm: &ArmModel,
    q: &Joints,
    plane_model: &Vector3<f64>,
    reference_xy_m: [f64; 2],
    calibration: &ArmCalibration,
) -> Option<Matrix3<f64>> {
    let nominal = arm.forward(q);
    let sigmas = calibration.sigmas(arm);
    let segments = sigmas.len() - JOINT_COUNT;
    let step = 1e-6;
    let mut cov = Matrix3::zeros();
    for (k, sigma) in sigmas.iter().enumerate() {
        let mut side = [Vector3::zeros(); 2];
        for (s, sign) in [1.0, -1.0].into_iter().enumerate() {
            let mut zeros = [0.0; JOINT_COUNT];
            let mut lengths = vec![0.0; segments];
            if k < JOINT_COUNT {
                zeros[k] = sign * step;
            } else {
                lengths[k - JOINT_COUNT] = sign * step;
            }
            let perturbed = arm.with_errors(&zeros, &lengths).ok()?;
            let e = perturbed.forward(q) * nominal.inverse();
            side[s] = plane_through_error(plane_model, &e, reference_xy_m)?;
        }
        let j = (side[0] - side[1]) / (2.0 * step);
        cov += j * j.transpose() * (sigma * sigma);
    }
    Some(cov)
}

/// One phase on `world`: its result, log and the simulator's beam truths per reading.
fn run_phase(
    cell: &Cell,
    world: &TrueWorld,
    seed: u64,
    config: RangeConfig,
) -> Result<(RangeResult, RangePhase, Vec<[BeamTruth; 3]>), SimTrialError> {
    let s = &cell.scenario;
    let model = s.nominal_model();
    let mut phase = RangePhase::new(s, &cell.arm, &model, s.docking.site, config)?;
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
                let reading = read_triad(world, &flange, rng.random());
                truths.push(reading.truth);
                phase.feed(&joints, reading.ranges_m)?;
            }
            Request::Done(r) => break *r,
            Request::Failed(reason) => return Err(SimTrialError::PhaseFailed(reason)),
        }
    };
    Ok((result, phase, truths))
}

fn plane_vector(r: &RangeResult) -> Vector3<f64> {
    Vector3::new(r.plane.height_m, r.plane.roll_rad, r.plane.pitch_rad)
}

/// Runs one phase on the world drawn from `seed` (`bow_deg` overrides the scenario's bow).
/// With `split`, runs the same trial again — same world, same repeatability and range noise —
/// on the arm as the model says it is, to split the error into the calibration's part and the
/// rest ([`ErrorSplit`]).
pub fn run_sim_trial(
    cell: &Cell,
    seed: u64,
    bow_deg: Option<f64>,
    config: RangeConfig,
    split: bool,
) -> Result<SimTrial, SimTrialError> {
    let s = &cell.scenario;
    let world = TrueWorld::draw(s.clone(), &cell.truth, &cell.arm, seed, bow_deg)?;
    let site = s.docking.site;
    let (th, tr, tp) = world
        .local_plane_at_site(&site)
        .ok_or(SimTrialError::NoLocalPlane)?;
    let truth = Vector3::new(th, tr, tp);
    let calibration = config.arm_calibration;
    let (result, phase, truths) = run_phase(cell, &world, seed, config.clone())?;
    let estimate = plane_vector(&result);
    let split = if split {
        let mut ideal = world.clone();
        ideal.arm = cell.arm.clone();
        run_phase(cell, &ideal, seed, config).ok().map(|(r0, ..)| {
            let c = true_calibration_errors(&world, &cell.arm);
            let calibration_linear = if result.calibration_sensitivity.ncols() == c.len() {
                &result.calibration_sensitivity * &c
            } else {
                Vector3::zeros()
            };
            let covariance_single_configuration = calibration
                .zip(result.calibration_joints)
                .and_then(|(cal, q)| {
                    single_configuration_covariance(
                        &cell.arm,
                        &q,
                        &estimate,
                        s.placement.reference_base_xy_m,
                        &cal,
                    )
                });
            ErrorSplit {
                calibration: estimate - plane_vector(&r0),
                random: plane_vector(&r0) - truth,
                calibration_linear,
                same_readings: r0.readings == result.readings,
                covariance_single_configuration,
            }
        })
    } else {
        None
    };
    let mut t = SimTrial {
        readings: result.readings,
        stop: Some(result.stop_reason),
        error: estimate - truth,
        covariance: result.plane.covariance,
        covariance_random: result.covariance_random,
        covariance_arm_calibration: result.covariance_arm_calibration,
        split,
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
        let truth = truths.get(k).ok_or(SimTrialError::ReadingsMismatch)?;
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

/// Sums over trials of one error part against one predicted covariance.
#[derive(Debug, Clone, Default)]
struct PartStats {
    trials: usize,
    sq: Vector3<f64>,
    var: Vector3<f64>,
    nees_sum: f64,
    nees_trials: usize,
}

impl PartStats {
    fn add(&mut self, e: &Vector3<f64>, p: Option<&Matrix3<f64>>) {
        self.trials += 1;
        self.sq += e.component_mul(e);
        if let Some(p) = p {
            self.var += p.diagonal();
            if let Some(n) = nees(e, p) {
                self.nees_sum += n;
                self.nees_trials += 1;
            }
        }
    }

    /// RMSE and predicted σ (mm, °, °) and the mean NEES.
    fn report(&self) -> PartReport {
        let n = self.trials.max(1) as f64;
        let deg = 180.0 / std::f64::consts::PI;
        let scale = [1e3, deg, deg];
        let rms = |i: usize| (self.sq[i] / n).sqrt() * scale[i];
        let pred = |i: usize| (self.var[i] / n).sqrt() * scale[i];
        PartReport {
            trials: self.trials,
            height_rmse_mm: rms(0),
            roll_rmse_deg: rms(1),
            pitch_rmse_deg: rms(2),
            predicted_height_sigma_mm: pred(0),
            predicted_roll_sigma_deg: pred(1),
            predicted_pitch_sigma_deg: pred(2),
            nees_mean: if self.nees_trials > 0 {
                self.nees_sum / self.nees_trials as f64
            } else {
                f64::NAN
            },
        }
    }
}

/// One error part against one predicted covariance (mm, °; `nees_mean` null when no trial
/// had the covariance).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PartReport {
    pub trials: usize,
    pub height_rmse_mm: f64,
    pub roll_rmse_deg: f64,
    pub pitch_rmse_deg: f64,
    pub predicted_height_sigma_mm: f64,
    pub predicted_roll_sigma_deg: f64,
    pub predicted_pitch_sigma_deg: f64,
    pub nees_mean: f64,
}

/// A trial with one of the largest NEES.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorstTrial {
    pub trial: usize,
    pub world_seed: u64,
    pub nees: f64,
}

/// The predicted σ of the random covariance alone, and the NEES against it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RandomOnly {
    pub height_sigma_mm: f64,
    pub roll_sigma_deg: f64,
    pub pitch_sigma_deg: f64,
    pub nees_mean: f64,
}

/// RMS of the calibration part less its first-order prediction.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResidualRms {
    pub height_mm: f64,
    pub roll_deg: f64,
    pub pitch_deg: f64,
}

/// `diagnostics.error_split` (module docs): each trial again on an arm without calibration
/// errors (same world and noise).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ErrorSplitReport {
    pub trials_without_split: usize,
    pub trials_with_different_reading_counts: usize,
    /// That second estimate − truth, against the random covariance.
    pub random: PartReport,
    /// This run's error less its first-order calibration part (sensitivity × the true arm's
    /// errors), against the random covariance.
    pub random_first_order: PartReport,
    /// The difference of the two estimates, against the calibration covariance.
    pub calibration: PartReport,
    /// Sensitivity × the true arm's errors, against the calibration covariance.
    pub calibration_first_order: PartReport,
    /// The same calibration error against the earlier model: the plane's sensitivity to the
    /// rigid error at the first reading's joints alone.
    pub calibration_single_configuration_model: PartReport,
    /// calibration − (result's calibration sensitivity × the true arm's errors).
    pub calibration_first_order_residual_rms: ResidualRms,
}

/// How the trials' phases stopped.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SimStopReasons {
    pub target_reached: usize,
    pub arm_repeatability_limit: usize,
    pub diminishing_returns: usize,
    pub other: usize,
}

/// `diagnostics`: the NEES's spread, the error split and how the beams fared.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeSimDiagnostics {
    /// Always `"simulator"`.
    pub truth: &'static str,
    pub seed: u64,
    pub bow_deg: f64,
    /// The 95 % interval of the mean NEES of `trials` consistent trials.
    pub nees_95_interval: [f64; 2],
    /// χ²(3): median 2.37, 99th percentile 11.34.
    pub nees_median: f64,
    pub nees_sd: f64,
    pub nees_p99: f64,
    /// The five largest NEES, largest first.
    pub worst_trials: Vec<WorstTrial>,
    pub arm_calibration_modelled: bool,
    pub predicted_random_only: RandomOnly,
    pub error_split: ErrorSplitReport,
    pub planner_calls: usize,
    pub moves_to_planned_configurations: usize,
    pub dropouts: usize,
    pub rejected_by_footprint: usize,
    pub rejected_by_gate: usize,
    pub good_beams_rejected: usize,
    pub readings_refused: usize,
    pub stop_reasons: SimStopReasons,
}

/// `tubedock bench range`'s document: the fields (the final plane's error against
/// the true local plane at the site and the predicted σ, at the top level; the gross beams)
/// plus [`RangeSimDiagnostics`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeSimBench {
    /// Estimate − truth against the final covariance, over all trials.
    #[serde(flatten)]
    pub error: PartReport,
    pub readings_mean: f64,
    pub gross_injected: usize,
    pub gross_rejected: usize,
    pub gross_accepted: usize,
    pub diagnostics: RangeSimDiagnostics,
}

impl Report for RangeSimBench {}

/// The benchmark: `trials` seeded simulator worlds with the face bowed `bow_deg` (degrees),
/// its report with the fields plus diagnostics. Each trial runs twice (the
/// second time on an arm without calibration errors) for the error split in
/// `diagnostics.error_split`.
pub fn bench_range_sim(
    cell: &Cell,
    trials: usize,
    seed: u64,
    bow_deg: f64,
    config: &RangeConfig,
) -> Result<RangeSimBench, RangeSimError> {
    check_count_and_bow("trials", trials, Some(bow_deg))?;
    let mut sq = Vector3::<f64>::zeros();
    let mut var = Vector3::<f64>::zeros();
    let mut var_random = Vector3::<f64>::zeros();
    let (mut nees_sum, mut nees_random_sum) = (0.0, 0.0);
    let mut random_part = PartStats::default();
    let mut calibration_part = PartStats::default();
    let mut calibration_single = PartStats::default();
    let mut linear_residual = PartStats::default();
    let mut random_first_order = PartStats::default();
    let mut calibration_first_order = PartStats::default();
    let mut split_missing = 0usize;
    let mut readings_differ = 0usize;
    let mut sum = SimTrial::default();
    let mut stops = [0usize; 4];
    let mut per_trial_nees = Vec::with_capacity(trials);
    for k in 0..trials {
        let trial_seed = seed
            .wrapping_mul(1_000_003)
            .wrapping_add(k as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let t = run_sim_trial(cell, trial_seed, Some(bow_deg), config.clone(), true).map_err(
            |source| RangeSimError::Trial {
                trial: k,
                world_seed: trial_seed,
                source,
            },
        )?;
        let n = nees(&t.error, &t.covariance)
            .ok_or(RangeSimError::CovarianceNotPositiveDefinite { trial: k })?;
        nees_sum += n;
        per_trial_nees.push((n, k, trial_seed));
        nees_random_sum += nees(&t.error, &t.covariance_random).unwrap_or(f64::NAN);
        match &t.split {
            Some(sp) => {
                random_part.add(&sp.random, Some(&t.covariance_random));
                calibration_part.add(&sp.calibration, Some(&t.covariance_arm_calibration));
                calibration_single
                    .add(&sp.calibration, sp.covariance_single_configuration.as_ref());
                linear_residual.add(&(sp.calibration - sp.calibration_linear), None);
                calibration_first_order
                    .add(&sp.calibration_linear, Some(&t.covariance_arm_calibration));
                random_first_order.add(
                    &(t.error - sp.calibration_linear),
                    Some(&t.covariance_random),
                );
                if !sp.same_readings {
                    readings_differ += 1;
                }
            }
            None => split_missing += 1,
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
    let linear = linear_residual.report();
    per_trial_nees.sort_by(|a, b| a.0.total_cmp(&b.0));
    let quantile = |f: f64| per_trial_nees[((trials - 1) as f64 * f).round() as usize].0;
    let nees_mean = nees_sum / n;
    let nees_sd = (per_trial_nees
        .iter()
        .map(|t| (t.0 - nees_mean).powi(2))
        .sum::<f64>()
        / (n - 1.0).max(1.0))
    .sqrt();
    let worst_trials = per_trial_nees
        .iter()
        .rev()
        .take(5)
        .map(|&(nees, trial, world_seed)| WorstTrial {
            trial,
            world_seed,
            nees,
        })
        .collect();
    Ok(RangeSimBench {
        error: PartReport {
            trials,
            height_rmse_mm: rms(0) * 1e3,
            roll_rmse_deg: rms(1) * deg,
            pitch_rmse_deg: rms(2) * deg,
            predicted_height_sigma_mm: pred(0) * 1e3,
            predicted_roll_sigma_deg: pred(1) * deg,
            predicted_pitch_sigma_deg: pred(2) * deg,
            nees_mean,
        },
        readings_mean: sum.readings as f64 / n,
        gross_injected: sum.gross_injected,
        gross_rejected: sum.gross_rejected,
        gross_accepted: sum.gross_accepted,
        diagnostics: RangeSimDiagnostics {
            truth: "simulator",
            seed,
            bow_deg,
            nees_95_interval: [3.0 - half, 3.0 + half],
            nees_median: quantile(0.5),
            nees_sd,
            nees_p99: quantile(0.99),
            worst_trials,
            arm_calibration_modelled: config.arm_calibration.is_some(),
            predicted_random_only: RandomOnly {
                height_sigma_mm: pred_random(0) * 1e3,
                roll_sigma_deg: pred_random(1) * deg,
                pitch_sigma_deg: pred_random(2) * deg,
                nees_mean: nees_random_sum / n,
            },
            error_split: ErrorSplitReport {
                trials_without_split: split_missing,
                trials_with_different_reading_counts: readings_differ,
                random: random_part.report(),
                random_first_order: random_first_order.report(),
                calibration: calibration_part.report(),
                calibration_first_order: calibration_first_order.report(),
                calibration_single_configuration_model: calibration_single.report(),
                calibration_first_order_residual_rms: ResidualRms {
                    height_mm: linear.height_rmse_mm,
                    roll_deg: linear.roll_rmse_deg,
                    pitch_deg: linear.pitch_rmse_deg,
                },
            },
            planner_calls: sum.planner_calls,
            moves_to_planned_configurations: sum.moves_planned,
            dropouts: sum.dropouts,
            rejected_by_footprint: sum.rejected_footprint,
            rejected_by_gate: sum.rejected_gate,
            good_beams_rejected: sum.good_rejected,
            readings_refused: sum.refused,
            stop_reasons: SimStopReasons {
                target_reached: stops[0],
                arm_repeatability_limit: stops[1],
                diminishing_returns: stops[2],
                other: stops[3],
            },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::setup::load_cell;

    #[test]
    fn flat_worlds_nees_is_sane_and_gross_beams_are_never_fused_seeded() {
        // 40 trials: the 95 % interval of the mean of χ²(3) is 3 ± 0.76.
        let cell = load_cell(None).unwrap();
        let v = bench_range_sim(&cell, 40, 2, 0.0, &RangeConfig::default()).unwrap();
        assert!((2.2..=3.8).contains(&v.error.nees_mean), "{v:?}");
        // The error less its first-order calibration part is the random part: without the
        // calibration sensitivity it would be ~20 against the random covariance.
        let split = &v.diagnostics.error_split;
        let random = split.random_first_order.nees_mean;
        assert!((2.2..=3.8).contains(&random), "{split:?}");
        assert!(v.readings_mean >= 3.0);
        assert!(v.gross_injected > 0, "{v:?}");
        assert_eq!(v.gross_accepted, 0, "{v:?}");
        assert_eq!(v.gross_injected, v.gross_rejected);
    }

    #[test]
    fn true_calibration_errors_rebuild_the_true_arm() {
        let cell = load_cell(None).unwrap();
        let world =
            TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, 4, Some(0.0)).unwrap();
        let c = true_calibration_errors(&world, &cell.arm);
        let zeros: [f64; JOINT_COUNT] = c.as_slice()[..JOINT_COUNT].try_into().unwrap();
        let rebuilt = cell
            .arm
            .with_errors(&zeros, &c.as_slice()[JOINT_COUNT..])
            .unwrap();
        let q = cell.scenario.arm.home_rad;
        let d = rebuilt.forward(&q).inverse() * world.arm.forward(&q);
        assert!(d.translation.vector.norm() < 1e-12 && d.rotation.angle() < 1e-12);
        assert!(c.iter().any(|v| *v != 0.0));
    }

    #[test]
    fn same_seed_same_result() {
        let cell = load_cell(None).unwrap();
        let c = RangeConfig::default();
        assert_eq!(
            bench_range_sim(&cell, 2, 9, 2.0, &c)
                .unwrap()
                .document()
                .unwrap(),
            bench_range_sim(&cell, 2, 9, 2.0, &c)
                .unwrap()
                .document()
                .unwrap()
        );
        assert!(bench_range_sim(&cell, 0, 9, 2.0, &c).is_err());
        assert!(bench_range_sim(&cell, 1, 9, f64::NAN, &c).is_err());
    }
}
