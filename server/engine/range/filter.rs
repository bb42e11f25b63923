//! Kalman fusion of triad readings over the surface state (report §6.1.1: "The Kalman filter
//! updates the current estimate by performing a weighted average of the current estimate
//! and the new sensor readings; the readings with the lower associated uncertainty are
//! weighted more").
//!
//! State `x = (h, roll, pitch, k_uu, k_uv, k_vv)` ([`super::surface`]): the local plane at
//! the docking site and the face's bow there. The plane is static, so there is no process
//! model; each triad is one measurement update of the beams that survive:
//! 1. a-priori footprint test against the predicted holes ([`super::footprint`]):
//!    `Gross { FootprintOnHole }`;
//! 2. no echo: `Dropout`;
//! 3. innovation χ² gate per beam (1 dof), then per triad (m dof) on the survivors,
//!    dropping the worst beam until the triad passes: `Gross { Innovation }`;
//! 4. an iterated EKF update (Gauss–Newton on the MAP, Bell & Cathey 1993) with the
//!    survivors only, so 1 or 2 beams still contribute; Joseph-form covariance.
//!
//! Measurement covariance of the m survivors (Smith & Cheeseman 1986, first order):
//! `R = diag(σ_r² + (c·d²)²) + G Σ_q Gᵀ`, `G_i = ∂t_i/∂o_i·J_o,i + ∂t_i/∂u_i·J_u,i`,
//! `Σ_q = diag(σ_q²)`. The joint term correlates the beams of one triad (one arm pose). The
//! optional `c·d²` term (d = footprint distance from the docking site) stands for shape
//! beyond second order; 0 by default.
//!
//! # Consider parameters (Schmidt 1966)
//! Errors that are the same at every reading — the arm's calibration: joint zero offsets,
//! segment lengths — do not average out, so they cannot be measurement noise (which would
//! shrink as `1/√N` and lie), and they are not estimated either (ranges of one face cannot
//! tell a lifted face from a lowered arm). They are *considered*: with `p` such parameters
//! `c ~ (0, Σ_c = diag(σ_c²))` ([`RangeFilter::with_consider_parameters`]) and each beam's
//! `∂origin/∂c`, `∂direction/∂c` ([`super::SensorBeam::consider_origin_jacobian`]), a range
//! reads `z = t(x) + A c + v`, `A_i = ∂t_i/∂o_i·∂o_i/∂c + ∂t_i/∂u_i·∂u_i/∂c`. The estimate is
//! a linear function of the readings, so to first order its error is `e = e_r + S c` with
//! `S = ∂x̂/∂c = Σ_T W_T A_T` over the fused triads `T`, `W_T = ∂x̂/∂z_T` the weight the
//! filter itself gave them: `K` at the triad's update, then `(I − K H)` of every later one
//! (`K`, `H` of each update's last iteration; at convergence the iterated update's estimate
//! moves with its readings by `K` and with its prior by `I − K H`). `A_T` is evaluated at
//! the *current* estimate, not where the estimate was when `T` was read: the readings move
//! with `c` as the true face dictates, and the estimate now is the best stand-in for it
//! (after a first step of 14 mm and 2° from the prior, `A` at the first triad's estimate put
//! 4 % of error into `S`; tested against finite differences of whole runs). The filter's
//! own covariance `P` ([`RangeFilter::covariance`]) stays the random part (prior, ranges,
//! repeatability) and drives the gain and the stop rule; the error's covariance is
//! `P + S Σ_c Sᵀ` ([`RangeFilter::total_covariance`]). The gain is the usual one — the
//! estimate is what it would be without them, given the same beams — but the χ² gates test a
//! range against its prediction's whole uncertainty: the innovation is
//! `ν = −H e_r + B c + v` with `B = A − H S`, so its covariance is `H P Hᵀ + R + B Σ_c Bᵀ`.
//! The a-priori footprint test keeps to the random part: the calibration error moves a
//! footprint sideways by a few tenths of a millimetre, as it moves every hole position the
//! model learnt through the same arm (vision), so relative to the hole map it largely
//! cancels.
//!
//! Why a curvature state rather than only inflating far readings' variance: a bowed face
//! is offset from the local plane by `≈ κd²/2` on the *same side* everywhere (a sphere
//! bowed 2° over 0.5 m is 0.8 mm off at 0.15 m, three times the sensors' σ), so readings
//! around the site bias the local height; extra variance cannot remove a bias, a
//! curvature state does, and its prior (σ_k) keeps it harmless when readings are few.

use super::footprint::{FootprintCheck, HoleMap, check_footprint};
use super::plane::PlaneState;
pub use super::surface::STATE_DIM;
use super::surface::{BeamPrediction, predict_range};
use super::{
    BEAM_HALF_ANGLE_DEFAULT_RAD, RangeError, SENSOR_COUNT, SensorBeam, TriadPose, TriadReading,
    check_positive,
};
use nalgebra::{
    Cholesky, DMatrix, DVector, Dyn, Matrix2, Matrix3, OMatrix, Point2, SMatrix, SVector, U6,
};
use serde::Serialize;

type Vec6 = SVector<f64, STATE_DIM>;
type Mat6 = SMatrix<f64, STATE_DIM, STATE_DIM>;

/// Prior from the nominal model, with its stated 1-σ uncertainties.
#[derive(Debug, Clone, PartialEq)]
pub struct RangePrior {
    pub plane: PlaneState,
    pub height_sigma_m: f64,
    pub roll_sigma_rad: f64,
    pub pitch_sigma_rad: f64,
    /// 1-σ of each curvature component (1/m). A 2° bow over 0.5 m is 0.07 1/m. Zero makes
    /// the model flat (curvatures pinned at 0).
    pub curvature_sigma_per_m: f64,
}

/// Filter tuning; [`FilterConfig::new`] gives the documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterConfig {
    /// Docking site, base-frame horizontal coordinates (m): where the local plane is wanted.
    pub docking_site_xy_in_base_m: Point2<f64>,
    /// Beam cone half-angle (rad); default 5° (the report's 10° beam).
    pub beam_half_angle_rad: f64,
    /// Reject a beam a priori when its worst-case footprint overlap exceeds this (0.5).
    pub footprint_overlap_limit: f64,
    /// Margin of the footprint test in σ (3).
    pub footprint_margin_sigmas: f64,
    /// Per-beam innovation gate, χ²(1) at p = 0.001: 10.83.
    pub beam_gate_chi2: f64,
    /// Per-triad gate for 1, 2, 3 beams, χ²(m) at p = 0.001: 10.83, 13.82, 16.27.
    pub triad_gate_chi2: [f64; 3],
    /// `c` of the unmodelled-shape σ `c·d²` (1/m); default 0.
    pub unmodelled_shape_sigma_per_m: f64,
    /// Iterated-EKF iteration cap (20).
    pub max_iterations: usize,
}

impl FilterConfig {
    pub fn new(docking_site_xy_in_base_m: Point2<f64>) -> Self {
        Self {
            docking_site_xy_in_base_m,
            beam_half_angle_rad: BEAM_HALF_ANGLE_DEFAULT_RAD,
            footprint_overlap_limit: 0.5,
            footprint_margin_sigmas: 3.0,
            beam_gate_chi2: 10.828,
            triad_gate_chi2: [10.828, 13.816, 16.266],
            unmodelled_shape_sigma_per_m: 0.0,
            max_iterations: 20,
        }
    }

    fn validate(&self) -> Result<(), RangeError> {
        for k in 0..2 {
            super::check_finite(
                || format!("docking_site_xy_in_base_m[{k}]"),
                self.docking_site_xy_in_base_m[k],
            )?;
        }
        check_positive(|| "beam_half_angle_rad".into(), self.beam_half_angle_rad)?;
        check_positive(
            || "footprint_overlap_limit".into(),
            self.footprint_overlap_limit,
        )?;
        if !(self.footprint_margin_sigmas.is_finite() && self.footprint_margin_sigmas >= 0.0) {
            return Err(RangeError::NotPositive {
                field: "footprint_margin_sigmas (must be ≥ 0)".into(),
                value: self.footprint_margin_sigmas,
            });
        }
        check_positive(|| "beam_gate_chi2".into(), self.beam_gate_chi2)?;
        for (k, g) in self.triad_gate_chi2.iter().enumerate() {
            check_positive(|| format!("triad_gate_chi2[{k}]"), *g)?;
        }
        if !(self.unmodelled_shape_sigma_per_m.is_finite()
            && self.unmodelled_shape_sigma_per_m >= 0.0)
        {
            return Err(RangeError::NotPositive {
                field: "unmodelled_shape_sigma_per_m (must be ≥ 0)".into(),
                value: self.unmodelled_shape_sigma_per_m,
            });
        }
        Ok(())
    }
}

/// Why a beam was kept out of the estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind")]
pub enum GrossReason {
    /// The predicted footprint lies over holes: `overlap` (worst case) exceeds `limit`.
    FootprintOnHole { overlap: f64, limit: f64 },
    /// The innovation failed the χ² gate with `dof` degrees of freedom (1 = this beam
    /// alone, 2–3 = the triad's survivors together, this beam being the worst).
    Innovation {
        chi2: f64,
        threshold: f64,
        dof: usize,
    },
}

/// What happened to one beam of a triad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "outcome")]
pub enum BeamOutcome {
    /// Fused into the estimate.
    Fused {
        sensor: usize,
        range_m: f64,
        predicted_m: f64,
        innovation_m: f64,
        /// This beam's own normalised innovation squared (1 dof).
        chi2: f64,
    },
    /// No echo.
    Dropout { sensor: usize },
    /// Kept out as a gross error.
    Gross { sensor: usize, reason: GrossReason },
}

impl BeamOutcome {
    pub fn is_fused(&self) -> bool {
        matches!(self, BeamOutcome::Fused { .. })
    }
}

/// The per-triad report for the job log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TriadReport {
    pub beams: [BeamOutcome; 3],
    /// χ² of the fused beams together, at the prior linearisation (None if none fused).
    pub triad_chi2: Option<f64>,
    pub fused_count: usize,
    /// Iterated-EKF iterations used.
    pub iterations: usize,
    /// Any beam gross: the procedure should ask the configuration-space planner for the
    /// nearest configuration with all footprints clear (report §7.0).
    pub needs_new_configuration: bool,
}

/// The linearised plan for one beam at the current estimate.
#[derive(Debug, Clone)]
pub(crate) struct BeamPlan {
    pub prediction: BeamPrediction,
    /// ∂t/∂q (1×6).
    pub joint_row: SVector<f64, 6>,
    /// ∂t/∂c at fixed state (p): the range's sensitivity to the consider parameters.
    pub consider_row: DVector<f64>,
    pub footprint: Option<FootprintCheck>,
    pub footprint_clear: bool,
}

/// The range-sensing Kalman filter.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeFilter {
    x: Vec6,
    /// Covariance of the random part of the error (module docs).
    p: Mat6,
    config: FilterConfig,
    /// 1-σ of each consider parameter (module docs); empty when there are none.
    consider_sigma: DVector<f64>,
    /// Every fused triad's beams and weight in the estimate (empty without consider
    /// parameters).
    considered: Vec<ConsideredTriad>,
    /// `S = ∂x̂/∂c` (6×p) at the current estimate.
    sensitivity: OMatrix<f64, U6, Dyn>,
}

/// The linearised measurement of some beams of one triad.
struct LinearModel {
    /// ∂t/∂x (m×6).
    h: OMatrix<f64, Dyn, U6>,
    /// Random measurement covariance (m×m): ranges and repeatability.
    r: DMatrix<f64>,
    /// Predicted ranges (m).
    t: DVector<f64>,
    /// ∂t/∂c at fixed state (m×p).
    a: DMatrix<f64>,
}

impl RangeFilter {
    /// A filter at the prior. Errors name any non-finite or non-positive value.
    pub fn new(prior: &RangePrior, config: FilterConfig) -> Result<Self, RangeError> {
        config.validate()?;
        for (name, v) in [
            ("prior.plane.height_m", prior.plane.height_m),
            ("prior.plane.roll_rad", prior.plane.roll_rad),
            ("prior.plane.pitch_rad", prior.plane.pitch_rad),
        ] {
            super::check_finite(|| name.into(), v)?;
        }
        for (name, v) in [
            ("prior.height_sigma_m", prior.height_sigma_m),
            ("prior.roll_sigma_rad", prior.roll_sigma_rad),
            ("prior.pitch_sigma_rad", prior.pitch_sigma_rad),
        ] {
            check_positive(|| name.into(), v)?;
        }
        if !(prior.curvature_sigma_per_m.is_finite() && prior.curvature_sigma_per_m >= 0.0) {
            return Err(RangeError::NotPositive {
                field: "prior.curvature_sigma_per_m (must be ≥ 0)".into(),
                value: prior.curvature_sigma_per_m,
            });
        }
        let limit = 1.2; // ~69°: beyond that the face is not "roughly horizontal".
        for (name, v) in [
            ("prior.plane.roll_rad", prior.plane.roll_rad),
            ("prior.plane.pitch_rad", prior.plane.pitch_rad),
        ] {
            if v.abs() > limit {
                return Err(RangeError::OutOfInterval {
                    field: name.into(),
                    value: v,
                    min: -limit,
                    max: limit,
                });
            }
        }
        let mut x = Vec6::zeros();
        x[0] = prior.plane.height_m;
        x[1] = prior.plane.roll_rad;
        x[2] = prior.plane.pitch_rad;
        let k2 = prior.curvature_sigma_per_m.powi(2);
        let p = Mat6::from_diagonal(&Vec6::from_column_slice(&[
            prior.height_sigma_m.powi(2),
            prior.roll_sigma_rad.powi(2),
            prior.pitch_sigma_rad.powi(2),
            k2,
            k2,
            k2,
        ]));
        Ok(Self {
            x,
            p,
            config,
            consider_sigma: DVector::zeros(0),
            considered: Vec::new(),
            sensitivity: OMatrix::<f64, U6, Dyn>::zeros(0),
        })
    }

    /// A filter whose `(h, roll, pitch)` prior has a full 3×3 covariance (e.g. the model's
    /// prior moved to this module's height convention, where height and attitude are
    /// correlated); the curvatures get `curvature_sigma_per_m` each, uncorrelated. Errors as
    /// [`RangeFilter::new`], plus `NotPositiveDefinite` for a covariance that is not
    /// symmetric positive definite.
    pub fn with_plane_covariance(
        plane: &PlaneState,
        covariance: &Matrix3<f64>,
        curvature_sigma_per_m: f64,
        config: FilterConfig,
    ) -> Result<Self, RangeError> {
        for (k, v) in covariance.iter().enumerate() {
            super::check_finite(|| format!("prior covariance[{k}]"), *v)?;
        }
        let asym = (covariance - covariance.transpose()).amax();
        if asym > 1e-9 * covariance.amax() || covariance.cholesky().is_none() {
            return Err(RangeError::NotPositiveDefinite {
                what: "prior plane covariance".into(),
            });
        }
        let prior = RangePrior {
            plane: *plane,
            height_sigma_m: covariance[(0, 0)].sqrt(),
            roll_sigma_rad: covariance[(1, 1)].sqrt(),
            pitch_sigma_rad: covariance[(2, 2)].sqrt(),
            curvature_sigma_per_m,
        };
        let mut f = Self::new(&prior, config)?;
        f.p.fixed_view_mut::<3, 3>(0, 0).copy_from(covariance);
        Ok(f)
    }

    /// This filter with `sigmas.len()` consider parameters of these 1-σ values (module docs),
    /// replacing any it had. Their sensitivity starts at zero — the prior does not depend on
    /// them — so set them before the first update. Errors: a σ that is negative or not
    /// finite (named by index); zero is allowed (that parameter then adds nothing).
    pub fn with_consider_parameters(mut self, sigmas: &[f64]) -> Result<Self, RangeError> {
        for (k, s) in sigmas.iter().enumerate() {
            if !(s.is_finite() && *s >= 0.0) {
                return Err(RangeError::NotPositive {
                    field: format!("consider sigma[{k}] (must be ≥ 0)"),
                    value: *s,
                });
            }
        }
        self.consider_sigma = DVector::from_column_slice(sigmas);
        self.sensitivity = OMatrix::<f64, U6, Dyn>::zeros(sigmas.len());
        self.considered.clear();
        Ok(self)
    }

    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// Number of consider parameters.
    pub fn consider_count(&self) -> usize {
        self.consider_sigma.len()
    }

    /// 1-σ of each consider parameter.
    pub fn consider_sigma(&self) -> &DVector<f64> {
        &self.consider_sigma
    }

    /// `S = ∂x̂/∂c` (6×p): how the estimate moves with the consider parameters.
    pub fn consider_sensitivity(&self) -> &OMatrix<f64, U6, Dyn> {
        &self.sensitivity
    }

    /// `S Σ_c Sᵀ`: the consider parameters' part of the error's covariance (zero without
    /// consider parameters).
    pub fn consider_covariance(&self) -> Mat6 {
        let ss = self.sensitivity_scaled();
        let c: Mat6 = &ss * ss.transpose();
        (c + c.transpose()) * 0.5
    }

    /// `P + S Σ_c Sᵀ`: the covariance of the estimate's whole error.
    pub fn total_covariance(&self) -> Mat6 {
        self.p + self.consider_covariance()
    }

    /// `S · diag(σ_c)`.
    fn sensitivity_scaled(&self) -> OMatrix<f64, U6, Dyn> {
        let mut ss = self.sensitivity.clone();
        for (k, mut col) in ss.column_iter_mut().enumerate() {
            col *= self.consider_sigma[k];
        }
        ss
    }

    /// Every beam's consider Jacobians have as many columns as the filter has parameters.
    fn check_consider(&self, pose: &TriadPose) -> Result<(), RangeError> {
        for (i, b) in pose.beams.iter().enumerate() {
            let expected = self.consider_count();
            if b.consider_origin_jacobian.ncols() != expected
                || b.consider_direction_jacobian.ncols() != expected
            {
                return Err(RangeError::ConsiderMismatch {
                    sensor: i,
                    origin_columns: b.consider_origin_jacobian.ncols(),
                    direction_columns: b.consider_direction_jacobian.ncols(),
                    expected,
                });
            }
        }
        Ok(())
    }

    /// The full state `(h, roll, pitch, k_uu, k_uv, k_vv)`.
    pub fn state(&self) -> Vec6 {
        self.x
    }

    /// The full 6×6 covariance.
    pub fn covariance(&self) -> Mat6 {
        self.p
    }

    /// The local plane at the docking site.
    pub fn plane(&self) -> PlaneState {
        PlaneState {
            height_m: self.x[0],
            roll_rad: self.x[1],
            pitch_rad: self.x[2],
        }
    }

    /// Covariance of `(h, roll, pitch)` (the marginal of the full covariance).
    pub fn plane_covariance(&self) -> Matrix3<f64> {
        self.p.fixed_view::<3, 3>(0, 0).into_owned()
    }

    /// Bow estimate `(k_uu, k_uv, k_vv)` (1/m).
    pub fn curvature_per_m(&self) -> [f64; 3] {
        [self.x[3], self.x[4], self.x[5]]
    }

    /// Predictions, joint rows and footprint tests for a pose at the current estimate.
    pub(crate) fn plan_triad(
        &self,
        x: &Vec6,
        pose: &TriadPose,
        holes: Option<&HoleMap>,
    ) -> Result<Vec<BeamPlan>, RangeError> {
        let sigma_q2 = SVector::<f64, 6>::from_fn(|k, _| pose.joint_sigma_rad[k].powi(2));
        let tan_a = self.config.beam_half_angle_rad.tan();
        let mut plans = Vec::with_capacity(SENSOR_COUNT);
        for (i, beam) in pose.beams.iter().enumerate() {
            let pred = predict_range(x, &self.config.docking_site_xy_in_base_m, beam, i)?;
            let joint_row = (pred.d_range_d_origin * beam.origin_jacobian
                + pred.d_range_d_direction * beam.direction_jacobian)
                .transpose();
            let consider_row: DVector<f64> = (pred.d_range_d_origin
                * &beam.consider_origin_jacobian
                + pred.d_range_d_direction * &beam.consider_direction_jacobian)
                .transpose();
            let (footprint, clear) = match holes {
                None => (None, true),
                Some(holes) => {
                    let h = pred.d_range_d_state.transpose();
                    let var_t_state = (h.transpose() * self.p * h)[(0, 0)].max(0.0);
                    let var_t_joint = joint_row.component_mul(&joint_row).dot(&sigma_q2);
                    let u = beam.direction_in_base;
                    // Footprint X = o + t u moved by the joints: J_X = J_o + t J_u + u ∂t/∂q.
                    // The consider parameters are left out here (module docs).
                    let j_x = beam.origin_jacobian
                        + beam.direction_jacobian * pred.range_m
                        + u * joint_row.transpose();
                    let j_xy = j_x.fixed_rows::<2>(0).into_owned();
                    let c: Matrix2<f64> =
                        j_xy * SMatrix::<f64, 6, 6>::from_diagonal(&sigma_q2) * j_xy.transpose();
                    let lam_max = c.symmetric_eigenvalues().max().max(0.0);
                    let u_xy2 = u.x * u.x + u.y * u.y;
                    let lateral =
                        (holes.centre_sigma_m.powi(2) + lam_max + u_xy2 * var_t_state).sqrt();
                    let radius = pred.range_m * tan_a;
                    let radius_sigma = tan_a * (var_t_state + var_t_joint).sqrt();
                    let fp = pred.footprint_in_base;
                    let check = check_footprint(
                        holes,
                        &Point2::new(fp.x, fp.y),
                        radius,
                        lateral,
                        radius_sigma,
                        self.config.footprint_margin_sigmas,
                    );
                    let clear = check.worst_overlap <= self.config.footprint_overlap_limit;
                    (Some(check), clear)
                }
            };
            plans.push(BeamPlan {
                prediction: pred,
                joint_row,
                consider_row,
                footprint,
                footprint_clear: clear,
            });
        }
        Ok(plans)
    }

    /// The linearised measurement of the beams `idx` of `plans`.
    fn linear_model(&self, plans: &[BeamPlan], pose: &TriadPose, idx: &[usize]) -> LinearModel {
        let m = idx.len();
        let mut h = OMatrix::<f64, Dyn, U6>::zeros(m);
        let mut g = DMatrix::<f64>::zeros(m, 6);
        let mut r = DMatrix::<f64>::zeros(m, m);
        let mut t = DVector::<f64>::zeros(m);
        let mut a = DMatrix::<f64>::zeros(m, self.consider_count());
        let c = self.config.unmodelled_shape_sigma_per_m;
        for (row, &i) in idx.iter().enumerate() {
            let pl = &plans[i];
            h.set_row(row, &pl.prediction.d_range_d_state);
            for k in 0..6 {
                g[(row, k)] = pl.joint_row[k] * pose.joint_sigma_rad[k];
            }
            let d2 = pl.prediction.distance_from_site_m.powi(2);
            r[(row, row)] = pose.beams[i].range_sigma_m.powi(2) + (c * d2).powi(2);
            t[row] = pl.prediction.range_m;
            a.set_row(row, &pl.consider_row.transpose());
        }
        r += &g * g.transpose();
        LinearModel { h, r, t, a }
    }

    /// `H P Hᵀ + R`: the innovation covariance the gain is built on (random part only).
    fn gain_innovation_cov(&self, lm: &LinearModel) -> Result<Cholesky<f64, Dyn>, RangeError> {
        let s: DMatrix<f64> = &lm.h * self.p * lm.h.transpose() + &lm.r;
        cholesky(s, "innovation covariance")
    }

    /// `H P Hᵀ + R + B Σ_c Bᵀ`, `B = A − H S`: the innovation's whole covariance, against
    /// which the gates test it (module docs).
    fn gate_innovation_cov(&self, lm: &LinearModel) -> DMatrix<f64> {
        let mut s: DMatrix<f64> = &lm.h * self.p * lm.h.transpose() + &lm.r;
        if self.consider_count() > 0 {
            let mut b: DMatrix<f64> = &lm.a - &lm.h * &self.sensitivity;
            for (k, mut col) in b.column_iter_mut().enumerate() {
                col *= self.consider_sigma[k];
            }
            s += &b * b.transpose();
        }
        (&s + s.transpose()) * 0.5
    }

    /// Fuses one triad (module docs for the steps). Validates the reading and the hole map
    /// first; on any error the filter is left unchanged. Gross readings never reach the
    /// estimate; the report says per sensor what happened and why.
    pub fn update(
        &mut self,
        reading: &TriadReading,
        holes: Option<&HoleMap>,
    ) -> Result<TriadReport, RangeError> {
        reading.validate()?;
        self.check_consider(&reading.pose)?;
        if let Some(h) = holes {
            h.validate()?;
        }
        let pose = &reading.pose;
        let plans = self.plan_triad(&self.x, pose, holes)?;
        let mut outcomes: [Option<BeamOutcome>; 3] = [None; 3];
        let mut cand = Vec::new();
        for (i, pl) in plans.iter().enumerate() {
            if !pl.footprint_clear {
                let overlap = pl.footprint.map_or(1.0, |f| f.worst_overlap);
                outcomes[i] = Some(BeamOutcome::Gross {
                    sensor: i,
                    reason: GrossReason::FootprintOnHole {
                        overlap,
                        limit: self.config.footprint_overlap_limit,
                    },
                });
            } else if reading.ranges_m[i].is_none() {
                outcomes[i] = Some(BeamOutcome::Dropout { sensor: i });
            } else {
                cand.push(i);
            }
        }
        let z_of = |i: usize| reading.ranges_m[i].unwrap_or(f64::NAN);
        // Gate at the prior linearisation.
        let mut beam_chi2 = [0.0; 3];
        if !cand.is_empty() {
            let lm = self.linear_model(&plans, pose, &cand);
            let s = self.gate_innovation_cov(&lm);
            let mut kept = Vec::new();
            for (row, &i) in cand.iter().enumerate() {
                let nu = z_of(i) - lm.t[row];
                let chi2 = nu * nu / s[(row, row)];
                beam_chi2[i] = chi2;
                if chi2 > self.config.beam_gate_chi2 || !chi2.is_finite() {
                    outcomes[i] = Some(BeamOutcome::Gross {
                        sensor: i,
                        reason: GrossReason::Innovation {
                            chi2,
                            threshold: self.config.beam_gate_chi2,
                            dof: 1,
                        },
                    });
                } else {
                    kept.push(i);
                }
            }
            cand = kept;
        }
        let mut triad_chi2 = None;
        while !cand.is_empty() {
            let lm = self.linear_model(&plans, pose, &cand);
            let chol = cholesky(self.gate_innovation_cov(&lm), "innovation covariance")?;
            let nu = DVector::from_iterator(cand.len(), cand.iter().map(|&i| z_of(i))) - &lm.t;
            let chi2 = nu.dot(&chol.solve(&nu));
            let threshold = self.config.triad_gate_chi2[cand.len() - 1];
            if chi2 <= threshold && chi2.is_finite() {
                triad_chi2 = Some(chi2);
                break;
            }
            let (pos, &worst) = cand
                .iter()
                .enumerate()
                .max_by(|a, b| beam_chi2[*a.1].total_cmp(&beam_chi2[*b.1]))
                .expect("cand is not empty");
            outcomes[worst] = Some(BeamOutcome::Gross {
                sensor: worst,
                reason: GrossReason::Innovation {
                    chi2,
                    threshold,
                    dof: cand.len(),
                },
            });
            cand.remove(pos);
        }
        let mut iterations = 0;
        if !cand.is_empty() {
            let z = DVector::from_iterator(cand.len(), cand.iter().map(|&i| z_of(i)));
            let step = self.iterated_update(pose, &cand, &z)?;
            iterations = step.iterations;
            for (row, &i) in cand.iter().enumerate() {
                outcomes[i] = Some(BeamOutcome::Fused {
                    sensor: i,
                    range_m: z[row],
                    predicted_m: plans[i].prediction.range_m,
                    innovation_m: z[row] - plans[i].prediction.range_m,
                    chi2: beam_chi2[i],
                });
            }
            if self.consider_count() > 0 {
                let mut triads = self.considered.clone();
                for t in triads.iter_mut() {
                    t.weight = step.ikh * &t.weight;
                }
                triads.push(ConsideredTriad {
                    beams: cand.iter().map(|&i| (i, pose.beams[i].clone())).collect(),
                    weight: step.gain.clone(),
                });
                self.sensitivity = sensitivity_at(
                    &triads,
                    &step.x,
                    &self.config.docking_site_xy_in_base_m,
                    self.consider_count(),
                )?;
                self.considered = triads;
            }
            self.x = step.x;
            self.p = step.p;
        }
        let beams = [0, 1, 2].map(|i| outcomes[i].expect("every beam has an outcome"));
        Ok(TriadReport {
            beams,
            triad_chi2,
            fused_count: cand.len(),
            iterations,
            needs_new_configuration: beams.iter().any(|b| matches!(b, BeamOutcome::Gross { .. })),
        })
    }

    /// Iterated EKF: `x_{i+1} = x̄ + K_i (z − t(x_i) − H_i (x̄ − x_i))`, `K_i = P̄H_iᵀS_i⁻¹`;
    /// at convergence the covariance (Joseph form), and `K` and `I − K H` of the last
    /// linearisation for the consider weights (module docs).
    fn iterated_update(
        &self,
        pose: &TriadPose,
        idx: &[usize],
        z: &DVector<f64>,
    ) -> Result<UpdateStep, RangeError> {
        let mut xi = self.x;
        let mut step = f64::INFINITY;
        // Converged when every component moves by less than 1e-4 of its pre-update σ; one
        // triad shrinks a σ at most ~100-fold (the first one), so that is ≤ 1 % of the
        // posterior σ.
        let scale = Vec6::from_fn(|j, _| 1e-4 * self.p[(j, j)].sqrt() + 1e-15);
        for it in 1..=self.config.max_iterations {
            let plans = self.plan_triad(&xi, pose, None)?;
            let lm = self.linear_model(&plans, pose, idx);
            let chol = self.gain_innovation_cov(&lm)?;
            // K = P̄ Hᵀ S⁻¹  (6×m)
            let pht: OMatrix<f64, U6, Dyn> = self.p * lm.h.transpose();
            let k: OMatrix<f64, U6, Dyn> = chol.solve(&pht.transpose()).transpose();
            let dx_lin: DVector<f64> = &lm.h * (self.x - xi);
            let resid: DVector<f64> = z - &lm.t - dx_lin;
            let x_next = self.x + &k * resid;
            step = (x_next - xi).component_div(&scale).amax();
            if !step.is_finite() {
                break;
            }
            if step < 1.0 {
                // Joseph form at this linearisation (converged to the tolerance above).
                let ikh: Mat6 = Mat6::identity() - &k * &lm.h;
                let p_new: Mat6 = ikh * self.p * ikh.transpose() + &k * &lm.r * k.transpose();
                return Ok(UpdateStep {
                    x: x_next,
                    p: (p_new + p_new.transpose()) * 0.5,
                    gain: k,
                    ikh,
                    iterations: it,
                });
            }
            xi = x_next;
        }
        Err(RangeError::NotConverged {
            what: "iterated EKF update".into(),
            iterations: self.config.max_iterations,
            step,
        })
    }

    /// The covariance after fusing a candidate pose's beams, predicted without measuring
    /// (beams whose footprint fails the hole test are left out, the others assumed to echo).
    /// Returns the predicted 6×6 covariance and the number of beams counted. This is the
    /// random part ([`RangeFilter::covariance`]): the consider part does not shrink with
    /// readings, so it is no reason to take another.
    pub fn predicted_covariance(
        &self,
        pose: &TriadPose,
        holes: Option<&HoleMap>,
    ) -> Result<(Mat6, usize), RangeError> {
        pose.validate()?;
        self.check_consider(pose)?;
        if let Some(h) = holes {
            h.validate()?;
        }
        let plans = self.plan_triad(&self.x, pose, holes)?;
        let idx: Vec<usize> = (0..SENSOR_COUNT)
            .filter(|&i| plans[i].footprint_clear)
            .collect();
        if idx.is_empty() {
            return Ok((self.p, 0));
        }
        let lm = self.linear_model(&plans, pose, &idx);
        let chol = self.gain_innovation_cov(&lm)?;
        let pht: OMatrix<f64, U6, Dyn> = self.p * lm.h.transpose();
        let k: OMatrix<f64, U6, Dyn> = chol.solve(&pht.transpose()).transpose();
        let ikh: Mat6 = Mat6::identity() - &k * &lm.h;
        let p_new: Mat6 = ikh * self.p * ikh.transpose() + &k * &lm.r * k.transpose();
        Ok(((p_new + p_new.transpose()) * 0.5, idx.len()))
    }
}

/// What one converged update produces.
struct UpdateStep {
    x: Vec6,
    p: Mat6,
    /// `K` (6×m) and `I − K H` at the last linearisation.
    gain: OMatrix<f64, U6, Dyn>,
    ikh: Mat6,
    iterations: usize,
}

/// A fused triad as the consider part needs it: the beams fused and their weight in the
/// estimate now, `W = ∂x̂/∂z` (6×m).
#[derive(Debug, Clone, PartialEq)]
struct ConsideredTriad {
    beams: Vec<(usize, SensorBeam)>,
    weight: OMatrix<f64, U6, Dyn>,
}

/// `S = Σ W_T A_T(x)` (module docs), the triads' consider rows evaluated at `x`.
fn sensitivity_at(
    triads: &[ConsideredTriad],
    x: &Vec6,
    site_xy: &Point2<f64>,
    consider_count: usize,
) -> Result<OMatrix<f64, U6, Dyn>, RangeError> {
    let mut s = OMatrix::<f64, U6, Dyn>::zeros(consider_count);
    for t in triads {
        let mut a = DMatrix::<f64>::zeros(t.beams.len(), consider_count);
        for (row, (i, beam)) in t.beams.iter().enumerate() {
            let pred = predict_range(x, site_xy, beam, *i)?;
            let r = pred.d_range_d_origin * &beam.consider_origin_jacobian
                + pred.d_range_d_direction * &beam.consider_direction_jacobian;
            a.set_row(row, &r);
        }
        s += &t.weight * a;
    }
    Ok(s)
}

/// Cholesky of the symmetric part of `s`; `what` names it in the error.
fn cholesky(s: DMatrix<f64>, what: &str) -> Result<Cholesky<f64, Dyn>, RangeError> {
    let s = (&s + s.transpose()) * 0.5;
    s.cholesky()
        .ok_or_else(|| RangeError::NotPositiveDefinite { what: what.into() })
}

#[cfg(test)]
mod tests {
    use super::super::plane::tests::exact_triad;
    use super::*;
    use nalgebra::{Matrix3xX, Vector3};

    fn prior() -> RangePrior {
        RangePrior {
            plane: PlaneState {
                height_m: 1.2,
                roll_rad: 0.0,
                pitch_rad: 0.0,
            },
            height_sigma_m: 0.025,
            roll_sigma_rad: 3f64.to_radians(),
            pitch_sigma_rad: 3f64.to_radians(),
            curvature_sigma_per_m: 0.1,
        }
    }

    fn truth() -> PlaneState {
        PlaneState {
            height_m: 1.214,
            roll_rad: 0.021,
            pitch_rad: -0.034,
        }
    }

    fn site() -> Point2<f64> {
        Point2::new(0.3, 0.1)
    }

    #[test]
    fn exact_readings_converge_to_truth_and_shrink_covariance() {
        // A wide prior so that its pull on the MAP (∝ 1/σ_prior²) is below 1e-9.
        let mut wide = prior();
        wide.height_sigma_m = 1.0;
        wide.roll_sigma_rad = 0.5;
        wide.pitch_sigma_rad = 0.5;
        let mut f = RangeFilter::new(&wide, FilterConfig::new(site())).unwrap();
        let p0 = f.plane_covariance();
        for k in 0..6 {
            let a = k as f64 * 2.1;
            let (cx, cy) = (0.3 + 0.12 * a.cos(), 0.1 + 0.12 * a.sin());
            let r = exact_triad(&truth(), cx, cy, 0.2, k as f64, 0.0);
            let rep = f.update(&r, None).unwrap();
            assert_eq!(rep.fused_count, 3, "{rep:?}");
        }
        let e = f.plane().as_vector() - truth().as_vector();
        assert!(e.amax() < 1e-7, "{e}"); // the wide prior's pull on the MAP
        assert!(f.curvature_per_m().iter().all(|k| k.abs() < 1e-6));
        for d in 0..3 {
            assert!(f.plane_covariance()[(d, d)] < 1e-3 * p0[(d, d)]);
        }
    }

    #[test]
    fn dropout_of_one_or_two_beams_still_reduces_covariance() {
        for missing in [vec![1usize], vec![0, 2]] {
            let mut f = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
            f.update(&exact_triad(&truth(), 0.3, 0.1, 0.2, 0.3, 0.0), None)
                .unwrap();
            let before = f.covariance();
            let mut r = exact_triad(&truth(), 0.25, 0.15, 0.2, 1.3, 0.0);
            for &i in &missing {
                r.ranges_m[i] = None;
            }
            let rep = f.update(&r, None).unwrap();
            assert_eq!(rep.fused_count, 3 - missing.len());
            for &i in &missing {
                assert_eq!(rep.beams[i], BeamOutcome::Dropout { sensor: i });
            }
            let after = f.covariance();
            assert!(after.trace() < before.trace());
            // No direction gets worse: before − after is positive semi-definite.
            let diff = before - after;
            assert!(diff.symmetric_eigenvalues().min() > -1e-14 * before.trace());
        }
    }

    #[test]
    fn gross_reading_is_gated_and_never_fused() {
        let mut f = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
        for k in 0..3 {
            f.update(
                &exact_triad(&truth(), 0.3, 0.1, 0.2, k as f64 * 2.0, 0.0),
                None,
            )
            .unwrap();
        }
        for (sensor, err) in [(0usize, 0.005), (2, 0.05), (1, -0.003)] {
            let mut r = exact_triad(&truth(), 0.28, 0.12, 0.2, 0.9, 0.0);
            // Reference: the same triad with the bad beam simply missing.
            let mut reference = f.clone();
            let mut without = r.clone();
            without.ranges_m[sensor] = None;
            reference.update(&without, None).unwrap();
            r.ranges_m[sensor] = Some(r.ranges_m[sensor].unwrap() + err);
            let mut f = f.clone();
            let rep = f.update(&r, None).unwrap();
            match rep.beams[sensor] {
                BeamOutcome::Gross {
                    reason:
                        GrossReason::Innovation {
                            chi2, threshold, ..
                        },
                    ..
                } => assert!(chi2 > threshold),
                other => panic!("gross beam {sensor} not rejected: {other:?}"),
            }
            assert_eq!(rep.fused_count, 2);
            assert!(rep.needs_new_configuration);
            // Nothing of the gross range reached the estimate.
            assert!((f.state() - reference.state()).amax() < 1e-12);
            assert!((f.covariance() - reference.covariance()).amax() < 1e-18);
        }
    }

    #[test]
    fn footprint_on_a_hole_is_rejected_a_priori() {
        let mut f = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
        let r = exact_triad(&truth(), 0.3, 0.1, 0.12, 0.0, 0.0);
        let fp = r.pose.beams[1].origin_in_base;
        let holes = HoleMap {
            centres_xy_in_base_m: vec![Point2::new(fp.x, fp.y)],
            radius_m: 0.009525,
            centre_sigma_m: 0.0003,
        };
        let rep = f.update(&r, Some(&holes)).unwrap();
        match rep.beams[1] {
            BeamOutcome::Gross {
                sensor: 1,
                reason: GrossReason::FootprintOnHole { overlap, limit },
            } => assert!(overlap > limit),
            other => panic!("{other:?}"),
        }
        assert!(rep.beams[0].is_fused() && rep.beams[2].is_fused());
    }

    #[test]
    fn full_prior_covariance_is_kept_and_bad_ones_refused() {
        let c = Matrix3::new(4e-4, 1e-6, -2e-6, 1e-6, 1e-3, 0.0, -2e-6, 0.0, 1e-3);
        let f = RangeFilter::with_plane_covariance(&truth(), &c, 0.1, FilterConfig::new(site()))
            .unwrap();
        assert_eq!(f.plane_covariance(), c);
        assert!((f.covariance()[(3, 3)] - 0.01).abs() < 1e-15);
        let mut bad = c;
        bad[(0, 1)] = 1.0;
        assert!(
            RangeFilter::with_plane_covariance(&truth(), &bad, 0.1, FilterConfig::new(site()))
                .is_err()
        );
    }

    /// Triads around the site whose sensors are moved by consider parameters `c` (3 of
    /// them: a lift of the whole triad, a tilt about base x through the base origin, and a
    /// beam-dependent sideways shift), read exactly from `truth()`.
    fn considered_triads(c: &[f64; 3]) -> Vec<TriadReading> {
        let n = truth().normal_in_base();
        (0..8)
            .map(|k| {
                let a = k as f64 * 2.3;
                let (cx, cy) = (0.3 + 0.1 * a.cos(), 0.1 + 0.1 * a.sin());
                let mut r = exact_triad(&truth(), cx, cy, 0.2, k as f64 * 0.7, 0.01);
                for (i, b) in r.pose.beams.iter_mut().enumerate() {
                    let w = Vector3::x();
                    let mut jo = Matrix3xX::zeros(3);
                    jo.set_column(0, &Vector3::z());
                    jo.set_column(1, &w.cross(&b.origin_in_base.coords));
                    jo.set_column(2, &Vector3::new(1.0, -0.5 * i as f64, 0.2));
                    let mut ju = Matrix3xX::zeros(3);
                    ju.set_column(1, &w.cross(&b.direction_in_base));
                    let c = nalgebra::Vector3::from_column_slice(c);
                    let o = b.origin_in_base + &jo * c;
                    let u = (b.direction_in_base + &ju * c).normalize();
                    let t = (truth().height_m * n.z - n.dot(&o.coords)) / n.dot(&u);
                    r.ranges_m[i] = Some(t);
                    b.consider_origin_jacobian = jo;
                    b.consider_direction_jacobian = ju;
                }
                r
            })
            .collect()
    }

    /// The filter run over `considered_triads(c)` from `prior`, with consider parameters.
    fn considered_run(prior: &RangePrior, sigmas: &[f64; 3], c: [f64; 3]) -> RangeFilter {
        let mut f = RangeFilter::new(prior, FilterConfig::new(site()))
            .unwrap()
            .with_consider_parameters(sigmas)
            .unwrap();
        for r in considered_triads(&c) {
            let rep = f.update(&r, None).unwrap();
            assert_eq!(rep.fused_count, 3, "{rep:?}");
        }
        f
    }

    /// Largest difference between `S`'s columns and central differences of the whole run,
    /// relative to each column's largest entry.
    fn sensitivity_error(prior: &RangePrior, sigmas: &[f64; 3]) -> f64 {
        let s = considered_run(prior, sigmas, [0.0; 3])
            .consider_sensitivity()
            .clone();
        assert_eq!(s.ncols(), 3);
        (0..3)
            .map(|k| {
                let eps = sigmas[k];
                let (mut cp, mut cm) = ([0.0; 3], [0.0; 3]);
                cp[k] = eps;
                cm[k] = -eps;
                let fd = (considered_run(prior, sigmas, cp).state()
                    - considered_run(prior, sigmas, cm).state())
                    / (2.0 * eps);
                let col = s.column(k).into_owned();
                (fd - col).amax() / col.amax()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn consider_sensitivity_matches_finite_differences() {
        let sigmas = [3e-4, 2e-4, 5e-4];
        // Linearisation points that do not move (the prior at the truth): S is the run's
        // derivative to the finite differences' own accuracy.
        let mut near = prior();
        near.plane = truth();
        let e = sensitivity_error(&near, &sigmas);
        assert!(e < 1e-4, "{e}");
        // From a prior 14 mm and 2° off, the first update's long step in directions one triad
        // does not fix moves with `c` through the range's curvature in the state, which the
        // first-order recursion leaves out: ~1 % of S here (module docs).
        let e = sensitivity_error(&prior(), &sigmas);
        assert!(e < 0.03, "{e}");
    }

    #[test]
    fn consider_parameters_leave_the_estimate_alone() {
        // Without consider parameters: the same estimate and random covariance, no consider
        // part; with them, the consider covariance is S Σ_c Sᵀ.
        let sigmas = [3e-4, 2e-4, 5e-4];
        let with = considered_run(&prior(), &sigmas, [0.0; 3]);
        let mut plain = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
        for mut r in considered_triads(&[0.0; 3]) {
            for b in r.pose.beams.iter_mut() {
                b.consider_origin_jacobian = Matrix3xX::zeros(0);
                b.consider_direction_jacobian = Matrix3xX::zeros(0);
            }
            plain.update(&r, None).unwrap();
        }
        assert!((with.state() - plain.state()).amax() < 1e-12);
        assert!((with.covariance() - plain.covariance()).amax() < 1e-18);
        assert_eq!(plain.consider_covariance(), Mat6::zeros());
        let ss = with.consider_sensitivity();
        let expected: Mat6 = ss
            * DMatrix::from_diagonal(&DVector::from_iterator(3, sigmas.iter().map(|v| v * v)))
            * ss.transpose();
        assert!(expected.amax() > 0.0);
        assert!((with.consider_covariance() - expected).amax() < 1e-12 * expected.amax());
        assert_eq!(
            with.total_covariance(),
            with.covariance() + with.consider_covariance()
        );
    }

    #[test]
    fn consider_parameters_are_checked() {
        let f = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
        let e = f
            .clone()
            .with_consider_parameters(&[1e-4, f64::NAN])
            .unwrap_err();
        assert!(e.to_string().contains("consider sigma[1]"), "{e}");
        assert!(f.clone().with_consider_parameters(&[-1.0]).is_err());
        // A reading whose beams carry no consider Jacobians, for a filter that has two.
        let mut f = f.with_consider_parameters(&[1e-4, 1e-4]).unwrap();
        let before = f.clone();
        let r = exact_triad(&truth(), 0.3, 0.1, 0.2, 0.0, 0.0);
        assert!(matches!(
            f.update(&r, None),
            Err(RangeError::ConsiderMismatch {
                sensor: 0,
                expected: 2,
                origin_columns: 0,
                ..
            })
        ));
        assert!(f.predicted_covariance(&r.pose, None).is_err());
        assert_eq!(f, before);
    }

    #[test]
    fn bad_reading_leaves_filter_unchanged() {
        let mut f = RangeFilter::new(&prior(), FilterConfig::new(site())).unwrap();
        let before = f.clone();
        let mut r = exact_triad(&truth(), 0.3, 0.1, 0.2, 0.0, 0.0);
        r.ranges_m[0] = Some(f64::INFINITY);
        assert!(f.update(&r, None).is_err());
        r.ranges_m[0] = Some(0.9);
        assert!(matches!(
            f.update(&r, None),
            Err(RangeError::RangeOutOfLimits { sensor: 0, .. })
        ));
        assert_eq!(f, before);
        let mut p = prior();
        p.height_sigma_m = f64::NAN;
        let e = RangeFilter::new(&p, FilterConfig::new(site())).unwrap_err();
        assert!(e.to_string().contains("prior.height_sigma_m"), "{e}");
    }
}
