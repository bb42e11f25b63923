//! The arm over a serial line (`docs/protocols/arm.md`), behind the [`Arm`] trait, on a
//! [`Line`] (one task owns the port; commands numbered and matched to their answers; a
//! heartbeat every [`HEARTBEAT`]; the e-stop sent before anything queued, so it never waits
//! behind a motion's segments).
//!
//! A failed line (EOF, an I/O error, silence, a corrupt or out-of-order frame) and a `FAULT` or
//! `LIMIT` from the controller fail the motion running with that reason at once and are
//! reported on the hardware's fault channel, for the runtime to latch its e-stop. A line opened
//! from a path reconnects by itself; a motion never resumes.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU16, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use tokio::sync::{broadcast, oneshot, watch};

use super::frame::{Frame, id};
use super::line::{Line, LineConfig, LineEvent, Opener, Port};
use super::messages::{
    ArmCommand, ArmMessage, Ending, Identity, Joints, MAX_SEGMENTS_PER_FRAME, segments_of,
};
use crate::drivers::{
    Arm, BoxFuture, DeviceFault, DeviceStatus, DriverError, JointState, MotionOutcome,
};
use crate::engine::planning::trajectory::TimedTrajectory;

/// How often the host tells the controller it is alive (its watchdog is 100 ms).
pub const HEARTBEAT: Duration = Duration::from_millis(25);

/// How long a command waits for its answer.
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(50);

/// How many times a command whose repeat is harmless (the queries, `MOVE_START`) is sent
/// again, with a new sequence number, when its answer does not come.
pub const RETRIES: usize = 2;

/// Nothing from the controller for this long (it answers every heartbeat): it is gone.
pub const SILENCE: Duration = Duration::from_millis(250);

/// The arm's line.
pub fn line_config() -> LineConfig {
    LineConfig {
        device: "arm",
        id: id::ARM,
        heartbeat: HEARTBEAT,
        reply_timeout: REPLY_TIMEOUT,
        silence: SILENCE,
        reconnect_every: Duration::from_millis(500),
        last_words: Some(crate::drivers::serial::messages::kind::ESTOP),
    }
}

type Waiter = oneshot::Sender<Result<ArmMessage, DriverError>>;

/// What the line's listener and the driver share.
struct Inner {
    states: watch::Sender<JointState>,
    motions: Mutex<HashMap<u16, Waiter>>,
    limits: Mutex<(Joints, Joints)>,
    identity: Mutex<Option<Identity>>,
    faults: broadcast::Sender<DeviceFault>,
    line: Mutex<Weak<Line>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Inner {
    /// Fails the motion running (if any) and tells the runtime.
    fn fault(&self, error: DriverError) {
        // The runtime first (it reads the job running), then the motion, which ends the job.
        let _ = self.faults.send(DeviceFault {
            device: "arm",
            reason: error.to_string(),
            at: std::time::Instant::now(),
        });
        for (_, w) in lock(&self.motions).drain() {
            let _ = w.send(Err(error.clone()));
        }
    }

    fn heard(self: &Arc<Self>, event: LineEvent) {
        match event {
            LineEvent::Failed(reason) => self.fault(DriverError::Io(reason)),
            LineEvent::Up(identity) => {
                *lock(&self.identity) = Some(identity);
                // A controller found again may not be the one that was there: its limits and
                // state are read anew.
                let inner = self.clone();
                tokio::spawn(async move {
                    if let Err(e) = inner.refresh().await {
                        tracing::warn!(error = %e, "the arm answered IDENTIFY but not its limits or state");
                    }
                });
            }
            LineEvent::Frame(f) => self.unsolicited(f),
        }
    }

    async fn refresh(&self) -> Result<(), DriverError> {
        let line = lock(&self.line)
            .upgrade()
            .ok_or_else(|| DriverError::Io("the arm's driver is gone".into()))?;
        match ask(&line, ArmCommand::ReadLimits).await? {
            ArmMessage::Limits { speed, accel } => *lock(&self.limits) = (speed, accel),
            other => return Err(unexpected("READ_LIMITS", &other)),
        }
        match ask(&line, ArmCommand::ReadState).await? {
            ArmMessage::State(s) => {
                self.states.send_replace(JointState {
                    t_s: s.t_s,
                    joints: s.joints,
                    moving: s.moving,
                });
                Ok(())
            }
            other => Err(unexpected("READ_STATE", &other)),
        }
    }

    fn unsolicited(&self, f: Frame) {
        let m = match ArmMessage::decode(f.kind, &f.params) {
            Ok(m) => m,
            Err(e) => {
                return self.fault(DriverError::Protocol(format!(
                    "the arm sent a message that does not read: {e}"
                )));
            }
        };
        match m {
            ArmMessage::Status(s) => {
                self.states.send_replace(JointState {
                    t_s: s.t_s,
                    joints: s.joints,
                    moving: s.moving,
                });
            }
            ArmMessage::MotionDone { motion, .. } => match lock(&self.motions).remove(&motion) {
                Some(w) => {
                    let _ = w.send(Ok(m));
                }
                None => tracing::warn!(motion, "the arm ended a motion no one waits for"),
            },
            ArmMessage::Fault { code, message } => self.fault(DriverError::Refused(format!(
                "the arm controller reports fault {code}: {message}"
            ))),
            ArmMessage::Limit { joint } => self.fault(DriverError::Refused(format!(
                "the arm controller reports joint {} on its limit switch",
                joint as usize + 1
            ))),
            other => self.fault(DriverError::Protocol(format!(
                "the arm sent {other:?} as an unsolicited message"
            ))),
        }
    }
}

/// Sends a command and waits for its answer; one whose repeat is harmless is sent again
/// ([`RETRIES`]) when the answer does not come.
async fn ask(line: &Line, command: ArmCommand) -> Result<ArmMessage, DriverError> {
    let retries = match command {
        ArmCommand::Identify
        | ArmCommand::Heartbeat
        | ArmCommand::ReadState
        | ArmCommand::ReadLimits
        | ArmCommand::MoveStart { .. } => RETRIES,
        _ => 0,
    };
    let frame = command
        .frame(0)
        .map_err(|e| DriverError::Protocol(e.to_string()))?;
    let answer = line.ask(frame, REPLY_TIMEOUT, retries).await?;
    ArmMessage::decode(answer.kind, &answer.params)
        .map_err(|e| DriverError::Protocol(format!("the arm's answer does not read: {e}")))
}

/// The arm controller on a serial line.
pub struct SerialArm {
    inner: Arc<Inner>,
    line: Arc<Line>,
    motion: AtomicU16,
    /// How many stops were asked (a motion being sent watches it).
    stops: std::sync::atomic::AtomicU64,
}

impl Drop for SerialArm {
    fn drop(&mut self) {
        self.line.close();
    }
}

impl SerialArm {
    /// Starts the driver on a line and returns at once: the link comes up when the controller
    /// answers (see [`SerialArm::status`]); until then every motion is refused with why.
    pub fn open(opener: Opener, faults: broadcast::Sender<DeviceFault>) -> SerialArm {
        let (states, _) = watch::channel(JointState {
            t_s: 0.0,
            joints: [0.0; 6],
            moving: false,
        });
        let inner = Arc::new(Inner {
            states,
            motions: Mutex::new(HashMap::new()),
            limits: Mutex::new(([0.0; 6], [0.0; 6])),
            identity: Mutex::new(None),
            faults,
            line: Mutex::new(Weak::new()),
        });
        let listener = inner.clone();
        let (line, run) = Line::prepare(line_config());
        // Held before the first event: the listener reads the controller's limits on it.
        *lock(&inner.line) = Arc::downgrade(&line);
        run(opener, Arc::new(move |e| listener.heard(e)));
        SerialArm {
            inner,
            line,
            motion: AtomicU16::new(1),
            stops: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// Takes an open line and waits until the controller has said who it is, its limits and
    /// its state (tests, and emulators in process).
    pub async fn connect<P: Port + 'static>(port: P) -> Result<SerialArm, DriverError> {
        let arm = SerialArm::open(Opener::Once(Box::new(port)), broadcast::channel(16).0);
        arm.wait_ready(Duration::from_secs(2)).await?;
        Ok(arm)
    }

    /// Waits until the link is up and the limits and state are read.
    pub async fn wait_ready(&self, limit: Duration) -> Result<(), DriverError> {
        self.line.wait_up(limit).await?;
        self.inner.refresh().await
    }

    /// Who the controller said it is when the link last came up.
    pub fn identity(&self) -> Option<Identity> {
        lock(&self.inner.identity).clone()
    }

    /// Why the link is down, `None` while it is up.
    pub fn link_down(&self) -> Option<String> {
        self.line.down_reason()
    }

    /// One `HEARTBEAT` and its `ACK`: the command round trip on this line.
    pub async fn round_trip(&self) -> Result<Duration, DriverError> {
        let sent = tokio::time::Instant::now();
        self.command(ArmCommand::Heartbeat, "HEARTBEAT").await?;
        Ok(sent.elapsed())
    }

    /// Sends a command that answers `ACK`; a `NAK` is the controller's refusal.
    async fn command(&self, command: ArmCommand, what: &str) -> Result<(), DriverError> {
        match ask(&self.line, command).await? {
            ArmMessage::Ack { .. } => Ok(()),
            ArmMessage::Nak {
                refusal, message, ..
            } => Err(DriverError::Refused(format!(
                "{what}: {refusal:?}: {message}"
            ))),
            other => Err(unexpected(what, &other)),
        }
    }

    async fn run_motion(&self, t: TimedTrajectory) -> Result<MotionOutcome, DriverError> {
        if let Some(why) = self.line.down_reason() {
            return Err(DriverError::Io(why));
        }
        let motion = self.motion.fetch_add(1, Ordering::Relaxed);
        let (start, segments) = segments_of(&t);
        let (w, done) = oneshot::channel();
        lock(&self.inner.motions).insert(motion, w);
        // A stop while the motion is still being sent ends the sending: nothing more of it
        // goes out (the controller, latched, would refuse it too).
        let stops = self.stops.load(Ordering::SeqCst);
        let not_stopped = |what: &str| {
            if self.stops.load(Ordering::SeqCst) == stops {
                Ok(())
            } else {
                Err(DriverError::Refused(format!(
                    "stopped (e-stop) before {what}: the motion was not started"
                )))
            }
        };
        let sent = async {
            self.command(
                ArmCommand::MoveBegin {
                    motion,
                    segments: segments.len() as u16,
                    start,
                },
                "MOVE_BEGIN",
            )
            .await?;
            for (i, chunk) in segments.chunks(MAX_SEGMENTS_PER_FRAME).enumerate() {
                not_stopped("MOVE_SEGMENTS")?;
                self.command(
                    ArmCommand::MoveSegments {
                        motion,
                        first: (i * MAX_SEGMENTS_PER_FRAME) as u16,
                        segments: chunk.to_vec(),
                    },
                    "MOVE_SEGMENTS",
                )
                .await?;
            }
            not_stopped("MOVE_START")?;
            self.command(ArmCommand::MoveStart { motion }, "MOVE_START")
                .await
        };
        if let Err(e) = sent.await {
            lock(&self.inner.motions).remove(&motion);
            return Err(e);
        }
        // A controller that stays on the line but never ends the motion: twice its duration
        // and 5 s more (an emulator slower than real time would need more).
        let limit = Duration::from_secs_f64(2.0 * t.duration_s() + 5.0);
        let done = match tokio::time::timeout(limit, done).await {
            Ok(done) => done.map_err(|_| DriverError::Io("the line's task ended".into()))??,
            Err(_) => {
                lock(&self.inner.motions).remove(&motion);
                self.stop();
                return Err(DriverError::Timeout {
                    seconds: limit.as_secs_f64(),
                });
            }
        };
        match done {
            ArmMessage::MotionDone {
                ending: Ending::Completed,
                joints,
                ..
            } => Ok(MotionOutcome::Completed { joints }),
            ArmMessage::MotionDone {
                ending: Ending::Stopped | Ending::Estopped,
                joints,
                t_s,
                ..
            } => Ok(MotionOutcome::Stopped { joints, t_s }),
            ArmMessage::MotionDone { ending, .. } => Err(DriverError::Refused(format!(
                "the controller stopped the motion: {ending:?}"
            ))),
            other => Err(unexpected("MOTION_DONE", &other)),
        }
    }
}

fn unexpected(what: &str, got: &ArmMessage) -> DriverError {
    DriverError::Protocol(format!("{what} answered with {got:?}"))
}

impl Arm for SerialArm {
    fn state(&self) -> JointState {
        *self.inner.states.borrow()
    }

    fn subscribe(&self) -> watch::Receiver<JointState> {
        self.inner.states.subscribe()
    }

    fn follow(
        &self,
        trajectory: TimedTrajectory,
    ) -> BoxFuture<'_, Result<MotionOutcome, DriverError>> {
        Box::pin(self.run_motion(trajectory))
    }

    fn stop(&self) {
        self.stops.fetch_add(1, Ordering::SeqCst);
        if let Ok(f) = ArmCommand::Estop.frame(0) {
            self.line.send_urgent(f);
        }
    }

    fn reset_stop(&self) {
        // The trait's reset does not wait: the command goes out in order; its answer is still
        // checked by the line.
        if let Ok(f) = ArmCommand::ResetStop.frame(0) {
            self.line.send(f);
        }
    }

    fn limits(&self) -> (Joints, Joints) {
        *lock(&self.inner.limits)
    }

    fn status(&self) -> DeviceStatus {
        self.line.status()
    }
}
