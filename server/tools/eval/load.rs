//! `tubedock bench load`: job submission under REST load (issue 21, finding 11). A server
//! (simulated cell, a fresh database in a temporary folder) on loopback; `clients` REST
//! clients, each with a viewer token of its own and one keep-alive connection, read at
//! `rate_per_client` calls per second each (0: as fast as they are answered, which saturates
//! the machine) — a job page, the model, the lease, an audit page, in turn — while one
//! scheduler submits a job (`dock`, which waits for an operator's acceptance: nothing moves)
//! every 50 ms on a connection of its own. Reported: the submissions' latency (p50, p99, max),
//! the reads' latency and throughput, and every status that was not a success. A timing
//! benchmark: every latency and count differs from run to run.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

use crate::config::ServeConfig;
use crate::store::StoreError;
use crate::store::tokens::{self, Role};
use crate::tools::Report;

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("--clients must be 1 to 2000 (got {0})")]
    Clients(usize),
    #[error("--rate-per-client must be 0 (full speed) to 1000 (got {0})")]
    RatePerClient(f64),
    #[error("--seconds must be 1 to 600 (got {0})")]
    Seconds(f64),
    /// The temporary folder, or the scheduler's connection.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The server under test did not start or stop cleanly.
    #[error("{0:#}")]
    Server(anyhow::Error),
    /// The clients' tokens could not be made.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A reader task failed.
    #[error("a reader task failed: {0}")]
    Reader(#[from] tokio::task::JoinError),
}

/// What the benchmark measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub clients: usize,
    /// Reads per second each client aimed at (0: as fast as answered).
    pub rate_per_client: f64,
    pub seconds: f64,
    pub submissions: usize,
    pub submit_p50_ms: f64,
    pub submit_p99_ms: f64,
    pub submit_max_ms: f64,
    pub reads: usize,
    pub reads_per_s: f64,
    pub read_p50_ms: f64,
    pub read_p99_ms: f64,
    /// Statuses other than 200/202, by status, over all calls.
    pub other_statuses: BTreeMap<u16, usize>,
    /// Connections that failed (reset, closed early).
    pub connection_errors: usize,
}

impl Report for LoadReport {
    /// The report pretty-printed, fields in their declared order (as since it was added).
    fn json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string_pretty(self)
    }

    /// The report as text, one figure a line.
    fn text(&self) -> Result<String, serde_json::Error> {
        Ok(format!(
            "{} REST clients at {} for {:.0} s\n\
             job submissions: {} (one every 50 ms): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms\n\
             reads: {} ({:.0}/s): p50 {:.2} ms, p99 {:.2} ms\n\
             other statuses: {:?}; connection errors: {}",
            self.clients,
            if self.rate_per_client > 0.0 {
                format!("{} reads/s each", self.rate_per_client)
            } else {
                "full speed".to_string()
            },
            self.seconds,
            self.submissions,
            self.submit_p50_ms,
            self.submit_p99_ms,
            self.submit_max_ms,
            self.reads,
            self.reads_per_s,
            self.read_p50_ms,
            self.read_p99_ms,
            self.other_statuses,
            self.connection_errors
        ))
    }
}

/// One keep-alive HTTP/1.1 connection.
struct Client {
    stream: BufReader<TcpStream>,
    addr: SocketAddr,
    token: String,
}

impl Client {
    async fn connect(addr: SocketAddr, token: String) -> std::io::Result<Client> {
        let stream = TcpStream::connect(addr).await?;
        stream.set_nodelay(true)?;
        Ok(Client {
            stream: BufReader::new(stream),
            addr,
            token,
        })
    }

    /// Sends one request and reads the whole answer; returns its status.
    async fn call(&mut self, method: &str, path: &str, body: &str) -> std::io::Result<u16> {
        let request = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            self.addr,
            self.token,
            body.len()
        );
        self.stream.get_mut().write_all(request.as_bytes()).await?;
        let mut line = String::new();
        self.stream.read_line(&mut line).await?;
        let status: u16 = line
            .split_whitespace()
            .nth(1)
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| std::io::Error::other(format!("bad status line {line:?}")))?;
        let mut length = 0usize;
        loop {
            line.clear();
            if self.stream.read_line(&mut line).await? == 0 {
                return Err(std::io::Error::other("connection closed in the headers"));
            }
            let header = line.trim_end();
            if header.is_empty() {
                break;
            }
            if let Some((k, v)) = header.split_once(':')
                && k.eq_ignore_ascii_case("content-length")
            {
                length = v.trim().parse().unwrap_or(0);
            }
        }
        let mut body = vec![0u8; length];
        self.stream.read_exact(&mut body).await?;
        Ok(status)
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Runs the benchmark (in the caller's tokio runtime).
pub async fn bench_load(
    clients: usize,
    rate_per_client: f64,
    seconds: f64,
) -> Result<LoadReport, LoadError> {
    if !(1..=2000).contains(&clients) {
        return Err(LoadError::Clients(clients));
    }
    if !(0.0..=1000.0).contains(&rate_per_client) {
        return Err(LoadError::RatePerClient(rate_per_client));
    }
    if !(1.0..=600.0).contains(&seconds) {
        return Err(LoadError::Seconds(seconds));
    }
    let dir = std::env::temp_dir().join(format!(
        "tubedock-bench-load-{}-{}",
        std::process::id(),
        crate::store::now_ms()
    ));
    std::fs::create_dir_all(&dir)?;
    let report = run(&dir, clients, rate_per_client, seconds).await;
    if let Err(e) = std::fs::remove_dir_all(&dir) {
        tracing::warn!(dir = %dir.display(), error = %e, "cannot remove the benchmark's folder");
    }
    report
}

async fn run(
    dir: &std::path::Path,
    clients: usize,
    rate_per_client: f64,
    seconds: f64,
) -> Result<LoadReport, LoadError> {
    let config = ServeConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        db: dir.join("load.db"),
        ..ServeConfig::default()
    };
    let server = crate::serve::start(&config, false)
        .await
        .map_err(LoadError::Server)?;
    let addr = server.addr;
    let (scheduler, viewers) = server.store.with_conn(|c| {
        let s = tokens::create(c, "load-scheduler", Role::Scheduler)
            .map_err(|e| crate::store::StoreError::Worker(e.to_string()))?;
        let mut v = Vec::new();
        for i in 0..clients {
            v.push(
                tokens::create(c, &format!("load-viewer-{i}"), Role::Viewer)
                    .map_err(|e| crate::store::StoreError::Worker(e.to_string()))?,
            );
        }
        Ok((s, v))
    })?;
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut readers = Vec::new();
    for (i_client, token) in viewers.into_iter().enumerate() {
        readers.push(tokio::spawn(async move {
            const PATHS: [&str; 4] = [
                "/api/v1/jobs?limit=20",
                "/api/v1/model",
                "/api/v1/lease",
                "/api/v1/audit?limit=20",
            ];
            let mut latencies = Vec::new();
            let mut other = BTreeMap::<u16, usize>::new();
            let mut errors = 0usize;
            let mut client = match Client::connect(addr, token.clone()).await {
                Ok(c) => Some(c),
                Err(_) => {
                    errors += 1;
                    None
                }
            };
            let mut i = 0usize;
            // Clients start spread over one period, then keep their pace.
            let period =
                (rate_per_client > 0.0).then(|| Duration::from_secs_f64(1.0 / rate_per_client));
            let mut next = Instant::now()
                + period
                    .map(|p| p.mul_f64((i_client as f64 / clients as f64).fract()))
                    .unwrap_or_default();
            while Instant::now() < end {
                if let Some(p) = period {
                    tokio::time::sleep_until(next.into()).await;
                    next += p;
                }
                let Some(c) = client.as_mut() else {
                    client = Client::connect(addr, token.clone()).await.ok();
                    if client.is_none() {
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                    continue;
                };
                let t = Instant::now();
                match c.call("GET", PATHS[i % PATHS.len()], "").await {
                    Ok(status) => {
                        latencies.push(t.elapsed().as_secs_f64() * 1000.0);
                        if status != 200 {
                            *other.entry(status).or_default() += 1;
                        }
                    }
                    Err(_) => {
                        errors += 1;
                        client = None;
                    }
                }
                i += 1;
            }
            (latencies, other, errors)
        }));
    }
    // Let the readers get going before the first submission.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut submitter = Client::connect(addr, scheduler).await?;
    let mut submits = Vec::new();
    let mut other = BTreeMap::<u16, usize>::new();
    let mut errors = 0usize;
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    while Instant::now() < end {
        tick.tick().await;
        let t = Instant::now();
        match submitter
            .call("POST", "/api/v1/jobs", r#"{"kind":"dock"}"#)
            .await
        {
            Ok(status) => {
                submits.push(t.elapsed().as_secs_f64() * 1000.0);
                if status != 202 {
                    *other.entry(status).or_default() += 1;
                }
            }
            Err(_) => errors += 1,
        }
    }
    let mut reads = Vec::new();
    for r in readers {
        let (l, o, e) = r.await?;
        reads.extend(l);
        for (k, v) in o {
            *other.entry(k).or_default() += v;
        }
        errors += e;
    }
    server.shutdown().await.map_err(LoadError::Server)?;
    submits.sort_by(f64::total_cmp);
    reads.sort_by(f64::total_cmp);
    Ok(LoadReport {
        clients,
        rate_per_client,
        seconds,
        submissions: submits.len(),
        submit_p50_ms: percentile(&submits, 0.5),
        submit_p99_ms: percentile(&submits, 0.99),
        submit_max_ms: submits.last().copied().unwrap_or(0.0),
        reads: reads.len(),
        reads_per_s: reads.len() as f64 / seconds,
        read_p50_ms: percentile(&reads, 0.5),
        read_p99_ms: percentile(&reads, 0.99),
        other_statuses: other,
        connection_errors: errors,
    })
}
