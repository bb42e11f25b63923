//! Hole detection on the image files users bring (`tubedock detect-holes`): decodes an 8-bit
//! grey or RGB PNG/JPEG (colour is converted to luma), runs the engine's image-mode detector
//! and returns the per-image document ([`Detections`]). Pixels: (0,0) at the centre of the
//! top-left pixel, x right, y down. Reads the file it is named; prints nothing.

use std::time::Instant;

use serde::Serialize;

use crate::engine::vision::{
    GrayImage, HoleStatus, ImageDetectParams, Polarity, VisionError, detect_holes_image,
};
use crate::tools::Report;

/// Why one image gave no detections (each names the file).
#[derive(Debug, thiserror::Error)]
pub enum ImageFileError {
    #[error("{path}: cannot open: {source}")]
    Open {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a decodable PNG/JPEG image: {source}")]
    Decode {
        path: String,
        source: image::ImageError,
    },
    /// The detector refused the image or the radius range.
    #[error("{path}: {source}")]
    Detect { path: String, source: VisionError },
}

/// `v` rounded to `digits` decimals.
pub(crate) fn round_to(v: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (v * s).round() / s
}

/// One open hole found: centre and radius in px (rounded to 0.001 and 0.01 px), score in
/// [0, 1] (rounded to 0.001), `partial` when the rim leaves the image.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectedHole {
    pub x: f64,
    pub y: f64,
    pub r: f64,
    pub score: f64,
    pub partial: bool,
}

/// `detect-holes --json`'s line for one image.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Detections {
    /// The path as given.
    pub image: String,
    pub width: usize,
    pub height: usize,
    /// Open holes only (plugged and sleeved holes are not hole centres).
    pub holes: Vec<DetectedHole>,
    /// Wall-clock time of the detection without decoding, ms (rounded to 0.001): a timing.
    pub ms: f64,
}

impl Report for Detections {
    /// A line with the count and time, then one line per hole.
    fn text(&self) -> Result<String, serde_json::Error> {
        use std::fmt::Write;
        let mut s = format!(
            "{}: {} holes ({:.2} ms)",
            self.image,
            self.holes.len(),
            self.ms
        );
        for h in &self.holes {
            let _ = write!(
                s,
                "\n  x {:8.2}  y {:8.2}  r {:6.2}  score {:.2}{}",
                h.x,
                h.y,
                h.r,
                h.score,
                if h.partial { "  (partial)" } else { "" }
            );
        }
        Ok(s)
    }
}

/// `detect-holes --json`'s line for an image that could not be read or searched.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectionFailure {
    pub image: String,
    pub error: String,
}

impl Report for DetectionFailure {}

/// Detects holes in one PNG/JPEG file (8-bit grey or RGB; colour is converted to luma) in
/// image mode and returns the `detect-holes --json` line, `ms` the detection time without
/// decoding. A one-sided radius range gets its other end at a factor of two. Errors name the
/// file and the reason.
pub fn detect_holes_file(
    path: &str,
    min_r: Option<f64>,
    max_r: Option<f64>,
    polarity_bright: bool,
) -> Result<Detections, ImageFileError> {
    let path_owned = || path.to_string();
    let img = image::ImageReader::open(path)
        .map_err(|source| ImageFileError::Open {
            path: path_owned(),
            source,
        })?
        .with_guessed_format()
        .map_err(|source| ImageFileError::Read {
            path: path_owned(),
            source,
        })?
        .decode()
        .map_err(|source| ImageFileError::Decode {
            path: path_owned(),
            source,
        })?;
    let grey = img.to_luma8();
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    let mut params = ImageDetectParams::default();
    if let Some(r) = min_r {
        params.radius_min_px = r;
    }
    if let Some(r) = max_r {
        params.radius_max_px = r;
    }
    if min_r.is_some() != max_r.is_some() {
        // Keep a one-sided range sensible: the other end follows at a factor of two.
        if let Some(r) = min_r
            && params.radius_max_px <= r
        {
            params.radius_max_px = 2.0 * r;
        }
        if let Some(r) = max_r
            && params.radius_min_px >= r
        {
            params.radius_min_px = 0.5 * r;
        }
    }
    params.search.polarity = if polarity_bright {
        Polarity::BrightHoles
    } else {
        Polarity::DarkHoles
    };
    let raw = grey.as_raw();
    let detect_err = |source| ImageFileError::Detect {
        path: path_owned(),
        source,
    };
    let t0 = Instant::now();
    let gray = GrayImage::new(w, h, raw).map_err(detect_err)?;
    let holes = detect_holes_image(&gray, &params).map_err(detect_err)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok(Detections {
        image: path_owned(),
        width: w,
        height: h,
        holes: holes
            .iter()
            .filter(|h| h.status == HoleStatus::Open)
            .map(|h| DetectedHole {
                x: round_to(h.centre_px.x, 3),
                y: round_to(h.centre_px.y, 3),
                r: round_to(h.radius_px, 2),
                score: round_to(h.score, 3),
                partial: h.partial,
            })
            .collect(),
        ms: round_to(ms, 3),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::synth::vision::{SynthOptions, render_view};

    #[test]
    fn detect_holes_file_writes_the_issue_format_and_refuses_non_images() {
        let view = render_view(&SynthOptions::default(), 1_000_003);
        let dir = std::env::temp_dir().join(format!("vision_cli_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // RGB PNG: the CLI converts to grey.
        let rgb: Vec<u8> = view.pixels.iter().flat_map(|&g| [g, g, g]).collect();
        let path = dir.join("view.png");
        image::RgbImage::from_raw(view.width as u32, view.height as u32, rgb)
            .unwrap()
            .save(&path)
            .unwrap();
        let p = path.to_str().unwrap();
        let v = detect_holes_file(p, None, None, false).unwrap();
        assert_eq!(v.image, p);
        assert_eq!(v.width, 640);
        assert_eq!(v.height, 480);
        assert!(v.ms >= 0.0);
        let gray = GrayImage::new(view.width, view.height, &view.pixels).unwrap();
        let open = detect_holes_image(&gray, &ImageDetectParams::default())
            .unwrap()
            .into_iter()
            .filter(|h| h.status == HoleStatus::Open)
            .count();
        assert_eq!(v.holes.len(), open);
        let doc = v.document().unwrap();
        for h in doc["holes"].as_array().unwrap() {
            assert_eq!(
                crate::tools::keys(h),
                ["partial", "r", "score", "x", "y"],
                "{h}"
            );
        }
        // Not an image, missing file, bad radius range: errors naming the file.
        let junk = dir.join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        let e = detect_holes_file(junk.to_str().unwrap(), None, None, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("junk.png"), "{e}");
        assert!(detect_holes_file("/nonexistent/x.png", None, None, false).is_err());
        assert!(detect_holes_file(p, Some(f64::NAN), None, false).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
