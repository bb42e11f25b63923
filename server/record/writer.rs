//! One MCAP file being written: zstd chunks whose boundaries tubedock chooses (by size and by
//! age, so a killed server loses at most the last chunk, see [`super::RecordConfig`]), message
//! indexes after every chunk, and chunk indexes, statistics and the summary when it is closed.
//!
//! Each chunk is built in memory and written whole, then the file is flushed to the operating
//! system: the file on disk always ends at a complete chunk (or inside the one being written
//! when the process died), which is what [`super::read`] recovers.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::RecordError;
use super::schemas::ChannelSpec;

/// What a recording says about the run in its `tubedock` metadata record.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    /// tubedock's version.
    pub version: String,
    /// The scenario (`builtin:mockup` or a path).
    pub scenario: String,
    pub seed: u64,
    /// `sim` or `serial`.
    pub hardware: String,
    /// The tubesheet model version when the file was opened.
    pub model_version: u64,
    /// The active camera calibration, `None` while there is none.
    pub calibration_id: Option<i64>,
}

impl RunInfo {
    /// A simulated run of `scenario` (seed 1, model version 1, the nominal camera), as the
    /// benchmarks and tests write their files.
    pub fn simulated(scenario: &str) -> RunInfo {
        RunInfo {
            version: env!("CARGO_PKG_VERSION").into(),
            scenario: scenario.into(),
            seed: 1,
            hardware: "sim".into(),
            model_version: 1,
            calibration_id: None,
        }
    }

    fn metadata(&self, part: u32, started_ms: i64) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("version".into(), self.version.clone()),
            ("scenario".into(), self.scenario.clone()),
            ("seed".into(), self.seed.to_string()),
            ("hardware".into(), self.hardware.clone()),
            ("model_version".into(), self.model_version.to_string()),
            (
                "calibration_id".into(),
                self.calibration_id
                    .map(|c| c.to_string())
                    .unwrap_or_else(|| "null".into()),
            ),
            ("part".into(), part.to_string()),
            ("started_ms".into(), started_ms.to_string()),
        ])
    }
}

/// A closed file: its size and SHA-256 (hex).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Closed {
    pub size_bytes: u64,
    pub sha256: String,
}

/// An open recording file.
pub struct McapFile {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
    /// Topic → channel id.
    channels: HashMap<String, u16>,
    sequence: u32,
    /// Uncompressed bytes in the chunk being built.
    chunk_bytes: usize,
    /// Log time of the first message of the chunk being built.
    chunk_started_ns: Option<u64>,
    pub messages: u64,
    pub chunks: u64,
}

impl McapFile {
    /// Creates `path` (which must not exist) and writes the header and the run's metadata.
    pub fn create(
        path: &Path,
        info: &RunInfo,
        part: u32,
        started_ms: i64,
    ) -> Result<McapFile, RecordError> {
        McapFile::create_with(path, info, part, started_ms, BTreeMap::new())
    }

    /// [`McapFile::create`] with `extra` keys in the `tubedock` metadata record (the
    /// recorder's `joints_rad`, the arm's joints when the file was opened); a key of
    /// [`RunInfo`]'s wins over an `extra` one of the same name.
    pub fn create_with(
        path: &Path,
        info: &RunInfo,
        part: u32,
        started_ms: i64,
        extra: BTreeMap<String, String>,
    ) -> Result<McapFile, RecordError> {
        let mut metadata = extra;
        metadata.extend(info.metadata(part, started_ms));
        let file = create_owner_only(path).map_err(|source| RecordError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        let mcap_err = |e: mcap::McapError| RecordError::Mcap {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Chunks end where tubedock says (`flush_chunk`), built in memory and written whole;
            // one compression thread: the server's cores are for the arm.
            .chunk_size(None)
            .disable_seeking(true)
            .compression_threads(0)
            .profile("tubedock")
            .create(BufWriter::with_capacity(1 << 16, file))
            .map_err(mcap_err)?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "tubedock".into(),
                metadata,
            })
            .map_err(mcap_err)?;
        writer.flush().map_err(mcap_err)?;
        Ok(McapFile {
            writer: Some(writer),
            path: path.to_path_buf(),
            channels: HashMap::new(),
            sequence: 0,
            chunk_bytes: 0,
            chunk_started_ns: None,
            messages: 0,
            chunks: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Attaches a file (e.g. the arm's URDF) stamped `t_ns`; ends the chunk being built.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        t_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let attachment = mcap::Attachment {
            log_time: t_ns,
            create_time: t_ns,
            name: name.into(),
            media_type: media_type.into(),
            data: std::borrow::Cow::Borrowed(data),
        };
        let w = self.writer()?;
        let result = w.attach(&attachment);
        result.map_err(|e| self.err(e))?;
        if self.chunk_started_ns.take().is_some() {
            self.chunk_bytes = 0;
            self.chunks += 1;
        }
        Ok(())
    }

    fn err(&self, e: impl std::fmt::Display) -> RecordError {
        RecordError::Mcap {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RecordError> {
        let path = self.path.clone();
        self.writer.as_mut().ok_or(RecordError::Mcap {
            path,
            message: "the recording is already closed".into(),
        })
    }

    /// Writes one JSON message on the channel `spec` (added on first use), stamped `t_ns`
    /// (ns since the Unix epoch).
    pub fn write(&mut self, spec: &ChannelSpec, t_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        let channel = match self.channels.get(&spec.topic) {
            Some(c) => *c,
            None => self.add_channel(spec)?,
        };
        self.write_on(channel, t_ns, data)
    }

    /// Writes on the channel of `topic` if it was added already; `false` if it was not.
    pub fn write_known(
        &mut self,
        topic: &str,
        t_ns: u64,
        data: &[u8],
    ) -> Result<bool, RecordError> {
        match self.channels.get(topic) {
            Some(c) => {
                let c = *c;
                self.write_on(c, t_ns, data)?;
                Ok(true)
            }
            None => Ok(false),
        }
    }

    fn add_channel(&mut self, spec: &ChannelSpec) -> Result<u16, RecordError> {
        let schema_text = spec.schema.to_string();
        let w = self.writer()?;
        let result = w
            .add_schema(&spec.schema_name, "jsonschema", schema_text.as_bytes())
            .and_then(|schema_id| w.add_channel(schema_id, &spec.topic, "json", &BTreeMap::new()));
        let id = result.map_err(|e| self.err(e))?;
        self.channels.insert(spec.topic.clone(), id);
        Ok(id)
    }

    fn write_on(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: t_ns,
            publish_time: t_ns,
        };
        let w = self.writer()?;
        let result = w.write_to_known_channel(&header, data);
        result.map_err(|e| self.err(e))?;
        self.messages += 1;
        // Record header: opcode, length, channel, sequence, two times.
        self.chunk_bytes += data.len() + 31;
        self.chunk_started_ns.get_or_insert(t_ns);
        Ok(())
    }

    /// Uncompressed bytes waiting in the chunk being built.
    pub fn pending_bytes(&self) -> usize {
        self.chunk_bytes
    }

    /// Log time of the oldest message not yet on disk.
    pub fn pending_since_ns(&self) -> Option<u64> {
        self.chunk_started_ns
    }

    /// Ends the chunk being built (if any), writes it and its message indexes, and hands the
    /// bytes to the operating system.
    pub fn flush_chunk(&mut self) -> Result<(), RecordError> {
        if self.chunk_started_ns.is_none() && self.chunk_bytes == 0 {
            return Ok(());
        }
        let w = self.writer()?;
        let result = w.flush();
        result.map_err(|e| self.err(e))?;
        self.chunk_bytes = 0;
        self.chunk_started_ns = None;
        self.chunks += 1;
        Ok(())
    }

    /// Writes the last chunk, the summary and the footer, closes the file, and hashes it.
    pub fn finish(mut self) -> Result<Closed, RecordError> {
        if let Some(mut w) = self.writer.take() {
            if self.chunk_started_ns.is_some() {
                self.chunks += 1;
            }
            w.finish().map_err(|e| self.err(e))?;
            let mut inner = w.into_inner();
            std::io::Write::flush(&mut inner).map_err(|source| RecordError::Create {
                path: self.path.clone(),
                source,
            })?;
        }
        hash_file(&self.path)
    }
}

/// Creates `path` (which must not exist) readable and writable by its owner only (0600 on
/// Unix): a recording holds the whole run.
fn create_owner_only(path: &Path) -> std::io::Result<File> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    options.open(path)
}

/// Creates a recordings folder and its missing parents, the folder itself owner-only (0700
/// on Unix); an existing folder is left as it is.
pub fn create_folder(dir: &Path) -> Result<(), RecordError> {
    let mut builder = std::fs::DirBuilder::new();
    builder.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(dir).map_err(|source| RecordError::Create {
        path: dir.to_path_buf(),
        source,
    })
}

/// Size and SHA-256 (hex) of a file.
pub fn hash_file(path: &Path) -> Result<Closed, RecordError> {
    let io = |source| RecordError::Create {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut size = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        size += n as u64;
        hasher.update(&buf[..n]);
    }
    Ok(Closed {
        size_bytes: size,
        sha256: hasher
            .finalize()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect(),
    })
}
