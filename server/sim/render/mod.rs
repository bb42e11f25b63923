//! The simulated camera: renders 8-bit grayscale frames of the TRUE scene (the bowed tubesheet
//! face with its frayed holes, and the two-plane calibration target) by casting a ray through
//! every pixel with Tsai's camera model, and reports the truth — where each hole and dot centre
//! really projects — for judging the vision and calibration code.
//!
//! Frames: `tubesheet` (origin on the face at hole row 1 column 1, z along the face normal
//! into the tubes, away from the camera), `camera` (x right, y down, z forward: see
//! `crate::camera`), `target` (z toward the camera). Poses are `tubesheet_from_camera` and
//! `camera_from_target`. Units: metres and radians in the scene; pixels with (0, 0) the centre
//! of the top-left pixel; grey levels 0–255.
//!
//! Method: each pixel's ray (pixel → distorted → undistorted → direction, closed form) meets
//! the face by Newton's method on the sag and the target's plates in closed form; the nearest
//! hit wins. Edges (hole rims, plug and sleeve circles, target dots) are anti-aliased by
//! analytic box-filter coverage from the signed distance to the edge in pixels (the distance in
//! metres divided by the edge's local metres-per-pixel, from the footprint of the neighbouring
//! pixels' rays on the tangent plane), which puts the 50 % grey level on the true edge.
//! Lighting is smooth in image space; noise is seeded, one ChaCha8 draw per pixel.
//!
//! Speed: the image is cut into 8 × 8 blocks; the rays through each block's corner pixels
//! decide whether every pixel of the block provably gets one constant albedo (plate clear of
//! every rim, the inside of a hole or plug clear of its edges, a target plate clear of its
//! dots, nothing at all), keeping a clearance of 1.25 × the per-pixel anti-aliasing band from
//! every edge. Only the other blocks — along edges — are cast pixel by pixel, and a test
//! checks the result is bit-identical to casting every pixel.
//!
//! This is simulator code, not engine code, but it is pure all the same: no I/O, no clock, no
//! threads; every random number comes from a seed passed in.

mod grid;
mod raycast;
mod renderer;
mod rim;
mod scene;
mod target;

pub use grid::BucketGrid;
pub use raycast::box_coverage;
pub use renderer::{CameraRenderer, render_target};
pub use rim::{RIM_SAMPLES, RimTable};
pub use scene::{
    Bow, Fray, HoleStatus, Lighting, Materials, RimHarmonic, RimNotch, TrueFace, TrueHole,
    square_grid,
};
pub use target::{TargetDot, TargetPlate, TwoPlaneTarget};

#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

/// Why a scene could not be built or a frame could not be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The image size is zero or too large.
    #[error("image size {width}×{height} is not in 1..=8192 on each side")]
    BadImageSize {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
    },
    /// An intrinsic parameter is not finite or out of range.
    #[error("intrinsics.{field} = {value} is not usable")]
    BadIntrinsics {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A pose has a non-finite component or a rotation that is not unit.
    #[error("{pose}: {component} = {value} is not a finite rigid pose")]
    BadPose {
        /// Which pose (`tubesheet_from_camera`, `camera_from_target`).
        pose: &'static str,
        /// Which part (`translation`, `rotation`, `rotation norm`).
        component: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A hole's parameter is not usable.
    #[error("hole row {row} col {col}: {field} = {value} is not usable")]
    BadHole {
        /// Row.
        row: u32,
        /// Column.
        col: u32,
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The face's parameter is not usable.
    #[error("face.{field} = {value} is not usable")]
    BadFace {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A lighting parameter is out of range.
    #[error("lighting.{field} = {value} is out of range")]
    BadLighting {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A material parameter is out of range.
    #[error("materials.{field} = {value} is out of range")]
    BadMaterials {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A target parameter is not usable.
    #[error("target.{field} = {value} is not usable")]
    BadTarget {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
}

/// The truth about one hole in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HoleInView {
    /// Row.
    pub row: u32,
    /// Column.
    pub col: u32,
    /// Pixel of the hole's true 3-D centre (on the curved face), projected through the camera.
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Mean distance (px) from that pixel to the projected rim.
    pub r_px: f64,
    /// Centre of the image of the hole's round rim (mean radius): the area centroid of the
    /// projected circle. Under perspective it differs from `x_px, y_px` by about
    /// `(f/dx)·(r/Z)²·sin θ cos θ` px for a face tilted by θ (0.15 px at 2°, 150 mm): this is
    /// where a circle or ellipse fit lands; `x_px, y_px` is where the true centre projects.
    pub ellipse_x_px: f64,
    /// See `ellipse_x_px`.
    pub ellipse_y_px: f64,
    /// The rim leaves the image (some rim point projects outside `[−0.5, size − 0.5]`).
    pub partial: bool,
    /// Some of the hole (its centre or a rim point) is hidden by the calibration target.
    pub occluded: bool,
}

/// The truth about one target dot in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DotInView {
    /// Index into `TwoPlaneTarget::dots`.
    pub index: usize,
    /// Plate (0 = A, 1 = B).
    pub plate: usize,
    /// The dot's 3-D centre in the target frame (m).
    pub center_in_target_m: [f64; 3],
    /// Pixel of the dot centre, projected through the camera.
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Mean distance (px) from that pixel to the projected dot edge.
    pub r_px: f64,
    /// Area centroid of the dot's image (see `HoleInView::ellipse_x_px`).
    pub ellipse_x_px: f64,
    /// See `ellipse_x_px`.
    pub ellipse_y_px: f64,
    /// The dot's edge leaves the image.
    pub partial: bool,
    /// Some of the dot (its centre or an edge point) is hidden by a nearer surface (the other
    /// plate or the face).
    pub occluded: bool,
}

/// A rendered frame with its truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Grey levels, row-major: pixel (u, v) at `v·width + u`.
    pub pixels: Vec<u8>,
    /// Holes whose centre or rim projects into the image.
    pub truth: Vec<HoleInView>,
    /// Target dots whose centre or edge projects into the image (empty without a target).
    pub dots: Vec<DotInView>,
}

impl Frame {
    /// Grey level at pixel (u, v), `None` outside the image.
    pub fn pixel(&self, u: u32, v: u32) -> Option<u8> {
        (u < self.width && v < self.height)
            .then(|| self.pixels[(v as usize) * (self.width as usize) + u as usize])
    }

    /// The frame as a binary PGM (P5) file's bytes, for looking at it.
    pub fn to_pgm(&self) -> Vec<u8> {
        let mut out = format!("P5\n{} {}\n255\n", self.width, self.height).into_bytes();
        out.extend_from_slice(&self.pixels);
        out
    }
}
