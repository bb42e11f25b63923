//! The stop rule, the report's "law of diminishing returns" (§4.0: "additional measurements
//! are no longer worth the time that it takes to make them … at some point the system is no
//! longer able to return improvements due to its own limitations in calibration and
//! repeatability").
//!
//! The figure of merit is the 1-σ height of the estimated local plane at each docking hole,
//! `σ_j = sqrt(c_jᵀ P c_j)` with `c_j = ∂z(x_j, y_j)/∂(h, roll, pitch)` (base-frame
//! horizontal hole positions, metres); the worst hole counts. Stop when
//! 1. `σ_now ≤ target_sigma_m` (good enough), or
//! 2. `σ_now ≤ arm_floor_sigma_m` (the arm cannot place the pegs better than its own
//!    repeatability along the face normal, so a better plane does not help), or
//! 3. the candidate reading's predicted gain `σ_now − σ_next < min_gain_m` (diminishing
//!    returns; predicted from the covariance alone, no measurement needed).
//!
//! A candidate whose beams all fail the footprint test gains nothing *because of where it
//! is*, not because sensing is exhausted: that is `CandidateUnusable`, stop = false, and the
//! procedure should ask for another configuration.

use super::RangeError;
use super::filter::RangeFilter;
use super::footprint::HoleMap;
use super::{TriadPose, check_finite};
use nalgebra::{Matrix3x6, Point2, SMatrix, SVector, Vector3};
use serde::Serialize;

/// Thresholds of the stop rule (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StopRule {
    pub target_sigma_m: f64,
    /// The arm's 1-σ repeatability along the face normal at the docking pose, e.g. from
    /// [`repeatability_along_normal_m`].
    pub arm_floor_sigma_m: f64,
    pub min_gain_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum StopReason {
    TargetReached,
    ArmRepeatabilityLimit,
    DiminishingReturns,
    /// Not a stop: the candidate's beams are all on holes; pick another configuration.
    CandidateUnusable,
    /// Not a stop: some of the candidate's beams are on holes and the rest gain too little
    /// to judge diminishing returns by; pick another configuration.
    CandidatePartial,
    /// Not a stop: keep reading.
    Continue,
}

/// The decision and the numbers behind it, for the job log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StopDecision {
    pub stop: bool,
    pub reason: StopReason,
    /// σ of the plane height at each docking hole now (m).
    pub sigma_now_m: Vec<f64>,
    pub worst_sigma_now_m: f64,
    /// Worst σ after the candidate reading (m), if a candidate was given.
    pub worst_sigma_next_m: Option<f64>,
    /// `worst_sigma_now_m − worst_sigma_next_m`.
    pub predicted_gain_m: Option<f64>,
    /// Beams of the candidate expected to contribute.
    pub candidate_beams: usize,
    pub rule: StopRule,
}

fn worst_sigma(filter: &RangeFilter, p: &SMatrix<f64, 6, 6>, holes_xy: &[Point2<f64>]) -> Vec<f64> {
    let plane = filter.plane();
    holes_xy
        .iter()
        .map(|h| {
            let (_, c) = plane.height_at_xy(h.x, h.y);
            let p3 = p.fixed_view::<3, 3>(0, 0);
            (c.transpose() * p3 * c)[(0, 0)].max(0.0).sqrt()
        })
        .collect()
}

/// Decides whether to take another reading (module docs). `candidate` is the next pose the
/// procedure would use (None: judge criteria 1–2 only). Errors: no docking holes, a
/// non-finite hole position or threshold, or a candidate pose that fails validation.
pub fn decide_stop(
    filter: &RangeFilter,
    candidate: Option<&TriadPose>,
    holes: Option<&HoleMap>,
    docking_holes_xy_in_base_m: &[Point2<f64>],
    rule: &StopRule,
) -> Result<StopDecision, RangeError> {
    if docking_holes_xy_in_base_m.is_empty() {
        return Err(RangeError::NotPositive {
            field: "docking_holes_xy_in_base_m.len()".into(),
            value: 0.0,
        });
    }
    for (i, h) in docking_holes_xy_in_base_m.iter().enumerate() {
        for k in 0..2 {
            check_finite(|| format!("docking_holes_xy_in_base_m[{i}][{k}]"), h[k])?;
        }
    }
    for (name, v) in [
        ("rule.target_sigma_m", rule.target_sigma_m),
        ("rule.arm_floor_sigma_m", rule.arm_floor_sigma_m),
        ("rule.min_gain_m", rule.min_gain_m),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(RangeError::NotPositive {
                field: format!("{name} (must be ≥ 0)"),
                value: v,
            });
        }
    }
    let sigma_now = worst_sigma(filter, &filter.covariance(), docking_holes_xy_in_base_m);
    let worst_now = sigma_now.iter().copied().fold(0.0, f64::max);
    let mut decision = StopDecision {
        stop: false,
        reason: StopReason::Continue,
        sigma_now_m: sigma_now,
        worst_sigma_now_m: worst_now,
        worst_sigma_next_m: None,
        predicted_gain_m: None,
        candidate_beams: 0,
        rule: *rule,
    };
    if worst_now <= rule.target_sigma_m {
        decision.stop = true;
        decision.reason = StopReason::TargetReached;
        return Ok(decision);
    }
    if worst_now <= rule.arm_floor_sigma_m {
        decision.stop = true;
        decision.reason = StopReason::ArmRepeatabilityLimit;
        return Ok(decision);
    }
    if let Some(pose) = candidate {
        let (p_next, beams) = filter.predicted_covariance(pose, holes)?;
        decision.candidate_beams = beams;
        if beams == 0 {
            decision.reason = StopReason::CandidateUnusable;
            decision.predicted_gain_m = Some(0.0);
            decision.worst_sigma_next_m = Some(worst_now);
            return Ok(decision);
        }
        let next = worst_sigma(filter, &p_next, docking_holes_xy_in_base_m);
        let worst_next = next.iter().copied().fold(0.0, f64::max);
        let gain = worst_now - worst_next;
        decision.worst_sigma_next_m = Some(worst_next);
        decision.predicted_gain_m = Some(gain);
        if gain < rule.min_gain_m {
            if beams == super::SENSOR_COUNT {
                decision.stop = true;
                decision.reason = StopReason::DiminishingReturns;
            } else {
                decision.reason = StopReason::CandidatePartial;
            }
        }
    }
    Ok(decision)
}

/// The arm's 1-σ repeatability along `normal` at a pose: `sqrt(nᵀ J Σ_q Jᵀ n)` with `J` the
/// positional rows of the manipulator Jacobian at the point of interest (m/rad) and
/// `Σ_q = diag(σ_q²)` (Smith & Cheeseman 1986, first order).
pub fn repeatability_along_normal_m(
    position_jacobian: &Matrix3x6<f64>,
    joint_sigma_rad: &[f64; 6],
    normal: &Vector3<f64>,
) -> f64 {
    let row = normal.transpose() * position_jacobian;
    let s = SVector::<f64, 6>::from_fn(|k, _| joint_sigma_rad[k]);
    row.transpose().component_mul(&s).norm()
}

#[cfg(test)]
mod tests {
    use super::super::filter::{FilterConfig, RangePrior};
    use super::super::plane::PlaneState;
    use super::super::plane::tests::exact_triad;
    use super::*;

    fn setup() -> (RangeFilter, Vec<Point2<f64>>) {
        let prior = RangePrior {
            plane: PlaneState {
                height_m: 1.2,
                roll_rad: 0.0,
                pitch_rad: 0.0,
            },
            height_sigma_m: 0.025,
            roll_sigma_rad: 0.05,
            pitch_sigma_rad: 0.05,
            curvature_sigma_per_m: 0.1,
        };
        let f = RangeFilter::new(&prior, FilterConfig::new(Point2::new(0.3, 0.1))).unwrap();
        let holes = vec![
            Point2::new(0.27, 0.07),
            Point2::new(0.33, 0.07),
            Point2::new(0.27, 0.13),
            Point2::new(0.33, 0.13),
        ];
        (f, holes)
    }

    #[test]
    fn sigma_decreases_and_rule_eventually_stops() {
        let (mut f, holes) = setup();
        let truth = f.plane();
        let rule = StopRule {
            target_sigma_m: 5e-5,
            arm_floor_sigma_m: 1e-5,
            min_gain_m: 1e-6,
        };
        let mut last = f64::INFINITY;
        let mut stopped = None;
        for k in 0..200 {
            let cand = exact_triad(
                &truth,
                0.3 + 0.1 * (k as f64).sin(),
                0.1,
                0.2,
                k as f64,
                0.0,
            );
            let d = decide_stop(&f, Some(&cand.pose), None, &holes, &rule).unwrap();
            assert!(d.worst_sigma_now_m <= last + 1e-15);
            // The prediction must equal what the update then does.
            let predicted = d.worst_sigma_next_m.unwrap_or(d.worst_sigma_now_m);
            last = d.worst_sigma_now_m;
            if d.stop {
                stopped = Some(d);
                break;
            }
            f.update(&cand, None).unwrap();
            let after = worst_sigma(&f, &f.covariance(), &holes)
                .into_iter()
                .fold(0.0, f64::max);
            assert!(
                (after - predicted).abs() < 1e-3 * predicted,
                "{after} vs {predicted}"
            );
        }
        let d = stopped.expect("rule never stopped");
        assert!(matches!(
            d.reason,
            StopReason::TargetReached | StopReason::DiminishingReturns
        ));
        if d.reason == StopReason::TargetReached {
            assert!(d.worst_sigma_now_m <= rule.target_sigma_m);
        }
        let json = serde_json::to_value(&d).unwrap();
        assert!(json["worst_sigma_now_m"].is_number());
    }

    #[test]
    fn arm_floor_and_empty_holes() {
        let (f, holes) = setup();
        let rule = StopRule {
            target_sigma_m: 0.0,
            arm_floor_sigma_m: 1.0,
            min_gain_m: 0.0,
        };
        let d = decide_stop(&f, None, None, &holes, &rule).unwrap();
        assert_eq!(d.reason, StopReason::ArmRepeatabilityLimit);
        assert!(decide_stop(&f, None, None, &[], &rule).is_err());
        let j = Matrix3x6::from_fn(|r, c| if r == 2 && c < 2 { 0.5 } else { 0.0 });
        let s = repeatability_along_normal_m(&j, &[1e-4; 6], &Vector3::z());
        assert!((s - (2.0f64).sqrt() * 0.5e-4).abs() < 1e-15);
    }
}
