//! The emulated network camera: a camera behind the driver trait (the simulator's) served the
//! way an industrial IP camera serves its snapshot, for [`crate::drivers::http_camera`] to read.
//!
//! `GET /snapshot.png` takes one capture and answers it as a PNG (lossless, so the pixels cross
//! exactly) with its time in `X-Capture-Time-S`, seconds, written so that it parses back to the
//! same `f64`. A capture that fails answers 503 with the error; any other path is 404.

use std::sync::Arc;

use axum::Router;
use axum::body::Body;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};

use crate::drivers::http_camera::CAPTURE_TIME_HEADER;
use crate::drivers::{Camera, GrayImage};

/// The path the snapshot is served at.
pub const SNAPSHOT_PATH: &str = "/snapshot.png";

/// Serves `camera`'s snapshots on `listener` until the listener fails.
pub async fn serve_camera(
    listener: tokio::net::TcpListener,
    camera: Arc<dyn Camera>,
) -> std::io::Result<()> {
    axum::serve(listener, router(camera)).await
}

/// The camera's routes, for serving on a listener of one's own.
pub fn router(camera: Arc<dyn Camera>) -> Router {
    Router::new()
        .route(SNAPSHOT_PATH, get(snapshot))
        .with_state(camera)
}

async fn snapshot(State(camera): State<Arc<dyn Camera>>) -> Response {
    // Rendering and encoding take a core for a while: off the async workers, so that nothing
    // else the process serves waits for them.
    let handle = tokio::runtime::Handle::current();
    let taken = tokio::task::spawn_blocking(move || {
        let image = handle
            .block_on(camera.capture())
            .map_err(|e| (StatusCode::SERVICE_UNAVAILABLE, e.to_string()))?;
        let png = encode_png(&image).map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e))?;
        Ok::<_, (StatusCode, String)>((image, png))
    })
    .await;
    let (image, png) = match taken {
        Ok(Ok(taken)) => taken,
        Ok(Err(refusal)) => return refusal.into_response(),
        Err(e) => {
            let why = format!("the capture failed: {e}");
            return (StatusCode::INTERNAL_SERVER_ERROR, why).into_response();
        }
    };
    Response::builder()
        .header(header::CONTENT_TYPE, "image/png")
        .header(header::CACHE_CONTROL, "no-store")
        // `{:?}` is the shortest text that parses back to the same f64.
        .header(CAPTURE_TIME_HEADER, format!("{:?}", image.t_s))
        .body(Body::from(png))
        .unwrap_or_else(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response())
}

/// The image as an 8-bit gray PNG, compressed for speed (a frame is served once, on a LAN):
/// deflate level 1 and no filter encoded a simulated 640x480 frame in 3.6 ms to 117 KiB, where
/// `CompressionType::Fast` took 8.4 ms and filters only made it larger (debug build, 2 cores).
fn encode_png(image: &GrayImage) -> Result<Vec<u8>, String> {
    let expected = u64::from(image.width) * u64::from(image.height);
    if image.pixels.len() as u64 != expected {
        return Err(format!(
            "the camera's {}x{} image has {} pixels, not {expected}",
            image.width,
            image.height,
            image.pixels.len()
        ));
    }
    let mut png = Vec::with_capacity(image.pixels.len() / 2);
    PngEncoder::new_with_quality(&mut png, CompressionType::Level(1), FilterType::NoFilter)
        .write_image(
            &image.pixels,
            image.width,
            image.height,
            image::ExtendedColorType::L8,
        )
        .map_err(|e| format!("cannot encode the camera's image as PNG: {e}"))?;
    Ok(png)
}
