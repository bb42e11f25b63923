//! `tubedock serve`: opens the store, binds the listener, serves the app, and shuts down
//! gracefully (stop accepting, finish in-flight requests, audit `server.stop`, close the
//! database) on SIGINT/SIGTERM or when asked by the embedding code (tests).

use std::net::SocketAddr;
use std::time::Instant;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use crate::api::{self, AppState};
use crate::config::ServeConfig;
use crate::docking::Runtime;
use crate::drivers::sim::{SimCell, SimClock};
use crate::hub::Hub;
use crate::setup::load_cell;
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
    let runtime = start_cell(config)?;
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
    store.with_conn(|c| {
        audit::record(
            c,
            &AuditEntry {
                actor: &Actor::system(),
                action: "server.start",
                target: Some(&addr.to_string()),
                outcome: "ok",
                details: serde_json::json!({
                    "version": env!("CARGO_PKG_VERSION"),
                    "db": store.path().display().to_string(),
                    "hardware": runtime.hardware.kind,
                    "scenario": runtime.cell.source,
                    "seed": config.seed,
                }),
            },
        )
    })?;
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
    let model_version = runtime.restore_or_persist_model(&store)?;
    if let Some(id) = runtime.restore_camera(&store)? {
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
    // Webhooks: each its own queue and task, reading the hub, auditing every delivery.
    let webhooks =
        crate::push::webhooks::spawn(&runtime.hub, audit_queue.clone(), &config.webhooks);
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
    let state = AppState {
        store: store.clone(),
        started: Instant::now(),
        hardware: runtime.hardware.kind,
        runtime,
        lease: std::sync::Arc::new(api::lease::Lease::new(std::time::Duration::from_secs_f64(
            config.lease_timeout_s,
        ))),
        scheduler_needs_acceptance: config.scheduler_needs_acceptance,
        replays: crate::record::sessions::ReplaySessions::new(
            crate::record::sessions::MAX_SESSIONS,
            crate::record::sessions::IDLE_TIMEOUT,
        ),
        tokens: api::tokens::TokenCache::start(&store)?,
        audit: audit_queue.clone(),
        limits: std::sync::Arc::new(api::Limits::new(
            config.rate_limit_anonymous_per_s,
            config.rate_limit_token_per_s,
        )),
        idempotency_ttl_ms: (config.idempotency_ttl_s * 1000.0) as i64,
        stream: api::stream::StreamLimits::new(config.stream),
    };
    let lease_watcher = api::lease::spawn_watcher(state.clone());
    let shutdown_runtime = state.runtime.clone();
    let state_hub = state.runtime.hub.clone();
    let closing_hub = state_hub.clone();
    let app = api::app(state);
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
        publisher.abort();
        runner.abort();
        lease_watcher.abort();
        free_space.abort();
        reconciler.abort();
        webhooks.iter().for_each(|w| w.abort());
        let _ = recorder_stop.send(());
        if recorder.await.is_err() {
            tracing::error!("the recorder task failed; its file may lack a summary");
        }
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
    Ok(RunningServer {
        addr,
        store,
        hub: state_hub,
        initial_admin_token,
        stop: Some(stop_tx),
        task,
    })
}

/// The folder holding the database file (its free space is watched).
fn db_folder(db: &std::path::Path) -> std::path::PathBuf {
    db.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(|p| p.to_path_buf())
        .unwrap_or_else(|| std::path::PathBuf::from("."))
}

/// Loads the scenario and starts the simulated cell (the only hardware for now).
fn start_cell(config: &ServeConfig) -> anyhow::Result<std::sync::Arc<Runtime>> {
    let cell = load_cell(config.scenario.as_deref())?;
    let world = TrueWorld::draw(cell.scenario.clone(), &cell.arm, config.seed, None)?;
    let home = cell.scenario.arm.home_rad;
    let sim = SimCell::new(
        world,
        home,
        SimClock::RealTime {
            speed: config.sim_speed,
        },
    )
    .map_err(|e| anyhow::anyhow!("cannot start the simulator: {e}"))?;
    let truth = Some(sim.world.overlay());
    let hub = Hub::with_retention(config.retention);
    Ok(Runtime::new(cell, sim.hardware(), hub, truth))
}

async fn termination_signal() -> &'static str {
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
