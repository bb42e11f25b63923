//! Crash recovery: on start, every `recordings` row still `open` was left by a run that died
//! (SIGKILL, power loss). Its file is read up to its last complete chunk (it has no summary),
//! and the row gets the readable time range, the file's size and SHA-256 as it lies on disk,
//! the jobs found inside, the message count, a note saying what was readable and what was not,
//! and the state `recovered`. The file itself is left as it is: it is evidence.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use super::RecordError;
use super::catalog::{self, Outcome};
use super::read::{ReadLimits, ScanReport, scan_file};
use super::writer::hash_file;
use crate::store::Store;

/// One row that was recovered.
#[derive(Debug, Clone)]
pub struct Recovered {
    pub id: i64,
    pub path: String,
    pub outcome: Outcome,
}

/// Reads back a file that was not closed: what a row should say about it, and the scan.
/// `started_ms` is used as the end of the time range when nothing is readable.
pub fn read_back(path: &Path, started_ms: i64) -> (Outcome, Option<ScanReport>) {
    let mut jobs = BTreeSet::new();
    let scanned = scan_file(path, ReadLimits::default(), &mut |m| {
        if m.channel.topic == "/tubedock/job_event"
            && let Ok(v) = serde_json::from_slice::<serde_json::Value>(m.data)
            && let Some(id) = v["job_id"].as_i64()
        {
            jobs.insert(id);
        }
    });
    let report = match scanned {
        Ok(r) => r,
        Err(e) => {
            return (
                Outcome {
                    ended_ms: started_ms,
                    size_bytes: 0,
                    sha256: None,
                    jobs: Vec::new(),
                    messages: 0,
                    note: format!("recovered: the file cannot be read ({e})"),
                },
                None,
            );
        }
    };
    let (size_bytes, sha256) = match hash_file(path) {
        Ok(c) => (c.size_bytes, Some(c.sha256)),
        Err(_) => (report.total_bytes, None),
    };
    let ended_ms = report
        .last_ns
        .map(|t| (t / 1_000_000) as i64)
        .unwrap_or(started_ms);
    let note = describe(&report);
    (
        Outcome {
            ended_ms,
            size_bytes,
            sha256,
            jobs: jobs.into_iter().collect(),
            messages: report.messages,
            note,
        },
        Some(report),
    )
}

/// A one-line account of what a scan could read.
pub fn describe(report: &ScanReport) -> String {
    let lost = report.total_bytes.saturating_sub(report.readable_bytes);
    let mut s = format!(
        "recovered: {} messages in {} complete chunks readable ({} of {} bytes)",
        report.messages, report.chunks, report.readable_bytes, report.total_bytes
    );
    match &report.damage {
        Some(d) if lost > 0 => {
            s.push_str(&format!("; the last {lost} bytes are not readable: {d}"))
        }
        Some(d) => s.push_str(&format!("; {d}")),
        None if report.complete => s.push_str("; the file was whole"),
        None => s.push_str("; the file ends without a summary"),
    }
    s
}

/// Recovers every `open` row of the database whose recordings folder is `dir`.
pub fn recover_open_rows(store: &Store, dir: &Path) -> Result<Vec<Recovered>, RecordError> {
    let rows = store.with_conn(catalog::open_rows)?;
    let mut recovered = Vec::new();
    for row in rows {
        let outcome = match catalog::resolve(dir, &row.path) {
            Ok(path) if path.exists() => read_back(&path, row.started_ms).0,
            Ok(_) => missing(&row.started_ms, "the file is missing"),
            Err(e) => missing(&row.started_ms, &e.to_string()),
        };
        // `finish` enters the file in the audit chain (`recording.recovered`).
        store.with_conn(|c| catalog::finish(c, row.id, "recovered", &outcome))?;
        tracing::warn!(file = %row.path, note = %outcome.note, "recovered a recording left open by the last run");
        recovered.push(Recovered {
            id: row.id,
            path: row.path,
            outcome,
        });
    }
    Ok(recovered)
}

fn missing(started_ms: &i64, why: &str) -> Outcome {
    Outcome {
        ended_ms: *started_ms,
        size_bytes: 0,
        sha256: None,
        jobs: Vec::new(),
        messages: 0,
        note: format!("recovered: nothing readable: {why}"),
    }
}

/// The file a row names, for callers that have only the database path.
pub fn file_of(db: &Path, relative: &str) -> Result<PathBuf, catalog::PathRefused> {
    catalog::resolve(&super::recordings_dir(db), relative)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::schemas::hub_channel;
    use crate::record::writer::{McapFile, RunInfo};

    /// A running job's event, as the runner publishes it.
    fn running_event(id: i64) -> serde_json::Value {
        crate::protocol::Event::JobEvent(crate::protocol::JobEvent::step(
            (id, "move"),
            crate::protocol::JobState::Running,
            "start",
            "move started",
            serde_json::json!({}),
        ))
        .value()
    }

    #[test]
    fn open_rows_are_recovered_whatever_their_file_looks_like() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("t.db")).unwrap();
        let rec = dir.path().join("recordings");
        std::fs::create_dir_all(&rec).unwrap();
        // A file as a killed server leaves it: two job events in a written chunk, one more in
        // the chunk that never reached the disk.
        let info = RunInfo::simulated("builtin:mockup");
        let mut f = McapFile::create(&rec.join("a.mcap"), &info, 1, 0).unwrap();
        for (id, t) in [(4, 5_000_000_000u64), (9, 6_000_000_000)] {
            let e = running_event(id);
            f.write(&hub_channel("job_event"), t, e.to_string().as_bytes())
                .unwrap();
        }
        f.flush_chunk().unwrap();
        let e = running_event(11);
        f.write(
            &hub_channel("job_event"),
            7_000_000_000,
            e.to_string().as_bytes(),
        )
        .unwrap();
        let on_disk = std::fs::read(rec.join("a.mcap")).unwrap();
        drop(f);
        std::fs::write(rec.join("a.mcap"), &on_disk).unwrap();
        let ids: Vec<i64> = ["a.mcap", "gone.mcap", "../t.db"]
            .iter()
            .map(|p| {
                store
                    .with_conn(|c| catalog::insert_open(c, p, 1000))
                    .unwrap()
            })
            .collect();
        let recovered = recover_open_rows(&store, &rec).unwrap();
        assert_eq!(recovered.len(), 3);
        let row = |id| store.with_conn(|c| catalog::get(c, id)).unwrap().unwrap();
        let a = row(ids[0]);
        assert_eq!(a.state, "recovered");
        assert_eq!(a.jobs, vec![4, 9], "job 11 was only in the lost chunk");
        assert_eq!(a.messages, Some(2));
        assert_eq!(a.ended_ms, Some(6000));
        assert_eq!(a.size_bytes, Some(on_disk.len() as i64));
        assert!(a.note.unwrap().contains("1 complete chunks"));
        let gone = row(ids[1]);
        assert_eq!(gone.state, "recovered");
        assert!(gone.note.unwrap().contains("missing"));
        assert_eq!(gone.ended_ms, Some(1000));
        let escape = row(ids[2]);
        assert!(escape.note.unwrap().contains("climbs out"), "never opened");
        assert!(store.with_conn(catalog::open_rows).unwrap().is_empty());
    }
}
