//! Vision: tubesheet hole localisation to sub-pixel accuracy (the report's section 6.2,
//! "Vision Sensing": edges → scene coordinates → Hough → model update), plus the robust
//! circle refinement and covariance the report did not have.
//!
//! Owns: the edge detector ([`canny`]), the circle Hough transform (`hough`), the robust
//! circle fit (`circle`), hole-status classification (open / plugged / sleeved, from the
//! interior intensity profile) and matching of found holes to predicted ones ([`matching`]).
//! The seeded synthetic tubesheet views the pipeline's tests and benchmark run on are the
//! simulator's.
//!
//! Two modes share one pipeline:
//! - image mode ([`detect_holes_image`]): everything in pixels, (0,0) the centre of the
//!   top-left pixel, x right, y down. A hole on a tilted plane is an ellipse in the image, so
//!   this mode's centre carries a perspective bias of about r²·tanθ/Z (see the crate README);
//! - plane mode ([`detect_holes_plane`]): edge points are undistorted and intersected with the
//!   tubesheet plane z = 0 of the `plane` frame (metres) through the Tsai camera
//!   ([`crate::engine::camera::TsaiIntrinsics`]) and a caller-given `plane_from_camera` isometry
//!   (metres); the Hough transform and the fit run in plane coordinates, where holes are true
//!   circles, and give centres and 2×2 covariances in metres.
//!
//! Pure: no I/O, no clock, no global state. Polarity: holes darker than the plate by default;
//! [`Polarity::BrightHoles`] inverts the grey levels first.

pub mod canny;
pub(crate) mod circle;
pub(crate) mod hough;
pub mod matching;
pub mod update;

use nalgebra::{Isometry3, Matrix2, Point2, Point3};

use crate::engine::camera::TsaiIntrinsics;
pub use canny::{CannyParams, EdgePoint, EdgeStats, Thresholds, detect_edges, detect_edges_with};
pub use matching::{HoleMatch, MatchOutcome, MatchParams, PredictedHole, Refusal, match_holes};

/// Errors of the vision area.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VisionError {
    /// The image has no pixels.
    #[error("image has zero size: width {width}, height {height}")]
    EmptyImage {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
    },
    /// The pixel buffer does not hold width × height bytes.
    #[error("image buffer holds {len} bytes but width {width} × height {height} needs {expected}")]
    BufferLength {
        /// Bytes given.
        len: usize,
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// Bytes needed.
        expected: usize,
    },
    /// The radius search range is empty, negative, non-finite or too wide.
    #[error("radius range invalid: min {min} and max {max} ({reason})")]
    RadiusRange {
        /// Minimum radius, working units.
        min: f64,
        /// Maximum radius, working units.
        max: f64,
        /// What is wrong.
        reason: &'static str,
    },
    /// A numeric parameter is NaN, infinite or out of its range.
    #[error("parameter {name} = {value}: {reason}")]
    BadParameter {
        /// Parameter name.
        name: &'static str,
        /// Value given.
        value: f64,
        /// What is wrong.
        reason: &'static str,
    },
    /// The camera's image size differs from the image's.
    #[error(
        "camera image size {camera_width}×{camera_height} differs from the image {width}×{height}"
    )]
    CameraImageMismatch {
        /// Camera model width, pixels.
        camera_width: u32,
        /// Camera model height, pixels.
        camera_height: u32,
        /// Image width, pixels.
        width: usize,
        /// Image height, pixels.
        height: usize,
    },
    /// The tubesheet plane is not in front of the camera along the optical axis.
    #[error(
        "tubesheet plane not in front of the camera: optical-axis ray meets it at distance {distance_m} m"
    )]
    PlaneNotInView {
        /// Signed distance along the optical axis to the plane, metres (≤ 0 or NaN when
        /// behind or parallel).
        distance_m: f64,
    },
}

/// Reusable image-sized buffers of the detector. A camera loop keeps one and passes it to the
/// `_with` functions so successive images of one size allocate nothing large; the plain
/// functions make a fresh one per call. Holds no results: outputs never depend on what a
/// workspace held before.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    tmp: Vec<f32>,
    padded: Vec<f32>,
    smooth: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    mag: Vec<f32>,
    offset: Vec<f32>,
    state: Vec<u8>,
    acc: Vec<u32>,
    sum: Vec<u32>,
}

/// A borrowed 8-bit grayscale image, row-major, validated.
#[derive(Debug, Clone, Copy)]
pub struct GrayImage<'a> {
    width: usize,
    height: usize,
    pixels: &'a [u8],
}

impl<'a> GrayImage<'a> {
    /// Wraps a buffer of `width × height` bytes, row-major. Errors on zero size or a length
    /// mismatch.
    pub fn new(width: usize, height: usize, pixels: &'a [u8]) -> Result<Self, VisionError> {
        if width == 0 || height == 0 {
            return Err(VisionError::EmptyImage { width, height });
        }
        let expected = width.checked_mul(height).ok_or(VisionError::BufferLength {
            len: pixels.len(),
            width,
            height,
            expected: usize::MAX,
        })?;
        if pixels.len() != expected {
            return Err(VisionError::BufferLength {
                len: pixels.len(),
                width,
                height,
                expected,
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }
    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row-major pixels.
    pub fn pixels(&self) -> &'a [u8] {
        self.pixels
    }
    /// Bilinear grey level at a sub-pixel position (polarity-adjusted); `None` outside
    /// `[0, w−1] × [0, h−1]`.
    fn sample(&self, x: f64, y: f64, invert: bool) -> Option<f64> {
        let (w, h) = (self.width, self.height);
        if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let p = |xx: usize, yy: usize| {
            let v = self.pixels[yy * w + xx] as f64;
            if invert { 255.0 - v } else { v }
        };
        let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
        let bot = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
        Some(top * (1.0 - fy) + bot * fy)
    }
}

/// Which holes are sought: darker or brighter than the plate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Polarity {
    /// Holes darker than the plate (front lighting; the scenario's case).
    #[default]
    DarkHoles,
    /// Holes brighter than the plate (lit from behind).
    BrightHoles,
}

/// What a found hole looks like inside.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum HoleStatus {
    /// Uniformly dark inside: an open tube, usable as a docking target.
    Open,
    /// A uniform lighter disc inside the dark rim: a plug. Not a hole centre to dock on.
    Plugged,
    /// A bright annulus inside the hole around a smaller dark centre: a sleeve.
    Sleeved,
}

/// Parameters shared by both modes (everything but the radius range).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoleSearchParams {
    /// Edge detector.
    pub canny: CannyParams,
    /// Hole polarity.
    pub polarity: Polarity,
    /// Minimum fraction of the visible circumference (4° bins) holding inlier edge points.
    pub min_support: f64,
    /// Minimum visible arc, radians, for a hole cut by the image border to be reported.
    pub min_partial_arc_rad: f64,
    /// Largest angle between an edge point's gradient and the radial direction for it to
    /// count for a circle, radians.
    pub direction_tolerance_rad: f64,
    /// Minimum grey-level difference between the plate around a hole and its darkest ring.
    pub min_contrast_grey: f64,
    /// Interior level, as a fraction of the hole contrast above the darkest level, beyond
    /// which a hole is plugged or sleeved rather than open.
    pub not_open_level: f64,
    /// Most Hough peaks examined.
    pub max_candidates: usize,
    /// Largest RMS radial residual of a hole's inlier edge points, in pixels (plane mode
    /// converts it at the image-centre scale). A frayed rim in full view stays below ~0.8 px;
    /// on the simulator's notched rims next to the image border (fewer points, notches
    /// weighing more) it reached 1.31 px, so the gate is 1.5 px (1.2 px lost those holes); a
    /// fit dragged off by a scratch or a neighbour exceeds it.
    pub max_rms_residual_px: f64,
    /// Edge points per independent error for the covariance (the smoothing correlates
    /// neighbours); `None` gives `σ` of the edge detector (in pixels; with it the normalised
    /// error on the synthetic benchmark stays below its χ²(2) mean, i.e. conservative).
    pub correlated_points: Option<f64>,
}

impl Default for HoleSearchParams {
    fn default() -> Self {
        Self {
            canny: CannyParams::default(),
            polarity: Polarity::DarkHoles,
            min_support: 0.6,
            min_partial_arc_rad: std::f64::consts::PI,
            direction_tolerance_rad: 0.6,
            min_contrast_grey: 12.0,
            not_open_level: 0.2,
            max_candidates: 32,
            max_rms_residual_px: 1.5,
            correlated_points: None,
        }
    }
}

impl HoleSearchParams {
    fn validate(&self) -> Result<(), VisionError> {
        self.canny.validate()?;
        let checks: [(&'static str, f64, f64, f64); 6] = [
            (
                "search.max_rms_residual_px",
                self.max_rms_residual_px,
                0.0,
                100.0,
            ),
            ("search.min_support", self.min_support, 0.0, 1.0),
            (
                "search.min_partial_arc_rad",
                self.min_partial_arc_rad,
                0.0,
                std::f64::consts::TAU,
            ),
            (
                "search.direction_tolerance_rad",
                self.direction_tolerance_rad,
                0.0,
                std::f64::consts::FRAC_PI_2,
            ),
            (
                "search.min_contrast_grey",
                self.min_contrast_grey,
                0.0,
                255.0,
            ),
            ("search.not_open_level", self.not_open_level, 0.0, 1.0),
        ];
        for (name, v, lo, hi) in checks {
            if !v.is_finite() || v < lo || v > hi {
                return Err(VisionError::BadParameter {
                    name,
                    value: v,
                    reason: "must be finite and within its range",
                });
            }
        }
        if self.max_candidates == 0 || self.max_candidates > 1000 {
            return Err(VisionError::BadParameter {
                name: "search.max_candidates",
                value: self.max_candidates as f64,
                reason: "must be in [1, 1000]",
            });
        }
        if let Some(c) = self.correlated_points
            && (!c.is_finite() || !(1.0..=100.0).contains(&c))
        {
            return Err(VisionError::BadParameter {
                name: "search.correlated_points",
                value: c,
                reason: "must be finite and in [1, 100]",
            });
        }
        Ok(())
    }
}

/// Image-mode parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageDetectParams {
    /// Smallest hole radius sought, pixels.
    pub radius_min_px: f64,
    /// Largest hole radius sought, pixels.
    pub radius_max_px: f64,
    /// Everything else.
    pub search: HoleSearchParams,
}

impl Default for ImageDetectParams {
    /// 45–95 px: the scenario's holes (r ≈ 65–70 px at 150 mm) with room for standoffs from
    /// about 105 to 210 mm.
    fn default() -> Self {
        Self {
            radius_min_px: 45.0,
            radius_max_px: 95.0,
            search: HoleSearchParams::default(),
        }
    }
}

/// Plane-mode parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlaneDetectParams {
    /// Smallest hole radius sought, metres.
    pub radius_min_m: f64,
    /// Largest hole radius sought, metres.
    pub radius_max_m: f64,
    /// Everything else.
    pub search: HoleSearchParams,
}

impl Default for PlaneDetectParams {
    /// The scenario's 19.05 mm holes, radius 9.525 mm, searched within ±12 %.
    fn default() -> Self {
        Self {
            radius_min_m: 0.0084,
            radius_max_m: 0.0107,
            search: HoleSearchParams::default(),
        }
    }
}

/// A hole found in image mode (pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageHole {
    /// Centre of the best-fit image circle, pixels.
    pub centre_px: Point2<f64>,
    /// Radius, pixels.
    pub radius_px: f64,
    /// Covariance of the centre, pixels².
    pub centre_cov_px2: Matrix2<f64>,
    /// Fraction of the whole circumference (4° bins) holding inlier edge points.
    pub score: f64,
    /// Cut by the image border.
    pub partial: bool,
    /// Arc inside the image, radians.
    pub visible_arc_rad: f64,
    /// Open, plugged or sleeved.
    pub status: HoleStatus,
    /// Weighted RMS of the inlier radial residuals, pixels.
    pub rms_residual_px: f64,
    /// Inlier edge points used by the fit.
    pub inliers: usize,
}

/// A hole found in plane mode (tubesheet-plane metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneHole {
    /// Centre in the plane frame (z = 0), metres.
    pub centre_in_plane_m: Point2<f64>,
    /// Radius, metres.
    pub radius_m: f64,
    /// Covariance of the centre, metres².
    pub centre_cov_m2: Matrix2<f64>,
    /// Fraction of the whole circumference (4° bins) holding inlier edge points.
    pub score: f64,
    /// Cut by the image border.
    pub partial: bool,
    /// Arc inside the image, radians.
    pub visible_arc_rad: f64,
    /// Open, plugged or sleeved.
    pub status: HoleStatus,
    /// Weighted RMS of the inlier radial residuals, metres.
    pub rms_residual_m: f64,
    /// Inlier edge points used by the fit.
    pub inliers: usize,
}

/// A circle found in the working frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct CircleHit {
    fit: circle::CircleFit,
    score: f64,
    partial: bool,
    visible_arc_rad: f64,
    status: HoleStatus,
    inliers: usize,
}

/// How working coordinates map to pixels.
enum Space<'a> {
    Image,
    Plane {
        camera: &'a TsaiIntrinsics,
        camera_from_plane: Isometry3<f64>,
    },
}

impl Space<'_> {
    fn to_pixel(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        match self {
            Space::Image => Some((x, y)),
            Space::Plane {
                camera,
                camera_from_plane,
            } => {
                let p = camera_from_plane * Point3::new(x, y, 0.0);
                camera.project(&p).map(|q| (q.x, q.y))
            }
        }
    }
}

/// The working-frame geometry of one detection run.
struct Spec {
    r_min: f64,
    r_max: f64,
    /// Working units per pixel near the image centre.
    unit_per_px: f64,
}

fn validate_radius(min: f64, max: f64, unit_per_px: f64) -> Result<(), VisionError> {
    if !min.is_finite() || !max.is_finite() {
        return Err(VisionError::RadiusRange {
            min,
            max,
            reason: "not finite",
        });
    }
    if min <= 0.0 || max <= min {
        return Err(VisionError::RadiusRange {
            min,
            max,
            reason: "need 0 < min < max",
        });
    }
    if (max - min) / unit_per_px > 2000.0 || max / unit_per_px > 5000.0 {
        return Err(VisionError::RadiusRange {
            min,
            max,
            reason: "range wider than 2000 px or max above 5000 px",
        });
    }
    Ok(())
}

/// Detects holes in image mode: centres, radii and covariances in pixels. Returns an empty
/// list when the image holds no hole. Errors on invalid parameters.
pub fn detect_holes_image(
    img: &GrayImage<'_>,
    params: &ImageDetectParams,
) -> Result<Vec<ImageHole>, VisionError> {
    detect_holes_image_with(&mut Workspace::default(), img, params)
}

/// [`detect_holes_image`] with caller-kept buffers.
pub fn detect_holes_image_with(
    ws: &mut Workspace,
    img: &GrayImage<'_>,
    params: &ImageDetectParams,
) -> Result<Vec<ImageHole>, VisionError> {
    params.search.validate()?;
    validate_radius(params.radius_min_px, params.radius_max_px, 1.0)?;
    let invert = params.search.polarity == Polarity::BrightHoles;
    let (edges, _) = detect_edges_with(ws, img, &params.search.canny, invert)?;
    let (w, h) = (img.width() as f64, img.height() as f64);
    let points: Vec<hough::WorkPoint> = edges
        .iter()
        .filter(|e| inside(e.x_px, e.y_px, w, h, EDGE_BORDER_PX))
        .map(|e| hough::WorkPoint {
            x: e.x_px,
            y: e.y_px,
            nx: e.nx,
            ny: e.ny,
            weight: circle::density_weight(e.nx, e.ny),
        })
        .collect();
    let spec = Spec {
        r_min: params.radius_min_px,
        r_max: params.radius_max_px,
        unit_per_px: 1.0,
    };
    let hits = find_circles(
        ws,
        img,
        &points,
        &Space::Image,
        &spec,
        &params.search,
        invert,
    );
    Ok(hits
        .into_iter()
        .map(|c| ImageHole {
            centre_px: Point2::new(c.fit.cx, c.fit.cy),
            radius_px: c.fit.r,
            centre_cov_px2: c.fit.centre_cov,
            score: c.score,
            partial: c.partial,
            visible_arc_rad: c.visible_arc_rad,
            status: c.status,
            rms_residual_px: c.fit.rms,
            inliers: c.inliers,
        })
        .collect())
}

fn validate_camera(camera: &TsaiIntrinsics, img: &GrayImage<'_>) -> Result<(), VisionError> {
    let fields = [
        ("camera.f_mm", camera.f_mm, true),
        ("camera.kappa1", camera.kappa1, false),
        ("camera.kappa2", camera.kappa2, false),
        ("camera.sx", camera.sx, true),
        ("camera.center_px[0]", camera.center_px[0], false),
        ("camera.center_px[1]", camera.center_px[1], false),
        ("camera.pixel_size_mm[0]", camera.pixel_size_mm[0], true),
        ("camera.pixel_size_mm[1]", camera.pixel_size_mm[1], true),
    ];
    for (name, v, positive) in fields {
        if !v.is_finite() || (positive && v <= 0.0) {
            return Err(VisionError::BadParameter {
                name,
                value: v,
                reason: if positive {
                    "must be finite and positive"
                } else {
                    "must be finite"
                },
            });
        }
    }
    if camera.image_size[0] as usize != img.width() || camera.image_size[1] as usize != img.height()
    {
        return Err(VisionError::CameraImageMismatch {
            camera_width: camera.image_size[0],
            camera_height: camera.image_size[1],
            width: img.width(),
            height: img.height(),
        });
    }
    Ok(())
}

/// Intersection of a pixel's ray with the plane z = 0 of the plane frame; `None` when the ray
/// is parallel to the plane or meets it behind the camera.
fn pixel_to_plane(
    camera: &TsaiIntrinsics,
    plane_from_camera: &Isometry3<f64>,
    u: f64,
    v: f64,
) -> Option<Point2<f64>> {
    let d = plane_from_camera.rotation * camera.pixel_ray(Point2::new(u, v));
    let o = plane_from_camera.translation.vector;
    if d.z.abs() < 1e-12 {
        return None;
    }
    let s = -o.z / d.z;
    if s.is_nan() || s <= 0.0 || !s.is_finite() {
        return None;
    }
    Some(Point2::new(o.x + s * d.x, o.y + s * d.y))
}

/// Detects holes in plane mode: edge points are undistorted and intersected with the
/// tubesheet plane (z = 0 of the plane frame) through `camera` and `plane_from_camera`
/// (metres); the Hough transform and the circle fit run in plane coordinates. Centres, radii
/// and covariances are in metres. Returns an empty list when no hole is seen. Errors on
/// invalid parameters, a camera whose image size differs from the image's, or a plane not
/// in front of the camera.
pub fn detect_holes_plane(
    img: &GrayImage<'_>,
    camera: &TsaiIntrinsics,
    plane_from_camera: &Isometry3<f64>,
    params: &PlaneDetectParams,
) -> Result<Vec<PlaneHole>, VisionError> {
    detect_holes_plane_with(
        &mut Workspace::default(),
        img,
        camera,
        plane_from_camera,
        params,
    )
}

/// [`detect_holes_plane`] with caller-kept buffers.
pub fn detect_holes_plane_with(
    ws: &mut Workspace,
    img: &GrayImage<'_>,
    camera: &TsaiIntrinsics,
    plane_from_camera: &Isometry3<f64>,
    params: &PlaneDetectParams,
) -> Result<Vec<PlaneHole>, VisionError> {
    params.search.validate()?;
    validate_camera(camera, img)?;
    let pose_ok = plane_from_camera
        .translation
        .vector
        .iter()
        .all(|v| v.is_finite())
        && plane_from_camera
            .rotation
            .coords
            .iter()
            .all(|v| v.is_finite());
    if !pose_ok {
        return Err(VisionError::BadParameter {
            name: "plane_from_camera",
            value: f64::NAN,
            reason: "must be finite",
        });
    }
    // Scale near the image centre; also checks the plane is in view.
    let (cu, cv) = (camera.center_px[0], camera.center_px[1]);
    let axis = plane_from_camera.rotation * nalgebra::Vector3::z();
    let distance_m = -plane_from_camera.translation.vector.z / axis.z;
    let (p0, px, py) = match (
        pixel_to_plane(camera, plane_from_camera, cu, cv),
        pixel_to_plane(camera, plane_from_camera, cu + 1.0, cv),
        pixel_to_plane(camera, plane_from_camera, cu, cv + 1.0),
    ) {
        (Some(a), Some(b), Some(c)) if distance_m > 0.0 => (a, b, c),
        _ => return Err(VisionError::PlaneNotInView { distance_m }),
    };
    let unit_per_px = ((px - p0).norm() * (py - p0).norm()).sqrt();
    if !(unit_per_px > 0.0 && unit_per_px.is_finite()) {
        return Err(VisionError::PlaneNotInView { distance_m });
    }
    validate_radius(params.radius_min_m, params.radius_max_m, unit_per_px)?;
    let invert = params.search.polarity == Polarity::BrightHoles;
    let (edges, _) = detect_edges_with(ws, img, &params.search.canny, invert)?;
    let (w, h) = (img.width() as f64, img.height() as f64);
    let mut points = Vec::with_capacity(edges.len());
    for e in edges
        .iter()
        .filter(|e| inside(e.x_px, e.y_px, w, h, EDGE_BORDER_PX))
    {
        const H: f64 = 0.5;
        let (Some(p), Some(pu), Some(pv)) = (
            pixel_to_plane(camera, plane_from_camera, e.x_px, e.y_px),
            pixel_to_plane(camera, plane_from_camera, e.x_px + H, e.y_px),
            pixel_to_plane(camera, plane_from_camera, e.x_px, e.y_px + H),
        ) else {
            continue;
        };
        // Jacobian plane-from-pixel; normals map by its inverse transpose.
        let j = Matrix2::new(
            (pu.x - p.x) / H,
            (pv.x - p.x) / H,
            (pu.y - p.y) / H,
            (pv.y - p.y) / H,
        );
        let Some(jinv) = j.try_inverse() else {
            continue;
        };
        let n = jinv.transpose() * nalgebra::Vector2::new(e.nx, e.ny);
        let Some(n) = n.try_normalize(1e-300) else {
            continue;
        };
        points.push(hough::WorkPoint {
            x: p.x,
            y: p.y,
            nx: n.x,
            ny: n.y,
            weight: circle::density_weight(e.nx, e.ny),
        });
    }
    let spec = Spec {
        r_min: params.radius_min_m,
        r_max: params.radius_max_m,
        unit_per_px,
    };
    let space = Space::Plane {
        camera,
        camera_from_plane: plane_from_camera.inverse(),
    };
    let hits = find_circles(ws, img, &points, &space, &spec, &params.search, invert);
    Ok(hits
        .into_iter()
        .map(|c| PlaneHole {
            centre_in_plane_m: Point2::new(c.fit.cx, c.fit.cy),
            radius_m: c.fit.r,
            centre_cov_m2: c.fit.centre_cov,
            score: c.score,
            partial: c.partial,
            visible_arc_rad: c.visible_arc_rad,
            status: c.status,
            rms_residual_m: c.fit.rms,
            inliers: c.inliers,
        })
        .collect())
}

/// Distance from the border (pixel-centre coordinates) inside which the edge detector reports
/// no edge point: non-maximum suppression needs the gradient magnitude on both sides, which
/// the Sobel stencil leaves undefined in the outermost pixel row and column, so its points
/// start at pixel 2 less the half-pixel sub-pixel step. Edge points are used up to here: the
/// replicated border of the smoothing does not move the edge of a rim that stays inside the
/// image (a rim 1–3 px from the border is located as well as one far from it), and a rim
/// the border cuts loses nothing measurable (checked by `rim_within_3_px_of_border_found_and_not_partial`;
/// dropping the points within 2σ of the border, as before, discarded a near-border rim's
/// best-placed arc and let its RMS residual exceed the gate, so the hole was lost).
const EDGE_BORDER_PX: f64 = 1.5;

/// The image's extent in pixel-centre coordinates: the outer edges of the border pixels.
const IMAGE_EXTENT_PX: f64 = -0.5;

fn inside(x: f64, y: f64, w: f64, h: f64, margin: f64) -> bool {
    x >= margin && y >= margin && x <= w - 1.0 - margin && y <= h - 1.0 - margin
}

const ARC_BINS: usize = 90;

/// Hough peaks → verified, refined, classified circles, sorted by centre (y, then x).
fn find_circles(
    ws: &mut Workspace,
    img: &GrayImage<'_>,
    points: &[hough::WorkPoint],
    space: &Space<'_>,
    spec: &Spec,
    search: &HoleSearchParams,
    invert: bool,
) -> Vec<CircleHit> {
    let u = spec.unit_per_px;
    let cell = 2.0 * u;
    // A candidate needs the votes of about an eighth of the smallest circle.
    let min_votes = (0.25 * std::f64::consts::PI * spec.r_min / u).max(8.0) as u32;
    let peaks = hough::find_peaks(
        ws,
        points,
        spec.r_min,
        spec.r_max,
        cell,
        min_votes,
        spec.r_min,
        search.max_candidates,
    );
    let mut hits: Vec<CircleHit> = peaks
        .iter()
        .filter_map(|p| verify_peak(img, points, space, spec, search, invert, p.x, p.y))
        .collect();
    // Two peaks may converge on one circle: keep the better-supported one.
    hits.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<CircleHit> = Vec::new();
    for h in hits {
        if kept
            .iter()
            .all(|k| (k.fit.cx - h.fit.cx).hypot(k.fit.cy - h.fit.cy) >= 0.5 * spec.r_min)
        {
            kept.push(h);
        }
    }
    kept.sort_by(|a, b| {
        a.fit
            .cy
            .total_cmp(&b.fit.cy)
            .then(a.fit.cx.total_cmp(&b.fit.cx))
    });
    kept
}

/// Verifies one Hough peak: radius from the histogram of direction-consistent edge points,
/// robust fit on an inlier band that shrinks with the residual scale, support and
/// visibility over the circumference, then the interior profile. `None` when it is no hole.
#[allow(clippy::too_many_arguments)]
fn verify_peak(
    img: &GrayImage<'_>,
    points: &[hough::WorkPoint],
    space: &Space<'_>,
    spec: &Spec,
    search: &HoleSearchParams,
    invert: bool,
    px: f64,
    py: f64,
) -> Option<CircleHit> {
    let u = spec.unit_per_px;
    let cos_tol = search.direction_tolerance_rad.cos();
    let wide = 4.0 * u;
    let (lo, hi) = (spec.r_min - wide, spec.r_max + wide);
    // Direction-consistent points in the annulus (the rounds below only look at these).
    // The Hough peak can be several pixels off on a frayed rim, which smears the radius
    // histogram: first re-centre by Kåsa's fit of the points within 8 px of the dominant
    // radius shell (a box-smoothed histogram finds it despite the smear; the shell keeps out
    // scratches and other structures at other distances).
    let (lo2, hi2) = (lo.max(0.0).powi(2), hi * hi);
    let gather = |cx: f64, cy: f64, out: &mut Vec<hough::WorkPoint>| {
        out.clear();
        for p in points {
            let (dx, dy) = (p.x - cx, p.y - cy);
            let d2 = dx * dx + dy * dy;
            if d2 < lo2 || d2 > hi2 || d2 <= 0.0 {
                continue;
            }
            if p.nx * dx + p.ny * dy < cos_tol * d2.sqrt() {
                continue;
            }
            out.push(*p);
        }
    };
    let nb = ((hi - lo) / u).ceil() as usize + 1;
    let histogram = |cx: f64, cy: f64, local: &[hough::WorkPoint]| {
        let mut hist = vec![0.0; nb];
        for p in local {
            let d = (p.x - cx).hypot(p.y - cy);
            hist[(((d - lo) / u) as usize).min(nb - 1)] += p.weight;
        }
        hist
    };
    let mut local: Vec<hough::WorkPoint> = Vec::new();
    gather(px, py, &mut local);
    let coarse = histogram(px, py, &local);
    let shell = (0..nb)
        .map(|i| {
            coarse[i.saturating_sub(4)..(i + 5).min(nb)]
                .iter()
                .sum::<f64>()
        })
        .enumerate()
        .fold(
            (0, 0.0),
            |best, (i, v)| if v > best.1 { (i, v) } else { best },
        );
    let r_shell = lo + (shell.0 as f64 + 0.5) * u;
    let fp: Vec<circle::FitPoint> = local
        .iter()
        .filter(|p| ((p.x - px).hypot(p.y - py) - r_shell).abs() <= 8.0 * u)
        .map(|p| circle::FitPoint {
            x: p.x,
            y: p.y,
            weight: p.weight,
        })
        .collect();
    let (px, py) = match circle::fit_kasa(&fp) {
        Some((kx, ky, _)) if (kx - px).hypot(ky - py) < 0.25 * spec.r_min => (kx, ky),
        _ => (px, py),
    };
    gather(px, py, &mut local);
    let hist = histogram(px, py, &local);
    let sm: Vec<f64> = (0..nb)
        .map(|i| {
            let a = if i > 0 { hist[i - 1] } else { 0.0 };
            let c = if i + 1 < nb { hist[i + 1] } else { 0.0 };
            a + 2.0 * hist[i] + c
        })
        .collect();
    let best = sm.iter().cloned().fold(0.0, f64::max);
    if best <= 0.0 {
        return None;
    }
    // The largest concentric circle with at least half the best support: a sleeve's dark
    // centre must not win over the hole's own rim.
    let mut pick = None;
    for i in (0..nb).rev() {
        let left = if i > 0 { sm[i - 1] } else { 0.0 };
        let right = if i + 1 < nb { sm[i + 1] } else { 0.0 };
        if sm[i] >= 0.5 * best && sm[i] >= left && sm[i] >= right {
            pick = Some(i);
            break;
        }
    }
    let pick = pick?;
    let r0 = lo + (pick as f64 + 0.5) * u;
    // Early rejection: a hole worth fitting puts at least a tenth of its circumference's
    // points (weighted sum of 4 in the smoothed histogram) near one radius.
    if sm[pick] < 4.0 * 0.1 * std::f64::consts::TAU * r0 / u {
        return None;
    }

    let (mut cx, mut cy, mut r) = (px, py, r0);
    let mut band = 4.0 * u;
    let mut fit = None;
    let mut inl: Vec<circle::FitPoint> = Vec::new();
    let corr = search
        .correlated_points
        .unwrap_or(search.canny.sigma_px.max(1.0));
    for round in 0..3 {
        inl.clear();
        for p in &local {
            let (dx, dy) = (p.x - cx, p.y - cy);
            let d = (dx * dx + dy * dy).sqrt();
            if d <= 0.0 || (d - r).abs() > band || p.nx * dx + p.ny * dy < cos_tol * d {
                continue;
            }
            inl.push(circle::FitPoint {
                x: p.x,
                y: p.y,
                weight: p.weight,
            });
        }
        if inl.len() < 12 {
            return None;
        }
        let init = if round == 0 {
            circle::fit_kasa(&inl).unwrap_or((cx, cy, r))
        } else {
            (cx, cy, r)
        };
        let f = circle::fit_circle_robust(&inl, init, 2.0, 0.02 * u, corr)?;
        // Guard against a fit drifting off to another structure.
        if (f.cx - px).hypot(f.cy - py) > 0.5 * spec.r_min {
            return None;
        }
        cx = f.cx;
        cy = f.cy;
        r = f.r;
        band = (4.0 * f.scale).clamp(1.5 * u, 4.0 * u);
        fit = Some(f);
    }
    let fit = fit?;
    if fit.r < spec.r_min - 2.0 * u
        || fit.r > spec.r_max + 2.0 * u
        || fit.rms > search.max_rms_residual_px * u
    {
        return None;
    }

    // Support and visibility over 4° bins. A bin is visible when its rim point is in the
    // image (that decides `partial` and the visible arc), and measurable when it is where the
    // edge detector reports points (the support is a fraction of those): a rim passing
    // between the two is whole but has a few bins no edge point can support. The fitted
    // circle stands for the rim only to within its residual scale (a frayed rim, or in image
    // mode the ellipse a tilted hole images to, strays from it by about that much), so a
    // circle point counts as in the image up to twice the scale beyond the image's extent.
    let (w, h) = (img.width() as f64, img.height() as f64);
    let slack_px = -IMAGE_EXTENT_PX + 2.0 * fit.scale / u;
    let mut visible = [false; ARC_BINS];
    let mut measurable = [false; ARC_BINS];
    let mut supported = [false; ARC_BINS];
    for (b, (vis, mea)) in visible.iter_mut().zip(measurable.iter_mut()).enumerate() {
        let a = (b as f64 + 0.5) / ARC_BINS as f64 * std::f64::consts::TAU;
        let q = space.to_pixel(fit.cx + fit.r * a.cos(), fit.cy + fit.r * a.sin());
        *vis = q.is_some_and(|(x, y)| inside(x, y, w, h, -slack_px));
        *mea = q.is_some_and(|(x, y)| inside(x, y, w, h, EDGE_BORDER_PX));
    }
    for p in &inl {
        // atan2 only on the inliers that survive; a few hundred per hole.
        let a = (p.y - fit.cy)
            .atan2(p.x - fit.cx)
            .rem_euclid(std::f64::consts::TAU);
        let b = ((a / std::f64::consts::TAU * ARC_BINS as f64) as usize).min(ARC_BINS - 1);
        supported[b] = true;
    }
    let n_vis = visible.iter().filter(|v| **v).count();
    let n_sup = supported.iter().filter(|v| **v).count();
    let n_mea = measurable.iter().filter(|v| **v).count();
    let n_sup_mea = measurable
        .iter()
        .zip(&supported)
        .filter(|(v, s)| **v && **s)
        .count();
    if n_mea == 0 {
        return None;
    }
    let visible_arc_rad = n_vis as f64 / ARC_BINS as f64 * std::f64::consts::TAU;
    let partial = n_vis < ARC_BINS;
    if partial && visible_arc_rad + 1e-9 < search.min_partial_arc_rad {
        return None;
    }
    if (n_sup_mea as f64) < search.min_support * n_mea as f64 {
        return None;
    }
    let status = classify(img, space, &fit, search, invert)?;
    Some(CircleHit {
        fit,
        score: n_sup as f64 / ARC_BINS as f64,
        partial,
        visible_arc_rad,
        status,
        inliers: inl.len(),
    })
}

/// Interior-profile classification. The grey level is averaged over angle at radii `t·r`:
/// `dark` is the darkest level inside the rim, `plate` the median level at 1.3–1.8 r. An
/// open hole is uniformly dark inside; a raised centre is a plug; a raised annulus inside,
/// or a dark ring just outside (the circle found is a sleeve's dark centre), is a sleeve.
/// `None` when the contrast is below `min_contrast_grey` (not a hole) or too little of the
/// profile is inside the image.
fn classify(
    img: &GrayImage<'_>,
    space: &Space<'_>,
    fit: &circle::CircleFit,
    search: &HoleSearchParams,
    invert: bool,
) -> Option<HoleStatus> {
    const NT: usize = 46;
    const NA: usize = 48;
    // Each profile ray runs in the image from the centre's pixel through the pixel of the
    // rim point in its direction: exact in image mode; in plane mode it replaces projecting
    // every sample (≈ 3 000 per hole) by 49 projections, with an error far below a pixel
    // at the rim, which is all a grey-level profile needs.
    let centre_px = space.to_pixel(fit.cx, fit.cy)?;
    let rays: Vec<(f64, f64)> = (0..NA)
        .filter_map(|a| {
            let (sn, c) = ((a as f64 + 0.5) / NA as f64 * std::f64::consts::TAU).sin_cos();
            let (u, v) = space.to_pixel(fit.cx + fit.r * c, fit.cy + fit.r * sn)?;
            Some((u - centre_px.0, v - centre_px.1))
        })
        .collect();
    let level_at = |t: f64| -> Option<f64> {
        let (mut s, mut n) = (0.0, 0usize);
        for &(du, dv) in &rays {
            if let Some(g) = img.sample(centre_px.0 + t * du, centre_px.1 + t * dv, invert) {
                s += g;
                n += 1;
            }
        }
        (n >= 8 || (t < 0.05 && n >= 1)).then(|| s / n as f64)
    };
    let mut prof = [f64::NAN; NT];
    for (k, pv) in prof.iter_mut().enumerate() {
        if let Some(g) = level_at(0.02 + 0.04 * k as f64) {
            *pv = g;
        }
    }
    let t_of = |k: usize| 0.02 + 0.04 * k as f64;
    let in_range = |lo: f64, hi: f64| {
        (0..NT)
            .filter(move |&k| t_of(k) >= lo && t_of(k) <= hi)
            .filter(|&k| prof[k].is_finite())
    };
    // A plug's dark ring is only a few pixels wide: find its level on a fine radial grid
    // (0.01 r) across the rim, where the coarse profile would blur it into the plug's grey.
    let ring_dark = (0..=22)
        .filter_map(|k| level_at(0.80 + 0.01 * k as f64))
        .fold(f64::INFINITY, f64::min);
    let dark = in_range(0.0, 1.0)
        .map(|k| prof[k])
        .fold(ring_dark, f64::min);
    let mut plate_v: Vec<f64> = in_range(1.3, 1.8).map(|k| prof[k]).collect();
    if !dark.is_finite() || plate_v.len() < 3 {
        return None;
    }
    plate_v.sort_by(|a, b| a.total_cmp(b));
    let plate = plate_v[plate_v.len() / 2];
    let contrast = plate - dark;
    if contrast < search.min_contrast_grey {
        return None;
    }
    let level = |k: usize| (prof[k] - dark) / contrast;
    let centre: Vec<f64> = in_range(0.0, 0.4).map(level).collect();
    let centre_level = if centre.is_empty() {
        0.0
    } else {
        centre.iter().sum::<f64>() / centre.len() as f64
    };
    let interior_max = in_range(0.0, 0.88).map(level).fold(0.0, f64::max);
    let outside_min = in_range(1.08, 1.28)
        .map(level)
        .fold(f64::INFINITY, f64::min);
    Some(if centre_level > search.not_open_level {
        HoleStatus::Plugged
    } else if interior_max > search.not_open_level || outside_min < 0.6 {
        HoleStatus::Sleeved
    } else {
        HoleStatus::Open
    })
}

#[cfg(test)]
mod tests;
