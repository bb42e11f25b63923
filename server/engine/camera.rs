//! The camera model shared by calibration, vision and the simulator: Tsai's (1987) model as the
//! source report (section 6.3) uses it.
//!
//! World point `Pw` (mm) → camera `Pc = R·Pw + T`; undistorted image plane
//! `Xu = f·Xc/Zc, Yu = f·Yc/Zc`; radial distortion `Xu = Xd·(1 + κ1·r² + κ2·r⁴)`,
//! `Yu = Yd·(1 + κ1·r² + κ2·r⁴)`, `r² = Xd² + Yd²` (mm on the sensor); pixels
//! `u = sx·Xd/dx + Cx`, `v = Yd/dy + Cy`, with `(Cx, Cy)` the given image centre and `(dx, dy)`
//! the given sensor element size. Unknowns: R, T (6 extrinsic), f, κ1, κ2, sx (intrinsic).
//!
//! Units: this module works in millimetres on the sensor and for `f`, as Tsai does; camera-frame
//! points are in whatever length unit the caller uses (the projection is scale-free). The camera
//! frame is x right, y down (along image rows), z forward along the optical axis. Pixel (0,0) is
//! the centre of the top-left pixel.

use nalgebra::{Point2, Point3, Vector3};

/// Intrinsic parameters of Tsai's camera model.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TsaiIntrinsics {
    /// Effective focal length, mm.
    pub f_mm: f64,
    /// First radial distortion coefficient, 1/mm².
    pub kappa1: f64,
    /// Second radial distortion coefficient, 1/mm⁴.
    pub kappa2: f64,
    /// Horizontal scale factor (dimensionless, near 1).
    pub sx: f64,
    /// Image centre (Cx, Cy), pixels.
    pub center_px: [f64; 2],
    /// Sensor element size (dx, dy), mm per pixel.
    pub pixel_size_mm: [f64; 2],
    /// Image size (width, height), pixels.
    pub image_size: [u32; 2],
}

impl TsaiIntrinsics {
    /// Distorted sensor coordinates (mm) of a pixel: the inverse of the pixel mapping.
    pub fn pixel_to_distorted_mm(&self, px: Point2<f64>) -> Point2<f64> {
        Point2::new(
            (px.x - self.center_px[0]) * self.pixel_size_mm[0] / self.sx,
            (px.y - self.center_px[1]) * self.pixel_size_mm[1],
        )
    }

    /// Pixel of distorted sensor coordinates (mm).
    pub fn distorted_mm_to_pixel(&self, d: Point2<f64>) -> Point2<f64> {
        Point2::new(
            self.sx * d.x / self.pixel_size_mm[0] + self.center_px[0],
            d.y / self.pixel_size_mm[1] + self.center_px[1],
        )
    }

    /// Undistorted sensor coordinates from distorted ones (closed form in Tsai's model).
    pub fn undistort_mm(&self, d: Point2<f64>) -> Point2<f64> {
        let r2 = d.x * d.x + d.y * d.y;
        let k = 1.0 + self.kappa1 * r2 + self.kappa2 * r2 * r2;
        Point2::new(d.x * k, d.y * k)
    }

    /// Distorted sensor coordinates from undistorted ones: solves `Xu = Xd·(1 + κ1 r² + κ2 r⁴)`
    /// for the radius by Newton's method. Returns `None` when the radial map is not invertible
    /// there (the derivative vanishes or the iteration does not converge), which happens only
    /// far outside any real image for realistic κ.
    pub fn distort_mm(&self, u: Point2<f64>) -> Option<Point2<f64>> {
        let ru = (u.x * u.x + u.y * u.y).sqrt();
        if ru == 0.0 {
            return Some(u);
        }
        // Solve g(rd) = rd (1 + k1 rd² + k2 rd⁴) - ru = 0.
        let mut rd = ru;
        for _ in 0..50 {
            let r2 = rd * rd;
            let g = rd * (1.0 + self.kappa1 * r2 + self.kappa2 * r2 * r2) - ru;
            let dg = 1.0 + 3.0 * self.kappa1 * r2 + 5.0 * self.kappa2 * r2 * r2;
            if dg <= 1e-12 {
                return None;
            }
            let step = g / dg;
            rd -= step;
            if step.abs() < 1e-15 * ru.max(1.0) {
                let s = rd / ru;
                return if rd.is_finite() && rd > 0.0 {
                    Some(Point2::new(u.x * s, u.y * s))
                } else {
                    None
                };
            }
        }
        None
    }

    /// Pixel of a point in the camera frame; `None` behind the camera or where distortion
    /// cannot be inverted.
    pub fn project(&self, p_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if p_in_camera.z <= 0.0 {
            return None;
        }
        let u = Point2::new(
            self.f_mm * p_in_camera.x / p_in_camera.z,
            self.f_mm * p_in_camera.y / p_in_camera.z,
        );
        self.distort_mm(u).map(|d| self.distorted_mm_to_pixel(d))
    }

    /// Direction (camera frame, z = 1) of the ray through a pixel.
    pub fn pixel_ray(&self, px: Point2<f64>) -> Vector3<f64> {
        let u = self.undistort_mm(self.pixel_to_distorted_mm(px));
        Vector3::new(u.x / self.f_mm, u.y / self.f_mm, 1.0)
    }

    /// The report's mock-up camera: 640×480, 7.4 µm pixels, an 8 mm lens, mild barrel
    /// distortion. Nominal values; a real (or simulated) camera deviates from them.
    pub fn nominal() -> Self {
        Self {
            f_mm: 8.0,
            kappa1: 2.0e-3,
            kappa2: 0.0,
            sx: 1.0,
            center_px: [319.5, 239.5],
            pixel_size_mm: [0.0074, 0.0074],
            image_size: [640, 480],
        }
    }
}
