//! Playing a recording back: an index of its chunks (from the summary's chunk indexes when the
//! file was closed; from one full scan, kept in memory, when it was recovered without a
//! summary), and a [`Player`] that seeks by binary search over that index, decodes only the
//! chunk it lands in, and then hands out the file's hub messages (`/tubedock/<type>`) in log
//! time order, one chunk at a time. No clock here: the replay server paces it.
//!
//! Memory is bounded by the chunk limit ([`ReadLimits::max_chunk_bytes`]), whatever the file
//! says (issue 21, finding 10): one chunk is held at a time, decompressed once, with 24 bytes
//! per hub message saying where its JSON lies; a message is decoded only when it is handed
//! out, and one over [`ReadLimits::max_message_bytes`] is skipped. Before, every message of a
//! chunk was copied out and decoded at once, and a 2 KB chunk of a million tiny messages took
//! `tubedock replay` past 1 GB.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde_json::Value;

use super::read::{
    ChannelInfo, ChunkRef, Damage, ReadLimits, decompress_chunk, scan_file, walk_records,
};

/// Why a file cannot be replayed at all.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {damage}")]
    Damaged { path: PathBuf, damage: Damage },
    #[error("{path}: no complete chunk to replay")]
    Empty { path: PathBuf },
}

/// Where a file's messages are.
#[derive(Debug, Clone)]
pub struct FileIndex {
    pub path: PathBuf,
    pub chunks: Vec<ChunkRef>,
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// `true`: from the summary; `false`: from a full scan (a file without a summary).
    pub from_summary: bool,
    pub start_ns: u64,
    pub end_ns: u64,
    /// The `tubedock` metadata record, when it was read.
    pub metadata: BTreeMap<String, String>,
    /// What could not be read (replay goes on with what could).
    pub warning: Option<String>,
}

const FOOTER_RECORD: u64 = 1 + 8 + 20;

/// Reads the index of `path`: the summary if the file has one, else a full scan.
pub fn index_file(path: &Path, limits: ReadLimits) -> Result<FileIndex, ReplayError> {
    let io = |source| ReplayError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let metadata = head_metadata(&mut file, limits).map_err(io)?;
    if let Some(index) = summary_index(&mut file, len, limits).map_err(io)? {
        let (start_ns, end_ns) = span(&index.0);
        if !index.0.is_empty() {
            return Ok(FileIndex {
                path: path.to_path_buf(),
                chunks: index.0,
                channels: index.1,
                from_summary: true,
                start_ns,
                end_ns,
                metadata,
                warning: None,
            });
        }
    }
    // No (usable) summary: one scan of the whole file, kept.
    let report = scan_file(path, limits, &mut |_| {}).map_err(io)?;
    if let Some(Damage::NotMcap { .. }) = &report.damage {
        return Err(ReplayError::Damaged {
            path: path.to_path_buf(),
            damage: report.damage.clone().unwrap_or(Damage::NotMcap {
                reason: String::new(),
            }),
        });
    }
    if report.chunk_refs.is_empty() {
        return Err(match report.damage {
            Some(damage) => ReplayError::Damaged {
                path: path.to_path_buf(),
                damage,
            },
            None => ReplayError::Empty {
                path: path.to_path_buf(),
            },
        });
    }
    let (start_ns, end_ns) = span(&report.chunk_refs);
    let warning = match &report.damage {
        Some(d) => Some(format!(
            "replaying the {} complete chunks before the damage: {d}",
            report.chunks
        )),
        None if !report.complete => Some("the file has no summary (recovered)".into()),
        None => None,
    };
    Ok(FileIndex {
        path: path.to_path_buf(),
        chunks: report.chunk_refs,
        channels: report.channels,
        from_summary: false,
        start_ns,
        end_ns,
        metadata: report
            .metadata
            .into_iter()
            .find(|(n, _)| n == "tubedock")
            .map(|(_, m)| m)
            .unwrap_or(metadata),
        warning,
    })
}

fn span(chunks: &[ChunkRef]) -> (u64, u64) {
    let start = chunks.iter().map(|c| c.start_ns).min().unwrap_or(0);
    let end = chunks.iter().map(|c| c.end_ns).max().unwrap_or(0);
    (start, end)
}

/// The `tubedock` metadata record, read from the records before the first chunk.
fn head_metadata(file: &mut File, limits: ReadLimits) -> std::io::Result<BTreeMap<String, String>> {
    file.seek(SeekFrom::Start(0))?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(limits.max_record_bytes.min(1 << 20)),
    );
    let mut buf = vec![0u8; 4096];
    // A few KiB hold the header and the metadata.
    for _ in 0..64 {
        match reader.next_event() {
            Some(Ok(LinearReadEvent::ReadRequest(n))) => {
                let n = n.min(buf.len());
                let got = file.read(&mut buf[..n])?;
                reader.insert(got).copy_from_slice(&buf[..got]);
                reader.notify_read(got);
                if got == 0 {
                    break;
                }
            }
            Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                if opcode == op::CHUNK {
                    break;
                }
                if let Ok(Record::Metadata(m)) = mcap::parse_record(opcode, data)
                    && m.name == "tubedock"
                {
                    return Ok(m.metadata);
                }
            }
            _ => break,
        }
    }
    Ok(BTreeMap::new())
}

type SummaryIndex = (Vec<ChunkRef>, BTreeMap<u16, ChannelInfo>);

/// Chunk indexes and channels from the summary section, or `None` when there is none (or it
/// does not read cleanly: the caller then scans).
fn summary_index(
    file: &mut File,
    len: u64,
    limits: ReadLimits,
) -> std::io::Result<Option<SummaryIndex>> {
    let magic = mcap::MAGIC.len() as u64;
    if len < magic * 2 + FOOTER_RECORD {
        return Ok(None);
    }
    let footer_at = len - magic - FOOTER_RECORD;
    file.seek(SeekFrom::Start(footer_at))?;
    let mut tail = vec![0u8; (FOOTER_RECORD + magic) as usize];
    file.read_exact(&mut tail)?;
    if tail[0] != op::FOOTER || &tail[FOOTER_RECORD as usize..] != mcap::MAGIC {
        return Ok(None);
    }
    let summary_start = u64::from_le_bytes(tail[9..17].try_into().unwrap_or([0; 8]));
    if summary_start == 0 || summary_start >= footer_at {
        return Ok(None);
    }
    let summary_len = footer_at - summary_start;
    if summary_len > limits.max_record_bytes as u64 {
        return Ok(None);
    }
    file.seek(SeekFrom::Start(summary_start))?;
    let mut section = vec![0u8; summary_len as usize];
    file.read_exact(&mut section)?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_record_length_limit(limits.max_record_bytes),
    );
    reader.insert(section.len()).copy_from_slice(&section);
    reader.notify_read(section.len());
    let mut schemas = BTreeMap::new();
    let mut channels = BTreeMap::new();
    let mut chunks = Vec::new();
    let mut at_eof = false;
    loop {
        match reader.next_event() {
            None => break,
            Some(Ok(LinearReadEvent::ReadRequest(_))) if !at_eof => {
                reader.notify_read(0);
                at_eof = true;
            }
            Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                match mcap::parse_record(opcode, data) {
                    Ok(Record::Schema { header, .. }) => {
                        schemas.insert(header.id, header.name);
                    }
                    Ok(Record::Channel(c)) => {
                        let schema_name = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        channels.insert(
                            c.id,
                            ChannelInfo {
                                id: c.id,
                                topic: c.topic,
                                message_encoding: c.message_encoding,
                                schema_name,
                            },
                        );
                    }
                    Ok(Record::ChunkIndex(ci)) => {
                        if ci.chunk_start_offset >= len
                            || ci.chunk_length > limits.max_record_bytes as u64
                        {
                            return Ok(None);
                        }
                        chunks.push(ChunkRef {
                            offset: ci.chunk_start_offset,
                            length: ci.chunk_length,
                            start_ns: ci.message_start_time,
                            end_ns: ci.message_end_time,
                        });
                    }
                    Ok(_) => {}
                    Err(_) => return Ok(None),
                }
            }
            _ => return Ok(None),
        }
    }
    chunks.sort_by_key(|c| c.offset);
    Ok(Some((chunks, channels)))
}

/// One replayed hub message.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayMessage {
    /// Log time, ns since the epoch.
    pub t_ns: u64,
    pub value: Arc<Value>,
}

/// The chunk being played: its decompressed records, and where each hub message's JSON lies
/// in them, in log time order. 24 bytes per message beside the chunk itself; a message is
/// decoded only when it is handed out.
struct LoadedChunk {
    records: Vec<u8>,
    /// (log time, start, end) of each hub message's JSON in `records`.
    messages: Vec<(u64, usize, usize)>,
    /// The next message to hand out.
    next: usize,
}

impl LoadedChunk {
    fn value(&self, k: usize) -> Option<ReplayMessage> {
        let (t_ns, start, end) = *self.messages.get(k)?;
        let value = serde_json::from_slice::<Value>(self.records.get(start..end)?).ok()?;
        Some(ReplayMessage {
            t_ns,
            value: Arc::new(value),
        })
    }

    fn is_joint_state(&self, k: usize) -> bool {
        let (_, start, end) = self.messages[k];
        let text = &self.records[start..end];
        text.windows(13).any(|w| w == b"\"joint_state\"")
    }
}

/// Hands out a file's hub messages from any point.
pub struct Player {
    index: Arc<FileIndex>,
    file: File,
    limits: ReadLimits,
    channels: BTreeMap<u16, ChannelInfo>,
    /// Next chunk to load.
    next_chunk: usize,
    chunk: Option<LoadedChunk>,
    /// A chunk that could not be decoded (replay stops there).
    pub damage: Option<Damage>,
}

impl Player {
    pub fn open(index: Arc<FileIndex>, limits: ReadLimits) -> Result<Player, ReplayError> {
        let file = File::open(&index.path).map_err(|source| ReplayError::Io {
            path: index.path.clone(),
            source,
        })?;
        Ok(Player {
            channels: index.channels.clone(),
            index,
            file,
            limits,
            next_chunk: 0,
            chunk: None,
            damage: None,
        })
    }

    pub fn index(&self) -> &FileIndex {
        &self.index
    }

    /// Reads and decompresses chunk `i` and indexes its hub messages by log time. Holds at
    /// most the chunk limit for the chunk plus 24 bytes per message; messages over
    /// [`ReadLimits::max_message_bytes`] and messages that are not JSON are left out.
    fn load(&mut self, i: usize) -> Result<LoadedChunk, Damage> {
        let c = self.index.chunks[i];
        let io = |e: std::io::Error| Damage::Truncated {
            offset: c.offset,
            reason: format!("cannot read the chunk: {e}"),
        };
        if c.length < 9 || c.length > self.limits.max_chunk_bytes as u64 + 9 + 4096 {
            return Err(Damage::TooLarge {
                offset: c.offset,
                opcode: op::CHUNK,
                len: c.length,
                limit: self.limits.max_chunk_bytes,
            });
        }
        self.file.seek(SeekFrom::Start(c.offset)).map_err(io)?;
        let mut record = Vec::new();
        (&mut self.file)
            .take(c.length)
            .read_to_end(&mut record)
            .map_err(io)?;
        if record.len() as u64 != c.length {
            return Err(Damage::Truncated {
                offset: c.offset,
                reason: format!(
                    "the index says the chunk is {} bytes, the file holds {}",
                    c.length,
                    record.len()
                ),
            });
        }
        if record[0] != op::CHUNK {
            return Err(Damage::Corrupt {
                offset: c.offset,
                reason: "the index does not point at a chunk".into(),
            });
        }
        let records = decompress_chunk(&record[9..], c.offset, self.limits)?.into_owned();
        drop(record);
        let mut messages = Vec::new();
        let limits = self.limits;
        let channels = &mut self.channels;
        walk_records(&records, c.offset, &mut |opcode, body_at, body| {
            match mcap::parse_record(opcode, body) {
                Ok(Record::Channel(ch)) => {
                    channels.entry(ch.id).or_insert(ChannelInfo {
                        id: ch.id,
                        topic: ch.topic,
                        message_encoding: ch.message_encoding,
                        schema_name: String::new(),
                    });
                }
                Ok(Record::Message { header, data }) => {
                    let hub = channels
                        .get(&header.channel_id)
                        .is_some_and(|ch| ch.topic.starts_with("/tubedock/"));
                    let start = body_at + body.len() - data.len();
                    if hub
                        && data.len() <= limits.max_message_bytes
                        && serde_json::from_slice::<serde::de::IgnoredAny>(&data).is_ok()
                    {
                        messages.push((header.log_time, start, body_at + body.len()));
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    return Err(Damage::Corrupt {
                        offset: c.offset,
                        reason: format!("a record in the chunk: {e}"),
                    });
                }
            }
            Ok(())
        })?;
        messages.sort_by_key(|m| m.0);
        Ok(LoadedChunk {
            records,
            messages,
            next: 0,
        })
    }

    /// Makes sure a chunk with a message left is loaded; `false` at the end (or at damage).
    fn refill(&mut self) -> bool {
        loop {
            if let Some(chunk) = &self.chunk
                && chunk.next < chunk.messages.len()
            {
                return true;
            }
            self.chunk = None;
            if self.damage.is_some() || self.next_chunk >= self.index.chunks.len() {
                return false;
            }
            let i = self.next_chunk;
            self.next_chunk += 1;
            match self.load(i) {
                Ok(chunk) => self.chunk = Some(chunk),
                Err(d) => {
                    self.damage = Some(d);
                    return false;
                }
            }
        }
    }

    /// Positions at the first message at or after `t_ns`, decoding only the chunk it lies in
    /// (binary search over the index). Returns the last `joint_state` before `t_ns` (from that
    /// chunk, or up to eight chunks back), if any, so a viewer can be put where the arm was.
    pub fn seek(&mut self, t_ns: u64) -> Option<Arc<Value>> {
        let chunks = &self.index.chunks;
        // Chunks are in file order, which is log time order for tubedock's files.
        let i = chunks.partition_point(|c| c.end_ns < t_ns);
        self.chunk = None;
        self.next_chunk = i;
        self.damage = None;
        let mut last_joints = None;
        while self.refill() {
            let Some(chunk) = self.chunk.as_mut() else {
                break;
            };
            while chunk.next < chunk.messages.len() && chunk.messages[chunk.next].0 < t_ns {
                if chunk.is_joint_state(chunk.next)
                    && let Some(m) = chunk.value(chunk.next)
                    && m.value["type"] == "joint_state"
                {
                    last_joints = Some(m.value);
                }
                chunk.next += 1;
            }
            if chunk.next < chunk.messages.len() {
                break;
            }
        }
        // None in the chunk before the target: look back a few chunks (the arm may have
        // been still for a while).
        let mut back = i;
        while last_joints.is_none() && back > 0 && i - back < 8 {
            back -= 1;
            match self.load(back) {
                Ok(chunk) => {
                    last_joints = (0..chunk.messages.len())
                        .rev()
                        .filter(|&k| chunk.messages[k].0 < t_ns && chunk.is_joint_state(k))
                        .filter_map(|k| chunk.value(k))
                        .find(|m| m.value["type"] == "joint_state")
                        .map(|m| m.value);
                }
                Err(_) => break,
            }
        }
        last_joints
    }

    /// The time of the next message, loading chunks as needed; `None` at the end.
    pub fn peek_time(&mut self) -> Option<u64> {
        if !self.refill() {
            return None;
        }
        let chunk = self.chunk.as_ref()?;
        chunk.messages.get(chunk.next).map(|m| m.0)
    }

    /// The next message.
    pub fn next_message(&mut self) -> Option<ReplayMessage> {
        loop {
            if !self.refill() {
                return None;
            }
            let chunk = self.chunk.as_mut()?;
            let k = chunk.next;
            chunk.next += 1;
            if let Some(m) = chunk.value(k) {
                return Some(m);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::schemas::hub_channel;
    use crate::record::writer::{McapFile, RunInfo};
    use rand::{RngExt, SeedableRng};

    /// 2,000 joint states 20 ms apart, with a 30 s pause after the 1,000th (the arm still),
    /// an estop in the pause, chunks of about 16 KiB.
    fn long_file(dir: &Path) -> (PathBuf, Vec<(u64, Value)>) {
        let path = dir.join("long.mcap");
        let info = RunInfo::simulated("builtin:mockup");
        let mut f = McapFile::create(&path, &info, 1, 0).unwrap();
        let mut all = Vec::new();
        let mut t_ns = 1_000_000_000_000u64;
        for i in 0..2000u64 {
            t_ns += if i == 1000 {
                30_000_000_000
            } else {
                20_000_000
            };
            let v = crate::protocol::Event::JointState(crate::protocol::JointState {
                t_s: i as f64,
                joints_rad: vec![i as f64, 0.0, 0.0, 0.0, 0.0, 0.0],
                moving: true,
            })
            .value();
            f.write(&hub_channel("joint_state"), t_ns, v.to_string().as_bytes())
                .unwrap();
            all.push((t_ns, v));
            if i == 1000 {
                let e = crate::protocol::Event::Estop(crate::protocol::Estop {
                    latched: true,
                    by: "x".into(),
                })
                .value();
                let te = t_ns - 10_000_000_000;
                f.write(&hub_channel("estop"), te, e.to_string().as_bytes())
                    .unwrap();
                all.push((te, e));
            }
            if f.pending_bytes() > 16 << 10 {
                f.flush_chunk().unwrap();
            }
        }
        f.finish().unwrap();
        all.sort_by_key(|(t, _)| *t);
        (path, all)
    }

    #[test]
    fn seeks_land_where_a_linear_search_does() {
        let dir = tempfile::tempdir().unwrap();
        let (path, all) = long_file(dir.path());
        let index = Arc::new(index_file(&path, ReadLimits::default()).unwrap());
        assert!(index.from_summary && index.chunks.len() > 10);
        let mut player = Player::open(index.clone(), ReadLimits::default()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut in_pause = 0;
        for _ in 0..300 {
            let target = rng.random_range(index.start_ns..=index.end_ns + 1);
            let before = player.seek(target);
            let expected = all.iter().find(|(t, _)| *t >= target);
            let got = player.next_message();
            assert_eq!(
                got.as_ref().map(|m| (m.t_ns, (*m.value).clone())),
                expected.cloned(),
                "target {target}"
            );
            let last_joints = all
                .iter()
                .rev()
                .find(|(t, v)| *t < target && v["type"] == "joint_state");
            assert_eq!(
                before.map(|v| (*v).clone()),
                last_joints.map(|(_, v)| v.clone())
            );
            if last_joints.is_some_and(|(t, _)| target - t > 1_000_000_000) {
                in_pause += 1;
            }
        }
        assert!(
            in_pause > 0,
            "some targets fell in the pause (the look-back case)"
        );
    }

    #[test]
    fn a_file_without_its_summary_is_indexed_by_one_scan_to_the_same_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let (path, _) = long_file(dir.path());
        let with = index_file(&path, ReadLimits::default()).unwrap();
        let last = with.chunks.last().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..(last.offset + last.length) as usize + 5]).unwrap();
        let without = index_file(&cut, ReadLimits::default()).unwrap();
        assert!(!without.from_summary);
        assert_eq!(without.chunks, with.chunks);
        assert_eq!(
            (without.start_ns, without.end_ns),
            (with.start_ns, with.end_ns)
        );
        assert!(without.warning.unwrap().contains("truncated"));
        assert_eq!(without.metadata["scenario"], "builtin:mockup");
    }
}
