//! The recorder task: subscribes to the hub and to the log, writes every message (raw on
//! `/tubedock/<type>`, plus the Foxglove messages derived from it), cuts chunks by size and age,
//! and rotates to a new file — each with its own `recordings` row — on the size or time limit
//! of [`RecordConfig`]. Closing a file (summary, hash, row) runs on the blocking pool so the
//! next file's messages are not held up.
//!
//! A write error (the file cannot be created, written or flushed: descriptors exhausted, the
//! folder gone or read-only, the disk full; or its row cannot be listed) does not end
//! recording: the file ends (its row's note says why), the health reason `recording` is set,
//! the hub is still consumed (what could not be recorded is counted), and a new file (and row)
//! is tried after [`RETRY_FIRST`], doubling up to [`RETRY_MAX`]; the reason clears when a file
//! is being written again. Files are created owner-only (0600), the folder 0700.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::broadcast::error::RecvError;

use super::catalog::{self, Outcome};
use super::derive::{Derived, Frames};
use super::log::LogLine;
use super::schemas::{self, ChannelSpec};
use super::writer::{McapFile, RunInfo};
use super::{RecordConfig, RecordError, now_ns};
use crate::docking::Runtime;
use crate::docking::procedure::CameraCalibration;
use crate::protocol::{Event, Published};
use crate::store::{Store, now_ms};

/// The health key the recorder sets while it cannot write.
pub const HEALTH_KEY: &str = "recording";
/// First retry after a write error, then doubling up to [`RETRY_MAX`].
pub const RETRY_FIRST: Duration = Duration::from_secs(1);
/// Longest wait between retries after a write error.
pub const RETRY_MAX: Duration = Duration::from_secs(10);

/// Recording is stopped by a write error and retried.
struct Failure {
    error: String,
    since: Instant,
    next_try: Instant,
    wait: Duration,
    /// Hub messages and log lines received since, not recorded.
    lost: u64,
}

/// The file being written.
struct Current {
    file: McapFile,
    row_id: i64,
    name: String,
    opened: Instant,
    jobs: BTreeSet<i64>,
    skipped: u64,
    /// The calibration last attached (`None`: the scenario's nominal camera).
    calibration_id: Option<i64>,
    /// Opened after a write error: how many messages were not recorded before it, and why.
    after_gap: Option<(u64, String)>,
}

/// Everything the task owns.
pub struct Session {
    store: Store,
    dir: PathBuf,
    config: RecordConfig,
    runtime: Arc<Runtime>,
    info: RunInfo,
    frames: Frames,
    tf: ChannelSpec,
    image: ChannelSpec,
    scene: ChannelSpec,
    log: ChannelSpec,
    part: u32,
    current: Option<Current>,
    closing: Vec<tokio::task::JoinHandle<()>>,
    failure: Option<Failure>,
}

impl Session {
    /// Opens the first file (and its row).
    pub fn open(
        store: Store,
        dir: PathBuf,
        config: RecordConfig,
        runtime: Arc<Runtime>,
        info: RunInfo,
    ) -> Result<Session, RecordError> {
        let frames = Frames::new(
            runtime.cell.arm.clone(),
            &runtime.cell.scenario.end_effector,
        );
        let mut session = Session {
            store,
            dir,
            config,
            runtime,
            info,
            frames,
            tf: schemas::frame_transform_channel(),
            image: schemas::compressed_image_channel(),
            scene: schemas::scene_update_channel(),
            log: schemas::log_channel(),
            part: 0,
            current: None,
            closing: Vec::new(),
            failure: None,
        };
        session.current = Some(session.new_file()?);
        Ok(session)
    }

    /// The path of the file being written.
    pub fn current_path(&self) -> Option<PathBuf> {
        self.current.as_ref().map(|c| c.file.path().to_path_buf())
    }

    fn new_file(&mut self) -> Result<Current, RecordError> {
        // The folder again: it may have been removed since the last file.
        super::writer::create_folder(&self.dir)?;
        let part = self.part + 1;
        let started_ms = now_ms();
        let name = format!(
            "tubedock-{started_ms}-{}-{:04}.mcap",
            std::process::id(),
            part
        );
        let path = self.dir.join(&name);
        let camera = self.runtime.camera();
        let file = match self.start_file(&path, part, started_ms, &camera) {
            Ok(f) => f,
            Err(e) => {
                // Half a file with no row would never be listed: take it away.
                let _ = std::fs::remove_file(&path);
                return Err(e);
            }
        };
        let row_name = name.clone();
        let row_id = match self
            .store
            .with_conn(|c| catalog::insert_open(c, &row_name, started_ms))
        {
            Ok(id) => id,
            Err(e) => {
                drop(file);
                let _ = std::fs::remove_file(&path);
                return Err(e.into());
            }
        };
        self.part = part;
        Ok(Current {
            file,
            row_id,
            name,
            opened: Instant::now(),
            jobs: BTreeSet::new(),
            skipped: 0,
            calibration_id: camera.id,
            after_gap: None,
        })
    }

    /// Creates a file and writes what opens it: metadata, the URDF, the static frames, the
    /// calibration, the tubesheet scene.
    fn start_file(
        &mut self,
        path: &std::path::Path,
        part: u32,
        started_ms: i64,
        camera: &CameraCalibration,
    ) -> Result<McapFile, RecordError> {
        let model = self.runtime.model();
        self.info.model_version = model.version;
        self.info.calibration_id = camera.id;
        // Where the arm is as the file opens, so a replay can show it before (or without) any
        // joint state in the file: the arm reports only while it moves.
        let joints = self.runtime.hardware.arm.state().joints;
        let extra = BTreeMap::from([(
            "joints_rad".to_string(),
            serde_json::to_string(&joints).map_err(|e| RecordError::Mcap {
                path: path.to_path_buf(),
                message: format!("cannot encode the joints: {e}"),
            })?,
        )]);
        let mut file = McapFile::create_with(path, &self.info, part, started_ms, extra)?;
        // The arm model the frames come from, and the frames that do not follow the joints,
        // so every file has the whole tree.
        let t_ns = now_ns();
        file.attach(
            "arm.urdf",
            "application/xml",
            t_ns,
            self.runtime.cell.urdf.as_bytes(),
        )?;
        for bytes in self
            .frames
            .static_transforms(t_ns, &model.base_from_tubesheet())
        {
            file.write(&self.tf, t_ns, &bytes)?;
        }
        attach_calibration(&mut file, camera, t_ns)?;
        // The tubesheet as a 3-D scene (again on every model_update).
        let tubesheet = serde_json::to_value(&self.runtime.scene().tubesheet).unwrap_or_default();
        if let Some(bytes) = super::derive::scene_update_json(t_ns, &tubesheet) {
            file.write(&self.scene, t_ns, &bytes)?;
        }
        Ok(file)
    }

    /// A write error: the file being written ends (its row says why), the health reason is
    /// set, and a new file is tried after a wait that doubles with every failed try.
    pub fn fail(&mut self, error: &RecordError) {
        let error = error.to_string();
        let now = Instant::now();
        match self.failure.as_mut() {
            Some(f) => {
                f.wait = (f.wait * 2).min(RETRY_MAX);
                f.next_try = now + f.wait;
                f.error = error.clone();
            }
            None => {
                tracing::error!(error = %error, "recording stopped by a write error; retrying with a new file");
                self.failure = Some(Failure {
                    error: error.clone(),
                    since: now,
                    next_try: now + RETRY_FIRST,
                    wait: RETRY_FIRST,
                    lost: 0,
                });
            }
        }
        if let Some(old) = self.current.take() {
            self.closing.push(close_in_background(
                self.store.clone(),
                old,
                format!(
                    "ended after a write error: {error}; recording goes on in a new file once one can be written"
                ),
            ));
        }
        self.say_degraded();
    }

    fn say_degraded(&self) {
        if let Some(f) = &self.failure {
            self.runtime.health.set(
                HEALTH_KEY,
                format!(
                    "the run is not being recorded: {}; {} messages not recorded in {:.0} s; \
                     a new file is tried again within {} s",
                    f.error,
                    f.lost,
                    f.since.elapsed().as_secs_f64(),
                    f.wait.as_secs()
                ),
            );
        }
    }

    /// Whether recording is stopped by a write error (and retried).
    pub fn is_failing(&self) -> bool {
        self.failure.is_some()
    }

    /// After a write error, when the wait is over: a new file; the reason clears once it is
    /// open.
    fn retry(&mut self) {
        let Some(f) = self.failure.as_ref() else {
            return;
        };
        if Instant::now() < f.next_try {
            self.say_degraded();
            return;
        }
        match self.new_file() {
            Ok(mut next) => {
                let f = self.failure.take();
                let (lost, error) = f.map(|f| (f.lost, f.error)).unwrap_or_default();
                tracing::info!(file = %next.name, lost, "recording resumed in a new file");
                next.after_gap = Some((lost, error));
                self.current = Some(next);
                self.runtime.health.clear(HEALTH_KEY);
            }
            Err(e) => self.fail(&e),
        }
    }

    fn note_lost(&mut self) {
        if let Some(f) = self.failure.as_mut() {
            f.lost += 1;
        }
    }

    fn current(&mut self) -> Result<&mut Current, RecordError> {
        self.current.as_mut().ok_or_else(|| RecordError::Mcap {
            path: PathBuf::new(),
            message: "no recording is open".into(),
        })
    }

    /// Writes one hub message stamped `t_ns`: its JSON as published, on its type's channel.
    pub fn write_hub(&mut self, message: &Published, t_ns: u64) -> Result<(), RecordError> {
        if self.current.is_none() {
            self.note_lost();
            return Ok(());
        }
        let kind = message.event.kind();
        let data = message.json.as_bytes();
        // Only the types with Foxglove counterparts are read again (as JSON values).
        let derived = match &message.event {
            Event::JointState(_) | Event::ModelUpdate(_) | Event::CameraFrame(_) => {
                match serde_json::to_value(&message.event) {
                    Ok(v) => self.frames.derive(&v, t_ns),
                    Err(_) => Vec::new(),
                }
            }
            _ => Vec::new(),
        };
        let (tf, image, scene) = (&self.tf, &self.image, &self.scene);
        let current = self.current.as_mut().ok_or_else(|| RecordError::Mcap {
            path: PathBuf::new(),
            message: "no recording is open".into(),
        })?;
        let topic = format!("/tubedock/{kind}");
        if !current.file.write_known(&topic, t_ns, data)? {
            current
                .file
                .write(&schemas::hub_channel(kind), t_ns, data)?;
        }
        if let Event::JobEvent(e) = &message.event {
            current.jobs.insert(e.job_id);
        }
        for (which, bytes) in derived {
            let spec = match which {
                Derived::Transform => tf,
                Derived::Image => image,
                Derived::Scene => scene,
            };
            current.file.write(spec, t_ns, &bytes)?;
        }
        self.after_write()
    }

    /// Writes one log line.
    pub fn write_log(&mut self, line: &LogLine) -> Result<(), RecordError> {
        if self.current.is_none() {
            self.note_lost();
            return Ok(());
        }
        let bytes = super::derive::log_json(line);
        let spec = &self.log;
        let current = self.current.as_mut().ok_or_else(|| RecordError::Mcap {
            path: PathBuf::new(),
            message: "no recording is open".into(),
        })?;
        current.file.write(spec, line.t_ns, &bytes)?;
        self.after_write()
    }

    /// Counts messages the recorder missed (it fell behind the hub).
    pub fn note_skipped(&mut self, n: u64) {
        if let Some(c) = self.current.as_mut() {
            c.skipped += n;
        } else if let Some(f) = self.failure.as_mut() {
            f.lost += n;
        }
    }

    fn after_write(&mut self) -> Result<(), RecordError> {
        let chunk_bytes = self.config.chunk_bytes;
        let current = self.current()?;
        if current.file.pending_bytes() >= chunk_bytes {
            current.file.flush_chunk()?;
            self.rotate_if_due()?;
        }
        Ok(())
    }

    /// Ends a chunk that has waited long enough and rotates a file that is due; called on a
    /// timer.
    pub fn tick(&mut self) -> Result<(), RecordError> {
        // Closes that are done need not be awaited at the end.
        self.closing.retain(|task| !task.is_finished());
        if self.failure.is_some() {
            self.retry();
            return Ok(());
        }
        let chunk_ns = self.config.chunk_ms * 1_000_000;
        let camera = self.runtime.camera();
        let current = self.current()?;
        // A calibration activated mid-run: attached to this file when it is seen (within a
        // tick); the next file names it in its metadata.
        if camera.id != current.calibration_id {
            attach_calibration(&mut current.file, &camera, now_ns())?;
            current.calibration_id = camera.id;
        }
        if let Some(since) = current.file.pending_since_ns()
            && now_ns().saturating_sub(since) >= chunk_ns
        {
            current.file.flush_chunk()?;
        }
        self.rotate_if_due()
    }

    fn rotate_if_due(&mut self) -> Result<(), RecordError> {
        let config = self.config;
        let current = self.current()?;
        let size = std::fs::metadata(current.file.path())
            .map(|m| m.len())
            .unwrap_or(0);
        let reason = if size >= config.max_file_bytes {
            format!(
                "size limit: {size} bytes on disk reached record_max_file_bytes ({})",
                config.max_file_bytes
            )
        } else if current.opened.elapsed() >= Duration::from_secs(config.max_file_s) {
            format!(
                "time limit: open for record_max_file_s ({} s)",
                config.max_file_s
            )
        } else {
            return Ok(());
        };
        let next = match self.new_file() {
            Ok(next) => next,
            Err(e) => {
                // The old file is due and whole: it closes with the reason, then recording
                // waits for a new file like after any write error.
                if let Some(old) = self.current.take() {
                    self.closing.push(close_in_background(
                        self.store.clone(),
                        old,
                        format!("closed: {reason}; the next file could not be created: {e}"),
                    ));
                }
                self.fail(&e);
                return Ok(());
            }
        };
        if let Some(old) = self.current.replace(next) {
            let next_name = self
                .current
                .as_ref()
                .map(|c| c.name.clone())
                .unwrap_or_default();
            tracing::info!(file = %old.name, next = %next_name, %reason, "recording rotated");
            self.closing.push(close_in_background(
                self.store.clone(),
                old,
                format!("closed: {reason}"),
            ));
        }
        Ok(())
    }

    /// Closes the file being written and waits for every close in flight.
    pub async fn close(mut self, note: &str) {
        if let Some(f) = &self.failure {
            tracing::error!(lost = f.lost, error = %f.error, "the server stopped while recording was stopped by a write error");
        }
        if let Some(current) = self.current.take() {
            self.closing.push(close_in_background(
                self.store.clone(),
                current,
                note.to_string(),
            ));
        }
        for task in self.closing.drain(..) {
            if task.await.is_err() {
                tracing::error!(
                    "closing a recording failed; it stays open and is recovered on the next start"
                );
            }
        }
    }
}

/// The attachment name of a calibration: `calibration-<id>.json`, or
/// `calibration-nominal.json` for the scenario's camera before any calibration.
pub fn calibration_attachment_name(id: Option<i64>) -> String {
    match id {
        Some(id) => format!("calibration-{id}.json"),
        None => "calibration-nominal.json".into(),
    }
}

/// Attaches the active calibration as JSON: `{"calibration_id", "active_at_ns", "camera"}`
/// with the camera as the engine uses it (intrinsics, `flange_from_camera`, covariance).
fn attach_calibration(
    file: &mut McapFile,
    camera: &CameraCalibration,
    t_ns: u64,
) -> Result<(), RecordError> {
    let doc =
        serde_json::json!({"calibration_id": camera.id, "active_at_ns": t_ns, "camera": camera});
    let bytes = serde_json::to_vec_pretty(&doc).map_err(|e| RecordError::Mcap {
        path: file.path().to_path_buf(),
        message: format!("cannot encode the calibration: {e}"),
    })?;
    file.attach(
        &calibration_attachment_name(camera.id),
        "application/json",
        t_ns,
        &bytes,
    )
}

fn close_in_background(
    store: Store,
    current: Current,
    note: String,
) -> tokio::task::JoinHandle<()> {
    tokio::task::spawn_blocking(move || close_file(&store, current, note))
}

/// Finishes a file and lists it `closed`; if finishing fails, reads back what is readable and
/// lists it `recovered` instead.
fn close_file(store: &Store, current: Current, note: String) {
    let Current {
        file,
        row_id,
        name,
        jobs,
        skipped,
        after_gap,
        ..
    } = current;
    let messages = file.messages;
    let path = file.path().to_path_buf();
    let mut note = note;
    if let Some((lost, error)) = after_gap {
        note.push_str(&format!(
            "; opened after a write error ({error}) stopped recording: {lost} messages before this file were not recorded"
        ));
    }
    if skipped > 0 {
        note.push_str(&format!(
            "; {skipped} hub messages were skipped (the recorder fell behind)"
        ));
    }
    let result = match file.finish() {
        Ok(closed) => store.with_conn(|c| {
            catalog::finish(
                c,
                row_id,
                "closed",
                &Outcome {
                    ended_ms: now_ms(),
                    size_bytes: closed.size_bytes,
                    sha256: Some(closed.sha256.clone()),
                    jobs: jobs.iter().copied().collect(),
                    messages,
                    note: note.clone(),
                },
            )
        }),
        Err(e) => {
            tracing::error!(file = %name, error = %e, "could not finish the recording; recovering what is readable");
            let (outcome, _) = super::recover::read_back(&path, now_ms());
            let outcome = Outcome {
                note: format!("{note}; finishing failed ({e}); {}", outcome.note),
                ..outcome
            };
            store.with_conn(|c| catalog::finish(c, row_id, "recovered", &outcome))
        }
    };
    match result {
        Ok(()) => tracing::info!(file = %name, messages, "recording closed"),
        Err(e) => tracing::error!(file = %name, error = %e, "could not list the closed recording"),
    }
}

/// Records the hub (and the log) into `dir` until `stop` fires. The first file and its row
/// exist when this returns; await the task after firing `stop`.
pub fn spawn_recorder(
    runtime: Arc<Runtime>,
    store: Store,
    dir: PathBuf,
    config: RecordConfig,
    info: RunInfo,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> Result<tokio::task::JoinHandle<()>, RecordError> {
    let mut rx = runtime.hub.subscribe();
    let mut logs = super::log::subscribe();
    let mut session = Session::open(store, dir, config, runtime, info)?;
    let period = Duration::from_millis((config.chunk_ms / 4).max(5));
    Ok(tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let note = "closed: server stopped".to_string();
        loop {
            let result = tokio::select! {
                m = rx.recv() => match m {
                    Ok(m) => session.write_hub(&m, now_ns()),
                    Err(RecvError::Lagged(n)) => {
                        tracing::warn!(skipped = n, "recorder fell behind the hub; messages skipped");
                        session.note_skipped(n);
                        Ok(())
                    }
                    Err(RecvError::Closed) => break,
                },
                l = logs.recv() => match l {
                    Ok(line) => session.write_log(&line),
                    // Missed log lines are not worth a log line of their own.
                    Err(_) => Ok(()),
                },
                _ = tick.tick() => session.tick(),
                _ = &mut stop => break,
            };
            if let Err(e) = result {
                session.fail(&e);
            }
        }
        session.close(&note).await;
    }))
}
