//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::net::SocketAddr;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// A minimal HTTP/1.1 request over a real socket; returns (status, body).
pub async fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    request(addr, method, path, body, None).await
}

/// The same with `Authorization: Bearer <token>`.
pub async fn http_auth(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: &str,
) -> (u16, String) {
    request(addr, method, path, body, Some(token)).await
}

async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: Option<&str>,
) -> (u16, String) {
    request_with(addr, method, path, body, token, &[]).await
}

/// A request with extra headers.
pub async fn request_with(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: Option<&str>,
    headers: &[(&str, &str)],
) -> (u16, String) {
    let mut stream = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let body = body.unwrap_or("");
    let mut auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    for (k, v) in headers {
        auth.push_str(&format!("{k}: {v}\r\n"));
    }
    let request = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{auth}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(request.as_bytes()).await.expect("write");
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).await.expect("read");
    let text = String::from_utf8_lossy(&raw).to_string();
    let status: u16 = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status line");
    let (head, rest) = text.split_once("\r\n\r\n").expect("headers end");
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(rest)
    } else {
        rest.to_string()
    };
    (status, body)
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 {
            break;
        }
        out.push_str(&rest[..n]);
        s = &rest[n + 2..];
    }
    out
}

/// A token of `role` named `name`, created in the server's own database (shown once).
pub fn token(
    server: &tubedock::serve::RunningServer,
    name: &str,
    role: tubedock::store::tokens::Role,
) -> String {
    server
        .store
        .with_conn(|c| Ok(tubedock::store::tokens::create(c, name, role).unwrap()))
        .unwrap()
}

/// A request with a token; the body as JSON (or as a JSON string when it is not JSON).
pub async fn call(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: &str,
) -> (u16, serde_json::Value) {
    let (status, text) = http_auth(addr, method, path, body, token).await;
    let v = serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text));
    (status, v)
}

/// A server on serial hardware (`[hardware]` serial) at a free port, its database in `dir`:
/// the arm and the triad at `links/arm` and `links/triad` (an emulated cell's links), the
/// camera at `camera_url`; the lease outlives these REST-only tests' gaps.
pub fn serial_config(
    dir: &std::path::Path,
    links: &std::path::Path,
    camera_url: String,
) -> tubedock::config::ServeConfig {
    tubedock::config::ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.join("tubedock.db"),
        lease_timeout_s: 3600.0,
        hardware: tubedock::config::HardwareConfig::Serial(tubedock::config::SerialHardware {
            arm_port: links.join("arm"),
            triad_port: links.join("triad"),
            arm_baud: tubedock::config::DEFAULT_ARM_BAUD,
            triad_baud: tubedock::config::DEFAULT_TRIAD_BAUD,
            camera_url,
            camera_timeout: std::time::Duration::from_secs(30),
        }),
        ..tubedock::config::ServeConfig::default()
    }
}
