//! A whole cell behind its wire (`tubedock emulate`): the simulator's arm and triad each on
//! the master of a pseudo-terminal, served by their emulated controllers, and its camera on an
//! HTTP snapshot URL. The host opens the ptys' slaves by path, as it opens real adapters.
//!
//! The emulator keeps a slave of each pty open itself, so that a host that closes its end (or
//! has not opened it yet) is not an end of the line: as on a real serial line, the device sees
//! only silence, and the arm's watchdog decides. When the emulator stops, the masters close and
//! the host's reads fail (a pulled cable). With a link folder, `DIR/arm` and `DIR/triad` are
//! symbolic links to the current ptys, replaced atomically at each start, so a host finds a
//! restarted emulator again at the same path (as `/dev/serial/by-id/` does for real adapters).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;
use tokio_serial::{SerialPort, SerialStream};

use super::arm::ControllerConfig;
use super::faults::{FaultPlan, PlanSource};
use super::shell::serve_arm;
use super::triad::serve_triad;
use crate::drivers::serial::messages::{Identity, PROTOCOL_VERSION};
use crate::drivers::sim::SimCell;

/// Which devices to emulate, and how.
#[derive(Debug, Clone, Default)]
pub struct EmulateOptions {
    pub arm: bool,
    pub triad: bool,
    pub camera: bool,
    /// Faults every emulated serial device injects.
    pub faults: FaultPlan,
    /// Where the stable links go.
    pub link_dir: Option<PathBuf>,
    /// Where the camera listens (port 0: any free port).
    pub camera_addr: Option<std::net::SocketAddr>,
}

/// Where the host finds the devices: the first line `emulate` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Announcement {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub triad: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_url: Option<String>,
}

/// The emulators running. Dropped (or [`EmulatedCell::stop`]ped), every line closes.
pub struct EmulatedCell {
    pub announcement: Announcement,
    /// The serial devices, each on a thread of its own (a controller is its own hardware:
    /// nothing else the process does, rendering the camera's images among it, delays it).
    devices: Vec<DeviceThread>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    arm_faults: tokio::sync::watch::Sender<FaultPlan>,
    triad_faults: tokio::sync::watch::Sender<FaultPlan>,
}

impl Drop for EmulatedCell {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
        // Each device thread is told to stop and joined: its lines are closed on return.
        self.devices.clear();
    }
}

/// One emulated serial device on its thread, its pty opened there.
struct DeviceThread {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for DeviceThread {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts `serve` on the master of a new pty, on a thread of its own with its own runtime;
/// returns the slave's path. The thread keeps a slave open (see the module's doc) until told
/// to stop or the device's line ends.
fn spawn_device<F, Fut>(name: &'static str, serve: F) -> std::io::Result<(PathBuf, DeviceThread)>
where
    F: FnOnce(SerialStream) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = std::io::Result<()>>,
{
    let (path_tx, path_rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name(format!("emulated {name}"))
        .spawn(move || {
            let runtime = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(r) => r,
                Err(e) => {
                    let _ = path_tx.send(Err(e));
                    return;
                }
            };
            runtime.block_on(async move {
                let (master, slave, path) = match pty() {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = path_tx.send(Err(e));
                        return;
                    }
                };
                let _ = path_tx.send(Ok(path));
                tokio::select! {
                    served = serve(master) => if let Err(e) = served {
                        tracing::error!(device = name, error = %e, "an emulated device stopped");
                    },
                    _ = stopped => {}
                }
                drop(slave);
            });
        })?;
    let path = path_rx
        .recv()
        .map_err(|_| std::io::Error::other(format!("the emulated {name}'s thread ended")))??;
    Ok((
        path,
        DeviceThread {
            stop: Some(stop),
            thread: Some(thread),
        },
    ))
}

fn identity(model: &str) -> Identity {
    Identity {
        vendor: "tubedock".into(),
        model: model.into(),
        firmware: env!("CARGO_PKG_VERSION").into(),
        protocol: PROTOCOL_VERSION,
    }
}

/// `DIR/name` → `target`, replacing what was there in one step.
fn link(dir: &Path, name: &str, target: &Path) -> std::io::Result<PathBuf> {
    let path = dir.join(name);
    let tmp = dir.join(format!(".{name}.{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, &path)?;
    Ok(path)
}

/// A pty pair: the master for the device, the slave's path for the host.
fn pty() -> std::io::Result<(SerialStream, SerialStream, PathBuf)> {
    let (master, slave) = SerialStream::pair().map_err(std::io::Error::other)?;
    let path = slave
        .name()
        .map(PathBuf::from)
        .ok_or_else(|| std::io::Error::other("the pty's slave has no name"))?;
    Ok((master, slave, path))
}

impl EmulatedCell {
    /// Starts the devices asked for on `sim`'s true world.
    pub async fn start(
        sim: &Arc<SimCell>,
        options: EmulateOptions,
    ) -> std::io::Result<EmulatedCell> {
        if let Some(dir) = &options.link_dir {
            std::fs::create_dir_all(dir).map_err(|e| {
                std::io::Error::new(
                    e.kind(),
                    format!("cannot make the link folder {}: {e}", dir.display()),
                )
            })?;
        }
        let hardware = sim.hardware();
        let mut cell = EmulatedCell {
            announcement: Announcement {
                arm: None,
                triad: None,
                camera_url: None,
            },
            devices: Vec::new(),
            tasks: Vec::new(),
            arm_faults: tokio::sync::watch::channel(options.faults.clone()).0,
            triad_faults: tokio::sync::watch::channel(options.faults.clone()).0,
        };
        let stable = |name: &str, path: &Path| -> std::io::Result<PathBuf> {
            match &options.link_dir {
                Some(dir) => link(dir, name, path),
                None => Ok(path.to_path_buf()),
            }
        };
        if options.arm {
            let config = ControllerConfig {
                identity: identity("emulated arm controller"),
                limits: hardware.arm.limits(),
                watchdog_s: 0.1,
            };
            let (arm, faults): (_, PlanSource) =
                (hardware.arm.clone(), cell.arm_faults.subscribe());
            let (path, device) =
                spawn_device("arm", move |master| serve_arm(master, arm, config, faults))?;
            cell.devices.push(device);
            cell.announcement.arm = Some(stable("arm", &path)?);
        }
        if options.triad {
            let (triad, faults): (_, PlanSource) =
                (hardware.triad.clone(), cell.triad_faults.subscribe());
            let who = identity("emulated range-sensor box");
            let (path, device) = spawn_device("triad", move |master| {
                serve_triad(master, triad, who, faults)
            })?;
            cell.devices.push(device);
            cell.announcement.triad = Some(stable("triad", &path)?);
        }
        if options.camera {
            let addr = options
                .camera_addr
                .unwrap_or_else(|| std::net::SocketAddr::from(([127, 0, 0, 1], 0)));
            let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| {
                std::io::Error::new(
                    e.kind(),
                    format!("the emulated camera cannot listen on {addr}: {e}"),
                )
            })?;
            let url = format!("http://{}/snapshot.png", listener.local_addr()?);
            let camera = hardware.camera.clone();
            cell.tasks.push(tokio::spawn(async move {
                if let Err(e) = super::camera::serve_camera(listener, camera).await {
                    tracing::error!(error = %e, "the emulated camera stopped");
                }
            }));
            cell.announcement.camera_url = Some(url);
        }
        Ok(cell)
    }

    /// Gives every serial device a new fault plan, its times counting from now (tests, demos).
    pub fn set_faults(&self, plan: FaultPlan) {
        self.arm_faults.send_replace(plan.clone());
        self.triad_faults.send_replace(plan);
    }

    /// A new fault plan for the arm controller alone.
    pub fn set_arm_faults(&self, plan: FaultPlan) {
        self.arm_faults.send_replace(plan);
    }

    /// Stops every device: the lines close.
    pub fn stop(self) {
        drop(self);
    }
}
