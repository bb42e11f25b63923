//! The camera of a plant cell, a network camera read by its snapshot URL (issue 17), behind the
//! [`Camera`] trait: each capture is one HTTP/1.1 `GET` of `http://host[:port]/path[?query]`
//! answered by a PNG or a JPEG, the way industrial IP cameras are read, and becomes the 8-bit
//! grayscale [`GrayImage`] the docking procedures take.
//!
//! Every capture opens a new TCP connection, so a camera that rebooted is found again by the
//! next capture with no reconnect logic. The whole exchange (connect, head, body) is bounded by
//! the timeout given to [`HttpCamera::new`]; decoding is not, and runs off the async workers.
//! Plain `http://` only: cameras on a cell's network do not speak TLS.
//!
//! Time: `t_s` is the camera's own clock when it sends [`CAPTURE_TIME_HEADER`] (seconds, a
//! finite number), else seconds since the driver was made (the host's clock).
//!
//! The link ([`Camera::status`]) is judged by what the captures do: up until one fails (a
//! camera not yet asked has not failed, and showing it down at start would be a fault no one
//! can act on), down with the failure's reason after a failed capture, up again after a good
//! one. Errors are counted by kind: `timeouts`, `http` (connect and transfer failures, a status
//! other than 200), `decode` (not an image, too large, does not decode).

use std::pin::Pin;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{Request, StatusCode, Uri, header};
use http_body::Body as _;
use hyper_util::rt::TokioIo;
use image::ImageFormat;

use super::{BoxFuture, Camera, DeviceStatus, DriverError, GrayImage, LinkState};

/// The largest body read: a camera's frame is a few MiB, so more is a fault, not an image.
pub const MAX_BODY_BYTES: usize = 32 * 1024 * 1024;

/// The response header in which a camera may give the capture's time on its clock, seconds.
pub const CAPTURE_TIME_HEADER: &str = "x-capture-time-s";

/// How much of a refusal's `text/plain` body goes into the error, bytes.
const REFUSAL_TEXT_BYTES: usize = 256;

/// A network camera read by its snapshot URL.
pub struct HttpCamera {
    url: String,
    target: SnapshotUrl,
    timeout: Duration,
    made: Instant,
    health: Mutex<Health>,
}

/// Where a snapshot URL points.
#[derive(Debug, Clone, PartialEq, Eq)]
struct SnapshotUrl {
    /// Host name or address, IPv6 without its brackets.
    host: String,
    port: u16,
    /// `host[:port]` as written, for the `Host` header.
    authority: String,
    path_and_query: String,
}

/// What the captures so far have shown.
#[derive(Debug, Default)]
struct Health {
    /// Why the latest capture failed; `None` after a good one or before any.
    failure: Option<String>,
    last_image: Option<Instant>,
    timeouts: u64,
    http: u64,
    decode: u64,
}

/// The counter a failed capture goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FailureKind {
    Timeout,
    Http,
    Decode,
}

type Failure = (FailureKind, DriverError);

/// One answered `GET`, before decoding.
struct Snapshot {
    bytes: Vec<u8>,
    content_type: Option<String>,
    camera_t_s: Option<f64>,
}

impl HttpCamera {
    /// A camera read at `url` (`http://host[:port]/path[?query]`, port 80 by default), each
    /// capture bounded by `timeout`. Refuses any other URL, naming it and what is wrong.
    pub fn new(url: &str, timeout: Duration) -> Result<HttpCamera, DriverError> {
        let target = parse_url(url)
            .map_err(|reason| DriverError::Refused(format!("camera URL `{url}`: {reason}")))?;
        Ok(HttpCamera {
            url: url.to_string(),
            target,
            timeout,
            made: Instant::now(),
            health: Mutex::new(Health::default()),
        })
    }

    /// The URL the camera is read at.
    pub fn url(&self) -> &str {
        &self.url
    }

    async fn capture_once(&self) -> Result<GrayImage, Failure> {
        let snapshot = tokio::time::timeout(self.timeout, self.get())
            .await
            .map_err(|_| {
                let seconds = self.timeout.as_secs_f64();
                (FailureKind::Timeout, DriverError::Timeout { seconds })
            })??;
        let t_s = snapshot
            .camera_t_s
            .unwrap_or_else(|| self.made.elapsed().as_secs_f64());
        let url = self.url.clone();
        // A large JPEG takes long enough to decode to stall other tasks, and a decoder that
        // panics on hostile bytes fails this capture only.
        let (width, height, pixels) = tokio::task::spawn_blocking(move || decode(&snapshot, &url))
            .await
            .map_err(|e| DriverError::Protocol(format!("decoding failed: {e}")))
            .and_then(|decoded| decoded)
            .map_err(|e| (FailureKind::Decode, e))?;
        Ok(GrayImage {
            t_s,
            width,
            height,
            pixels,
        })
    }

    /// One `GET` on a new connection: the body of a 200 answer, its type and time.
    async fn get(&self) -> Result<Snapshot, Failure> {
        let url = &self.url;
        let http = |message: String| (FailureKind::Http, DriverError::Io(message));
        let stream = tokio::net::TcpStream::connect((self.target.host.as_str(), self.target.port))
            .await
            .map_err(|e| http(format!("cannot connect to camera {url}: {e}")))?;
        let (mut sender, connection) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .map_err(|e| http(format!("HTTP handshake with camera {url}: {e}")))?;
        let request = Request::get(self.target.path_and_query.as_str())
            .header(header::HOST, self.target.authority.as_str())
            .header(header::ACCEPT, "image/png, image/jpeg")
            .header(
                header::USER_AGENT,
                concat!("tubedock/", env!("CARGO_PKG_VERSION")),
            )
            .header(header::CONNECTION, "close")
            .body(Body::empty())
            .map_err(|e| http(format!("cannot build the request for camera {url}: {e}")))?;
        let exchange = async {
            let response = sender
                .send_request(request)
                .await
                .map_err(|e| http(format!("request to camera {url}: {e}")))?;
            let (head, body) = response.into_parts();
            let content_type = head
                .headers
                .get(header::CONTENT_TYPE)
                .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
            if head.status != StatusCode::OK {
                return Err(refusal(head.status, content_type, body, url).await);
            }
            let camera_t_s = head
                .headers
                .get(CAPTURE_TIME_HEADER)
                .and_then(|v| v.to_str().ok())
                .and_then(|s| s.trim().parse::<f64>().ok())
                .filter(|t| t.is_finite());
            let too_large = || {
                let message = format!(
                    "camera {url} sent more than {} MiB; no frame is that large",
                    MAX_BODY_BYTES >> 20
                );
                (FailureKind::Decode, DriverError::Protocol(message))
            };
            // A declared length over the limit is refused before anything is read.
            if body.size_hint().lower() > MAX_BODY_BYTES as u64 {
                return Err(too_large());
            }
            let (bytes, complete) = collect(body, MAX_BODY_BYTES)
                .await
                .map_err(|e| http(format!("reading the image from camera {url}: {e}")))?;
            if !complete {
                return Err(too_large());
            }
            Ok(Snapshot {
                bytes,
                content_type,
                camera_t_s,
            })
        };
        let mut exchange = std::pin::pin!(exchange);
        let mut connection = std::pin::pin!(connection);
        // The connection is driven while the answer is read; once it ends (`Connection:
        // close`), what it delivered is still read out of the body.
        tokio::select! {
            biased;
            answer = exchange.as_mut() => answer,
            _ = connection.as_mut() => exchange.await,
        }
    }

    fn record(&self, result: &Result<GrayImage, Failure>) {
        let mut h = self.health.lock().unwrap_or_else(|p| p.into_inner());
        match result {
            Ok(_) => {
                h.failure = None;
                h.last_image = Some(Instant::now());
            }
            Err((kind, e)) => {
                h.failure = Some(e.to_string());
                match kind {
                    FailureKind::Timeout => h.timeouts += 1,
                    FailureKind::Http => h.http += 1,
                    FailureKind::Decode => h.decode += 1,
                }
            }
        }
    }
}

impl Camera for HttpCamera {
    fn capture(&self) -> BoxFuture<'_, Result<GrayImage, DriverError>> {
        Box::pin(async move {
            let result = self.capture_once().await;
            self.record(&result);
            result.map_err(|(_, e)| e)
        })
    }

    fn status(&self) -> DeviceStatus {
        let h = self.health.lock().unwrap_or_else(|p| p.into_inner());
        let age_ms = h
            .last_image
            .map(|t| u64::try_from(t.elapsed().as_millis()).unwrap_or(u64::MAX));
        let mut s = DeviceStatus::up(age_ms);
        if let Some(why) = &h.failure {
            s.link = LinkState::Down;
            s.why = Some(why.clone());
        }
        for (kind, n) in [
            ("timeouts", h.timeouts),
            ("http", h.http),
            ("decode", h.decode),
        ] {
            if n > 0 {
                s.errors.insert(kind.to_string(), n);
            }
        }
        s
    }
}

/// Checks a snapshot URL: `http://host[:port]/path[?query]`; the reason when it is not one.
fn parse_url(url: &str) -> Result<SnapshotUrl, String> {
    const EXPECTED: &str = "expected http://host[:port]/path";
    let uri: Uri = url
        .parse()
        .map_err(|e| format!("not a URL ({e}); {EXPECTED}"))?;
    match uri.scheme_str() {
        Some("http") => {}
        Some("https") => return Err(format!("https is not supported; {EXPECTED}")),
        Some(other) => return Err(format!("scheme `{other}` is not supported; {EXPECTED}")),
        None => return Err(format!("no scheme; {EXPECTED}")),
    }
    let authority = uri
        .authority()
        .ok_or_else(|| format!("no host; {EXPECTED}"))?;
    if authority.as_str().contains('@') {
        return Err("user information (user:password@) is not supported".into());
    }
    let host = authority.host().trim_matches(['[', ']']);
    if host.is_empty() {
        return Err(format!("no host; {EXPECTED}"));
    }
    // Read from the text: `Authority::port` takes a port past 65535 for no port at all.
    let port = match authority.as_str().strip_prefix(authority.host()) {
        None | Some("") => 80,
        Some(rest) => {
            let text = rest.trim_start_matches(':');
            match text.parse::<u16>() {
                Ok(n) if n > 0 => n,
                _ => return Err(format!("port `{text}` is not a number from 1 to 65535")),
            }
        }
    };
    Ok(SnapshotUrl {
        host: host.to_string(),
        port,
        authority: authority.as_str().to_string(),
        path_and_query: uri
            .path_and_query()
            .map_or("/".to_string(), |p| p.as_str().to_string()),
    })
}

/// Reads at most `max` bytes of `body`: those bytes, and whether they were all of it.
async fn collect(
    mut body: hyper::body::Incoming,
    max: usize,
) -> Result<(Vec<u8>, bool), hyper::Error> {
    let declared = usize::try_from(body.size_hint().lower()).unwrap_or(usize::MAX);
    let mut bytes = Vec::with_capacity(declared.min(max));
    while let Some(frame) = std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
        if let Ok(data) = frame?.into_data() {
            let room = max - bytes.len();
            if data.len() > room {
                bytes.extend_from_slice(&data[..room]);
                return Ok((bytes, false));
            }
            bytes.extend_from_slice(&data);
        }
    }
    Ok((bytes, true))
}

/// The error for an answer other than 200, with the start of its text when it is plain text.
async fn refusal(
    status: StatusCode,
    content_type: Option<String>,
    body: hyper::body::Incoming,
    url: &str,
) -> Failure {
    let mut message = format!("camera {url} answered {status} (expected 200 OK)");
    if content_type.is_some_and(|t| t.starts_with("text/plain"))
        && let Ok((text, _)) = collect(body, REFUSAL_TEXT_BYTES).await
    {
        let text = String::from_utf8_lossy(&text);
        if !text.trim().is_empty() {
            message = format!("{message}: {}", text.trim());
        }
    }
    (FailureKind::Http, DriverError::Protocol(message))
}

/// The format the bytes are in, by their magic numbers.
fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

/// The snapshot as 8-bit gray: width, height, row-major pixels. Decoding is under the image
/// crate's default limits (512 MiB allocated), so a small file claiming a huge size is refused.
fn decode(snapshot: &Snapshot, url: &str) -> Result<(u32, u32, Vec<u8>), DriverError> {
    let format = sniff(&snapshot.bytes).ok_or_else(|| {
        DriverError::Protocol(format!(
            "camera {url} sent {} bytes that are neither PNG nor JPEG (Content-Type: {})",
            snapshot.bytes.len(),
            snapshot.content_type.as_deref().unwrap_or("none given")
        ))
    })?;
    let image = image::load_from_memory_with_format(&snapshot.bytes, format).map_err(|e| {
        DriverError::Protocol(format!(
            "the {} image from camera {url} does not decode: {e}",
            if format == ImageFormat::Png {
                "PNG"
            } else {
                "JPEG"
            }
        ))
    })?;
    let gray = image.into_luma8();
    let (width, height) = gray.dimensions();
    Ok((width, height, gray.into_raw()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parsed(url: &str) -> (String, u16, String, String) {
        let u = parse_url(url).unwrap_or_else(|e| panic!("{url}: {e}"));
        (u.host, u.port, u.authority, u.path_and_query)
    }

    #[test]
    fn snapshot_urls_parse_with_port_80_by_default() {
        let s = |x: &str| x.to_string();
        assert_eq!(
            parsed("http://192.168.10.20/snapshot.jpg"),
            (
                s("192.168.10.20"),
                80,
                s("192.168.10.20"),
                s("/snapshot.jpg")
            )
        );
        assert_eq!(
            parsed("http://cam-3.cell:8080/cgi-bin/snap?ch=1&res=full"),
            (
                s("cam-3.cell"),
                8080,
                s("cam-3.cell:8080"),
                s("/cgi-bin/snap?ch=1&res=full")
            )
        );
        assert_eq!(
            parsed("http://[fe80::1]:81/s.png"),
            (s("fe80::1"), 81, s("[fe80::1]:81"), s("/s.png"))
        );
        assert_eq!(parsed("http://cam").3, "/");
        assert_eq!(parsed("http://cam:65535/").1, 65535);
    }

    #[test]
    fn other_urls_are_refused_naming_the_url_and_the_fault() {
        for (url, fault) in [
            ("https://cam/snapshot.jpg", "https is not supported"),
            ("ftp://cam/snapshot.jpg", "scheme `ftp`"),
            ("rtsp://cam:554/stream", "scheme `rtsp`"),
            ("cam/snapshot.jpg", "not a URL"),
            ("/snapshot.jpg", "no scheme"),
            ("", "not a URL"),
            ("http://", "not a URL"),
            ("http://cam:99999/s.jpg", "port `99999`"),
            ("http://cam:port/s.jpg", "port `port`"),
            ("http://cam:0/s.jpg", "port `0`"),
            ("http://cam:/s.jpg", "port ``"),
            ("http://admin:secret@cam/s.jpg", "user information"),
            ("http://cam/snap shot.jpg", "not a URL"),
        ] {
            let e = HttpCamera::new(url, Duration::from_secs(1))
                .err()
                .unwrap_or_else(|| panic!("{url} was accepted"))
                .to_string();
            assert!(
                e.contains(&format!("`{url}`")) && e.contains(fault),
                "{url}: {e}"
            );
        }
    }

    #[test]
    fn images_are_told_by_their_magic_numbers() {
        assert_eq!(sniff(b"\x89PNG\r\n\x1a\n\0\0"), Some(ImageFormat::Png));
        assert_eq!(sniff(&[0xFF, 0xD8, 0xFF, 0xE0]), Some(ImageFormat::Jpeg));
        assert_eq!(sniff(b"<html>"), None);
        assert_eq!(sniff(b"\x89PN"), None);
        assert_eq!(sniff(b""), None);
    }
}
