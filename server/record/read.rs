//! Reading recordings: a sans-I/O scanner fed bytes in any pieces (one at a time is fine),
//! built on `mcap::sans_io::LinearReader`, that checks everything it reads and stops cleanly at
//! the first damage, saying what and where.
//!
//! Every length in the file is checked against [`ReadLimits`] before anything is allocated
//! for it: a record ([`ReadLimits::max_record_bytes`]), a chunk's compressed data and its
//! declared uncompressed size ([`ReadLimits::max_chunk_bytes`], the chunk limit: the largest
//! chunk the recorder writes). A chunk is decompressed once into one buffer of its declared
//! size and its records are visited in place, never copied, so reading a chunk holds at most
//! its compressed and its decompressed bytes (issue 21, finding 10: a 2 KB file whose chunk
//! inflated to hundreds of thousands of tiny records once took `tubedock replay` past 1 GB).
//! A chunk's records are handed out only once the whole chunk has been
//! decompressed, its CRC checked and its records' framing checked, so a file cut off mid-chunk (a server killed with SIGKILL)
//! yields exactly its complete chunks. The scan never panics on input: a non-MCAP file, a
//! truncated one, a bad CRC, an unknown compression or an oversized record each end it with a
//! [`Damage`] naming the problem and the byte offset.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Bounds on what one scan may allocate.
#[derive(Debug, Clone, Copy)]
pub struct ReadLimits {
    /// Largest record outside chunks accepted, bytes.
    pub max_record_bytes: usize,
    /// Largest chunk accepted, compressed or decompressed, bytes; replay also bounds what one
    /// chunk's messages may take once decoded by it (`player`).
    pub max_chunk_bytes: usize,
    /// Largest single message replay decodes (JSON), bytes; a larger one is skipped.
    pub max_message_bytes: usize,
}

/// The chunk limit: the recorder's largest chunk (`record_chunk_bytes` is at most 32 MiB; a
/// chunk ends after the message that reaches it) plus one message of [`MAX_MESSAGE_BYTES`].
pub const MAX_CHUNK_BYTES: usize = (32 << 20) + MAX_MESSAGE_BYTES;
/// The largest hub message replayed (a 640×480 camera frame is about 240 KB as base64).
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

impl Default for ReadLimits {
    /// Records 64 MiB; chunks [`MAX_CHUNK_BYTES`] (36 MiB; a default tubedock chunk is
    /// 256 KiB); messages [`MAX_MESSAGE_BYTES`].
    fn default() -> Self {
        ReadLimits {
            max_record_bytes: 64 << 20,
            max_chunk_bytes: MAX_CHUNK_BYTES,
            max_message_bytes: MAX_MESSAGE_BYTES,
        }
    }
}

/// Where and why a scan stopped before the end of a well-formed file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Damage {
    #[error("not an MCAP file: {reason}")]
    NotMcap { reason: String },
    #[error("truncated at byte {offset}: {reason}")]
    Truncated { offset: u64, reason: String },
    #[error("corrupt at byte {offset}: {reason}")]
    Corrupt { offset: u64, reason: String },
    #[error(
        "record at byte {offset} (opcode {opcode:#04x}) declares {len} bytes, over the limit of {limit} bytes"
    )]
    TooLarge {
        offset: u64,
        opcode: u8,
        len: u64,
        limit: usize,
    },
}

/// A schema as read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    pub id: u16,
    pub name: String,
    pub encoding: String,
}

/// A channel as read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    /// The schema's name, empty for a schemaless channel.
    pub schema_name: String,
}

/// One message, handed to the scan's visitor.
#[derive(Debug)]
pub struct ScannedMessage<'a> {
    pub channel: &'a ChannelInfo,
    pub sequence: u32,
    /// Nanoseconds since the Unix epoch.
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: &'a [u8],
    /// Index (from 0) of the chunk it came from; `None` for a message outside chunks.
    pub chunk: Option<u64>,
}

/// Where a complete chunk lies in the file and the log times it spans (ns since the epoch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkRef {
    /// Offset of the chunk record's opcode.
    pub offset: u64,
    /// The whole record: opcode, length and body.
    pub length: u64,
    pub start_ns: u64,
    pub end_ns: u64,
}

/// What a scan found. Everything counts only records before the damage, if any.
#[derive(Debug, Clone, Default)]
pub struct ScanReport {
    pub profile: Option<String>,
    pub library: Option<String>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    pub channels: BTreeMap<u16, ChannelInfo>,
    pub messages: u64,
    pub messages_per_topic: BTreeMap<String, u64>,
    /// Complete chunks read (CRC checked).
    pub chunks: u64,
    /// Where each complete chunk is, in file order (an index for seeking).
    pub chunk_refs: Vec<ChunkRef>,
    /// Log times of the first and last message read (ns since epoch), `None` without messages.
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// Metadata records: name and key/value pairs.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Attachment names.
    pub attachments: Vec<String>,
    /// The data-end record was read (a summary section may follow).
    pub has_data_end: bool,
    /// The footer and the closing magic were read: the file is whole.
    pub complete: bool,
    /// Bytes from the start of the file through the last record read whole.
    pub readable_bytes: u64,
    /// Bytes fed to the scanner.
    pub total_bytes: u64,
    pub damage: Option<Damage>,
}

impl ScanReport {
    /// The schema names, sorted and deduplicated.
    pub fn schema_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self.schemas.values().map(|s| s.name.clone()).collect();
        names.sort();
        names.dedup();
        names
    }

    /// `Ok` when the file was read to its end without damage, else the damage.
    pub fn ensure_complete(&self) -> Result<(), Damage> {
        match &self.damage {
            Some(d) => Err(d.clone()),
            None if self.complete => Ok(()),
            None => Err(Damage::Truncated {
                offset: self.total_bytes,
                reason: "the file ends before its footer".into(),
            }),
        }
    }
}

/// The scanner: feed it bytes, then [`Scanner::finish`].
pub struct Scanner {
    reader: LinearReader,
    limits: ReadLimits,
    report: ScanReport,
    /// Bytes handed to `reader` so far.
    fed: u64,
    /// Set once the reader yielded its last record (after the closing magic) or stopped.
    done: bool,
}

impl Scanner {
    pub fn new(limits: ReadLimits) -> Scanner {
        let options = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(limits.max_record_bytes);
        Scanner {
            reader: LinearReader::new_with_options(options),
            limits,
            report: ScanReport {
                // The magic counts as read once the first record is.
                readable_bytes: 0,
                ..ScanReport::default()
            },
            fed: 0,
            done: false,
        }
    }

    /// Whether the scan has stopped (end of file reached, or damage found); later bytes are
    /// ignored.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Feeds the next bytes of the file and reads every record they complete, calling `visit`
    /// for each message. Returns `false` once the scan has stopped.
    pub fn feed(&mut self, bytes: &[u8], visit: &mut dyn FnMut(&ScannedMessage<'_>)) -> bool {
        self.report.total_bytes += bytes.len() as u64;
        if self.done {
            return false;
        }
        if !bytes.is_empty() {
            self.reader.insert(bytes.len()).copy_from_slice(bytes);
            self.reader.notify_read(bytes.len());
            self.fed += bytes.len() as u64;
        }
        self.drain(visit);
        !self.done
    }

    /// Ends the input and returns what was found; a file that stops inside a record is
    /// reported truncated.
    pub fn finish(mut self, visit: &mut dyn FnMut(&ScannedMessage<'_>)) -> ScanReport {
        if !self.done {
            self.reader.notify_read(0);
            self.drain(visit);
        }
        if !self.done && self.report.damage.is_none() {
            self.done = true;
        }
        self.report
    }

    fn drain(&mut self, visit: &mut dyn FnMut(&ScannedMessage<'_>)) {
        while !self.done {
            let Some(event) = self.reader.next_event() else {
                self.done = true;
                if self.report.has_data_end || self.report.readable_bytes > 0 {
                    self.report.complete = true;
                    // The closing magic.
                    self.report.readable_bytes += mcap::MAGIC.len() as u64;
                }
                return;
            };
            let (opcode, data) = match event {
                Ok(LinearReadEvent::ReadRequest(_)) => return,
                Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
                Err(e) => {
                    let damage = classify(e, &self.report, self.fed, self.limits);
                    self.report.damage = Some(damage);
                    self.done = true;
                    return;
                }
            };
            let offset = if self.report.readable_bytes == 0 {
                mcap::MAGIC.len() as u64
            } else {
                self.report.readable_bytes
            };
            // Copy out: the record borrows the reader, and a chunk's records need their own.
            let record_len = data.len() as u64;
            let outcome =
                handle_top_record(&mut self.report, opcode, data, offset, self.limits, visit);
            match outcome {
                Ok(()) => self.report.readable_bytes = offset + 9 + record_len,
                Err(damage) => {
                    self.report.damage = Some(damage);
                    self.done = true;
                    return;
                }
            }
        }
    }
}

/// Turns a reader error into a [`Damage`] with the offset of the record that failed.
fn classify(e: mcap::McapError, report: &ScanReport, fed: u64, limits: ReadLimits) -> Damage {
    use mcap::McapError as E;
    let offset = report.readable_bytes.max(if fed >= 8 { 8 } else { 0 });
    if report.readable_bytes == 0 {
        match e {
            E::BadMagic => {
                return Damage::NotMcap {
                    reason: "it does not start with the MCAP magic bytes".into(),
                };
            }
            E::UnexpectedEof if fed < 8 => {
                return Damage::NotMcap {
                    reason: format!("it is {fed} bytes long, shorter than the MCAP magic"),
                };
            }
            _ => {}
        }
    }
    match e {
        E::UnexpectedEof if fed <= offset => Damage::Truncated {
            offset,
            reason: "the file ends after its last whole record, without a summary or footer (it was never closed)"
                .into(),
        },
        E::UnexpectedEof => Damage::Truncated {
            offset,
            reason: format!(
                "the file ends inside a record ({} bytes after the last whole record)",
                fed.saturating_sub(offset)
            ),
        },
        E::RecordTooLarge { opcode, len } if opcode == op::CHUNK && len == u64::MAX => {
            Damage::Truncated {
                offset,
                reason: "an unfinished chunk (its length was never written: the writer stopped mid-chunk)"
                    .into(),
            }
        }
        E::RecordTooLarge { opcode, len } => Damage::TooLarge {
            offset,
            opcode,
            len,
            limit: limits.max_record_bytes,
        },
        E::BadMagic => Damage::Corrupt {
            offset,
            reason: "the closing magic bytes are wrong".into(),
        },
        other => Damage::Corrupt {
            offset,
            reason: other.to_string(),
        },
    }
}

fn corrupt(offset: u64, reason: impl Into<String>) -> Damage {
    Damage::Corrupt {
        offset,
        reason: reason.into(),
    }
}

/// Handles one record outside chunks; a chunk is opened, checked and its records handled.
fn handle_top_record(
    report: &mut ScanReport,
    opcode: u8,
    data: &[u8],
    offset: u64,
    limits: ReadLimits,
    visit: &mut dyn FnMut(&ScannedMessage<'_>),
) -> Result<(), Damage> {
    if opcode != op::CHUNK {
        return handle_record(report, opcode, data, offset, None, visit);
    }
    let record = mcap::parse_record(opcode, data)
        .map_err(|e| corrupt(offset, format!("chunk header: {e}")))?;
    let Record::Chunk { header, .. } = record else {
        return Err(corrupt(offset, "chunk record did not parse as a chunk"));
    };
    let chunk_index = report.chunks;
    for_each_chunk_record(data, offset, limits, &mut |opcode, record| {
        handle_record(report, opcode, record, offset, Some(chunk_index), visit)
    })?;
    report.chunks += 1;
    report.chunk_refs.push(ChunkRef {
        offset,
        length: 9 + data.len() as u64,
        start_ns: header.message_start_time,
        end_ns: header.message_end_time,
    });
    Ok(())
}

/// The records inside one chunk, given the chunk record's body (`data`, after opcode and
/// length) found at `offset`, copied out (for tests and small chunks; readers use
/// [`for_each_chunk_record`], which copies nothing).
pub fn chunk_records(
    data: &[u8],
    offset: u64,
    limits: ReadLimits,
) -> Result<Vec<(u8, Vec<u8>)>, Damage> {
    let mut records = Vec::new();
    for_each_chunk_record(data, offset, limits, &mut |opcode, record| {
        records.push((opcode, record.to_vec()));
        Ok(())
    })?;
    Ok(records)
}

/// A visitor of a chunk's records: `(opcode, body)`.
pub type RecordVisitor<'a> = dyn FnMut(u8, &[u8]) -> Result<(), Damage> + 'a;
/// A visitor of a chunk's records with where each body starts: `(opcode, body_start, body)`.
pub type PlacedRecordVisitor<'a> = dyn FnMut(u8, usize, &[u8]) -> Result<(), Damage> + 'a;

/// Calls `f(opcode, body)` for each record inside one chunk, given the chunk record's body
/// (`data`, after opcode and length) found at `offset` (see [`decompress_chunk`]); the bodies
/// are borrowed from the one decompressed buffer. Stops at the first error `f` returns.
pub fn for_each_chunk_record(
    data: &[u8],
    offset: u64,
    limits: ReadLimits,
    f: &mut RecordVisitor<'_>,
) -> Result<(), Damage> {
    let records = decompress_chunk(data, offset, limits)?;
    walk_records(&records, offset, &mut |opcode, _, body| f(opcode, body))
}

/// The records of one chunk, given the chunk record's body (`data`, after opcode and length)
/// found at `offset`: decompressed once into a buffer of the declared size (at most
/// [`ReadLimits::max_chunk_bytes`]; the compressed data is held to the same bound), its CRC
/// checked and its records' framing checked (a chunk whose last record is cut is refused
/// before any record is used). Walk them with [`walk_records`].
pub fn decompress_chunk(
    data: &[u8],
    offset: u64,
    limits: ReadLimits,
) -> Result<std::borrow::Cow<'_, [u8]>, Damage> {
    let record = mcap::parse_record(op::CHUNK, data)
        .map_err(|e| corrupt(offset, format!("chunk header: {e}")))?;
    let Record::Chunk {
        header,
        data: compressed,
    } = record
    else {
        return Err(corrupt(offset, "chunk record did not parse as a chunk"));
    };
    let too_large = |len: u64| Damage::TooLarge {
        offset,
        opcode: op::CHUNK,
        len,
        limit: limits.max_chunk_bytes,
    };
    if header.uncompressed_size > limits.max_chunk_bytes as u64 {
        return Err(too_large(header.uncompressed_size));
    }
    if compressed.len() > limits.max_chunk_bytes {
        return Err(too_large(compressed.len() as u64));
    }
    let records: std::borrow::Cow<'_, [u8]> = match header.compression.as_str() {
        "" => compressed,
        "zstd" => std::borrow::Cow::Owned(
            zstd::bulk::decompress(&compressed, header.uncompressed_size as usize)
                .map_err(|e| corrupt(offset, format!("chunk: zstd: {e}")))?,
        ),
        other => {
            return Err(corrupt(
                offset,
                format!(
                    "chunk compression {other:?} is not supported (tubedock reads zstd and uncompressed chunks)"
                ),
            ));
        }
    };
    if records.len() as u64 != header.uncompressed_size {
        return Err(corrupt(
            offset,
            format!(
                "chunk: it decompresses to {} bytes, not the {} its header declares",
                records.len(),
                header.uncompressed_size
            ),
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&records) != header.uncompressed_crc {
        return Err(corrupt(
            offset,
            format!(
                "chunk: the CRC of its records is {:#010x}, not the {:#010x} its header declares",
                crc32fast::hash(&records),
                header.uncompressed_crc
            ),
        ));
    }
    walk_records(&records, offset, &mut |_, _, _| Ok(()))?;
    Ok(records)
}

/// Calls `f(opcode, body_start, body)` for each record in a chunk's decompressed `records`
/// (from [`decompress_chunk`]; `offset` is the chunk's, for errors), `body_start` being where
/// the body begins in `records`. Stops at the first error.
pub fn walk_records(
    records: &[u8],
    offset: u64,
    f: &mut PlacedRecordVisitor<'_>,
) -> Result<(), Damage> {
    let mut at = 0usize;
    while at < records.len() {
        if records.len() - at < 9 {
            return Err(corrupt(offset, "chunk ended in the middle of a record"));
        }
        let opcode = records[at];
        let len = u64::from_le_bytes(records[at + 1..at + 9].try_into().unwrap_or([0; 8]));
        let body_at = at + 9;
        if len > (records.len() - body_at) as u64 {
            return Err(corrupt(offset, "chunk ended in the middle of a record"));
        }
        let end = body_at + len as usize;
        f(opcode, body_at, &records[body_at..end])?;
        at = end;
    }
    Ok(())
}

/// Handles a record that is not a chunk (from the file or from inside a chunk).
fn handle_record(
    report: &mut ScanReport,
    opcode: u8,
    data: &[u8],
    offset: u64,
    chunk: Option<u64>,
    visit: &mut dyn FnMut(&ScannedMessage<'_>),
) -> Result<(), Damage> {
    let record = mcap::parse_record(opcode, data)
        .map_err(|e| corrupt(offset, format!("record with opcode {opcode:#04x}: {e}")))?;
    match record {
        Record::Header(h) => {
            report.profile = Some(h.profile);
            report.library = Some(h.library);
        }
        Record::Schema { header, .. } => {
            if header.id == 0 {
                return Err(corrupt(offset, "a schema with id 0"));
            }
            report.schemas.insert(
                header.id,
                SchemaInfo {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                },
            );
        }
        Record::Channel(c) => {
            let schema_name = if c.schema_id == 0 {
                String::new()
            } else {
                match report.schemas.get(&c.schema_id) {
                    Some(s) => s.name.clone(),
                    None => {
                        return Err(corrupt(
                            offset,
                            format!(
                                "channel {} ({}) names unknown schema {}",
                                c.id, c.topic, c.schema_id
                            ),
                        ));
                    }
                }
            };
            report.channels.insert(
                c.id,
                ChannelInfo {
                    id: c.id,
                    topic: c.topic,
                    message_encoding: c.message_encoding,
                    schema_name,
                },
            );
        }
        Record::Message { header, data } => {
            let Some(channel) = report.channels.get(&header.channel_id) else {
                return Err(corrupt(
                    offset,
                    format!("a message on unknown channel {}", header.channel_id),
                ));
            };
            visit(&ScannedMessage {
                channel,
                sequence: header.sequence,
                log_time_ns: header.log_time,
                publish_time_ns: header.publish_time,
                data: &data[..],
                chunk,
            });
            let topic = channel.topic.clone();
            *report.messages_per_topic.entry(topic).or_default() += 1;
            report.messages += 1;
            report.first_ns = Some(
                report
                    .first_ns
                    .map_or(header.log_time, |t| t.min(header.log_time)),
            );
            report.last_ns = Some(
                report
                    .last_ns
                    .map_or(header.log_time, |t| t.max(header.log_time)),
            );
        }
        Record::Metadata(m) => report.metadata.push((m.name, m.metadata)),
        Record::Attachment { header, .. } => report.attachments.push(header.name),
        Record::DataEnd(_) => report.has_data_end = true,
        // Indexes, statistics, summary offsets, the footer, and private records: nothing to
        // check here beyond that they parsed.
        _ => {}
    }
    Ok(())
}

/// Scans a file from disk in 64 KiB reads; `Err` only when the file cannot be read at all.
pub fn scan_file(
    path: &Path,
    limits: ReadLimits,
    visit: &mut dyn FnMut(&ScannedMessage<'_>),
) -> std::io::Result<ScanReport> {
    let mut file = std::fs::File::open(path)?;
    let mut scanner = Scanner::new(limits);
    let mut buf = vec![0u8; 64 << 10];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        if !scanner.feed(&buf[..n], visit) {
            // Count the rest of the file without reading it into the scanner.
            let rest = file.metadata()?.len();
            let mut report = scanner.finish(visit);
            report.total_bytes = rest;
            return Ok(report);
        }
    }
    Ok(scanner.finish(visit))
}

/// Scans bytes already in memory.
pub fn scan_bytes(
    bytes: &[u8],
    limits: ReadLimits,
    visit: &mut dyn FnMut(&ScannedMessage<'_>),
) -> ScanReport {
    let mut scanner = Scanner::new(limits);
    scanner.feed(bytes, visit);
    let mut report = scanner.finish(visit);
    report.total_bytes = bytes.len() as u64;
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::schemas::hub_channel;
    use crate::record::writer::{McapFile, RunInfo};

    fn info() -> RunInfo {
        RunInfo::simulated("builtin:mockup")
    }

    /// A file of `chunks` chunks of `per_chunk` joint states each; returns its bytes while the
    /// writer is still open (as a killed server leaves it) and after it is finished.
    fn sample(chunks: u64, per_chunk: u64) -> (Vec<u8>, Vec<u8>) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        let mut f = McapFile::create(&path, &info(), 1, 0).unwrap();
        let spec = hub_channel("joint_state");
        let mut n = 0u64;
        for _ in 0..chunks {
            for _ in 0..per_chunk {
                n += 1;
                let m = crate::protocol::Event::JointState(crate::protocol::JointState {
                    t_s: n as f64 * 0.02,
                    joints_rad: vec![0.0, 0.1, 0.2, 0.3, 0.4, n as f64],
                    moving: true,
                })
                .value();
                f.write(
                    &spec,
                    1_000_000_000 + n * 20_000_000,
                    m.to_string().as_bytes(),
                )
                .unwrap();
            }
            f.flush_chunk().unwrap();
        }
        // One more message that sits in the unfinished chunk.
        f.write(&spec, 9_000_000_000, b"{\"type\":\"joint_state\"}")
            .unwrap();
        let open = std::fs::read(&path).unwrap();
        f.finish().unwrap();
        (open, std::fs::read(&path).unwrap())
    }

    fn scan(bytes: &[u8]) -> (ScanReport, Vec<(String, u64, Vec<u8>)>) {
        let mut seen = Vec::new();
        let report = scan_bytes(bytes, ReadLimits::default(), &mut |m| {
            seen.push((m.channel.topic.clone(), m.log_time_ns, m.data.to_vec()))
        });
        (report, seen)
    }

    #[test]
    fn a_closed_file_reads_whole_with_every_message() {
        let (_, closed) = sample(3, 10);
        let (r, seen) = scan(&closed);
        assert!(r.damage.is_none(), "{:?}", r.damage);
        assert!(r.complete && r.has_data_end);
        assert_eq!(r.messages, 31);
        assert_eq!(seen.len(), 31);
        assert_eq!(r.chunks, 4);
        assert_eq!(r.readable_bytes, closed.len() as u64);
        assert_eq!(r.schema_names(), vec!["tubedock.joint_state".to_string()]);
        assert_eq!(r.metadata[0].0, "tubedock");
        assert_eq!(r.metadata[0].1["calibration_id"], "null");
        assert_eq!(r.profile.as_deref(), Some("tubedock"));
        r.ensure_complete().unwrap();
    }

    #[test]
    fn feeding_one_byte_at_a_time_reads_the_same() {
        let (_, closed) = sample(2, 5);
        let (whole, seen_whole) = scan(&closed);
        let mut scanner = Scanner::new(ReadLimits::default());
        let mut seen = Vec::new();
        for b in &closed {
            scanner.feed(std::slice::from_ref(b), &mut |m| {
                seen.push((m.channel.topic.clone(), m.log_time_ns, m.data.to_vec()))
            });
        }
        let r = scanner.finish(&mut |_| {});
        assert_eq!(seen, seen_whole);
        assert_eq!(r.messages, whole.messages);
        assert_eq!(r.readable_bytes, whole.readable_bytes);
        assert!(r.complete && r.damage.is_none());
    }

    #[test]
    fn an_unclosed_file_reads_up_to_its_last_complete_chunk() {
        let (open, _) = sample(3, 10);
        let (r, seen) = scan(&open);
        assert_eq!(
            r.messages, 30,
            "the message of the unfinished chunk is not read"
        );
        assert_eq!(seen.len(), 30);
        assert_eq!(r.chunks, 3);
        assert!(!r.complete);
        // The disk ends exactly after the third chunk's indexes (nothing of the open chunk
        // was written yet), so the scan ends with "ends before its footer".
        assert!(r.ensure_complete().is_err());
    }

    #[test]
    fn every_truncation_reads_exactly_the_chunks_before_the_cut() {
        let (_, closed) = sample(4, 6);
        // Where each chunk's messages end: scan ever longer prefixes and check that the count
        // never goes down, never panics, and that a cut reads all but at most the cut chunk.
        let mut last = 0;
        for cut in 0..closed.len() {
            let (r, seen) = scan(&closed[..cut]);
            assert_eq!(r.messages as usize, seen.len());
            assert!(r.messages >= last, "cut {cut}: {} < {last}", r.messages);
            assert!(
                r.messages % 6 == 0 || r.messages == 25,
                "cut {cut}: whole chunks only"
            );
            assert!(r.readable_bytes <= cut as u64);
            match &r.damage {
                Some(Damage::NotMcap { .. }) => assert!(cut < 8),
                Some(Damage::Truncated { .. }) | None => {}
                other => panic!("cut {cut}: {other:?}"),
            }
            last = r.messages;
        }
        assert_eq!(last, 25);
    }

    #[test]
    fn a_flipped_byte_in_a_chunk_is_corruption_not_a_panic() {
        let (_, closed) = sample(2, 10);
        let (good, _) = scan(&closed);
        let mut any_corrupt = false;
        // Flip bytes across the middle of the file (chunks); each scan must end cleanly.
        for at in (40..closed.len() - 40).step_by(7) {
            let mut bad = closed.clone();
            bad[at] ^= 0x5a;
            let (r, _) = scan(&bad);
            assert!(r.messages <= good.messages);
            if let Some(Damage::Corrupt { .. }) = r.damage {
                any_corrupt = true;
            }
        }
        assert!(any_corrupt);
    }

    #[test]
    fn a_chunk_crc_mismatch_is_named() {
        let (_, closed) = sample(1, 10);
        // The first chunk's compressed data starts after magic, header and metadata; find the
        // chunk opcode and flip a byte well inside its data.
        let chunk_at = (8..closed.len())
            .find(|&i| {
                closed[i] == op::CHUNK && {
                    let (r, _) = scan(&closed[..i]);
                    r.readable_bytes == i as u64
                }
            })
            .unwrap();
        let mut bad = closed.clone();
        let target = chunk_at + 9 + 60;
        bad[target] ^= 0xff;
        let (r, _) = scan(&bad);
        let text = r.damage.unwrap().to_string();
        assert!(text.contains(&format!("byte {chunk_at}")), "{text}");
        assert!(text.contains("chunk"), "{text}");
    }

    #[test]
    fn not_mcap_and_empty_files_are_named() {
        let (r, _) = scan(b"");
        assert!(
            matches!(r.damage, Some(Damage::NotMcap { .. })),
            "{:?}",
            r.damage
        );
        let (r, _) = scan(b"PK\x03\x04 this is a zip file, not a recording");
        let text = r.damage.unwrap().to_string();
        assert!(
            text.contains("not an MCAP file") && text.contains("magic"),
            "{text}"
        );
    }

    #[test]
    fn a_huge_declared_length_is_refused_before_allocating() {
        // Magic, then a record claiming 2^62 bytes, then a chunk claiming 2^40 uncompressed.
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.push(op::HEADER);
        bytes.extend_from_slice(&(1u64 << 62).to_le_bytes());
        bytes.extend_from_slice(&[0; 64]);
        let (r, _) = scan(&bytes);
        match r.damage {
            Some(Damage::TooLarge {
                len, limit, offset, ..
            }) => {
                assert_eq!(len, 1 << 62);
                assert_eq!(limit, ReadLimits::default().max_record_bytes);
                assert_eq!(offset, 8);
            }
            other => panic!("{other:?}"),
        }
        // A chunk whose header declares an enormous uncompressed size.
        let (_, closed) = sample(1, 3);
        let chunk_at = (8..closed.len())
            .find(|&i| closed[i] == op::CHUNK && scan(&closed[..i]).0.readable_bytes == i as u64)
            .unwrap();
        let mut bad = closed.clone();
        // Header: opcode, length, start time, end time, uncompressed size.
        let size_at = chunk_at + 9 + 16;
        bad[size_at..size_at + 8].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let (r, _) = scan(&bad);
        assert!(
            matches!(r.damage, Some(Damage::TooLarge { len, .. }) if len == 1 << 40),
            "{:?}",
            r.damage
        );
    }
}
