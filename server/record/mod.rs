//! Recording: every `serve` run written to MCAP files in a `recordings` folder beside the
//! database, listed in the `recordings` table, readable by tubedock, the MCAP tools and
//! Foxglove-compatible viewers.
//!
//! - [`writer`]: one file — zstd chunks cut by size and age, message and chunk indexes, a
//!   summary when closed, a `tubedock` metadata record (version, scenario, seed, model version,
//!   calibration id, the arm's joints) at the start.
//! - [`schemas`], [`derive`](mod@derive): every hub message on `/tubedock/<type>` as JSON with a JSON
//!   Schema (exactly as the hub sent it), plus Foxglove well-known messages derived from them:
//!   `foxglove.FrameTransform` on `/tf` (base→flange from the joints by forward kinematics;
//!   flange→plate, plate→camera, base→tubesheet), `foxglove.CompressedImage` on
//!   `/camera/image` from `camera_frame`; and `foxglove.Log` on `/log` from [`log`], a tracing
//!   layer.
//! - [`recorder`]: the task that subscribes to the hub and the log, and rotates to a new file
//!   (and row) on a size or time limit.
//! - [`read`]: a bounded sans-I/O scanner that reads a file up to its last complete chunk and
//!   names any damage; [`recover`] uses it on start for rows a killed server left `open`.
//! - [`catalog`]: the `recordings` rows, and the path check that keeps every recording inside
//!   the recordings folder.
//! - [`player`], [`playback`]: a chunk index (summary, or one scan), seeks by binary search,
//!   playback paced into the hub of a cell of its own, driven by typed commands (no HTTP here:
//!   `api::replay` translates; `serve` builds the cells).
//! - [`sessions`]: the replay sessions of a server (a recording opened in the browser, or the
//!   one pinned session of `tubedock replay FILE`), each a [`playback::Playback`] with its own
//!   cell and hub; bounded, ended when idle.
//! - [`bench`](mod@bench): `tubedock bench record` and `bench seek`.
//!
//! Times in files are nanoseconds since the Unix epoch (log time = publish time = when the
//! recorder received the message); times in the table are milliseconds.

pub mod bench;
pub mod catalog;
pub mod derive;
pub mod log;
pub mod playback;
pub mod player;
pub mod read;
pub mod recorder;
pub mod recover;
pub mod schemas;
pub mod sessions;
pub mod writer;

use std::path::{Path, PathBuf};

pub use recorder::spawn_recorder;

/// How files are cut. Defaults: a new file every 1 GiB or every hour; a chunk every 256 KiB
/// (uncompressed) or every second, so a server killed mid-run loses at most about a second.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordConfig {
    /// Start a new file once the current one reaches this many bytes.
    pub max_file_bytes: u64,
    /// Start a new file once the current one is this old, seconds.
    pub max_file_s: u64,
    /// End a chunk once it holds this many uncompressed bytes.
    pub chunk_bytes: usize,
    /// End a chunk once its first message is this old, milliseconds.
    pub chunk_ms: u64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            max_file_bytes: 1 << 30,
            max_file_s: 3600,
            chunk_bytes: 256 << 10,
            chunk_ms: 1000,
        }
    }
}

/// A recording setting out of range: the configuration key and what it must be.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {problem}")]
pub struct InvalidRecordConfig {
    pub key: &'static str,
    pub problem: String,
}

impl RecordConfig {
    /// Checks the values; the error names the configuration key.
    pub fn validate(&self) -> Result<(), InvalidRecordConfig> {
        let invalid = |key, problem: String| Err(InvalidRecordConfig { key, problem });
        if self.max_file_bytes < 64 << 10 {
            return invalid(
                "record_max_file_bytes",
                format!("must be at least 65536 (got {})", self.max_file_bytes),
            );
        }
        if self.max_file_s == 0 {
            return invalid("record_max_file_s", "must be at least 1".into());
        }
        if !(1024..=(32 << 20)).contains(&self.chunk_bytes) {
            return invalid(
                "record_chunk_bytes",
                format!("must be 1024 to 33554432 (got {})", self.chunk_bytes),
            );
        }
        if !(10..=60_000).contains(&self.chunk_ms) {
            return invalid(
                "record_chunk_ms",
                format!("must be 10 to 60000 (got {})", self.chunk_ms),
            );
        }
        Ok(())
    }
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("cannot create recording {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("MCAP write failed for {path}: {message}")]
    Mcap { path: PathBuf, message: String },
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
}

/// The recordings folder of a database: `recordings` beside it.
pub fn recordings_dir(db: &Path) -> PathBuf {
    db.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(|p| p.join("recordings"))
        .unwrap_or_else(|| PathBuf::from("recordings"))
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
