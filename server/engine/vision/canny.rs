//! Canny edge detection with sub-pixel edge location (the report's section 6.2 edge step).
//!
//! Owns: Gaussian smoothing, Sobel gradient, non-maximum suppression with a parabolic
//! sub-pixel peak along the dominant gradient axis, hysteresis, automatic thresholds.
//! Frame and units: image pixels, (0,0) the centre of the top-left pixel, x right, y down;
//! gradients in grey levels per pixel (Sobel-scaled, see [`EdgePoint::magnitude`]).
//!
//! Sources: J. Canny, "A Computational Approach to Edge Detection", IEEE PAMI 8(6), 1986;
//! the sub-pixel step is Devernay's ("A Non-Maxima Suppression Method for Edge Detection with
//! Sub-Pixel Accuracy", INRIA RR-2724, 1995) in the form of R. Grompone von Gioi and
//! G. Randall, "A Sub-Pixel Edge Detector: an Implementation of the Canny/Devernay
//! Algorithm", IPOL 7 (2017): the parabola is fitted along the image axis closest to the
//! gradient, so the located point lies on the edge curve where it crosses that row/column.
//! The parabola is fitted to the logarithm of the magnitudes (Gaussian peak interpolation),
//! which is exact for a Gaussian-blurred step.

use super::{GrayImage, VisionError, Workspace};

/// Hysteresis thresholds of the edge detector.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Thresholds {
    /// From the gradient histogram: the median gradient magnitude of the image estimates the
    /// noise level (most pixels of a tubesheet image are flat plate or hole interior, where
    /// the magnitude is Rayleigh distributed with median 1.1774·σ_g); `low = low_sigmas·σ_g`,
    /// `high = high_sigmas·σ_g`, each at least `floor`.
    Auto {
        /// Low threshold in noise standard deviations.
        low_sigmas: f64,
        /// High threshold in noise standard deviations.
        high_sigmas: f64,
        /// Minimum for both thresholds (Sobel magnitude units), so a noise-free image does not
        /// turn quantisation steps into edges.
        floor: f64,
    },
    /// Fixed thresholds in Sobel magnitude units (8 × grey levels per pixel for a ramp).
    Fixed {
        /// Low (continuation) threshold.
        low: f64,
        /// High (seed) threshold.
        high: f64,
    },
}

/// Parameters of the edge detector.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CannyParams {
    /// Standard deviation of the Gaussian smoothing, pixels.
    pub sigma_px: f64,
    /// Window (kernel length) of the Gaussian, pixels, odd; `None` gives `2·ceil(3σ)+1`
    /// (13 px at the default σ = 2, inside the report's best 12–15 px window).
    pub window_px: Option<usize>,
    /// Hysteresis thresholds.
    pub thresholds: Thresholds,
}

impl Default for CannyParams {
    fn default() -> Self {
        Self {
            sigma_px: 2.0,
            window_px: None,
            thresholds: Thresholds::Auto {
                low_sigmas: 4.0,
                high_sigmas: 8.0,
                floor: 4.0,
            },
        }
    }
}

/// One edge point.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EdgePoint {
    /// Sub-pixel position, pixels.
    pub x_px: f64,
    /// Sub-pixel position, pixels.
    pub y_px: f64,
    /// Unit gradient direction (dark → bright), x component.
    pub nx: f64,
    /// Unit gradient direction (dark → bright), y component.
    pub ny: f64,
    /// Sobel gradient magnitude (8 × grey levels per pixel on a linear ramp).
    pub magnitude: f64,
}

/// Thresholds actually used, reported with the edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeStats {
    /// Low threshold used.
    pub low: f64,
    /// High threshold used.
    pub high: f64,
    /// Estimated noise standard deviation of one gradient component (Sobel units).
    pub noise_sigma: f64,
}

impl CannyParams {
    /// Checks the parameters; returns the kernel half-width.
    pub(crate) fn validate(&self) -> Result<usize, VisionError> {
        if !self.sigma_px.is_finite() || self.sigma_px < 0.3 || self.sigma_px > 20.0 {
            return Err(VisionError::BadParameter {
                name: "canny.sigma_px",
                value: self.sigma_px,
                reason: "must be finite and in [0.3, 20]",
            });
        }
        let window = self
            .window_px
            .unwrap_or(2 * (3.0 * self.sigma_px).ceil() as usize + 1);
        if window.is_multiple_of(2) || !(3..=121).contains(&window) {
            return Err(VisionError::BadParameter {
                name: "canny.window_px",
                value: window as f64,
                reason: "must be odd and in [3, 121]",
            });
        }
        match self.thresholds {
            Thresholds::Auto {
                low_sigmas,
                high_sigmas,
                floor,
            } => {
                for (name, v) in [
                    ("canny.thresholds.low_sigmas", low_sigmas),
                    ("canny.thresholds.high_sigmas", high_sigmas),
                    ("canny.thresholds.floor", floor),
                ] {
                    if !v.is_finite() || v < 0.0 {
                        return Err(VisionError::BadParameter {
                            name,
                            value: v,
                            reason: "must be finite and non-negative",
                        });
                    }
                }
                if low_sigmas > high_sigmas {
                    return Err(VisionError::BadParameter {
                        name: "canny.thresholds.low_sigmas",
                        value: low_sigmas,
                        reason: "must not exceed high_sigmas",
                    });
                }
            }
            Thresholds::Fixed { low, high } => {
                if !low.is_finite() || low < 0.0 {
                    return Err(VisionError::BadParameter {
                        name: "canny.thresholds.low",
                        value: low,
                        reason: "must be finite and non-negative",
                    });
                }
                if !high.is_finite() || high < low {
                    return Err(VisionError::BadParameter {
                        name: "canny.thresholds.high",
                        value: high,
                        reason: "must be finite and at least the low threshold",
                    });
                }
            }
        }
        Ok(window / 2)
    }
}

/// Normalised sampled Gaussian of half-width `half`.
fn gaussian_kernel(sigma: f64, half: usize) -> Vec<f32> {
    let mut k: Vec<f64> = (0..=2 * half)
        .map(|i| {
            let d = i as f64 - half as f64;
            (-0.5 * d * d / (sigma * sigma)).exp()
        })
        .collect();
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k.into_iter().map(|v| v as f32).collect()
}

/// Separable Gaussian smoothing with replicated borders; returns a row-major `f32` image.
/// `invert` smooths `255 − v` instead of `v` (bright-hole polarity). The kernel is folded
/// about its centre and every inner loop runs over contiguous x so it vectorises.
/// Writes into `ws.smooth` (every element), using `ws.tmp` and `ws.padded`.
fn smooth(img: &GrayImage<'_>, sigma: f64, half: usize, invert: bool, ws: &mut Workspace) {
    let (w, h) = (img.width(), img.height());
    let k = gaussian_kernel(sigma, half);
    let (k0, side) = (k[half], &k[half + 1..]);
    let Workspace {
        tmp,
        padded,
        smooth: out,
        ..
    } = ws;
    // Every element below is written before it is read: resizing without clearing is enough
    // (and keeps the pages of a reused workspace mapped).
    tmp.resize(w * h, 0.0);
    padded.resize(w + 2 * half, 0.0);
    out.resize(w * h, 0.0);
    // Horizontal pass.
    for y in 0..h {
        let row = &img.pixels()[y * w..(y + 1) * w];
        for (i, p) in padded.iter_mut().enumerate() {
            let x = i.saturating_sub(half).min(w - 1);
            let v = row[x] as f32;
            *p = if invert { 255.0 - v } else { v };
        }
        let out = &mut tmp[y * w..(y + 1) * w];
        for (o, &c) in out.iter_mut().zip(&padded[half..half + w]) {
            *o = k0 * c;
        }
        for (t, &kt) in side.iter().enumerate() {
            let d = t + 1;
            let left = &padded[half - d..half - d + w];
            let right = &padded[half + d..half + d + w];
            for ((o, &a), &b) in out.iter_mut().zip(left).zip(right) {
                *o += kt * (a + b);
            }
        }
    }
    // Vertical pass.
    for y in 0..h {
        let o = &mut out[y * w..(y + 1) * w];
        for (ov, &c) in o.iter_mut().zip(&tmp[y * w..(y + 1) * w]) {
            *ov = k0 * c;
        }
        for (t, &kt) in side.iter().enumerate() {
            let d = t + 1;
            let ya = y.saturating_sub(d);
            let yb = (y + d).min(h - 1);
            let a = &tmp[ya * w..(ya + 1) * w];
            let b = &tmp[yb * w..(yb + 1) * w];
            for ((ov, &va), &vb) in o.iter_mut().zip(a).zip(b) {
                *ov += kt * (va + vb);
            }
        }
    }
}

/// Sobel gradient of `ws.smooth` into `ws.gx`, `ws.gy`, `ws.mag`; the one-pixel border is
/// left unwritten and is never read.
fn sobel(w: usize, h: usize, ws: &mut Workspace) {
    let Workspace {
        smooth: s,
        gx,
        gy,
        mag,
        ..
    } = ws;
    let s: &[f32] = s;
    gx.resize(w * h, 0.0);
    gy.resize(w * h, 0.0);
    mag.resize(w * h, 0.0);
    // Per row: horizontal differences d[i] = s[i+2] − s[i] and vertical sums/differences,
    // combined with zipped iterators (no bounds checks, vectorises).
    let mut dx = [
        vec![0.0f32; w - 2],
        vec![0.0f32; w - 2],
        vec![0.0f32; w - 2],
    ];
    let row = |y: usize| &s[y * w..(y + 1) * w];
    let hdiff = |r: &[f32], out: &mut [f32]| {
        for ((o, &a), &b) in out.iter_mut().zip(&r[..w - 2]).zip(&r[2..]) {
            *o = b - a;
        }
    };
    hdiff(row(0), &mut dx[0]);
    hdiff(row(1), &mut dx[1]);
    let mut vd = vec![0.0f32; w];
    for y in 1..h - 1 {
        hdiff(row(y + 1), &mut dx[(y + 1) % 3]);
        let (up, mid, dn) = (&dx[(y - 1) % 3], &dx[y % 3], &dx[(y + 1) % 3]);
        let gxr = &mut gx[y * w + 1..y * w + w - 1];
        for (((o, &a), &b), &c) in gxr.iter_mut().zip(up).zip(mid).zip(dn) {
            *o = a + 2.0 * b + c;
        }
        for ((o, &a), &b) in vd.iter_mut().zip(row(y - 1)).zip(row(y + 1)) {
            *o = b - a;
        }
        let gyr = &mut gy[y * w + 1..y * w + w - 1];
        for (((o, &a), &b), &c) in gyr
            .iter_mut()
            .zip(&vd[..w - 2])
            .zip(&vd[1..w - 1])
            .zip(&vd[2..])
        {
            *o = a + 2.0 * b + c;
        }
        let range = y * w + 1..y * w + w - 1;
        for ((m, &a), &b) in mag[range.clone()]
            .iter_mut()
            .zip(&gx[range.clone()])
            .zip(&gy[range])
        {
            *m = (a * a + b * b).sqrt();
        }
    }
}

/// Noise level from the median gradient magnitude (see [`Thresholds::Auto`]), over every
/// third row (≈ 100 000 samples at 640×480: plenty for a median).
fn noise_sigma_from_median(mag: &[f32], w: usize, h: usize) -> f64 {
    const BIN: f32 = 0.05;
    const NBINS: usize = 4096;
    let mut hist = vec![0u32; NBINS + 1];
    let mut n = 0u64;
    for y in (1..h - 1).step_by(3) {
        for &m in &mag[y * w + 1..y * w + w - 1] {
            let b = ((m * (1.0 / BIN)) as usize).min(NBINS);
            hist[b] += 1;
            n += 1;
        }
    }
    let half = n.div_ceil(2);
    let mut acc = 0u64;
    for (i, &c) in hist.iter().enumerate() {
        acc += c as u64;
        if acc >= half {
            let median = (i as f64 + 0.5) * BIN as f64;
            return median / 1.1774;
        }
    }
    0.0
}

/// Detects edges: smoothing, gradient, sub-pixel non-maximum suppression, hysteresis.
/// `invert` treats the image as `255 − v` (so gradients point from the hole to the plate for
/// bright holes too). Returns the edge points in raster order and the thresholds used.
pub fn detect_edges(
    img: &GrayImage<'_>,
    params: &CannyParams,
    invert: bool,
) -> Result<(Vec<EdgePoint>, EdgeStats), VisionError> {
    detect_edges_with(&mut Workspace::default(), img, params, invert)
}

/// [`detect_edges`] with caller-kept buffers (no allocation of image-sized buffers when the
/// workspace is reused for images of the same size).
pub fn detect_edges_with(
    ws: &mut Workspace,
    img: &GrayImage<'_>,
    params: &CannyParams,
    invert: bool,
) -> Result<(Vec<EdgePoint>, EdgeStats), VisionError> {
    let half = params.validate()?;
    let (w, h) = (img.width(), img.height());
    if w < 3 || h < 3 {
        return Ok((
            Vec::new(),
            EdgeStats {
                low: 0.0,
                high: 0.0,
                noise_sigma: 0.0,
            },
        ));
    }
    smooth(img, params.sigma_px, half, invert, ws);
    sobel(w, h, ws);
    let noise_sigma = noise_sigma_from_median(&ws.mag, w, h);
    let (low, high) = match params.thresholds {
        Thresholds::Auto {
            low_sigmas,
            high_sigmas,
            floor,
        } => (
            (low_sigmas * noise_sigma).max(floor),
            (high_sigmas * noise_sigma).max(floor),
        ),
        Thresholds::Fixed { low, high } => (low, high),
    };
    let (lowf, highf) = (low as f32, high as f32);

    // Non-maximum suppression: state 0 = not an edge, 1 = candidate, 2 = accepted.
    let Workspace {
        gx,
        gy,
        mag,
        state,
        offset,
        ..
    } = ws;
    let (gx, gy, mag): (&[f32], &[f32], &[f32]) = (gx, gy, mag);
    state.clear();
    state.resize(w * h, 0);
    // Read only where the state is non-zero, which is where it is written.
    offset.resize(w * h, 0.0);
    let mut seeds: Vec<usize> = Vec::new();
    for y in 2..h.saturating_sub(2) {
        for x in 2..w - 2 {
            let i = y * w + x;
            let m = mag[i];
            if m < lowf || m <= 0.0 {
                continue;
            }
            let (ax, ay) = (gx[i].abs(), gy[i].abs());
            let (a, c) = if ax >= ay {
                (mag[i - 1], mag[i + 1])
            } else {
                (mag[i - w], mag[i + w])
            };
            // Strict on one side, non-strict on the other: exactly one of two equal
            // neighbours survives.
            if !(m > a && m >= c) {
                continue;
            }
            // Parabola through the logarithms of the three magnitudes (Gaussian
            // interpolation): exact for the Gaussian-blurred step, whose gradient profile
            // is a Gaussian; the plain parabola is biased by up to ~0.05 px at σ = 2.
            let t = if a > 0.0 && c > 0.0 {
                let (la, lm, lc) = (a.ln(), m.ln(), c.ln());
                let denom = la - 2.0 * lm + lc;
                if denom < 0.0 {
                    (0.5 * (la - lc) / denom).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            } else {
                let denom = a - 2.0 * m + c;
                if denom < 0.0 {
                    (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
                } else {
                    0.0
                }
            };
            offset[i] = t;
            if m >= highf {
                state[i] = 2;
                seeds.push(i);
            } else {
                state[i] = 1;
            }
        }
    }
    // Hysteresis: grow from the seeds through 8-connected candidates.
    let mut stack = seeds;
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        for dy in [-1isize, 0, 1] {
            for dx in [-1isize, 0, 1] {
                let xx = x as isize + dx;
                let yy = y as isize + dy;
                if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                    continue;
                }
                let j = yy as usize * w + xx as usize;
                if state[j] == 1 {
                    state[j] = 2;
                    stack.push(j);
                }
            }
        }
    }
    let mut points = Vec::new();
    for (i, &st) in state.iter().enumerate() {
        if st != 2 {
            continue;
        }
        let (x, y) = ((i % w) as f64, (i / w) as f64);
        let m = mag[i] as f64;
        let (vx, vy) = (gx[i] as f64, gy[i] as f64);
        let t = offset[i] as f64;
        let (px, py) = if vx.abs() >= vy.abs() {
            (x + t, y)
        } else {
            (x, y + t)
        };
        points.push(EdgePoint {
            x_px: px,
            y_px: py,
            nx: vx / m,
            ny: vy / m,
            magnitude: m,
        });
    }
    Ok((
        points,
        EdgeStats {
            low,
            high,
            noise_sigma,
        },
    ))
}
