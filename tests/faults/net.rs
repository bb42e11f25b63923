//! The connection layer and the stream (findings 4, 5, 7 and 8 of issue 21): header-read and
//! idle timeouts, the connection cap at the descriptor limit, the stream's first-message and
//! unauthenticated-socket limits, liveness of a console that stopped reading, TLS and the
//! security headers. Servers run in process on port 0, or as the binary where its memory or
//! its descriptor limit is the point.

use std::io::BufRead;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tubedock::config::ServeConfig;
use tubedock::serve::RunningServer;
use tubedock::store::tokens::{self, Role};

use crate::common;

fn config(dir: &tempfile::TempDir) -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        db: dir.path().join("tubedock.db"),
        ..ServeConfig::default()
    }
}

fn token(server: &RunningServer, name: &str, role: Role) -> String {
    server
        .store
        .with_conn(|c| Ok(tokens::create(c, name, role).unwrap()))
        .unwrap()
}

/// Reads until the peer closes (EOF or reset) and returns how long that took, or `None` when
/// it was still open after `limit`.
async fn time_to_close(stream: &mut TcpStream, limit: Duration) -> Option<Duration> {
    let start = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout_at((start + limit).into(), stream.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            Ok(Ok(_)) => {}
        }
    }
}

/// One HTTP/1.1 request over `stream`; the whole response (head and body) as text.
async fn exchange<S>(mut stream: S, host: &str, request_line: &str, token: Option<&str>) -> String
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
{
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    let request = format!(
        "{request_line} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n{auth}Content-Length: 0\r\n\r\n"
    );
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    tokio::time::timeout(Duration::from_secs(20), stream.read_to_end(&mut raw))
        .await
        .expect("a response within 20 s")
        .unwrap();
    String::from_utf8_lossy(&raw).into_owned()
}

/// The value of header `name` in a response's head (names compared case-insensitively).
fn header<'a>(response: &'a str, name: &str) -> Option<&'a str> {
    let head = response.split("\r\n\r\n").next()?;
    head.lines().skip(1).find_map(|line| {
        let (k, v) = line.split_once(':')?;
        k.trim().eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

async fn get_json(addr: SocketAddr, path: &str, token: &str) -> Value {
    let (status, body) = tokio::time::timeout(
        Duration::from_secs(10),
        common::http_auth(addr, "GET", path, None, token),
    )
    .await
    .unwrap_or_else(|_| panic!("GET {path} not answered within 10 s"));
    assert_eq!(status, 200, "{path}: {body}");
    serde_json::from_str(&body).unwrap()
}

// Finding 5: connections that sent half a request header stayed open for good (40 s and more).
#[tokio::test]
async fn half_sent_headers_are_closed_within_the_header_read_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    cfg.net.header_read_timeout = Duration::from_millis(800);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let mut sockets = Vec::new();
    for i in 0..20 {
        let mut s = TcpStream::connect(server.addr).await.unwrap();
        // Half the sockets send part of a header, half send nothing at all.
        if i % 2 == 0 {
            s.write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                .await
                .unwrap();
        }
        sockets.push(s);
    }
    let mut latest = Duration::ZERO;
    for s in &mut sockets {
        let closed = time_to_close(s, Duration::from_secs(5)).await;
        let closed = closed.expect("a half-sent header still open 5 s after connecting");
        assert!(
            closed < Duration::from_millis(800 + 2000),
            "closed after {closed:?}"
        );
        latest = latest.max(closed);
    }
    eprintln!(
        "20 half-sent headers closed at most {:.0} ms after connecting (header timeout 800 ms)",
        latest.as_secs_f64() * 1e3
    );
    // A whole request on a fresh connection is still answered.
    let (status, _) = common::http(server.addr, "GET", "/api/v1/health", None).await;
    assert_eq!(status, 200);
    server.shutdown().await.unwrap();
}

// Finding 5: no idle timeout at all; a request whose body stalls holds its connection for good.
#[tokio::test]
async fn a_stalled_request_body_is_closed_after_the_idle_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    cfg.net.idle_timeout = Duration::from_millis(800);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let admin = token(&server, "ops", Role::Admin);
    let mut s = TcpStream::connect(server.addr).await.unwrap();
    let head = format!(
        "POST /api/v1/lease HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {admin}\r\n\
         Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{{\"take_"
    );
    s.write_all(head.as_bytes()).await.unwrap();
    let closed = time_to_close(&mut s, Duration::from_secs(6))
        .await
        .expect("a stalled body still open 6 s later");
    assert!(closed < Duration::from_millis(800 + 2000), "{closed:?}");
    server.shutdown().await.unwrap();
}

/// A `tubedock serve` process of the binary, with the admin token it printed.
struct Spawned {
    child: std::process::Child,
    addr: SocketAddr,
    admin: String,
    _dir: tempfile::TempDir,
}

impl Spawned {
    /// Starts the binary (under `prlimit --nofile=N` when given) with `args`, and waits for it
    /// to print its address.
    fn start(nofile: Option<u64>, args: &[&str]) -> Spawned {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("tubedock.db");
        // TUBEDOCK_BIN (as for web/test.sh) overrides the binary cargo built for this test:
        // useful where several worktrees share one target directory and its binary.
        let bin = std::env::var("TUBEDOCK_BIN")
            .unwrap_or_else(|_| env!("CARGO_BIN_EXE_tubedock").to_string());
        let mut command = match nofile {
            Some(n) => {
                let mut c = std::process::Command::new("prlimit");
                c.arg(format!("--nofile={n}:{n}")).arg(&bin);
                c
            }
            None => std::process::Command::new(&bin),
        };
        command
            .args(["serve", "--addr", "127.0.0.1:0", "--db"])
            .arg(&db)
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null());
        let mut child = command.spawn().expect("spawn tubedock serve");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { return };
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        let (mut admin, mut addr) = (None, None);
        while addr.is_none() {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .expect("tubedock serve printed its address within 60 s");
            if let Some(t) = line.split("keep it safe): ").nth(1) {
                admin = Some(t.trim().to_string());
            }
            if let Some(rest) = line.split("serving on http://").nth(1) {
                addr = Some(rest.split('/').next().unwrap().parse().unwrap());
            }
        }
        Spawned {
            child,
            addr: addr.unwrap(),
            admin: admin.expect("the first start printed the admin token"),
            _dir: dir,
        }
    }

    /// Resident memory, bytes.
    fn rss_bytes(&self) -> u64 {
        rss_of(self.child.id())
    }
}

/// VmRSS of process `pid` from /proc/PID/status, bytes (0 once it is gone).
fn rss_of(pid: u32) -> u64 {
    let Ok(status) = std::fs::read_to_string(format!("/proc/{pid}/status")) else {
        return 0;
    };
    let kb = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0);
    kb * 1024
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

// Finding 5: at a descriptor limit of 256, 245 half-open connections made the server refuse
// everyone (the e-stop included) and the recorder stopped for good.
#[tokio::test]
async fn half_open_connections_at_the_descriptor_limit_keep_out_neither_e_stop_nor_recorder() {
    // A 30 s header timeout: what keeps the e-stop in is the cap, not the timeout.
    let server = Spawned::start(
        Some(256),
        &["--header-read-timeout-s", "30", "--record-max-file-s", "1"],
    );
    let addr = server.addr;
    let recordings = |v: &Value| v["recordings"].as_array().unwrap().len();
    let mut flood = Vec::new();
    for _ in 0..300 {
        let mut s = TcpStream::connect(addr).await.unwrap();
        let _ = s
            .write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n")
            .await;
        flood.push(s);
    }
    let before = recordings(&get_json(addr, "/api/v1/recordings?limit=1000", &server.admin).await);
    let started = Instant::now();
    let pressed = tokio::time::timeout(
        Duration::from_secs(10),
        common::http_auth(addr, "POST", "/api/v1/estop", None, &server.admin),
    )
    .await
    .expect("the e-stop was answered within 10 s with 300 half-open connections");
    assert_eq!(pressed.0, 200, "{}", pressed.1);
    eprintln!(
        "e-stop answered in {:.1} ms with 300 half-open connections at RLIMIT_NOFILE 256",
        started.elapsed().as_secs_f64() * 1e3
    );
    // The recorder goes on starting a new file every second.
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let now = recordings(&get_json(addr, "/api/v1/recordings?limit=1000", &server.admin).await);
        if now >= before + 2 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the recorder started {} files in 15 s under the flood",
            now - before
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    drop(flood);
}

/// A WebSocket upgrade on a raw socket: returns the socket once the server answered 101.
async fn raw_upgrade(addr: SocketAddr) -> TcpStream {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let request = format!(
        "GET /api/v1/stream HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    );
    s.write_all(request.as_bytes()).await.unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        assert_eq!(
            s.read(&mut byte).await.unwrap(),
            1,
            "the upgrade answer ended early"
        );
        head.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&head);
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    s
}

// Finding 4: a stream socket could announce a first message of 64 MiB, buffered before the
// token was checked; 8 such sockets took the server from 223 to 732 MB.
#[tokio::test]
async fn eight_64_mib_first_messages_raise_memory_by_less_than_20_mb() {
    let server = Spawned::start(None, &[]);
    let addr = server.addr;
    // Let start-up allocations settle: two readings 500 ms apart within 1 MB (at most 15 s).
    let mut before = server.rss_bytes();
    for _ in 0..30 {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let now = server.rss_bytes();
        let settled = now.abs_diff(before) < 1_000_000;
        before = now;
        if settled {
            break;
        }
    }
    const FRAME: u64 = 16 * 1024 * 1024 - 1024;
    const FRAMES: usize = 4;
    let mask = [0x11u8, 0x22, 0x33, 0x44];
    // 64 KiB of 'a', masked (the payload is text, valid UTF-8 once unmasked).
    let chunk: Vec<u8> = (0..65_536).map(|i| b'a' ^ mask[i % 4]).collect();
    // The largest resident size seen while the attack runs, sampled every 20 ms.
    let pid = server.child.id();
    let (done_tx, mut done_rx) = tokio::sync::oneshot::channel::<()>();
    let sampler = tokio::spawn(async move {
        let mut peak = 0;
        loop {
            peak = peak.max(rss_of(pid));
            tokio::select! {
                _ = &mut done_rx => return peak,
                _ = tokio::time::sleep(Duration::from_millis(20)) => {}
            }
        }
    });
    let mut clients = Vec::new();
    for _ in 0..8 {
        let mut s = raw_upgrade(addr).await;
        let chunk = chunk.clone();
        clients.push(tokio::spawn(async move {
            let mut sent: u64 = 0;
            // No FIN: the message never completes, so a server that buffers it holds it all.
            'frames: for f in 0..FRAMES {
                let fin = 0;
                let opcode = if f == 0 { 0x1 } else { 0x0 };
                let mut header = vec![fin | opcode, 0x80 | 127];
                header.extend_from_slice(&FRAME.to_be_bytes());
                header.extend_from_slice(&mask);
                if s.write_all(&header).await.is_err() {
                    break;
                }
                let mut left = FRAME;
                while left > 0 {
                    let n = left.min(chunk.len() as u64) as usize;
                    if s.write_all(&chunk[..n]).await.is_err() {
                        break 'frames;
                    }
                    left -= n as u64;
                    sent += n as u64;
                }
            }
            (s, sent)
        }));
    }
    let mut held = Vec::new();
    let mut total_sent = 0;
    for c in clients {
        let (s, sent) = tokio::time::timeout(Duration::from_secs(60), c)
            .await
            .expect("the clients finished writing within 60 s")
            .unwrap();
        total_sent += sent;
        held.push(s);
    }
    // The server has read what it accepted; measure while the sockets are still open.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let _ = done_tx.send(());
    let after = sampler.await.unwrap().max(server.rss_bytes());
    let grown = after.saturating_sub(before);
    eprintln!(
        "RSS {} MB -> peak {} MB (+{:.1} MB) during 8 first messages of 64 MiB ({} MB accepted by the sockets)",
        before / 1_000_000,
        after / 1_000_000,
        grown as f64 / 1e6,
        total_sent / 1_000_000
    );
    assert!(grown < 20_000_000, "RSS grew {grown} bytes");
    drop(held);
}

async fn ws_connect(
    addr: SocketAddr,
) -> Result<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>,
    tokio_tungstenite::tungstenite::Error,
> {
    tokio_tungstenite::connect_async(format!("ws://{addr}/api/v1/stream"))
        .await
        .map(|(ws, _)| ws)
}

async fn send_auth<S>(ws: &mut tokio_tungstenite::WebSocketStream<S>, token: &str)
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
{
    let auth = serde_json::to_string(&tubedock::protocol::ClientMessage::Auth {
        token: token.to_string(),
    })
    .unwrap();
    ws.send(Message::Text(auth.into())).await.unwrap();
    let first = tokio::time::timeout(Duration::from_secs(10), ws.next())
        .await
        .expect("snapshot within 10 s")
        .unwrap()
        .unwrap();
    assert!(
        first.to_text().unwrap().contains("\"snapshot\""),
        "{first:?}"
    );
}

// Finding 4: unauthenticated stream sockets were not capped in number, and had 10 s to
// send their token.
#[tokio::test]
async fn unauthenticated_stream_sockets_over_the_cap_are_refused_503_and_must_auth_in_time() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    cfg.stream.max_unauthenticated = 4;
    cfg.stream.auth_timeout = Duration::from_secs(20);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let viewer = token(&server, "watcher", Role::Viewer);
    let mut waiting = Vec::new();
    for _ in 0..4 {
        waiting.push(ws_connect(server.addr).await.unwrap());
    }
    match ws_connect(server.addr).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), 503);
            let body: Value =
                serde_json::from_slice(response.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["error"]["code"], "stream_busy", "{body}");
        }
        Err(e) => panic!("the fifth socket failed otherwise: {e}"),
        Ok(_) => panic!("a fifth unauthenticated socket was accepted over a cap of 4"),
    }
    // One signs in: its place is free again.
    send_auth(&mut waiting[0], &viewer).await;
    let mut fifth = ws_connect(server.addr).await.expect("a place was free");
    send_auth(&mut fifth, &viewer).await;
    server.shutdown().await.unwrap();

    // The first message must come within the auth timeout.
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    cfg.stream.auth_timeout = Duration::from_millis(500);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let mut silent = ws_connect(server.addr).await.unwrap();
    let started = Instant::now();
    let closed = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(m)) = silent.next().await {
            if let Message::Close(frame) = m {
                return frame.map(|f| u16::from(f.code));
            }
        }
        None
    })
    .await
    .expect("a silent stream socket still open 5 s later");
    assert_eq!(closed, Some(4401));
    assert!(
        started.elapsed() < Duration::from_millis(500 + 1500),
        "{:?}",
        started.elapsed()
    );
    server.shutdown().await.unwrap();
}

// Finding 7: a console that stopped reading kept the lease "connected" (40 s with a 10 s
// timeout) and its queued moves ran.
#[tokio::test]
async fn a_console_that_stops_reading_loses_connected_and_the_lease_expires() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    cfg.lease_timeout_s = 1.0;
    cfg.stream.ping_interval = Duration::from_millis(300);
    cfg.stream.pong_timeout = Duration::from_millis(1500);
    cfg.stream.send_timeout = Duration::from_millis(1000);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let addr = server.addr;
    let alice = token(&server, "alice", Role::Operator);
    // Alice's console signs in, takes the lease, then stops reading (and so never answers a
    // ping) while keeping its socket open.
    let mut console = ws_connect(addr).await.unwrap();
    send_auth(&mut console, &alice).await;
    let (status, body) = common::http_auth(addr, "POST", "/api/v1/lease", None, &alice).await;
    assert_eq!(status, 200, "{body}");
    let lease: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(lease["holder"]["connected"], true, "{lease}");
    let stopped_reading = Instant::now();
    // Stated: not connected within pong timeout + send timeout (2.5 s here); 1 s of slack.
    loop {
        let lease = get_json(addr, "/api/v1/lease", &alice).await;
        if lease["holder"]["connected"] == false {
            break;
        }
        assert!(
            stopped_reading.elapsed() < Duration::from_millis(1500 + 1000 + 1000),
            "still connected after {:?}: {lease}",
            stopped_reading.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let disconnected = Instant::now();
    eprintln!(
        "a console that stopped reading: not connected after {:.0} ms (pong timeout 1500 ms)",
        stopped_reading.elapsed().as_secs_f64() * 1e3
    );
    // Then the lease expires after its timeout (1 s), as documented.
    loop {
        let lease = get_json(addr, "/api/v1/lease", &alice).await;
        if lease["held"] == false {
            break;
        }
        assert!(
            disconnected.elapsed() < Duration::from_millis(1000 + 1500),
            "the lease outlived its timeout: {lease}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    eprintln!(
        "its lease expired {:.0} ms later (lease timeout 1000 ms)",
        disconnected.elapsed().as_secs_f64() * 1e3
    );
    drop(console);
    server.shutdown().await.unwrap();
}

/// The headers finding 8 asks of every response, API and console.
fn assert_security_headers(response: &str, what: &str) {
    let csp = header(response, "content-security-policy")
        .unwrap_or_else(|| panic!("{what}: no Content-Security-Policy in {response}"));
    assert!(csp.contains("frame-ancestors 'none'"), "{what}: {csp}");
    assert!(!csp.contains("unsafe-eval"), "{what}: {csp}");
    assert_eq!(header(response, "x-frame-options"), Some("DENY"), "{what}");
    assert_eq!(
        header(response, "x-content-type-options"),
        Some("nosniff"),
        "{what}"
    );
    assert_eq!(
        header(response, "referrer-policy"),
        Some("no-referrer"),
        "{what}"
    );
}

// Finding 8: no security headers on the console or the API.
#[tokio::test]
async fn every_response_carries_the_security_headers() {
    let dir = tempfile::tempdir().unwrap();
    let server = tubedock::serve::start(&config(&dir), false).await.unwrap();
    let addr = server.addr;
    let host = addr.to_string();
    for (line, api) in [
        ("GET /api/v1/health", true),
        ("GET /api/v1/scene", true), // 401
        ("GET /api/v1/no-such-route", true),
        ("GET /api/v1/openapi.json", true),
        ("GET /", false),
        ("GET /assets/no-such-file.js", false),
    ] {
        let response = exchange(TcpStream::connect(addr).await.unwrap(), &host, line, None).await;
        assert_security_headers(&response, line);
        if api {
            assert_eq!(
                header(&response, "cache-control"),
                Some("no-store"),
                "{line}"
            );
        }
        assert_eq!(
            header(&response, "strict-transport-security"),
            None,
            "{line}: HSTS on plain HTTP"
        );
    }
    // The console's policy lets it reach its own stream; scripts only from the server.
    let console = exchange(
        TcpStream::connect(addr).await.unwrap(),
        &host,
        "GET /",
        None,
    )
    .await;
    let csp = header(&console, "content-security-policy").unwrap();
    assert!(csp.contains(&format!("ws://{host}")), "{csp}");
    assert!(csp.contains("script-src 'self';"), "{csp}");
    // The docs page's inline script is allowed by its hash, not by 'unsafe-inline'.
    let docs = exchange(
        TcpStream::connect(addr).await.unwrap(),
        &host,
        "GET /api/v1/docs",
        None,
    )
    .await;
    assert!(docs.starts_with("HTTP/1.1 200"), "{docs}");
    let csp = header(&docs, "content-security-policy").unwrap();
    let scripts = csp
        .split(';')
        .find(|d| d.trim().starts_with("script-src"))
        .unwrap();
    assert!(
        scripts.contains("'sha256-") && !scripts.contains("unsafe-inline"),
        "{csp}"
    );
    server.shutdown().await.unwrap();
}

fn self_signed(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf, Vec<u8>) {
    let rcgen::CertifiedKey { cert, signing_key } =
        rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert_path = dir.join("cert.pem");
    let key_path = dir.join("key.pem");
    std::fs::write(&cert_path, cert.pem()).unwrap();
    std::fs::write(&key_path, signing_key.serialize_pem()).unwrap();
    (cert_path, key_path, cert.der().to_vec())
}

// Finding 8: plain HTTP only.
#[tokio::test]
async fn tls_serves_https_with_hsts_and_the_security_headers() {
    let dir = tempfile::tempdir().unwrap();
    let (cert, key, der) = self_signed(dir.path());
    let mut cfg = config(&dir);
    cfg.net.tls = Some(tubedock::net::TlsFiles { cert, key });
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let addr = server.addr;
    let mut roots = rustls::RootCertStore::empty();
    roots
        .add(rustls::pki_types::CertificateDer::from(der))
        .unwrap();
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let client = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let connector = tokio_rustls::TlsConnector::from(std::sync::Arc::new(client));
    let host = format!("localhost:{}", addr.port());
    for (line, api) in [("GET /api/v1/health", true), ("GET /", false)] {
        let tcp = TcpStream::connect(addr).await.unwrap();
        let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
        let tls = connector.connect(name, tcp).await.expect("TLS handshake");
        let response = exchange(tls, &host, line, None).await;
        assert!(response.starts_with("HTTP/1.1 200"), "{line}: {response}");
        assert_eq!(
            header(&response, "strict-transport-security"),
            Some(tubedock::net::HSTS),
            "{line}"
        );
        assert_security_headers(&response, line);
        if api {
            assert!(response.contains("\"status\""), "{response}");
        } else {
            assert!(response.contains("tubedock"), "{response}");
        }
    }
    // Plain HTTP on the TLS port gets no answer (the handshake fails and the socket closes).
    let mut plain = TcpStream::connect(addr).await.unwrap();
    plain
        .write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut raw = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), plain.read_to_end(&mut raw)).await;
    assert!(!String::from_utf8_lossy(&raw).contains("\"status\""));
    server.shutdown().await.unwrap();
}

// Finding 8: bad certificate or key files are refused at start with one line naming the file.
#[tokio::test]
async fn bad_tls_files_are_refused_at_start_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (cert, key, _) = self_signed(dir.path());
    let other = tempfile::tempdir().unwrap();
    let (_, other_key, _) = self_signed(other.path());
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "this is not PEM\n").unwrap();
    let missing = dir.path().join("missing.pem");
    let cases = [
        (
            missing.clone(),
            key.clone(),
            vec!["missing.pem", "cannot read"],
        ),
        (
            garbage.clone(),
            key.clone(),
            vec!["garbage.pem", "no certificate"],
        ),
        (
            cert.clone(),
            garbage.clone(),
            vec!["garbage.pem", "no private key"],
        ),
        (key.clone(), key.clone(), vec!["key.pem", "no certificate"]),
        (
            cert.clone(),
            other_key.clone(),
            vec!["cert.pem", "cannot be used together"],
        ),
    ];
    for (cert, key, expected) in cases {
        let mut cfg = config(&dir);
        cfg.net.tls = Some(tubedock::net::TlsFiles {
            cert: cert.clone(),
            key: key.clone(),
        });
        let err = match tubedock::serve::start(&cfg, false).await {
            Ok(server) => {
                server.shutdown().await.unwrap();
                panic!("{cert:?} with {key:?} was accepted");
            }
            Err(e) => e.to_string(),
        };
        assert!(!err.contains('\n'), "more than one line: {err}");
        for word in expected {
            assert!(err.contains(word), "{err:?} lacks {word:?}");
        }
        // Refused before anything was written.
        assert!(!cfg.db.exists(), "{err}: the database was created");
    }
}

// Finding 7 (slow consumers): a client that cannot keep up was resynchronised with a snapshot
// for ever; now one whose resync lags, or that lags repeatedly, is closed with 4008.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_cannot_keep_up_with_the_hub_is_closed_4008() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&dir);
    // Long send and pong timeouts: what closes the client here is its lag.
    cfg.stream.send_timeout = Duration::from_secs(30);
    cfg.stream.pong_timeout = Duration::from_secs(60);
    let server = tubedock::serve::start(&cfg, false).await.unwrap();
    let viewer = token(&server, "slow", Role::Viewer);
    let mut ws = ws_connect(server.addr).await.unwrap();
    send_auth(&mut ws, &viewer).await;
    // The hub gets about 1,000 messages of 20 KB a second; the client reads 200 (large
    // messages, so what the kernel buffers drains in about a second and the close frame is
    // not held up behind it).
    let hub = server.hub.clone();
    let producing = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let running = producing.clone();
    let producer = tokio::spawn(async move {
        let message = tubedock::protocol::Event::error("probe", "x".repeat(20_000));
        while running.load(std::sync::atomic::Ordering::Relaxed) {
            hub.publish(message.clone());
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    });
    let started = Instant::now();
    let code = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Close(frame))) => return Ok(frame.map(|f| u16::from(f.code))),
                Some(Ok(_)) => tokio::time::sleep(Duration::from_millis(5)).await,
                Some(Err(e)) => return Err(e.to_string()),
                None => return Err("ended without a close frame".to_string()),
            }
        }
    })
    .await
    .expect("a client 5 times slower than the hub still open after 30 s");
    producing.store(false, std::sync::atomic::Ordering::Relaxed);
    producer.await.unwrap();
    assert_eq!(code, Ok(Some(4008)), "closed otherwise");
    eprintln!(
        "a client 5 times slower than the hub closed with 4008 after {:.1} s",
        started.elapsed().as_secs_f64()
    );
    server.shutdown().await.unwrap();
}
