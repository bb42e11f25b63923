//! `tubedock bench render`: the simulated camera's time to render one 640 × 480 frame of the
//! true tubesheet, of the calibration target, and of both. A timing benchmark: the `*_ms`
//! fields are wall-clock; the sizes and hole counts are fixed. Single-threaded; prints
//! nothing.

use std::time::Instant;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::engine::camera::TsaiIntrinsics;
use crate::sim::render::{
    CameraRenderer, Frame, Lighting, Materials, RenderError, TrueFace, TwoPlaneTarget,
    render_target, square_grid,
};
use crate::tools::Report;

/// Per-frame wall-clock times of one view, ms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameTimes {
    pub median_ms: f64,
    pub p95_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
}

/// `tubedock bench render`'s document: the face view's figures at the top level, the other
/// two views' times under their names.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RenderBench {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub holes_total: usize,
    /// True holes in the last face frame.
    pub holes_in_view: usize,
    #[serde(flatten)]
    pub face: FrameTimes,
    pub target: FrameTimes,
    pub face_with_target: FrameTimes,
}

impl Report for RenderBench {}

/// Median, 95th percentile, min and max of per-frame times (ms); at least one time.
fn stats(mut times_ms: Vec<f64>) -> FrameTimes {
    times_ms.sort_by(f64::total_cmp);
    let pick = |q: f64| times_ms[(((times_ms.len() - 1) as f64) * q).round() as usize];
    FrameTimes {
        median_ms: pick(0.5),
        p95_ms: pick(0.95),
        min_ms: pick(0.0),
        max_ms: pick(1.0),
    }
}

/// Times `frames` calls of `render` (at least 1); returns the times and the last frame.
fn time_frames(
    frames: usize,
    mut render: impl FnMut(usize) -> Result<Frame, RenderError>,
) -> Result<(Vec<f64>, Frame), RenderError> {
    let start = Instant::now();
    let mut last = render(0)?;
    let mut times = vec![start.elapsed().as_secs_f64() * 1e3];
    for i in 1..frames {
        let start = Instant::now();
        last = render(i)?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok((times, last))
}

/// Renders `frames` frames (at least 1) of each of three views with the nominal 640 × 480
/// camera, timing each call (truth included):
/// - `face`: the mock-up tubesheet — a 60 × 60 grid of 19.05 mm holes at 31.75 mm pitch
///   (3,600 holes) with frayed rims, bowed 2° at 0.9 m from its centre, seeded uneven lighting
///   and noise — from 150 mm below the face, pose and seed varying slightly per frame;
/// - `target`: the two-plane calibration target alone at 150 mm, tilted 10°;
/// - `face_with_target`: the target 100 mm in front of the camera over the face.
///
/// Errors when a scene cannot be built or rendered.
pub fn bench_render(frames: usize) -> Result<RenderBench, RenderError> {
    let frames = frames.max(1);
    let pitch_m = 0.03175;
    let holes = square_grid(60, 60, pitch_m, 0.5 * 0.01905, true, 42);
    let holes_total = holes.len();
    let centre = 29.5 * pitch_m;
    let face = TrueFace::bowed([centre, centre], 2f64.to_radians(), 0.9)?;
    let renderer = CameraRenderer::new(holes, face, Lighting::random(7), Materials::default())?;
    let intrinsics = TsaiIntrinsics::nominal();
    let site = [10.3 * pitch_m, 12.6 * pitch_m];
    let face_z = face.sag(site[0], site[1]).unwrap_or(0.0);
    let pose = |i: usize| {
        let k = i as f64;
        Isometry3::from_parts(
            Translation3::new(site[0] + 0.001 * k, site[1], face_z - 0.15),
            UnitQuaternion::from_euler_angles(
                0.01 * (k * 0.7).sin(),
                0.01 * (k * 0.3).cos(),
                0.05 * k,
            ),
        )
    };
    let (face_times, last) =
        time_frames(frames, |i| renderer.render(&intrinsics, &pose(i), i as u64))?;

    let target = TwoPlaneTarget::report_default();
    let down = UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI);
    let tilt = UnitQuaternion::from_scaled_axis(Vector3::y() * 10f64.to_radians());
    let camera_from_target = Isometry3::from_parts(
        Translation3::from(tilt * Vector3::new(0.0, 0.0, 0.15)),
        tilt * down,
    )
    .inverse();
    let (target_times, _) = time_frames(frames, |i| {
        render_target(
            &target,
            &intrinsics,
            &camera_from_target,
            &Lighting::random(3),
            i as u64,
        )
    })?;
    let near_target = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.1), down);
    let (both_times, _) = time_frames(frames, |i| {
        renderer.render_with_target(&intrinsics, &pose(i), &target, &near_target, i as u64)
    })?;

    Ok(RenderBench {
        frames,
        width: intrinsics.image_size[0],
        height: intrinsics.image_size[1],
        holes_total,
        holes_in_view: last.truth.len(),
        face: stats(face_times),
        target: stats(target_times),
        face_with_target: stats(both_times),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Timing in a debug build means little; this checks the benchmark runs and reports.
    #[test]
    #[ignore = "renders 3 full frames: slow in debug; run with --ignored or use the example"]
    fn bench_reports_times() {
        let v = bench_render(1).unwrap();
        assert!(v.face.median_ms > 0.0, "{v:?}");
        assert!(v.target.p95_ms.is_finite());
        assert!(v.holes_in_view >= 4, "{v:?}");
    }
}
