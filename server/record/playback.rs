//! Playback: a recording's hub messages fed, paced by their log times, into the hub of a cell
//! of its own (the scenario and seed its metadata names), so the stream and the viewer are
//! exactly those of a live server. Its inputs are typed [`Command`]s (play, pause, speed
//! 0.1×–10×, seek via the chunk index of [`super::player`]); after a seek a `snapshot` puts
//! viewers where the arm was. It answers a typed [`Status`]: the file, where playback is, and
//! the jobs in the file with their phases (a [`Timeline`], once a background pass has read
//! them). Nothing here speaks HTTP (`api::replay` translates) or builds a cell (the caller
//! passes a [`CellBuilder`]; `serve` owns the one builder). Times on the status are ms since
//! the Unix epoch (the file's log times); inside, ns.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::{mpsc, oneshot};

use super::player::{FileIndex, Player, ReplayError, index_file};
use super::read::ReadLimits;
use crate::docking::Runtime;
use crate::hub::Hub;
use crate::protocol::{Event, JointState};

/// The slowest and fastest playback, times the recorded pace.
pub const SPEED_RANGE: std::ops::RangeInclusive<f64> = 0.1..=10.0;

/// A playback command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    Play,
    Pause,
    /// Times faster than recorded, in [`SPEED_RANGE`].
    Speed(f64),
    /// To this log time, ms since the Unix epoch, within the recording (its last ms included).
    Seek {
        t_ms: i64,
    },
}

/// Why a recording cannot be played, or a command was refused.
#[derive(Debug, thiserror::Error)]
pub enum PlaybackError {
    #[error(transparent)]
    File(#[from] ReplayError),
    #[error("speed: must be 0.1 to 10 (got {speed})")]
    Speed { speed: f64 },
    #[error("t_ms: {t_ms} is outside the recording ({start_ms} to {end_ms})")]
    SeekOutside {
        t_ms: i64,
        start_ms: i64,
        end_ms: i64,
    },
    #[error("cannot start the recording's cell: {0}")]
    Cell(#[source] CellError),
    #[error("the indexing worker failed: {0}")]
    Worker(String),
    /// The playback task has ended (it only does when the playback is dropped).
    #[error("the playback task has stopped")]
    Stopped,
}

/// Why a cell could not be built.
pub type CellError = Box<dyn std::error::Error + Send + Sync>;

/// Builds the cell a recording plays into from its `tubedock` metadata (scenario, seed, the
/// arm's joints when the file opened); its hub carries the file's messages.
pub type CellBuilder =
    Arc<dyn Fn(&BTreeMap<String, String>) -> Result<Arc<Runtime>, CellError> + Send + Sync>;

/// Where the playback task is.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    pub playing: bool,
    pub speed: f64,
    /// Log time of the last message sent, ns since the epoch.
    pub position_ns: u64,
    /// The end of the file (or of its readable part) was reached.
    pub ended: bool,
    /// A chunk that could not be read during playback.
    pub damage: Option<String>,
}

/// Where playback is, with the file and its jobs: what every replay route answers.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Status {
    /// The file played.
    pub file: String,
    /// `summary` (the file's chunk indexes) or `scan` (one pass over a file without them).
    pub indexed_from: &'static str,
    pub chunks: usize,
    /// The first and last log time in the file, ms since the Unix epoch.
    pub start_ms: i64,
    pub end_ms: i64,
    /// Log time of the last message sent, ms since the Unix epoch.
    pub position_ms: i64,
    pub playing: bool,
    /// Times faster than recorded.
    pub speed: f64,
    /// The end of the file (or of its readable part) was reached.
    pub ended: bool,
    /// What of the file could not be indexed (playback goes on with the rest).
    pub warning: Option<String>,
    /// A chunk that could not be read during playback (it stopped there).
    pub damage: Option<String>,
    /// The file's `tubedock` metadata record.
    pub metadata: BTreeMap<String, String>,
    /// The jobs in the file and their phases; `null` until the background pass is done.
    pub jobs: Option<Timeline>,
}

/// The jobs in a file, or why the pass over it failed.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum Timeline {
    Jobs(Vec<TimelineJob>),
    Unreadable { error: String },
}

/// One job of a file's timeline.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct TimelineJob {
    pub job_id: i64,
    /// The job's kind (at most 64 characters), when its events name one.
    pub kind: Option<String>,
    pub events: Vec<TimelineEvent>,
    /// Events beyond [`MAX_TIMELINE_EVENTS`], counted only (absent when none).
    #[serde(skip_serializing_if = "is_zero")]
    pub events_dropped: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// One `job_event` of a file's timeline.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct TimelineEvent {
    /// Log time, ms since the Unix epoch.
    pub t_ms: u64,
    /// At most 64 characters each.
    pub state: Option<String>,
    pub phase: Option<String>,
    /// At most 200 characters.
    pub message: String,
}

/// Talks to the playback task.
#[derive(Clone)]
pub struct Control {
    tx: mpsc::Sender<(Step, oneshot::Sender<Progress>)>,
    progress: Arc<Mutex<Progress>>,
}

/// A checked command, as the task applies it.
#[derive(Debug, Clone, Copy)]
enum Step {
    Play,
    Pause,
    Speed(f64),
    Seek(u64),
}

impl Control {
    /// Sends a checked step and waits until it is applied.
    async fn send(&self, step: Step) -> Result<Progress, PlaybackError> {
        let (tx, rx) = oneshot::channel();
        self.tx
            .send((step, tx))
            .await
            .map_err(|_| PlaybackError::Stopped)?;
        rx.await.map_err(|_| PlaybackError::Stopped)
    }

    /// Where the task is now.
    pub fn status(&self) -> Progress {
        self.progress
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }
}

/// Every recorded message playback sends goes through here. A message that is not one of the
/// protocol's (a file from another version, a damaged record) is skipped: viewers are never
/// sent what they cannot read.
fn republish(hub: &Hub, message: &Value) {
    match serde_json::from_value::<Event>(message.clone()) {
        Ok(event) => {
            hub.publish(event);
        }
        Err(e) => {
            tracing::debug!(error = %e, "a recorded message is not a protocol message; skipped")
        }
    }
}

/// The cell's snapshot with the arm where `joint_state` (a recorded one) puts it; anything
/// else leaves the arm where the cell has it.
fn snapshot(runtime: &Runtime, joint_state: &Value) -> Event {
    #[derive(Deserialize)]
    struct Recorded {
        joints_rad: Vec<f64>,
        #[serde(default)]
        t_s: f64,
    }
    let mut snapshot = runtime.snapshot();
    if let Event::Snapshot(s) = &mut snapshot
        && let Ok(js) = serde_json::from_value::<Recorded>(joint_state.clone())
        && let Ok(q) = <[f64; 6]>::try_from(js.joints_rad.as_slice())
    {
        s.scene.arm.joints_rad = q;
        s.joints_rad = q.to_vec();
        s.t_s = js.t_s;
    }
    snapshot
}

/// The playback task: paces the player's messages onto `runtime`'s hub by their log times. A
/// seek to a time before any joint state in the file puts viewers at `start_joints` (where the
/// arm was when the file was opened).
fn spawn_playback(
    mut player: Player,
    runtime: Arc<Runtime>,
    playing: bool,
    speed: f64,
    start_joints: Value,
) -> (Control, tokio::task::JoinHandle<()>) {
    let (tx, mut rx) = mpsc::channel::<(Step, oneshot::Sender<Progress>)>(16);
    let start_ns = player.index().start_ns;
    let progress = Arc::new(Mutex::new(Progress {
        playing,
        speed,
        position_ns: start_ns,
        ended: false,
        damage: None,
    }));
    let shared = progress.clone();
    let task = tokio::spawn(async move {
        let mut s = shared
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone());
        // Wall time at which the file time `anchor_ns` is (or was) played.
        let mut anchor = (Instant::now(), s.position_ns);
        loop {
            let next = if s.playing { player.peek_time() } else { None };
            if s.playing && next.is_none() {
                s.playing = false;
                s.ended = true;
                s.damage = player.damage.as_ref().map(|d| d.to_string());
            }
            if let Ok(mut g) = shared.lock() {
                *g = s.clone();
            }
            let step = match next {
                Some(t) => {
                    let ahead_ns = t.saturating_sub(anchor.1) as f64 / s.speed;
                    let due = anchor.0 + Duration::from_nanos(ahead_ns as u64);
                    tokio::select! {
                        _ = tokio::time::sleep_until(due.into()) => {
                            if let Some(m) = player.next_message() {
                                s.position_ns = m.t_ns;
                                republish(&runtime.hub, &m.value);
                            }
                            continue;
                        }
                        c = rx.recv() => c,
                    }
                }
                None => rx.recv().await,
            };
            let Some((step, reply)) = step else {
                return;
            };
            match step {
                Step::Play => {
                    if s.ended {
                        player.seek(start_ns);
                        s.position_ns = start_ns;
                        s.ended = false;
                    }
                    s.playing = true;
                }
                Step::Pause => s.playing = false,
                Step::Speed(x) => s.speed = x,
                Step::Seek(t) => {
                    let js = player.seek(t);
                    let js = js.as_deref().unwrap_or(&start_joints);
                    runtime.hub.publish(snapshot(&runtime, js));
                    s.position_ns = t;
                    s.ended = false;
                }
            }
            anchor = (Instant::now(), s.position_ns);
            if let Ok(mut g) = shared.lock() {
                *g = s.clone();
            }
            let _ = reply.send(s.clone());
        }
    });
    (Control { tx, progress }, task)
}

/// A recording opened for playback: its index, the cell it plays into (with a hub of its
/// own), the playback task and the job timeline. `tubedock replay` serves one; a live server
/// holds a few as replay sessions ([`super::sessions`]). Dropping it stops the playback.
pub struct Playback {
    pub index: Arc<FileIndex>,
    /// The replay cell (the scenario and seed of the file's metadata, a simulator nothing
    /// commands); its hub carries the file's messages.
    pub runtime: Arc<Runtime>,
    pub control: Control,
    timeline: Arc<Mutex<Option<Timeline>>>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Playback {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Playback {
    /// Indexes `file` (the summary, or one scan), starts the cell its metadata names (by
    /// `cell`) and the playback task (playing or paused at the start), and reads the job
    /// timeline in the background.
    pub async fn open(
        file: &Path,
        play: bool,
        speed: f64,
        cell: &CellBuilder,
    ) -> Result<Playback, PlaybackError> {
        if !SPEED_RANGE.contains(&speed) {
            return Err(PlaybackError::Speed { speed });
        }
        let path = file.to_path_buf();
        let index = tokio::task::spawn_blocking(move || index_file(&path, ReadLimits::default()))
            .await
            .map_err(|e| PlaybackError::Worker(e.to_string()))??;
        if let Some(w) = &index.warning {
            tracing::warn!(file = %file.display(), warning = %w, "replaying what is readable");
        }
        let index = Arc::new(index);
        let runtime = cell(&index.metadata).map_err(PlaybackError::Cell)?;
        // The arm as the file opened (the cell starts there, from the metadata), or the
        // replay cell's home pose for files written before the recorder noted it.
        let start_joints = serde_json::to_value(Event::JointState(JointState {
            t_s: 0.0,
            joints_rad: runtime.hardware.arm.state().joints.to_vec(),
            moving: false,
        }))
        .unwrap_or_default();
        let player = Player::open(index.clone(), ReadLimits::default())?;
        let (control, task) = spawn_playback(player, runtime.clone(), play, speed, start_joints);
        let timeline = Arc::new(Mutex::new(None));
        let (fill, timeline_path) = (timeline.clone(), index.path.clone());
        tokio::task::spawn_blocking(move || {
            let t = read_timeline(&timeline_path);
            if let Ok(mut g) = fill.lock() {
                *g = Some(t);
            }
        });
        Ok(Playback {
            index,
            runtime,
            control,
            timeline,
            task,
        })
    }

    /// Where playback is now.
    pub fn status(&self) -> Status {
        self.status_at(&self.control.status())
    }

    /// Applies `command` (a speed out of range or a seek outside the recording is refused)
    /// and answers the new status.
    pub async fn apply(&self, command: Command) -> Result<Status, PlaybackError> {
        let step = match command {
            Command::Play => Step::Play,
            Command::Pause => Step::Pause,
            Command::Speed(speed) if SPEED_RANGE.contains(&speed) => Step::Speed(speed),
            Command::Speed(speed) => return Err(PlaybackError::Speed { speed }),
            Command::Seek { t_ms } => {
                let (start_ms, end_ms) = (
                    (self.index.start_ns / 1_000_000) as i64,
                    (self.index.end_ns / 1_000_000) as i64 + 1,
                );
                if !(start_ms..=end_ms).contains(&t_ms) {
                    return Err(PlaybackError::SeekOutside {
                        t_ms,
                        start_ms,
                        end_ms,
                    });
                }
                Step::Seek(t_ms as u64 * 1_000_000)
            }
        };
        let progress = self.control.send(step).await?;
        Ok(self.status_at(&progress))
    }

    fn status_at(&self, s: &Progress) -> Status {
        let index = &self.index;
        let ms = |ns: u64| (ns / 1_000_000) as i64;
        Status {
            file: index.path.display().to_string(),
            indexed_from: if index.from_summary {
                "summary"
            } else {
                "scan"
            },
            chunks: index.chunks.len(),
            start_ms: ms(index.start_ns),
            end_ms: ms(index.end_ns),
            position_ms: ms(s.position_ns),
            playing: s.playing,
            speed: s.speed,
            ended: s.ended,
            warning: index.warning.clone(),
            damage: s.damage.clone(),
            metadata: index.metadata.clone(),
            jobs: self.timeline.lock().ok().and_then(|t| t.clone()),
        }
    }
}

/// The most job events the timeline keeps (beyond them it counts them): the timeline lives
/// as long as the playback, so it is bounded whatever the file holds.
pub const MAX_TIMELINE_EVENTS: usize = 10_000;
/// The longest event message the timeline keeps, characters (longer ones are cut).
const MAX_TIMELINE_MESSAGE_CHARS: usize = 200;

/// Reads every `job_event` of the file: per job, its kind and each event's time, state and
/// phase, in order — at most [`MAX_TIMELINE_EVENTS`] of them (the rest are counted in
/// `events_dropped` of the job they belong to), messages cut at 200 characters.
fn read_timeline(path: &Path) -> Timeline {
    let mut jobs: BTreeMap<i64, TimelineJob> = BTreeMap::new();
    let mut kept = 0usize;
    let limits = ReadLimits::default();
    let scanned = super::read::scan_file(path, limits, &mut |m| {
        if m.channel.topic != "/tubedock/job_event" || m.data.len() > limits.max_message_bytes {
            return;
        }
        let Ok(v) = serde_json::from_slice::<Value>(m.data) else {
            return;
        };
        let Some(id) = v["job_id"].as_i64() else {
            return;
        };
        if kept >= MAX_TIMELINE_EVENTS && !jobs.contains_key(&id) {
            return;
        }
        let short = |x: &Value| x.as_str().map(|s| s.chars().take(64).collect::<String>());
        let job = jobs.entry(id).or_insert_with(|| TimelineJob {
            job_id: id,
            kind: short(&v["kind"]),
            events: Vec::new(),
            events_dropped: 0,
        });
        if kept >= MAX_TIMELINE_EVENTS {
            job.events_dropped += 1;
            return;
        }
        kept += 1;
        job.events.push(TimelineEvent {
            t_ms: m.log_time_ns / 1_000_000,
            state: short(&v["state"]),
            phase: short(&v["phase"]),
            message: v["message"]
                .as_str()
                .unwrap_or("")
                .chars()
                .take(MAX_TIMELINE_MESSAGE_CHARS)
                .collect(),
        });
    });
    match scanned {
        Ok(_) => Timeline::Jobs(jobs.into_values().collect()),
        Err(e) => Timeline::Unreadable {
            error: format!("cannot read the file: {e}"),
        },
    }
}

/// What a recording's metadata says about the cell it was recorded on.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedCell {
    /// The scenario file, when the metadata names one that is here (`None`: the built-in
    /// mock-up, also when the named file is missing: a warning says so).
    pub scenario: Option<PathBuf>,
    /// The seed of the run (1 when the metadata has none).
    pub seed: u64,
    /// Where the arm was when the file was opened (`None`: the scenario's home), when the
    /// metadata names six finite numbers.
    pub start_joints: Option<crate::engine::kinematics::Joints>,
}

impl RecordedCell {
    /// Reads the `tubedock` metadata record's `scenario`, `seed` and `joints_rad`.
    pub fn of(metadata: &BTreeMap<String, String>) -> RecordedCell {
        let scenario = match metadata.get("scenario").map(String::as_str) {
            None | Some("builtin:mockup") => None,
            Some(p) if Path::new(p).is_file() => Some(PathBuf::from(p)),
            Some(p) => {
                tracing::warn!(
                    scenario = p,
                    "the recording's scenario file is not here; showing the built-in mock-up"
                );
                None
            }
        };
        let seed = metadata
            .get("seed")
            .and_then(|s| s.parse().ok())
            .unwrap_or(1);
        RecordedCell {
            scenario,
            seed,
            start_joints: start_joints(metadata),
        }
    }
}

/// The joints the recording's metadata names (`joints_rad`: where the arm was when the file
/// was opened), when they are there and are six finite numbers.
fn start_joints(metadata: &BTreeMap<String, String>) -> Option<crate::engine::kinematics::Joints> {
    let text = metadata.get("joints_rad")?;
    match serde_json::from_str::<Vec<f64>>(text) {
        Ok(v) if v.iter().all(|x| x.is_finite()) => match v.try_into() {
            Ok(joints) => Some(joints),
            Err(v) => {
                let v: Vec<f64> = v;
                tracing::warn!(
                    joints = v.len(),
                    "the recording's start joints are not six; starting at home"
                );
                None
            }
        },
        _ => {
            tracing::warn!(
                joints_rad = text.as_str(),
                "the recording's start joints do not read as numbers; starting at home"
            );
            None
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::record::schemas::hub_channel;
    use crate::record::writer::{McapFile, RunInfo};
    use serde_json::json;

    /// The first log time of [`small_file`], ns since the epoch.
    pub(crate) const T0_NS: u64 = 1_000_000_000_000;

    /// A closed file of ten joint states 20 ms apart, and one job's two events (the second
    /// with a message over 200 characters).
    pub(crate) fn small_file(dir: &Path) -> PathBuf {
        let path = dir.join("small.mcap");
        let info = RunInfo::simulated("builtin:mockup");
        let mut f = McapFile::create(&path, &info, 1, 0).unwrap();
        for i in 0..10u64 {
            let v = crate::protocol::Event::JointState(crate::protocol::JointState {
                t_s: i as f64,
                joints_rad: vec![0.1 * i as f64, 0.0, 0.0, 0.0, 0.0, 0.0],
                moving: true,
            })
            .value();
            f.write(
                &hub_channel("joint_state"),
                T0_NS + i * 20_000_000,
                v.to_string().as_bytes(),
            )
            .unwrap();
        }
        for (k, (state, message)) in [
            (crate::protocol::JobState::Running, "m".to_string()),
            (crate::protocol::JobState::Succeeded, "x".repeat(300)),
        ]
        .into_iter()
        .enumerate()
        {
            let v = crate::protocol::Event::JobEvent(crate::protocol::JobEvent::step(
                (3, "move"),
                state,
                "moving",
                &message,
                json!({}),
            ))
            .value();
            f.write(
                &hub_channel("job_event"),
                T0_NS + 50_000_000 + k as u64 * 100_000_000,
                v.to_string().as_bytes(),
            )
            .unwrap();
        }
        f.finish().unwrap();
        path
    }

    #[tokio::test]
    async fn commands_out_of_range_are_refused_with_their_numbers() {
        let dir = tempfile::tempdir().unwrap();
        let path = small_file(dir.path());
        let cells = crate::serve::replay_cells();
        let refused = Playback::open(&path, false, 20.0, &cells).await.err();
        assert!(
            matches!(refused, Some(PlaybackError::Speed { speed }) if speed == 20.0),
            "{refused:?}"
        );
        let p = Playback::open(&path, false, 1.0, &cells).await.unwrap();
        let start_ms = (T0_NS / 1_000_000) as i64;
        // The last joint state is at 180 ms; a seek may go to the last ms inclusive.
        let end_ms = start_ms + 180 + 1;
        match p.apply(Command::Speed(0.01)).await {
            Err(e @ PlaybackError::Speed { .. }) => {
                assert_eq!(e.to_string(), "speed: must be 0.1 to 10 (got 0.01)")
            }
            other => panic!("{other:?}"),
        }
        match p.apply(Command::Seek { t_ms: 5 }).await {
            Err(PlaybackError::SeekOutside {
                t_ms: 5,
                start_ms: s,
                end_ms: e,
            }) => assert_eq!((s, e), (start_ms, end_ms)),
            other => panic!("{other:?}"),
        }
        // In range: applied, and the status says so.
        let s = p.apply(Command::Speed(2.0)).await.unwrap();
        assert_eq!((s.speed, s.playing), (2.0, false));
        let s = p.apply(Command::Seek { t_ms: end_ms }).await.unwrap();
        assert_eq!(s.position_ms, end_ms);
        assert_eq!(
            (s.start_ms, s.end_ms, s.indexed_from),
            (start_ms, end_ms - 1, "summary")
        );
    }

    #[tokio::test]
    async fn the_timeline_holds_each_jobs_events_and_serialises_as_before() {
        let dir = tempfile::tempdir().unwrap();
        let path = small_file(dir.path());
        let p = Playback::open(&path, false, 1.0, &crate::serve::replay_cells())
            .await
            .unwrap();
        let mut jobs = None;
        for _ in 0..200 {
            jobs = p.status().jobs;
            if jobs.is_some() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let t_ms = T0_NS / 1_000_000 + 50;
        // The document the viewer reads (`events_dropped` only when some were dropped;
        // messages cut at 200 characters).
        assert_eq!(
            serde_json::to_value(jobs).unwrap(),
            json!([{"job_id": 3, "kind": "move", "events": [
                {"t_ms": t_ms, "state": "running", "phase": "moving", "message": "m"},
                {"t_ms": t_ms + 100, "state": "succeeded", "phase": "moving",
                 "message": "x".repeat(MAX_TIMELINE_MESSAGE_CHARS)},
            ]}])
        );
        let unreadable = read_timeline(&dir.path().join("missing.mcap"));
        assert!(matches!(unreadable, Timeline::Unreadable { .. }));
    }

    #[test]
    fn the_recorded_cell_is_read_from_the_metadata_or_defaults() {
        let meta = |pairs: &[(&str, &str)]| -> BTreeMap<String, String> {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        let read = RecordedCell::of(&meta(&[
            ("scenario", "builtin:mockup"),
            ("seed", "42"),
            ("joints_rad", "[0.1,0.2,0.3,0.4,0.5,0.6]"),
        ]));
        assert_eq!(
            read,
            RecordedCell {
                scenario: None,
                seed: 42,
                start_joints: Some([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
            }
        );
        // A missing scenario file, no seed, five joints, joints that are not numbers.
        for bad in ["[0,0,0,0,0]", "[0,0,0,0,0,\"x\"]", "nope"] {
            let read = RecordedCell::of(&meta(&[
                ("scenario", "/no/such/scenario.toml"),
                ("joints_rad", bad),
            ]));
            assert_eq!(
                read,
                RecordedCell {
                    scenario: None,
                    seed: 1,
                    start_joints: None
                },
                "{bad}"
            );
        }
    }
}
