//! The `serve` configuration: built-in defaults, overridden by a TOML file, overridden by
//! `TUBEDOCK_*` environment variables, overridden by command-line flags.
//!
//! clap resolves flag-over-environment for each option (both land in [`ServeArgs`] as
//! `Some`); [`ServeConfig::resolve`] then falls back to the file and finally the default.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Default listening address.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8080";
/// Default database path (relative to the working directory).
pub const DEFAULT_DB: &str = "tubedock.db";
/// Default time the control lease outlives its holder's connection, seconds.
pub const DEFAULT_LEASE_TIMEOUT_S: f64 = 10.0;
/// Default requests per second from one source address without a valid token.
pub const DEFAULT_RATE_LIMIT_ANONYMOUS_PER_S: f64 = 20.0;
/// Default requests per second per token.
pub const DEFAULT_RATE_LIMIT_TOKEN_PER_S: f64 = 100.0;
/// Default time an idempotency key is remembered: a day.
pub const DEFAULT_IDEMPOTENCY_TTL_S: f64 = 86_400.0;

/// Options of `tubedock serve`, as the user gave them (flag or environment).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on, host:port [default: 127.0.0.1:8080]. Port 0 picks a free port.
    #[arg(long, env = "TUBEDOCK_ADDR", value_name = "HOST:PORT")]
    pub addr: Option<String>,
    /// SQLite database file; created and migrated on first start [default: ./tubedock.db].
    #[arg(long, env = "TUBEDOCK_DB", value_name = "PATH")]
    pub db: Option<PathBuf>,
    /// TOML configuration file; its keys are the long option names (addr, db, ...).
    #[arg(long, env = "TUBEDOCK_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Scenario TOML file describing the cell [default: the built-in mock-up of the report].
    #[arg(long, env = "TUBEDOCK_SCENARIO", value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Seed of the simulated true world [default: 1].
    #[arg(long, env = "TUBEDOCK_SEED", value_name = "N")]
    pub seed: Option<u64>,
    /// Simulated motion runs this many times faster than real time [default: 1].
    #[arg(long, env = "TUBEDOCK_SIM_SPEED", value_name = "X")]
    pub sim_speed: Option<f64>,
    /// Start a new recording file at this size [default: 1073741824].
    #[arg(long, env = "TUBEDOCK_RECORD_MAX_FILE_BYTES", value_name = "BYTES")]
    pub record_max_file_bytes: Option<u64>,
    /// Start a new recording file after this many seconds [default: 3600].
    #[arg(long, env = "TUBEDOCK_RECORD_MAX_FILE_S", value_name = "S")]
    pub record_max_file_s: Option<u64>,
    /// End a recording chunk at this many uncompressed bytes [default: 262144].
    #[arg(long, env = "TUBEDOCK_RECORD_CHUNK_BYTES", value_name = "BYTES")]
    pub record_chunk_bytes: Option<usize>,
    /// End a recording chunk when its first message is this old: at most this much is lost if
    /// the server is killed [default: 1000].
    #[arg(long, env = "TUBEDOCK_RECORD_CHUNK_MS", value_name = "MS")]
    pub record_chunk_ms: Option<u64>,
    /// Seconds the control lease outlives its holder's connection (its last stream closing,
    /// or its last lease call without a stream) [default: 10].
    #[arg(long, env = "TUBEDOCK_LEASE_TIMEOUT_S", value_name = "S")]
    pub lease_timeout_s: Option<f64>,
    /// Whether a scheduler's jobs wait for the lease holder to accept them [default: true].
    #[arg(
        long,
        env = "TUBEDOCK_SCHEDULER_NEEDS_ACCEPTANCE",
        value_name = "true|false"
    )]
    pub scheduler_needs_acceptance: Option<bool>,
    /// Requests per second a source address may make without a valid token before it is
    /// answered 429 (burst: twice this) [default: 20].
    #[arg(long, env = "TUBEDOCK_RATE_LIMIT_ANONYMOUS_PER_S", value_name = "N")]
    pub rate_limit_anonymous_per_s: Option<f64>,
    /// Requests per second one token may make before it is answered 429 (burst: twice this;
    /// the e-stop is never limited) [default: 100].
    #[arg(long, env = "TUBEDOCK_RATE_LIMIT_TOKEN_PER_S", value_name = "N")]
    pub rate_limit_token_per_s: Option<f64>,
    /// Seconds an `Idempotency-Key` is remembered for its caller [default: 86400].
    #[arg(long, env = "TUBEDOCK_IDEMPOTENCY_TTL_S", value_name = "S")]
    pub idempotency_ttl_s: Option<f64>,
    /// Refused calls of one source written one audit row each per minute; the rest are
    /// counted and written as one summary row per kind [default: 20].
    #[arg(long, env = "TUBEDOCK_AUDIT_REFUSALS_PER_SOURCE", value_name = "N")]
    pub audit_refusals_per_source: Option<u32>,
    // Degraded operation (docking::health).
    /// Free space (bytes) below which the database's or the recordings' folder degrades the
    /// server (`disk`); 0 turns the check off [default: 268435456].
    #[arg(long, env = "TUBEDOCK_MIN_FREE_BYTES", value_name = "BYTES")]
    pub min_free_bytes: Option<u64>,
    /// Seconds between free-space checks [default: 5].
    #[arg(long, env = "TUBEDOCK_FREE_SPACE_CHECK_S", value_name = "S")]
    pub free_space_check_s: Option<f64>,
    /// Whether new motion jobs are refused (503) while the run cannot be recorded or audited
    /// [default: true].
    #[arg(
        long,
        env = "TUBEDOCK_REFUSE_MOTION_WHEN_DEGRADED",
        value_name = "true|false"
    )]
    pub refuse_motion_when_degraded: Option<bool>,
    /// Serve a database that fails `PRAGMA quick_check` (logged loudly) instead of refusing
    /// to start [default: false].
    #[arg(long, env = "TUBEDOCK_ALLOW_DAMAGED_DB", value_name = "true|false", num_args = 0..=1, default_missing_value = "true")]
    pub allow_damaged_db: Option<bool>,
    /// Serve even though the audit log's hash chain is broken (logged loudly and audited as
    /// `audit.chain_broken`) instead of refusing to start [default: false].
    #[arg(long, env = "TUBEDOCK_ALLOW_BROKEN_AUDIT", value_name = "true|false", num_args = 0..=1, default_missing_value = "true")]
    pub allow_broken_audit: Option<bool>,
    /// Serve HTTPS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, env = "TUBEDOCK_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM: PKCS#8, RSA or EC).
    #[arg(long, env = "TUBEDOCK_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Seconds a client has to send a whole request header (or finish a TLS handshake)
    /// [default: 5].
    #[arg(long, env = "TUBEDOCK_HEADER_READ_TIMEOUT_S", value_name = "S")]
    pub header_read_timeout_s: Option<f64>,
    /// Seconds without a byte either way after which a connection is closed [default: 60].
    #[arg(long, env = "TUBEDOCK_IDLE_TIMEOUT_S", value_name = "S")]
    pub idle_timeout_s: Option<f64>,
    /// Descriptors kept from connections for the database, recordings and the server: at
    /// most RLIMIT_NOFILE less this many connections are open [default: 64].
    #[arg(long, env = "TUBEDOCK_FD_RESERVE", value_name = "N")]
    pub fd_reserve: Option<u64>,
    /// Seconds a stream client has to send its `auth` message [default: 2].
    #[arg(long, env = "TUBEDOCK_STREAM_AUTH_TIMEOUT_S", value_name = "S")]
    pub stream_auth_timeout_s: Option<f64>,
    /// Stream sockets allowed at once before their `auth`; more are refused 503 [default: 32].
    #[arg(long, env = "TUBEDOCK_STREAM_MAX_UNAUTHENTICATED", value_name = "N")]
    pub stream_max_unauthenticated: Option<u64>,
    /// Seconds between the stream's pings to its client [default: 5].
    #[arg(long, env = "TUBEDOCK_STREAM_PING_S", value_name = "S")]
    pub stream_ping_s: Option<f64>,
    /// Seconds a stream client may send nothing (no pong, no frame) before it is closed
    /// (4009) [default: 15].
    #[arg(long, env = "TUBEDOCK_STREAM_PONG_TIMEOUT_S", value_name = "S")]
    pub stream_pong_timeout_s: Option<f64>,
    /// Seconds one message to a stream client may take to send (a client that stopped
    /// reading) before the client is dropped [default: 5].
    #[arg(long, env = "TUBEDOCK_STREAM_SEND_TIMEOUT_S", value_name = "S")]
    pub stream_send_timeout_s: Option<f64>,
    // Retention for readers that resume (hub::Retention; SSE `Last-Event-ID`).
    /// Messages the hub keeps for SSE clients that resume [default: 10000].
    #[arg(long, env = "TUBEDOCK_RETENTION_MESSAGES", value_name = "N")]
    pub retention_messages: Option<u64>,
    /// Bytes of message JSON the hub keeps for SSE clients that resume [default: 67108864].
    #[arg(long, env = "TUBEDOCK_RETENTION_BYTES", value_name = "BYTES")]
    pub retention_bytes: Option<u64>,
    /// Seconds a message is kept for SSE clients that resume [default: 600].
    #[arg(long, env = "TUBEDOCK_RETENTION_S", value_name = "S")]
    pub retention_s: Option<f64>,
    // The hardware ([hardware] in the file; docs/protocols/).
    /// `sim` (the simulator in process) or `serial` (the drivers: arm and triad on serial
    /// lines, the camera at its snapshot URL) [default: sim].
    #[arg(long, env = "TUBEDOCK_HARDWARE", value_name = "sim|serial")]
    pub hardware: Option<String>,
    /// The arm controller's serial device (serial hardware).
    #[arg(long, env = "TUBEDOCK_ARM_PORT", value_name = "PATH")]
    pub arm_port: Option<PathBuf>,
    /// The range-sensor box's serial device (serial hardware).
    #[arg(long, env = "TUBEDOCK_TRIAD_PORT", value_name = "PATH")]
    pub triad_port: Option<PathBuf>,
    /// Both serial lines' speed [default: the arm 1000000, the triad 115200].
    #[arg(long, env = "TUBEDOCK_BAUD", value_name = "N")]
    pub baud: Option<u32>,
    /// The camera's snapshot URL, http://HOST:PORT/PATH (serial hardware).
    #[arg(long, env = "TUBEDOCK_CAMERA_URL", value_name = "URL")]
    pub camera_url: Option<String>,
}

/// The configuration file's contents. Every key is optional; unknown keys are errors.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    pub addr: Option<String>,
    pub db: Option<PathBuf>,
    pub scenario: Option<PathBuf>,
    pub seed: Option<u64>,
    pub sim_speed: Option<f64>,
    pub record_max_file_bytes: Option<u64>,
    pub record_max_file_s: Option<u64>,
    pub record_chunk_bytes: Option<usize>,
    pub record_chunk_ms: Option<u64>,
    pub lease_timeout_s: Option<f64>,
    pub scheduler_needs_acceptance: Option<bool>,
    pub rate_limit_anonymous_per_s: Option<f64>,
    pub rate_limit_token_per_s: Option<f64>,
    pub idempotency_ttl_s: Option<f64>,
    pub audit_refusals_per_source: Option<u32>,
    // Degraded operation.
    pub min_free_bytes: Option<u64>,
    pub free_space_check_s: Option<f64>,
    pub refuse_motion_when_degraded: Option<bool>,
    pub allow_damaged_db: Option<bool>,
    pub allow_broken_audit: Option<bool>,
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    pub header_read_timeout_s: Option<f64>,
    pub idle_timeout_s: Option<f64>,
    pub fd_reserve: Option<u64>,
    pub stream_auth_timeout_s: Option<f64>,
    pub stream_max_unauthenticated: Option<u64>,
    pub stream_ping_s: Option<f64>,
    pub stream_pong_timeout_s: Option<f64>,
    pub stream_send_timeout_s: Option<f64>,
    pub retention_messages: Option<u64>,
    pub retention_bytes: Option<u64>,
    pub retention_s: Option<f64>,
    /// `[[webhook]]` tables, one per webhook (`push::webhooks`).
    #[serde(default, rename = "webhook")]
    pub webhooks: Vec<crate::push::webhooks::WebhookTable>,
    /// The `[hardware]` table.
    #[serde(default)]
    pub hardware: HardwareTable,
}

/// `[hardware]`: which hardware, and where the serial devices are.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardwareTable {
    /// `sim` or `serial`.
    pub kind: Option<String>,
    pub arm_port: Option<PathBuf>,
    pub triad_port: Option<PathBuf>,
    pub baud: Option<u32>,
    pub camera_url: Option<String>,
    /// Seconds a camera snapshot may take [default: 5].
    pub camera_timeout_s: Option<f64>,
}

/// The arm controller's line speed unless `baud` says otherwise (`docs/protocols/framing.md`).
pub const DEFAULT_ARM_BAUD: u32 = 1_000_000;
/// The range-sensor box's.
pub const DEFAULT_TRIAD_BAUD: u32 = 115_200;
/// How long a camera snapshot may take, s.
pub const DEFAULT_CAMERA_TIMEOUT_S: f64 = 5.0;

/// The hardware a server runs with.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum HardwareConfig {
    /// The simulator, in process.
    #[default]
    Sim,
    Serial(SerialHardware),
}

/// Where the serial drivers find their devices.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialHardware {
    pub arm_port: PathBuf,
    pub triad_port: PathBuf,
    pub arm_baud: u32,
    pub triad_baud: u32,
    pub camera_url: String,
    pub camera_timeout: std::time::Duration,
}

/// The resolved configuration the server runs with.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    pub addr: SocketAddr,
    pub db: PathBuf,
    /// `None`: the built-in mock-up.
    pub scenario: Option<PathBuf>,
    pub seed: u64,
    pub sim_speed: f64,
    /// How recordings are cut into files and chunks.
    pub record: crate::record::RecordConfig,
    /// How long the control lease outlives its holder's connection, seconds.
    pub lease_timeout_s: f64,
    /// Whether a scheduler's jobs wait for the lease holder to accept them.
    pub scheduler_needs_acceptance: bool,
    /// Requests per second without a valid token, per source address (burst twice this).
    pub rate_limit_anonymous_per_s: f64,
    /// Requests per second per token (burst twice this); the e-stop is exempt.
    pub rate_limit_token_per_s: f64,
    /// How long an idempotency key is remembered, seconds.
    pub idempotency_ttl_s: f64,
    /// Refusals of one source audited one row each per minute (the rest counted).
    pub audit_refusals_per_source: u32,
    /// Degraded operation: free-space threshold and check period, motion refused or not.
    pub health: crate::docking::health::HealthConfig,
    /// Serve a database that fails `PRAGMA quick_check` instead of refusing to start.
    pub allow_damaged_db: bool,
    /// Serve although the audit chain is broken instead of refusing to start.
    pub allow_broken_audit: bool,
    /// Connections: timeouts, the descriptor reserve, TLS (see `net`).
    pub net: crate::net::NetConfig,
    /// The WebSocket stream's limits: first message, unauthenticated sockets, liveness.
    pub stream: crate::api::stream::StreamConfig,
    /// What the hub keeps for readers that resume (SSE `Last-Event-ID`).
    pub retention: crate::hub::Retention,
    /// Where the hub's messages are POSTed (`[[webhook]]` tables of the file).
    pub webhooks: Vec<crate::push::webhooks::WebhookConfig>,
    /// The simulator or the serial drivers.
    pub hardware: HardwareConfig,
}

impl Default for ServeConfig {
    /// The defaults `serve` runs with when nothing is configured (tests start from these and
    /// change what they need: `ServeConfig { db, ..ServeConfig::default() }`).
    fn default() -> Self {
        ServeConfig {
            addr: DEFAULT_ADDR.parse().expect("the default address parses"),
            db: PathBuf::from(DEFAULT_DB),
            scenario: None,
            seed: 1,
            sim_speed: 1.0,
            record: crate::record::RecordConfig::default(),
            lease_timeout_s: DEFAULT_LEASE_TIMEOUT_S,
            scheduler_needs_acceptance: true,
            rate_limit_anonymous_per_s: DEFAULT_RATE_LIMIT_ANONYMOUS_PER_S,
            rate_limit_token_per_s: DEFAULT_RATE_LIMIT_TOKEN_PER_S,
            idempotency_ttl_s: DEFAULT_IDEMPOTENCY_TTL_S,
            audit_refusals_per_source: crate::store::audit_queue::IMMEDIATE_PER_SOURCE,
            health: crate::docking::health::HealthConfig::default(),
            allow_damaged_db: false,
            allow_broken_audit: false,
            net: crate::net::NetConfig::default(),
            stream: crate::api::stream::StreamConfig::default(),
            retention: crate::hub::Retention::default(),
            webhooks: Vec::new(),
            hardware: HardwareConfig::Sim,
        }
    }
}

/// A configuration that cannot be used; the message names the source and the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read configuration file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("configuration file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid addr {value:?} (from {origin}): expected HOST:PORT, e.g. 127.0.0.1:8080")]
    Addr { value: String, origin: &'static str },
    #[error("invalid db (from {origin}): the path is empty")]
    EmptyDb { origin: &'static str },
    #[error("invalid sim_speed {value} (from {origin}): expected a number from 0.01 to 1000")]
    SimSpeed { value: f64, origin: &'static str },
    #[error("invalid {0}")]
    Record(#[from] crate::record::InvalidRecordConfig),
    #[error("invalid {key} {value} (from {origin}): expected {expected}")]
    Range {
        key: &'static str,
        value: f64,
        origin: &'static str,
        expected: &'static str,
    },
    #[error("invalid lease_timeout_s {value} (from {origin}): expected seconds from 0.1 to 86400")]
    LeaseTimeout { value: f64, origin: &'static str },
    #[error("invalid TLS options: {0}")]
    Tls(&'static str),
    #[error(
        "invalid stream_pong_timeout_s {pong_s} (with stream_ping_s {ping_s}): it must be longer \
         than the ping interval, or every client is closed between two pings"
    )]
    PongBeforePing { pong_s: f64, ping_s: f64 },
    #[error("invalid {0}")]
    Webhook(#[from] crate::push::webhooks::WebhookError),
    #[error("invalid hardware {value:?} (from {origin}): expected sim or serial")]
    HardwareKind { value: String, origin: &'static str },
    #[error("serial hardware needs {key} (--{flag}, TUBEDOCK_{env}, or {key} in [hardware])")]
    HardwareMissing {
        key: &'static str,
        flag: &'static str,
        env: &'static str,
    },
    #[error("invalid baud {value} (from {origin}): expected a line speed from 1200 to 4000000")]
    Baud { value: u32, origin: &'static str },
}

impl ConfigFile {
    /// Reads and parses a TOML configuration file.
    pub fn load(path: &Path) -> Result<ConfigFile, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        ConfigFile::parse(&text).map_err(|message| ConfigError::Parse {
            path: path.to_path_buf(),
            message,
        })
    }

    /// Parses TOML text; the error is toml's one-line message (it names the key and line).
    fn parse(text: &str) -> Result<ConfigFile, String> {
        toml::from_str(text).map_err(|e| e.message().to_string() + &location(text, e.span()))
    }
}

fn location(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(span) => {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            format!(" (line {line})")
        }
        None => String::new(),
    }
}

impl ServeConfig {
    /// Resolves flag/env > file > default, validating each value and naming where it came from.
    pub fn resolve(args: &ServeArgs) -> Result<ServeConfig, ConfigError> {
        let file = match &args.config {
            Some(path) => ConfigFile::load(path)?,
            None => ConfigFile::default(),
        };
        let (addr_text, addr_origin) = pick(
            args.addr.clone(),
            file.addr.clone(),
            DEFAULT_ADDR.to_string(),
        );
        let addr = addr_text
            .parse::<SocketAddr>()
            .map_err(|_| ConfigError::Addr {
                value: addr_text.clone(),
                origin: addr_origin,
            })?;
        let (db, db_origin) = pick(args.db.clone(), file.db.clone(), PathBuf::from(DEFAULT_DB));
        if db.as_os_str().is_empty() {
            return Err(ConfigError::EmptyDb { origin: db_origin });
        }
        let (sim_speed, speed_origin) = pick(args.sim_speed, file.sim_speed, 1.0);
        if !(0.01..=1000.0).contains(&sim_speed) {
            return Err(ConfigError::SimSpeed {
                value: sim_speed,
                origin: speed_origin,
            });
        }
        let (seed, _) = pick(args.seed, file.seed, 1);
        let scenario = args.scenario.clone().or(file.scenario.clone());
        let defaults = crate::record::RecordConfig::default();
        let record = crate::record::RecordConfig {
            max_file_bytes: pick(
                args.record_max_file_bytes,
                file.record_max_file_bytes,
                defaults.max_file_bytes,
            )
            .0,
            max_file_s: pick(
                args.record_max_file_s,
                file.record_max_file_s,
                defaults.max_file_s,
            )
            .0,
            chunk_bytes: pick(
                args.record_chunk_bytes,
                file.record_chunk_bytes,
                defaults.chunk_bytes,
            )
            .0,
            chunk_ms: pick(
                args.record_chunk_ms,
                file.record_chunk_ms,
                defaults.chunk_ms,
            )
            .0,
        };
        record.validate().map_err(ConfigError::Record)?;
        let (lease_timeout_s, lease_origin) = pick(
            args.lease_timeout_s,
            file.lease_timeout_s,
            DEFAULT_LEASE_TIMEOUT_S,
        );
        if !(0.1..=86_400.0).contains(&lease_timeout_s) {
            return Err(ConfigError::LeaseTimeout {
                value: lease_timeout_s,
                origin: lease_origin,
            });
        }
        let (scheduler_needs_acceptance, _) = pick(
            args.scheduler_needs_acceptance,
            file.scheduler_needs_acceptance,
            true,
        );
        let ranged = |key: &'static str,
                      given: Option<f64>,
                      in_file: Option<f64>,
                      default: f64,
                      range: std::ops::RangeInclusive<f64>,
                      expected: &'static str| {
            let (value, origin) = pick(given, in_file, default);
            if range.contains(&value) {
                Ok(value)
            } else {
                Err(ConfigError::Range {
                    key,
                    value,
                    origin,
                    expected,
                })
            }
        };
        let rate_limit_anonymous_per_s = ranged(
            "rate_limit_anonymous_per_s",
            args.rate_limit_anonymous_per_s,
            file.rate_limit_anonymous_per_s,
            DEFAULT_RATE_LIMIT_ANONYMOUS_PER_S,
            0.1..=100_000.0,
            "requests per second from 0.1 to 100000",
        )?;
        let rate_limit_token_per_s = ranged(
            "rate_limit_token_per_s",
            args.rate_limit_token_per_s,
            file.rate_limit_token_per_s,
            DEFAULT_RATE_LIMIT_TOKEN_PER_S,
            0.1..=100_000.0,
            "requests per second from 0.1 to 100000",
        )?;
        let idempotency_ttl_s = ranged(
            "idempotency_ttl_s",
            args.idempotency_ttl_s,
            file.idempotency_ttl_s,
            DEFAULT_IDEMPOTENCY_TTL_S,
            1.0..=31_536_000.0,
            "seconds from 1 to 31536000 (a year)",
        )?;
        // Degraded operation.
        let health_defaults = crate::docking::health::HealthConfig::default();
        let health = crate::docking::health::HealthConfig {
            min_free_bytes: pick(
                args.min_free_bytes,
                file.min_free_bytes,
                health_defaults.min_free_bytes,
            )
            .0,
            free_space_check_s: ranged(
                "free_space_check_s",
                args.free_space_check_s,
                file.free_space_check_s,
                health_defaults.free_space_check_s,
                0.05..=3600.0,
                "seconds from 0.05 to 3600",
            )?,
            refuse_motion_when_degraded: pick(
                args.refuse_motion_when_degraded,
                file.refuse_motion_when_degraded,
                health_defaults.refuse_motion_when_degraded,
            )
            .0,
        };
        let net = crate::net::NetConfig {
            header_read_timeout: std::time::Duration::from_secs_f64(ranged(
                "header_read_timeout_s",
                args.header_read_timeout_s,
                file.header_read_timeout_s,
                crate::net::DEFAULT_HEADER_READ_TIMEOUT_S,
                0.1..=3_600.0,
                "seconds from 0.1 to 3600",
            )?),
            idle_timeout: std::time::Duration::from_secs_f64(ranged(
                "idle_timeout_s",
                args.idle_timeout_s,
                file.idle_timeout_s,
                crate::net::DEFAULT_IDLE_TIMEOUT_S,
                0.1..=86_400.0,
                "seconds from 0.1 to 86400",
            )?),
            fd_reserve: ranged(
                "fd_reserve",
                args.fd_reserve.map(|n| n as f64),
                file.fd_reserve.map(|n| n as f64),
                crate::net::DEFAULT_FD_RESERVE as f64,
                16.0..=1_048_576.0,
                "a whole number of descriptors from 16 to 1048576",
            )? as u64,
            tls: match (
                args.tls_cert.clone().or(file.tls_cert.clone()),
                args.tls_key.clone().or(file.tls_key.clone()),
            ) {
                (Some(cert), Some(key)) => Some(crate::net::TlsFiles { cert, key }),
                (None, None) => None,
                (Some(_), None) => return Err(ConfigError::Tls("tls_cert is set but not tls_key")),
                (None, Some(_)) => return Err(ConfigError::Tls("tls_key is set but not tls_cert")),
            },
        };
        let stream_defaults = crate::api::stream::StreamConfig::default();
        let seconds = |d: std::time::Duration| d.as_secs_f64();
        let stream = crate::api::stream::StreamConfig {
            auth_timeout: std::time::Duration::from_secs_f64(ranged(
                "stream_auth_timeout_s",
                args.stream_auth_timeout_s,
                file.stream_auth_timeout_s,
                seconds(stream_defaults.auth_timeout),
                0.1..=60.0,
                "seconds from 0.1 to 60",
            )?),
            max_unauthenticated: ranged(
                "stream_max_unauthenticated",
                args.stream_max_unauthenticated.map(|n| n as f64),
                file.stream_max_unauthenticated.map(|n| n as f64),
                stream_defaults.max_unauthenticated as f64,
                1.0..=100_000.0,
                "a whole number of sockets from 1 to 100000",
            )? as usize,
            ping_interval: std::time::Duration::from_secs_f64(ranged(
                "stream_ping_s",
                args.stream_ping_s,
                file.stream_ping_s,
                seconds(stream_defaults.ping_interval),
                0.1..=3_600.0,
                "seconds from 0.1 to 3600",
            )?),
            pong_timeout: std::time::Duration::from_secs_f64(ranged(
                "stream_pong_timeout_s",
                args.stream_pong_timeout_s,
                file.stream_pong_timeout_s,
                seconds(stream_defaults.pong_timeout),
                0.2..=86_400.0,
                "seconds from 0.2 to 86400",
            )?),
            send_timeout: std::time::Duration::from_secs_f64(ranged(
                "stream_send_timeout_s",
                args.stream_send_timeout_s,
                file.stream_send_timeout_s,
                seconds(stream_defaults.send_timeout),
                0.1..=3_600.0,
                "seconds from 0.1 to 3600",
            )?),
        };
        if stream.pong_timeout <= stream.ping_interval {
            return Err(ConfigError::PongBeforePing {
                pong_s: seconds(stream.pong_timeout),
                ping_s: seconds(stream.ping_interval),
            });
        }
        let retention_defaults = crate::hub::Retention::default();
        let retention = crate::hub::Retention {
            max_messages: ranged(
                "retention_messages",
                args.retention_messages.map(|n| n as f64),
                file.retention_messages.map(|n| n as f64),
                retention_defaults.max_messages as f64,
                1.0..=10_000_000.0,
                "a whole number of messages from 1 to 10000000",
            )? as usize,
            max_bytes: ranged(
                "retention_bytes",
                args.retention_bytes.map(|n| n as f64),
                file.retention_bytes.map(|n| n as f64),
                retention_defaults.max_bytes as f64,
                1024.0..=68_719_476_736.0,
                "bytes from 1024 to 68719476736 (64 GiB)",
            )? as usize,
            max_age: std::time::Duration::from_secs_f64(ranged(
                "retention_s",
                args.retention_s,
                file.retention_s,
                seconds(retention_defaults.max_age),
                0.0..=604_800.0,
                "seconds from 0 to 604800 (a week)",
            )?),
        };
        let webhooks = file
            .webhooks
            .iter()
            .enumerate()
            .map(|(i, table)| table.resolve(i + 1))
            .collect::<Result<Vec<_>, _>>()?;
        let hardware = resolve_hardware(args, &file.hardware)?;
        Ok(ServeConfig {
            addr,
            db,
            scenario,
            seed,
            sim_speed,
            record,
            lease_timeout_s,
            scheduler_needs_acceptance,
            rate_limit_anonymous_per_s,
            rate_limit_token_per_s,
            idempotency_ttl_s,
            audit_refusals_per_source: pick(
                args.audit_refusals_per_source,
                file.audit_refusals_per_source,
                crate::store::audit_queue::IMMEDIATE_PER_SOURCE,
            )
            .0,
            health,
            allow_damaged_db: pick(args.allow_damaged_db, file.allow_damaged_db, false).0,
            allow_broken_audit: pick(args.allow_broken_audit, file.allow_broken_audit, false).0,
            net,
            stream,
            retention,
            webhooks,
            hardware,
        })
    }
}

/// `--hardware` and the serial devices' keys, flag or environment over `[hardware]`.
fn resolve_hardware(args: &ServeArgs, file: &HardwareTable) -> Result<HardwareConfig, ConfigError> {
    let (kind, origin) = pick(args.hardware.clone(), file.kind.clone(), "sim".to_string());
    match kind.as_str() {
        "sim" => return Ok(HardwareConfig::Sim),
        "serial" => {}
        _ => {
            return Err(ConfigError::HardwareKind {
                value: kind,
                origin,
            });
        }
    }
    let missing = |key, flag, env| ConfigError::HardwareMissing { key, flag, env };
    let arm_port = args
        .arm_port
        .clone()
        .or(file.arm_port.clone())
        .ok_or_else(|| missing("arm_port", "arm-port", "ARM_PORT"))?;
    let triad_port = args
        .triad_port
        .clone()
        .or(file.triad_port.clone())
        .ok_or_else(|| missing("triad_port", "triad-port", "TRIAD_PORT"))?;
    let camera_url = args
        .camera_url
        .clone()
        .or(file.camera_url.clone())
        .ok_or_else(|| missing("camera_url", "camera-url", "CAMERA_URL"))?;
    let baud = match (args.baud, file.baud) {
        (Some(b), _) => Some((b, "flag or environment")),
        (None, Some(b)) => Some((b, "configuration file")),
        (None, None) => None,
    };
    if let Some((value, origin)) = baud
        && !(1200..=4_000_000).contains(&value)
    {
        return Err(ConfigError::Baud { value, origin });
    }
    let camera_timeout_s = file.camera_timeout_s.unwrap_or(DEFAULT_CAMERA_TIMEOUT_S);
    if !(0.1..=600.0).contains(&camera_timeout_s) {
        return Err(ConfigError::Range {
            key: "camera_timeout_s",
            value: camera_timeout_s,
            origin: "configuration file",
            expected: "seconds from 0.1 to 600",
        });
    }
    Ok(HardwareConfig::Serial(SerialHardware {
        arm_port,
        triad_port,
        arm_baud: baud.map_or(DEFAULT_ARM_BAUD, |b| b.0),
        triad_baud: baud.map_or(DEFAULT_TRIAD_BAUD, |b| b.0),
        camera_url,
        camera_timeout: std::time::Duration::from_secs_f64(camera_timeout_s),
    }))
}

fn pick<T>(cli_or_env: Option<T>, file: Option<T>, default: T) -> (T, &'static str) {
    match (cli_or_env, file) {
        (Some(v), _) => (v, "flag or environment"),
        (None, Some(v)) => (v, "configuration file"),
        (None, None) => (default, "default"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serial_hardware_reads_from_flags_and_the_hardware_table() {
        let file = ConfigFile::parse(
            "[hardware]\nkind = \"serial\"\narm_port = \"/dev/ttyUSB0\"\ntriad_port = \"/dev/ttyUSB1\"\ncamera_url = \"http://10.0.0.5/snap.jpg\"\n",
        )
        .unwrap();
        let args = ServeArgs {
            arm_port: Some("/dev/serial/by-id/arm".into()),
            ..ServeArgs::default()
        };
        let HardwareConfig::Serial(h) = resolve_hardware(&args, &file.hardware).unwrap() else {
            panic!("serial")
        };
        assert_eq!(
            h.arm_port,
            PathBuf::from("/dev/serial/by-id/arm"),
            "the flag wins"
        );
        assert_eq!(h.triad_port, PathBuf::from("/dev/ttyUSB1"));
        assert_eq!(
            (h.arm_baud, h.triad_baud),
            (DEFAULT_ARM_BAUD, DEFAULT_TRIAD_BAUD)
        );
        let no_camera = ServeArgs {
            hardware: Some("serial".into()),
            arm_port: Some("a".into()),
            triad_port: Some("t".into()),
            ..ServeArgs::default()
        };
        let e = resolve_hardware(&no_camera, &HardwareTable::default()).unwrap_err();
        assert!(e.to_string().contains("camera_url"), "{e}");
        let odd = ServeArgs {
            hardware: Some("ethercat".into()),
            ..ServeArgs::default()
        };
        let e = resolve_hardware(&odd, &HardwareTable::default()).unwrap_err();
        assert!(e.to_string().contains("expected sim or serial"), "{e}");
        let slow = ServeArgs {
            baud: Some(9),
            ..no_camera.clone()
        };
        let table = HardwareTable {
            camera_url: Some("http://c/".into()),
            ..HardwareTable::default()
        };
        let e = resolve_hardware(&slow, &table).unwrap_err();
        assert!(e.to_string().contains("invalid baud 9"), "{e}");
        assert!(
            ConfigFile::parse("[hardware]\nport = 1\n").is_err(),
            "unknown keys refused"
        );
    }

    #[test]
    fn defaults_apply_without_flags_or_file() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert_eq!(c.addr, DEFAULT_ADDR.parse().unwrap());
        assert_eq!(c.db, PathBuf::from(DEFAULT_DB));
    }

    #[test]
    fn flag_beats_file_beats_default() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "addr = \"127.0.0.1:9001\"\ndb = \"from-file.db\"\n").unwrap();
        let args = ServeArgs {
            addr: Some("127.0.0.1:9002".into()),
            config: Some(path),
            ..Default::default()
        };
        let c = ServeConfig::resolve(&args).unwrap();
        assert_eq!(c.addr.port(), 9002);
        assert_eq!(c.db, PathBuf::from("from-file.db"));
    }

    #[test]
    fn recording_limits_come_from_the_file_and_bad_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "record_max_file_s = 60\nrecord_chunk_ms = 200\n").unwrap();
        let args = ServeArgs {
            config: Some(path),
            ..Default::default()
        };
        let c = ServeConfig::resolve(&args).unwrap();
        assert_eq!(c.record.max_file_s, 60);
        assert_eq!(c.record.chunk_ms, 200);
        assert_eq!(
            c.record.chunk_bytes,
            crate::record::RecordConfig::default().chunk_bytes
        );
        let bad = ServeArgs {
            record_chunk_ms: Some(0),
            ..Default::default()
        };
        let err = ServeConfig::resolve(&bad).unwrap_err().to_string();
        assert!(err.contains("record_chunk_ms"), "{err}");
    }

    #[test]
    fn lease_settings_resolve_and_are_checked() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert_eq!(c.lease_timeout_s, DEFAULT_LEASE_TIMEOUT_S);
        assert!(c.scheduler_needs_acceptance);
        let file = ConfigFile::parse("lease_timeout_s = 2.5\nscheduler_needs_acceptance = false\n")
            .unwrap();
        assert_eq!(file.lease_timeout_s, Some(2.5));
        assert_eq!(file.scheduler_needs_acceptance, Some(false));
        let args = ServeArgs {
            lease_timeout_s: Some(0.0),
            ..Default::default()
        };
        let err = ServeConfig::resolve(&args).unwrap_err().to_string();
        assert!(
            err.contains("lease_timeout_s") && err.contains("0.1"),
            "{err}"
        );
    }

    #[test]
    fn degraded_operation_settings_resolve_and_are_checked() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert_eq!(c.health, crate::docking::health::HealthConfig::default());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(
            &path,
            "min_free_bytes = 0\nrefuse_motion_when_degraded = false\nfree_space_check_s = 1.5\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(path),
            min_free_bytes: Some(1024),
            ..Default::default()
        };
        let c = ServeConfig::resolve(&args).unwrap();
        assert_eq!(c.health.min_free_bytes, 1024);
        assert!(!c.health.refuse_motion_when_degraded);
        assert_eq!(c.health.free_space_check_s, 1.5);
        let bad = ServeArgs {
            free_space_check_s: Some(0.0),
            ..Default::default()
        };
        let err = ServeConfig::resolve(&bad).unwrap_err().to_string();
        assert!(err.contains("free_space_check_s"), "{err}");
    }

    #[test]
    fn the_safety_overrides_are_off_unless_set() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert!(!c.allow_damaged_db && !c.allow_broken_audit);
        let file =
            ConfigFile::parse("allow_damaged_db = true\nallow_broken_audit = true\n").unwrap();
        assert_eq!(
            (file.allow_damaged_db, file.allow_broken_audit),
            (Some(true), Some(true))
        );
        let args = ServeArgs {
            allow_broken_audit: Some(true),
            ..Default::default()
        };
        assert!(ServeConfig::resolve(&args).unwrap().allow_broken_audit);
    }

    #[test]
    fn retention_and_webhooks_come_from_the_file_and_bad_ones_are_named() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert_eq!(c.retention, crate::hub::Retention::default());
        assert!(c.webhooks.is_empty());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        let secret = dir.path().join("secret");
        std::fs::write(&secret, "s3cret\n").unwrap();
        std::fs::write(
            &path,
            format!(
                "retention_messages = 50\nretention_s = 30\n\
                 [[webhook]]\nurl = \"http://127.0.0.1:9000/a\"\nsecret = \"k\"\ntypes = [\"estop\"]\n\
                 [[webhook]]\nurl = \"http://127.0.0.1:9001/b\"\nsecret_file = {:?}\n\
                 types = [\"job_event\"]\njob = 7\nmax_tries = 3\n",
                secret.display().to_string()
            ),
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(path.clone()),
            retention_messages: Some(70),
            ..Default::default()
        };
        let c = ServeConfig::resolve(&args).unwrap();
        assert_eq!(c.retention.max_messages, 70, "the flag beats the file");
        assert_eq!(c.retention.max_age.as_secs(), 30);
        assert_eq!(c.webhooks.len(), 2);
        assert_eq!(c.webhooks[1].job, Some(7));
        assert_eq!(c.webhooks[1].max_tries, 3);
        std::fs::write(
            &path,
            "[[webhook]]\nurl = \"https://plant/hook\"\nsecret = \"k\"\ntypes = [\"estop\"]\n",
        )
        .unwrap();
        let err = ServeConfig::resolve(&args).unwrap_err().to_string();
        assert!(err.contains("https") && err.contains("webhook 1"), "{err}");
        let bad = ServeArgs {
            retention_messages: Some(0),
            ..Default::default()
        };
        let err = ServeConfig::resolve(&bad).unwrap_err().to_string();
        assert!(err.contains("retention_messages"), "{err}");
    }

    #[test]
    fn unknown_key_is_named() {
        let err = ConfigFile::parse("addr = \"127.0.0.1:1\"\nport = 3\n").unwrap_err();
        assert!(err.contains("port"), "{err}");
        assert!(err.contains("line 2"), "{err}");
    }

    #[test]
    fn bad_addr_names_value_and_origin() {
        let args = ServeArgs {
            addr: Some("localhost".into()),
            ..Default::default()
        };
        let err = ServeConfig::resolve(&args).unwrap_err().to_string();
        assert!(
            err.contains("\"localhost\"") && err.contains("flag or environment"),
            "{err}"
        );
    }

    #[test]
    fn connection_and_stream_settings_resolve_and_bad_ones_are_named() {
        let c = ServeConfig::resolve(&ServeArgs::default()).unwrap();
        assert_eq!(c.net, crate::net::NetConfig::default());
        assert_eq!(c.stream, crate::api::stream::StreamConfig::default());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(
            &path,
            "header_read_timeout_s = 1.5\nidle_timeout_s = 30\nfd_reserve = 100\n\
             stream_ping_s = 2\nstream_pong_timeout_s = 7\nstream_max_unauthenticated = 8\n\
             tls_cert = \"c.pem\"\ntls_key = \"k.pem\"\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(path),
            idle_timeout_s: Some(45.0),
            ..Default::default()
        };
        let c = ServeConfig::resolve(&args).unwrap();
        assert_eq!(c.net.header_read_timeout.as_secs_f64(), 1.5);
        assert_eq!(
            c.net.idle_timeout.as_secs_f64(),
            45.0,
            "the flag beats the file"
        );
        assert_eq!(c.net.fd_reserve, 100);
        assert_eq!(c.stream.ping_interval.as_secs_f64(), 2.0);
        assert_eq!(c.stream.max_unauthenticated, 8);
        assert_eq!(
            c.net.tls,
            Some(crate::net::TlsFiles {
                cert: "c.pem".into(),
                key: "k.pem".into()
            })
        );
        for (args, named) in [
            (
                ServeArgs {
                    header_read_timeout_s: Some(0.0),
                    ..Default::default()
                },
                "header_read_timeout_s",
            ),
            (
                ServeArgs {
                    fd_reserve: Some(2),
                    ..Default::default()
                },
                "fd_reserve",
            ),
            (
                ServeArgs {
                    tls_cert: Some("c.pem".into()),
                    ..Default::default()
                },
                "tls_key",
            ),
            (
                ServeArgs {
                    stream_ping_s: Some(20.0),
                    ..Default::default()
                },
                "stream_pong_timeout_s",
            ),
        ] {
            let err = ServeConfig::resolve(&args).unwrap_err().to_string();
            assert!(err.contains(named), "{err}");
        }
    }
}
