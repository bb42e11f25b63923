//! The network camera on real TCP sockets (issue 17): the camera driver (`HttpCamera`) reading
//! the emulated camera (`sim::emulator::camera`) that serves a simulated cell's camera, against
//! the same cell's camera read in process; then cameras that fail the way real ones do (a
//! wrong path, garbage, too much, silence, a closed port, a reboot) and a JPEG camera.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tubedock::drivers::http_camera::{HttpCamera, MAX_BODY_BYTES};
use tubedock::drivers::sim::{SimCell, SimClock};
use tubedock::drivers::{BoxFuture, Camera, DriverError, GrayImage, LinkState};
use tubedock::sim::emulator::camera::{SNAPSHOT_PATH, serve_camera};
use tubedock::sim::world::TrueWorld;

const TIMEOUT: Duration = Duration::from_secs(5);

/// A simulated cell (seed 4) that never sleeps, its arm at home.
fn cell() -> Arc<SimCell> {
    let c = tubedock::setup::load_cell(None).unwrap();
    let w = TrueWorld::draw(c.scenario.clone(), &c.truth, &c.arm, 4, None).unwrap();
    SimCell::new(w, c.scenario.arm.home_rad, SimClock::AsFastAsPossible).unwrap()
}

/// The emulated camera serving `camera` on a fresh port.
async fn emulated(camera: Arc<dyn Camera>) -> SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(serve_camera(listener, camera));
    addr
}

fn snapshot_url(addr: SocketAddr) -> String {
    format!("http://{addr}{SNAPSHOT_PATH}")
}

/// Reads a request's head (up to its blank line, or EOF).
async fn read_head(s: &mut TcpStream) {
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf).await {
            Ok(0) | Err(_) => return,
            Ok(n) => head.extend_from_slice(&buf[..n]),
        }
    }
}

/// A server that answers every request with exactly `answer`, then closes.
async fn raw_server(answer: Vec<u8>) -> SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        while let Ok((mut s, _)) = listener.accept().await {
            let answer = answer.clone();
            tokio::spawn(async move {
                read_head(&mut s).await;
                let _ = s.write_all(&answer).await;
                let _ = s.shutdown().await;
            });
        }
    });
    addr
}

/// A 200 answer carrying `body` as `content_type`.
fn answer(content_type: &str, body: &[u8]) -> Vec<u8> {
    let mut a = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    a.extend_from_slice(body);
    a
}

/// `n` pseudo-random bytes (xorshift64, fixed seed).
fn noise(n: usize) -> Vec<u8> {
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 56) as u8
        })
        .collect()
}

fn median_ms(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_image_over_http_equals_the_in_process_capture_pixel_for_pixel_and_in_time() {
    let (served, local) = (cell(), cell());
    let addr = emulated(served.hardware().camera).await;
    let camera = HttpCamera::new(&snapshot_url(addr), TIMEOUT).unwrap();
    let direct = local.hardware().camera;
    let (mut over_http_ms, mut in_process_ms) = (Vec::new(), Vec::new());
    let mut size_px = (0, 0);
    for k in 0..10 {
        let t = Instant::now();
        let got = camera.capture().await.unwrap();
        over_http_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let want = direct.capture().await.unwrap();
        in_process_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!((got.width, got.height), (want.width, want.height));
        assert_eq!(got.t_s.to_bits(), want.t_s.to_bits(), "capture {k}");
        assert_eq!(got.pixels.len(), want.pixels.len());
        let differ = got.pixels.iter().zip(&want.pixels).filter(|(a, b)| a != b);
        assert_eq!(differ.count(), 0, "capture {k}: pixels differ");
        size_px = (got.width, got.height);
    }
    let s = camera.status();
    assert_eq!((s.link, s.why.as_deref()), (LinkState::Up, None));
    assert!(
        s.last_frame_age_ms.is_some() && s.errors.is_empty(),
        "{s:?}"
    );
    // The wire alone (PNG encoding, HTTP, decoding): a camera that serves a frame it holds.
    let still = direct.capture().await.unwrap();
    let addr = emulated(Arc::new(Still(still.clone()))).await;
    let camera = HttpCamera::new(&snapshot_url(addr), TIMEOUT).unwrap();
    let mut wire_ms = Vec::new();
    for _ in 0..10 {
        let t = Instant::now();
        assert_eq!(camera.capture().await.unwrap().pixels, still.pixels);
        wire_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (w, h) = size_px;
    eprintln!(
        "camera over HTTP ({w}x{h} px, PNG, loopback), median of 10 captures: {:.1} ms \
         (rendering in process: {:.1} ms; the wire alone, encode + HTTP + decode: {:.2} ms)",
        median_ms(over_http_ms),
        median_ms(in_process_ms),
        median_ms(wire_ms)
    );
}

/// A camera that gives the same frame every time.
struct Still(GrayImage);

impl Camera for Still {
    fn capture(&self) -> BoxFuture<'_, Result<GrayImage, DriverError>> {
        Box::pin(async { Ok(self.0.clone()) })
    }

    fn status(&self) -> tubedock::drivers::DeviceStatus {
        tubedock::drivers::DeviceStatus::up(None)
    }
}

#[tokio::test]
async fn a_wrong_path_is_a_named_404_and_the_link_goes_down() {
    let addr = emulated(cell().hardware().camera).await;
    let url = format!("http://{addr}/snapshot.jpg");
    let camera = HttpCamera::new(&url, TIMEOUT).unwrap();
    let e = camera.capture().await.unwrap_err();
    assert!(
        matches!(&e, DriverError::Protocol(m) if m.contains("404") && m.contains(&url)),
        "{e}"
    );
    let s = camera.status();
    assert_eq!(s.link, LinkState::Down);
    assert!(s.why.as_deref().is_some_and(|w| w.contains("404")), "{s:?}");
    assert_eq!(s.errors.get("http"), Some(&1), "{s:?}");
    assert_eq!(s.last_frame_age_ms, None);
    // The right path on the same camera.
    let good = HttpCamera::new(&snapshot_url(addr), TIMEOUT).unwrap();
    good.capture().await.unwrap();
    assert_eq!(good.status().link, LinkState::Up);
}

/// A camera that cannot capture.
struct Capped;

impl Camera for Capped {
    fn capture(&self) -> BoxFuture<'_, Result<GrayImage, DriverError>> {
        Box::pin(async { Err(DriverError::Io("the lens cap is on".into())) })
    }

    fn status(&self) -> tubedock::drivers::DeviceStatus {
        tubedock::drivers::DeviceStatus::up(None)
    }
}

#[tokio::test]
async fn a_capture_that_fails_at_the_camera_is_a_503_with_its_reason() {
    let addr = emulated(Arc::new(Capped)).await;
    let camera = HttpCamera::new(&snapshot_url(addr), TIMEOUT).unwrap();
    let e = camera.capture().await.unwrap_err().to_string();
    assert!(e.contains("503") && e.contains("the lens cap is on"), "{e}");
    assert_eq!(camera.status().errors.get("http"), Some(&1));
}

#[tokio::test]
async fn garbage_and_broken_images_are_decode_errors() {
    let addr = raw_server(answer("image/png", &noise(10_000))).await;
    let camera = HttpCamera::new(&format!("http://{addr}/snap"), TIMEOUT).unwrap();
    let e = camera.capture().await.unwrap_err().to_string();
    assert!(
        e.contains("neither PNG nor JPEG") && e.contains("Content-Type: image/png"),
        "{e}"
    );
    // A PNG's signature, then noise.
    let mut broken = b"\x89PNG\r\n\x1a\n".to_vec();
    broken.extend(noise(10_000));
    let addr = raw_server(answer("image/png", &broken)).await;
    let camera2 = HttpCamera::new(&format!("http://{addr}/snap"), TIMEOUT).unwrap();
    let e = camera2.capture().await.unwrap_err().to_string();
    assert!(
        e.contains("PNG image") && e.contains("does not decode"),
        "{e}"
    );
    for c in [&camera, &camera2] {
        let s = c.status();
        assert_eq!(s.link, LinkState::Down);
        assert_eq!(s.errors.get("decode"), Some(&1), "{s:?}");
    }
}

#[tokio::test]
async fn a_body_over_32_mib_is_refused_without_reading_it_to_its_end() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (written_tx, written_rx) = tokio::sync::oneshot::channel();
    tokio::spawn(async move {
        let (mut s, _) = listener.accept().await.unwrap();
        read_head(&mut s).await;
        // No length: the body runs until the connection closes.
        let head = "HTTP/1.1 200 OK\r\nContent-Type: image/png\r\n\r\n";
        let mut written = 0usize;
        let chunk = vec![0u8; 1 << 20];
        if s.write_all(head.as_bytes()).await.is_ok() {
            while written < 256 << 20 && s.write_all(&chunk).await.is_ok() {
                written += chunk.len();
            }
        }
        let _ = written_tx.send(written);
    });
    let camera = HttpCamera::new(&format!("http://{addr}/snap"), TIMEOUT).unwrap();
    let e = camera.capture().await.unwrap_err().to_string();
    assert!(e.contains("more than 32 MiB"), "{e}");
    assert_eq!(camera.status().errors.get("decode"), Some(&1));
    let written = written_rx.await.unwrap();
    assert!(
        (MAX_BODY_BYTES..64 << 20).contains(&written),
        "the server wrote {} MiB",
        written >> 20
    );
    // A length over the limit, declared: refused from the head.
    let head = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
        MAX_BODY_BYTES + 1
    );
    let addr = raw_server(head.into_bytes()).await;
    let camera = HttpCamera::new(&format!("http://{addr}/snap"), TIMEOUT).unwrap();
    let e = camera.capture().await.unwrap_err().to_string();
    assert!(e.contains("more than 32 MiB"), "{e}");
}

#[tokio::test]
async fn a_camera_that_never_answers_times_out_within_the_timeout() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok((s, _)) = listener.accept().await {
            held.push(s);
        }
    });
    let timeout = Duration::from_millis(300);
    let camera = HttpCamera::new(&format!("http://{addr}/snap"), timeout).unwrap();
    let t = Instant::now();
    let e = camera.capture().await.unwrap_err();
    let took = t.elapsed();
    assert_eq!(e, DriverError::Timeout { seconds: 0.3 });
    assert!(took >= timeout && took < timeout * 2, "{took:?}");
    let s = camera.status();
    assert_eq!(s.link, LinkState::Down);
    assert_eq!(s.errors.get("timeouts"), Some(&1), "{s:?}");
    eprintln!(
        "silent camera: Timeout after {:.0} ms (timeout 300 ms)",
        took.as_secs_f64() * 1e3
    );
}

#[tokio::test]
async fn a_camera_that_comes_back_on_its_address_is_found_again() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let camera = HttpCamera::new(&snapshot_url(addr), TIMEOUT).unwrap();
    assert_eq!(camera.status().link, LinkState::Up, "not yet asked");
    let e = camera.capture().await.unwrap_err();
    assert!(
        matches!(&e, DriverError::Io(m) if m.contains("cannot connect") && m.contains(&addr.to_string())),
        "{e}"
    );
    let s = camera.status();
    assert_eq!(s.link, LinkState::Down);
    assert!(
        s.why
            .as_deref()
            .is_some_and(|w| w.contains("cannot connect"))
    );
    assert_eq!(s.errors.get("http"), Some(&1));
    // The camera reboots onto the same address; the next capture finds it.
    let listener = TcpListener::bind(addr).await.unwrap();
    tokio::spawn(serve_camera(listener, cell().hardware().camera));
    camera.capture().await.unwrap();
    let s = camera.status();
    assert_eq!((s.link, s.why), (LinkState::Up, None));
    assert!(s.last_frame_age_ms.is_some());
    assert_eq!(s.errors.get("http"), Some(&1), "counts are kept");
}

#[tokio::test]
async fn a_jpeg_camera_gives_a_gray_image_of_its_size() {
    let (w, h) = (320u32, 240u32);
    let rgb = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 128])
    });
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .encode_image(&rgb)
        .unwrap();
    let addr = raw_server(answer("image/jpeg", &jpeg)).await;
    let camera = HttpCamera::new(&format!("http://{addr}/cgi-bin/snap?res=qvga"), TIMEOUT).unwrap();
    let got = camera.capture().await.unwrap();
    assert_eq!(
        (got.width, got.height, got.pixels.len()),
        (w, h, (w * h) as usize)
    );
    // No X-Capture-Time-S: seconds since the driver was made.
    assert!(
        (0.0..TIMEOUT.as_secs_f64()).contains(&got.t_s),
        "{}",
        got.t_s
    );
    let want = image::DynamicImage::ImageRgb8(rgb).into_luma8();
    let mean_abs_diff = got
        .pixels
        .iter()
        .zip(want.as_raw())
        .map(|(a, b)| f64::from(a.abs_diff(*b)))
        .sum::<f64>()
        / f64::from(w * h);
    assert!(
        mean_abs_diff < 3.0,
        "JPEG luma off by {mean_abs_diff:.2} on average"
    );
}
