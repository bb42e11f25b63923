//! Detection of the calibration target's dots: sub-pixel centroids of dark blobs on a white
//! background, each matched to the nearest predicted position within a gate.
//!
//! Image: 8-bit grey, row-major, `pixels[y·width + x]`; pixel (0,0) is the centre of the
//! top-left pixel, x right, y down; positions in px. Predicted positions come from the
//! nominal camera and arm pose (the guided *calibrate* job's); the centroids found here feed
//! [`super::calibrate`].
//!
//! Method: a global threshold halfway between the background (image median) and the dark
//! level (1st percentile); 4-connected components below it; for each blob, a local background
//! `b` (median of a ring around it) and noise `σ` (MAD of the ring), and the intensity-weighted
//! centroid with weights `max(0, b − I − 2σ)` over the blob dilated by two pixels, so the
//! anti-aliased rim counts and background noise mostly does not. The centroid of a projected
//! disc differs from the projection of its centre by about `R²·tan(tilt)/Z` on the target
//! (≈ 0.02 px for the report's 4 mm dots at 152 mm and 5°), which is neglected.

use nalgebra::Point2;

/// Errors of the detector.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DetectError {
    /// A zero image dimension.
    #[error("image size {width}×{height} is invalid: both must be positive")]
    ImageSize { width: u32, height: u32 },
    /// The buffer does not hold `width·height` bytes.
    #[error("pixel buffer has {actual} bytes, a {width}×{height} image needs {expected}")]
    BufferSize {
        width: u32,
        height: u32,
        expected: usize,
        actual: usize,
    },
    /// A NaN or infinite predicted position.
    #[error("predicted_px[{index}] = ({x}, {y}) is not finite")]
    NonFinitePrediction { index: usize, x: f64, y: f64 },
    /// An option out of its domain.
    #[error("options.{field} = {value} is invalid: {reason}")]
    InvalidOption {
        field: &'static str,
        value: f64,
        reason: &'static str,
    },
}

/// Tuning of the detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectOptions {
    /// Largest distance (px) between a prediction and the centroid assigned to it; `None`:
    /// 0.4 × the smallest distance between two predictions (25 px for a single prediction),
    /// so that gates do not overlap.
    pub gate_px: Option<f64>,
    /// Smallest background-to-dark difference (grey levels) for there to be any dots.
    pub min_contrast: f64,
    /// Blobs smaller than this (px) are noise.
    pub min_area_px: usize,
    /// Blobs larger than this (px) are not dots (merged dots, shadows, the image edge).
    pub max_area_px: usize,
}

impl Default for DetectOptions {
    fn default() -> Self {
        Self {
            gate_px: None,
            min_contrast: 20.0,
            min_area_px: 6,
            max_area_px: 20_000,
        }
    }
}

/// A dark blob as [`dark_blobs`] reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DarkBlob {
    /// Sub-pixel centroid (usable blobs) or the box centre (others), px.
    pub centre: Point2<f64>,
    pub area_px: usize,
    /// Not touching the border and not larger than `max_area_px`.
    pub usable: bool,
}

/// A dark connected component.
#[derive(Debug, Clone)]
struct Blob {
    label: u32,
    area: usize,
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    touches_border: bool,
}

/// Sub-pixel dot centres matched to predictions, with default options; see
/// [`detect_target_points_with`].
pub fn detect_target_points(
    width: u32,
    height: u32,
    pixels: &[u8],
    predicted_px: &[Point2<f64>],
) -> Result<Vec<Option<Point2<f64>>>, DetectError> {
    detect_target_points_with(
        width,
        height,
        pixels,
        predicted_px,
        &DetectOptions::default(),
    )
}

fn median_u8(values: &mut [u8]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable();
    Some(values[values.len() / 2] as f64)
}

/// Sub-pixel dot centres, one entry per prediction (same order): `Some(centroid)` when exactly
/// one usable blob lies within the gate and no other prediction claims it; `None` when no blob
/// does (dot missing or unreadable), when two or more do (ambiguous), when the blob in the gate
/// touches the image border or has an implausible area, or when the blob is nearest to two
/// predictions (duplicate). A blank or contrast-less image gives all `None`.
pub fn detect_target_points_with(
    width: u32,
    height: u32,
    pixels: &[u8],
    predicted_px: &[Point2<f64>],
    options: &DetectOptions,
) -> Result<Vec<Option<Point2<f64>>>, DetectError> {
    for (index, p) in predicted_px.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite()) {
            return Err(DetectError::NonFinitePrediction {
                index,
                x: p.x,
                y: p.y,
            });
        }
    }
    if let Some(g) = options.gate_px
        && !(g.is_finite() && g > 0.0)
    {
        return Err(DetectError::InvalidOption {
            field: "gate_px",
            value: g,
            reason: "must be positive",
        });
    }
    if !(options.min_contrast.is_finite() && options.min_contrast >= 0.0) {
        return Err(DetectError::InvalidOption {
            field: "min_contrast",
            value: options.min_contrast,
            reason: "must be non-negative",
        });
    }
    let found = dark_blobs(width, height, pixels, options)?;
    let mut none = vec![None; predicted_px.len()];
    if predicted_px.is_empty() {
        return Ok(none);
    }
    let gate = options.gate_px.unwrap_or_else(|| {
        let mut min_d = f64::INFINITY;
        for (i, a) in predicted_px.iter().enumerate() {
            for b in &predicted_px[i + 1..] {
                min_d = min_d.min((a - b).norm());
            }
        }
        if min_d.is_finite() && min_d > 0.0 {
            0.4 * min_d
        } else {
            25.0
        }
    });

    let mut claim: Vec<Option<usize>> = vec![None; predicted_px.len()];
    for (k, p) in predicted_px.iter().enumerate() {
        let inside: Vec<usize> = found
            .iter()
            .enumerate()
            .filter(|(_, b)| (b.centre - p).norm() <= gate)
            .map(|(i, _)| i)
            .collect();
        if let [only] = inside[..]
            && found[only].usable
        {
            claim[k] = Some(only);
        }
    }
    for k in 0..predicted_px.len() {
        if let Some(b) = claim[k] {
            let duplicated = claim
                .iter()
                .enumerate()
                .any(|(j, c)| j != k && *c == Some(b));
            if !duplicated {
                none[k] = Some(found[b].centre);
            }
        }
    }
    Ok(none)
}

/// Every dark blob of the image (at least `min_area_px`): its sub-pixel centroid and whether
/// it is usable as a dot (not touching the border, not larger than `max_area_px`; unusable
/// ones carry their box centre). Empty when the image has no contrast. For coarse
/// registration before [`detect_target_points_with`].
pub fn dark_blobs(
    width: u32,
    height: u32,
    pixels: &[u8],
    options: &DetectOptions,
) -> Result<Vec<DarkBlob>, DetectError> {
    if width == 0 || height == 0 {
        return Err(DetectError::ImageSize { width, height });
    }
    let (w, h) = (width as usize, height as usize);
    let expected = w
        .checked_mul(h)
        .ok_or(DetectError::ImageSize { width, height })?;
    if pixels.len() != expected {
        return Err(DetectError::BufferSize {
            width,
            height,
            expected,
            actual: pixels.len(),
        });
    }
    // Global levels from the histogram.
    let mut hist = [0usize; 256];
    for &p in pixels {
        hist[p as usize] += 1;
    }
    let level_at = |q: f64| -> f64 {
        let target = (q * (expected - 1) as f64) as usize;
        let mut acc = 0;
        for (v, c) in hist.iter().enumerate() {
            acc += c;
            if acc > target {
                return v as f64;
            }
        }
        255.0
    };
    let background = level_at(0.5);
    let dark = level_at(0.01);
    if background - dark < options.min_contrast {
        return Ok(Vec::new());
    }
    let threshold = 0.5 * (background + dark);
    // 4-connected components of dark pixels.
    let mut labels = vec![0u32; expected];
    let mut blobs: Vec<Blob> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..expected {
        if labels[start] != 0 || (pixels[start] as f64) >= threshold {
            continue;
        }
        let label = blobs.len() as u32 + 1;
        let mut blob = Blob {
            label,
            area: 0,
            x0: usize::MAX,
            y0: usize::MAX,
            x1: 0,
            y1: 0,
            touches_border: false,
        };
        labels[start] = label;
        stack.push(start);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            blob.area += 1;
            blob.x0 = blob.x0.min(x);
            blob.x1 = blob.x1.max(x);
            blob.y0 = blob.y0.min(y);
            blob.y1 = blob.y1.max(y);
            if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                blob.touches_border = true;
            }
            let mut visit = |j: usize| {
                if labels[j] == 0 && (pixels[j] as f64) < threshold {
                    labels[j] = label;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < w {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - w);
            }
            if y + 1 < h {
                visit(i + w);
            }
        }
        blobs.push(blob);
    }

    // Centroids of the usable blobs; unusable ones still count for ambiguity.
    let mut found: Vec<DarkBlob> = Vec::new();
    for blob in blobs.iter().filter(|b| b.area >= options.min_area_px) {
        let usable = !blob.touches_border && blob.area <= options.max_area_px;
        let centre = if usable {
            blob_centroid(blob, pixels, &labels, w, h, background)
        } else {
            None
        };
        match centre {
            Some(c) => found.push(DarkBlob {
                centre: c,
                area_px: blob.area,
                usable: true,
            }),
            None => found.push(DarkBlob {
                centre: Point2::new(
                    0.5 * (blob.x0 + blob.x1) as f64,
                    0.5 * (blob.y0 + blob.y1) as f64,
                ),
                area_px: blob.area,
                usable: false,
            }),
        }
    }
    Ok(found)
}

/// Intensity-weighted, background-subtracted centroid of a blob (module doc). `None` when the
/// weights vanish.
fn blob_centroid(
    blob: &Blob,
    pixels: &[u8],
    labels: &[u32],
    w: usize,
    h: usize,
    global_background: f64,
) -> Option<Point2<f64>> {
    const DILATE: usize = 2;
    const RING: usize = 4;
    let x0 = blob.x0.saturating_sub(RING);
    let y0 = blob.y0.saturating_sub(RING);
    let x1 = (blob.x1 + RING).min(w - 1);
    let y1 = (blob.y1 + RING).min(h - 1);
    // Ring: pixels in the outer box but farther than DILATE + 1 from the blob's box, and not
    // part of any blob.
    let mut ring = Vec::new();
    for y in y0..=y1 {
        for x in x0..=x1 {
            let inner = x + DILATE + 1 >= blob.x0
                && x <= blob.x1 + DILATE + 1
                && y + DILATE + 1 >= blob.y0
                && y <= blob.y1 + DILATE + 1;
            if !inner && labels[y * w + x] == 0 {
                ring.push(pixels[y * w + x]);
            }
        }
    }
    let background = median_u8(&mut ring).unwrap_or(global_background);
    let mut dev: Vec<u8> = ring
        .iter()
        .map(|&v| (v as f64 - background).abs().min(255.0) as u8)
        .collect();
    let sigma = median_u8(&mut dev).map_or(0.0, |m| 1.4826 * m);
    let near_blob = |x: usize, y: usize| -> bool {
        let (ax, ay) = (x.saturating_sub(DILATE), y.saturating_sub(DILATE));
        let (bx, by) = ((x + DILATE).min(w - 1), (y + DILATE).min(h - 1));
        (ay..=by).any(|yy| (ax..=bx).any(|xx| labels[yy * w + xx] == blob.label))
    };
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in blob.y0.saturating_sub(DILATE)..=(blob.y1 + DILATE).min(h - 1) {
        for x in blob.x0.saturating_sub(DILATE)..=(blob.x1 + DILATE).min(w - 1) {
            let l = labels[y * w + x];
            let counts = l == blob.label || (l == 0 && near_blob(x, y));
            if !counts {
                continue;
            }
            let wgt = (background - pixels[y * w + x] as f64 - 2.0 * sigma).max(0.0);
            sw += wgt;
            sx += wgt * x as f64;
            sy += wgt * y as f64;
        }
    }
    (sw > 0.0).then(|| Point2::new(sx / sw, sy / sw))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::calibration::test_support::gaussian;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const WHITE: f64 = 215.0;
    const BLACK: f64 = 35.0;

    /// Renders ellipses (centre x, y, semi-axes a, b, rotation) by 8×8 supersampling per
    /// pixel, plus Gaussian noise of `noise` grey levels.
    fn render(
        w: usize,
        h: usize,
        dots: &[(f64, f64, f64, f64, f64)],
        noise: f64,
        rng: &mut ChaCha8Rng,
    ) -> Vec<u8> {
        let mut img = vec![WHITE; w * h];
        const S: usize = 8;
        for &(cx, cy, a, b, th) in dots {
            let r = a.max(b) + 2.0;
            let (xa, xb) = (
                ((cx - r).floor().max(0.0)) as usize,
                ((cx + r).ceil() as usize).min(w - 1),
            );
            let (ya, yb) = (
                ((cy - r).floor().max(0.0)) as usize,
                ((cy + r).ceil() as usize).min(h - 1),
            );
            for y in ya..=yb {
                for x in xa..=xb {
                    let mut inside = 0;
                    for sy in 0..S {
                        for sx in 0..S {
                            let px = x as f64 - 0.5 + (sx as f64 + 0.5) / S as f64 - cx;
                            let py = y as f64 - 0.5 + (sy as f64 + 0.5) / S as f64 - cy;
                            let u = px * th.cos() + py * th.sin();
                            let v = -px * th.sin() + py * th.cos();
                            if (u / a).powi(2) + (v / b).powi(2) <= 1.0 {
                                inside += 1;
                            }
                        }
                    }
                    let f = inside as f64 / (S * S) as f64;
                    img[y * w + x] = img[y * w + x] * (1.0 - f) + BLACK * f;
                }
            }
        }
        img.iter()
            .map(|v| (v + noise * gaussian(rng)).round().clamp(0.0, 255.0) as u8)
            .collect()
    }

    fn grid_dots(rng: &mut ChaCha8Rng) -> Vec<(f64, f64, f64, f64, f64)> {
        let mut dots = Vec::new();
        for row in 0..3 {
            for col in 0..8 {
                dots.push((
                    70.0 + 70.0 * col as f64 + rng.random_range(-0.5..0.5),
                    170.0 + 70.0 * row as f64 + rng.random_range(-0.5..0.5),
                    rng.random_range(12.0..15.0),
                    rng.random_range(12.0..15.0),
                    rng.random_range(0.0..3.0),
                ));
            }
        }
        dots
    }

    fn predictions(dots: &[(f64, f64, f64, f64, f64)], rng: &mut ChaCha8Rng) -> Vec<Point2<f64>> {
        dots.iter()
            .map(|d| {
                Point2::new(
                    d.0 + rng.random_range(-8.0..8.0),
                    d.1 + rng.random_range(-8.0..8.0),
                )
            })
            .collect()
    }

    #[test]
    fn finds_antialiased_dots_to_sub_pixel_accuracy() {
        for (noise, tol) in [(0.0, 0.02), (4.0, 0.1)] {
            let mut rng = ChaCha8Rng::seed_from_u64(21);
            let dots = grid_dots(&mut rng);
            let img = render(640, 480, &dots, noise, &mut rng);
            let pred = predictions(&dots, &mut rng);
            let found = detect_target_points(640, 480, &img, &pred).unwrap();
            let mut worst: f64 = 0.0;
            for (d, f) in dots.iter().zip(&found) {
                let f = f.expect("every dot found");
                worst = worst.max((f - Point2::new(d.0, d.1)).norm());
            }
            assert!(
                worst < tol,
                "noise {noise}: worst centroid error {worst} px"
            );
        }
    }

    #[test]
    fn missing_ambiguous_duplicate_and_border_dots_are_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut dots = grid_dots(&mut rng);
        let missing = dots.remove(3);
        // A second dot inside the gate of dot 5.
        let extra = (dots[5].0 + 18.0, dots[5].1 + 18.0, 5.0, 5.0, 0.0);
        // A dot cut by the left border.
        let border = (3.0, 60.0, 10.0, 10.0, 0.0);
        let mut drawn = dots.clone();
        drawn.push(extra);
        drawn.push(border);
        let img = render(640, 480, &drawn, 2.0, &mut rng);
        let mut pred: Vec<Point2<f64>> = dots.iter().map(|d| Point2::new(d.0, d.1)).collect();
        pred.push(Point2::new(missing.0, missing.1));
        pred.push(Point2::new(border.0 + 2.0, border.1));
        let found = detect_target_points(640, 480, &img, &pred).unwrap();
        assert!(found[5].is_none(), "ambiguous gate must give None");
        assert!(found[dots.len()].is_none(), "missing dot must give None");
        assert!(found[dots.len() + 1].is_none(), "border dot must give None");
        let ok = found.iter().filter(|f| f.is_some()).count();
        assert_eq!(ok, dots.len() - 1);

        // Two predictions claiming the same blob with an explicit, wide gate.
        let pred2 = vec![
            Point2::new(dots[0].0 - 5.0, dots[0].1),
            Point2::new(dots[0].0 + 5.0, dots[0].1),
        ];
        let opts = DetectOptions {
            gate_px: Some(20.0),
            ..DetectOptions::default()
        };
        let found2 = detect_target_points_with(640, 480, &img, &pred2, &opts).unwrap();
        assert_eq!(found2, vec![None, None]);
    }

    #[test]
    fn blank_image_finds_nothing_and_bad_input_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let img = render(64, 48, &[], 3.0, &mut rng);
        let pred = [Point2::new(10.0, 10.0), Point2::new(40.0, 30.0)];
        assert_eq!(
            detect_target_points(64, 48, &img, &pred).unwrap(),
            vec![None, None]
        );
        assert!(matches!(
            detect_target_points(64, 47, &img, &pred),
            Err(DetectError::BufferSize {
                expected: 3008,
                actual: 3072,
                ..
            })
        ));
        assert!(matches!(
            detect_target_points(0, 48, &img, &pred),
            Err(DetectError::ImageSize { .. })
        ));
        assert!(matches!(
            detect_target_points(64, 48, &img, &[Point2::new(f64::NAN, 1.0)]),
            Err(DetectError::NonFinitePrediction { index: 0, .. })
        ));
    }
}
