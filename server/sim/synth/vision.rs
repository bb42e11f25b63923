//! Seeded synthetic tubesheet images with known truth, for the vision tests and benchmark
//! (not a substitute for the simulator's renderer ([`crate::sim::render`]); it follows the
//! scenario's facts). Pure: randomness only from the seed.
//!
//! The scene: the tubesheet face is the plane z = 0 of the `plane` frame (metres), z along the
//! face normal into the tubes; holes of radius `hole_radius_m` on a square grid of `pitch_m`
//! (hole row r, column c at (c·pitch, r·pitch)). The camera (Tsai model, [`TsaiIntrinsics`])
//! sits `standoff` below the face looking up along the normal, yawed at random and tilted up
//! to `tilt_max_rad`. Each pixel is shaded by casting rays through 4×4 sub-pixel samples
//! (only near a boundary; elsewhere one ray) onto the plane — area sampling, so edges are
//! anti-aliased — then blurred by a small Gaussian PSF, lit unevenly (linear ramp, vignetting,
//! plate blotches), marked by a few scratches, and given Gaussian noise.
//!
//! Rims are frayed: the radius is modulated by 2–4 harmonics of order 3–12 (total amplitude up
//! to `fray_amplitude_m`) and cut by up to 3 narrow splinter notches (width and depth up to
//! `notch_max_m`). Plugged holes: a mid-grey disc inside a thin dark ring. Sleeved holes: a
//! dark gap, a bright annulus, a smaller dark centre.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::camera::TsaiIntrinsics;
use crate::engine::vision::circle::{FitPoint, fit_kasa};

/// What a synthetic hole is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthKind {
    /// Open tube: dark inside.
    Open,
    /// Plug: mid-grey disc inside a thin dark ring.
    Plugged,
    /// Sleeve: bright annulus around a smaller dark centre.
    Sleeved,
}

/// One hole of the synthetic scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthHole {
    /// Grid row.
    pub row: i32,
    /// Grid column.
    pub col: i32,
    /// True centre in the plane frame, metres.
    pub centre_in_plane_m: Point2<f64>,
    /// Nominal radius, metres.
    pub radius_m: f64,
    /// Kind.
    pub kind: SynthKind,
    /// Radius harmonics: (order, amplitude m, phase rad).
    harmonics: Vec<(u32, f64, f64)>,
    /// Notches: (unit direction, cos of half-width angle, depth m).
    notches: Vec<(Point2<f64>, f64, f64)>,
    /// Largest outward and inward deviation of the rim from the nominal radius, metres.
    dev_out_m: f64,
    dev_in_m: f64,
}

/// Options of the generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthOptions {
    /// Camera.
    pub camera: TsaiIntrinsics,
    /// Hole radius, metres.
    pub hole_radius_m: f64,
    /// Grid pitch, metres.
    pub pitch_m: f64,
    /// Standoff range (camera to face along the normal), metres.
    pub standoff_m: (f64, f64),
    /// Largest tilt of the optical axis from the face normal, radians.
    pub tilt_max_rad: f64,
    /// Noise standard deviation range, grey levels.
    pub noise_grey: (f64, f64),
    /// Total harmonic fray amplitude, metres (0 for a clean rim).
    pub fray_amplitude_m: f64,
    /// Largest notch width and depth, metres (0 for none).
    pub notch_max_m: f64,
    /// Probability of a plugged hole.
    pub p_plugged: f64,
    /// Probability of a sleeved hole.
    pub p_sleeved: f64,
    /// Scratches and blotches on the plate.
    pub clutter: bool,
    /// Plate brightness range (grey levels at the image centre).
    pub plate_grey: (f64, f64),
}

impl Default for SynthOptions {
    /// The scenario: nominal camera, 19.05 mm holes on 31.75 mm pitch, 140–160 mm standoff,
    /// tilt up to 5°, noise 2–4 grey levels, frayed rims with notches, 8 % plugged, 8 %
    /// sleeved, clutter on.
    fn default() -> Self {
        Self {
            camera: TsaiIntrinsics::nominal(),
            hole_radius_m: 0.019_05 / 2.0,
            pitch_m: 0.031_75,
            standoff_m: (0.140, 0.160),
            tilt_max_rad: 5f64.to_radians(),
            noise_grey: (2.0, 4.0),
            fray_amplitude_m: 0.000_15,
            notch_max_m: 0.000_5,
            p_plugged: 0.08,
            p_sleeved: 0.08,
            clutter: true,
            plate_grey: (150.0, 210.0),
        }
    }
}

/// A rendered view with its truth.
#[derive(Debug, Clone)]
pub struct SynthView {
    /// Camera used.
    pub camera: TsaiIntrinsics,
    /// True camera pose in the plane frame, metres.
    pub plane_from_camera: Isometry3<f64>,
    /// Tilt of the optical axis from the face normal, radians.
    pub tilt_rad: f64,
    /// Holes near the view (some may be outside the image).
    pub holes: Vec<SynthHole>,
    /// Noise standard deviation used, grey levels.
    pub noise_grey: f64,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Row-major grey image.
    pub pixels: Vec<u8>,
}

/// How much of a hole the image shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Visibility {
    /// The whole rim (with its fray) is inside the image, 4 px from the border.
    Full,
    /// Part of the rim is visible: arc in radians.
    Partial(f64),
    /// Not visible.
    Outside,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl SynthHole {
    /// Rim radius towards unit direction (c, s) from the centre, metres.
    fn rim_radius(&self, c: f64, s: f64) -> f64 {
        let mut r = self.radius_m;
        // z^k by repeated complex multiplication: cos(kφ + ph) = Re(z^k e^{i ph}).
        let (mut zr, mut zi) = (1.0, 0.0);
        let mut k = 0u32;
        for &(order, amp, ph) in &self.harmonics {
            while k < order {
                let t = zr * c - zi * s;
                zi = zr * s + zi * c;
                zr = t;
                k += 1;
            }
            r += amp * (zr * ph.cos() - zi * ph.sin());
        }
        for &(d, cos_half, depth) in &self.notches {
            if d.x * c + d.y * s > cos_half {
                r += depth;
            }
        }
        r
    }

    /// Boundary radii (outer rim excluded) of the inner structure, metres.
    fn inner_radii(&self) -> [f64; 2] {
        let r = self.radius_m;
        match self.kind {
            SynthKind::Open => [f64::NAN, f64::NAN],
            SynthKind::Plugged => [r - PLUG_RING_M, f64::NAN],
            SynthKind::Sleeved => [r - SLEEVE_GAP_M, r - SLEEVE_GAP_M - SLEEVE_WALL_M],
        }
    }
}

const PLUG_RING_M: f64 = 0.000_5;
const SLEEVE_GAP_M: f64 = 0.000_6;
const SLEEVE_WALL_M: f64 = 0.001_2;

/// Shading classes.
#[derive(Clone, Copy)]
enum Shade {
    Plate,
    Dark,
    Mid,
    Bright,
}

/// Renders one view from a seed (same seed, same image, bit for bit).
pub fn render_view(opt: &SynthOptions, seed: u64) -> SynthView {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let standoff = opt.standoff_m.0 + (opt.standoff_m.1 - opt.standoff_m.0) * rng.random::<f64>();
    let yaw = rng.random::<f64>() * std::f64::consts::TAU;
    // Tilt magnitude uniform in [0, max]; axis direction uniform.
    let tilt = opt.tilt_max_rad * rng.random::<f64>();
    let tilt_axis_ang = rng.random::<f64>() * std::f64::consts::TAU;
    let tilt_axis = Vector3::new(tilt_axis_ang.cos(), tilt_axis_ang.sin(), 0.0);
    let rot = UnitQuaternion::from_scaled_axis(tilt_axis * tilt)
        * UnitQuaternion::from_scaled_axis(Vector3::z() * yaw);
    let cx = opt.pitch_m * (3.0 + rng.random::<f64>());
    let cy = opt.pitch_m * (3.0 + rng.random::<f64>());
    // Put the optical axis' intersection with the face at (cx, cy).
    let axis = rot * Vector3::z();
    let origin = Point3::new(cx, cy, 0.0) - axis * (standoff / axis.z);
    let plane_from_camera = Isometry3::from_parts(Translation3::from(origin.coords), rot);
    render_with(opt, rng, plane_from_camera, tilt)
}

/// Renders one view with a caller-given camera pose in the plane frame (metres; the camera
/// must look at the face, z of the camera towards +z of the plane), e.g. to put a hole at a
/// chosen place in the image. The holes' fray, the lighting and the noise come from the seed
/// (same seed and pose, same image, bit for bit).
pub fn render_view_at(
    opt: &SynthOptions,
    seed: u64,
    plane_from_camera: Isometry3<f64>,
) -> SynthView {
    let tilt = (plane_from_camera.rotation * Vector3::z())
        .z
        .clamp(-1.0, 1.0)
        .acos();
    render_with(
        opt,
        ChaCha8Rng::seed_from_u64(seed),
        plane_from_camera,
        tilt,
    )
}

/// The scene and image of one view from its pose; `rng` draws the rest.
fn render_with(
    opt: &SynthOptions,
    mut rng: ChaCha8Rng,
    plane_from_camera: Isometry3<f64>,
    tilt: f64,
) -> SynthView {
    let cam = opt.camera;
    let (w, h) = (cam.image_size[0] as usize, cam.image_size[1] as usize);
    let rot = plane_from_camera.rotation;
    let origin = Point3::from(plane_from_camera.translation.vector);

    let to_plane = |u: f64, v: f64| -> Option<Point2<f64>> {
        let d = rot * cam.pixel_ray(Point2::new(u, v));
        if d.z <= 1e-12 {
            return None;
        }
        let s = -origin.z / d.z;
        Some(Point2::new(origin.x + s * d.x, origin.y + s * d.y))
    };
    // Footprint of the image on the plane.
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (u, v) in [
        (0.0, 0.0),
        (w as f64 - 1.0, 0.0),
        (0.0, h as f64 - 1.0),
        (w as f64 - 1.0, h as f64 - 1.0),
        (w as f64 / 2.0, 0.0),
        (w as f64 / 2.0, h as f64 - 1.0),
        (0.0, h as f64 / 2.0),
        (w as f64 - 1.0, h as f64 / 2.0),
    ] {
        if let Some(p) = to_plane(u, v) {
            xmin = xmin.min(p.x);
            xmax = xmax.max(p.x);
            ymin = ymin.min(p.y);
            ymax = ymax.max(p.y);
        }
    }
    let rr = opt.hole_radius_m + 0.002;
    let c0 = ((xmin - rr) / opt.pitch_m).floor() as i32;
    let c1 = ((xmax + rr) / opt.pitch_m).ceil() as i32;
    let r0 = ((ymin - rr) / opt.pitch_m).floor() as i32;
    let r1 = ((ymax + rr) / opt.pitch_m).ceil() as i32;
    let ncols = (c1 - c0 + 1) as usize;
    let mut holes = Vec::new();
    for row in r0..=r1 {
        for col in c0..=c1 {
            let u: f64 = rng.random();
            let kind = if u < opt.p_plugged {
                SynthKind::Plugged
            } else if u < opt.p_plugged + opt.p_sleeved {
                SynthKind::Sleeved
            } else {
                SynthKind::Open
            };
            let mut harmonics = Vec::new();
            if opt.fray_amplitude_m > 0.0 {
                let n = rng.random_range(2..=4usize);
                let mut parts: Vec<f64> = (0..n).map(|_| rng.random::<f64>()).collect();
                let total: f64 = parts.iter().sum();
                let scale = opt.fray_amplitude_m * rng.random::<f64>().sqrt() / total;
                parts.iter_mut().for_each(|p| *p *= scale);
                let mut orders: Vec<u32> = Vec::new();
                while orders.len() < n {
                    let k = rng.random_range(3..=12u32);
                    if !orders.contains(&k) {
                        orders.push(k);
                    }
                }
                orders.sort_unstable();
                for (k, a) in orders.into_iter().zip(parts) {
                    harmonics.push((k, a, rng.random::<f64>() * std::f64::consts::TAU));
                }
            }
            let mut notches = Vec::new();
            if opt.notch_max_m > 0.0 {
                for _ in 0..rng.random_range(0..=3usize) {
                    let a = rng.random::<f64>() * std::f64::consts::TAU;
                    let width = opt.notch_max_m * (0.2 + 0.8 * rng.random::<f64>());
                    let depth = opt.notch_max_m * (0.2 + 0.8 * rng.random::<f64>());
                    let half = 0.5 * width / opt.hole_radius_m;
                    notches.push((Point2::new(a.cos(), a.sin()), half.cos(), depth));
                }
            }
            let amp: f64 = harmonics.iter().map(|h| h.1).sum();
            let notch_depth = notches.iter().map(|n| n.2).fold(0.0, f64::max);
            holes.push(SynthHole {
                row,
                col,
                centre_in_plane_m: Point2::new(col as f64 * opt.pitch_m, row as f64 * opt.pitch_m),
                radius_m: opt.hole_radius_m,
                kind,
                harmonics,
                notches,
                dev_out_m: amp + notch_depth,
                dev_in_m: amp,
            });
        }
    }

    // Lighting.
    let base = opt.plate_grey.0 + (opt.plate_grey.1 - opt.plate_grey.0) * rng.random::<f64>();
    let ramp = (
        0.6 * (rng.random::<f64>() - 0.5),
        0.6 * (rng.random::<f64>() - 0.5),
    );
    let vignette = 0.35 * rng.random::<f64>();
    let dark_grey = 15.0 + 20.0 * rng.random::<f64>();
    let mut blotches = Vec::new();
    if opt.clutter {
        for _ in 0..rng.random_range(2..=5usize) {
            blotches.push((
                Point2::new(
                    xmin + (xmax - xmin) * rng.random::<f64>(),
                    ymin + (ymax - ymin) * rng.random::<f64>(),
                ),
                0.005 + 0.015 * rng.random::<f64>(),
                0.16 * (rng.random::<f64>() - 0.5),
            ));
        }
    }
    let noise = opt.noise_grey.0 + (opt.noise_grey.1 - opt.noise_grey.0) * rng.random::<f64>();
    let (cu, cv) = (cam.center_px[0], cam.center_px[1]);
    let diag2 = cu * cu + cv * cv;
    let hole_at = |p: Point2<f64>| -> Option<&SynthHole> {
        let col = (p.x / opt.pitch_m).round() as i32;
        let row = (p.y / opt.pitch_m).round() as i32;
        if col < c0 || col > c1 || row < r0 || row > r1 {
            return None;
        }
        holes.get((row - r0) as usize * ncols + (col - c0) as usize)
    };
    let classify = |p: Point2<f64>| -> Shade {
        let Some(hole) = hole_at(p) else {
            return Shade::Plate;
        };
        let (dx, dy) = (
            p.x - hole.centre_in_plane_m.x,
            p.y - hole.centre_in_plane_m.y,
        );
        let rho = dx.hypot(dy);
        if rho > hole.radius_m + hole.dev_out_m {
            return Shade::Plate;
        }
        if rho > 0.0 && rho >= hole.radius_m - hole.dev_in_m {
            let rim = hole.rim_radius(dx / rho, dy / rho);
            if rho >= rim {
                return Shade::Plate;
            }
        }
        match hole.kind {
            SynthKind::Open => Shade::Dark,
            SynthKind::Plugged => {
                if rho < hole.radius_m - PLUG_RING_M {
                    Shade::Mid
                } else {
                    Shade::Dark
                }
            }
            SynthKind::Sleeved => {
                let [a, b] = hole.inner_radii();
                if rho < b || rho >= a {
                    Shade::Dark
                } else {
                    Shade::Bright
                }
            }
        }
    };
    // Pixel footprint on the plane (upper bound over the image, tilt ≤ ~10°).
    let foot = {
        let a = to_plane(cu, cv).unwrap_or(Point2::origin());
        let b = to_plane(cu + 1.0, cv).unwrap_or(Point2::origin());
        (a - b).norm() * 1.3
    };
    let near_boundary = |p: Point2<f64>| -> bool {
        let Some(hole) = hole_at(p) else {
            return false;
        };
        let rho = (p - hole.centre_in_plane_m).norm();
        let m = 1.5 * foot;
        if rho > hole.radius_m - hole.dev_in_m - m && rho < hole.radius_m + hole.dev_out_m + m {
            return true;
        }
        hole.inner_radii()
            .iter()
            .any(|&b| b.is_finite() && (rho - b).abs() < m)
    };
    const SS: usize = 4;
    let mut img = vec![0.0f64; w * h];
    for v in 0..h {
        for u in 0..w {
            let (uf, vf) = (u as f64, v as f64);
            let du = uf - cu;
            let dv = vf - cv;
            let light = base
                * (1.0 + ramp.0 * du / w as f64 + ramp.1 * dv / h as f64)
                * (1.0 - vignette * (du * du + dv * dv) / diag2);
            let dark = dark_grey * (0.7 + 0.3 * light / base);
            let Some(pc) = to_plane(uf, vf) else {
                continue;
            };
            let texture = 1.0
                + blotches
                    .iter()
                    .map(|(c, s, a): &(Point2<f64>, f64, f64)| {
                        a * (-(pc - c).norm_squared() / (2.0 * s * s)).exp()
                    })
                    .sum::<f64>();
            let value = |s: Shade| match s {
                Shade::Plate => light * texture,
                Shade::Dark => dark,
                Shade::Mid => 0.5 * light,
                Shade::Bright => 0.85 * light,
            };
            img[v * w + u] = if near_boundary(pc) {
                let mut acc = 0.0;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let pu = uf + (sx as f64 + 0.5) / SS as f64 - 0.5;
                        let pv = vf + (sy as f64 + 0.5) / SS as f64 - 0.5;
                        acc += to_plane(pu, pv).map_or(0.0, |p| value(classify(p)));
                    }
                }
                acc / (SS * SS) as f64
            } else {
                value(classify(pc))
            };
        }
    }
    // Optics: Gaussian PSF, σ = 0.6 px, 5 taps.
    let k: Vec<f64> = {
        let raw: Vec<f64> = (-2i32..=2)
            .map(|i| (-(i * i) as f64 / (2.0 * 0.36)).exp())
            .collect();
        let s: f64 = raw.iter().sum();
        raw.into_iter().map(|v| v / s).collect()
    };
    let mut tmp = vec![0.0f64; w * h];
    for v in 0..h {
        for u in 0..w {
            let mut s = 0.0;
            for (t, kt) in k.iter().enumerate() {
                let uu = (u as i64 + t as i64 - 2).clamp(0, w as i64 - 1) as usize;
                s += kt * img[v * w + uu];
            }
            tmp[v * w + u] = s;
        }
    }
    for v in 0..h {
        for u in 0..w {
            let mut s = 0.0;
            for (t, kt) in k.iter().enumerate() {
                let vv = (v as i64 + t as i64 - 2).clamp(0, h as i64 - 1) as usize;
                s += kt * tmp[vv * w + u];
            }
            img[v * w + u] = s;
        }
    }
    // Scratches: thin anti-aliased dark segments.
    if opt.clutter {
        for _ in 0..rng.random_range(0..=2usize) {
            let (x0, y0) = (
                rng.random::<f64>() * w as f64,
                rng.random::<f64>() * h as f64,
            );
            let ang = rng.random::<f64>() * std::f64::consts::PI;
            let len = 30.0 + 120.0 * rng.random::<f64>();
            let width = 0.7 + 0.8 * rng.random::<f64>();
            let depth = 0.15 + 0.1 * rng.random::<f64>();
            let (dx, dy) = (ang.cos(), ang.sin());
            let (x1, y1) = (x0 + len * dx, y0 + len * dy);
            let (ulo, uhi) = (x0.min(x1) - 3.0, x0.max(x1) + 3.0);
            let (vlo, vhi) = (y0.min(y1) - 3.0, y0.max(y1) + 3.0);
            for v in (vlo.max(0.0) as usize)..(vhi.min(h as f64 - 1.0) as usize) {
                for u in (ulo.max(0.0) as usize)..(uhi.min(w as f64 - 1.0) as usize) {
                    let (px, py) = (u as f64 - x0, v as f64 - y0);
                    let t = (px * dx + py * dy).clamp(0.0, len);
                    let d = (px - t * dx).hypot(py - t * dy);
                    let cov = (0.5 * width + 0.5 - d).clamp(0.0, 1.0);
                    img[v * w + u] *= 1.0 - depth * cov;
                }
            }
        }
    }
    let pixels: Vec<u8> = img
        .iter()
        .map(|&g| (g + noise * gauss(&mut rng)).round().clamp(0.0, 255.0) as u8)
        .collect();
    SynthView {
        camera: cam,
        plane_from_camera,
        tilt_rad: tilt,
        holes,
        noise_grey: noise,
        width: w,
        height: h,
        pixels,
    }
}

impl SynthView {
    fn project(&self, p: Point2<f64>) -> Option<Point2<f64>> {
        let pc = self.plane_from_camera.inverse() * Point3::new(p.x, p.y, 0.0);
        self.camera.project(&pc)
    }

    /// Pixel of the projected true centre.
    pub fn projected_centre_px(&self, hole: &SynthHole) -> Option<Point2<f64>> {
        self.project(hole.centre_in_plane_m)
    }

    /// Centre of the circle best fitting the image of the nominal rim (what an image-space
    /// circle fit can at best find; differs from the projected centre by the perspective and
    /// distortion bias).
    pub fn image_circle_centre_px(&self, hole: &SynthHole) -> Option<Point2<f64>> {
        let pts: Option<Vec<FitPoint>> = (0..360)
            .map(|i| {
                let a = (i as f64).to_radians();
                let p = hole.centre_in_plane_m
                    + nalgebra::Vector2::new(a.cos(), a.sin()) * hole.radius_m;
                self.project(p).map(|q| FitPoint {
                    x: q.x,
                    y: q.y,
                    weight: 1.0,
                })
            })
            .collect();
        fit_kasa(&pts?).map(|(x, y, _)| Point2::new(x, y))
    }

    /// How much of the hole's rim the image shows (4 px border margin).
    pub fn visibility(&self, hole: &SynthHole) -> Visibility {
        let m = 4.0;
        let (w, h) = (self.width as f64, self.height as f64);
        let ins = |q: Option<Point2<f64>>| {
            q.is_some_and(|q| q.x >= m && q.y >= m && q.x <= w - 1.0 - m && q.y <= h - 1.0 - m)
        };
        let (mut n_in, mut n_in_outer) = (0, 0);
        const N: usize = 360;
        for i in 0..N {
            let a = (i as f64 / N as f64) * std::f64::consts::TAU;
            let d = nalgebra::Vector2::new(a.cos(), a.sin());
            if ins(self.project(hole.centre_in_plane_m + d * hole.radius_m)) {
                n_in += 1;
            }
            if ins(self
                .project(hole.centre_in_plane_m + d * (hole.radius_m + hole.dev_out_m + 0.000_3)))
            {
                n_in_outer += 1;
            }
        }
        if n_in_outer == N {
            Visibility::Full
        } else if n_in > 0 {
            Visibility::Partial(n_in as f64 / N as f64 * std::f64::consts::TAU)
        } else {
            Visibility::Outside
        }
    }
}
