//! Recording: every hub message of a `serve` run written to an MCAP file (chunked,
//! zstd-compressed, with chunk and message indexes and a summary when closed), one channel per
//! message type (`/tubedock/<type>`, JSON with a JSON Schema schema), listed in the
//! `recordings` table with its time range, size and SHA-256.
//!
//! Files live in a `recordings` folder beside the database and are named by the server, so a
//! recording path never comes from outside. Not done yet (issue 11): Foxglove well-known
//! schemas, size/time rotation, crash recovery of an unclosed file, replay.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};

use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::store::{Store, StoreError, now_ms};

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
    Store(#[from] StoreError),
}

/// An open recording.
pub struct Recorder {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<String, u16>,
    sequence: u32,
    path: PathBuf,
    pub messages: u64,
}

impl Recorder {
    /// Creates `dir` if needed and a new file in it named after the start time.
    pub fn create(dir: &Path, started_ms: i64) -> Result<Recorder, RecordError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordError::Create {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = dir.join(format!("tubedock-{started_ms}-{}.mcap", std::process::id()));
        let file = File::create(&path).map_err(|source| RecordError::Create {
            path: path.clone(),
            source,
        })?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(1 << 20))
            .profile("tubedock")
            .create(BufWriter::new(file))
            .map_err(|e| RecordError::Mcap {
                path: path.clone(),
                message: e.to_string(),
            })?;
        Ok(Recorder {
            writer: Some(writer),
            channels: HashMap::new(),
            sequence: 0,
            path,
            messages: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self, e: impl std::fmt::Display) -> RecordError {
        RecordError::Mcap {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    /// Writes one hub message on the channel of its `type`, stamped `t_ns` (ns since epoch).
    pub fn write(&mut self, message: &Value, t_ns: u64) -> Result<(), RecordError> {
        let kind = message["type"].as_str().unwrap_or("unknown").to_string();
        let channel = match self.channels.get(&kind) {
            Some(c) => *c,
            None => {
                let schema = serde_json::json!({
                    "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": format!("tubedock.{kind}"),
                    "description": "a tubedock stream message; see web/PROTOCOL.md",
                    "type": "object",
                    "properties": {"type": {"const": kind}},
                    "required": ["type"],
                });
                let w = self.writer.as_mut().ok_or_else(|| RecordError::Mcap {
                    path: PathBuf::new(),
                    message: "recording already closed".into(),
                })?;
                let schema_id = w
                    .add_schema(
                        &format!("tubedock.{kind}"),
                        "jsonschema",
                        schema.to_string().as_bytes(),
                    )
                    .map_err(|e| RecordError::Mcap {
                        path: PathBuf::new(),
                        message: e.to_string(),
                    })?;
                let id = w
                    .add_channel(
                        schema_id,
                        &format!("/tubedock/{kind}"),
                        "json",
                        &BTreeMap::new(),
                    )
                    .map_err(|e| RecordError::Mcap {
                        path: PathBuf::new(),
                        message: e.to_string(),
                    })?;
                self.channels.insert(kind, id);
                id
            }
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: t_ns,
            publish_time: t_ns,
        };
        let data = message.to_string();
        let result = match self.writer.as_mut() {
            Some(w) => w
                .write_to_known_channel(&header, data.as_bytes())
                .map_err(|e| e.to_string()),
            None => Err("recording already closed".to_string()),
        };
        result.map_err(|e| self.err(e))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes the summary and indexes and closes the file; returns (size, SHA-256 hex).
    pub fn finish(mut self) -> Result<(u64, String), RecordError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| self.err(e))?;
        }
        let mut file = File::open(&self.path).map_err(|source| RecordError::Create {
            path: self.path.clone(),
            source,
        })?;
        let mut hasher = Sha256::new();
        let mut buf = vec![0u8; 1 << 16];
        let mut size = 0u64;
        loop {
            let n = file.read(&mut buf).map_err(|source| RecordError::Create {
                path: self.path.clone(),
                source,
            })?;
            if n == 0 {
                break;
            }
            size += n as u64;
            hasher.update(&buf[..n]);
        }
        Ok((
            size,
            hasher
                .finalize()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect(),
        ))
    }
}

/// Records the hub into a new file until `stop` fires; lists it in `recordings` (open, then
/// closed with its size and hash). Returns the task; await it after firing `stop`.
pub fn spawn_recorder(
    hub: &crate::hub::Hub,
    store: Store,
    dir: PathBuf,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> Result<tokio::task::JoinHandle<()>, RecordError> {
    let started = now_ms();
    let mut recorder = Recorder::create(&dir, started)?;
    let name = recorder
        .path()
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let row_name = name.clone();
    store.with_conn(|c| {
        c.execute(
            "INSERT INTO recordings (path, started_ms, status) VALUES (?1, ?2, 'open')",
            rusqlite::params![row_name, started],
        )?;
        Ok(())
    })?;
    let mut rx = hub.subscribe();
    Ok(tokio::spawn(async move {
        loop {
            tokio::select! {
                m = rx.recv() => match m {
                    Ok(m) => {
                        let t_ns = (now_ms().max(0) as u64) * 1_000_000;
                        if let Err(e) = recorder.write(&m, t_ns) {
                            tracing::error!(error = %e, "recording stopped");
                            break;
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                        tracing::warn!(skipped = n, "recorder fell behind the hub; messages skipped");
                    }
                    Err(_) => break,
                },
                _ = &mut stop => break,
            }
        }
        let messages = recorder.messages;
        match recorder.finish() {
            Ok((size, sha)) => {
                let r = store.with_conn(|c| {
                    c.execute(
                        "UPDATE recordings SET ended_ms = ?2, size_bytes = ?3, sha256 = ?4, status = 'closed' WHERE path = ?1",
                        rusqlite::params![name, now_ms(), size as i64, sha],
                    )?;
                    Ok(())
                });
                match r {
                    Ok(()) => tracing::info!(file = %name, messages, size, "recording closed"),
                    Err(e) => tracing::error!(error = %e, "could not list the closed recording"),
                }
            }
            Err(e) => tracing::error!(error = %e, "could not close the recording"),
        }
    }))
}
