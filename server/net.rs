//! The connection layer under the HTTP application: the accept loop, HTTP/1.1 on hyper with a
//! header-read timeout, an idle timeout on every connection (upgraded WebSockets included), a
//! cap on open connections derived from the process's descriptor limit, optional TLS
//! (rustls with the `ring` provider), and graceful shutdown. `serve` (live) and `replay` both
//! serve through [`serve`]; `axum::serve` is not used, because it has none of these.
//!
//! Rules, and why:
//! - *Header-read timeout* ([`NetConfig::header_read_timeout`], default 5 s): a connection
//!   that has not sent a whole request header this long after it opened (or after its previous
//!   response, on a kept-alive connection) is closed. A TLS handshake gets the same time.
//! - *Idle timeout* ([`NetConfig::idle_timeout`], default 60 s): no byte read or written for
//!   this long closes the connection, at any stage, upgraded or not. A WebSocket stream pings
//!   its client every few seconds (`api::stream`), so a live stream is never idle.
//! - *Connection cap*: at most `RLIMIT_NOFILE` (soft) minus [`NetConfig::fd_reserve`]
//!   (default 64) connections are open at once, so the database, the recorder's files and the
//!   server's own descriptors never run out. At the cap a new connection is admitted by closing
//!   the open one that has waited longest for a request header (a half-open socket, an idle
//!   kept-alive one); a connection in the middle of a request or upgraded to a WebSocket is
//!   never closed for it. Only when every open connection is busy is the new one refused (closed
//!   at once). So half-open sockets, however many, cannot keep an operator's e-stop out.
//! - *Graceful shutdown*: when `shutdown` resolves the listener is closed (no new
//!   connections), connections waiting for a request are closed, and requests in flight finish
//!   before [`serve`] returns. Upgraded WebSockets end on their own (as under `axum::serve`).
//!
//! Every request carries `axum::extract::ConnectInfo<SocketAddr>` (the peer's address) in its
//! extensions, and, on TLS, the response carries `Strict-Transport-Security`.

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{HeaderValue, Request, StatusCode};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpListener;
use tokio::sync::{Notify, watch};
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

/// Default time a client has to send a whole request header (or finish a TLS handshake).
pub const DEFAULT_HEADER_READ_TIMEOUT_S: f64 = 5.0;
/// Default time without a byte either way after which a connection is closed.
pub const DEFAULT_IDLE_TIMEOUT_S: f64 = 60.0;
/// Default descriptors kept back from connections (database, recordings, logs, the server).
pub const DEFAULT_FD_RESERVE: u64 = 64;
/// Fewest connections the descriptor limit must leave room for, or `serve` refuses to start.
pub const MIN_CONNECTIONS: u64 = 8;
/// `Strict-Transport-Security` on every response served over TLS: a year.
pub const HSTS: &str = "max-age=31536000";

/// How connections are handled.
#[derive(Debug, Clone, PartialEq)]
pub struct NetConfig {
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    /// Descriptors not given to connections.
    pub fd_reserve: u64,
    /// Serve HTTPS with this certificate chain and key (PEM files).
    pub tls: Option<TlsFiles>,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            header_read_timeout: Duration::from_secs_f64(DEFAULT_HEADER_READ_TIMEOUT_S),
            idle_timeout: Duration::from_secs_f64(DEFAULT_IDLE_TIMEOUT_S),
            fd_reserve: DEFAULT_FD_RESERVE,
            tls: None,
        }
    }
}

/// A certificate chain and its private key, PEM files.
#[derive(Debug, Clone, PartialEq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// Why the connection layer cannot start; each names the file or the limit.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("cannot read TLS {what} file {path}: {cause}")]
    TlsRead {
        what: &'static str,
        path: PathBuf,
        cause: io::Error,
    },
    #[error("TLS {what} file {path}: {message}")]
    TlsPem {
        what: &'static str,
        path: PathBuf,
        message: String,
    },
    #[error("TLS certificate {cert} and key {key} cannot be used together: {message}")]
    TlsPair {
        cert: PathBuf,
        key: PathBuf,
        message: String,
    },
    #[error(
        "the descriptor limit (RLIMIT_NOFILE {limit}) less fd_reserve {reserve} leaves fewer than \
         {MIN_CONNECTIONS} connections: raise the limit (ulimit -n) or lower fd_reserve"
    )]
    TooFewDescriptors { limit: u64, reserve: u64 },
}

/// Reads and checks the certificate chain and key; the server config speaks HTTP/1.1 only.
pub fn load_tls(files: &TlsFiles) -> Result<Arc<rustls::ServerConfig>, NetError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let read = |what: &'static str, path: &Path| {
        std::fs::read(path).map_err(|cause| NetError::TlsRead {
            what,
            path: path.to_path_buf(),
            cause,
        })
    };
    let pem = |what: &'static str, path: &Path, message: String| NetError::TlsPem {
        what,
        path: path.to_path_buf(),
        message,
    };
    let cert_pem = read("certificate", &files.cert)?;
    let certs = CertificateDer::pem_slice_iter(&cert_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| pem("certificate", &files.cert, format!("not PEM: {e}")))?;
    if certs.is_empty() {
        return Err(pem(
            "certificate",
            &files.cert,
            "no certificate in it (expected PEM \"-----BEGIN CERTIFICATE-----\")".into(),
        ));
    }
    let key_pem = read("key", &files.key)?;
    let key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| {
        let message = match e {
            rustls::pki_types::pem::Error::NoItemsFound => {
                "no private key in it (expected PEM \"-----BEGIN PRIVATE KEY-----\", or an RSA or EC key)".to_string()
            }
            e => format!("not PEM: {e}"),
        };
        pem("key", &files.key, message)
    })?;
    // ring, not aws-lc-rs: no C/CMake build of aws-lc. rustls deprecates ring's provider
    // because it has no post-quantum key exchange (X25519MLKEM768); X25519, P-256 and P-384
    // remain, which every current browser speaks.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let pair = |message: String| NetError::TlsPair {
        cert: files.cert.clone(),
        key: files.key.clone(),
        message,
    };
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| pair(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| match e {
            rustls::Error::InconsistentKeys(_) => {
                pair("the key is not the private key of the certificate".to_string())
            }
            e => pair(e.to_string()),
        })?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// The process's soft descriptor limit (`RLIMIT_NOFILE`), from `/proc/self/limits`; `None`
/// where that cannot be read (then 1024, the usual default, is assumed).
pub fn descriptor_limit() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = text.lines().find(|l| l.starts_with("Max open files"))?;
    let soft = line["Max open files".len()..].split_whitespace().next()?;
    if soft == "unlimited" {
        return Some(u64::MAX);
    }
    soft.parse().ok()
}

/// How many connections may be open at once: the descriptor limit less `reserve`.
pub fn max_connections(reserve: u64) -> Result<usize, NetError> {
    let limit = descriptor_limit().unwrap_or(1024);
    let room = limit.saturating_sub(reserve);
    if room < MIN_CONNECTIONS {
        return Err(NetError::TooFewDescriptors { limit, reserve });
    }
    Ok(usize::try_from(room).unwrap_or(usize::MAX))
}

/// `waiting_since_ms` of a connection that is not waiting for a request header.
const BUSY: u64 = u64::MAX;

/// One open connection, as the registry sees it.
#[derive(Debug)]
struct Conn {
    /// Ms since the registry's epoch when the connection began waiting for a request header
    /// ([`BUSY`] while a request is served; for ever after an upgrade).
    waiting_since_ms: AtomicU64,
    /// Ms since the registry's epoch of the last byte read or written.
    last_io_ms: AtomicU64,
    upgraded: AtomicBool,
    killed: AtomicBool,
    kill: Notify,
}

/// Every open connection; admits new ones under the cap.
#[derive(Debug)]
struct Registry {
    epoch: Instant,
    max: usize,
    conns: Mutex<(u64, HashMap<u64, Arc<Conn>>)>,
}

impl Registry {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Registers a new connection, making room by closing the one waiting longest for a
    /// request header when at the cap; `None` when every open connection is busy.
    fn admit(&self) -> Option<(u64, Arc<Conn>)> {
        let mut guard = self.conns.lock().unwrap_or_else(|p| p.into_inner());
        let (next_id, conns) = &mut *guard;
        let open = conns
            .values()
            .filter(|c| !c.killed.load(Ordering::Relaxed))
            .count();
        if open >= self.max {
            let oldest = conns
                .values()
                .filter(|c| !c.killed.load(Ordering::Relaxed))
                .filter(|c| c.waiting_since_ms.load(Ordering::Relaxed) != BUSY)
                .min_by_key(|c| c.waiting_since_ms.load(Ordering::Relaxed))?;
            oldest.killed.store(true, Ordering::Relaxed);
            oldest.kill.notify_one();
        }
        let now = self.now_ms();
        let conn = Arc::new(Conn {
            waiting_since_ms: AtomicU64::new(now),
            last_io_ms: AtomicU64::new(now),
            upgraded: AtomicBool::new(false),
            killed: AtomicBool::new(false),
            kill: Notify::new(),
        });
        *next_id += 1;
        conns.insert(*next_id, conn.clone());
        Some((*next_id, conn))
    }

    fn remove(&self, id: u64) {
        let mut guard = self.conns.lock().unwrap_or_else(|p| p.into_inner());
        guard.1.remove(&id);
    }
}

/// A connection's byte stream: notes every byte read or written, fails with `TimedOut` after
/// the idle timeout without one, and leaves the registry when dropped (when the socket closes,
/// upgraded or not).
struct Tracked<T> {
    inner: T,
    id: u64,
    conn: Arc<Conn>,
    registry: Arc<Registry>,
    idle: Duration,
    read_sleep: Pin<Box<Sleep>>,
    write_sleep: Pin<Box<Sleep>>,
}

impl<T> Tracked<T> {
    fn new(inner: T, id: u64, conn: Arc<Conn>, registry: Arc<Registry>, idle: Duration) -> Self {
        let deadline = Instant::now() + idle;
        Tracked {
            inner,
            id,
            conn,
            registry,
            idle,
            read_sleep: Box::pin(tokio::time::sleep_until(deadline)),
            write_sleep: Box::pin(tokio::time::sleep_until(deadline)),
        }
    }

    fn touch(&self) {
        self.conn
            .last_io_ms
            .store(self.registry.now_ms(), Ordering::Relaxed);
    }

    /// Pending until the idle deadline (which moves with every byte), then `TimedOut`. The
    /// timer is reset lazily: when it fires early because bytes moved meanwhile.
    fn poll_idle(&mut self, cx: &mut Context<'_>, reading: bool) -> Poll<io::Error> {
        let last = self.conn.last_io_ms.load(Ordering::Relaxed);
        let deadline = self.registry.epoch + Duration::from_millis(last) + self.idle;
        let sleep = if reading {
            &mut self.read_sleep
        } else {
            &mut self.write_sleep
        };
        loop {
            if sleep.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
            if Instant::now() >= deadline {
                return Poll::Ready(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "connection idle past the idle timeout",
                ));
            }
            sleep.as_mut().reset(deadline);
        }
    }
}

impl<T> Drop for Tracked<T> {
    fn drop(&mut self) {
        self.registry.remove(self.id);
    }
}

impl<T: AsyncRead + Unpin> AsyncRead for Tracked<T> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    this.touch();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => this.poll_idle(cx, true).map(Err),
        }
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Tracked<T> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_write(cx, buf) {
            Poll::Ready(Ok(n)) => {
                if n > 0 {
                    this.touch();
                }
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => this.poll_idle(cx, false).map(Err),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_write_vectored(cx, bufs) {
            Poll::Ready(Ok(n)) => {
                if n > 0 {
                    this.touch();
                }
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => this.poll_idle(cx, false).map(Err),
        }
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_flush(cx) {
            Poll::Pending => this.poll_idle(cx, false).map(Err),
            ready => ready,
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
}

/// Marks its connection busy while a request is served, and waiting again (or upgraded) once
/// the response's body is dropped: sent, or abandoned.
struct RequestGuard {
    conn: Arc<Conn>,
    registry: Arc<Registry>,
}

impl Drop for RequestGuard {
    fn drop(&mut self) {
        if !self.conn.upgraded.load(Ordering::Relaxed) {
            self.conn
                .waiting_since_ms
                .store(self.registry.now_ms(), Ordering::Relaxed);
        }
    }
}

/// A response body that keeps its request's [`RequestGuard`] until it is dropped.
struct GuardedBody {
    inner: Body,
    _guard: RequestGuard,
}

impl http_body::Body for GuardedBody {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.get_mut().inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Serves `app` on `listener` until `shutdown` resolves, then shuts down gracefully (see the
/// module's rules). `tls`: serve HTTPS with this configuration (see [`load_tls`]).
pub async fn serve(
    listener: TcpListener,
    app: Router,
    config: &NetConfig,
    tls: Option<Arc<rustls::ServerConfig>>,
    shutdown: impl Future<Output = ()> + Send,
) -> io::Result<()> {
    let max = max_connections(config.fd_reserve).map_err(io::Error::other)?;
    let registry = Arc::new(Registry {
        epoch: Instant::now(),
        max,
        conns: Mutex::new((0, HashMap::new())),
    });
    tracing::debug!(
        max_connections = max,
        header_read_timeout_s = config.header_read_timeout.as_secs_f64(),
        idle_timeout_s = config.idle_timeout.as_secs_f64(),
        tls = tls.is_some(),
        "accepting connections"
    );
    let acceptor = tls.map(tokio_rustls::TlsAcceptor::from);
    let (stop_tx, stop_rx) = watch::channel(false);
    let (done_tx, done_rx) = watch::channel(());
    let mut shutdown = std::pin::pin!(shutdown);
    let mut refused: u64 = 0;
    loop {
        let (tcp, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // A descriptor limit reached despite the cap (another part of the process
                    // holds more than the reserve): back off instead of spinning.
                    if !is_connection_error(&e) {
                        tracing::warn!(error = %e, "accept failed; retrying in 50 ms");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let Some((id, conn)) = registry.admit() else {
            refused += 1;
            if refused.is_power_of_two() {
                tracing::warn!(
                    max_connections = max,
                    refused,
                    "every connection is busy; refusing a new one"
                );
            }
            drop(tcp);
            continue;
        };
        let _ = tcp.set_nodelay(true);
        let io = Tracked::new(tcp, id, conn.clone(), registry.clone(), config.idle_timeout);
        let task = Connection {
            app: app.clone(),
            peer,
            conn,
            registry: registry.clone(),
            header_read_timeout: config.header_read_timeout,
            hsts: acceptor.is_some(),
            stop: stop_rx.clone(),
            _done: done_rx.clone(),
        };
        let acceptor = acceptor.clone();
        tokio::spawn(async move {
            match acceptor {
                None => task.run(io).await,
                Some(acceptor) => {
                    let handshake = tokio::time::timeout(task.header_read_timeout, async {
                        tokio::select! {
                            tls = acceptor.accept(io) => tls.ok(),
                            _ = task.conn.kill.notified() => None,
                        }
                    });
                    if let Ok(Some(tls)) = handshake.await {
                        task.run(tls).await;
                    }
                }
            }
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    drop(done_rx);
    done_tx.closed().await;
    Ok(())
}

/// Errors of one connection that `accept` reports (the next accept is fine).
fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

/// One connection's task.
struct Connection {
    app: Router,
    peer: SocketAddr,
    conn: Arc<Conn>,
    registry: Arc<Registry>,
    header_read_timeout: Duration,
    hsts: bool,
    stop: watch::Receiver<bool>,
    /// Dropped when the task ends: graceful shutdown waits for every one.
    _done: watch::Receiver<()>,
}

impl Connection {
    async fn run<I>(mut self, io: I)
    where
        I: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let (app, peer, conn, registry, hsts) = (
            self.app.clone(),
            self.peer,
            self.conn.clone(),
            self.registry.clone(),
            self.hsts,
        );
        let service = hyper::service::service_fn(move |mut request: Request<Incoming>| {
            conn.waiting_since_ms.store(BUSY, Ordering::Relaxed);
            request
                .extensions_mut()
                .insert(axum::extract::ConnectInfo(peer));
            let guard = RequestGuard {
                conn: conn.clone(),
                registry: registry.clone(),
            };
            let response = app.clone().oneshot(request);
            async move {
                let Ok(mut response) = response.await;
                if response.status() == StatusCode::SWITCHING_PROTOCOLS {
                    guard.conn.upgraded.store(true, Ordering::Relaxed);
                }
                if hsts {
                    response.headers_mut().insert(
                        axum::http::header::STRICT_TRANSPORT_SECURITY,
                        HeaderValue::from_static(HSTS),
                    );
                }
                Ok::<_, std::convert::Infallible>(response.map(|inner| GuardedBody {
                    inner,
                    _guard: guard,
                }))
            }
        });
        let mut builder = hyper::server::conn::http1::Builder::new();
        builder
            .timer(TokioTimer::new())
            .header_read_timeout(self.header_read_timeout);
        let served = builder
            .serve_connection(TokioIo::new(io), service)
            .with_upgrades();
        let mut served = std::pin::pin!(served);
        let stopping = *self.stop.borrow();
        if stopping {
            served.as_mut().graceful_shutdown();
        }
        let mut stop_seen = stopping;
        loop {
            tokio::select! {
                _ = served.as_mut() => return,
                changed = self.stop.changed(), if !stop_seen => {
                    stop_seen = true;
                    if changed.is_ok() {
                        served.as_mut().graceful_shutdown();
                    }
                }
                _ = self.conn.kill.notified() => {
                    tracing::debug!(peer = %self.peer, "closed a connection waiting for a request header to admit a new one");
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry(max: usize) -> Registry {
        Registry {
            epoch: Instant::now(),
            max,
            conns: Mutex::new((0, HashMap::new())),
        }
    }

    #[tokio::test]
    async fn at_the_cap_the_connection_waiting_longest_for_a_header_is_closed_first() {
        let r = registry(3);
        let (_, a) = r.admit().unwrap();
        let (_, b) = r.admit().unwrap();
        let (_, c) = r.admit().unwrap();
        // `a` is serving a request, `b` has waited longer than `c`.
        a.waiting_since_ms.store(BUSY, Ordering::Relaxed);
        b.waiting_since_ms.store(5, Ordering::Relaxed);
        c.waiting_since_ms.store(9, Ordering::Relaxed);
        let (_, d) = r.admit().expect("room made by closing b");
        assert!(b.killed.load(Ordering::Relaxed));
        assert!(!a.killed.load(Ordering::Relaxed) && !c.killed.load(Ordering::Relaxed));
        // The kill reaches b's task even though nobody waited on it yet (a stored permit).
        tokio::time::timeout(Duration::from_secs(1), b.kill.notified())
            .await
            .unwrap();
        // Next: c (d is newer). Then, with every open connection busy, a newcomer is refused.
        d.waiting_since_ms.store(20, Ordering::Relaxed);
        let (_, e) = r.admit().unwrap();
        assert!(c.killed.load(Ordering::Relaxed) && !d.killed.load(Ordering::Relaxed));
        for busy in [&d, &e] {
            busy.waiting_since_ms.store(BUSY, Ordering::Relaxed);
        }
        assert!(r.admit().is_none(), "every connection is busy");
    }

    #[test]
    fn the_descriptor_limit_is_read_and_too_small_a_room_is_refused() {
        let limit = descriptor_limit().expect("/proc/self/limits on Linux");
        assert!(limit >= 64, "{limit}");
        let err = max_connections(limit.saturating_sub(2))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("fd_reserve") && err.contains("RLIMIT_NOFILE"),
            "{err}"
        );
    }
}
