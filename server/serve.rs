//! `tubedock serve` and `tubedock replay`: opens the store, builds the cell, binds the
//! listener, serves the app, and shuts down gracefully (stop accepting, finish in-flight
//! requests, audit `server.stop`, close the database) on SIGINT/SIGTERM or when asked by the
//! embedding code (tests).
//!
//! A replay is this same server with one pinned replay session (`record::sessions`): its cell
//! is the one the file's metadata names, built by [`start_cell`] like the live one (see
//! [`replay_cells`]); the app's runtime is that session's cell (so `/api/v1/stream` and
//! `/api/v1/scene` are the recording's); and every call that could command anything is
//! refused (`api::replay::read_only`). What a replay does not need is not started: no recorder
//! (a replay writes no recording), no job runner, lease watcher or joint publisher (nothing
//! moves: the file's joint states are the only ones), no model restore, no free-space watch.
//! Its database is a throw-away one in a temporary folder (removed when the server stops)
//! holding one viewer token and the run's audit.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use crate::api::{self, AppState};
use crate::config::{HardwareConfig, ServeConfig};
use crate::docking::Runtime;
use crate::drivers::sim::{SimCell, SimClock};
use crate::engine::kinematics::Joints;
use crate::hub::Hub;
use crate::record::playback::{CellBuilder, Control, Playback, RecordedCell, SPEED_RANGE};
use crate::record::player::FileIndex;
use crate::record::sessions::{IDLE_TIMEOUT, MAX_SESSIONS, ReplaySessions};
use crate::setup::{Cell, load_cell};
use crate::sim::world::TrueWorld;
use crate::store::audit::{self, Actor, AuditEntry};
use crate::store::jobs;
use crate::store::tokens::{self, Role, TokenError};
use crate::store::{Store, StoreError};

/// A server that has bound its address and is serving.
pub struct RunningServer {
    pub addr: SocketAddr,
    pub store: Store,
    /// The hub every stream message goes through (tests compare recordings with it).
    pub hub: Hub,
    /// On the first start with no tokens at all, the admin token created so that the first
    /// operator can sign in (shown once; only its hash is stored).
    pub initial_admin_token: Option<String>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// Asks the server to shut down gracefully and waits until it has.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.context("server task panicked")?
    }

    /// Waits until the server stops by itself (a signal).
    pub async fn wait(mut self) -> anyhow::Result<()> {
        let _keep_open = self.stop.take();
        self.task.await.context("server task panicked")?
    }
}

/// Opens the database, binds, audits `server.start` and starts serving in a task.
pub async fn start(config: &ServeConfig, handle_signals: bool) -> anyhow::Result<RunningServer> {
    Ok(start_with(config, handle_signals, Serving::Live).await?.0)
}

/// What a server serves.
enum Serving<'a> {
    /// The configuration's cell: commanded through the API, recorded.
    Live,
    /// A recording, as the server's one pinned replay session: nothing can be commanded.
    Replay {
        file: &'a Path,
        play: bool,
        speed: f64,
    },
}

/// What only a replay server has: its viewer token and its pinned session's control.
struct Replaying {
    token: String,
    control: Control,
    index: Arc<FileIndex>,
}

/// The tasks a live server runs beside the app, stopped when it shuts down.
#[derive(Default)]
struct Background {
    tasks: Vec<tokio::task::JoinHandle<()>>,
    /// The recorder, told to close its file when the server stops.
    recorder: Option<(oneshot::Sender<()>, tokio::task::JoinHandle<()>)>,
}

impl Background {
    async fn stop(self) {
        for task in &self.tasks {
            task.abort();
        }
        if let Some((stop, recorder)) = self.recorder {
            let _ = stop.send(());
            if recorder.await.is_err() {
                tracing::error!("the recorder task failed; its file may lack a summary");
            }
        }
    }
}

async fn start_with(
    config: &ServeConfig,
    handle_signals: bool,
    serving: Serving<'_>,
) -> anyhow::Result<(RunningServer, Option<Replaying>)> {
    let listener = TcpListener::bind(config.addr).await.map_err(|e| {
        let hint = match e.kind() {
            std::io::ErrorKind::AddrInUse => {
                " (the port is in use: stop the other server or pick --addr)"
            }
            std::io::ErrorKind::PermissionDenied => " (permission denied: pick a port above 1023)",
            _ => "",
        };
        anyhow::anyhow!("cannot listen on {}: {e}{hint}", config.addr)
    })?;
    let addr = listener.local_addr()?;
    // The connection layer's settings are checked before anything is opened: a bad
    // certificate or key, or a descriptor limit too low, is refused with one line.
    let net = config.net.clone();
    let tls = net.tls.as_ref().map(crate::net::load_tls).transpose()?;
    crate::net::max_connections(net.fd_reserve)?;
    // Bound first, so a port in use fails before the database is touched; then the cell, so
    // a bad scenario is refused before anything is written.
    let (runtime, playback, hardware) = match serving {
        Serving::Live => {
            let runtime = start_cell(&CellSpec::of(config))?;
            let hardware = runtime.hardware.kind;
            (runtime, None, hardware)
        }
        Serving::Replay { file, play, speed } => {
            let playback = Playback::open(file, play, speed, &replay_cells()).await?;
            (playback.runtime.clone(), Some(playback), "replay")
        }
    };
    let db_path = config.db.clone();
    let open_options = crate::store::OpenOptions {
        allow_damaged: config.allow_damaged_db,
    };
    let store = tokio::task::spawn_blocking(move || Store::open_with(&db_path, open_options))
        .await
        .context("database worker failed")??;
    // The audit chain is checked before anything is added to it.
    let chain_store = store.clone();
    let allow_broken = config.allow_broken_audit;
    tokio::task::spawn_blocking(move || {
        chain_store.with_conn(|c| audit::check_chain_at_start(c, allow_broken))
    })
    .await
    .context("database worker failed")??;
    let mut details = serde_json::json!({
        "version": env!("CARGO_PKG_VERSION"),
        "db": store.path().display().to_string(),
        "hardware": hardware,
        "scenario": runtime.cell.source,
        "seed": config.seed,
    });
    if let Some(p) = &playback {
        details["replay"] = serde_json::json!(p.index.path.display().to_string());
        details["seed"] = serde_json::json!(RecordedCell::of(&p.index.metadata).seed);
    }
    store.with_conn(|c| {
        audit::record(
            c,
            &AuditEntry {
                actor: &Actor::system(),
                action: "server.start",
                target: Some(&addr.to_string()),
                outcome: "ok",
                details,
            },
        )
    })?;
    let mut background = Background::default();
    let replays = ReplaySessions::new(
        if playback.is_some() { 1 } else { MAX_SESSIONS },
        IDLE_TIMEOUT,
        replay_cells(),
    );
    let (audit_queue, initial_admin_token, replaying) = match playback {
        Some(playback) => {
            // The one token of a throw-away database: a viewer, who may drive the replay.
            let token = store.with_conn(|c| {
                tokens::create(c, REPLAY_VIEWER, Role::Viewer)
                    .map_err(|e| StoreError::Worker(e.to_string()))
            })?;
            let (control, index) = (playback.control.clone(), playback.index.clone());
            replays.pin(REPLAY_VIEWER.to_string(), playback)?;
            let replaying = Replaying {
                token,
                control,
                index,
            };
            let audit_queue = start_audit_queue(config, &store, &runtime);
            (audit_queue, None, Some(replaying))
        }
        None => {
            let (audit_queue, token) =
                start_live(config, &runtime, &store, &mut background).await?;
            (audit_queue, token, None)
        }
    };
    // Webhooks (a live server's): each its own queue and task, reading the hub, auditing
    // every delivery.
    if replaying.is_none() {
        background.tasks.extend(crate::push::webhooks::spawn(
            &runtime.hub,
            audit_queue.clone(),
            &config.webhooks,
        ));
    }
    let state = AppState {
        store: store.clone(),
        started: Instant::now(),
        hardware,
        runtime: runtime.clone(),
        lease: crate::docking::lease::LeaseControl::new(
            runtime.clone(),
            store.clone(),
            audit_queue.clone(),
        ),
        scheduler_needs_acceptance: config.scheduler_needs_acceptance,
        replays,
        tokens: api::tokens::TokenCache::start(&store)?,
        audit: audit_queue.clone(),
        limits: std::sync::Arc::new(api::Limits::new(
            config.rate_limit_anonymous_per_s,
            config.rate_limit_token_per_s,
        )),
        idempotency_ttl_ms: (config.idempotency_ttl_s * 1000.0) as i64,
        stream: api::stream::StreamLimits::new(config.stream),
    };
    if replaying.is_none() {
        let tokens = state.tokens.clone();
        background.tasks.push(
            state
                .lease
                .spawn_watcher(state.tokens.changes(), move |name| tokens.is_active(name)),
        );
    }
    let shutdown_runtime = state.runtime.clone();
    let state_hub = state.runtime.hub.clone();
    let closing_hub = state_hub.clone();
    let app = match replaying {
        Some(_) => api::replay::read_only(api::app(state)),
        None => api::app(state),
    };
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let task_store = store.clone();
    let task = tokio::spawn(async move {
        let shutdown = async move {
            let reason = if handle_signals {
                tokio::select! {
                    r = stop_rx => if r.is_ok() { "requested" } else { "handle dropped" },
                    s = termination_signal() => s,
                }
            } else {
                let _ = stop_rx.await;
                "requested"
            };
            tracing::info!(
                reason,
                "shutting down: no new connections, finishing requests in flight"
            );
            // Event streams (SSE) end, so the requests in flight can finish.
            closing_hub.close();
        };
        let served = crate::net::serve(listener, app, &net, tls, shutdown).await;
        background.stop().await;
        // A job still running is interrupted: the arm stops where it is and the job says why.
        let running = shutdown_runtime.current_job();
        if running.is_some() {
            shutdown_runtime.hardware.arm.stop();
        }
        let served_ok = served.is_ok();
        let journal = shutdown_runtime.journal.clone();
        let stopped = tokio::task::spawn_blocking(move || {
            // Every audit entry still in memory is written before the database closes.
            let unwritten = audit_queue.shutdown(std::time::Duration::from_secs(10));
            if unwritten > 0 {
                tracing::error!(
                    unwritten,
                    "audit entries could not be written before shutdown (logged above)"
                );
            }
            // Job writes the database refused earlier: a last try (what is still refused is
            // lost; the next start marks such jobs interrupted).
            let kept = journal.flush(&task_store);
            if kept > 0 {
                tracing::error!(
                    kept,
                    "job writes kept in memory could not be written before the database closed"
                );
            }
            if let Some(id) = running {
                task_store.with_conn(|c| {
                    jobs::finish(
                        c,
                        id,
                        "interrupted",
                        Some("the server shut down while the job ran; the arm was stopped"),
                        None,
                    )?;
                    jobs::add_event(
                        c,
                        id,
                        "interrupted",
                        "the server shut down while the job ran",
                        &serde_json::json!({}),
                    )
                })?;
            }
            task_store.with_conn(|c| {
                audit::record(
                    c,
                    &AuditEntry {
                        actor: &Actor::system(),
                        action: "server.stop",
                        target: None,
                        outcome: if served_ok { "ok" } else { "error" },
                        details: serde_json::json!({}),
                    },
                )
            })?;
            task_store.close()
        })
        .await
        .context("database worker failed")?;
        served.context("server failed")?;
        stopped.context("closing the database")?;
        tracing::info!("database closed; server stopped");
        Ok(())
    });
    let server = RunningServer {
        addr,
        store,
        hub: state_hub,
        initial_admin_token,
        stop: Some(stop_tx),
        task,
    };
    Ok((server, replaying))
}

/// Starts what only a live server runs: the first admin token (on a database without
/// tokens), the model and camera restored, jobs a killed run left marked interrupted, the
/// recorder (after recovering files left open), the audit writer, the joint publisher, the
/// free-space watch, the journal's reconciler and the job runner. Returns the audit writer
/// and the admin token, if one was created.
async fn start_live(
    config: &ServeConfig,
    runtime: &Arc<Runtime>,
    store: &Store,
    background: &mut Background,
) -> anyhow::Result<(crate::store::audit_queue::AuditQueue, Option<String>)> {
    let initial_admin_token = store.with_conn(|c| {
        if tokens::count(c)? > 0 {
            return Ok(None);
        }
        // The token and its `token.create` row (carrying the token's hash) in one transaction.
        let token = tokens::create_by(
            c,
            "admin",
            Role::Admin,
            &Actor::system(),
            serde_json::json!({"reason": "first start with no tokens"}),
        )
        .map_err(|e| match e {
            TokenError::Store(e) => e,
            other => StoreError::Worker(other.to_string()),
        })?;
        Ok(Some(token))
    })?;
    let model_version = runtime.restore_or_persist_model(store)?;
    if let Some(id) = runtime.restore_camera(store)? {
        tracing::info!(calibration = id, "restored the active camera calibration");
    }
    tracing::debug!(model_version, "tubesheet model ready");
    let interrupted = store.with_conn(|c| {
        let ids = jobs::interrupt_unfinished(c)?;
        for id in &ids {
            audit::record(
                c,
                &AuditEntry {
                    actor: &Actor::system(),
                    action: "job.interrupted",
                    target: Some(&format!("job/{id}")),
                    outcome: "ok",
                    details: serde_json::json!({"reason": "the server stopped before the job finished"}),
                },
            )?;
        }
        Ok(ids)
    })?;
    if !interrupted.is_empty() {
        tracing::warn!(jobs = ?interrupted, "marked jobs left unfinished by the last run as interrupted");
    }
    // Every run is recorded, in a folder beside the database; files a killed run left open
    // are read back and listed as recovered first.
    let recordings_dir = crate::record::recordings_dir(&config.db);
    let recover_store = store.clone();
    let recover_dir = recordings_dir.clone();
    tokio::task::spawn_blocking(move || {
        crate::record::recover::recover_open_rows(&recover_store, &recover_dir)
    })
    .await
    .context("recording recovery worker failed")??;
    let (recorder_stop, recorder_stop_rx) = oneshot::channel::<()>();
    let recorder = crate::record::spawn_recorder(
        runtime.clone(),
        store.clone(),
        recordings_dir.clone(),
        config.record,
        crate::record::writer::RunInfo {
            version: env!("CARGO_PKG_VERSION").to_string(),
            scenario: runtime.cell.source.clone(),
            seed: config.seed,
            hardware: runtime.hardware.kind.to_string(),
            model_version,
            // The recorder names the calibration active as each file opens.
            calibration_id: runtime.camera().id,
        },
        recorder_stop_rx,
    )?;
    let audit_queue = start_audit_queue(config, store, runtime);
    let publisher = runtime.spawn_joint_publisher();
    // Degraded operation: the policy, free space watched, job writes the database refused
    // retried (docking::health, docking::journal).
    runtime
        .health
        .set_refuse_motion(config.health.refuse_motion_when_degraded);
    let watched = vec![db_folder(&config.db), recordings_dir.clone()];
    let free_space = crate::docking::health::spawn_free_space_watcher(
        runtime.health.clone(),
        watched,
        config.health,
    );
    let reconciler = runtime.journal.spawn_reconciler(store.clone());
    let runner = runtime.spawn_job_runner(store.clone());
    let faults = crate::docking::devices::spawn_fault_watcher(runtime.clone(), audit_queue.clone());
    background.recorder = Some((recorder_stop, recorder));
    background
        .tasks
        .extend([publisher, free_space, reconciler, runner, faults]);
    Ok((audit_queue, initial_admin_token))
}

/// The audit writer: entries queued in memory, written in order; while the database refuses
/// them the run is degraded (and, by the motion policy, new motion refused).
fn start_audit_queue(
    config: &ServeConfig,
    store: &Store,
    runtime: &Runtime,
) -> crate::store::audit_queue::AuditQueue {
    let audit_queue = crate::store::audit_queue::AuditQueue::start_with(
        store.clone(),
        config.audit_refusals_per_source,
    );
    // Audit rows waiting in memory because the database refuses them: the run is degraded
    // (and, by the motion policy, new motion refused) until they are written.
    let audit_health = runtime.health.clone();
    audit_queue.on_status(move |s| match &s.failing {
        Some((_, error)) => audit_health.set(
            "audit",
            format!(
                "{} audit entries kept in memory: the database refuses them ({error})",
                s.pending
            ),
        ),
        None => {
            audit_health.clear("audit");
        }
    });
    audit_queue
}

/// The folder holding the database file (its free space is watched).
fn db_folder(db: &std::path::Path) -> std::path::PathBuf {
    db.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(|p| p.to_path_buf())
        .unwrap_or_else(|| std::path::PathBuf::from("."))
}

/// The cell a server runs: the scenario, the truth's seed, where the arm starts, how fast the
/// simulator's clock runs.
#[derive(Debug, Clone, PartialEq)]
pub struct CellSpec {
    /// `None`: the built-in mock-up.
    pub scenario: Option<PathBuf>,
    pub seed: u64,
    /// `None`: the scenario's home pose.
    pub start_joints: Option<Joints>,
    /// Simulated seconds per real second.
    pub sim_speed: f64,
    /// What the cell's hub keeps for resuming readers (SSE).
    pub retention: crate::hub::Retention,
    /// How long the control lease outlives its holder's connection.
    pub lease_timeout: std::time::Duration,
    /// The simulator or the serial drivers.
    pub hardware: HardwareConfig,
}

impl CellSpec {
    /// The live cell of a configuration: its scenario and seed, the arm at home.
    pub fn of(config: &ServeConfig) -> CellSpec {
        CellSpec {
            scenario: config.scenario.clone(),
            seed: config.seed,
            start_joints: None,
            sim_speed: config.sim_speed,
            retention: config.retention,
            lease_timeout: std::time::Duration::from_secs_f64(config.lease_timeout_s),
            hardware: config.hardware.clone(),
        }
    }

    /// The cell a recording was made on (its metadata's scenario, seed and start joints), at
    /// real-time pace: a replay cell nothing commands.
    pub fn of_recording(recorded: RecordedCell) -> CellSpec {
        CellSpec {
            scenario: recorded.scenario,
            seed: recorded.seed,
            start_joints: recorded.start_joints,
            sim_speed: 1.0,
            retention: crate::hub::Retention::default(),
            // Nothing commands a replay cell: the lease is never taken.
            lease_timeout: std::time::Duration::from_secs_f64(
                crate::config::DEFAULT_LEASE_TIMEOUT_S,
            ),
            // A replay is the simulator's, whatever the recording ran on.
            hardware: HardwareConfig::Sim,
        }
    }
}

/// Loads the scenario and draws its true world from the seed, the simulator running at
/// `sim_speed`: what `serve` runs in process, and what `emulate` serves on the wire.
pub fn sim_cell(spec: &CellSpec) -> anyhow::Result<(Cell, Arc<SimCell>)> {
    let cell = load_cell(spec.scenario.as_deref())?;
    let world = TrueWorld::draw(
        cell.scenario.clone(),
        &cell.truth,
        &cell.arm,
        spec.seed,
        None,
    )?;
    let home = spec.start_joints.unwrap_or(cell.scenario.arm.home_rad);
    let sim = SimCell::new(
        world,
        home,
        SimClock::RealTime {
            speed: spec.sim_speed,
        },
    )
    .map_err(|e| anyhow::anyhow!("cannot start the simulator: {e}"))?;
    Ok((cell, sim))
}

/// Loads the scenario and starts the cell on its hardware (the simulator, or the serial
/// drivers): the one cell builder, for live servers and replays alike. Serial drivers start
/// at once and connect by themselves (`GET /health` shows their links).
pub fn start_cell(spec: &CellSpec) -> anyhow::Result<Arc<Runtime>> {
    let hub = Hub::with_retention(spec.retention);
    match &spec.hardware {
        HardwareConfig::Sim => {
            let (cell, sim) = sim_cell(spec)?;
            let truth = Some(sim.world.overlay());
            Ok(Runtime::new(
                cell,
                sim.hardware(),
                hub,
                truth,
                spec.lease_timeout,
            ))
        }
        HardwareConfig::Serial(serial) => {
            let cell = load_cell(spec.scenario.as_deref())?;
            let faults = tokio::sync::broadcast::channel(64).0;
            let opener = |path: &Path, baud| crate::drivers::serial::line::Opener::Path {
                path: path.to_path_buf(),
                baud,
            };
            let camera = crate::drivers::http_camera::HttpCamera::new(
                &serial.camera_url,
                serial.camera_timeout,
            )
            .map_err(|e| anyhow::anyhow!("camera_url: {e}"))?;
            let hardware = crate::drivers::Hardware {
                kind: "serial",
                arm: Arc::new(crate::drivers::serial::arm::SerialArm::open(
                    opener(&serial.arm_port, serial.arm_baud),
                    faults.clone(),
                )),
                triad: Arc::new(crate::drivers::serial::triad::SerialTriad::open(
                    opener(&serial.triad_port, serial.triad_baud),
                    faults.clone(),
                )),
                camera: Arc::new(camera),
                faults,
            };
            Ok(Runtime::new(cell, hardware, hub, None, spec.lease_timeout))
        }
    }
}

/// The builder of replay cells (for the pinned session of `tubedock replay` and the replay
/// sessions of a live server): [`start_cell`] on the recording's [`RecordedCell`].
pub fn replay_cells() -> CellBuilder {
    Arc::new(|metadata| {
        start_cell(&CellSpec::of_recording(RecordedCell::of(metadata))).map_err(Into::into)
    })
}

/// The name of a replay server's one token (a viewer), and so the opener of its session.
const REPLAY_VIEWER: &str = "replay";

/// Options of a replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub addr: SocketAddr,
    /// Start playing at once (else paused at the start).
    pub play: bool,
    pub speed: f64,
}

/// A replay server that is serving: a [`RunningServer`] whose one replay session plays the
/// file, on a temporary database.
pub struct ReplayServer {
    pub addr: SocketAddr,
    /// A viewer token for this server (its database is temporary).
    pub token: String,
    /// The replay cell's hub: the file's messages as they are played.
    pub hub: Hub,
    pub control: Control,
    pub index: Arc<FileIndex>,
    server: RunningServer,
    folder: PathBuf,
}

impl ReplayServer {
    /// Stops serving and removes the temporary database.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let served = self.server.shutdown().await;
        remove_folder(&self.folder);
        served
    }

    /// Serves until the server stops (by a signal, when started with `handle_signals`), then
    /// removes the temporary database.
    pub async fn wait(self) -> anyhow::Result<()> {
        let served = self.server.wait().await;
        remove_folder(&self.folder);
        served
    }
}

fn remove_folder(folder: &Path) {
    if let Err(e) = std::fs::remove_dir_all(folder) {
        tracing::warn!(folder = %folder.display(), error = %e, "cannot remove the replay's temporary database");
    }
}

/// `tubedock replay FILE`: indexes `file`, starts the cell its metadata names, and serves the
/// viewer on it (stopped by [`ReplayServer::shutdown`]).
pub async fn start_replay(file: &Path, options: ReplayOptions) -> anyhow::Result<ReplayServer> {
    replay(file, options, false).await
}

/// [`start_replay`], stopping on SIGINT or SIGTERM too when `handle_signals`.
pub async fn replay(
    file: &Path,
    options: ReplayOptions,
    handle_signals: bool,
) -> anyhow::Result<ReplayServer> {
    if !SPEED_RANGE.contains(&options.speed) {
        anyhow::bail!("--speed must be 0.1 to 10 (got {})", options.speed);
    }
    let folder = std::env::temp_dir().join(format!(
        "tubedock-replay-{}-{}",
        std::process::id(),
        crate::record::now_ns()
    ));
    std::fs::create_dir_all(&folder)
        .with_context(|| format!("cannot create {}", folder.display()))?;
    let config = ServeConfig {
        addr: options.addr,
        db: folder.join("replay.db"),
        ..ServeConfig::default()
    };
    let serving = Serving::Replay {
        file,
        play: options.play,
        speed: options.speed,
    };
    let started = start_with(&config, handle_signals, serving).await;
    let (server, replaying) = match started {
        Ok((server, Some(replaying))) => (server, replaying),
        Ok((server, None)) => {
            let _ = server.shutdown().await;
            remove_folder(&folder);
            anyhow::bail!("the replay server started without its replay session");
        }
        Err(e) => {
            remove_folder(&folder);
            return Err(e);
        }
    };
    Ok(ReplayServer {
        addr: server.addr,
        token: replaying.token,
        hub: server.hub.clone(),
        control: replaying.control,
        index: replaying.index,
        server,
        folder,
    })
}

/// Waits for SIGINT or SIGTERM; names the one that came.
pub async fn termination_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "cannot watch SIGTERM; only Ctrl-C stops the server");
                let _ = tokio::signal::ctrl_c().await;
                return "SIGINT";
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => "SIGINT",
            _ = term.recv() => "SIGTERM",
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "Ctrl-C"
    }
}
