//! The calibration points file (`tubedock calibrate --points FILE.json [--fixed-center]
//! [--json]`): parses the issue's format, runs Tsai's calibration and returns the issue's
//! output document ([`CalibrationOutput`]). Not engine code: it parses JSON text and reads no
//! file (the caller passes the file's text); it prints nothing.
//!
//! Units as in the issue's formats: mm for the world and the sensor, px for the image.

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::engine::calibration::{
    CalibrationError, CalibrationInput, CalibrationOptions, CalibrationPoint, ErrorStats, calibrate,
};
use crate::tools::Report;

/// What the points file or the calibration refused.
#[derive(Debug, thiserror::Error)]
pub enum PointsFileError {
    /// Not JSON, or not the points format (serde names the field, line and column).
    #[error("malformed points file: {0}")]
    Malformed(#[from] serde_json::Error),
    /// Too few points, collinear points, a coplanar target parallel to the image plane,
    /// non-finite values, non-convergence (the engine's message says which).
    #[error("calibration failed: {0}")]
    Calibration(#[from] CalibrationError),
}

/// The issue's input format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointsFile {
    pub image_size: [u32; 2],
    pub center_px: [f64; 2],
    pub pixel_size_mm: [f64; 2],
    pub points: Vec<PointEntry>,
}

/// One correspondence: a target point (mm) and where it was seen (px).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointEntry {
    pub world_mm: [f64; 3],
    pub image_px: [f64; 2],
}

/// `tubedock calibrate`'s output document (the issue's format): the Tsai intrinsics, the
/// pose of the target in the camera (`R`, `T_mm`: camera from world) and the fit's residuals.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationOutput {
    /// Always `"tsai"`.
    pub model: &'static str,
    pub f_mm: f64,
    pub kappa1: f64,
    pub kappa2: f64,
    pub sx: f64,
    pub center_px: [f64; 2],
    pub pixel_size_mm: [f64; 2],
    #[serde(rename = "R")]
    pub rotation: [[f64; 3]; 3],
    #[serde(rename = "T_mm")]
    pub t_mm: [f64; 3],
    pub rms_px: f64,
    /// Object-space error of the fit points, mm.
    pub object_err_mm: ErrorStats,
    pub iterations: usize,
}

impl Report for CalibrationOutput {
    /// One line: the intrinsics, the centre and the residuals.
    fn text(&self) -> Result<String, serde_json::Error> {
        Ok(format!(
            "tsai: f = {:.4} mm, kappa1 = {:.4e}, kappa2 = {:.4e}, sx = {:.5}, centre {}, rms {:.4} px, object error mean {:.4} mm max {:.4} mm ({} iterations)",
            self.f_mm,
            self.kappa1,
            self.kappa2,
            self.sx,
            serde_json::to_string(&self.center_px)?,
            self.rms_px,
            self.object_err_mm.mean,
            self.object_err_mm.max,
            self.iterations
        ))
    }
}

/// Runs `tubedock calibrate`: parses the points file (the issue's format), calibrates, and
/// returns the issue's output document. Errors name the problem (malformed JSON with its line
/// and column, too few points, collinear points, a coplanar target parallel to the image
/// plane, non-finite values, non-convergence).
pub fn run_calibrate(
    points_json: &str,
    fixed_center: bool,
) -> Result<CalibrationOutput, PointsFileError> {
    let file: PointsFile = serde_json::from_str(points_json)?;
    let input = CalibrationInput {
        image_size: file.image_size,
        center_px: file.center_px,
        pixel_size_mm: file.pixel_size_mm,
        points: file
            .points
            .iter()
            .map(|p| CalibrationPoint {
                world_mm: Point3::from(p.world_mm),
                image_px: Point2::from(p.image_px),
            })
            .collect(),
        held_out: Vec::new(),
    };
    let options = CalibrationOptions {
        fixed_center,
        ..CalibrationOptions::default()
    };
    let cal = calibrate(&input, &options)?;
    let k = cal.intrinsics;
    Ok(CalibrationOutput {
        model: "tsai",
        f_mm: k.f_mm,
        kappa1: k.kappa1,
        kappa2: k.kappa2,
        sx: k.sx,
        center_px: k.center_px,
        pixel_size_mm: k.pixel_size_mm,
        rotation: cal.rotation,
        t_mm: cal.t_mm,
        rms_px: cal.residuals.rms_px,
        object_err_mm: ErrorStats {
            mean: cal.residuals.object_err_mm.mean,
            max: cal.residuals.object_err_mm.max,
        },
        iterations: cal.iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::calibration::TwoPlaneTarget;
    use crate::sim::synth::calibration::{draw_synthetic_camera, synthesize_scene};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use serde_json::{Value, json};

    fn scene_json(
        seed: u64,
        noise_px: f64,
    ) -> (String, crate::sim::synth::calibration::SyntheticCamera) {
        let target = TwoPlaneTarget::report_default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cam = draw_synthetic_camera(&mut rng, &target, 6f64.to_radians());
        let scene = synthesize_scene(&cam, &target.points_mm(), &[], noise_px, &mut rng);
        let file = PointsFile {
            image_size: scene.input.image_size,
            center_px: scene.input.center_px,
            pixel_size_mm: scene.input.pixel_size_mm,
            points: scene
                .input
                .points
                .iter()
                .map(|p| PointEntry {
                    world_mm: [p.world_mm.x, p.world_mm.y, p.world_mm.z],
                    image_px: [p.image_px.x, p.image_px.y],
                })
                .collect(),
        };
        (serde_json::to_string(&file).unwrap(), cam)
    }

    #[test]
    fn calibrate_returns_the_issue_json() {
        let (text, cam) = scene_json(5, 0.0);
        let out = run_calibrate(&text, false).unwrap();
        let doc = out.document().unwrap();
        assert_eq!(
            crate::tools::keys(&doc),
            [
                "R",
                "T_mm",
                "center_px",
                "f_mm",
                "iterations",
                "kappa1",
                "kappa2",
                "model",
                "object_err_mm",
                "pixel_size_mm",
                "rms_px",
                "sx"
            ]
        );
        assert_eq!(doc["model"], "tsai");
        assert_eq!(
            doc["object_err_mm"],
            json!({"max": out.object_err_mm.max, "mean": out.object_err_mm.mean})
        );
        let f = out.f_mm;
        assert!((f - cam.truth.intrinsics.f_mm).abs() < 1e-6 * f);
        assert_eq!(doc["R"].as_array().unwrap().len(), 3);
        assert!(out.object_err_mm.max < 1e-8);
        assert!(out.iterations > 0);

        let fixed = run_calibrate(&text, true).unwrap();
        assert_eq!(fixed.center_px, cam.given_center_px);
    }

    #[test]
    fn calibrate_names_what_is_wrong() {
        let err = |text: &str| run_calibrate(text, false).unwrap_err().to_string();
        let e = err("{\"image_size\":[640,480]");
        assert!(e.contains("malformed"), "{e}");
        let e = err(
            r#"{"image_size":[640,480],"center_px":[320.0,240.0],"pixel_size_mm":[0.0074,0.0074],"pionts":[]}"#,
        );
        assert!(e.contains("pionts"), "{e}");
        // JSON has no NaN; an overflowing number is refused by the parser.
        let (text, _) = scene_json(5, 0.0);
        let bad = text.replacen("\"image_px\":[", "\"image_px\":[1e999,", 1);
        assert!(run_calibrate(&bad, false).is_err());
        // Too few points.
        let v: Value = serde_json::from_str(&text).unwrap();
        let mut few = v.clone();
        let pts = v["points"].as_array().unwrap();
        few["points"] = json!(
            [0usize, 1, 5, 13, 18]
                .iter()
                .map(|&i| pts[i].clone())
                .collect::<Vec<_>>()
        );
        let e = err(&few.to_string());
        assert!(
            e.contains("non-coplanar calibration needs at least 7 points, got 5"),
            "{e}"
        );
    }
}
