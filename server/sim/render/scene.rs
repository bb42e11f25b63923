//! The true scene the simulated camera looks at: the tubesheet face (possibly bowed), its holes
//! (frayed rims, open / plugged / sleeved), surface materials and the lamp's uneven lighting.
//!
//! Frame: `tubesheet` — origin on the face at hole row 1 column 1, z along the face normal
//! pointing into the tubes (away from the camera), so the camera sits at z < 0 and looks
//! towards +z. Units: metres and radians; lighting in grey levels of an 8-bit image.

use std::cmp::Ordering;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RenderError;

/// A spherical bow of the face.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bow {
    /// Where the sphere's axis meets the face, tubesheet x, y (m).
    pub center_xy_m: [f64; 2],
    /// Signed sphere radius (m). Positive: the face bulges toward the camera (its points move
    /// to larger z, away from the camera, with distance from the bow centre); negative: the
    /// face is dished away from the camera.
    pub radius_m: f64,
}

/// The true tubesheet face: `z = sag(x, y)` in the tubesheet frame, with `sag(0, 0) = 0` so the
/// frame origin stays on the face.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct TrueFace {
    /// The bow, or `None` for a flat face.
    pub bow: Option<Bow>,
}

/// Sag of a spherical cap of signed radius `r` at distance² `rho2` from its axis:
/// `sign(r)·(|r| − √(r² − ρ²))`, written as `ρ²/(|r| + √(r² − ρ²))` to keep precision for
/// `ρ ≪ |r|`. `None` where the sphere does not reach (`ρ ≥ |r|`).
fn cap_sag(radius_m: f64, rho2: f64) -> Option<(f64, f64)> {
    let r = radius_m.abs();
    let w2 = r * r - rho2;
    if w2 <= (1e-6 * r) * (1e-6 * r) {
        return None;
    }
    let w = w2.sqrt();
    Some((radius_m.signum() * rho2 / (r + w), w))
}

impl TrueFace {
    /// A flat face.
    pub fn flat() -> Self {
        Self { bow: None }
    }

    /// A face bowed so that its normal turns by `slope_rad` at `at_distance_m` from the bow
    /// centre (the report's mock-up bowed "about 2 degrees", section 9): sphere radius
    /// `at_distance_m / sin(slope_rad)`, bulging toward the camera for positive slope.
    pub fn bowed(
        center_xy_m: [f64; 2],
        slope_rad: f64,
        at_distance_m: f64,
    ) -> Result<Self, RenderError> {
        if !(slope_rad.is_finite() && slope_rad != 0.0 && slope_rad.abs() < 1.0) {
            return Err(RenderError::BadFace {
                field: "slope_rad",
                value: slope_rad,
            });
        }
        if !(at_distance_m.is_finite() && at_distance_m > 0.0) {
            return Err(RenderError::BadFace {
                field: "at_distance_m",
                value: at_distance_m,
            });
        }
        let face = Self {
            bow: Some(Bow {
                center_xy_m,
                radius_m: at_distance_m / slope_rad.sin(),
            }),
        };
        face.validate()?;
        Ok(face)
    }

    /// Checks the parameters are finite and the bow radius non-zero and large enough to
    /// contain the frame origin.
    pub fn validate(&self) -> Result<(), RenderError> {
        if let Some(b) = self.bow {
            for (field, value) in [
                ("bow.center_xy_m[0]", b.center_xy_m[0]),
                ("bow.center_xy_m[1]", b.center_xy_m[1]),
                ("bow.radius_m", b.radius_m),
            ] {
                if !value.is_finite() {
                    return Err(RenderError::BadFace { field, value });
                }
            }
            let c2 = b.center_xy_m[0].powi(2) + b.center_xy_m[1].powi(2);
            if b.radius_m.abs() < 0.01 || cap_sag(b.radius_m, c2).is_none() {
                return Err(RenderError::BadFace {
                    field: "bow.radius_m",
                    value: b.radius_m,
                });
            }
        }
        Ok(())
    }

    /// Face height `z` (m, tubesheet frame) and its gradient `(∂z/∂x, ∂z/∂y)` at `(x, y)`, plus
    /// the largest principal curvature (1/m) there, used to bound Newton's error. `None`
    /// outside the bow sphere's reach.
    pub fn sag_and_gradient(&self, x: f64, y: f64) -> Option<(f64, [f64; 2], f64)> {
        self.prepare().eval(x, y)
    }

    /// The face with its constants precomputed, for evaluating the sag many times.
    pub(super) fn prepare(&self) -> PreparedFace {
        match self.bow {
            None => PreparedFace::Flat,
            Some(b) => {
                let c2 = b.center_xy_m[0].powi(2) + b.center_xy_m[1].powi(2);
                PreparedFace::Sphere {
                    center_xy_m: b.center_xy_m,
                    radius_abs_m: b.radius_m.abs(),
                    radius2_m2: b.radius_m * b.radius_m,
                    sign: b.radius_m.signum(),
                    // Validated faces reach the origin; an unvalidated one gets no offset.
                    sag_at_origin_m: cap_sag(b.radius_m, c2).map_or(0.0, |(s, _)| s),
                }
            }
        }
    }

    /// Face height `z` (m) at `(x, y)`; `None` outside the bow sphere's reach.
    pub fn sag(&self, x: f64, y: f64) -> Option<f64> {
        self.sag_and_gradient(x, y).map(|(z, _, _)| z)
    }
}

/// A face with its constants precomputed (see `TrueFace::sag_and_gradient`).
#[derive(Debug, Clone, Copy)]
pub(super) enum PreparedFace {
    Flat,
    Sphere {
        center_xy_m: [f64; 2],
        radius_abs_m: f64,
        radius2_m2: f64,
        sign: f64,
        sag_at_origin_m: f64,
    },
}

impl PreparedFace {
    /// `(z, gradient, largest curvature)` at `(x, y)`, as `TrueFace::sag_and_gradient`.
    #[inline]
    pub(super) fn eval(&self, x: f64, y: f64) -> Option<(f64, [f64; 2], f64)> {
        match *self {
            PreparedFace::Flat => Some((0.0, [0.0, 0.0], 0.0)),
            PreparedFace::Sphere {
                center_xy_m,
                radius_abs_m,
                radius2_m2,
                sign,
                sag_at_origin_m,
            } => {
                let (ex, ey) = (x - center_xy_m[0], y - center_xy_m[1]);
                let rho2 = ex * ex + ey * ey;
                let w2 = radius2_m2 - rho2;
                if w2.partial_cmp(&(1e-12 * radius2_m2)) != Some(Ordering::Greater) {
                    return None;
                }
                let w = w2.sqrt();
                let inv_w = 1.0 / w;
                // |r| − w loses only ~1e-16·|r| (femtometres) to cancellation: no division.
                let z = sign * (radius_abs_m - w) - sag_at_origin_m;
                let gs = sign * inv_w;
                Some((z, [gs * ex, gs * ey], radius2_m2 * inv_w * inv_w * inv_w))
            }
        }
    }

    pub(super) fn is_flat(&self) -> bool {
        matches!(self, PreparedFace::Flat)
    }
}

/// What a hole holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoleStatus {
    /// An open tube: dark.
    Open,
    /// A plug: a mid-grey disc inside a thin dark ring.
    Plugged,
    /// A sleeve: a bright annulus (the sleeve wall) with a smaller dark centre.
    Sleeved,
}

/// One harmonic of the rim radius: `amplitude_m · cos(order·θ + phase_rad)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RimHarmonic {
    /// Order (≥ 3: orders 0–2 would change the mean radius, shift the centre or make an
    /// ellipse).
    pub order: u32,
    /// Amplitude (m).
    pub amplitude_m: f64,
    /// Phase (rad).
    pub phase_rad: f64,
}

/// A narrow splinter notch: a triangular bump of the rim radius centred at `angle_rad`,
/// `depth_m` at its apex (positive: a chip missing from the plate, the hole bites outward;
/// negative: a splinter sticking into the hole), zero beyond `half_width_rad`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RimNotch {
    /// Angle of the apex (rad, from tubesheet +x toward +y).
    pub angle_rad: f64,
    /// Half width (rad).
    pub half_width_rad: f64,
    /// Radial depth at the apex (m).
    pub depth_m: f64,
}

/// The frayed rim of a hole: harmonics plus notches on top of the drilled radius. The rim
/// table built from it adjusts its first angular harmonic so the region inside the rim keeps
/// its centroid at the drilled centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Fray {
    /// Harmonics of order ≥ 3.
    pub harmonics: Vec<RimHarmonic>,
    /// Splinter notches.
    pub notches: Vec<RimNotch>,
}

impl Fray {
    /// A perfectly round rim.
    pub fn none() -> Self {
        Self::default()
    }

    /// A frayed rim drawn from `seed`: three harmonics of distinct orders in 3..=9 whose
    /// amplitudes sum to a total drawn in [0.1, 0.3] mm, and 0–3 notches (depth 0.15–0.5 mm,
    /// three in four outward; half width 0.015–0.04 rad).
    pub fn random(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let total_m = rng.random_range(0.1e-3..0.3e-3);
        let mut orders: Vec<u32> = Vec::with_capacity(3);
        while orders.len() < 3 {
            let k = rng.random_range(3u32..=9);
            if !orders.contains(&k) {
                orders.push(k);
            }
        }
        let weights: Vec<f64> = (0..3).map(|_| rng.random_range(0.2..1.0)).collect();
        let wsum: f64 = weights.iter().sum();
        let harmonics = orders
            .iter()
            .zip(&weights)
            .map(|(&order, &w)| RimHarmonic {
                order,
                amplitude_m: total_m * w / wsum,
                phase_rad: rng.random_range(0.0..std::f64::consts::TAU),
            })
            .collect();
        let n_notches = rng.random_range(0usize..=3);
        let notches = (0..n_notches)
            .map(|_| {
                let depth = rng.random_range(0.15e-3..0.5e-3);
                let outward = rng.random::<f64>() < 0.75;
                RimNotch {
                    angle_rad: rng.random_range(0.0..std::f64::consts::TAU),
                    half_width_rad: rng.random_range(0.015..0.04),
                    depth_m: if outward { depth } else { -depth },
                }
            })
            .collect();
        Self { harmonics, notches }
    }

    /// Largest possible |radius deviation| (m): sum of |amplitudes| and |depths|.
    pub fn max_deviation_m(&self) -> f64 {
        self.harmonics
            .iter()
            .map(|h| h.amplitude_m.abs())
            .sum::<f64>()
            + self.notches.iter().map(|n| n.depth_m.abs()).sum::<f64>()
    }

    /// Raw radius deviation (m) at angle `theta_rad`, before the first harmonic is removed.
    pub fn deviation_m(&self, theta_rad: f64) -> f64 {
        let mut d = 0.0;
        for h in &self.harmonics {
            d += h.amplitude_m * (f64::from(h.order) * theta_rad + h.phase_rad).cos();
        }
        for n in &self.notches {
            let mut a = (theta_rad - n.angle_rad).rem_euclid(std::f64::consts::TAU);
            if a > std::f64::consts::PI {
                a -= std::f64::consts::TAU;
            }
            let u = a.abs() / n.half_width_rad;
            if u < 1.0 {
                d += n.depth_m * (1.0 - u);
            }
        }
        d
    }
}

/// One true hole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueHole {
    /// Row (1-based, as the report's grid).
    pub row: u32,
    /// Column (1-based).
    pub col: u32,
    /// Drilled centre, tubesheet x, y (m); the true 3-D centre is on the face above it.
    pub center_xy_m: [f64; 2],
    /// Drilled radius (m).
    pub radius_m: f64,
    /// What the hole holds.
    pub status: HoleStatus,
    /// Rim fray.
    pub fray: Fray,
}

impl TrueHole {
    /// Checks the hole's numbers: centre finite and within 1 km of the origin, radius in
    /// (0, 1] m, harmonics of order ≥ 3, notch half widths in (0, 1) rad, fray no larger than
    /// a quarter of the radius.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |field: &'static str, value: f64| RenderError::BadHole {
            row: self.row,
            col: self.col,
            field,
            value,
        };
        for (field, value) in [
            ("center_xy_m[0]", self.center_xy_m[0]),
            ("center_xy_m[1]", self.center_xy_m[1]),
        ] {
            // A tubesheet is metres across; kilometres would only blow up the bucket grid.
            if !(value.is_finite() && value.abs() <= 1e3) {
                return Err(bad(field, value));
            }
        }
        if !(self.radius_m.is_finite() && self.radius_m > 0.0 && self.radius_m <= 1.0) {
            return Err(bad("radius_m", self.radius_m));
        }
        for h in &self.fray.harmonics {
            if h.order < 3 {
                return Err(bad("fray.harmonics.order", f64::from(h.order)));
            }
            if !h.amplitude_m.is_finite() {
                return Err(bad("fray.harmonics.amplitude_m", h.amplitude_m));
            }
            if !h.phase_rad.is_finite() {
                return Err(bad("fray.harmonics.phase_rad", h.phase_rad));
            }
        }
        for n in &self.fray.notches {
            if !n.angle_rad.is_finite() {
                return Err(bad("fray.notches.angle_rad", n.angle_rad));
            }
            if !(n.half_width_rad.is_finite() && n.half_width_rad > 0.0 && n.half_width_rad < 1.0) {
                return Err(bad("fray.notches.half_width_rad", n.half_width_rad));
            }
            if !n.depth_m.is_finite() {
                return Err(bad("fray.notches.depth_m", n.depth_m));
            }
        }
        let dev = self.fray.max_deviation_m();
        if dev > 0.25 * self.radius_m {
            return Err(bad("fray (total deviation, m)", dev));
        }
        Ok(())
    }
}

/// A square grid of open holes, row r column c at `((c−1)·pitch, (r−1)·pitch)`, each with its
/// own fray drawn from `seed` (or round when `frayed` is false). A convenience for tests,
/// benchmarks and examples; the simulator's true world builds its own list.
pub fn square_grid(
    rows: u32,
    cols: u32,
    pitch_m: f64,
    radius_m: f64,
    frayed: bool,
    seed: u64,
) -> Vec<TrueHole> {
    let mut holes = Vec::with_capacity((rows * cols) as usize);
    for row in 1..=rows {
        for col in 1..=cols {
            let hole_seed = seed
                ^ ((u64::from(row) << 32) | u64::from(col)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            holes.push(TrueHole {
                row,
                col,
                center_xy_m: [f64::from(col - 1) * pitch_m, f64::from(row - 1) * pitch_m],
                radius_m,
                status: HoleStatus::Open,
                fray: if frayed {
                    Fray::random(hole_seed)
                } else {
                    Fray::none()
                },
            });
        }
    }
    holes
}

/// Surface reflectances (0 = black, 1 = white) and the plug / sleeve geometry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Materials {
    /// The tubesheet face (clad steel, bright under the lamp).
    pub plate_albedo: f64,
    /// Inside an open tube, and the dark gaps of plugs and sleeves.
    pub hole_albedo: f64,
    /// A plug's face: mid-grey.
    pub plug_albedo: f64,
    /// A sleeve's wall end: bright.
    pub sleeve_albedo: f64,
    /// Width of the dark ring between the hole's smallest rim radius and the plug (m).
    pub plug_gap_m: f64,
    /// Width of the dark gap between the hole's smallest rim radius and the sleeve (m).
    pub sleeve_gap_m: f64,
    /// Radial thickness of the sleeve wall (m).
    pub sleeve_wall_m: f64,
}

impl Default for Materials {
    fn default() -> Self {
        Self {
            plate_albedo: 0.85,
            hole_albedo: 0.06,
            plug_albedo: 0.45,
            sleeve_albedo: 0.75,
            plug_gap_m: 0.6e-3,
            sleeve_gap_m: 0.4e-3,
            sleeve_wall_m: 1.5e-3,
        }
    }
}

impl Materials {
    /// Albedos in [0, 1], widths positive and finite.
    pub fn validate(&self) -> Result<(), RenderError> {
        for (field, value) in [
            ("plate_albedo", self.plate_albedo),
            ("hole_albedo", self.hole_albedo),
            ("plug_albedo", self.plug_albedo),
            ("sleeve_albedo", self.sleeve_albedo),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(RenderError::BadMaterials { field, value });
            }
        }
        for (field, value) in [
            ("plug_gap_m", self.plug_gap_m),
            ("sleeve_gap_m", self.sleeve_gap_m),
            ("sleeve_wall_m", self.sleeve_wall_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(RenderError::BadMaterials { field, value });
            }
        }
        Ok(())
    }
}

/// The lamp and sensor: smooth uneven illumination in image space (the lamp rides with the
/// camera), and Gaussian-like sensor noise.
///
/// A surface of albedo `a` seen at pixel `p` has grey level
/// `a · peak_grey · (1 − falloff·q²) · (1 + g·(p − c)/h)`, with `h` the image half-diagonal
/// (px), `c` the image centre, `q = |p − c − hot_spot_frac·size| / h`, then noise of σ
/// `noise_sigma_grey`, rounded and clamped to 0–255.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Grey level of a white surface at the hot spot.
    pub peak_grey: f64,
    /// Fractional drop at one half-diagonal from the hot spot (0 = even light).
    pub falloff: f64,
    /// Hot-spot offset from the image centre, as fractions of the image width and height.
    pub hot_spot_frac: [f64; 2],
    /// Linear gradient: fractional change per half-diagonal along image x and y.
    pub gradient: [f64; 2],
    /// Sensor noise σ (grey levels).
    pub noise_sigma_grey: f64,
}

impl Lighting {
    /// Even light of `peak_grey`, no noise: for tests that measure geometry.
    pub fn even(peak_grey: f64) -> Self {
        Self {
            peak_grey,
            falloff: 0.0,
            hot_spot_frac: [0.0, 0.0],
            gradient: [0.0, 0.0],
            noise_sigma_grey: 0.0,
        }
    }

    /// Lighting drawn from `seed`: peak 200–240, falloff 0.1–0.3, hot spot within ±10 % of
    /// the image size, gradient up to ±0.1 per half-diagonal, noise σ 1.5–3 grey levels.
    pub fn random(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Self {
            peak_grey: rng.random_range(200.0..240.0),
            falloff: rng.random_range(0.1..0.3),
            hot_spot_frac: [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1)],
            gradient: [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1)],
            noise_sigma_grey: rng.random_range(1.5..3.0),
        }
    }

    /// All fields finite; peak in (0, 1000]; falloff in [0, 1); |gradient| < 0.5; σ ≥ 0.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |field: &'static str, value: f64| RenderError::BadLighting { field, value };
        if !(self.peak_grey.is_finite() && self.peak_grey > 0.0 && self.peak_grey <= 1000.0) {
            return Err(bad("peak_grey", self.peak_grey));
        }
        if !(0.0..1.0).contains(&self.falloff) {
            return Err(bad("falloff", self.falloff));
        }
        for (field, value) in [
            ("hot_spot_frac[0]", self.hot_spot_frac[0]),
            ("hot_spot_frac[1]", self.hot_spot_frac[1]),
        ] {
            if !(value.is_finite() && value.abs() <= 1.0) {
                return Err(bad(field, value));
            }
        }
        for (field, value) in [
            ("gradient[0]", self.gradient[0]),
            ("gradient[1]", self.gradient[1]),
        ] {
            if !(value.is_finite() && value.abs() < 0.5) {
                return Err(bad(field, value));
            }
        }
        if !(self.noise_sigma_grey.is_finite() && self.noise_sigma_grey >= 0.0) {
            return Err(bad("noise_sigma_grey", self.noise_sigma_grey));
        }
        Ok(())
    }
}
