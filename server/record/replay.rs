//! `tubedock replay FILE.mcap`: the viewer served on a recording. The file's hub messages are
//! fed, paced by their log times, into a hub of its own, so the stream (`/api/v1/stream`) and
//! the viewer are exactly those of a live server; `GET /api/v1/replay` tells where playback is
//! (with the jobs in the file and their phases, for a timeline, once a background pass has read
//! them) and `POST /api/v1/replay` plays, pauses, sets the speed (0.1×–10×) or seeks (via the
//! chunk index, see [`super::player`]). After a seek a `snapshot` puts viewers where the arm was.
//! Everything that would command anything (jobs, e-stop, any other non-GET call) is refused
//! with 409: a replay moves nothing. The cell (scenario, seed) is the one the file's metadata
//! names; the database is a throw-away one in a temporary folder, with one viewer token.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use axum::Router;
use axum::extract::{FromRef, Request, State};
use axum::http::{Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;
use serde_json::{Value, json};
use tokio::sync::{mpsc, oneshot};

use super::player::{FileIndex, Player, index_file};
use super::read::ReadLimits;
use crate::api::auth::Caller;
use crate::api::{self, ApiError, ApiJson, AppState};
use crate::docking::Runtime;
use crate::drivers::sim::{SimCell, SimClock};
use crate::hub::Hub;
use crate::protocol::{Event, JointState, Snapshot};
use crate::store::Store;
use crate::store::tokens::{self, Role};

/// A playback command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    Play,
    Pause,
    /// Times faster than recorded, 0.1 to 10.
    Speed(f64),
    /// To this log time, ns since the epoch.
    Seek(u64),
}

/// Where playback is.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    pub playing: bool,
    pub speed: f64,
    /// Log time of the last message sent, ns since the epoch.
    pub position_ns: u64,
    /// The end of the file (or of its readable part) was reached.
    pub ended: bool,
    /// A chunk that could not be read during playback.
    pub damage: Option<String>,
}

/// Talks to the playback task.
#[derive(Clone)]
pub struct Control {
    tx: mpsc::Sender<(Command, oneshot::Sender<Status>)>,
    status: Arc<Mutex<Status>>,
}

impl Control {
    /// Sends a command and waits until it is applied.
    pub async fn send(&self, command: Command) -> Option<Status> {
        let (tx, rx) = oneshot::channel();
        self.tx.send((command, tx)).await.ok()?;
        rx.await.ok()
    }

    pub fn status(&self) -> Status {
        self.status
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }
}

/// The snapshot of a recording at a joint state (a recorded `joint_state` message; anything
/// else leaves the arm where the runtime has it).
fn snapshot(runtime: &Runtime, joint_state: &Value) -> Event {
    let mut scene = runtime.scene();
    #[derive(Deserialize)]
    struct Recorded {
        joints_rad: Vec<f64>,
        #[serde(default)]
        t_s: f64,
    }
    let recorded: Option<Recorded> = serde_json::from_value(joint_state.clone()).ok();
    let (joints, t_s) = match recorded {
        Some(js) if js.joints_rad.len() == 6 => {
            let mut q = [0.0; 6];
            q.copy_from_slice(&js.joints_rad);
            (q, js.t_s)
        }
        _ => (scene.arm.joints_rad, 0.0),
    };
    scene.arm.joints_rad = joints;
    Event::Snapshot(Snapshot {
        scene,
        joints_rad: joints.to_vec(),
        t_s,
        job: None,
    })
}

/// Publishes a recorded message again. A message that is not one of the protocol's (a file
/// from another version, a damaged record) is skipped: viewers are never sent what they
/// cannot read.
fn republish(hub: &crate::hub::Hub, message: &Value) {
    match serde_json::from_value::<Event>(message.clone()) {
        Ok(event) => {
            hub.publish(event);
        }
        Err(e) => {
            tracing::debug!(error = %e, "a recorded message is not a protocol message; skipped")
        }
    }
}

/// The playback task: paces the player's messages onto `hub` by their log times. A seek to a
/// time before any joint state in the file puts viewers at `start_joints` (where the arm was
/// when the file was opened).
fn spawn_playback(
    mut player: Player,
    runtime: Arc<Runtime>,
    playing: bool,
    speed: f64,
    start_joints: Value,
) -> (Control, tokio::task::JoinHandle<()>) {
    let (tx, mut rx) = mpsc::channel::<(Command, oneshot::Sender<Status>)>(16);
    let start_ns = player.index().start_ns;
    let status = Arc::new(Mutex::new(Status {
        playing,
        speed,
        position_ns: start_ns,
        ended: false,
        damage: None,
    }));
    let shared = status.clone();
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
            let command = match next {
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
            let Some((command, reply)) = command else {
                return;
            };
            match command {
                Command::Play => {
                    if s.ended {
                        player.seek(start_ns);
                        s.position_ns = start_ns;
                        s.ended = false;
                    }
                    s.playing = true;
                }
                Command::Pause => s.playing = false,
                Command::Speed(x) => s.speed = x,
                Command::Seek(t) => {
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
    (Control { tx, status }, task)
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
    timeline: Timeline,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Playback {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Playback {
    /// Indexes `file` (the summary, or one scan), starts the cell its metadata names and the
    /// playback task (playing or paused at the start), and reads the job timeline in the
    /// background.
    pub async fn open(file: &Path, play: bool, speed: f64) -> anyhow::Result<Playback> {
        if !(0.1..=10.0).contains(&speed) {
            anyhow::bail!("speed must be 0.1 to 10 (got {speed})");
        }
        let path = file.to_path_buf();
        let index = tokio::task::spawn_blocking(move || index_file(&path, ReadLimits::default()))
            .await
            .context("indexing worker failed")??;
        if let Some(w) = &index.warning {
            tracing::warn!(file = %file.display(), warning = %w, "replaying what is readable");
        }
        let index = Arc::new(index);
        let runtime = replay_cell(&index.metadata)?;
        // The arm as the file opened (its metadata), or the replay cell's home pose for files
        // written before the recorder noted it.
        let start_joints = serde_json::to_value(Event::JointState(JointState {
            t_s: 0.0,
            joints_rad: runtime.hardware.arm.state().joints.to_vec(),
            moving: false,
        }))?;
        let player = Player::open(index.clone(), ReadLimits::default())?;
        let (control, task) = spawn_playback(player, runtime.clone(), play, speed, start_joints);
        let timeline: Timeline = Arc::new(Mutex::new(None));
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

    /// `GET /replay`'s document: the file, where playback is, the jobs and their phases
    /// (`null` until the background pass is done).
    pub fn status_json(&self) -> Value {
        status_json(&self.index, &self.control.status(), &self.timeline)
    }

    /// Applies a control request (play, pause, speed, seek) and answers the new status; a
    /// value out of range is refused (422) naming the field.
    pub async fn apply(&self, body: &ControlBody) -> Result<Value, ApiError> {
        let command = parse_command(body, &self.index)?;
        let status = self
            .control
            .send(command)
            .await
            .ok_or_else(|| ApiError::internal("the playback task has stopped"))?;
        Ok(status_json(&self.index, &status, &self.timeline))
    }
}

#[derive(Clone)]
struct ReplayState {
    app: AppState,
    playback: Arc<Playback>,
}

/// The jobs in the file and their phases, from a background pass over the whole file (`None`
/// until it is done; seeking never waits for it).
type Timeline = Arc<Mutex<Option<Value>>>;

/// The most job events the timeline keeps (beyond them it counts them): the timeline lives
/// as long as the playback, so it is bounded whatever the file holds.
pub const MAX_TIMELINE_EVENTS: usize = 10_000;
/// The longest event message the timeline keeps, characters (longer ones are cut).
const MAX_TIMELINE_MESSAGE_CHARS: usize = 200;

/// Reads every `job_event` of the file: per job, its kind and each event's time, state and
/// phase, in order — at most [`MAX_TIMELINE_EVENTS`] of them (the rest are counted in
/// `events_dropped` of the job they belong to), messages cut at 200 characters.
fn read_timeline(path: &Path) -> Value {
    let mut jobs: std::collections::BTreeMap<i64, Value> = std::collections::BTreeMap::new();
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
        let short = |x: &Value| match x.as_str() {
            Some(s) => json!(s.chars().take(64).collect::<String>()),
            None => Value::Null,
        };
        let job = jobs
            .entry(id)
            .or_insert_with(|| json!({"job_id": id, "kind": short(&v["kind"]), "events": []}));
        if kept >= MAX_TIMELINE_EVENTS {
            let dropped = job["events_dropped"].as_u64().unwrap_or(0) + 1;
            job["events_dropped"] = json!(dropped);
            return;
        }
        let message: String = v["message"]
            .as_str()
            .unwrap_or("")
            .chars()
            .take(MAX_TIMELINE_MESSAGE_CHARS)
            .collect();
        if let Some(events) = job["events"].as_array_mut() {
            kept += 1;
            events.push(
                json!({"t_ms": m.log_time_ns / 1_000_000, "state": short(&v["state"]),
                               "phase": short(&v["phase"]), "message": message}),
            );
        }
    });
    match scanned {
        Ok(_) => Value::Array(jobs.into_values().collect()),
        Err(e) => json!({"error": format!("cannot read the file: {e}")}),
    }
}

impl FromRef<ReplayState> for AppState {
    fn from_ref(s: &ReplayState) -> AppState {
        s.app.clone()
    }
}

fn status_json(index: &FileIndex, s: &Status, timeline: &Timeline) -> Value {
    let ms = |ns: u64| (ns / 1_000_000) as i64;
    json!({
        "file": index.path.display().to_string(),
        "indexed_from": if index.from_summary { "summary" } else { "scan" },
        "chunks": index.chunks.len(),
        "start_ms": ms(index.start_ns), "end_ms": ms(index.end_ns),
        "position_ms": ms(s.position_ns), "playing": s.playing, "speed": s.speed,
        "ended": s.ended, "warning": index.warning, "damage": s.damage,
        "metadata": index.metadata,
        "jobs": timeline.lock().ok().and_then(|t| t.clone()),
    })
}

async fn get_status(_caller: Caller, State(st): State<ReplayState>) -> axum::Json<Value> {
    axum::Json(st.playback.status_json())
}

/// A playback control request: `{"action":"play"}`, `{"action":"pause"}`,
/// `{"action":"speed","speed":2.0}` (0.1 to 10) or `{"action":"seek","t_ms":...}` (a log time
/// in the recording, ms since the Unix epoch).
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlBody {
    /// `play`, `pause`, `speed` or `seek`.
    pub action: String,
    /// For `speed`: times faster than recorded, 0.1 to 10.
    pub speed: Option<f64>,
    /// For `seek`: the log time to go to, ms since the Unix epoch.
    pub t_ms: Option<i64>,
}

fn invalid(message: String) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
}

async fn post_control(
    _caller: Caller,
    State(st): State<ReplayState>,
    ApiJson(body): ApiJson<ControlBody>,
) -> Result<axum::Json<Value>, ApiError> {
    Ok(axum::Json(st.playback.apply(&body).await?))
}

fn parse_command(body: &ControlBody, index: &FileIndex) -> Result<Command, ApiError> {
    Ok(match body.action.as_str() {
        "play" => Command::Play,
        "pause" => Command::Pause,
        "speed" => match body.speed {
            Some(x) if (0.1..=10.0).contains(&x) => Command::Speed(x),
            Some(x) => return Err(invalid(format!("speed: must be 0.1 to 10 (got {x})"))),
            None => return Err(invalid("speed: missing for action \"speed\"".into())),
        },
        "seek" => {
            let (start, end) = (
                (index.start_ns / 1_000_000) as i64,
                (index.end_ns / 1_000_000) as i64 + 1,
            );
            match body.t_ms {
                Some(t) if (start..=end).contains(&t) => Command::Seek(t as u64 * 1_000_000),
                Some(t) => {
                    return Err(invalid(format!(
                        "t_ms: {t} is outside the recording ({start} to {end})"
                    )));
                }
                None => return Err(invalid("t_ms: missing for action \"seek\"".into())),
            }
        }
        other => {
            return Err(invalid(format!(
                "action: unknown action {other:?} (play, pause, speed, seek)"
            )));
        }
    })
}

/// Refuses every call that could command anything: a replay moves nothing.
async fn refuse_commands(request: Request, next: Next) -> Response {
    let path = request.uri().path();
    let reading = matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    );
    if path.starts_with("/api/") && !reading && path != "/api/v1/replay" {
        let message = format!(
            "this server replays a recording: {} {path} is refused (nothing can be commanded in replay)",
            request.method()
        );
        return ApiError::new(StatusCode::CONFLICT, "replay", message).into_response();
    }
    next.run(request).await
}

/// A replay server that is serving.
pub struct ReplayServer {
    pub addr: SocketAddr,
    /// A viewer token for this server (its database is temporary).
    pub token: String,
    pub hub: Hub,
    pub control: Control,
    pub index: Arc<FileIndex>,
    /// Kept so that playback runs as long as the server.
    _playback: Arc<Playback>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl ReplayServer {
    /// Stops serving and removes the temporary database.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.context("replay server task panicked")?
    }

    /// Serves until SIGINT or SIGTERM.
    pub async fn wait(mut self) -> anyhow::Result<()> {
        let stop = self.stop.take();
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            match signal(SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        if let Some(stop) = stop {
            let _ = stop.send(());
        }
        self.task.await.context("replay server task panicked")?
    }
}

/// Options of a replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub addr: SocketAddr,
    /// Start playing at once (else paused at the start).
    pub play: bool,
    pub speed: f64,
}

/// Indexes `file`, starts the cell its metadata names, and serves the viewer on it.
pub async fn start_replay(file: &Path, options: ReplayOptions) -> anyhow::Result<ReplayServer> {
    if !(0.1..=10.0).contains(&options.speed) {
        anyhow::bail!("--speed must be 0.1 to 10 (got {})", options.speed);
    }
    let listener = tokio::net::TcpListener::bind(options.addr)
        .await
        .with_context(|| format!("cannot listen on {}", options.addr))?;
    let addr = listener.local_addr()?;
    let playback = Arc::new(Playback::open(file, options.play, options.speed).await?);
    let runtime = playback.runtime.clone();
    let folder = std::env::temp_dir().join(format!(
        "tubedock-replay-{}-{}",
        std::process::id(),
        super::now_ns()
    ));
    std::fs::create_dir_all(&folder)
        .with_context(|| format!("cannot create {}", folder.display()))?;
    let store = Store::open(&folder.join("replay.db"))?;
    let token = store.with_conn(|c| {
        tokens::create(c, "replay", Role::Viewer)
            .map_err(|e| crate::store::StoreError::Worker(e.to_string()))
    })?;
    let app_state = AppState {
        store: store.clone(),
        started: Instant::now(),
        hardware: "replay",
        runtime: runtime.clone(),
        // Replay commands nothing (every command is refused below); the lease is never taken.
        lease: Arc::new(crate::api::lease::Lease::new(
            std::time::Duration::from_secs(10),
        )),
        scheduler_needs_acceptance: true,
        // A replay server opens no replay sessions of its own (its POSTs are refused).
        replays: super::sessions::ReplaySessions::new(0, Duration::from_secs(1)),
        tokens: crate::api::tokens::TokenCache::start(&store)?,
        audit: crate::store::audit_queue::AuditQueue::start(store.clone()),
        limits: Arc::new(crate::api::Limits::new(
            crate::config::DEFAULT_RATE_LIMIT_ANONYMOUS_PER_S,
            crate::config::DEFAULT_RATE_LIMIT_TOKEN_PER_S,
        )),
        idempotency_ttl_ms: 0,
        stream: crate::api::stream::StreamLimits::new(Default::default()),
    };
    let replay_routes = Router::new()
        .route("/api/v1/replay", get(get_status).post(post_control))
        .with_state(ReplayState {
            app: app_state.clone(),
            playback: playback.clone(),
        });
    let app = api::app(app_state)
        .merge(replay_routes)
        .layer(axum::middleware::from_fn(refuse_commands))
        .layer(axum::middleware::from_fn(api::headers::security_headers));
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let hub = runtime.hub.clone();
    let task = tokio::spawn(async move {
        let served = crate::net::serve(
            listener,
            app,
            &crate::net::NetConfig::default(),
            None,
            async move {
                let _ = stop_rx.await;
            },
        )
        .await;
        let _ = store.close();
        let _ = std::fs::remove_dir_all(&folder);
        served.context("replay server failed")
    });
    Ok(ReplayServer {
        addr,
        token,
        hub,
        control: playback.control.clone(),
        index: playback.index.clone(),
        _playback: playback,
        stop: Some(stop_tx),
        task,
    })
}

/// The cell of the recording's metadata (scenario and seed), on a simulator nothing commands.
fn replay_cell(
    metadata: &std::collections::BTreeMap<String, String>,
) -> anyhow::Result<Arc<Runtime>> {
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
    let cell = crate::setup::load_cell(scenario.as_deref())?;
    let world = crate::sim::world::TrueWorld::draw(
        cell.scenario.clone(),
        &cell.truth,
        &cell.arm,
        seed,
        None,
    )?;
    let home = start_joints(metadata, &cell.scenario.arm.home_rad);
    let sim = SimCell::new(world, home, SimClock::RealTime { speed: 1.0 })
        .map_err(|e| anyhow::anyhow!("cannot start the simulator: {e}"))?;
    let truth = Some(sim.world.overlay());
    Ok(Runtime::new(cell, sim.hardware(), Hub::new(), truth))
}

/// The joints the recording's metadata names (`joints_rad`: where the arm was when the file
/// was opened), when they are there and are six finite numbers; else `home`.
fn start_joints(
    metadata: &std::collections::BTreeMap<String, String>,
    home: &crate::engine::kinematics::Joints,
) -> crate::engine::kinematics::Joints {
    let Some(text) = metadata.get("joints_rad") else {
        return *home;
    };
    match serde_json::from_str::<Vec<f64>>(text) {
        Ok(v) if v.iter().all(|x| x.is_finite()) => v.try_into().unwrap_or_else(|v: Vec<f64>| {
            tracing::warn!(
                joints = v.len(),
                "the recording's start joints are not six; starting at home"
            );
            *home
        }),
        _ => {
            tracing::warn!(
                joints_rad = text.as_str(),
                "the recording's start joints do not read as numbers; starting at home"
            );
            *home
        }
    }
}
