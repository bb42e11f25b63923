//! The emulated arm controller's I/O: the device end of a serial line (a pseudo-terminal's
//! master, or any byte stream), the [`ArmController`] state machine, and an arm behind the
//! driver trait (the simulator's) that it moves. What the controller decides is done here and
//! nothing else: frames read are handed to it in the batches they arrived in, its actions move
//! or stop the arm, the arm's states go out as `STATUS`, a motion's end as `MOTION_DONE`.

use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use super::arm::{Action, ArmController, ControllerConfig, Output};
use super::faults::{Injector, PlanSource};
use crate::drivers::serial::frame::{Decoder, Frame, encode};
use crate::drivers::serial::messages::ArmState;
use crate::drivers::{Arm, DriverError, MotionOutcome};

/// How often the watchdog is looked at, s.
const TICK: Duration = Duration::from_millis(5);

/// A running motion: its id and the task following it. Dropped (the emulator gone, as at a
/// power loss), it stops the arm.
struct Running {
    motion: u16,
    task: tokio::task::JoinHandle<Result<MotionOutcome, DriverError>>,
    arm: Arc<dyn Arm>,
}

impl Drop for Running {
    fn drop(&mut self) {
        if !self.task.is_finished() {
            self.arm.stop();
            self.task.abort();
        }
    }
}

fn arm_state(arm: &dyn Arm) -> ArmState {
    let s = arm.state();
    ArmState {
        t_s: s.t_s,
        joints: s.joints,
        moving: s.moving,
        latched: false,
    }
}

/// Writes a device's frames, through its fault injector.
pub(super) async fn send<P: AsyncWrite + Unpin>(
    port: &mut P,
    frames: &[Frame],
    faults: &mut Injector,
) -> std::io::Result<()> {
    let mut bytes = Vec::new();
    for f in frames {
        // A device's own frames are small: one that does not encode is a bug, dropped with a
        // log rather than a panic.
        match encode(f) {
            Ok(b) => bytes.extend(faults.outgoing(b)),
            Err(e) => tracing::error!(error = %e, "an emulated device made a frame too long"),
        }
    }
    if !bytes.is_empty() {
        port.write_all(&bytes).await?;
        port.flush().await?;
    }
    Ok(())
}

/// Serves the controller on `port`, the arm moving as it says, until the line closes (EOF or an
/// I/O error, or `faults` drops it) and the controller has then done what it does with a
/// silent host: the watchdog stops the arm and latches, and the motion in progress ends. The
/// watchdog runs on real time.
pub async fn serve_arm<P: AsyncRead + AsyncWrite + Unpin>(
    port: P,
    arm: Arc<dyn Arm>,
    config: ControllerConfig,
    faults: PlanSource,
) -> std::io::Result<()> {
    let mut port = Some(port);
    let mut faults = Injector::new(faults);
    let start = tokio::time::Instant::now();
    let now_s = || start.elapsed().as_secs_f64();
    let mut controller = ArmController::new(config);
    let mut decoder = Decoder::new();
    let mut states = arm.subscribe();
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut running: Option<Running> = None;
    let mut buf = vec![0u8; 4096];
    // At rest the arm's state does not change: STATUS then goes out once a second.
    let mut last_status = tokio::time::Instant::now();
    loop {
        faults.refresh(now_s());
        if faults.dropped(now_s()) && port.take().is_some() {
            tracing::info!("the emulated arm drops its line (fault injected)");
        }
        if port.is_none() && running.is_none() && controller.latched().is_some() {
            return Ok(());
        }
        let stalled = faults.stalled(now_s());
        let mut out = Output::default();
        // What arrived first, so that a controller not scheduled for a while reads the
        // host's frames before its watchdog judges the host silent.
        tokio::select! {
            biased;
            read = async { port.as_mut().expect("guarded").read(&mut buf).await }, if port.is_some() && !stalled => {
                let n = match read {
                    Ok(n) => n,
                    Err(e) => {
                        tracing::info!(error = %e, "the emulated arm's line failed");
                        0
                    }
                };
                if n == 0 {
                    // The host is gone: nothing more is read, the watchdog decides.
                    port = None;
                    continue;
                }
                faults.heard(now_s());
                decoder.push(&buf[..n]);
                let mut frames = Vec::new();
                while let Some(r) = decoder.next_frame() {
                    if let Ok(f) = r {
                        frames.push(f);
                    }
                }
                out = controller.receive(now_s(), &frames, &arm_state(arm.as_ref()));
            }
            _ = tick.tick() => {
                out = controller.tick(now_s());
                if out.actions.contains(&Action::Estop) {
                    tracing::warn!("the emulated arm's watchdog fired: the host fell silent");
                }
                if faults.fault_due(now_s()) {
                    let fault = controller.fault(1, "drive 3: overcurrent (injected)");
                    out.frames.extend(fault.frames);
                    out.actions.extend(fault.actions);
                }
                if last_status.elapsed() >= Duration::from_secs(1) {
                    out.frames.push(controller.status(&arm_state(arm.as_ref())));
                }
            }
            changed = states.changed() => {
                if changed.is_ok() {
                    let s = arm_state(arm.as_ref());
                    out.frames.push(controller.status(&s));
                }
            }
            ended = async { (&mut running.as_mut().expect("guarded").task).await }, if running.is_some() => {
                let motion = running.take().map(|r| r.motion).unwrap_or_default();
                let s = arm_state(arm.as_ref());
                let (completed, t_s, joints) = match ended {
                    Ok(Ok(MotionOutcome::Completed { joints })) => (true, s.t_s, joints),
                    Ok(Ok(MotionOutcome::Stopped { joints, t_s })) => (false, t_s, joints),
                    // The arm refused or failed: the motion ends where the arm is.
                    Ok(Err(_)) | Err(_) => (false, s.t_s, s.joints),
                };
                if let Some(f) = controller.motion_ended(motion, completed, t_s, joints) {
                    out.frames.push(f);
                }
                // A STOP ends the motion but latches nothing: the arm may move again.
                if !completed && controller.latched().is_none() {
                    arm.reset_stop();
                }
            }
        }
        for action in out.actions.drain(..) {
            tracing::debug!(?action, "the emulated arm controller acts");
            match action {
                Action::Follow { motion, trajectory } => {
                    let follower = arm.clone();
                    running = Some(Running {
                        motion,
                        task: tokio::spawn(async move { follower.follow(trajectory).await }),
                        arm: arm.clone(),
                    });
                }
                Action::Stop | Action::Estop => arm.stop(),
                Action::ResetStop => arm.reset_stop(),
            }
        }
        if out
            .frames
            .iter()
            .any(|f| f.kind == crate::drivers::serial::messages::kind::STATUS)
        {
            last_status = tokio::time::Instant::now();
        }
        // A stalled device's frames are lost, as a frozen link loses them.
        if let Some(p) = port.as_mut()
            && !stalled
            && let Err(e) = send(p, &out.frames, &mut faults).await
        {
            tracing::info!(error = %e, "the emulated arm's line failed");
            port = None;
        }
    }
}
