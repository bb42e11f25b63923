//! Hand–eye calibration: the camera rides on the plate; from calibrations at several known
//! arm poses, the `flange_from_camera` transform vision uses, and its uncertainty.
//!
//! Formulation (the fixed-target one, "AX = YB"): the target is fixed in the base, so for
//! every pose i, `camera_from_world_i = camera_from_flange · flange_from_base_i ·
//! base_from_world`. Both unknowns `camera_from_flange` (= `flange_from_camera⁻¹`) and
//! `base_from_world` are found by Gauss–Newton on the calibrations' measured poses, each
//! weighted by its covariance, starting from Park & Martin's (1994) closed form of the
//! relative-motion equation `A·X = X·B` (A = flange_i_from_flange_j, B = camera_i_from_camera_j).
//!
//! Units: metres and radians (SI, as kinematics). The measured pose is compared in the
//! calibration's own parametrisation: rotation residual `δ = log(R̂·R_measᵀ)` (a left rotation
//! vector in camera axes, rad) and translation residual `T̂ − T_meas` (m); covariances are of
//! `(δ, T)` in that order, e.g. from `TsaiCalibration::pose_covariance_m`. The arm poses are
//! taken as exact (their error shows up as χ²/dof > 1, which then inflates the covariance).

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix6, SMatrix, Translation3, UnitQuaternion, Vector3,
    Vector6,
};

use super::linear::nearest_rotation;
use super::{CalibrationError, TsaiCalibration};

/// One arm pose and the camera pose measured there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEyeObservation {
    /// Arm pose from kinematics (translation in m), taken as exact.
    pub base_from_flange: Isometry3<f64>,
    /// Measured `camera_from_world` (world = the calibration target; translation in m).
    pub camera_from_world: Isometry3<f64>,
    /// Covariance of the measured pose: `(δ rotation rad, T m)`, 6×6, positive definite.
    pub camera_pose_covariance: Matrix6<f64>,
}

impl HandEyeObservation {
    /// The observation made of an arm pose and a calibration done there (its pose and pose
    /// covariance converted to metres); `None` when the calibration has no covariance.
    pub fn from_calibration(
        base_from_flange: Isometry3<f64>,
        calibration: &TsaiCalibration,
    ) -> Option<Self> {
        Some(Self {
            base_from_flange,
            camera_from_world: calibration.camera_from_world_m(),
            camera_pose_covariance: calibration.pose_covariance_m()?,
        })
    }
}

/// The hand–eye result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEyeCalibration {
    /// The camera's pose on the flange (translation in m).
    pub flange_from_camera: Isometry3<f64>,
    /// The target's pose in the base (translation in m).
    pub base_from_world: Isometry3<f64>,
    /// Covariance of `flange_from_camera` as `(left rotation increment in flange axes rad,
    /// translation m)`, inflated by χ²/dof when that exceeds 1.
    pub flange_from_camera_covariance: Matrix6<f64>,
    /// Covariance of `base_from_world`, same convention (base axes).
    pub base_from_world_covariance: Matrix6<f64>,
    /// Weighted sum of squared residuals over its degrees of freedom (≈ 1 when the
    /// calibrations' covariances explain the scatter).
    pub chi2_per_dof: f64,
    /// RMS rotation residual, rad.
    pub rms_rotation_rad: f64,
    /// RMS translation residual, m.
    pub rms_translation_m: f64,
    /// Gauss–Newton iterations.
    pub iterations: usize,
}

/// Minimum number of poses (two relative motions about non-parallel axes).
const MIN_POSES: usize = 3;

/// Inverse of the left Jacobian of SO(3): `d log(exp(ε)·exp(θ))/dε` at ε = 0.
fn left_jacobian_inverse(theta: &Vector3<f64>) -> Matrix3<f64> {
    let a = theta.norm();
    let k = theta.cross_matrix();
    let coeff = if a < 1e-6 {
        1.0 / 12.0 + a * a / 720.0
    } else {
        1.0 / (a * a) - (1.0 + a.cos()) / (2.0 * a * a.sin())
    };
    Matrix3::identity() - 0.5 * k + coeff * k * k
}

/// Residual `(δ, ΔT)` of one observation and its 6×12 Jacobian in `(φ, ρ)` of
/// `camera_from_flange` and `(ψ, τ)` of `base_from_world` (left rotation increments).
fn residual_and_jacobian(
    camera_from_flange: &Isometry3<f64>,
    base_from_world: &Isometry3<f64>,
    obs: &HandEyeObservation,
) -> (Vector6<f64>, SMatrix<f64, 6, 12>) {
    let flange_from_base = obs.base_from_flange.inverse();
    let rc = camera_from_flange.rotation.to_rotation_matrix();
    let rm = flange_from_base.rotation.to_rotation_matrix();
    let a = (rc * rm).into_inner();
    let predicted = camera_from_flange * flange_from_base * base_from_world;
    let r_err = predicted.rotation * obs.camera_from_world.rotation.inverse();
    let delta = r_err.scaled_axis();
    let dt = predicted.translation.vector - obs.camera_from_world.translation.vector;
    let jl = left_jacobian_inverse(&delta);
    let q = predicted.translation.vector - camera_from_flange.translation.vector;
    let mut j = SMatrix::<f64, 6, 12>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jl);
    j.fixed_view_mut::<3, 3>(0, 6).copy_from(&(jl * a));
    j.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-q.cross_matrix()));
    j.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(3, 9).copy_from(&a);
    let mut r = Vector6::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&delta);
    r.fixed_rows_mut::<3>(3).copy_from(&dt);
    (r, j)
}

/// Applies a left increment `(rotation vector, translation)` to an isometry.
fn stepped(iso: &Isometry3<f64>, rot: Vector3<f64>, trans: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(iso.translation.vector + trans),
        UnitQuaternion::from_scaled_axis(rot) * iso.rotation,
    )
}

/// Park & Martin's closed form for `A·X = X·B` over all pose pairs: the rotation by
/// orthogonal Procrustes on the motions' rotation vectors (`log R_A = R_X·log R_B`), then the
/// translation by least squares on `(R_A − I)·t_X = R_X·t_B − t_A`. Returns
/// `flange_from_camera`.
fn park_martin(obs: &[HandEyeObservation]) -> Result<Isometry3<f64>, CalibrationError> {
    let mut m = Matrix3::zeros();
    let mut pairs = Vec::new();
    for i in 0..obs.len() {
        for j in i + 1..obs.len() {
            let a = obs[i].base_from_flange.inverse() * obs[j].base_from_flange;
            let b = obs[i].camera_from_world * obs[j].camera_from_world.inverse();
            let alpha = a.rotation.scaled_axis();
            let beta = b.rotation.scaled_axis();
            m += alpha * beta.transpose();
            pairs.push((a, b));
        }
    }
    let sv = m.singular_values();
    let mut s = [sv[0], sv[1], sv[2]];
    s.sort_by(|x, y| y.total_cmp(x));
    let ratio = if s[0] > 0.0 { s[1] / s[0] } else { 0.0 };
    if ratio.is_nan() || ratio <= 1e-4 {
        return Err(CalibrationError::HandEyeDegenerate {
            reason: "the arm motions rotate about parallel axes (or not at all)",
            value: ratio,
        });
    }
    let r_x = nearest_rotation(&m).ok_or(CalibrationError::HandEyeDegenerate {
        reason: "no rotation fits the motions",
        value: ratio,
    })?;
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (a, b) in &pairs {
        let ra = a.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        let rhs = r_x * b.translation.vector - a.translation.vector;
        ata += ra.transpose() * ra;
        atb += ra.transpose() * rhs;
    }
    let t_x = ata
        .try_inverse()
        .ok_or(CalibrationError::HandEyeDegenerate {
            reason: "the arm motions do not determine the camera's position on the flange",
            value: ata.determinant(),
        })?
        * atb;
    Ok(Isometry3::from_parts(
        Translation3::from(t_x),
        UnitQuaternion::from_rotation_matrix(&r_x),
    ))
}

fn check_isometry(iso: &Isometry3<f64>, field: String) -> Result<(), CalibrationError> {
    for v in iso
        .translation
        .vector
        .iter()
        .chain(iso.rotation.coords.iter())
    {
        if !v.is_finite() {
            return Err(CalibrationError::NonFinite { field, value: *v });
        }
    }
    Ok(())
}

/// Whitening matrix `L⁻¹` of a covariance `L·Lᵀ`; `None` unless positive definite.
fn whitener(cov: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let l = cov.cholesky()?.l();
    l.try_inverse()
}

/// Where one Gauss–Newton refinement ended.
struct Refined {
    camera_from_flange: Isometry3<f64>,
    base_from_world: Isometry3<f64>,
    /// Whitened Jacobian at the end.
    j: DMatrix<f64>,
    cost: f64,
    iterations: usize,
}

/// Gauss–Newton with step halving on the whitened residuals, from the mount `x0`
/// (`flange_from_camera`) and the target pose it implies through the first view.
fn refine(
    observations: &[HandEyeObservation],
    whiteners: &[Matrix6<f64>],
    x0: &Isometry3<f64>,
) -> Refined {
    let mut camera_from_flange = x0.inverse();
    let first = &observations[0];
    let mut base_from_world = first.base_from_flange * x0 * first.camera_from_world;
    let n = observations.len();
    let build = |c: &Isometry3<f64>, y: &Isometry3<f64>| {
        let mut r = DVector::zeros(6 * n);
        let mut j = DMatrix::zeros(6 * n, 12);
        for (i, (o, w)) in observations.iter().zip(whiteners).enumerate() {
            let (ri, ji) = residual_and_jacobian(c, y, o);
            r.rows_mut(6 * i, 6).copy_from(&(w * ri));
            j.view_mut((6 * i, 0), (6, 12)).copy_from(&(w * ji));
        }
        (r, j)
    };
    let (mut r, mut j) = build(&camera_from_flange, &base_from_world);
    let mut cost = r.norm_squared();
    let mut iterations = 0;
    for it in 1..=100 {
        iterations = it;
        let jtj = j.transpose() * &j;
        let g = j.transpose() * &r;
        // A singular normal matrix ends the refinement here; the caller's check at the
        // solution reports it.
        let Some(ch) = jtj.clone().cholesky() else {
            break;
        };
        let step = -ch.solve(&g);
        let mut scale = 1.0;
        let mut improved = false;
        for _ in 0..30 {
            let s = &step * scale;
            let c = stepped(
                &camera_from_flange,
                Vector3::new(s[0], s[1], s[2]),
                Vector3::new(s[3], s[4], s[5]),
            );
            let y = stepped(
                &base_from_world,
                Vector3::new(s[6], s[7], s[8]),
                Vector3::new(s[9], s[10], s[11]),
            );
            let (nr, nj) = build(&c, &y);
            let ncost = nr.norm_squared();
            if ncost <= cost {
                camera_from_flange = c;
                base_from_world = y;
                r = nr;
                j = nj;
                improved = ncost < cost;
                cost = ncost;
                break;
            }
            scale *= 0.5;
        }
        // The step's size in units of the measurement noise (whitened residual space).
        let moved = (&j * &step).norm() * scale;
        if !improved || moved <= 1e-10 * (1.0 + cost.sqrt()) {
            break;
        }
    }
    Refined {
        camera_from_flange,
        base_from_world,
        j,
        cost,
        iterations,
    }
}

/// Solves the hand–eye problem (module doc): Park–Martin start, then Gauss–Newton on the
/// covariance-weighted pose residuals. Needs ≥ 3 poses whose relative rotations are about
/// non-parallel axes; refuses non-finite input and covariances that are not positive
/// definite.
pub fn solve_hand_eye(
    observations: &[HandEyeObservation],
) -> Result<HandEyeCalibration, CalibrationError> {
    solve_hand_eye_near(observations, None)
}

/// [`solve_hand_eye`], refined also from `guess` (e.g. the nominal mount), keeping the start
/// that ends at the lower cost. Park–Martin's closed form weighs every motion alike, whatever
/// its covariance; the second start guards against a poor closed form (in the docking trials
/// both starts have so far ended at the same minimum). With a guess, a degenerate closed form
/// is not an error by itself (the guess is refined alone, and a singular problem is still
/// refused at the solution).
pub fn solve_hand_eye_near(
    observations: &[HandEyeObservation],
    guess: Option<&Isometry3<f64>>,
) -> Result<HandEyeCalibration, CalibrationError> {
    if observations.len() < MIN_POSES {
        return Err(CalibrationError::HandEyeTooFewPoses {
            count: observations.len(),
            required: MIN_POSES,
        });
    }
    let mut whiteners = Vec::with_capacity(observations.len());
    for (i, o) in observations.iter().enumerate() {
        check_isometry(
            &o.base_from_flange,
            format!("observations[{i}].base_from_flange"),
        )?;
        check_isometry(
            &o.camera_from_world,
            format!("observations[{i}].camera_from_world"),
        )?;
        if let Some(v) = o.camera_pose_covariance.iter().find(|v| !v.is_finite()) {
            return Err(CalibrationError::NonFinite {
                field: format!("observations[{i}].camera_pose_covariance"),
                value: *v,
            });
        }
        whiteners.push(whitener(&o.camera_pose_covariance).ok_or(
            CalibrationError::InvalidInput {
                field: format!("observations[{i}].camera_pose_covariance"),
                value: o.camera_pose_covariance.determinant(),
                reason: "must be positive definite",
            },
        )?);
    }
    let mut starts = Vec::new();
    match (park_martin(observations), guess) {
        (Ok(x), _) => starts.push(x),
        (Err(e), None) => return Err(e),
        (Err(_), Some(_)) => {}
    }
    if let Some(g) = guess {
        check_isometry(g, "guess".into())?;
        starts.push(*g);
    }
    let mut best: Option<Refined> = None;
    for x0 in starts {
        let r = refine(observations, &whiteners, &x0);
        if best.as_ref().is_none_or(|b| r.cost < b.cost) {
            best = Some(r);
        }
    }
    let Some(Refined {
        camera_from_flange,
        base_from_world,
        j,
        cost,
        iterations,
    }) = best
    else {
        return Err(CalibrationError::HandEyeTooFewPoses {
            count: observations.len(),
            required: MIN_POSES,
        });
    };
    let n = observations.len();
    let dof = 6 * n - 12;
    let chi2_per_dof = if dof > 0 { cost / dof as f64 } else { f64::NAN };
    let jtj = j.transpose() * &j;
    let inv =
        jtj.clone()
            .cholesky()
            .map(|c| c.inverse())
            .ok_or(CalibrationError::HandEyeDegenerate {
                reason: "singular normal matrix at the solution",
                value: jtj.determinant(),
            })?;
    let inflate = if chi2_per_dof.is_finite() {
        chi2_per_dof.max(1.0)
    } else {
        1.0
    };
    let cov_c = Matrix6::from_fn(|a, b| inv[(a, b)] * inflate);
    let cov_y = Matrix6::from_fn(|a, b| inv[(a + 6, b + 6)] * inflate);
    // flange_from_camera = camera_from_flange⁻¹: φ_X = −R_Cᵀφ, ρ_X = −R_Cᵀ[t_C]×φ − R_Cᵀρ.
    let rct = camera_from_flange
        .rotation
        .to_rotation_matrix()
        .into_inner()
        .transpose();
    let tc = camera_from_flange.translation.vector;
    let mut g = Matrix6::zeros();
    g.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rct));
    g.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(-rct * tc.cross_matrix()));
    g.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-rct));
    let cov_x = g * cov_c * g.transpose();

    let (mut rot_sq, mut trans_sq) = (0.0, 0.0);
    for o in observations {
        let (ri, _) = residual_and_jacobian(&camera_from_flange, &base_from_world, o);
        rot_sq += ri.fixed_rows::<3>(0).norm_squared();
        trans_sq += ri.fixed_rows::<3>(3).norm_squared();
    }
    Ok(HandEyeCalibration {
        flange_from_camera: camera_from_flange.inverse(),
        base_from_world,
        flange_from_camera_covariance: cov_x,
        base_from_world_covariance: cov_y,
        chi2_per_dof,
        rms_rotation_rad: (rot_sq / n as f64).sqrt(),
        rms_translation_m: (trans_sq / n as f64).sqrt(),
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::calibration::test_support::{gaussian, pose_error, random_iso};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Noise-free observations given a nominal weight (their own covariance is zero).
    fn unit_weights(obs: Vec<HandEyeObservation>) -> Vec<HandEyeObservation> {
        obs.into_iter()
            .map(|mut o| {
                o.camera_pose_covariance =
                    Matrix6::from_diagonal(&Vector6::new(1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8));
                o
            })
            .collect()
    }

    /// Synthetic rig: camera on the flange, target in the base, arm poses within ±30°.
    fn rig(
        rng: &mut ChaCha8Rng,
        poses: usize,
        sigma_rot: f64,
        sigma_t: f64,
    ) -> (Isometry3<f64>, Isometry3<f64>, Vec<HandEyeObservation>) {
        let flange_from_camera = random_iso(rng, 0.5, 0.1);
        let base_from_world = Isometry3::translation(0.8, 0.1, 0.4) * random_iso(rng, 3.0, 0.05);
        let cov = Matrix6::from_diagonal(&Vector6::new(
            sigma_rot * sigma_rot,
            sigma_rot * sigma_rot,
            sigma_rot * sigma_rot,
            sigma_t * sigma_t,
            sigma_t * sigma_t,
            sigma_t * sigma_t,
        ));
        let obs = (0..poses)
            .map(|_| {
                let base_from_flange =
                    Isometry3::translation(0.6, 0.0, 0.5) * random_iso(rng, 0.5, 0.1);
                let truth =
                    flange_from_camera.inverse() * base_from_flange.inverse() * base_from_world;
                let noise_rot =
                    Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * sigma_rot;
                let noise_t = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * sigma_t;
                HandEyeObservation {
                    base_from_flange,
                    camera_from_world: stepped(&truth, noise_rot, noise_t),
                    camera_pose_covariance: cov,
                }
            })
            .collect();
        (flange_from_camera, base_from_world, obs)
    }

    #[test]
    fn recovers_exact_transform_from_noise_free_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (truth, world, obs) = rig(&mut rng, 6, 0.0, 0.0);
        // Zero noise: give the weights a nominal scale.
        let obs = unit_weights(obs);
        let he = solve_hand_eye(&obs).unwrap();
        let e = pose_error(&he.flange_from_camera, &truth);
        assert!(e.fixed_rows::<3>(0).norm() < 1e-10, "rotation error {e}");
        assert!(e.fixed_rows::<3>(3).norm() < 1e-10, "translation error {e}");
        assert!(pose_error(&he.base_from_world, &world).norm() < 1e-9);
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (truth, world, obs) = rig(&mut rng, 3, 0.02, 0.002);
        let c = truth.inverse() * random_iso(&mut rng, 0.05, 0.01);
        let y = world * random_iso(&mut rng, 0.05, 0.01);
        for o in &obs {
            let (_, j) = residual_and_jacobian(&c, &y, o);
            let h = 1e-6;
            for k in 0..12 {
                let mut e = [0.0; 12];
                let eval = |e: &[f64; 12]| {
                    let c2 = stepped(
                        &c,
                        Vector3::new(e[0], e[1], e[2]),
                        Vector3::new(e[3], e[4], e[5]),
                    );
                    let y2 = stepped(
                        &y,
                        Vector3::new(e[6], e[7], e[8]),
                        Vector3::new(e[9], e[10], e[11]),
                    );
                    residual_and_jacobian(&c2, &y2, o).0
                };
                e[k] = h;
                let plus = eval(&e);
                e[k] = -h;
                let minus = eval(&e);
                let fd = (plus - minus) / (2.0 * h);
                for row in 0..6 {
                    assert!(
                        (fd[row] - j[(row, k)]).abs() < 1e-7,
                        "row {row} col {k}: fd {} analytic {}",
                        fd[row],
                        j[(row, k)]
                    );
                }
            }
        }
    }

    /// Seeded Monte Carlo: the error of `flange_from_camera` against its reported covariance
    /// (normalised estimation error squared, mean ≈ 6 for a consistent estimator).
    #[test]
    fn covariance_is_consistent_with_monte_carlo_scatter() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let trials = 60;
        let mut nees = 0.0;
        for _ in 0..trials {
            let (truth, _, obs) = rig(&mut rng, 8, 1e-3, 2e-4);
            let he = solve_hand_eye(&obs).unwrap();
            let e = pose_error(&he.flange_from_camera, &truth);
            let info = he.flange_from_camera_covariance.try_inverse().unwrap();
            nees += (e.transpose() * info * e)[(0, 0)];
        }
        let mean = nees / trials as f64;
        // χ²/dof inflation only ever widens the covariance, so the mean NEES sits at or below 6.
        assert!((3.0..8.0).contains(&mean), "mean NEES {mean}");
    }

    /// A guess near the mount is refined as well as the closed form's start: both reach the
    /// truth on noise-free poses; motions about one axis stay refused with a guess (singular
    /// at the solution, not a made-up mount); a non-finite guess is refused.
    #[test]
    fn a_guess_near_the_mount_is_refined_too() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let (x, _, obs) = rig(&mut rng, 12, 0.0, 0.0);
        let obs = unit_weights(obs);
        let near = stepped(
            &x,
            Vector3::new(0.004, -0.003, 0.002),
            Vector3::new(0.8e-3, -0.5e-3, 1e-3),
        );
        let from_both = solve_hand_eye_near(&obs, Some(&near)).unwrap();
        let closed = solve_hand_eye(&obs).unwrap();
        for he in [&from_both, &closed] {
            let d = x.inverse() * he.flange_from_camera;
            assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
        }
        let axis = Vector3::new(0.0, 0.0, 1.0);
        let parallel: Vec<HandEyeObservation> = (0..5)
            .map(|i| {
                let base_from_flange = Isometry3::translation(0.6, 0.0, 0.5)
                    * Isometry3::rotation(axis * 0.1 * i as f64);
                HandEyeObservation {
                    base_from_flange,
                    camera_from_world: x.inverse() * base_from_flange.inverse(),
                    camera_pose_covariance: Matrix6::identity() * 1e-8,
                }
            })
            .collect();
        assert!(solve_hand_eye(&parallel).is_err());
        assert!(matches!(
            solve_hand_eye_near(&parallel, Some(&near)),
            Err(CalibrationError::HandEyeDegenerate { .. })
        ));
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
        assert!(matches!(
            solve_hand_eye_near(&obs, Some(&nan)),
            Err(CalibrationError::NonFinite { .. })
        ));
    }

    #[test]
    fn refuses_too_few_or_parallel_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (_, _, obs) = rig(&mut rng, 2, 1e-3, 1e-4);
        assert!(matches!(
            solve_hand_eye(&obs),
            Err(CalibrationError::HandEyeTooFewPoses {
                count: 2,
                required: 3
            })
        ));
        // All arm poses rotated about one axis only.
        let (truth, world, mut obs) = rig(&mut rng, 4, 1e-3, 1e-4);
        for (i, o) in obs.iter_mut().enumerate() {
            o.base_from_flange = Isometry3::from_parts(
                Translation3::new(0.6, 0.01 * i as f64, 0.5),
                UnitQuaternion::from_scaled_axis(Vector3::z() * (0.2 * i as f64)),
            );
            o.camera_from_world = truth.inverse() * o.base_from_flange.inverse() * world;
        }
        assert!(matches!(
            solve_hand_eye(&obs),
            Err(CalibrationError::HandEyeDegenerate { .. })
        ));
    }
}
