//! The frame renderer: builds the per-scene index once (`CameraRenderer::new`), then renders
//! frames for any intrinsics and pose, with the truth of every hole and target dot in view.
//!
//! Frames and units as in the parent module: scene in metres (tubesheet / target frames),
//! pixels with (0, 0) the centre of the top-left pixel, grey levels 0–255.

use std::cmp::Ordering;

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::grid::BucketGrid;
use super::raycast::{
    FaceHit, PixelRays, Ray, box_coverage, intersect_face, intersect_plane_from_above,
    intersect_tangent_plane,
};
use super::rim::RimTable;
use super::scene::{HoleStatus, Lighting, Materials, PreparedFace, TrueFace, TrueHole};
use super::target::TwoPlaneTarget;
use super::{DotInView, Frame, HoleInView, RenderError};
use crate::engine::camera::TsaiIntrinsics;

/// Beyond a hole's largest rim radius, the bucket grid keeps this much margin (m) so the
/// anti-aliasing ramp is complete for footprints up to ~1.4 mm per pixel (standoffs up to
/// about 1.5 m with the nominal camera); beyond, rims get slightly harder edges.
const AA_MARGIN_M: f64 = 1e-3;
/// Largest accepted image side (px).
const MAX_SIDE_PX: u32 = 8192;
/// Rim points projected per hole for the truth's radius and partial flag.
const TRUTH_RIM_SAMPLES: usize = 64;

/// A hole ready for rendering: rim table, bounding disc, nested edges and their albedos.
#[derive(Debug, Clone)]
struct PreparedHole {
    center_xy_m: [f64; 2],
    rim: RimTable,
    bound_r2: f64,
    /// Radii of the concentric inner edges (plug; sleeve outer, sleeve inner), outermost first.
    inner_radii_m: [f64; 2],
    inner_count: usize,
    /// Albedo outside the rim, inside the rim, then inside each inner edge.
    albedos: [f64; 4],
}

/// The simulated camera over one true tubesheet: holes indexed once, frames rendered on
/// demand.
#[derive(Debug, Clone)]
pub struct CameraRenderer {
    holes: Vec<TrueHole>,
    prepared: Vec<PreparedHole>,
    grid: BucketGrid,
    face: TrueFace,
    prepared_face: PreparedFace,
    lighting: Lighting,
    materials: Materials,
}

impl CameraRenderer {
    /// Validates the scene, precomputes each hole's rim table and builds the bucket grid over
    /// the holes' bounding discs. Holes are assumed not to overlap (where they do, the first
    /// listed wins).
    ///
    /// Errors: a hole, the face, the lighting or the materials out of range, naming the field
    /// (a hole also by row and column), including a hole too small to hold its plug or sleeve.
    pub fn new(
        holes: Vec<TrueHole>,
        face: TrueFace,
        lighting: Lighting,
        materials: Materials,
    ) -> Result<Self, RenderError> {
        face.validate()?;
        lighting.validate()?;
        materials.validate()?;
        let mut prepared = Vec::with_capacity(holes.len());
        for h in &holes {
            h.validate()?;
            let rim = RimTable::new(h.radius_m, &h.fray);
            let m = &materials;
            let (inner_radii_m, inner_count, albedos) = match h.status {
                HoleStatus::Open => ([0.0, 0.0], 0, [m.plate_albedo, m.hole_albedo, 0.0, 0.0]),
                HoleStatus::Plugged => (
                    [rim.min_radius_m() - m.plug_gap_m, 0.0],
                    1,
                    [m.plate_albedo, m.hole_albedo, m.plug_albedo, 0.0],
                ),
                HoleStatus::Sleeved => {
                    let outer = rim.min_radius_m() - m.sleeve_gap_m;
                    (
                        [outer, outer - m.sleeve_wall_m],
                        2,
                        [
                            m.plate_albedo,
                            m.hole_albedo,
                            m.sleeve_albedo,
                            m.hole_albedo,
                        ],
                    )
                }
            };
            if inner_count > 0 && inner_radii_m[inner_count - 1] <= 0.0 {
                return Err(RenderError::BadHole {
                    row: h.row,
                    col: h.col,
                    field: "radius_m (too small for its plug or sleeve)",
                    value: h.radius_m,
                });
            }
            let bound = rim.max_radius_m() + AA_MARGIN_M;
            prepared.push(PreparedHole {
                center_xy_m: h.center_xy_m,
                rim,
                bound_r2: bound * bound,
                inner_radii_m,
                inner_count,
                albedos,
            });
        }
        let discs: Vec<([f64; 2], f64)> = prepared
            .iter()
            .map(|p| (p.center_xy_m, p.bound_r2.sqrt()))
            .collect();
        let grid = BucketGrid::new(&discs);
        // Bounding discs must not overlap (rims at least 2 mm apart, far below any real
        // ligament): a hit then belongs to one hole at most, which keeps the per-pixel lookup
        // and the whole-block classification of `View::render` exact.
        for (i, (ci, ri)) in discs.iter().enumerate() {
            let lo = [ci[0] - ri, ci[1] - ri];
            let hi = [ci[0] + ri, ci[1] + ri];
            for j in grid.candidates_in_rect(lo, hi) {
                let (cj, rj) = discs[j as usize];
                let dist = (ci[0] - cj[0]).hypot(ci[1] - cj[1]);
                if j as usize != i && dist < ri + rj {
                    return Err(RenderError::BadHole {
                        row: holes[i].row,
                        col: holes[i].col,
                        field: "center_xy_m (rim within 2 mm of another hole's; distance m)",
                        value: dist,
                    });
                }
            }
        }
        Ok(Self {
            holes,
            prepared,
            grid,
            prepared_face: face.prepare(),
            face,
            lighting,
            materials,
        })
    }

    /// The true holes.
    pub fn holes(&self) -> &[TrueHole] {
        &self.holes
    }

    /// The true face.
    pub fn face(&self) -> &TrueFace {
        &self.face
    }

    /// The lighting used for every frame.
    pub fn lighting(&self) -> &Lighting {
        &self.lighting
    }

    /// Mean rim radius (m) of hole `index` (in `holes()` order), fray included.
    pub fn mean_rim_radius_m(&self, index: usize) -> Option<f64> {
        self.prepared.get(index).map(|p| p.rim.mean_radius_m())
    }

    /// Renders the face as the camera with `intrinsics` at `tubesheet_from_camera` sees it,
    /// noise from `seed`.
    ///
    /// Errors: intrinsics unusable (non-finite, non-positive focal length, scale or pixel
    /// size, image side 0 or above 8192), pose non-finite or rotation not unit.
    pub fn render(
        &self,
        intrinsics: &TsaiIntrinsics,
        tubesheet_from_camera: &Isometry3<f64>,
        seed: u64,
    ) -> Result<Frame, RenderError> {
        validate_intrinsics(intrinsics)?;
        validate_pose(tubesheet_from_camera, "tubesheet_from_camera")?;
        let view = View::new(
            intrinsics,
            Some(FaceView::new(self, tubesheet_from_camera)),
            None,
            &self.lighting,
        );
        Ok(view.render(seed))
    }

    /// Renders the face with the calibration target in front of it (nearest surface wins);
    /// the frame's truth covers both the holes (flagged `occluded` where the target hides
    /// their centre) and the dots.
    ///
    /// Errors: as `render`, plus an unusable target or `camera_from_target`.
    pub fn render_with_target(
        &self,
        intrinsics: &TsaiIntrinsics,
        tubesheet_from_camera: &Isometry3<f64>,
        target: &TwoPlaneTarget,
        camera_from_target: &Isometry3<f64>,
        seed: u64,
    ) -> Result<Frame, RenderError> {
        validate_intrinsics(intrinsics)?;
        validate_pose(tubesheet_from_camera, "tubesheet_from_camera")?;
        validate_pose(camera_from_target, "camera_from_target")?;
        target.validate()?;
        let view = View::new(
            intrinsics,
            Some(FaceView::new(self, tubesheet_from_camera)),
            Some(TargetView::new(target, camera_from_target)),
            &self.lighting,
        );
        Ok(view.render(seed))
    }
}

#[cfg(test)]
impl CameraRenderer {
    /// `render` with every pixel shaded individually (no block classification): the
    /// reference the accelerated path must reproduce exactly.
    pub(super) fn render_reference(
        &self,
        intrinsics: &TsaiIntrinsics,
        tubesheet_from_camera: &Isometry3<f64>,
        target: Option<(&TwoPlaneTarget, &Isometry3<f64>)>,
        seed: u64,
    ) -> Result<Frame, RenderError> {
        validate_intrinsics(intrinsics)?;
        validate_pose(tubesheet_from_camera, "tubesheet_from_camera")?;
        let view = View::new(
            intrinsics,
            Some(FaceView::new(self, tubesheet_from_camera)),
            target.map(|(t, pose)| TargetView::new(t, pose)),
            &self.lighting,
        );
        Ok(view.render_per_pixel(seed))
    }
}

/// `render_target` with every pixel shaded individually: the reference for tests.
#[cfg(test)]
pub(super) fn render_target_reference(
    target: &TwoPlaneTarget,
    intrinsics: &TsaiIntrinsics,
    camera_from_target: &Isometry3<f64>,
    lighting: &Lighting,
    seed: u64,
) -> Frame {
    View::new(
        intrinsics,
        None,
        Some(TargetView::new(target, camera_from_target)),
        lighting,
    )
    .render_per_pixel(seed)
}

/// Renders the calibration target alone (rays that miss it are black), with the truth pixel
/// of every dot centre in view.
///
/// Errors: unusable intrinsics, pose, target or lighting, naming the field.
pub fn render_target(
    target: &TwoPlaneTarget,
    intrinsics: &TsaiIntrinsics,
    camera_from_target: &Isometry3<f64>,
    lighting: &Lighting,
    seed: u64,
) -> Result<Frame, RenderError> {
    validate_intrinsics(intrinsics)?;
    validate_pose(camera_from_target, "camera_from_target")?;
    target.validate()?;
    lighting.validate()?;
    let view = View::new(
        intrinsics,
        None,
        Some(TargetView::new(target, camera_from_target)),
        lighting,
    );
    Ok(view.render(seed))
}

fn validate_intrinsics(intr: &TsaiIntrinsics) -> Result<(), RenderError> {
    let [w, h] = intr.image_size;
    if w == 0 || h == 0 || w > MAX_SIDE_PX || h > MAX_SIDE_PX {
        return Err(RenderError::BadImageSize {
            width: w,
            height: h,
        });
    }
    let bad = |field: &'static str, value: f64| RenderError::BadIntrinsics { field, value };
    for (field, value) in [
        ("f_mm", intr.f_mm),
        ("sx", intr.sx),
        ("pixel_size_mm[0]", intr.pixel_size_mm[0]),
        ("pixel_size_mm[1]", intr.pixel_size_mm[1]),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(bad(field, value));
        }
    }
    for (field, value) in [
        ("kappa1", intr.kappa1),
        ("kappa2", intr.kappa2),
        ("center_px[0]", intr.center_px[0]),
        ("center_px[1]", intr.center_px[1]),
    ] {
        if !value.is_finite() {
            return Err(bad(field, value));
        }
    }
    Ok(())
}

fn validate_pose(pose: &Isometry3<f64>, name: &'static str) -> Result<(), RenderError> {
    for &value in pose.translation.vector.iter() {
        if !value.is_finite() {
            return Err(RenderError::BadPose {
                pose: name,
                component: "translation",
                value,
            });
        }
    }
    let q = pose.rotation.quaternion();
    for &value in q.coords.iter() {
        if !value.is_finite() {
            return Err(RenderError::BadPose {
                pose: name,
                component: "rotation",
                value,
            });
        }
    }
    let norm = q.norm();
    if (norm - 1.0).abs() > 1e-6 {
        return Err(RenderError::BadPose {
            pose: name,
            component: "rotation norm",
            value: norm,
        });
    }
    Ok(())
}

/// The face part of a view: the renderer and the camera in the tubesheet frame.
struct FaceView<'a> {
    scene: &'a CameraRenderer,
    /// `tubesheet_from_camera` rotation.
    rotation: Matrix3<f64>,
    /// Camera centre in the tubesheet frame (m).
    origin: Vector3<f64>,
    camera_from_tubesheet: Isometry3<f64>,
    /// Tangent plane (point, normal) of the bowed face where the optical axis meets it: the
    /// Newton start for every pixel. `None` for a flat face or when the axis misses it.
    start_plane: Option<(Vector3<f64>, Vector3<f64>)>,
}

impl<'a> FaceView<'a> {
    fn new(scene: &'a CameraRenderer, tubesheet_from_camera: &Isometry3<f64>) -> Self {
        let rotation = tubesheet_from_camera
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let origin = tubesheet_from_camera.translation.vector;
        let face = &scene.prepared_face;
        let start_plane = if face.is_flat() {
            None
        } else {
            let axis = Ray::from_camera(&rotation, &origin, &Vector3::z());
            intersect_face(face, &axis, None).and_then(|hit| {
                let (_, g, _) = face.eval(hit.point.x, hit.point.y)?;
                Some((hit.point, Vector3::new(-g[0], -g[1], 1.0)))
            })
        };
        Self {
            scene,
            rotation,
            origin,
            camera_from_tubesheet: tubesheet_from_camera.inverse(),
            start_plane,
        }
    }

    /// The ray's face hit: Newton from the axis hit's tangent plane (one iteration for a
    /// view-sized patch of a realistic bow), or from the plane z = 0 without one.
    #[inline]
    fn hit(&self, ray: &Ray) -> Option<FaceHit> {
        let start = self.start_plane.and_then(|(p, n)| {
            let den = n.dot(&ray.direction);
            let t = n.dot(&(p - ray.origin)) / den;
            (den > 0.0 && t > 0.0 && t.is_finite()).then_some(t)
        });
        intersect_face(&self.scene.prepared_face, ray, start)
    }
}

/// The target part of a view: the target and the camera in the target frame.
struct TargetView<'a> {
    target: &'a TwoPlaneTarget,
    /// `target_from_camera` rotation.
    rotation: Matrix3<f64>,
    /// Camera centre in the target frame (m).
    origin: Vector3<f64>,
    camera_from_target: Isometry3<f64>,
}

impl<'a> TargetView<'a> {
    fn new(target: &'a TwoPlaneTarget, camera_from_target: &Isometry3<f64>) -> Self {
        let target_from_camera = camera_from_target.inverse();
        Self {
            target,
            rotation: target_from_camera
                .rotation
                .to_rotation_matrix()
                .into_inner(),
            origin: target_from_camera.translation.vector,
            camera_from_target: *camera_from_target,
        }
    }

    /// Nearest plate hit `(plate, t)` along a target-frame ray with `t < t_max`.
    #[inline]
    fn nearest_plate(&self, ray: &Ray, t_max: f64) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for (k, p) in self.target.plates.iter().enumerate() {
            let Some(t) = intersect_plane_from_above(ray, p.z_m) else {
                continue;
            };
            if t >= best.map_or(t_max, |b| b.1) {
                continue;
            }
            let q = ray.at(t);
            if q.x >= p.x_range_m[0]
                && q.x <= p.x_range_m[1]
                && q.y >= p.y_range_m[0]
                && q.y <= p.y_range_m[1]
            {
                best = Some((k, t));
            }
        }
        best
    }
}

/// The smooth image-space illumination of `Lighting`, precomputed per frame.
struct Illumination {
    peak: f64,
    falloff: f64,
    center: [f64; 2],
    hot: [f64; 2],
    inv_half_diag: f64,
    gradient: [f64; 2],
}

impl Illumination {
    fn new(l: &Lighting, width: u32, height: u32) -> Self {
        let (w, h) = (f64::from(width), f64::from(height));
        let center = [0.5 * (w - 1.0), 0.5 * (h - 1.0)];
        Self {
            peak: l.peak_grey,
            falloff: l.falloff,
            center,
            hot: [
                center[0] + l.hot_spot_frac[0] * w,
                center[1] + l.hot_spot_frac[1] * h,
            ],
            inv_half_diag: 2.0 / (w * w + h * h).sqrt(),
            gradient: l.gradient,
        }
    }
}

/// One render: the camera, the scene parts present and the per-frame precomputations.
struct View<'a> {
    intrinsics: &'a TsaiIntrinsics,
    rays: PixelRays,
    /// Upper bound of |∂(ray direction)/∂pixel| over the image (camera-frame z = 1 units).
    px_angle_max: f64,
    width: usize,
    height: usize,
    face: Option<FaceView<'a>>,
    target: Option<TargetView<'a>>,
    illumination: Illumination,
    noise_sigma: f64,
}

/// Jacobian of the hit's scene x, y with respect to the pixel: `[∂/∂u, ∂/∂v]`, m per px.
type Footprint = [[f64; 2]; 2];

/// Side (px) of the blocks classified whole in face-only frames.
const BLOCK_PX: usize = 8;

/// A block corner's face hit (tubesheet x, y, m) and edge band there (m).
#[derive(Debug, Clone, Copy)]
struct Corner {
    x: f64,
    y: f64,
    band_m: f64,
}

/// A block corner ray's hit on a target plate's plane (target x, y, m; ray parameter; band).
#[derive(Debug, Clone, Copy)]
struct PlaneHit {
    t: f64,
    x: f64,
    y: f64,
    band_m: f64,
}

/// Everything a block corner's ray meets.
#[derive(Debug, Clone, Copy)]
struct CornerRays {
    /// Face hit with a finite band.
    face: Option<Corner>,
    /// Face hit parameter (∞ when the face is absent or missed).
    face_t: f64,
    /// Hits on each target plate's plane (from above, ahead of the camera).
    planes: [Option<PlaneHit>; 2],
    /// The plane is missed for a reason that holds for a whole cone of directions.
    receding: [bool; 2],
}

/// The surface shaded at a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surface {
    Miss,
    Face,
    Plate(usize),
}

impl<'a> View<'a> {
    fn new(
        intrinsics: &'a TsaiIntrinsics,
        face: Option<FaceView<'a>>,
        target: Option<TargetView<'a>>,
        lighting: &Lighting,
    ) -> Self {
        let [w, h] = intrinsics.image_size;
        let rays = PixelRays::new(intrinsics);
        // Bound of the undistortion's Jacobian norm, 1 + 3|κ1|r² + 5|κ2|r⁴, at the farthest
        // (distorted) corner, times the largest sensor step per pixel over f.
        let corners = [
            (0.0, 0.0),
            (f64::from(w), 0.0),
            (0.0, f64::from(h)),
            (f64::from(w), f64::from(h)),
        ];
        let r2max = corners
            .iter()
            .map(|&(u, v)| {
                let x = (u - intrinsics.center_px[0]) * intrinsics.pixel_size_mm[0] / intrinsics.sx;
                let y = (v - intrinsics.center_px[1]) * intrinsics.pixel_size_mm[1];
                x * x + y * y
            })
            .fold(0.0, f64::max);
        let step_mm =
            (intrinsics.pixel_size_mm[0] / intrinsics.sx).max(intrinsics.pixel_size_mm[1]);
        let px_angle_max = step_mm / intrinsics.f_mm
            * (1.0
                + 3.0 * intrinsics.kappa1.abs() * r2max
                + 5.0 * intrinsics.kappa2.abs() * r2max * r2max);
        Self {
            intrinsics,
            rays,
            px_angle_max,
            width: w as usize,
            height: h as usize,
            face,
            target,
            illumination: Illumination::new(lighting, w, h),
            noise_sigma: lighting.noise_sigma_grey,
        }
    }

    fn render(&self, seed: u64) -> Frame {
        let (w, h) = (self.width, self.height);
        let mut albedo = vec![0f32; w * h];
        if self.face.is_some() || self.target.is_some() {
            self.shade_by_blocks(&mut albedo);
        }
        Frame {
            width: w as u32,
            height: h as u32,
            pixels: self.expose(&albedo, seed),
            truth: self.holes_in_view(),
            dots: self.dots_in_view(),
        }
    }

    /// Every pixel through `shade_pixel`: the reference the block path must reproduce.
    #[cfg(test)]
    fn render_per_pixel(&self, seed: u64) -> Frame {
        let (w, h) = (self.width, self.height);
        let mut albedo = vec![0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                albedo[v * w + u] = self.shade_pixel(u, v) as f32;
            }
        }
        Frame {
            width: w as u32,
            height: h as u32,
            pixels: self.expose(&albedo, seed),
            truth: self.holes_in_view(),
            dots: self.dots_in_view(),
        }
    }

    /// Turns albedos into grey levels in raster order: illumination, then noise from `seed`
    /// (one ChaCha8 draw per pixel), rounded half up and clamped to 0–255.
    fn expose(&self, albedo: &[f32], seed: u64) -> Vec<u8> {
        let (w, h) = (self.width, self.height);
        let il = &self.illumination;
        // The illumination is separable into per-column and per-row terms.
        let col: Vec<(f64, f64)> = (0..w)
            .map(|u| {
                let u = u as f64;
                let q = (u - il.hot[0]) * il.inv_half_diag;
                (
                    q * q,
                    il.gradient[0] * (u - il.center[0]) * il.inv_half_diag,
                )
            })
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise_scale = self.noise_sigma * 3f64.sqrt();
        let mut pixels = vec![0u8; w * h];
        for v in 0..h {
            let vf = v as f64;
            let qy = (vf - il.hot[1]) * il.inv_half_diag;
            let (qy2, gy) = (
                qy * qy,
                il.gradient[1] * (vf - il.center[1]) * il.inv_half_diag,
            );
            let row_albedo = &albedo[v * w..(v + 1) * w];
            let row = &mut pixels[v * w..(v + 1) * w];
            for ((out, &a), &(qx2, gx)) in row.iter_mut().zip(row_albedo).zip(&col) {
                let radial = (1.0 - il.falloff * (qx2 + qy2)).max(0.0);
                let linear = (1.0 + gx + gy).max(0.0);
                let mut value = f64::from(a) * il.peak * radial * linear;
                if noise_scale > 0.0 {
                    // Irwin–Hall: four 16-bit uniforms from one draw; mean 2, variance 1/3.
                    let x = rng.next_u64();
                    let s = (x & 0xffff) + ((x >> 16) & 0xffff) + ((x >> 32) & 0xffff) + (x >> 48);
                    value += ((s as f64 + 2.0) / 65536.0 - 2.0) * noise_scale;
                }
                // Round half up; `as` saturates (and maps NaN to 0, which cannot occur).
                *out = (value + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        pixels
    }

    /// Classifies `BLOCK_PX`-square blocks from the rays through their corner pixels: a block
    /// whose every pixel provably gets one constant albedo (plate clear of all rims, one region
    /// inside a hole clear of its edges, a target plate clear of its dots and edges, inside a
    /// dot, or nothing at all) is filled with it; the others are shaded pixel by pixel. The
    /// result is identical to shading every pixel (tested).
    fn shade_by_blocks(&self, albedo: &mut [f32]) {
        let (w, h) = (self.width, self.height);
        let (nbx, nby) = (w.div_ceil(BLOCK_PX), h.div_ceil(BLOCK_PX));
        let cu: Vec<usize> = (0..=nbx).map(|i| (i * BLOCK_PX).min(w - 1)).collect();
        let cv: Vec<usize> = (0..=nby).map(|j| (j * BLOCK_PX).min(h - 1)).collect();
        let corners: Vec<CornerRays> = cv
            .iter()
            .flat_map(|&v| cu.iter().map(move |&u| (u, v)))
            .map(|(u, v)| self.corner_rays(u, v))
            .collect();
        for by in 0..nby {
            for bx in 0..nbx {
                let at = |i: usize, j: usize| corners[(by + j) * (nbx + 1) + bx + i];
                let block = [at(0, 0), at(1, 0), at(0, 1), at(1, 1)];
                let (u0, u1) = (bx * BLOCK_PX, ((bx + 1) * BLOCK_PX).min(w));
                let (v0, v1) = (by * BLOCK_PX, ((by + 1) * BLOCK_PX).min(h));
                match self.classify_block(&block) {
                    Some(a) => {
                        for v in v0..v1 {
                            albedo[v * w + u0..v * w + u1].fill(a as f32);
                        }
                    }
                    None => {
                        for v in v0..v1 {
                            for u in u0..u1 {
                                albedo[v * w + u] = self.shade_pixel(u, v) as f32;
                            }
                        }
                    }
                }
            }
        }
    }

    /// What the ray through a block corner pixel meets: the face (with its edge band) and
    /// each target plate's plane (wherever it is hit, inside the plate or not).
    fn corner_rays(&self, u: usize, v: usize) -> CornerRays {
        let dir = self.rays.direction_in_camera(u, v);
        let mut out = CornerRays {
            face: None,
            face_t: f64::INFINITY,
            planes: [None; 2],
            receding: [false; 2],
        };
        if let Some(fv) = &self.face {
            let ray = Ray::from_camera(&fv.rotation, &fv.origin, &dir);
            if let Some(hit) = fv.hit(&ray) {
                out.face_t = hit.t;
                if let Some((_, g, _)) = fv.scene.prepared_face.eval(hit.point.x, hit.point.y) {
                    let band_m =
                        self.band_m(hit.t, &Vector3::new(-g[0], -g[1], 1.0), &ray.direction);
                    if band_m.is_finite() {
                        out.face = Some(Corner {
                            x: hit.point.x,
                            y: hit.point.y,
                            band_m,
                        });
                    }
                }
            }
        }
        if let Some(tv) = &self.target {
            let ray = Ray::from_camera(&tv.rotation, &tv.origin, &dir);
            let up = Vector3::z();
            for (k, plate) in tv.target.plates.iter().enumerate() {
                match intersect_plane_from_above(&ray, plate.z_m) {
                    Some(t) => {
                        let q = ray.at(t);
                        let band_m = self.band_m(t, &up, &ray.direction);
                        out.planes[k] = Some(PlaneHit {
                            t,
                            x: q.x,
                            y: q.y,
                            band_m,
                        });
                    }
                    None => {
                        // Misses because it points away from the plane (a convex cone of
                        // directions) or because the camera is below it (every ray misses).
                        let d = ray.direction;
                        out.receding[k] = tv.origin.z <= plate.z_m
                            || d.z >= -1e-12 * (d.x.abs() + d.y.abs() + d.z.abs());
                    }
                }
            }
        }
        out
    }

    /// The surface the per-pixel path shades at a corner.
    fn corner_surface(&self, c: &CornerRays) -> Surface {
        if let Some(tv) = &self.target {
            let mut best: Option<(usize, f64)> = None;
            for (k, (hit, p)) in c.planes.iter().zip(&tv.target.plates).enumerate() {
                if let Some(hit) = hit {
                    let on_plate = hit.x >= p.x_range_m[0]
                        && hit.x <= p.x_range_m[1]
                        && hit.y >= p.y_range_m[0]
                        && hit.y <= p.y_range_m[1];
                    if on_plate && hit.t < best.map_or(c.face_t, |b| b.1) {
                        best = Some((k, hit.t));
                    }
                }
            }
            if let Some((k, _)) = best {
                return Surface::Plate(k);
            }
        }
        if c.face_t.is_finite() {
            Surface::Face
        } else {
            Surface::Miss
        }
    }

    /// No ray of the block meets plate `k` (inside its rectangle): the corner rays all miss
    /// its plane the same way, or all meet it in a box clear of the plate (the block's hits on
    /// a plane lie in the convex hull of its corners', up to distortion's ~0.01 px bending).
    fn plate_clear(&self, tv: &TargetView, k: usize, cs: &[CornerRays; 4]) -> bool {
        if cs.iter().all(|c| c.planes[k].is_none()) {
            return cs.iter().all(|c| c.receding[k]);
        }
        let mut hits = [PlaneHit {
            t: 0.0,
            x: 0.0,
            y: 0.0,
            band_m: 0.0,
        }; 4];
        for (h, c) in hits.iter_mut().zip(cs) {
            match c.planes[k] {
                Some(p) => *h = p,
                None => return false,
            }
        }
        let margin = 1.25 * hits.iter().map(|h| h.band_m).fold(0.0, f64::max);
        if !margin.is_finite() {
            return false;
        }
        let p = &tv.target.plates[k];
        let below = |f: fn(&PlaneHit) -> f64, lim: f64| hits.iter().all(|h| f(h) + margin < lim);
        let above = |f: fn(&PlaneHit) -> f64, lim: f64| hits.iter().all(|h| f(h) - margin > lim);
        below(|h| h.x, p.x_range_m[0])
            || above(|h| h.x, p.x_range_m[1])
            || below(|h| h.y, p.y_range_m[0])
            || above(|h| h.y, p.y_range_m[1])
    }

    /// The block's constant albedo, if its corners prove one (see `shade_by_blocks`).
    fn classify_block(&self, cs: &[CornerRays; 4]) -> Option<f64> {
        let surface = self.corner_surface(&cs[0]);
        if cs[1..].iter().any(|c| self.corner_surface(c) != surface) {
            return None;
        }
        match surface {
            Surface::Miss => {
                // Only a target-only frame can prove a miss (a face that ends in view, at its
                // bow's reach or horizon, is shaded pixel by pixel).
                if self.face.is_some() {
                    return None;
                }
                let tv = self.target.as_ref()?;
                (0..2).all(|k| self.plate_clear(tv, k, cs)).then_some(0.0)
            }
            Surface::Face => {
                let fv = self.face.as_ref()?;
                if let Some(tv) = &self.target
                    && !(0..2).all(|k| self.plate_clear(tv, k, cs))
                {
                    return None;
                }
                let mut faces = [None; 4];
                for (f, c) in faces.iter_mut().zip(cs) {
                    *f = c.face;
                }
                self.uniform_albedo(fv, &faces)
            }
            Surface::Plate(k) => {
                let tv = self.target.as_ref()?;
                if !self.plate_clear(tv, 1 - k, cs) {
                    return None;
                }
                let mut hits = [PlaneHit {
                    t: 0.0,
                    x: 0.0,
                    y: 0.0,
                    band_m: 0.0,
                }; 4];
                for (h, c) in hits.iter_mut().zip(cs) {
                    *h = c.planes[k]?;
                    // The face well behind the plate at every corner (both depths are smooth
                    // across a block).
                    if c.face_t.partial_cmp(&(h.t + 1e-3)) != Some(Ordering::Greater) {
                        return None;
                    }
                }
                self.target_block_albedo(tv, k, &hits)
            }
        }
    }

    /// Albedo of a block whose corners all see plate `k`: the plate, or one dot's inside, when
    /// every pixel is clear of the plate's rim and of every dot edge by the clearance.
    fn target_block_albedo(&self, tv: &TargetView, k: usize, hits: &[PlaneHit; 4]) -> Option<f64> {
        let band_max = hits.iter().map(|h| h.band_m).fold(0.0, f64::max);
        let band_min = hits.iter().map(|h| h.band_m).fold(f64::INFINITY, f64::min);
        if band_max.is_nan() || band_max > 1.1 * band_min {
            return None;
        }
        let clearance = 1.25 * band_max;
        let target = tv.target;
        let p = &target.plates[k];
        let inside_plate = hits.iter().all(|h| {
            h.x >= p.x_range_m[0] + clearance
                && h.x <= p.x_range_m[1] - clearance
                && h.y >= p.y_range_m[0] + clearance
                && h.y <= p.y_range_m[1] - clearance
        });
        if !inside_plate {
            return None;
        }
        let lo = [
            hits.iter().map(|h| h.x).fold(f64::INFINITY, f64::min),
            hits.iter().map(|h| h.y).fold(f64::INFINITY, f64::min),
        ];
        let hi = [
            hits.iter().map(|h| h.x).fold(f64::NEG_INFINITY, f64::max),
            hits.iter().map(|h| h.y).fold(f64::NEG_INFINITY, f64::max),
        ];
        let r = 0.5 * target.dot_diameter_m;
        for d in target.dots.iter().filter(|d| d.plate == k) {
            let inner = r - clearance;
            let all_inside = inner > 0.0
                && hits
                    .iter()
                    .all(|h| (h.x - d.xy_m[0]).powi(2) + (h.y - d.xy_m[1]).powi(2) < inner * inner);
            if all_inside {
                // The same expression the per-pixel path evaluates at full coverage.
                return Some(target.plate_albedo + (target.dot_albedo - target.plate_albedo) * 1.0);
            }
            let dx = (lo[0] - d.xy_m[0]).max(0.0).max(d.xy_m[0] - hi[0]);
            let dy = (lo[1] - d.xy_m[1]).max(0.0).max(d.xy_m[1] - hi[1]);
            if dx * dx + dy * dy <= (r + clearance) * (r + clearance) {
                return None;
            }
        }
        Some(target.plate_albedo)
    }

    /// The one albedo every pixel of a block gets, if provable from its corners; `None` when
    /// the block needs shading pixel by pixel.
    ///
    /// The per-pixel path gives a constant wherever a pixel is more than its band from every
    /// edge. The block keeps `1.25 × (largest corner band)` from every edge: the band varies
    /// by well under 10 % across a block (checked: else per pixel), and the block's hits lie
    /// in the corners' convex hull up to second-order terms of ~0.01 px, far inside the band's
    /// own slack (it bounds the coverage ramp by a factor ≥ 2). Inside a disc: all corners
    /// inside (convexity). Outside a disc: the corners' bounding box clear of it.
    fn uniform_albedo(&self, fv: &FaceView, block: &[Option<Corner>; 4]) -> Option<f64> {
        let mut cs = [Corner {
            x: 0.0,
            y: 0.0,
            band_m: 0.0,
        }; 4];
        for (c, b) in cs.iter_mut().zip(block) {
            *c = (*b)?;
        }
        let band_max = cs.iter().map(|c| c.band_m).fold(0.0, f64::max);
        let band_min = cs.iter().map(|c| c.band_m).fold(f64::INFINITY, f64::min);
        // Near grazing incidence the band changes fast across a block: shade per pixel.
        if band_max > 1.1 * band_min {
            return None;
        }
        let clearance = 1.25 * band_max;
        let lo = [
            cs.iter().map(|c| c.x).fold(f64::INFINITY, f64::min),
            cs.iter().map(|c| c.y).fold(f64::INFINITY, f64::min),
        ];
        let hi = [
            cs.iter().map(|c| c.x).fold(f64::NEG_INFINITY, f64::max),
            cs.iter().map(|c| c.y).fold(f64::NEG_INFINITY, f64::max),
        ];
        let box_dist2 = |c: [f64; 2]| {
            let dx = (lo[0] - c[0]).max(0.0).max(c[0] - hi[0]);
            let dy = (lo[1] - c[1]).max(0.0).max(c[1] - hi[1]);
            dx * dx + dy * dy
        };
        let scene = fv.scene;
        // Inside a hole? The corner's hole, as the per-pixel lookup finds it.
        let inside = scene
            .grid
            .candidates(cs[0].x, cs[0].y)
            .iter()
            .find_map(|&k| {
                let hole = &scene.prepared[k as usize];
                let (dx, dy) = (cs[0].x - hole.center_xy_m[0], cs[0].y - hole.center_xy_m[1]);
                (dx * dx + dy * dy < hole.rim.min_radius_m().powi(2)).then_some(hole)
            });
        match inside {
            None => {
                // Plate: every nearby rim at least the clearance beyond the block.
                let lo_q = [lo[0] - clearance, lo[1] - clearance];
                let hi_q = [hi[0] + clearance, hi[1] + clearance];
                for k in scene.grid.candidates_in_rect(lo_q, hi_q) {
                    let hole = &scene.prepared[k as usize];
                    let reach = hole.rim.max_radius_m() + clearance;
                    if box_dist2(hole.center_xy_m) <= reach * reach {
                        return None;
                    }
                }
                Some(scene.materials.plate_albedo)
            }
            Some(hole) => {
                let rho = |c: &Corner| (c.x - hole.center_xy_m[0]).hypot(c.y - hole.center_xy_m[1]);
                let rho0 = rho(&cs[0]);
                // Region j ≥ 1: inside the rim and the first j − 1 inner edges.
                let mut j = 1;
                while j - 1 < hole.inner_count && rho0 < hole.inner_radii_m[j - 1] {
                    j += 1;
                }
                let r_out = if j == 1 {
                    hole.rim.min_radius_m()
                } else {
                    hole.inner_radii_m[j - 2]
                };
                if cs.iter().any(|c| rho(c) >= r_out - clearance) {
                    return None;
                }
                if j - 1 < hole.inner_count {
                    let r_in = hole.inner_radii_m[j - 1] + clearance;
                    if box_dist2(hole.center_xy_m) <= r_in * r_in {
                        return None;
                    }
                }
                Some(hole.albedos[j])
            }
        }
    }

    /// Albedo seen through pixel (u, v): the nearest surface's, anti-aliased; 0 for a miss.
    #[inline]
    fn shade_pixel(&self, u: usize, v: usize) -> f64 {
        let dir = self.rays.direction_in_camera(u, v);
        let mut face_hit: Option<(FaceHit, Ray)> = None;
        if let Some(fv) = &self.face {
            let ray = Ray::from_camera(&fv.rotation, &fv.origin, &dir);
            face_hit = fv.hit(&ray).map(|h| (h, ray));
        }
        if let Some(tv) = &self.target {
            let ray = Ray::from_camera(&tv.rotation, &tv.origin, &dir);
            let t_max = face_hit.as_ref().map_or(f64::INFINITY, |(h, _)| h.t);
            if let Some((plate, t)) = tv.nearest_plate(&ray, t_max) {
                return self.shade_target(tv, plate, t, &ray, u, v);
            }
        }
        match (&self.face, face_hit) {
            (Some(fv), Some((hit, ray))) => self.shade_face(fv, &hit, &ray, u, v),
            _ => 0.0,
        }
    }

    /// Band (m) beyond which an edge is certainly more than the coverage ramp away from the
    /// pixel: `t·|∂d/∂px|max·(1 + 1/cos incidence)` bounds the hit's motion per pixel.
    #[inline]
    fn band_m(&self, t: f64, normal: &Vector3<f64>, direction: &Vector3<f64>) -> f64 {
        let nd = normal.dot(direction).abs();
        let nn_dd = (normal.norm_squared() * direction.norm_squared()).sqrt();
        if nd < 1e-6 * nn_dd {
            return f64::INFINITY;
        }
        t * self.px_angle_max * (1.0 + nn_dd / nd)
    }

    /// Footprint of pixel (u, v): its neighbours' rays (u+1, v) and (u, v+1), in the scene
    /// frame given by `rotation`/`origin`, met on the tangent plane at `point`.
    #[inline]
    fn footprint(
        &self,
        rotation: &Matrix3<f64>,
        origin: &Vector3<f64>,
        point: &Vector3<f64>,
        normal: &Vector3<f64>,
        u: usize,
        v: usize,
    ) -> Option<Footprint> {
        let ru = Ray::from_camera(rotation, origin, &self.rays.direction_in_camera(u + 1, v));
        let rv = Ray::from_camera(rotation, origin, &self.rays.direction_in_camera(u, v + 1));
        let pu = intersect_tangent_plane(&ru, point, normal)?;
        let pv = intersect_tangent_plane(&rv, point, normal)?;
        Some([
            [pu.x - point.x, pu.y - point.y],
            [pv.x - point.x, pv.y - point.y],
        ])
    }

    fn shade_face(&self, fv: &FaceView, hit: &FaceHit, ray: &Ray, u: usize, v: usize) -> f64 {
        let scene = fv.scene;
        let (x, y) = (hit.point.x, hit.point.y);
        for &k in scene.grid.candidates(x, y) {
            let hole = &scene.prepared[k as usize];
            let (dx, dy) = (x - hole.center_xy_m[0], y - hole.center_xy_m[1]);
            let rho2 = dx * dx + dy * dy;
            if rho2 > hole.bound_r2 {
                continue;
            }
            // The normal is needed only near holes: evaluate the gradient here, not per pixel.
            let gradient = scene
                .prepared_face
                .eval(x, y)
                .map_or([0.0, 0.0], |(_, g, _)| g);
            let normal = Vector3::new(-gradient[0], -gradient[1], 1.0);
            let band = self.band_m(hit.t, &normal, &ray.direction);
            let mut fp_cache: Option<Option<Footprint>> = None;
            let mut footprint = || {
                *fp_cache.get_or_insert_with(|| {
                    self.footprint(&fv.rotation, &fv.origin, &hit.point, &normal, u, v)
                })
            };
            return shade_disc(hole, dx, dy, rho2, band, &mut footprint);
        }
        scene.materials.plate_albedo
    }

    fn shade_target(
        &self,
        tv: &TargetView,
        plate: usize,
        t: f64,
        ray: &Ray,
        u: usize,
        v: usize,
    ) -> f64 {
        let target = tv.target;
        let point = ray.at(t);
        let r = 0.5 * target.dot_diameter_m;
        let normal = Vector3::new(0.0, 0.0, 1.0);
        let band = self.band_m(t, &normal, &ray.direction);
        for d in target.dots.iter().filter(|d| d.plate == plate) {
            let (dx, dy) = (point.x - d.xy_m[0], point.y - d.xy_m[1]);
            let rho2 = dx * dx + dy * dy;
            if rho2 > (r + band) * (r + band) {
                continue;
            }
            let rho = rho2.sqrt();
            let s = rho - r;
            let c = if s > band {
                0.0
            } else if s < -band {
                1.0
            } else {
                let (nx, ny) = if rho > 1e-12 {
                    (dx / rho, dy / rho)
                } else {
                    (1.0, 0.0)
                };
                match self.footprint(&tv.rotation, &tv.origin, &point, &normal, u, v) {
                    Some(fp) => edge_coverage(s, [nx, ny], &fp),
                    None => hard(s),
                }
            };
            return target.plate_albedo + (target.dot_albedo - target.plate_albedo) * c;
        }
        target.plate_albedo
    }

    /// Area centroid (px) of the image of a closed curve given as camera-frame points over
    /// angle, sampled densely; `None` if any sample fails to project.
    fn projected_centroid(
        &self,
        point_in_camera: impl Fn(f64) -> Option<Point3<f64>>,
    ) -> Option<[f64; 2]> {
        const N: usize = 256;
        let mut poly = Vec::with_capacity(N);
        for j in 0..N {
            let th = std::f64::consts::TAU * j as f64 / N as f64;
            let p = point_in_camera(th).filter(|p| p.z > 0.0)?;
            let q = self.intrinsics.project(&p)?;
            poly.push([q.x, q.y]);
        }
        polygon_centroid(&poly)
    }

    /// Whether a surface point (camera frame, `z > 0`) is hidden: some surface is met before
    /// it along its ray (the ray parameter there is the depth `z`). A point on the face is
    /// tested against the target only; a target point against the other plate and the face.
    fn hidden(&self, point_in_camera: &Point3<f64>, on_face: bool) -> bool {
        let dir = point_in_camera.coords / point_in_camera.z;
        let t_own = point_in_camera.z * (1.0 - 1e-9);
        let by_target = self.target.as_ref().is_some_and(|tv| {
            let ray = Ray::from_camera(&tv.rotation, &tv.origin, &dir);
            tv.nearest_plate(&ray, t_own).is_some()
        });
        let by_face = !on_face
            && self.face.as_ref().is_some_and(|fv| {
                let ray = Ray::from_camera(&fv.rotation, &fv.origin, &dir);
                fv.hit(&ray).is_some_and(|hit| hit.t < t_own)
            });
        by_target || by_face
    }

    /// Truth of the holes in view (face present), in `holes()` order.
    fn holes_in_view(&self) -> Vec<HoleInView> {
        let Some(fv) = &self.face else {
            return Vec::new();
        };
        let scene = fv.scene;
        let (w, h) = (self.width as f64, self.height as f64);
        let px_per_unit = self.intrinsics.f_mm
            / self.intrinsics.pixel_size_mm[0].min(self.intrinsics.pixel_size_mm[1])
            * self.intrinsics.sx.max(1.0);
        let inside = |x: f64, y: f64| x >= -0.5 && x <= w - 0.5 && y >= -0.5 && y <= h - 0.5;
        let mut out = Vec::new();
        for (hole, prep) in scene.holes.iter().zip(&scene.prepared) {
            let [cx, cy] = hole.center_xy_m;
            let Some((z, g, _)) = scene.prepared_face.eval(cx, cy) else {
                continue;
            };
            let c3 = Point3::new(cx, cy, z);
            let pc = fv.camera_from_tubesheet * c3;
            if pc.z <= 0.0 {
                continue;
            }
            let d = c3.coords - fv.origin;
            if d.z - g[0] * d.x - g[1] * d.y <= 0.0 {
                continue; // the face is seen from behind there
            }
            let Some(centre_px) = self.intrinsics.project(&pc) else {
                continue;
            };
            let r_est = 2.0 * px_per_unit * prep.rim.max_radius_m() / pc.z + 2.0;
            if centre_px.x < -0.5 - r_est
                || centre_px.x > w - 0.5 + r_est
                || centre_px.y < -0.5 - r_est
                || centre_px.y > h - 0.5 + r_est
            {
                continue;
            }
            let (mut any_inside, mut any_outside) = (inside(centre_px.x, centre_px.y), false);
            let (mut r_sum, mut r_count) = (0.0, 0usize);
            let mut occluded = self.hidden(&pc, true);
            for j in 0..TRUTH_RIM_SAMPLES {
                let th = std::f64::consts::TAU * j as f64 / TRUTH_RIM_SAMPLES as f64;
                let r = prep.rim.radius_m(th);
                let (x, y) = (cx + r * th.cos(), cy + r * th.sin());
                let in_camera = scene
                    .prepared_face
                    .eval(x, y)
                    .map(|(z, _, _)| fv.camera_from_tubesheet * Point3::new(x, y, z))
                    .filter(|p| p.z > 0.0);
                if let Some(p) = &in_camera {
                    occluded = occluded || self.hidden(p, true);
                }
                match in_camera.and_then(|p| self.intrinsics.project(&p)) {
                    Some(p) => {
                        if inside(p.x, p.y) {
                            any_inside = true;
                        } else {
                            any_outside = true;
                        }
                        r_sum += (p - centre_px).norm();
                        r_count += 1;
                    }
                    None => any_outside = true,
                }
            }
            if !any_inside || r_count == 0 {
                continue;
            }
            let r_mean = prep.rim.mean_radius_m();
            let ellipse = self.projected_centroid(|th| {
                let (x, y) = (cx + r_mean * th.cos(), cy + r_mean * th.sin());
                let (z, _, _) = scene.prepared_face.eval(x, y)?;
                Some(fv.camera_from_tubesheet * Point3::new(x, y, z))
            });
            let ellipse = ellipse.unwrap_or([centre_px.x, centre_px.y]);
            out.push(HoleInView {
                row: hole.row,
                col: hole.col,
                x_px: centre_px.x,
                y_px: centre_px.y,
                r_px: r_sum / r_count as f64,
                ellipse_x_px: ellipse[0],
                ellipse_y_px: ellipse[1],
                partial: any_outside,
                occluded,
            });
        }
        out
    }

    /// Truth of the target dots in view (target present), in `dots` order.
    fn dots_in_view(&self) -> Vec<DotInView> {
        let Some(tv) = &self.target else {
            return Vec::new();
        };
        let (w, h) = (self.width as f64, self.height as f64);
        let inside = |x: f64, y: f64| x >= -0.5 && x <= w - 0.5 && y >= -0.5 && y <= h - 0.5;
        let r = 0.5 * tv.target.dot_diameter_m;
        let mut out = Vec::new();
        for (index, dot) in tv.target.dots.iter().enumerate() {
            let Some(c) = tv.target.dot_center_in_target_m(index) else {
                continue;
            };
            if tv.origin.z <= c[2] {
                continue; // the plate is seen from behind
            }
            let pc = tv.camera_from_target * Point3::new(c[0], c[1], c[2]);
            if pc.z <= 0.0 {
                continue;
            }
            let Some(centre_px) = self.intrinsics.project(&pc) else {
                continue;
            };
            let (mut any_inside, mut any_outside) = (inside(centre_px.x, centre_px.y), false);
            let (mut r_sum, mut r_count) = (0.0, 0usize);
            let mut occluded = self.hidden(&pc, false);
            for j in 0..TRUTH_RIM_SAMPLES {
                let th = std::f64::consts::TAU * j as f64 / TRUTH_RIM_SAMPLES as f64;
                let p = tv.camera_from_target
                    * Point3::new(c[0] + r * th.cos(), c[1] + r * th.sin(), c[2]);
                occluded = occluded || (p.z > 0.0 && self.hidden(&p, false));
                match (p.z > 0.0).then(|| self.intrinsics.project(&p)).flatten() {
                    Some(q) => {
                        if inside(q.x, q.y) {
                            any_inside = true;
                        } else {
                            any_outside = true;
                        }
                        r_sum += (q - centre_px).norm();
                        r_count += 1;
                    }
                    None => any_outside = true,
                }
            }
            if !any_inside || r_count == 0 {
                continue;
            }
            let ellipse = self
                .projected_centroid(|th| {
                    Some(
                        tv.camera_from_target
                            * Point3::new(c[0] + r * th.cos(), c[1] + r * th.sin(), c[2]),
                    )
                })
                .unwrap_or([centre_px.x, centre_px.y]);
            out.push(DotInView {
                index,
                plate: dot.plate,
                center_in_target_m: c,
                x_px: centre_px.x,
                y_px: centre_px.y,
                r_px: r_sum / r_count as f64,
                ellipse_x_px: ellipse[0],
                ellipse_y_px: ellipse[1],
                partial: any_outside,
                occluded,
            });
        }
        out
    }
}

/// Area centroid of a closed polygon (shoelace formula); `None` when degenerate.
fn polygon_centroid(points: &[[f64; 2]]) -> Option<[f64; 2]> {
    let n = points.len();
    let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
    // Relative to the first vertex, for precision.
    let [x0, y0] = *points.first()?;
    for i in 0..n {
        let [xa, ya] = points[i];
        let [xb, yb] = points[(i + 1) % n];
        let (xa, ya, xb, yb) = (xa - x0, ya - y0, xb - x0, yb - y0);
        let cross = xa * yb - xb * ya;
        a2 += cross;
        cx += (xa + xb) * cross;
        cy += (ya + yb) * cross;
    }
    (a2.abs() > 1e-12).then(|| [x0 + cx / (3.0 * a2), y0 + cy / (3.0 * a2)])
}

/// Coverage 0 or 1 by the sign of the signed distance (no footprint available).
#[inline]
fn hard(s: f64) -> f64 {
    if s < 0.0 { 1.0 } else { 0.0 }
}

/// Box-filter coverage of an edge with signed distance `s_m` (m, positive outside) and scene
/// gradient `grad_xy` of that distance, through the pixel footprint: the pixel-space gradient
/// is `g = (J_u·∇s, J_v·∇s)`, the distance in pixels `s_m/|g|`.
#[inline]
fn edge_coverage(s_m: f64, grad_xy: [f64; 2], fp: &Footprint) -> f64 {
    let gu = fp[0][0] * grad_xy[0] + fp[0][1] * grad_xy[1];
    let gv = fp[1][0] * grad_xy[0] + fp[1][1] * grad_xy[1];
    let gn = (gu * gu + gv * gv).sqrt();
    if gn.partial_cmp(&1e-15) != Some(Ordering::Greater) {
        return hard(s_m);
    }
    box_coverage(s_m / gn, gu / gn, gv / gn)
}

/// Albedo of a pixel whose hit lies at `(dx, dy)` (m) from a hole's drilled centre, inside
/// the hole's bounding disc: the nested edges (frayed rim, then plug / sleeve circles) each
/// contribute `(inner albedo − outer albedo) × coverage`.
#[inline]
fn shade_disc(
    hole: &PreparedHole,
    dx: f64,
    dy: f64,
    rho2: f64,
    band: f64,
    footprint: &mut dyn FnMut() -> Option<Footprint>,
) -> f64 {
    let a = &hole.albedos;
    // Well inside the rim and clear of every inner edge: no square root needed.
    let inner_clear = hole.rim.min_radius_m() - band;
    if inner_clear > 0.0 && rho2 < inner_clear * inner_clear {
        let mut region = 0;
        while region < hole.inner_count {
            let r_out = hole.inner_radii_m[region] + band;
            if rho2 > r_out * r_out {
                break;
            }
            let r_in = hole.inner_radii_m[region] - band;
            if r_in > 0.0 && rho2 < r_in * r_in {
                region += 1;
            } else {
                region = usize::MAX;
                break;
            }
        }
        if region != usize::MAX {
            return a[region + 1];
        }
    }
    let rho = rho2.sqrt();
    let inv_rho = if rho > 1e-12 { 1.0 / rho } else { 0.0 };
    let (nx, ny) = if rho > 1e-12 {
        (dx * inv_rho, dy * inv_rho)
    } else {
        (1.0, 0.0)
    };
    let c_rim = if rho < hole.rim.min_radius_m() - band {
        1.0
    } else if rho > hole.rim.max_radius_m() + band {
        0.0
    } else {
        let (r, slope) = hole.rim.radius_and_slope(dy.atan2(dx));
        let s = rho - r;
        // ∇(ρ − r(θ)) = n − (r′/ρ)·t̂, t̂ = (−ny, nx).
        let k = slope * inv_rho;
        let grad = [nx + k * ny, ny - k * nx];
        let reach = band * (1.0 + k * k).sqrt();
        if s > reach {
            0.0
        } else if s < -reach {
            1.0
        } else {
            match footprint() {
                Some(fp) => edge_coverage(s, grad, &fp),
                None => hard(s),
            }
        }
    };
    let mut albedo = a[0] + (a[1] - a[0]) * c_rim;
    if c_rim == 0.0 {
        return albedo;
    }
    for i in 0..hole.inner_count {
        let s = rho - hole.inner_radii_m[i];
        let c = if s > band {
            0.0
        } else if s < -band {
            1.0
        } else {
            match footprint() {
                Some(fp) => edge_coverage(s, [nx, ny], &fp),
                None => hard(s),
            }
        };
        if c == 0.0 {
            break;
        }
        albedo += (a[i + 2] - a[i + 1]) * c;
    }
    albedo
}
